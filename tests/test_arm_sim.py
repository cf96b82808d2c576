"""The simulated Gen3 backend on its own (no gRPC): servo lag, Kortex-like validation, faults, stops.

Time is advanced by the test (``threaded=False``), so these run in milliseconds and are exact.
"""

import math

import numpy as np
import pytest

from woundscan.drivers.kinova.pb import arm_pb2 as pb
from woundscan.mocks.pb import sim_truth_pb2 as sim_pb
from woundscan.drivers.kinova.server import BackendRejected
from woundscan.core.trajectory import JointTrajectory
from woundscan.mocks.arm_sim import GEN3_HOME_RAD, ArmSimConfig, SimGen3Backend

DEG = math.pi / 180


def quintic(q0, q1, T, dt=0.001) -> JointTrajectory:
    n = int(round(T / dt))
    t = np.linspace(0.0, T, n + 1)
    s = t / T
    p = 10 * s**3 - 15 * s**4 + 6 * s**5
    v = (30 * s**2 - 60 * s**3 + 30 * s**4) / T
    a = (60 * s - 180 * s**2 + 120 * s**3) / T**2
    d = np.asarray(q1, float) - np.asarray(q0, float)
    return JointTrajectory(t, np.asarray(q0, float) + np.outer(p, d), np.outer(v, d), np.outer(a, d))


DELTA = np.array([0.3, -0.2, 0.1, 0.25, -0.3, 0.2, 0.4])


def phases(events):
    return [pb.ExecutionPhase.Name(e.phase) for e in events if e.phase != pb.EXECUTION_PHASE_PROGRESS]


@pytest.fixture
def sim():
    return SimGen3Backend(ArmSimConfig(), seed=7, threaded=False)


def test_move_completes_with_lag_and_settles_on_target(sim):
    q0 = sim.true_state()[1]
    q1 = q0 + DELTA
    ev = []
    sim.begin_trajectory(quintic(q0, q1, 1.5), ev.append)
    assert sim.read_state().arm_state == "ARM_STATE_PREPROCESSING"
    sim.advance(0.45)  # still preprocessing (0.5 s default)
    assert phases(ev) == []
    # at peak speed the servo trails the command by lag × speed (critically damped, no feed-forward)
    sim.advance(0.05 + 0.75)
    t, q, dq, _, r = sim.true_state()
    lag = np.abs(r - q) / np.maximum(np.abs(dq), 1e-9)
    assert np.allclose(lag[np.abs(dq) > 0.1], 0.015, rtol=0.15)
    sim.advance(1.5)
    assert phases(ev) == ["EXECUTION_PHASE_PREPROCESS_END", "EXECUTION_PHASE_STARTED", "EXECUTION_PHASE_COMPLETED"]
    done = ev[-1]
    assert done.max_following_error_rad == pytest.approx(0.015 * 1.875 * 0.4 / 1.5, rel=0.1)
    _, q, dq, state, _ = sim.true_state()
    assert np.max(np.abs(q - q1)) < 0.1 * DEG and np.max(np.abs(dq)) < 1e-3
    assert state == pb.ARM_STATE_READY


def test_measured_state_is_noisy_and_seeded_true_state_is_not():
    a = SimGen3Backend(seed=5, threaded=False)
    b = SimGen3Backend(seed=5, threaded=False)
    c = SimGen3Backend(seed=6, threaded=False)
    qa, qb, qc = a.read_state().q, b.read_state().q, c.read_state().q
    assert np.array_equal(qa, qb) and not np.array_equal(qa, qc)
    true = a.true_state()[1]
    np.testing.assert_array_equal(true, np.array(GEN3_HOME_RAD))
    noise = np.array([a.read_state().q - true for _ in range(300)])
    assert 0.5e-4 < noise.std() < 2e-4


