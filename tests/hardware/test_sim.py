"""The simulation behaves like the machine: motors, stage, plunger, rind, faults end safe."""

import sys
import threading

import numpy as np
import pytest

from hardware import kinematics as kin
from hardware.config import X5_MOTORS, RobotConfig
from hardware.faults import INJECTABLE_FAULTS
from hardware.sim.backend import SimRobot
from hardware.sim.models import clip_torque, manual_readings, rind_force
from hardware.sim.run import make_sim_robot, simulate_reading
from hardware.sim.stalks import LeafGeometry, upright_stalk
from hardware.supervisor import State
from pipeline.errors import StalkbotError

TARGET = np.array([0.1, 0.38, 0.6])


def test_motor_model_is_appendix_a_line() -> None:
    m = X5_MOTORS["X5-4"]
    tau, w_m = m.continuous_torque_nm, m.no_load_speed_rad_s
    assert np.isclose(w_m, 32 * 2 * np.pi / 60)
    assert clip_torque(100.0, 0.0, tau, w_m) == tau  # stall: full torque
    assert np.isclose(clip_torque(100.0, w_m / 2, tau, w_m), tau / 2)  # tau_m - tau_m/w_m w
    assert clip_torque(100.0, w_m, tau, w_m) == 0.0  # no-load speed: nothing left
    assert clip_torque(-100.0, w_m / 2, tau, w_m) == -tau  # braking capped at tau_m


def test_joint_reaches_at_most_no_load_speed_and_stage_respects_m75_limits() -> None:
    robot, sim = make_sim_robot(RobotConfig())
    sim.joints.command(np.array([10.0, 10.0]))  # beyond any limit, straight to the modules
    sim.stage.command(5.0)
    qd_max, acc_max, prev = np.zeros(3), 0.0, 0.0
    for _ in range(100):
        robot.clock.advance(0.002)
        sim.joints.command(np.array([10.0, 10.0]))
        fb = sim.stage.feedback(0.01)
        acc_max = max(acc_max, abs(fb.velocity_m_s - prev) / 0.002)
        prev = fb.velocity_m_s
        qd_max = np.maximum(qd_max, np.abs(sim.qd))
    w_m = X5_MOTORS["X5-4"].no_load_speed_rad_s
    assert (qd_max[1:] <= w_m + 1e-9).all() and qd_max[1:].max() > 0.5 * w_m
    assert qd_max[0] <= 1.6 + 1e-9 and acc_max <= 8.0 + 1e-6


def test_plunger_travels_80_mm_in_under_a_second() -> None:
    robot, sim = make_sim_robot(RobotConfig())
    t0 = robot.clock.now()
    for _ in range(300):
        sim.plunger.command(0.1)
        robot.clock.advance(0.004)
        if sim.plunger.feedback(0.01).position_m >= 0.060 - 1e-5:  # fingers fully shut
            break
    # the fingers shut at 60 mm; the remaining stroke drives the needle: same free speed
    assert robot.clock.now() - t0 < 0.060 / 0.080 * 1.0


@pytest.mark.slow
@pytest.mark.parametrize("diameter_mm", [12.0, 22.0, 30.0])
def test_diameter_estimate_within_1_mm(diameter_mm: float) -> None:
    errors = []
    for seed in range(2):
        r = simulate_reading(TARGET, diameter_m=diameter_mm / 1000, seed=seed)
        assert r.outcome == "measured"
        errors.append(abs(r.diameter_m - diameter_mm / 1000))
    assert max(errors) <= 0.001


def test_poorly_aimed_grasp_misses() -> None:
    stalk = upright_stalk(TARGET + np.array([0.05, 0.0, 0.0]))  # 5 cm off the grasp point
    r = simulate_reading(TARGET, stalks=[stalk])
    assert r.outcome == "missed" and "nothing" in r.reason
    assert r.peak_force_n is None and r.stalk is None
    assert np.abs(r.final_state["velocities"]).max() < 0.05


def test_gripping_a_leaf_is_not_a_reading() -> None:
    x, y, z = TARGET
    leaf = LeafGeometry(((x - 0.3, y, z + 0.05), (x, y, z), (x + 0.3, y + 0.05, z - 0.1)))
    stalk = upright_stalk(TARGET + np.array([0.06, 0.0, 0.0]))  # the stalk is off the mark
    r = simulate_reading(TARGET, stalks=[stalk], leaves=[leaf])
    assert r.outcome == "missed" and "not a stalk" in r.reason
    assert r.diameter_m < 0.005 and r.peak_force_n is None and r.stalk is None
    # aimed at the stalk, the leaf nearby does not matter
    r = simulate_reading(TARGET, stalks=[upright_stalk(TARGET)], leaves=[leaf])
    assert r.outcome == "measured" and r.stalk == 0


@pytest.mark.parametrize("fault", INJECTABLE_FAULTS)
def test_each_fault_ends_in_a_safe_state(fault: str) -> None:
    robot, sim = make_sim_robot(RobotConfig(), [upright_stalk(TARGET)], fault=fault)
    from hardware.penetrometer import run_routine

    r = run_routine(robot, TARGET)
    assert r.outcome == "fault"
    assert robot.supervisor.state is State.FAULT
    assert robot.supervisor.fault_name == fault
    assert any(e["name"] == fault and e["to_state"] == "fault" for e in r.events)
    assert not sim.commands[-1][1].any()  # zero velocity commanded
    assert sim.p_target == 0.0 and sim.v_target[0] == 0.0
    assert np.abs(sim.qd).max() < 0.05  # and the machine came to rest


