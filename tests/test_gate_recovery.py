"""Recovery after a joint limit (issue 15.7): ``TrajectoryGate.check_recovery`` brings a joint the arm
holds beyond the gate's position margin back inside, on the simulated arm. ``check`` refuses every
move that starts there, so without it such a station has no way back."""

from __future__ import annotations

import math

import numpy as np
import pytest

from woundscan.core.trajectory import JointTrajectory
from woundscan.drivers.kinova.pb import arm_pb2 as pb
from woundscan.mocks.arm_sim import GEN3_POSITION_LIMIT_RAD, ArmSimConfig, SimGen3Backend
from woundscan.safety.gate import RECOVERY_RULES, RULES, GateRejection

DEG = math.pi / 180
HOME = np.array([0.0, 15 * DEG, math.pi, -130 * DEG, 0.0, 55 * DEG, math.pi / 2])
J6 = 5


def quintic(q0, q1, T, dt=0.01) -> JointTrajectory:
    n = int(round(T / dt))
    t = np.linspace(0.0, T, n + 1)
    s = t / T
    p = 10 * s**3 - 15 * s**4 + 6 * s**5
    v = (30 * s**2 - 60 * s**3 + 30 * s**4) / T
    a = (60 * s - 180 * s**2 + 120 * s**3) / T**2
    d = np.asarray(q1, float) - np.asarray(q0, float)
    return JointTrajectory(t, np.asarray(q0, float) + np.outer(p, d), np.outer(v, d), np.outer(a, d))


def _reject(fn, *a, **kw) -> GateRejection:
    with pytest.raises(GateRejection) as e:
        fn(*a, **kw)
    return e.value


def test_recovery_rules_are_the_gate_rules_with_joint_position_relaxed():
    names = [r.name for r in RULES]
    i = names.index("joint_position")
    expect = names[:i] + ["recovery_joint_position", "recovery_speed"] + names[i + 1:]
    assert [r.name for r in RECOVERY_RULES] == expect  # speed, workspace, keep-out, standoff, collision still apply


def test_recovery_from_beyond_the_margin_on_the_simulated_arm(gate):
    lo, hi = gate._limits()[:2]
    # J6 held 0.6° beyond the gate's margin, still inside the arm's own limit (the sim accepts it there)
    q_out = HOME.copy()
    q_out[J6] = hi[J6] + 0.6 * DEG
    assert q_out[J6] < GEN3_POSITION_LIMIT_RAD[J6]
    sim = SimGen3Backend(ArmSimConfig(initial_positions_rad=list(q_out)), seed=7, threaded=False)
    measured = sim.read_state().q
    assert measured[J6] > hi[J6]
    inward = measured.copy()
    inward[J6] = hi[J6] - 2 * DEG

    # the problem: an ordinary move back is refused because it starts beyond the margin
    assert _reject(gate.check, quintic(measured, inward, 3.0), measured).rule == "joint_position"
    # without the enabling device held: refused before any rule runs
    e = _reject(gate.check_recovery, quintic(measured, inward, 3.0), measured, enabling_held=False)
    assert e.rule == "recovery_enabling" and "enabling device" in str(e)
    # further out: refused at the first outward sample
    out = measured.copy()
    out[J6] += 0.5 * DEG
    e = _reject(gate.check_recovery, quintic(measured, out, 2.0), measured, enabling_held=True)
    assert e.rule == "recovery_joint_position" and e.values["joint"] == J6 + 1 and "outward" in str(e)
    # in and out again (ends inside, but not monotonically): refused where it turns outward
    t = np.round(np.arange(0.0, 4.0 + 1e-9, 0.01), 9)
    w, amp = 2 * math.pi / 4.0, -(measured[J6] - (hi[J6] - 1 * DEG))
    eJ = np.eye(7)[J6]
    in_out = JointTrajectory(t, measured + np.outer(amp * (1 - np.cos(w * t)) / 2, eJ),
                             np.outer(amp * w * np.sin(w * t) / 2, eJ), np.outer(amp * w * w * np.cos(w * t) / 2, eJ))
    e = _reject(gate.check_recovery, in_out, measured, enabling_held=True)
    assert e.rule == "recovery_joint_position" and e.sample_time_s == pytest.approx(2.0, abs=0.02)
    # not far enough: ends still beyond the margin
    short = measured.copy()
    short[J6] = hi[J6] + 0.2 * DEG
    e = _reject(gate.check_recovery, quintic(measured, short, 2.0), measured, enabling_held=True)
    assert e.rule == "recovery_joint_position" and "not back inside" in str(e)
    # inward but at ordinary speed: above the recovery speed (0.1 rad/s peak allowed; 2.6° in 0.5 s peaks ~0.17)
    e = _reject(gate.check_recovery, quintic(measured, inward, 0.5), measured, enabling_held=True)
    assert e.rule == "recovery_speed" and e.values["limit"] == pytest.approx(0.1)
    # another joint may not leave the margin on the way
    other = inward.copy()
    other[1] = hi[1] + 0.5 * DEG
    e = _reject(gate.check_recovery, quintic(measured, other, 30.0), measured, enabling_held=True)
    assert e.rule == "recovery_joint_position" and e.values["joint"] == 2

    # inward, slowly, enabling held: issued once, and the simulated arm executes it
    tr = gate.check_recovery(quintic(measured, inward, 3.0), measured, enabling_held=True)
    gate.verify(tr)
    ev = []
    sim.begin_trajectory(tr, ev.append)
    sim.advance(0.5 + 3.0 + 0.5)
    assert pb.ExecutionPhase.Name(ev[-1].phase) == "EXECUTION_PHASE_COMPLETED"
    q = sim.true_state()[1]
    assert lo[J6] < q[J6] < hi[J6] and abs(q[J6] - inward[J6]) < 0.5 * DEG
    # back inside, ordinary moves pass again and a recovery is no longer the way
    back = sim.read_state().q
    assert gate.check(quintic(back, back + 1 * DEG * np.eye(7)[0], 2.0), back) is not None
    assert _reject(gate.check_recovery, quintic(back, back, 1.0), back, enabling_held=True).rule == "recovery_not_needed"