@pytest.mark.parametrize("case, reason", [
    ("fast", "REASON_INVALID_JOINT_SPEED"),
    ("jerky", "REASON_INVALID_JOINT_ACCELERATION"),
    ("offstart", "REASON_CONTROL_WRONG_STARTING_POINT"),
    ("limit", "REASON_JOINT_LIMIT"),
    ("dof", "REASON_INVALID_TRAJECTORY"),
])
def test_validation_rejects_like_kortex(sim, case, reason):
    q0 = sim.true_state()[1]
    if case == "fast":  # 1 rad in 0.8 s on J5: peak 2.3 rad/s > 1.2218
        tr = quintic(q0, q0 + np.eye(7)[4], 0.8)
    elif case == "jerky":  # 0.05 rad in 0.15 s: slow but ~13 rad/s² peak
        tr = quintic(q0, q0 + 0.05 * np.eye(7)[1], 0.15)
    elif case == "offstart":
        tr = quintic(q0 + 2 * DEG * np.eye(7)[2], q0 + DELTA, 2.0)
    elif case == "limit":  # J2 from 15° to 135° (limit 128.9°), slowly
        tr = quintic(q0, q0 + 120 * DEG * np.eye(7)[1], 6.0)
    else:
        tr = quintic(q0[:6], q0[:6] + 0.1, 2.0)
    with pytest.raises(BackendRejected) as e:
        sim.begin_trajectory(tr, lambda ev: None)
    assert pb.ReasonCode.Name(e.value.reason) == reason
    assert sim.read_state().arm_state == "ARM_STATE_READY" and not sim.is_executing()


def test_controlled_stop_decelerates_within_limits(sim):
    q0 = sim.true_state()[1]
    ev = []
    sim.begin_trajectory(quintic(q0, q0 + DELTA, 1.5), ev.append)
    sim.advance(0.5 + 0.75)
    v0 = np.abs(sim.true_state()[2])
    assert v0.max() > 0.4
    sim.stop()
    t_stop = sim.clock()
    prev = sim.true_state()[2]
    peak_decel = np.zeros(7)
    while np.any(np.abs(sim.true_state()[2]) >= 0.01):
        sim.advance(0.001)
        dq = sim.true_state()[2]
        peak_decel = np.maximum(peak_decel, np.abs(dq - prev) / 0.001)
        prev = dq
        assert sim.clock() - t_stop < 0.5
    stop_time = sim.clock() - t_stop
    # v / a_max plus the servo's settling, not an instant halt and not a coast
    assert 0.05 < stop_time < np.max(v0 / sim.info().acceleration_max_rad_s2) + 0.08
    assert np.all(peak_decel <= sim.info().acceleration_max_rad_s2 * 1.1)
    sim.advance(0.2)
    assert phases(ev)[-1] == "EXECUTION_PHASE_ABORTED" and pb.ReasonCode.Name(ev[-1].reason) == "REASON_STOPPED"
    assert sim.true_state()[3] == pb.ARM_STATE_READY


def test_blocked_joint_faults_on_following_error_and_latches(sim):
    q0 = sim.true_state()[1]
    ev = []
    sim.begin_trajectory(quintic(q0, q0 + DELTA, 1.5), ev.append)
    sim.inject(sim_pb.INJECTED_FAULT_BLOCK_JOINT, 2, 0.0)
    sim.advance(0.5)
    while not sim.read_state().warnings:  # 3° warning first, arm still moving
        sim.advance(0.002)
        assert sim.clock() < 2.0
    assert sim.read_state().warnings[0].joint == 2 and sim.read_state().arm_state == "ARM_STATE_MOVING"
    sim.advance(1.0)
    assert pb.ReasonCode.Name(ev[-1].reason) == "REASON_FOLLOWING_ERROR" and "J3" in ev[-1].text
    assert 5 * DEG <= ev[-1].max_following_error_rad < 6 * DEG
    s = sim.read_state()
    assert s.arm_state == "ARM_STATE_IN_FAULT" and s.faults[0].joint == 2
    assert np.all(sim.true_state()[2] == 0.0)
    with pytest.raises(BackendRejected, match="in fault") as e:
        sim.begin_trajectory(quintic(q0, q0, 1.0), ev.append)
    assert e.value.reason == pb.REASON_ROBOT_IN_FAULT
    sim.clear_faults()
    assert sim.read_state().arm_state == "ARM_STATE_READY" and sim.read_state().faults == ()


