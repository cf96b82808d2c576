"""Ruckig point-to-point motion: limits at every sample, exact end state, joint-limit rejection, checks."""

from __future__ import annotations

import math

import numpy as np
import pytest

from woundscan.core.config import validate
from woundscan.core.errors import ConfigError
from woundscan.drivers.kinova.collision import CollisionModel, Obstacle
from woundscan.drivers.kinova.kinematics import Gen3Kinematics, JointLimits
from woundscan.drivers.kinova.motion import (HARDWARE_VELOCITY_RAD_S, JointLimitError, MotionLimitsConfig, MotionProfile,
                                   check_trajectory, max_tcp_speed, plan_ptp, scale_to)
from woundscan.core.trajectory import JointTrajectory
from woundscan.core.transforms import make_T

HOME = np.radians([0.0, 15.0, 180.0, -130.0, 0.0, 55.0, 90.0])
MID = np.array([0.0, 0.3, math.pi, -1.4, 0.0, 0.9, math.pi / 2])  # ±0.6 rad around it stays inside the limits


def _assert_within_profile(tr: JointTrajectory, prof: MotionProfile) -> None:
    rel = 1e-6
    assert np.all(np.abs(tr.qd) <= prof.velocity_rad_s * (1 + rel) + 1e-12)
    assert np.all(np.abs(tr.qdd) <= prof.acceleration_rad_s2 * (1 + rel) + 1e-12)
    jerk = np.diff(tr.qdd, axis=0) / np.diff(tr.t_s)[:, None]
    # finite differences of a piecewise-linear acceleration never exceed the jerk bound
    assert np.all(np.abs(jerk) <= prof.jerk_rad_s3 * (1 + 1e-3) + 1e-9)
    # and the samples are consistent: integrating qd reproduces q
    dq = np.cumsum((tr.qd[1:] + tr.qd[:-1]) / 2 * np.diff(tr.t_s)[:, None], axis=0)
    np.testing.assert_allclose(tr.q[1:] - tr.q[0], dq, atol=1e-5)


def test_rest_to_rest_respects_limits_and_ends_exactly():
    cfg = MotionLimitsConfig()
    rng = np.random.default_rng(1)
    for _ in range(5):
        q0 = MID + rng.uniform(-0.6, 0.6, 7)
        q1 = MID + rng.uniform(-0.6, 0.6, 7)
        tr = plan_ptp(q0, q1, cfg, dt=0.001)
        _assert_within_profile(tr, cfg.profile())
        np.testing.assert_array_equal(tr.q[0], q0)
        np.testing.assert_allclose(tr.q[-1], q1, atol=1e-12, rtol=0)
        np.testing.assert_allclose(tr.qd[-1], 0.0, atol=1e-12)
        np.testing.assert_allclose(tr.qdd[-1], 0.0, atol=1e-12)
        np.testing.assert_allclose(np.diff(tr.t_s), 0.001, atol=1e-12)  # the arm's command period throughout
        # time-optimal: at least one joint runs into one of its limits
        prof = cfg.profile()
        assert max(np.max(np.abs(tr.qd) / prof.velocity_rad_s), np.max(np.abs(tr.qdd) / prof.acceleration_rad_s2)) \
            > 0.95


def test_moving_start_state_is_continued():
    cfg = MotionLimitsConfig()
    qd0 = np.array([0.2, -0.1, 0.0, 0.1, 0.0, 0.0, 0.05])
    qdd0 = np.array([0.1, 0.0, 0.0, -0.1, 0.0, 0.0, 0.0])
    tr = plan_ptp(HOME, HOME + 0.3, cfg, 0.002, qd0=qd0, qdd0=qdd0)
    np.testing.assert_allclose(tr.qd[0], qd0, atol=1e-12)
    np.testing.assert_allclose(tr.qdd[0], qdd0, atol=1e-12)
    np.testing.assert_allclose(tr.q[-1], HOME + 0.3, atol=1e-12)
    _assert_within_profile(tr, cfg.profile())


