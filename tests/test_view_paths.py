"""The planner's view reachability checks the path the gate will check.

A fresh-clone CI run ended a stage-3 scan `move_refused`: the planner had checked the standoff only at
each view, the gate checked it along the whole move, and a move between two views near the 0.40 m limit
dipped below it. Now rest-to-rest moves are phase-synchronised (every joint on one scaled profile, so
the move is the straight joint-space segment) and the planner runs the gate's own zone rules along that
segment, with zones a few millimetres tighter.
"""

from __future__ import annotations

import numpy as np
import pytest

from woundscan.acquisition.station.compute import NearbyViewIK, gate_segment_check
from woundscan.core.trajectory import JointTrajectory
from woundscan.drivers.kinova.collision import bench_obstacles
from woundscan.drivers.kinova.motion import MotionLimitsConfig, plan_ptp
from woundscan.safety.gate import GateContext
from woundscan.safety.limits import SafetyConfig

Q0 = np.radians([60.0, 20.0, 180.0, -110.0, 0.0, 50.0, 90.0])
Q1 = np.radians([-60.0, 20.0, 180.0, -110.0, 0.0, 50.0, 90.0])


def _standoff(gate, q, skin) -> float:
    q = np.asarray(q, dtype=np.float64)
    z = np.zeros((2, 7))
    tr = JointTrajectory(np.array([0.0, 0.001]), np.stack([q, q]), z, z)
    return gate.evaluate(tr, q, GateContext(skin_points=skin), rules={"standoff"}).min_standoff_m


def _dip_skin(kin, offset_m: float) -> np.ndarray:
    """One skin point beside the flange at the middle of the Q0 → Q1 segment, away from its ends."""
    mid = 0.5 * (Q0 + Q1)
    c0, cm, c1 = (kin.fk_frame(q, "flange")[:3, 3] for q in (Q0, mid, Q1))
    out = cm - 0.5 * (c0 + c1)  # the arc bulges outward at the middle: put the point further out still
    out /= np.linalg.norm(out)
    return (cm + offset_m * out)[None, :]


def test_rest_to_rest_moves_follow_the_straight_joint_segment():
    rng = np.random.default_rng(3)
    cfg = MotionLimitsConfig()
    for _ in range(10):
        q0 = rng.uniform(-1.2, 1.2, 7)
        q1 = np.clip(q0 + rng.uniform(-1.5, 1.5, 7), -1.9, 1.9)
        tr = plan_ptp(q0, q1, cfg, dt=0.01, near_patient=True)
        d = q1 - q0
        s = (tr.q - q0) @ d / (d @ d)
        off_line = np.abs(tr.q - (q0 + s[:, None] * d)).max()
        assert off_line < 1e-9, off_line  # time synchronisation strays by up to 0.04 rad
        assert np.all(np.diff(s) >= -1e-12)  # forward along it, no back-tracking


def test_segment_rules_find_a_dip_that_neither_end_shows(gate, kin):
    skin = _dip_skin(kin, 0.45)
    ends = [_standoff(gate, q, skin) for q in (Q0, Q1)]
    middle = _standoff(gate, 0.5 * (Q0 + Q1), skin)
    assert min(ends) > 0.40 and middle < 0.40, (ends, middle)  # the set-up: clear ends, a dip between
    found = gate.segment_violations(Q0, Q1, GateContext(skin_points=skin))
    assert [v.rule for v in found] == ["standoff"], found
    # ... and it is the move the arm would make: the gate finds the same dip on the planned trajectory
    tr = plan_ptp(Q0, Q1, MotionLimitsConfig(), dt=0.01, near_patient=True)
    real = gate.evaluate(tr, Q0, GateContext(skin_points=skin), rules={"standoff"})
    assert [v.rule for v in real.violations] == ["standoff"]
    along = min(_standoff(gate, Q0 + f * (Q1 - Q0), skin) for f in np.linspace(0.0, 1.0, 201))
    assert real.min_standoff_m == pytest.approx(along, abs=0.002)
    # with the skin further off the segment is clear
    far = _dip_skin(kin, 1.2)
    assert gate.segment_violations(Q0, Q1, GateContext(skin_points=far)) == []