def test_recovery_after_a_joint_limit_fault_on_the_simulated_arm(gate):
    """Beyond the arm's own limit (braked there by its joint-limit fault, then ClearFaults): the sim
    accepts only inward moves there, and the gate's recovery entry issues one it executes."""
    lo, hi = gate._limits()[:2]
    lim = GEN3_POSITION_LIMIT_RAD[J6]
    sim = SimGen3Backend(ArmSimConfig(initial_positions_rad=list(HOME)), seed=7, threaded=False)
    # out and back on J6 peaking 5 mrad beyond the arm's limit between two samples (as test_arm_sim):
    # validation accepts it, the supervision faults and brakes it just past the limit
    q0 = sim.true_state()[1]
    T = 4.2
    t = np.round(np.arange(0.0, T + 1e-9, 0.2), 9)
    w, amp, eJ = 2 * math.pi / T, lim + 0.005 - q0[J6], np.eye(7)[J6]
    sim.begin_trajectory(JointTrajectory(t, q0 + np.outer(amp * (1 - np.cos(w * t)) / 2, eJ),
                                         np.outer(amp * w * np.sin(w * t) / 2, eJ),
                                         np.outer(amp * w * w * np.cos(w * t) / 2, eJ)), lambda _e: None)
    while not sim.read_state().faults:
        sim.advance(0.001)
        assert sim.clock() < 0.5 + T, "no joint-limit fault"
    sim.advance(0.05)
    assert sim.read_state().faults[0].reason == "REASON_JOINT_LIMIT"
    sim.clear_faults()
    assert sim.true_state()[1][J6] > lim
    measured = sim.read_state().q
    assert measured[J6] > hi[J6]
    out = measured.copy()
    out[J6] += 0.3 * DEG
    assert _reject(gate.check_recovery, quintic(measured, out, 2.0), measured,
                   enabling_held=True).rule == "recovery_joint_position"
    inward = measured.copy()
    inward[J6] = hi[J6] - 1 * DEG
    tr = gate.check_recovery(quintic(measured, inward, 6.0), measured, enabling_held=True)
    ev = []
    sim.begin_trajectory(tr, ev.append)
    sim.advance(0.5 + 6.0 + 0.5)
    assert pb.ExecutionPhase.Name(ev[-1].phase) == "EXECUTION_PHASE_COMPLETED", [e.text for e in ev]
    assert sim.true_state()[1][J6] < hi[J6]
