"""The pipeline registry: exactly the three pipelines, each entry's sets validate and its run
on a small cloud returns its result, requests built from it validate once with the set under
their params, and importing it loads no parameter model or step."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import typing

import numpy as np
import pytest
from pydantic import BaseModel, TypeAdapter, ValidationError

from pipeline.cloud import PointCloud
from pipeline.errors import StalkbotError
from pipeline.registry import PIPELINES, PipelineChoice, pipeline_named, with_params
from pipeline.results import DetectionResult, PipelineName


def test_the_registry_holds_exactly_the_three_pipelines() -> None:
    assert list(PIPELINES) == ["cylinder", "stalks", "grasp"]
    assert set(PIPELINES) == set(typing.get_args(PipelineName))
    with pytest.raises(StalkbotError, match="unknown pipeline 'nope'; use one of cylinder"):
        pipeline_named("nope")


@pytest.mark.parametrize("name", list(PIPELINES))
def test_every_named_set_is_a_valid_parameter_model(name: str) -> None:
    entry = PIPELINES[name]
    assert entry.default_set in entry.parameter_sets
    assert set(entry.reference_sets) <= set(entry.parameter_sets)
    for set_name in entry.parameter_sets:
        params = entry.preset(set_name)
        assert type(params) is entry.params_model
        # A set survives its own JSON: what a run records is what it ran.
        again = entry.params_model.model_validate_json(params.model_dump_json())
        assert again == params
        assert entry.params_model.model_config.get("extra") == "forbid"
    with pytest.raises(StalkbotError, match=f"unknown {name} parameter set 'nope'"):
        entry.preset("nope")
    assert entry.search_fields(entry.preset())  # a study has something to search


def test_the_stage_packages_agree_on_their_default_sets() -> None:
    from pipeline.grasp.params import DEFAULT_PRESET
    from pipeline.stalks.params import DEFAULT_SET

    assert PIPELINES["stalks"].default_set == DEFAULT_SET
    assert PIPELINES["grasp"].default_set == DEFAULT_PRESET


def _scene(seed: int = 0) -> PointCloud:
    """A brown ground square and one bright, upright stalk (radius 12 mm at x 0, y 0.1) seen
    from -y, world +z up, without normals (each pipeline makes its own)."""
    rng = np.random.default_rng(seed)
    ground = np.column_stack(
        [rng.uniform(-0.4, 0.4, 6000), rng.uniform(-0.4, 0.4, 6000), rng.normal(0, 0.002, 6000)]
    )
    phi = rng.uniform(-math.pi, 0.0, 6000)  # the side facing -y
    z = rng.uniform(0.0, 0.9, 6000)
    stalk = np.column_stack([0.012 * np.cos(phi), 0.1 + 0.012 * np.sin(phi), z])
    xyz = np.vstack([ground, stalk])
    rgb = np.vstack(
        [np.tile([110, 80, 50], (len(ground), 1)), np.tile([150, 190, 90], (len(stalk), 1))]
    ).astype(np.uint8)
    return PointCloud(xyz, rgb)


FAST = {
    "cylinder": {"repeats": 3, "max_iterations": 2000, "pass_through_m": None},
    "stalks": {},
    "grasp": {},
}


@pytest.mark.parametrize("name", list(PIPELINES))
def test_every_entry_runs_on_a_small_cloud(name: str) -> None:
    entry = PIPELINES[name]
    params = entry.params_with(None, FAST[name])
    seen: list[float] = []
    result = entry.run(_scene(), params, up=(0.0, 0.0, 1.0), progress=lambda f, m: seen.append(f))
    assert isinstance(result, DetectionResult)
    assert result.pipeline == name
    assert result.params == params.model_dump(mode="json")
    assert seen and seen[0] == 0.0  # the job's progress reaches the pipeline
    if name == "cylinder":  # the one stalk, at its place
        assert result.stalks, result.reason
        base = np.asarray(result.stalks[0].base)
        assert np.hypot(base[0], base[1] - 0.1) < 0.02


class _Request(PipelineChoice):
    """A request as the API's: a pipeline, a set and params over it."""

    cloud_id: int | None = None


REQUEST = TypeAdapter(with_params(_Request, "TestRequest"))


def test_a_request_takes_the_set_under_its_params_and_validates_once() -> None:
    r = REQUEST.validate_python({"pipeline": "stalks", "params": {"voxel_m": 0.01}})
    assert isinstance(r.model(), BaseModel) and type(r).__name__ == "StalksTestRequest"
    assert r.model() == PIPELINES["stalks"].params_with(None, {"voxel_m": 0.01})
    assert r.model().msac  # the default set's, not the model's defaults
    # Over the tuned set (noise 800) a hotspot of 300 is fine; over the model's defaults not.
    g = REQUEST.validate_python({"pipeline": "grasp", "params": {"hotspot_factor": 300}})
    assert (g.model().hotspot_factor, g.model().noise_factor) == (300.0, 800.0)
    t = REQUEST.validate_python({"pipeline": "grasp", "preset": "thesis"})
    assert t.model() == PIPELINES["grasp"].preset("thesis")


@pytest.mark.parametrize(
    ("body", "words"),
    [
        ({"pipeline": "stalks", "params": {"nope": 1}}, "nope"),
        ({"pipeline": "cylinder", "params": {"repeats": 0}}, "repeats"),
        ({"pipeline": "grasp", "preset": "nonesuch"}, "preset"),
        ({"pipeline": "cylindre"}, "pipeline"),
        ({"params": {}}, "pipeline"),
    ],
)
def test_a_bad_request_names_what_is_wrong(body: dict[str, object], words: str) -> None:
    with pytest.raises(ValidationError, match=words):
        REQUEST.validate_python(body)


def test_the_request_schema_is_a_union_told_apart_by_pipeline() -> None:
    schema = REQUEST.json_schema()
    assert schema["discriminator"]["propertyName"] == "pipeline"
    assert set(schema["discriminator"]["mapping"]) == set(PIPELINES)
    stalks = schema["$defs"]["StalksTestRequest"]["properties"]
    assert stalks["params"]["$ref"].endswith("/StalkParams")


def test_importing_the_registry_loads_no_parameter_model_or_step() -> None:
    code = (
        "import json, sys\nimport pipeline.registry\n"
        "print(json.dumps(sorted(m for m in sys.modules if m.startswith('pipeline'))))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, check=True)  # fmt: skip
    loaded = set(json.loads(out.stdout))
    assert not {m for m in loaded if m.count(".") > 1 or "params" in m}, loaded
