"""The robot routes' request and response models (the state, acknowledgements, the loop's
health and the motions' requests), shared by :mod:`server.api.robot`, its fast path and the
field routes."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field, model_validator

from server.api.schemas import Finite, Id, Index, Integer, Vec3, given


class LoopHealth(BaseModel):
    """The controller's loop: periods (ms) at the 50th and 99th percentiles and the longest,
    over ``ticks`` periods since it started; how late the 99th percentile of wakes came (ms);
    ``missed`` deadlines (a period that started more than 1 ms late), ``skipped`` periods, and
    whether the loop runs at real-time priority."""

    ticks: int
    period_p50_ms: float
    period_p99_ms: float
    period_max_ms: float
    late_p99_ms: float
    missed: int
    skipped: int
    realtime_priority: bool


class ControllerLink(BaseModel):
    """The controller process: ``alive``, its ``pid`` (None when it runs apart, ``external``),
    and why it was lost (``lost``)."""

    alive: bool
    pid: int | None
    external: bool
    lost: str | None


class RobotState(BaseModel):
    """The robot now: supervisor ``state`` (unconfigured, inactive, active, fault, estopped)
    with the fault or e-stop's name and what it said, what motion runs, joints ``q`` (stage
    height m, shoulder rad, elbow rad; None without feedback) and their rates, the platform's
    pose along the row (m, rad), the plunger's travel (m), the needle force (N), whether
    something is gripped, the field it stands in, the operator heartbeat's age (s), the
    loop's health, the controller process, the robot events still waiting for the store
    (``log_backlog``) and why (``log_error``), whether the safety path runs, and the
    snapshot's time (UNIX s)."""

    state: str
    fault: str | None
    fault_detail: str = ""
    busy: str | None
    q: list[float | None]
    qd: list[float | None]
    x_m: float
    y_m: float
    z_m: float = 0.0
    yaw_rad: float
    plunger_m: float | None
    force_n: float | None
    gripping: bool | None
    field_dataset_id: int | None
    heartbeat_age_s: float
    loop: LoopHealth | None = None
    backend: str = "sim"
    controller: ControllerLink | None = None
    log_backlog: int = 0
    log_error: str | None = None
    safety_path: bool = True
    t: float


class Ack(BaseModel):
    ok: bool = True
    state: str


class EstopAck(Ack):
    """The e-stop latched in the controller (``latched``; False only when the controller is
    not running, and then nothing moves) at ``latched_at_s`` (the machine's monotonic clock, s;
    a client on the same machine measures the latency with it); ``log_pending``: its entry in
    the event log still waits for the store."""

    latched: bool
    latched_at_s: float | None = None
    log_pending: bool = False


class LoopHistograms(BaseModel):
    """The controller loop's distribution since it started: ``bin_ms`` wide bins, the counts
    of the non-empty ones by bin index (``periods``: time between wakes; ``lateness``: how late
    each wake came after its deadline), missed deadlines, skipped periods, the longest period."""

    bin_ms: float
    periods: dict[str, int]
    lateness: dict[str, int]
    missed: int
    skipped: int
    max_period_ms: float


class MoveRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    x: Finite = Field(description="position along the row to drive to, metres (world x)")
    plot_id: Id | None = Field(None, description="the plot the robot is in (for readings)")


class JogRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    joint: Integer = Field(
        ge=0, le=2, description="0 the stage (m), 1 the shoulder, 2 the elbow (rad)"
    )
    delta: Finite = Field(ge=-0.5, le=0.5, description="how far: m for the stage, rad otherwise")


MEASURE_ONE_OF = [
    given("target", absent=("run_id", "grasp_index", "label_id")),
    given("run_id", "grasp_index", absent=("target", "label_id")),
    given("label_id", absent=("target", "run_id", "grasp_index")),
]
"""The request's rule in JSON Schema (its validator's, for a client to read)."""


class MeasureRequest(BaseModel):
    """One of: ``target`` (robot frame, metres), ``run_id`` with ``grasp_index``, or
    ``label_id``."""

    model_config = ConfigDict(extra="forbid", json_schema_extra={"oneOf": MEASURE_ONE_OF})

    target: Vec3 | None = None
    run_id: Id | None = None
    grasp_index: Index | None = None
    label_id: Id | None = None
    plot_id: Id | None = None

    @model_validator(mode="after")
    def _one(self) -> MeasureRequest:
        given = [self.target is not None, self.run_id is not None, self.label_id is not None]
        if sum(given) != 1:
            raise ValueError("give one of target, run_id (with grasp_index) or label_id")
        if (self.run_id is None) != (self.grasp_index is None):
            raise ValueError("run_id and grasp_index go together")
        return self


class SafetyPath(BaseModel):
    """Where the safety path listens (the e-stop and the heartbeat in a process of their own,
    :mod:`server.safety.gateway`): ``url`` on the host the client reached the API by, None
    while it is not running (an operator's reset starts it again)."""

    url: str | None
    alive: bool
