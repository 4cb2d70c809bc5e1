"""The detection pipelines by name: one :class:`Pipeline` entry each, in :data:`PIPELINES`.

An entry holds everything a caller (the server's runs, batches and studies, the command line,
the benchmarks) needs to know of a pipeline without asking which one it is: its parameter
model and named sets, how it runs on one cloud (:meth:`Pipeline.run`, one signature for all)
and on a dataset's frames (:meth:`Pipeline.run_frames`), how a tuning study scores and
searches it, and how its results are scored against a twin's truth. Adding a pipeline is
adding an entry (and its name to :data:`pipeline.results.PipelineName`, the result JSON's
vocabulary).

Importing this module imports no parameter model and no step: an entry loads its model, its
sets and its steps the first time they are asked for, so the command line can list the
pipelines without importing NumPy's users.

:func:`with_params` builds, from a request model, the union of one model per pipeline
discriminated by ``pipeline`` whose ``params`` is that pipeline's parameter model, with the
named set (``preset``) applied under the request's ``params`` before the model validates them
once.

Long because the entries, the runs they name and the fields a study searches are one table
of facts about the pipelines, kept in one module so that adding a pipeline is one place.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from functools import cached_property
from importlib import import_module
from typing import TYPE_CHECKING, Annotated, Any, Literal, Protocol, Union

from pydantic import BaseModel, Field, ValidationError, create_model, model_validator

from pipeline.errors import StalkbotError
from pipeline.results import DetectionResult, PipelineName, Vec3, first_validation_error
from pipeline.strict import StrictJson

if TYPE_CHECKING:
    import numpy as np
    from numpy.typing import NDArray

    from pipeline.cloud import PointCloud
    from pipeline.evaluate import Truth
    from pipeline.grasp.params import Reachability
    from pipeline.progress import CancelToken, ProgressCallback

ParamSets = Mapping[str, Callable[[], BaseModel]]
"""Named parameter sets: each name to the function that makes the set."""


@dataclass
class Frames:
    """A dataset's frames as a run takes them: the clouds (each in its camera's frame), each
    frame's odometry ``T_world_camera`` (K, 4, 4), and the world's +z in the first frame's
    camera frame, from its true pose (the up of a run on the dataset, whose result is in that
    frame)."""

    clouds: list[PointCloud]
    odometry: NDArray[np.float64]
    world_up: Vec3


@dataclass
class FramesRun:
    """A run on a dataset's frames: its result (in the first frame's camera frame) and the
    cloud it ran on when that is not one frame's (the stitched frames), else None."""

    result: DetectionResult
    stitched: PointCloud | None = None


class RunOnCloud(Protocol):
    def __call__(
        self,
        cloud: PointCloud,
        params: Any,
        *,
        up: Vec3 | None,
        viewpoints: NDArray[np.float64] | None,
        progress: ProgressCallback | None,
        cancel: CancelToken | None,
    ) -> DetectionResult: ...


class RunOnFrames(Protocol):
    def __call__(
        self,
        frames: Frames,
        params: Any,
        *,
        up: Vec3 | None,
        reachable: Reachability | None,
        progress: ProgressCallback | None,
        cancel: CancelToken | None,
    ) -> FramesRun: ...


def _load(path: str) -> Any:
    """``"module:name"`` imported."""
    module, name = path.split(":")
    return getattr(import_module(module), name)