def test_unknown_fault_name_is_refused() -> None:
    with pytest.raises(StalkbotError, match=r"unknown fault 'gremlins'.*motor_stall"):
        make_sim_robot(RobotConfig(), fault="gremlins")


def test_rind_model_and_load_cell_resolution() -> None:
    assert rind_force(0.0, 76.0, 0.0012, False, 0.25) == 0.0
    assert np.isclose(rind_force(0.0006, 76.0, 0.0012, False, 0.25), 38.0)
    assert rind_force(0.002, 76.0, 0.0012, True, 0.25) < 0.5 * 76.0
    r = simulate_reading(TARGET, rind_strength_n=150.0, seed=4)
    f = np.asarray(r.force_trace_n)
    assert np.allclose(f / 0.25, np.round(f / 0.25))  # 0.25 N resolution
    assert np.median(np.diff(r.trace_t_s)) <= 1e-3  # sampled at >= 1 kHz
    assert r.peak_force_n == pytest.approx(150.0, rel=0.25)
    assert f.max() <= 222.0


def test_manual_readings_scatter() -> None:
    m = manual_readings(76.0, 20000, np.random.default_rng(0))
    assert m.mean() == pytest.approx(76.0, rel=0.01)
    assert m.std() / m.mean() == pytest.approx(2.32 / 17.15, rel=0.05)


def test_stopping_drives_brake_at_their_peak_torque() -> None:
    m = X5_MOTORS["X5-4"]
    tau, peak, w_m = m.continuous_torque_nm, m.peak_torque_nm, m.no_load_speed_rad_s
    assert peak > tau
    assert clip_torque(-100.0, w_m / 2, tau, w_m, peak) == -peak  # braking: the peak
    assert clip_torque(100.0, w_m / 2, tau, w_m, peak) == tau / 2  # driving: Appendix A line
    robot, sim = make_sim_robot(RobotConfig())
    for _ in range(100):  # renewed within the modules' command lifetime
        sim.joints.command(np.array([1.5, 0.0]))
        robot.clock.advance(0.004)
    assert sim.qd[1] > 1.0
    sim.joints.stop()
    robot.clock.advance(0.002)
    sim.sync()
    assert sim.braking and sim.effort[1] == pytest.approx(-peak)
    sim.joints.command(np.array([0.5, 0.0]))  # a new motion command ends the braking
    assert not sim.braking


@pytest.mark.slow
def test_estop_worst_case_stops_the_arm_within_100_ms_of_simulated_time() -> None:
    from hardware import bench

    cfg = RobotConfig()
    targets = np.vstack([bench.TARGETS_M, bench.workspace_targets(cfg, 2, seed=3)])
    trials = bench.estop_sweep(cfg, 8, targets)
    assert len(trials) == 40
    assert max(tr.zero_command_s for tr in trials) <= cfg.period_s  # within one period
    assert max(tr.joints_stop_s for tr in trials) <= 0.100  # below 1 % of the limit
    assert max(tr.joint_speed_rad_s for tr in trials) > 1.0  # e-stops while moving fast


@pytest.mark.parametrize("diameter_mm", [12.0, 30.0])
def test_vblock_centres_a_stalk_aimed_at_on_its_near_surface(diameter_mm: float) -> None:
    cfg, r = RobotConfig(), diameter_mm / 2000
    q = kin.solve(cfg.arm, cfg.stage, TARGET)
    u = kin.forward(cfg.arm, cfg.stage, q)[:2] - kin.elbow_position(cfg.arm, q)
    u /= np.linalg.norm(u)
    # the grasp point on the surface facing the robot: the axis lies r further out
    axis = TARGET + np.array([*(r * u), 0.0])
    reading = simulate_reading(TARGET, stalks=[upright_stalk(axis, 2 * r)])
    assert reading.outcome == "measured"
    assert abs(reading.diameter_m - 2 * r) <= 0.001
    # beside the stalk by more than the fingers' lateral slack: it closes on nothing
    g = cfg.gripper
    side = g.open_gap_m / 2 - r - g.capture_margin_m + 0.003
    beside = TARGET + np.array([*(side * np.array([-u[1], u[0]])), 0.0])
    reading = simulate_reading(TARGET, stalks=[upright_stalk(beside, 2 * r)])
    assert reading.outcome == "missed"
    # beyond the fingers' reach in front of the v-block: missed too
    far = TARGET + np.array([*((g.capture_depth_m + 0.005) * u), 0.0])
    assert simulate_reading(TARGET, stalks=[upright_stalk(far, 2 * r)]).outcome == "missed"


def _send_until(sim: SimRobot, done: threading.Event) -> None:
    while not done.is_set():
        sim.joints.command(np.array([0.1, -0.1]))


def test_command_log_is_a_safe_snapshot_while_a_thread_sends() -> None:
    _, sim = make_sim_robot(RobotConfig())
    for _ in range(6000):  # a full history: every new command also drops the oldest
        sim.joints.command(np.array([0.1, -0.1]))
    done = threading.Event()
    # Switching threads every microsecond, iterating the live deque fails 1 time in 6 here.
    interval = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)
    worker = threading.Thread(target=_send_until, args=(sim, done), daemon=True)
    worker.start()
    try:
        for _ in range(300):
            times = [t for t, _ in sim.command_log()]
            assert len(times) == 5000 and times == sorted(times)
    finally:
        done.set()
        worker.join(timeout=5)
        sys.setswitchinterval(interval)
    assert not worker.is_alive()