def test_overshoot_beyond_a_joint_limit_is_rejected():
    cfg = MotionLimitsConfig(speed_scale=1.0)
    q0 = np.zeros(7)
    q0[1] = math.radians(125.0)
    qd0 = np.zeros(7)
    qd0[1] = 1.0  # moving toward the +128.9 deg stop: braking overshoots it
    with pytest.raises(JointLimitError) as ei:
        plan_ptp(q0, np.zeros(7), cfg, qd0=qd0)
    e = ei.value
    assert e.joint == 1 and e.value_rad > math.radians(128.9) and e.t_s is not None and e.t_s > 0
    assert "joint_2" in str(e) and "128.90 deg" in str(e)
    q1 = np.zeros(7)
    q1[3] = math.radians(150.0)
    with pytest.raises(JointLimitError, match="target: joint_4"):
        plan_ptp(np.zeros(7), q1, cfg)
    # tightened limits from the arm are honoured
    tight = JointLimits.gen3().tightened(upper_rad=[6.0, 1.0, 6.0, 2.5, 6.0, 2.0, 6.0])
    with pytest.raises(JointLimitError, match="joint_2"):
        plan_ptp(np.zeros(7), np.array([0, 1.2, 0, 0, 0, 0, 0.0]), cfg, joint_limits=tight)


def test_near_patient_profile_is_slower_by_its_scale():
    cfg = MotionLimitsConfig(speed_scale=0.8, near_patient_scale=0.5)
    q1 = HOME + np.array([0.4, -0.2, 0.3, 0.25, -0.5, 0.3, 0.6])
    fast = plan_ptp(HOME, q1, cfg, 0.001)
    slow = plan_ptp(HOME, q1, cfg, 0.001, near_patient=True)
    # time scaling by s: v·s, a·s², j·s³ stretches the same profile by 1/s (up to one command period)
    assert slow.duration_s == pytest.approx(fast.duration_s / 0.5, abs=0.002)
    _assert_within_profile(slow, cfg.profile(near_patient=True))


def test_velocity_capped_by_joint_limits():
    cfg = MotionLimitsConfig(speed_scale=1.0)
    slow_arm = JointLimits.gen3().tightened(velocity_rad_s=[0.2] * 7)
    tr = plan_ptp(HOME, HOME + 0.5, cfg, joint_limits=slow_arm)
    assert np.max(np.abs(tr.qd)) <= 0.2 + 1e-9
    assert tr.duration_s > 0.5 / 0.2


def test_scale_to_a_longer_duration():
    cfg = MotionLimitsConfig()
    tr = plan_ptp(HOME, HOME + 0.2, cfg)
    longer = scale_to(tr, tr.duration_s * 2.0, cfg)
    assert longer.duration_s == pytest.approx(tr.duration_s * 2.0, abs=0.0011)
    np.testing.assert_allclose(longer.q[-1], tr.q[-1], atol=1e-12)
    assert np.max(np.abs(longer.qd)) < np.max(np.abs(tr.qd))


def test_zero_length_move_is_a_hold():
    tr = plan_ptp(HOME, HOME, MotionLimitsConfig())
    assert tr.q.shape[0] == 2 and np.all(tr.qd == 0)
    np.testing.assert_array_equal(tr.q[-1], HOME)


def test_config_validation_names_the_field():
    with pytest.raises(ConfigError, match="velocity_rad_s"):
        validate(MotionLimitsConfig, {"velocity_rad_s": [2.0] * 7}, "motion")
    with pytest.raises(ConfigError, match="acceleration_rad_s2"):
        validate(MotionLimitsConfig, {"acceleration_rad_s2": [1.0] * 6}, "motion")
    with pytest.raises(ConfigError, match="speed_scale"):
        validate(MotionLimitsConfig, {"speed_scale": 1.5}, "motion")
    assert validate(MotionLimitsConfig, {"speed_scale": 0.2}, "motion").profile().velocity_rad_s[0] == \
        pytest.approx(MotionLimitsConfig().velocity_rad_s[0] * 0.2)


def test_speed_scale_may_not_break_the_watchdog_stop_bound():
    """Issue 18.2: a joint speed whose watchdog stop (100 ms watchdog + latency + v / deceleration) ends
    beyond the 300 ms bound is refused at validation, naming why; the defaults sit at the bound."""
    from woundscan.drivers.kinova.motion import predicted_stop_s, stop_speed_cap_rad_s

    default = MotionLimitsConfig()
    assert predicted_stop_s(default.velocity_rad_s) <= default.stop_bound_s + 1e-9
    np.testing.assert_allclose(default.velocity_rad_s, stop_speed_cap_rad_s())
    assert default.velocity_rad_s[0] < HARDWARE_VELOCITY_RAD_S[0]  # the bound, not the actuator, binds J1-J4
    with pytest.raises(ConfigError, match=r"speed_scale.*stop bound.*speed_scale <= 0\.52"):
        validate(MotionLimitsConfig, {"velocity_rad_s": list(HARDWARE_VELOCITY_RAD_S), "speed_scale": 1.0},
                 "motion")
    # today's former defaults (0.5 of the hardware speeds) still fit
    validate(MotionLimitsConfig, {"velocity_rad_s": list(HARDWARE_VELOCITY_RAD_S), "speed_scale": 0.5}, "motion")
    # a slower watchdog leaves less time to decelerate: the same speeds are refused
    with pytest.raises(ConfigError, match="stop bound"):
        validate(MotionLimitsConfig, {"watchdog_timeout_s": 0.15}, "motion")


