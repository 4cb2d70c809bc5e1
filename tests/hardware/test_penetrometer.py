"""The penetrometer routine: phases, reading contents, progress/cancel, TOST vs manual."""

import numpy as np
import pytest

from hardware.config import RobotConfig
from hardware.equivalence import TostParams, compare_readings
from hardware.penetrometer import run_routine
from hardware.sim.models import manual_readings
from hardware.sim.run import make_sim_robot, simulate_reading
from hardware.sim.stalks import from_truth, upright_stalk
from hardware.supervisor import State
from pipeline.errors import Cancelled
from pipeline.evaluate import Truth, TruthStalk
from pipeline.progress import CancelToken

TARGET = np.array([0.1, 0.38, 0.6])
PHASES = ["hold", "stage", "align", "approach", "close", "needle", "retract", "open",
          "retreat", "home"]  # fmt: skip


def test_full_routine_reading() -> None:
    seen: list[tuple[float, str]] = []
    robot, _ = make_sim_robot(RobotConfig(), [upright_stalk(TARGET)], seed=2)
    r = run_routine(robot, TARGET, progress=lambda f, m: seen.append((f, m)))
    assert r.outcome == "measured"
    assert [p["name"] for p in r.phases] == PHASES
    ends = [(p["t_start"], p["t_end"]) for p in r.phases]
    assert all(a <= b for a, b in ends) and all(
        ends[i][1] <= ends[i + 1][0] + 1e-9 for i in range(9)
    )
    assert r.time_to_target_s is not None and r.time_to_target_s <= 2.5
    assert abs(r.diameter_m - 0.022) <= 0.001
    assert r.peak_force_n == pytest.approx(76.3, rel=0.25)
    assert len(r.force_trace_n) == len(r.trace_t_s) > 100
    assert max(r.force_trace_n) == r.peak_force_n
    assert np.allclose(r.arm_pose[0], 0.6)
    assert np.abs(r.final_state["velocities"]).max() < 0.05
    assert robot.supervisor.state is State.INACTIVE
    # progress (clamped to [0, 1] by pipeline.progress.report) only goes forward, from the
    # first segment's start to 1 at the outcome, through the gripper's steps
    fractions = [f for f, _ in seen]
    assert fractions == sorted(fractions) and fractions[0] == 0.0 and seen[-1] == (1.0, "measured")
    assert {"close", "needle"} <= {m for _, m in seen}
    assert set(r.summary()) == {"outcome", "time_s", "diameter_m", "peak_force_n", "phases",
                                "events", "final_state"}  # fmt: skip


def test_the_reading_keeps_the_joint_states_of_every_control_period() -> None:
    cfg = RobotConfig()
    robot, _ = make_sim_robot(cfg, [upright_stalk(TARGET)], seed=2)
    r = run_routine(robot, TARGET)
    t, q = np.array(r.joint_t_s), np.array(r.joint_q)
    assert q.shape == (len(t), 3) and len(t) > 100
    assert np.all(np.diff(t) > 0) and np.isfinite(q).all()
    assert np.median(np.diff(t)) == pytest.approx(cfg.period_s, rel=0.05)
    # on the force trace's clock, and spanning it (the needle moves mid-routine)
    assert t[0] < r.trace_t_s[0] and r.trace_t_s[-1] < t[-1]
    # the arm stood at its grasp pose while the needle was in the stalk
    during = (t >= r.trace_t_s[0]) & (t <= r.trace_t_s[-1])
    assert np.allclose(q[during], r.arm_pose, atol=5e-3)
    assert robot.stop_joint_recording()[0].size == 0  # recording stopped with the routine


def test_cancel_stops_the_robot() -> None:
    token = CancelToken()
    robot, sim = make_sim_robot(RobotConfig(), [upright_stalk(TARGET)])

    def progress(frac: float, msg: str) -> None:
        if msg == "align" and frac > 0.25:
            token.cancel()

    with pytest.raises(Cancelled):
        run_routine(robot, TARGET, progress=progress, cancel=token)
    assert robot.supervisor.state is State.INACTIVE
    assert not sim.commands[-1][1].any()