@dataclass(frozen=True)
class Pipeline:
    """One pipeline (module docstring).

    ``params`` and ``sets`` name (``"module:name"``) its parameter model and its named sets
    (a mapping of name to the function making the set); ``default_set`` runs unless another is
    named. ``on_cloud`` and ``on_frames`` are its runs (:meth:`run`, :meth:`run_frames`).
    ``description`` is its one line for the API, ``command_help`` that of its ``stalkbot
    detect`` command. A tuning study scores it by one of ``metrics`` (the first unless told),
    compares the best set on the held-out clouds with ``reference_sets``, and searches
    ``tune_fields`` (a function of the starting parameters) within the
    ``tune_caps`` (a field's upper end from another field of the start: path, offset).
    ``truth_rule`` (``"module:name"`` of a function of a :class:`~pipeline.evaluate.Truth`)
    is how a twin's truth is read when the pipeline's results are scored, None as it is.
    ``twin_profile`` is the twin camera whose datasets it is benchmarked on.
    """

    name: PipelineName
    description: str
    command_help: str
    params: str
    sets: str
    default_set: str
    on_cloud: RunOnCloud
    on_frames: RunOnFrames
    metrics: tuple[str, ...]
    reference_sets: tuple[str, ...]
    tune_fields: Callable[[Any], list[str]]
    twin_profile: str
    tune_caps: Mapping[str, tuple[str, int]] = field(default_factory=dict)
    truth_rule: str | None = None

    @cached_property
    def params_model(self) -> type[BaseModel]:
        """The pipeline's parameter model."""
        return _load(self.params)  # type: ignore[no-any-return]

    @cached_property
    def parameter_sets(self) -> ParamSets:
        """The named parameter sets (name -> the function making the set)."""
        return dict(_load(self.sets))

    @property
    def scores_grasp_points(self) -> bool:
        """Whether a study scores its grasp points (its metrics are the grasp points')."""
        return self.metrics[0].startswith("grasp")

    def preset(self, name: str | None = None) -> BaseModel:
        """The named set (default: :attr:`default_set`); an unknown name is a user error."""
        name = name or self.default_set
        sets = self.parameter_sets
        if name not in sets:
            raise StalkbotError(
                f"unknown {self.name} parameter set {name!r}; use one of {', '.join(sets)}"
            )
        return sets[name]()

    def params_with(self, preset: str | None, overrides: Mapping[str, Any]) -> BaseModel:
        """The named set with ``overrides`` over its top-level fields, validated; a
        :class:`StalkbotError` names a bad field."""
        base = self.preset(preset)
        try:
            return self.params_model.model_validate({**base.model_dump(), **overrides})
        except ValidationError as exc:
            raise StalkbotError(
                f"bad {self.name} parameters: {first_validation_error(exc)}"
            ) from exc

    def search_fields(self, start: BaseModel) -> list[str]:
        """The fields a study searches from ``start`` unless told which."""
        return list(self.tune_fields(start))

    def scored_truth(self, truth: Truth) -> Truth:
        """``truth`` as this pipeline's results are scored against it."""
        return truth if self.truth_rule is None else _load(self.truth_rule)(truth)

    def run(
        self,
        cloud: PointCloud,
        params: BaseModel,
        *,
        up: Vec3 | None = None,
        viewpoints: NDArray[np.float64] | None = None,
        progress: ProgressCallback | None = None,
        cancel: CancelToken | None = None,
    ) -> DetectionResult:
        """The pipeline on one cloud, in its frame. ``up`` is the vertical in that frame (None:
        the pipeline's default); ``viewpoints`` (K, 3) the cameras that saw it, where the
        pipeline uses them (default: the frame's origin)."""
        return self.on_cloud(
            cloud, params, up=up, viewpoints=viewpoints, progress=progress, cancel=cancel
        )

    def run_frames(
        self,
        frames: Frames,
        params: BaseModel,
        *,
        up: Vec3 | None = None,
        reachable: Reachability | None = None,
        progress: ProgressCallback | None = None,
        cancel: CancelToken | None = None,
    ) -> FramesRun:
        """The pipeline on a dataset's frames (each pipeline takes the frames its way: one
        frame, the frames stitched, the frames with the arm's reach at the last one);
        ``reachable`` is the arm's reach in the last frame's camera frame, where the pipeline
        uses it. The result is in the first frame's camera frame."""
        return self.on_frames(
            frames, params, up=up, reachable=reachable, progress=progress, cancel=cancel
        )


def stitched_frames(frames: Frames, cancel: CancelToken | None = None) -> tuple[PointCloud, float]:
    """The frames stitched by ICP from their odometry, in the first frame; and the seconds
    it took (pipeline B's input from a dataset)."""
    import time

    from pipeline.frontend.stitch import stitch_clouds

    t0 = time.perf_counter()
    cloud = stitch_clouds(frames.clouds, frames.odometry, cancel=cancel).cloud
    return cloud, time.perf_counter() - t0


