"""Names of the faults the supervisor raises and the simulation can inject."""

from __future__ import annotations

from pipeline.errors import StalkbotError

INJECTABLE_FAULTS: tuple[str, ...] = (
    "encoder_dropout",
    "comm_timeout",
    "motor_stall",
    "loadcell_saturation",
    "vblock_stuck",
)
"""Faults the simulation backend can inject (issue 7); each ends in the supervisor's fault
state with an event of the same name."""

SUPERVISOR_FAULTS: tuple[str, ...] = (
    *INJECTABLE_FAULTS,
    "joint_limit",
    "velocity_limit",
    "effort_limit",
    "needle_overforce",
    "heartbeat_timeout",
    "gripper_timeout",
    "link_lost",
)


def check_fault_name(name: str) -> str:
    """Return ``name`` if it is an injectable fault, else raise with the list of valid names."""
    if name not in INJECTABLE_FAULTS:
        raise StalkbotError(f"unknown fault {name!r}: choose one of {', '.join(INJECTABLE_FAULTS)}")
    return name