def test_twin_truth_adapter_places_stalks_in_the_robot_frame() -> None:
    truth = Truth(stalks=[
        TruthStalk(id=1, base=(5.1, 2.38, 0.0), top=(5.1, 2.38, 2.0), radius=0.012,
                   rind_strength_n=90.0),
        TruthStalk(id=2, base=(5.6, 2.38, 0.0), top=(5.6, 2.38, 2.0), radius=0.010),
    ])  # fmt: skip
    T_robot_world = np.eye(4)
    T_robot_world[:3, 3] = (-5.0, -2.0, 0.0)  # the robot stands at (5, 2) in the world
    stalks = from_truth(truth.stalks, T_robot_world)
    assert np.allclose(stalks[0].base, (0.1, 0.38, 0.0)) and np.allclose(
        stalks[0].top[:2], (0.1, 0.38)
    )
    assert (stalks[0].radius_m, stalks[0].rind_strength_n) == (0.012, 90.0)
    assert stalks[1].rind_strength_n == pytest.approx(76.3)
    r = simulate_reading(TARGET, stalks=stalks, seed=1)
    assert r.outcome == "measured" and r.stalk == 0
    assert abs(r.diameter_m - 0.024) <= 0.001


@pytest.mark.slow
def test_simulated_automated_readings_are_equivalent_to_manual_ones() -> None:
    rng = np.random.default_rng(11)
    strengths = rng.normal(76.3, 10.0, 24)
    auto, manual = [], []
    for i, s in enumerate(strengths):
        r = simulate_reading(TARGET, rind_strength_n=float(s), seed=100 + i)
        assert r.outcome == "measured"
        auto.append(r.peak_force_n)
        manual.append(manual_readings(float(s), 6, rng))
    result = compare_readings(auto, manual, TostParams(margin_fraction=0.15))
    assert result.equivalent, result


def test_two_routines_on_one_robot_report_their_own_phases_and_events() -> None:
    robot, _ = make_sim_robot(RobotConfig(), [upright_stalk(TARGET)])
    first = run_routine(robot, TARGET)
    second = run_routine(robot, TARGET)
    assert [p["name"] for p in second.phases] == PHASES
    assert [e["name"] for e in second.events] == ["activate", "deactivate"]
    assert second.phases[0]["t_start"] == 0.0 and first.outcome == second.outcome == "measured"


@pytest.mark.slow
def test_time_to_target_within_2_5_s_over_random_stalk_targets() -> None:
    from hardware import bench

    cfg = RobotConfig()
    targets = bench.workspace_targets(cfg, 6, seed=11)
    assert (np.abs(targets[:, 1]) > cfg.trajectory.corridor_half_width_m).all()
    times = bench.time_to_target(cfg, targets)
    assert max(times) <= 2.5, times


def test_a_fault_after_a_miss_reports_the_fault_not_the_miss() -> None:
    from hardware.sim.backend import SimParams

    # where the fingers close on nothing (no stalk at the target) and the routine goes back
    robot, _ = make_sim_robot(RobotConfig(), [])
    miss = run_routine(robot, TARGET)
    assert miss.outcome == "missed" and miss.reason == "the fingers closed on nothing"
    back = next(p for p in miss.phases if p["name"] == "retreat")
    at = float(back["t_start"] + back["t_end"]) / 2.0  # on the way back
    robot, _ = make_sim_robot(
        RobotConfig(), [], fault="encoder_dropout", params=SimParams(fault_at_s=at)
    )
    r = run_routine(robot, TARGET)
    assert r.outcome == "fault", r.reason
    assert r.reason.startswith("encoder_dropout: non-finite feedback"), r.reason