def test_emergency_stop_brakes_and_latches_until_clear_faults(sim):
    q0 = sim.true_state()[1]
    ev = []
    sim.begin_trajectory(quintic(q0, q0 + DELTA, 1.5), ev.append)
    sim.advance(1.2)
    sim.emergency_stop()
    sim.advance(0.05)  # 25 rad/s² brakes: 0.5 rad/s is gone in 20 ms
    assert np.all(sim.true_state()[2] == 0.0)
    assert pb.ReasonCode.Name(ev[-1].reason) == "REASON_EMERGENCY_STOP"
    sim.advance(1.0)
    assert sim.read_state().arm_state == "ARM_STATE_EMERGENCY_STOPPED"
    q = sim.true_state()[1]
    with pytest.raises(BackendRejected) as e:
        sim.begin_trajectory(quintic(q, q + 0.01, 1.0), ev.append)
    assert e.value.reason == pb.REASON_EMERGENCY_STOP
    sim.clear_faults()
    sim.begin_trajectory(quintic(sim.read_state().q, q + 0.05, 1.0), ev.append)
    sim.advance(2.0)
    assert phases(ev)[-1] == "EXECUTION_PHASE_COMPLETED"


def test_actuator_fault_and_state_stall_injection(sim):
    sim.inject(sim_pb.INJECTED_FAULT_STALL_STATE, 0, 0.2)
    assert sim.read_state() is None
    sim.advance(0.21)
    assert sim.read_state() is not None
    sim.inject(sim_pb.INJECTED_FAULT_ACTUATOR, 5, 0.0)
    sim.advance(0.01)
    s = sim.read_state()
    assert s.arm_state == "ARM_STATE_IN_FAULT"
    assert s.faults[0].reason == "REASON_ACTUATOR_FAULT" and s.faults[0].joint == 5
    with pytest.raises(BackendRejected):
        sim.inject(sim_pb.INJECTED_FAULT_BLOCK_JOINT, 9, 0.0)


def test_stop_during_preprocessing_aborts_at_once(sim):
    q0 = sim.true_state()[1]
    ev = []
    sim.begin_trajectory(quintic(q0, q0 + DELTA, 1.5), ev.append)
    sim.advance(0.2)
    sim.stop()
    assert phases(ev) == ["EXECUTION_PHASE_ABORTED"] and ev[0].reason == pb.REASON_STOPPED
    assert not sim.is_executing() and sim.read_state().arm_state == "ARM_STATE_READY"


def test_a_stopped_arm_holds_where_it_is_when_an_obstructed_joint_is_freed(sim):
    """Stop while a joint lags (obstructed, below the fault threshold): once the obstruction goes
    away the joint stays where it stopped instead of springing to its old reference."""
    q0 = sim.true_state()[1]
    ev = []
    sim.begin_trajectory(quintic(q0, q0 + DELTA, 1.5), ev.append)
    sim.inject(sim_pb.INJECTED_FAULT_BLOCK_JOINT, 2, 3.0)  # blocked for 3 s of sim time
    while not sim.read_state().warnings:  # lagging by 3°, not yet at the 5° fault
        sim.advance(0.002)
        assert sim.clock() < 2.0
    assert sim.read_state().faults == ()
    sim.stop()
    sim.advance(1.0)  # stopped while the joint is still blocked
    assert sim.read_state().arm_state == "ARM_STATE_READY"
    q_rest = sim.true_state()[1].copy()
    sim.advance(3.0)  # the block lifts
    assert np.abs(sim.true_state()[1] - q_rest).max() < 1e-6


