"""Gen3 kinematic model: FK against an independent DH chain, tool frames, limits, view IK."""

from __future__ import annotations

import math
import re
import threading

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from woundscan.core.errors import ConfigError
from woundscan.drivers.kinova import gen3_urdf
from woundscan.drivers.kinova.kinematics import (CONTINUOUS_JOINTS, DOF, Gen3Kinematics, JointLimits, KinematicsConfig)
from woundscan.core.transforms import look_at, make_T
from woundscan.core.types import default_calibration


def _dh(alpha: float, d: float, theta: float) -> np.ndarray:
    """Classic DH link transform with a = 0 (the Gen3 user guide's table has no link lengths a)."""
    ca, sa, ct, st = math.cos(alpha), math.sin(alpha), math.cos(theta), math.sin(theta)
    return np.array([[ct, -st * ca, st * sa, 0.0], [st, ct * ca, -ct * sa, 0.0], [0.0, sa, ca, d],
                     [0.0, 0.0, 0.0, 1.0]])


def dh_fk(q: np.ndarray) -> np.ndarray:
    """T_base_flange from the Gen3 user guide's classic DH table (DESIGN.md), written independently."""
    pi = math.pi
    rows = [(pi, 0.0, 0.0), (pi / 2, -0.2848, q[0]), (pi / 2, -0.0118, q[1] + pi), (pi / 2, -0.4208, q[2] + pi),
            (pi / 2, -0.0128, q[3] + pi), (pi / 2, -0.3143, q[4] + pi), (pi / 2, 0.0, q[5] + pi),
            (pi, -0.1674, q[6] + pi)]
    T = np.eye(4)
    for alpha, d, theta in rows:
        T = T @ _dh(alpha, d, theta)
    return T


def _random_q(rng: np.random.Generator, k: Gen3Kinematics, margin: float = 0.05) -> np.ndarray:
    lim = k.limits.shrunk(margin)
    cont = np.isin(np.arange(DOF), CONTINUOUS_JOINTS)
    lo = np.where(cont, -math.pi, lim.lower_rad)
    hi = np.where(cont, math.pi, lim.upper_rad)
    return rng.uniform(lo, hi)


_NUMBER = re.compile(r"-?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?")


def _split_numbers(text: str) -> tuple[list[str], np.ndarray]:
    return _NUMBER.split(text), np.array([float(x) for x in _NUMBER.findall(text)])


def test_committed_urdf_matches_generator():
    # Same text around the numbers, numbers equal to 1e-12: the last of 17 digits of vectorised
    # trigonometry differs between CPUs (a fresh machine disagreed in the 16th digit).
    committed_text, committed = _split_numbers(gen3_urdf.URDF_PATH.read_text(encoding="utf-8"))
    generated_text, generated = _split_numbers(gen3_urdf.generate())
    assert committed_text == generated_text
    np.testing.assert_allclose(committed, generated, rtol=0.0, atol=1e-12)


def test_urdf_comparison_sees_a_changed_number():
    text = gen3_urdf.generate()
    _, numbers = _split_numbers(text)
    _, moved = _split_numbers(text.replace("0.15643", "0.15653", 1))
    assert numbers.shape == moved.shape and np.abs(numbers - moved).max() > 1e-5


def test_fk_agrees_with_dh_table(kin):
    rng = np.random.default_rng(7)
    worst_p, worst_r = 0.0, 0.0
    for _ in range(300):
        q = _random_q(rng, kin, 0.0)
        A, B = kin.fk(q), dh_fk(q)
        worst_p = max(worst_p, float(np.linalg.norm(A[:3, 3] - B[:3, 3])))
        worst_r = max(worst_r, float(np.abs(A[:3, :3] - B[:3, :3]).max()))
    # the DH table rounds lengths to 0.1 mm and drops the URDF's sub-cm lateral offsets
    assert worst_p <= 0.5e-3
    assert worst_r <= 1e-9