# Each pipeline's runs. A: one seeded run (a server's run repeats); ``up`` default world +z.
def cylinder_on_cloud(
    cloud: PointCloud,
    params: Any,
    *,
    up: Vec3 | None,
    viewpoints: NDArray[np.float64] | None,
    progress: ProgressCallback | None,
    cancel: CancelToken | None,
) -> DetectionResult:
    """Pipeline A on one cloud (seed 0), ``up`` by default world +z."""
    from pipeline.cloud import WORLD_UP
    from pipeline.cylinder.detect import detect_cylinders

    found = detect_cylinders(
        cloud, up=up or WORLD_UP, params=params, seed=0, progress=progress, cancel=cancel
    )
    return found.result


def cylinder_on_frames(
    frames: Frames,
    params: Any,
    *,
    up: Vec3 | None,
    reachable: Reachability | None,
    progress: ProgressCallback | None,
    cancel: CancelToken | None,
) -> FramesRun:
    """Pipeline A on a dataset's first frame (the arm camera's view), ``up`` by default the
    world's +z in it."""
    result = cylinder_on_cloud(
        frames.clouds[0],
        params,
        up=up or frames.world_up,
        viewpoints=None,
        progress=progress,
        cancel=cancel,
    )
    return FramesRun(result)


def stalks_on_cloud(
    cloud: PointCloud,
    params: Any,
    *,
    up: Vec3 | None,
    viewpoints: NDArray[np.float64] | None,
    progress: ProgressCallback | None,
    cancel: CancelToken | None,
) -> DetectionResult:
    """Pipeline B on a stitched cloud; without ``up`` the ground alone decides the vertical."""
    from pipeline.stalks.detect import detect_stalks

    return detect_stalks(cloud, params, up=up, progress=progress, cancel=cancel)


def stalks_on_frames(
    frames: Frames,
    params: Any,
    *,
    up: Vec3 | None,
    reachable: Reachability | None,
    progress: ProgressCallback | None,
    cancel: CancelToken | None,
) -> FramesRun:
    """Pipeline B on a dataset's frames stitched by ICP from their odometry, ``up`` by default
    the world's +z in the first frame."""
    cloud, stitch_s = stitched_frames(frames, cancel)
    result = stalks_on_cloud(
        cloud, params, up=up or frames.world_up, viewpoints=None, progress=progress,
        cancel=cancel,
    )  # fmt: skip
    result.timings_s = {"stitch": stitch_s, **result.timings_s}
    return FramesRun(result, cloud)


def grasp_on_cloud(
    cloud: PointCloud,
    params: Any,
    *,
    up: Vec3 | None,
    viewpoints: NDArray[np.float64] | None,
    progress: ProgressCallback | None,
    cancel: CancelToken | None,
) -> DetectionResult:
    """Pipeline C on one cloud, ``up`` by default a level mast camera's (OpenCV axes)."""
    from pipeline.cloud import CAMERA_UP
    from pipeline.grasp.detect import detect_grasp_points

    return detect_grasp_points(
        cloud, params, up=up or CAMERA_UP, viewpoints=viewpoints, progress=progress,
        cancel=cancel,
    )  # fmt: skip


def grasp_on_frames(
    frames: Frames,
    params: Any,
    *,
    up: Vec3 | None,
    reachable: Reachability | None,
    progress: ProgressCallback | None,
    cancel: CancelToken | None,
) -> FramesRun:
    """Pipeline C on a dataset's frames: stitched its own way, the arm's reach at the last
    frame (where the robot stopped), ``up`` by default from the first odometry pose. The cloud
    kept is the frames placed by their odometry."""
    import numpy as np

    from pipeline.cloud import PointCloud
    from pipeline.grasp.detect import detect_grasp_points_in_frames

    result = detect_grasp_points_in_frames(
        frames.clouds,
        frames.odometry,
        params,
        up=up,
        reachable=reachable,
        reach_frame=-1,
        progress=progress,
        cancel=cancel,
    )
    inv0 = np.linalg.inv(frames.odometry[0])
    placed = PointCloud.concatenate(
        [c.transformed(inv0 @ o) for c, o in zip(frames.clouds, frames.odometry, strict=True)]
    )
    return FramesRun(result, placed)


