"""Kinematic calibration (issue 19.1): joint-zero offsets fitted with the hand-eye to the scanner
motions of a rigid object (SciPy least squares, Pinocchio Jacobians), on synthetic poses with the
bench's injected errors (hand-eye 1 mm / 0.2°, joint zeros σ 0.02°)."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest

from woundscan.acquisition.station.calibrate import CalibrationError, solve_kinematic_calibration
from woundscan.core.transforms import inv, pose_error
from woundscan.core.types import default_calibration
from woundscan.drivers.kinova.kinematics import Gen3Kinematics, KinematicsConfig

Q_REF = np.array([0.0, 0.6, 0.0, 1.9, 0.0, 0.7, 1.57])  # scanner looking down in front of the arm


def _bench(seed, n_views=16, spread=0.35, noise_mm=0.02, noise_deg=0.003, offsets_deg=0.02):
    rng = np.random.default_rng(seed)
    cal = default_calibration()
    X0 = np.asarray(cal.T_flange_scanner)
    off = rng.normal(0.0, math.radians(offsets_deg), 7)
    true = Gen3Kinematics(cal, KinematicsConfig(joint_offsets_rad=off.tolist()))
    d = rng.normal(size=6)
    err = pin.exp6(np.r_[d[:3] / np.linalg.norm(d[:3]) * 1e-3, d[3:] / np.linalg.norm(d[3:]) * math.radians(0.2)])
    Xt = X0 @ err.homogeneous
    qs = [Q_REF + (0 if i == 0 else rng.normal(0.0, spread, 7)) for i in range(n_views)]
    Tb = [true.fk(q) @ Xt for q in qs]
    B = [np.eye(4)] + [inv(Tb[0]) @ T @ pin.exp6(np.r_[rng.normal(size=3) * noise_mm * 1e-3,
                                                     rng.normal(size=3) * math.radians(noise_deg)]).homogeneous
                       for T in Tb[1:]]
    return Gen3Kinematics(cal), qs, B, X0, Xt, off


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_recovers_hand_eye_and_observable_joint_zeros(seed):
    kin, qs, B, X0, Xt, off = _bench(seed)
    r = solve_kinematic_calibration(kin, qs, B, X0)
    assert r.ok, r.reason
    # the base joint's zero moves the object with the arm, the last one rolls the scanner with the
    # hand-eye: no motion of a rigid object tells them apart, and the fit says so
    assert r.not_observable == ["joint_1_zero", "joint_7_zero"]
    assert {"joint_2_zero", "joint_6_zero", "hand_eye_x", "hand_eye_rz"} <= set(r.observable)
    obs = slice(1, 6)
    err = r.joint_offsets_rad[obs] - off[obs]
    assert np.sqrt(np.mean(err ** 2)) <= np.sqrt(np.mean(off[obs] ** 2)) / 3
    # the hand-eye, up to the last joint's zero, which it absorbs as a roll about that joint's axis
    # (the same for every q: the last joint's rotation commutes with its zero)
    no7 = off.copy()
    no7[6] = 0.0
    Xt_seen = inv(kin.fk(Q_REF + no7)) @ kin.fk(Q_REF + off) @ Xt
    dt, dr = pose_error(r.T_flange_scanner, Xt_seen)
    assert dt < 0.2e-3 and math.degrees(dr) < 0.05
    # residual per view falls below the hand-eye-only fit's
    assert len(r.residual_before) == len(r.residual_after) == len(qs)
    assert r.cost_after_mm <= r.cost_before_mm and r.cost_after_mm < 0.05  # the noise floor: ~0.035 mm


def test_refuses_poses_that_do_not_determine_the_hand_eye():
    # pure translations of the flange (no rotation between the views): the hand-eye's translation
    # cannot be seen, so the calibration is refused, naming what is missing
    kin, _, _, X0, Xt, _ = _bench(0, offsets_deg=0.0)
    F0 = kin.fk(Q_REF)
    Fs = [F0.copy() for _ in range(6)]
    for i, F in enumerate(Fs):
        F[:3, 3] += np.array([0.01 * i, -0.008 * i, 0.005 * (i % 3)])
    qs = [kin.solve_view(F @ X0, Q_REF, roll_weight=1.0, pos_tol_m=1e-6, axis_tol_rad=1e-7).q for F in Fs]
    Tb = [kin.fk(q) @ Xt for q in qs]
    B = [inv(Tb[0]) @ T for T in Tb]
    r = solve_kinematic_calibration(kin, qs, B, X0, fit_joints=False)
    assert not r.ok and "hand_eye" in r.reason


def test_offsets_in_the_kinematics_config_move_fk_and_ik_answers_in_reported_angles():
    cal = default_calibration()
    off = np.radians([0.0, 0.02, -0.01, 0.03, 0.0, -0.02, 0.01])
    nom, cal_k = Gen3Kinematics(cal), Gen3Kinematics(cal, KinematicsConfig(joint_offsets_rad=off.tolist()))
    assert np.allclose(cal_k.fk(Q_REF), nom.fk(Q_REF + off), atol=1e-12)
    assert np.allclose(cal_k.jacobian(Q_REF), nom.jacobian(Q_REF + off), atol=1e-12)
    T = nom.fk_frame(Q_REF, "scanner")
    r = cal_k.solve_view(T, Q_REF, pos_tol_m=1e-6, axis_tol_rad=1e-6)
    assert r.success
    assert pose_error(cal_k.fk_frame(r.q, "scanner"), T)[0] < 1e-5


def test_too_few_views_is_an_error():
    kin, qs, B, X0, _, _ = _bench(0, n_views=3)
    with pytest.raises(CalibrationError, match="at least 4"):
        solve_kinematic_calibration(kin, qs, B, X0)