def test_zero_pose_is_straight_up(kin):
    T = kin.fk(np.zeros(DOF))
    # total chain length ≈ 1.187 m (DESIGN.md), flange z up
    assert T[2, 3] == pytest.approx(0.15643 + 0.12838 + 0.21038 + 0.21038 + 0.20843 + 0.10593 + 0.10593 + 0.061525,
                                    abs=1e-9)
    np.testing.assert_allclose(T[:3, 2], [0, 0, 1], atol=1e-8)


def test_tool_frames_follow_calibration(kin):
    cal = default_calibration()
    q = np.array([0.3, 0.5, -0.2, 1.2, 0.1, 0.7, -0.4])
    T_bf = kin.fk(q)
    np.testing.assert_allclose(kin.fk_frame(q, "scanner"), T_bf @ cal.T_flange_scanner, atol=1e-12)
    np.testing.assert_allclose(kin.fk_frame(q, "color"), T_bf @ cal.T_flange_color, atol=1e-12)
    np.testing.assert_allclose(kin.fk_frame(q, "depth"), T_bf @ cal.T_flange_depth, atol=1e-12)
    poses = kin.link_poses(q)
    assert {"base", "flange", "scanner", "color", "depth", "bracelet_link", "shoulder_link"} <= set(poses)
    np.testing.assert_allclose(poses["flange"], T_bf, atol=1e-12)
    np.testing.assert_allclose(poses["base"], np.eye(4), atol=1e-12)


def test_setting_scanner_mount_moves_the_frame():
    k = Gen3Kinematics()
    v0 = k.tool_version
    T_new = make_T(Rotation.from_euler("z", 0.3).as_matrix(), (0.01, 0.02, 0.12))
    k.T_flange_scanner = T_new
    assert k.tool_version > v0
    q = np.array([0.1, -0.4, 0.2, 1.0, -0.3, 0.5, 0.2])
    np.testing.assert_allclose(k.T_flange_scanner, T_new, atol=1e-12)
    np.testing.assert_allclose(k.fk_frame(q, "scanner"), k.fk(q) @ T_new, atol=1e-12)
    with pytest.raises(ValueError, match="T_flange_scanner"):
        k.T_flange_scanner = np.diag([1.0, 1.0, -1.0, 1.0])


def test_jacobian_matches_finite_differences(kin):
    q = np.array([0.2, 0.6, -0.3, 1.4, 0.4, -0.8, 0.3])
    J = kin.jacobian(q, "scanner")
    h = 1e-7
    for j in range(DOF):
        dq = np.zeros(DOF)
        dq[j] = h
        Tp, Tm = kin.fk_frame(q + dq, "scanner"), kin.fk_frame(q - dq, "scanner")
        v = (Tp[:3, 3] - Tm[:3, 3]) / (2 * h)
        dR = (Tp[:3, :3] - Tm[:3, :3]) / (2 * h) @ kin.fk_frame(q, "scanner")[:3, :3].T
        w = np.array([dR[2, 1], dR[0, 2], dR[1, 0]])
        np.testing.assert_allclose(J[:3, j], v, atol=1e-6)
        np.testing.assert_allclose(J[3:, j], w, atol=1e-6)


def test_limits_tighter_wins():
    k = Gen3Kinematics(config=KinematicsConfig(upper_limits_rad=[1.0, 3.0, 1.0, 1.0, 1.0, 1.0, 1.0]))
    hard = JointLimits.gen3()
    assert k.limits.upper_rad[0] == 1.0
    assert k.limits.upper_rad[1] == pytest.approx(math.radians(128.9))  # config looser than hardware: ignored
    arm_lower = hard.lower_rad + 0.1
    arm_lower[3] = -3.0  # looser than what we have: ignored
    lim = k.tighten_limits(lower_rad=arm_lower, velocity_rad_s=[0.5] * 7)
    assert lim.lower_rad[0] == pytest.approx(hard.lower_rad[0] + 0.1)
    assert lim.lower_rad[3] == pytest.approx(-math.radians(147.8))
    np.testing.assert_allclose(lim.velocity_rad_s, 0.5)
    assert lim.violations([1.2, 0, 0, 0, 0, 0, 0]) == [(0, 1.2)]
    assert k.limits is lim