def test_joint_limit_fault_during_motion_brakes_and_latches_until_clear_faults(sim):
    """A trajectory whose samples stay inside J6's limit but whose motion between them does not: the
    sim follows the interpolated motion (cubic Hermite through positions and velocities, as an arm
    controller interpolates), so validation accepts it and the supervision during motion must fault."""
    from woundscan.mocks.arm_sim import GEN3_POSITION_LIMIT_RAD

    j = 5
    limit = GEN3_POSITION_LIMIT_RAD[j]
    q0 = sim.true_state()[1]
    # out and back on J6 (raised cosine) peaking 5 mm·rad beyond the limit at t = 2.1 s, sampled every
    # 0.2 s so the peak falls midway between two samples (each ~6 mrad below the peak)
    T, dt = 4.2, 0.2
    t = np.round(np.arange(0.0, T + 1e-9, dt), 9)
    w, amp = 2 * math.pi / T, limit + 0.005 - q0[j]
    e = np.eye(7)[j]
    tr = JointTrajectory(t, q0 + np.outer(amp * (1 - np.cos(w * t)) / 2, e), np.outer(amp * w * np.sin(w * t) / 2, e),
                         np.outer(amp * w * w * np.cos(w * t) / 2, e))
    assert tr.q[:, j].max() < limit  # what validation sees
    ev = []
    sim.begin_trajectory(tr, ev.append)
    speed = 0.0
    while not sim.read_state().faults:
        speed = abs(sim.true_state()[2][j])
        sim.advance(0.001)
        assert sim.clock() < 0.5 + T, "no joint-limit fault during the move"
    t_fault = sim.clock()
    assert speed > 0.05  # faulted while J6 was still moving outward, not at the turn or after the move
    assert sim.read_state().arm_state == "ARM_STATE_STOPPING"  # braking first
    sim.advance(0.02)  # 25 rad/s² brakes: ~0.1 rad/s is gone in 4 ms
    assert phases(ev) == ["EXECUTION_PHASE_PREPROCESS_END", "EXECUTION_PHASE_STARTED", "EXECUTION_PHASE_ABORTED"]
    assert pb.ReasonCode.Name(ev[-1].reason) == "REASON_JOINT_LIMIT" and "J6" in ev[-1].text
    s = sim.read_state()
    assert len(s.faults) == 1 and s.faults[0].reason == "REASON_JOINT_LIMIT" and s.faults[0].joint == j
    assert not sim.is_executing()
    # the brakes hold it where it stopped: past the limit by the 1 mrad trip threshold and the few
    # ms of braking at 25 rad/s², short of the commanded 5 mrad peak
    _, q, dq, state, _ = sim.true_state()
    assert np.all(dq == 0.0) and state == pb.ARM_STATE_IN_FAULT
    assert limit + 1e-3 < q[j] < limit + 0.004
    sim.advance(1.0)  # latched: still in fault, still not moving
    _, q_later, dq, state, _ = sim.true_state()
    assert state == pb.ARM_STATE_IN_FAULT and np.all(dq == 0.0) and np.array_equal(q_later, q)
    assert sim.clock() - t_fault > 1.0
    with pytest.raises(BackendRejected) as e_info:
        sim.begin_trajectory(quintic(q, q - 0.1 * e, 1.0), ev.append)
    assert e_info.value.reason == pb.REASON_ROBOT_IN_FAULT
    sim.clear_faults()
    # cleared, still held ~1.2 mrad past the limit: READY with no fault, and only inward moves accepted
    s = sim.read_state()
    assert s.arm_state == "ARM_STATE_READY" and s.faults == ()
    assert sim.true_state()[1][j] > limit + 1e-3
    q_held = s.q
    for name, bad in (("further out", quintic(q_held, q_held + 0.01 * e, 1.0)),
                      # inward to 1° inside, then back out to where it started: its way back is refused
                      ("in and out again", JointTrajectory(
                          t, q_held + np.outer(-DEG * (1 - np.cos(w * t)) / 2, e), np.outer(-DEG * w * np.sin(w * t) / 2, e),
                          np.outer(-DEG * w * w * np.cos(w * t) / 2, e)))):
        with pytest.raises(BackendRejected) as e_info:
            sim.begin_trajectory(bad, ev.append)
        assert pb.ReasonCode.Name(e_info.value.reason) == "REASON_JOINT_LIMIT", name
        assert "J6" in e_info.value.text and "only moves back inside" in e_info.value.text, name
    assert not sim.is_executing() and sim.read_state().arm_state == "ARM_STATE_READY"
    # back to 5° inside: accepted from the held pose, the supervision does not re-fault it on the way
    target = q_held.copy()
    target[j] = limit - 5 * DEG
    ev.clear()
    sim.begin_trajectory(quintic(q_held, target, 1.5), ev.append)
    sim.advance(0.5 + 1.5 + 0.5)
    assert phases(ev) == ["EXECUTION_PHASE_PREPROCESS_END", "EXECUTION_PHASE_STARTED", "EXECUTION_PHASE_COMPLETED"]
    _, q, _, state, _ = sim.true_state()
    assert state == pb.ARM_STATE_READY and sim.read_state().faults == ()
    assert np.max(np.abs(q - target)) < 0.5 * DEG
    # inside again, the ordinary rule holds: going back out to where it was held is refused
    with pytest.raises(BackendRejected) as e_info:
        sim.begin_trajectory(quintic(sim.read_state().q, q_held, 1.5), ev.append)
    assert e_info.value.reason == pb.REASON_JOINT_LIMIT and "J6" in e_info.value.text
    assert "only moves back inside" not in e_info.value.text