def test_plan_within_slows_a_move_just_enough_for_a_speed_rule():
    """Issue 18.1: planned at the joint limits, then slowed until the rule's ratio is <= 1 - margin."""
    from woundscan.drivers.kinova.motion import plan_within

    kin = Gen3Kinematics()
    cfg = MotionLimitsConfig()
    q1 = HOME + np.array([0.9, 0.3, 0.0, 0.4, 0.0, 0.3, 0.0])
    limit = 0.25

    def ratio(tr):
        return max_tcp_speed(tr, kin) / limit

    fast = plan_ptp(HOME, q1, cfg, 0.01)
    assert ratio(fast) > 1.2  # at the joint limits the TCP is too fast
    r = plan_within(HOME, q1, cfg, ratio, dt=0.01, margin=0.1)
    assert 0.8 < r.ratio <= 0.9 and r.ratio_at_limits == pytest.approx(ratio(fast))
    assert r.trajectory.duration_s > fast.duration_s
    np.testing.assert_allclose(r.trajectory.q[-1], q1, atol=1e-9)
    # a move slow enough already is left at the joint limits
    short = HOME + np.array([0.05, 0, 0, 0, 0, 0, 0.0])
    r2 = plan_within(HOME, short, cfg, ratio, dt=0.01)
    assert r2.velocity_scale == 1.0 and r2.time_scale == 1.0 and r2.plans == 1


def test_check_trajectory_finds_each_kind_of_violation():
    kin = Gen3Kinematics()
    cfg = MotionLimitsConfig()
    q1 = HOME + np.array([0.5, 0.2, 0.0, 0.3, 0.0, 0.2, 0.0])
    tr = plan_ptp(HOME, q1, cfg)
    assert check_trajectory(tr, joint_limits=kin.limits, profile=cfg.profile()) == []

    tighter = MotionProfile(cfg.profile().velocity_rad_s * 0.5, cfg.profile().acceleration_rad_s2,
                            cfg.profile().jerk_rad_s3)
    v = check_trajectory(tr, profile=tighter)
    assert [x.kind for x in v] == ["velocity"] and v[0].joint == 0
    assert v[0].value > v[0].limit and "joint_1 velocity" in str(v[0])

    # an obstacle sitting on the path of the scanner mid-move
    mid = tr.q[len(tr.t_s) // 2]
    centre = kin.fk_frame(mid, "scanner")[:3, 3]
    cm = CollisionModel(kin, [Obstacle("post", "sphere", (0.05,), make_T(None, centre))])
    v = check_trajectory(tr, collision=cm, collision_stride=10)
    assert [x.kind for x in v] == ["collision"]
    assert 0 < v[0].t_s < tr.duration_s and "scanner_body" in v[0].detail

    vmax = max_tcp_speed(tr, kin)
    assert 0.05 < vmax < 3.0
    assert check_trajectory(tr, kinematics=kin, max_tcp_speed_m_s=vmax * 1.01) == []
    v = check_trajectory(tr, kinematics=kin, max_tcp_speed_m_s=vmax * 0.5)
    assert v[0].kind == "tcp_speed" and v[0].value > vmax * 0.5

    # standoff: skin points around the target pose of the scanner
    T_end = kin.fk_frame(q1, "scanner")
    g = np.linspace(-0.2, 0.2, 21)
    U, V = np.meshgrid(g, g)
    skin = (T_end @ np.column_stack([U.ravel() + 0.175, V.ravel(), np.full(U.size, 0.3), np.ones(U.size)]).T).T[:, :3]
    cm2 = CollisionModel(kin, [])
    cm2.set_skin_points(skin)
    v = check_trajectory(tr, collision=cm2, min_standoff_m=0.40, collision_stride=20)
    assert [x.kind for x in v] == ["standoff"] and v[0].value < 0.40


def test_planning_is_fast():
    import time

    cfg = MotionLimitsConfig()
    rng = np.random.default_rng(3)
    t0 = time.perf_counter()
    for _ in range(20):
        plan_ptp(MID + rng.uniform(-0.5, 0.5, 7), MID + rng.uniform(-0.5, 0.5, 7), cfg, dt=0.01)
    assert (time.perf_counter() - t0) / 20 < 0.05