def test_config_rejects_wrong_lengths():
    from woundscan.core.config import validate

    with pytest.raises(ConfigError, match="lower_limits_rad"):
        validate(KinematicsConfig, {"lower_limits_rad": [0.0, 1.0]}, "arm")
    with pytest.raises(ConfigError, match="limit_margin_rad"):
        validate(KinematicsConfig, {"limit_margin_rad": 1.0}, "arm")


def test_fk_is_thread_safe(kin):
    rng = np.random.default_rng(3)
    qs = [_random_q(rng, kin) for _ in range(200)]
    expected = [dh_fk(q) for q in qs]
    errors: list[float] = []

    def worker():
        for q, E in zip(qs, expected):
            errors.append(float(np.linalg.norm(kin.fk(q)[:3, 3] - E[:3, 3])))

    threads = [threading.Thread(target=worker) for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(errors) == 600 and max(errors) <= 0.5e-3


# ---------------------------------------------------------------------- view IK
def _axis_err(T_a: np.ndarray, T_b: np.ndarray) -> float:
    return math.acos(float(np.clip(T_a[:3, 2] @ T_b[:3, 2], -1.0, 1.0)))


def test_ik_reaches_random_reachable_views():
    """Targets from FK of random configurations, roll perturbed; cold (no seed, no cache)."""
    k = Gen3Kinematics(config=KinematicsConfig(ik_cache_size=0))
    rng = np.random.default_rng(11)
    n, ok = 120, 0
    for _ in range(n):
        T = k.fk_frame(_random_q(rng, k), "scanner") @ make_T(Rotation.from_euler("z", rng.uniform(-math.pi, math.pi))
                                                              .as_matrix())
        res = k.solve_view(T)
        if not res.success:
            continue
        T_got = k.fk_frame(res.q, "scanner")  # judge by FK, not by what the solver reports
        assert np.linalg.norm(T_got[:3, 3] - T[:3, 3]) <= 1e-3
        assert _axis_err(T_got, T) <= math.radians(0.5)
        assert res.pos_err_m == pytest.approx(np.linalg.norm(T_got[:3, 3] - T[:3, 3]), abs=1e-9)
        assert k.limits.contains(res.q)
        ok += 1
    assert ok / n >= 0.95


def test_ik_prefers_solutions_near_the_seed(kin):
    rng = np.random.default_rng(12)
    for _ in range(20):
        q0 = _random_q(rng, kin, margin=0.3)
        q_true = q0 + rng.normal(0.0, 0.05, DOF)
        T = kin.fk_frame(q_true, "scanner")
        res = kin.solve_view(T, q0, remember=False)
        assert res.success and res.seeds_tried == 1  # converges from the seed itself
        assert np.max(np.abs(res.q - q0)) < 0.35  # the nearby branch, not a flip


def test_continuous_joints_take_the_short_way(kin):
    q_seed = np.array([2 * math.pi - 0.2, 0.4, 0.1, 1.3, 0.2, 0.6, -2 * math.pi + 0.3])
    T = kin.fk_frame(q_seed + 0.02, "scanner")
    res = kin.solve_view(T, q_seed, remember=False)
    assert res.success
    assert abs(res.q[0] - q_seed[0]) < 0.2 and abs(res.q[6] - q_seed[6]) < 0.2


def test_position_and_axis_form_and_roll_weight(kin):
    q = np.array([0.3, 0.7, -0.2, 1.5, 0.3, 0.8, 0.1])
    T = kin.fk_frame(q, "scanner")
    res = kin.solve_view((T[:3, 3], T[:3, 2] * 3.0), q + 0.1, remember=False)  # axis need not be unit
    assert res.success
    T_rolled = T @ make_T(Rotation.from_euler("z", 0.4).as_matrix())
    free = kin.solve_view(T_rolled, q, remember=False)
    pulled = kin.solve_view(T_rolled, q, roll_weight=1.0, remember=False)
    assert free.success and pulled.success
    assert free.roll_err_rad > 0.2  # roll is free: it stays near the seed's roll
    assert pulled.roll_err_rad < 0.01  # weak roll task satisfied when the pose is reachable
    with pytest.raises(ValueError, match="optical axis"):
        kin.solve_view((T[:3, 3], (0.0, 0.0, 0.0)))


def test_roll_error_is_the_returned_solutions(kin):
    # the roll error is computed once, for the descent whose result comes back: on success and for
    # the best attempt when every converged solution is rejected
    q = np.array([0.3, 0.7, -0.2, 1.5, 0.3, 0.8, 0.1])
    T = kin.fk_frame(q, "scanner") @ make_T(Rotation.from_euler("z", 0.4).as_matrix())

    def roll_of(q_sol):
        Tq = kin.fk_frame(q_sol, "scanner")
        return math.acos(np.clip(Tq[:3, 0] @ T[:3, 0], -1.0, 1.0))  # axes aligned: the x axes differ by the roll

    ok = kin.solve_view(T, q, remember=False)
    assert ok.success and ok.roll_err_rad > 0.2
    assert ok.roll_err_rad == pytest.approx(roll_of(ok.q), abs=2e-3)
    rejected = kin.solve_view(T, q, remember=False, accept=lambda _: False, random_restarts=2)
    assert not rejected.success and rejected.seeds_tried >= 3
    assert rejected.roll_err_rad == pytest.approx(roll_of(rejected.q), abs=2e-3)
    assert math.isnan(kin.solve_view((T[:3, 3], T[:3, 2]), q, remember=False).roll_err_rad)


def test_unreachable_target_reports_failure(kin):
    res = kin.solve_view(look_at((1.5, 0.0, 0.3), (2.0, 0.0, 0.0)))
    assert not res.success and res.iterations == 0  # beyond the summed link lengths: no seeds spent
    # within reach radius but with the axis pointing so the wrist would need to pass through itself
    res = kin.solve_view((np.array([0.0, 0.0, 0.60]), np.array([0.0, 0.0, -1.0])), random_restarts=4)
    assert isinstance(res.success, bool)
    assert res.success == (res.pos_err_m <= 1e-3 and res.axis_err_rad <= math.radians(0.5))


def test_ik_step_is_pinocchio_integrate_on_the_gen3(kin):
    # the DLS steps with q + dq instead of pin.integrate: the same only while every joint is a
    # one-DoF revolute (a continuous joint as Pinocchio's RUBZ would make nq = 2 for it)
    import pinocchio as pin

    assert kin.model.nq == kin.model.nv == DOF
    assert all(j.shortname() == "JointModelRZ" for j in kin.model.joints[1:])
    rng = np.random.default_rng(3)
    for _ in range(200):
        q, dq = rng.uniform(-2 * math.pi, 2 * math.pi, DOF), rng.normal(0.0, 0.3, DOF)
        np.testing.assert_array_equal(pin.integrate(kin.model, q, dq), q + dq)


def test_accept_predicate_keeps_searching(kin):
    q = np.array([0.2, 0.5, 0.1, 1.2, -0.2, 0.9, 0.3])
    T = kin.fk_frame(q, "scanner")
    calls: list[np.ndarray] = []

    def reject_first(qq):
        calls.append(qq)
        return len(calls) > 1

    res = kin.solve_view(T, q, accept=reject_first, remember=False)
    assert res.success and len(calls) >= 2
    nothing = kin.solve_view(T, q, accept=lambda qq: False, random_restarts=3, remember=False)
    assert not nothing.success


def test_cache_seeds_later_queries():
    k = Gen3Kinematics(config=KinematicsConfig(ik_random_restarts=0))
    q = np.array([0.4, 0.6, -0.1, 1.4, 0.2, 0.7, 0.0])
    T = k.fk_frame(q, "scanner")
    assert not k.solve_view(T).success  # no seed, no cache, no restarts: nothing to start from
    k.remember(q + 0.05)
    assert k.solve_view(T).success
