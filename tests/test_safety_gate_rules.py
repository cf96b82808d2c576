"""The gate's joint-space rules, each alone against an independent oracle (hypothesis).

The whole gate keeps its 10 000-example oracle test (test_safety_gate_property.py); here every rule
of the table (``woundscan.safety.gate.RULES``) that needs no geometry is run by itself on random
trajectories and must flag exactly the trajectories its definition says it flags.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from woundscan.core.trajectory import JointTrajectory
from woundscan.safety.gate import RULES, GateContext, _Evaluation

DOF = 7
N = 6
RULE = {r.name: r for r in RULES}
SETTINGS = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


def _run(gate, name, t, q, qd, qdd, measured):
    ev = _Evaluation(gate, JointTrajectory(t_s=t, q=q, qd=qd, qdd=qdd), measured, GateContext())
    return RULE[name].check(ev)


_times = st.lists(st.floats(0.001, 0.05), min_size=N - 1, max_size=N - 1).map(
    lambda d: np.concatenate([[0.0], np.cumsum(d)]))
_mat = arrays(np.float64, (N, DOF), elements=st.floats(-4.0, 4.0))


def test_every_rule_of_the_table_is_named_once_in_order():
    names = [r.name for r in RULES]
    assert names == ["structure", "start_pose", "start_at_rest", "end_at_rest", "joint_position", "joint_velocity",
                     "joint_acceleration", "joint_jerk", "consistency", "workspace", "keep_out", "standoff",
                     "patient_speed", "collision"]
    assert [r.name for r in RULES if r.always] == ["structure"]


@SETTINGS
@given(t=_times, q=_mat)
def test_joint_position_flags_exactly_the_samples_outside_the_limits(gate, t, q):
    lo, hi = gate._limits()[:2]
    z = np.zeros_like(q)
    found = _run(gate, "joint_position", t, q, z, z, q[0])
    outside = (q < lo - 1e-9) | (q > hi + 1e-9)
    assert bool(found) == bool(outside.any())
    if found:
        v = found[0]
        j = v.values["joint"] - 1
        assert outside[v.sample_index, j]
        assert v.sample_index == int(np.argmax(outside.any(axis=1)))  # the first offending sample


@SETTINGS
@given(t=_times, q=_mat, qd=arrays(np.float64, (N, DOF), elements=st.floats(-2.0, 2.0)))
def test_joint_velocity_flags_exactly_a_sampled_or_differenced_speed_over_the_limit(gate, t, q, qd):
    vmax = gate._limits()[2]
    z = np.zeros_like(q)
    found = _run(gate, "joint_velocity", t, q, qd, z, q[0])
    fd = np.diff(q, axis=0) / np.diff(t)[:, None]
    over = (np.abs(qd) > vmax * (1 + 1e-9) + 1e-9).any() or (np.abs(fd) > vmax * (1 + 1e-9) + 1e-9).any()
    assert bool(found) == bool(over)
    if found:
        v = found[0]
        assert abs(v.values["value"]) > v.values["limit"] == pytest.approx(vmax[v.values["joint"] - 1])


@SETTINGS
@given(t=_times, q0=arrays(np.float64, (DOF,), elements=st.floats(-1.0, 1.0)),
       offset=arrays(np.float64, (DOF,), elements=st.floats(-0.01, 0.01)))
def test_start_pose_flags_exactly_a_start_away_from_the_measured_pose(gate, t, q0, offset):
    tol = gate.config.gate.start_tolerance_rad
    q = np.tile(q0, (N, 1))
    z = np.zeros_like(q)
    measured = q0 + offset
    dev = np.abs(q0 - measured)
    found = _run(gate, "start_pose", t, q, z, z, measured)
    assert bool(found) == bool(dev.max() > tol)
    if found:
        assert dev[found[0].values["joint"] - 1] == dev.max()


@SETTINGS
@given(t=_times, qd=arrays(np.float64, (N, DOF), elements=st.floats(-0.01, 0.01)),
       qdd=arrays(np.float64, (N, DOF), elements=st.floats(-0.1, 0.1)))
def test_rest_rules_look_only_at_their_own_end(gate, t, qd, qdd):
    g = gate.config.gate
    q = np.zeros((N, DOF))

    def moving(i):
        return np.abs(qd[i]).max() > g.rest_velocity_rad_s or np.abs(qdd[i]).max() > g.rest_acceleration_rad_s2

    assert bool(_run(gate, "start_at_rest", t, q, qd, qdd, q[0])) == bool(moving(0))
    assert bool(_run(gate, "end_at_rest", t, q, qd, qdd, q[0])) == bool(moving(-1))


@SETTINGS
@given(period=st.floats(0.001, 0.5), n=st.integers(2, 20))
def test_structure_flags_exactly_a_sample_period_or_duration_over_its_bound(gate, period, n):
    g = gate.config.gate
    t = np.arange(n) * period
    z = np.zeros((n, DOF))
    found = _run(gate, "structure", t, z, z, z, z[0])
    expected = {"period": period > g.max_sample_period_s + 1e-12, "duration": t[-1] > g.max_duration_s}
    assert len(found) == sum(expected.values())
    if expected["period"]:
        assert found[0].values["sample_period_s"] == pytest.approx(period)


def test_a_rule_alone_is_what_evaluate_runs_for_that_subset(gate):
    # evaluate(rules={name}) runs that rule (and structure) and nothing else
    t = np.linspace(0.0, 0.1, N)
    q = np.zeros((N, DOF))
    q[3, 1] = 10.0  # far beyond J2's limit, and far too fast to get there
    z = np.zeros_like(q)
    traj = JointTrajectory(t_s=t, q=q, qd=z, qdd=z)
    only = gate.evaluate(traj, q[0], rules={"joint_position"})
    assert [v.rule for v in only.violations] == ["joint_position"]
    both = gate.evaluate(traj, q[0], rules={"joint_position", "joint_velocity"})
    assert [v.rule for v in both.violations] == ["joint_position", "joint_velocity"]
