"""Stage packages name their entry points but import a module only when a name is used."""

import json
import subprocess
import sys

import pytest

import pipeline.cylinder
import pipeline.frontend
import pipeline.grasp
import pipeline.stalks
import pipeline.twin


@pytest.mark.parametrize(
    "package",
    [pipeline.frontend, pipeline.cylinder, pipeline.stalks, pipeline.grasp, pipeline.twin],
)
def test_every_public_name_resolves(package: object) -> None:
    names = package.__all__  # type: ignore[attr-defined]
    assert names and names == sorted(set(names))
    for name in names:
        assert getattr(package, name) is not None, name
    assert dir(package) == names  # type: ignore[arg-type]
    with pytest.raises(AttributeError, match="has no attribute 'nothing'"):
        package.nothing  # type: ignore[attr-defined]  # noqa: B018


def test_one_module_of_a_stage_does_not_import_the_others() -> None:
    code = (
        "import json, sys\n"
        "from pipeline.stalks.slices import SliceParams\n"
        "from pipeline.stalks import StalkParams\n"
        "mods = [m for m in sys.modules if m.startswith(('pipeline', 'scipy.opt'))]\n"
        "print(json.dumps(sorted(mods)))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, check=True)  # fmt: skip
    loaded = set(json.loads(out.stdout))
    assert "pipeline.stalks.params" in loaded
    assert not loaded & {"pipeline.stalks.detect", "pipeline.stalks.tracking",
                         "pipeline.stalks.bench", "scipy.optimize", "pipeline.twin.render",
                         "pipeline.grasp.detect"}  # fmt: skip