STALK_COMMON_FIELDS = (
    "cone_angle_rad",
    "inlier_m",
    "min_inliers",
    "base_slices",
    "msac",
    "best_first",
    "refit_line",
    "region_height",
    "slices.centroid",
)
STALK_THRESHOLD_FIELDS = {
    "absolute": ("slices.alpha", "slices.beta"),
    "density": ("slices.alpha_strips", "slices.beta_strips"),
    "cloud_size": ("slices.noise_factor", "slices.hotspot_factor"),
}
CYLINDER_FIELDS = (
    "max_axis_angle_rad",
    "inlier_distance_m",
    "vote_radius_m",
    "inlier_normal_angle_rad",
    "min_arc_rad",
    "min_inliers",
)
GRASP_FIELDS = (
    "max_normal_up",
    "neighbor_radius_m",
    "hotspot_factor",
    "noise_factor",
    "group_link_m",
    "group_cone_rad",
    "min_group_size",
    "min_neighbors",
    "brightness_factor",
)


def stalk_fields(start: Any) -> list[str]:
    """Pipeline B's searched fields: the thresholds of the start's threshold mode, the line
    search and the cheap switches (:mod:`server.services.tuning.space` says why)."""
    return [*STALK_THRESHOLD_FIELDS[start.slices.threshold_mode], *STALK_COMMON_FIELDS]


def _switched_on(start: Any, fields: tuple[str, ...]) -> list[str]:
    # A field switched off in the start (None) has no range; it stays as it is.
    return [f for f in fields if getattr(start, f) is not None]


def cylinder_fields(start: Any) -> list[str]:
    """Pipeline A's searched fields: the RANSAC tolerances and the inliers a cylinder needs."""
    return _switched_on(start, CYLINDER_FIELDS)


def grasp_fields(start: Any) -> list[str]:
    """Pipeline C's searched fields: the pruning, histogram factors, grouping, neighbours."""
    return _switched_on(start, GRASP_FIELDS)


GRASP_METRICS = ("grasp_f1", "grasp_precision", "grasp_coverage")
"""Pipeline C's metrics: the harmonic mean of its grasp points' precision and coverage (the
share of labelled stalks with a correct point), or either of them."""

PIPELINES: dict[str, Pipeline] = {
    p.name: p
    for p in (
        Pipeline(
            name="cylinder",
            description="A: cylinder RANSAC on an arm-camera cloud (thesis ch. 5, Table 5.1)",
            command_help="Pipeline A (thesis ch. 5): find stalks as cylinders and pick the one "
            "to grasp.",
            params="pipeline.cylinder.params:CylinderParams",
            sets="pipeline.cylinder.params:PARAMETER_SETS",
            default_set="default",
            on_cloud=cylinder_on_cloud,
            on_frames=cylinder_on_frames,
            metrics=("f1",),
            reference_sets=("default",),
            tune_fields=cylinder_fields,
            twin_profile="duo3d",
        ),
        Pipeline(
            name="stalks",
            description="B: stalks in a stitched cloud (thesis ch. 6, Algorithm 2, Table 6.1)",
            command_help="Find the stalks of a stitched cloud; print a summary, write the "
            "result JSON.",
            params="pipeline.stalks.params:StalkParams",
            sets="pipeline.stalks.params:PARAMETER_SETS",
            default_set="default",
            on_cloud=stalks_on_cloud,
            on_frames=stalks_on_frames,
            metrics=("f1",),
            reference_sets=("published", "default"),
            tune_fields=stalk_fields,
            # A stalk line has at most one centroid a slice, and a base needs a slice above.
            tune_caps={
                "min_inliers": ("slices.n_slices", 0),
                "base_slices": ("slices.n_slices", -1),
            },
            # Far-row stalks seen through the gaps are optional (pipeline.stalks.bench).
            truth_rule="pipeline.stalks.bench:scored_truth",
            twin_profile="flash",
        ),
        Pipeline(
            name="grasp",
            description="C: grasp points in mast-camera frames (thesis ch. 7, Table 7.1)",
            command_help="Grasp points of a mast-camera cloud (or stitched frames), as result "
            "JSON.",
            params="pipeline.grasp.params:GraspParams",
            sets="pipeline.grasp.params:PARAMETER_SETS",
            default_set="tuned",
            on_cloud=grasp_on_cloud,
            on_frames=grasp_on_frames,
            metrics=GRASP_METRICS,
            reference_sets=("thesis", "tuned"),
            tune_fields=grasp_fields,
            twin_profile="s7",
        ),
    )
}
"""Every pipeline, by name."""