class _FixedIK:
    """Answers every view with one joint solution (the reachability's own IK is tested elsewhere)."""

    def __init__(self, q, skin):
        self.q, self.skin_points = np.asarray(q), skin

    def solve(self, T_base_scanner, q_seed=None):
        return self.q.copy()


@pytest.mark.parametrize("spacing_m", [0.002, 0.004])
def test_reachability_refuses_a_view_whose_move_the_gate_would_refuse(kin, spacing_m):
    skin = _dip_skin(kin, 0.45)
    ik = _FixedIK(Q1, skin)
    check = gate_segment_check(SafetyConfig(), kin, bench_obstacles(), lambda: ik.skin_points, spacing_m)
    reach = NearbyViewIK(ik, max_joint_step_rad=2.5, segment_check=check)
    assert reach.solve(np.eye(4), Q0) is None
    assert "standoff" in check(Q0, Q1)
    ik.skin_points = _dip_skin(kin, 1.2)
    np.testing.assert_array_equal(reach.solve(np.eye(4), Q0), Q1)


def test_the_planner_margin_refuses_a_path_just_inside_the_gate(gate, kin):
    """A segment the gate just passes (closest approach within a millimetre beyond its standoff) is
    refused by the planner's check, whose zones are half its 4 mm sample spacing tighter."""
    lo, hi = 0.3, 0.8
    for _ in range(20):  # the offset at which the gate's verdict on the segment flips
        x = 0.5 * (lo + hi)
        if gate.segment_violations(Q0, Q1, GateContext(skin_points=_dip_skin(kin, x))):
            lo = x
        else:
            hi = x
    assert hi - lo < 1e-3
    skin = _dip_skin(kin, hi)
    assert gate.segment_violations(Q0, Q1, GateContext(skin_points=skin)) == []
    check = gate_segment_check(SafetyConfig(), kin, bench_obstacles(), lambda: skin)
    assert check(Q0, Q1).startswith("standoff")


def test_what_the_planner_accepts_the_gate_accepts_on_the_real_move(gate, kin):
    """Across the limit, the planner's verdict on the segment (sampled every 10 mm) never accepts a
    move of several joints whose real planned trajectory the gate refuses, and refuses little that
    the gate accepts. (On this smooth dip the sampling error is far below the tightening; that moves
    follow the segment at all is the first test's.)"""
    q1 = Q1 + np.array([0.0, 0.35, 0.0, -0.35, 0.5, 0.35, 0.0])
    tr = plan_ptp(Q0, q1, MotionLimitsConfig(), dt=0.01, near_patient=True)

    def gate_ok(x: float) -> bool:
        return not gate.evaluate(tr, Q0, GateContext(skin_points=_dip_skin(kin, x)), rules={"standoff"}).violations

    lo, hi = 0.3, 0.9
    for _ in range(16):  # where the gate's verdict on the real move flips
        x = 0.5 * (lo + hi)
        lo, hi = (lo, x) if gate_ok(x) else (x, hi)
    verdicts = []
    for x in np.linspace(hi - 0.02, hi + 0.02, 21):
        skin = _dip_skin(kin, float(x))
        planner_ok = gate_segment_check(SafetyConfig(), kin, bench_obstacles(), lambda: skin, 0.010)(Q0, q1) == ""
        assert gate_ok(float(x)) or not planner_ok, x
        verdicts.append((planner_ok, gate_ok(float(x))))
    assert {g for _, g in verdicts} == {True, False}  # the sweep crosses the limit
    assert sum(p == g for p, g in verdicts) >= 16


def test_the_planner_check_finds_an_obstacle_between_the_views(kin):
    """The gate's collision rule runs on the segment too, at the gate's own spacing: an obstacle the arm
    passes through between two clear views refuses the view."""
    from woundscan.drivers.kinova.collision import Obstacle

    c = kin.fk_frame(0.5 * (Q0 + Q1), "flange")[:3, 3]
    post = Obstacle.box_from_bounds("post", c - 0.02, c + 0.02)
    skin = _dip_skin(kin, 1.2)
    check = gate_segment_check(SafetyConfig(), kin, [*bench_obstacles(), post], lambda: skin)
    assert check(Q0, Q1).startswith("collision")
    assert check(Q0, Q0 + 0.1 * (Q1 - Q0)) == ""  # the first tenth of the way is clear