def pipeline_named(name: str) -> Pipeline:
    """The entry of ``name``; an unknown name is a user error listing the known ones."""
    if name not in PIPELINES:
        raise StalkbotError(f"unknown pipeline {name!r}; use one of {', '.join(PIPELINES)}")
    return PIPELINES[name]


class PipelineChoice(BaseModel):
    """What :func:`with_params` adds to a request: a pipeline, one of its named sets
    (``preset``) and ``params`` over that set's top-level fields. Before the model validates,
    the set's values are put under the request's ``params``, so the parameter model validates
    the merged values once (a bad field is named as ``params.<field>``)."""

    pipeline: str
    preset: str | None = Field(None, description="named parameter set (default: the CLI's)")
    params: Any = None

    @model_validator(mode="before")
    @classmethod
    def _preset_under_params(cls, data: Any) -> Any:
        if not isinstance(data, dict) or data.get("pipeline") not in PIPELINES:
            return data
        entry = PIPELINES[data["pipeline"]]
        name = data.get("preset")
        given = data.get("params", {})
        known = name is None or (isinstance(name, str) and name in entry.parameter_sets)
        if not isinstance(given, dict) or not known:
            return data  # the model says what params and preset must be (or takes a model)
        base = entry.preset(name).model_dump()
        return {**data, "params": {**base, **given}}

    def model(self) -> BaseModel:
        """The validated parameters (the pipeline's parameter model)."""
        assert isinstance(self.params, BaseModel)
        return self.params


BEYOND_THE_SCHEMA = (
    "A parameter model also checks rules across its fields that its JSON Schema cannot state "
    "(a range's low end below its high end, a threshold at most the one above it, at least "
    "one ICP stage): a request breaking one is refused with 422 naming the field."
)
"""What each request :func:`with_params` makes says of its parameters' rules."""


def with_params(base: type[PipelineChoice], name: str) -> Any:
    """``Annotated[Union[...], Field(discriminator="pipeline")]`` of one subclass of ``base``
    per pipeline, named ``<Pipeline><name>`` (e.g. ``CylinderRunCreate``), with ``pipeline``
    that pipeline's name, ``preset`` one of its sets and ``params`` its model."""
    doc = f"{inspect.cleandoc(base.__doc__ or '')}\n\n{BEYOND_THE_SCHEMA}"
    variants = []
    for entry in PIPELINES.values():
        sets = tuple(entry.parameter_sets)
        variants.append(
            create_model(
                f"{entry.name.capitalize()}{name}",
                __base__=base,
                __module__=base.__module__,
                __doc__=doc,
                pipeline=(Literal[entry.name], ...),  # type: ignore[valid-type]
                preset=(
                    Literal[sets] | None,  # type: ignore[valid-type]
                    Field(None, description=f"named parameter set (default: {entry.default_set})"),
                ),
                params=(
                    # a request's params read as strictly as their schema (pipeline.strict)
                    Annotated[entry.params_model, StrictJson()],
                    Field(
                        default_factory=lambda e=entry: e.preset(None),
                        description="over the named set's values (top-level fields)",
                    ),
                ),
            )
        )
    return Annotated[Union[tuple(variants)], Field(discriminator="pipeline")]  # noqa: UP007
