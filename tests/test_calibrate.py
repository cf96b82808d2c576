"""PhoXi hand-eye calibration (``woundscan.acquisition.station.calibrate``, ``woundscan calibrate``).

The solver and the registration on synthetic data with known answers, then the whole routine on
the simulated bench through real processes: the bench injects a 1 mm / 0.2° hand-eye error, the
calibration must find it, and the file it writes must be a valid station config section.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from woundscan.acquisition.station.calibrate import (HandEyeCalibration, HandEyeConfig, ViewMeasurement, motion_residuals,
                                   register_to_first, solve_hand_eye, view_targets)
from woundscan.core.transforms import inv, make_T, pose_error

REPO = Path(__file__).resolve().parents[1]


def _X_true() -> np.ndarray:
    return make_T(Rotation.from_euler("xyz", [0.3, -0.2, 90.4], degrees=True).as_matrix(), [0.001, 0.062, 0.101])


def _flange_poses(n: int, rng) -> list[np.ndarray]:
    """Flange poses looking down at a point 0.7 m below, tilted up to 30° and rolled ±70°."""
    out = []
    for _ in range(n):
        R = Rotation.from_euler("zyx", [rng.uniform(-70, 70), rng.uniform(-30, 30), rng.uniform(-30, 30)],
                                degrees=True).as_matrix() @ Rotation.from_euler("x", 180, degrees=True).as_matrix()
        c = np.array([0.5, 0.0, -0.1]) - R[:, 2] * 0.7
        out.append(make_T(R, c))
    return out


def _motions(F: list[np.ndarray], X: np.ndarray, rng, noise_mm: float = 0.0, noise_deg: float = 0.0):
    out = []
    for Fi in F:
        B = inv(F[0] @ X) @ Fi @ X
        if noise_mm or noise_deg:
            B = B @ make_T(Rotation.from_rotvec(rng.normal(0, math.radians(noise_deg), 3)).as_matrix(),
                           rng.normal(0, noise_mm * 1e-3, 3))
        out.append(B)
    out[0] = np.eye(4)
    return out


@pytest.mark.parametrize("method", ["park", "tsai", "daniilidis"])
def test_solver_recovers_the_hand_eye_transform(method):
    rng = np.random.default_rng(1)
    X = _X_true()
    F = _flange_poses(10, rng)
    B = _motions(F, X, rng, noise_mm=0.02, noise_deg=0.005)
    est = solve_hand_eye(F, B, method)
    dt, dr = pose_error(est, X)
    assert dt < 0.1e-3 and math.degrees(dr) < 0.01, (dt, math.degrees(dr))
    res = motion_residuals(est, F, B)
    assert max(r[0] for r in res) < 0.2 and max(r[1] for r in res) < 0.03


def test_a_view_that_slid_in_registration_is_dropped():
    rng = np.random.default_rng(2)
    X = _X_true()
    F = _flange_poses(9, rng)
    B = _motions(F, X, rng, noise_mm=0.02, noise_deg=0.005)
    B[4] = B[4] @ make_T(None, [0.004, 0.0, 0.0])  # ICP slid 4 mm along the surface
    views = [ViewMeasurement(i, np.zeros(7), f, 0.9, 1e-4, b, True) for i, (f, b) in enumerate(zip(F, B))]
    X0 = X @ make_T(Rotation.from_rotvec([0.0, 0.0035, 0.0]).as_matrix(), [0.001, 0.0, 0.0])
    res = HandEyeCalibration(None, HandEyeConfig())._solve(views, X0, 0.0)
    assert not views[4].used and "outlier" in views[4].note
    assert all(v.used for k, v in enumerate(views) if k != 4)
    dt, dr = pose_error(res.T_flange_scanner, X)
    assert dt < 0.1e-3 and math.degrees(dr) < 0.01
    assert res.ok and res.change_mm == pytest.approx(pose_error(X, X0)[0] * 1e3, abs=0.1)


def test_noisy_registrations_fail_the_acceptance_and_say_why():
    rng = np.random.default_rng(3)
    X = _X_true()
    F = _flange_poses(8, rng)
    B = _motions(F, X, rng, noise_mm=2.0, noise_deg=0.5)
    views = [ViewMeasurement(i, np.zeros(7), f, 0.9, 1e-4, b, True) for i, (f, b) in enumerate(zip(F, B))]
    res = HandEyeCalibration(None, HandEyeConfig())._solve(views, X, 0.0)
    assert not res.ok and "median view residual" in res.reason


def test_registration_recovers_a_known_scanner_motion():
    rng = np.random.default_rng(4)
    u, v = np.meshgrid(np.linspace(-0.1, 0.1, 400), np.linspace(-0.1, 0.1, 400))
    z = 0.65 + 0.01 * np.sin(u * 40) * np.cos(v * 30) + 0.02 * np.exp(-(u ** 2 + v ** 2) / 0.001)
    surf = np.column_stack([u.ravel(), v.ravel(), z.ravel()])  # first scanner frame
    T_true = make_T(Rotation.from_euler("xyz", [2.0, -3.0, 25.0], degrees=True).as_matrix(), [0.01, -0.02, 0.005])
    pts_i = (surf - T_true[:3, 3]) @ T_true[:3, :3] + rng.normal(0, 1e-4, surf.shape)  # the same surface seen from i
    T_init = T_true @ make_T(Rotation.from_rotvec([0.0, 0.004, 0.002]).as_matrix(), [0.002, 0.001, -0.001])
    c0 = np.array([0.0, 0.0, 0.67])
    ci = (inv(T_true) @ np.append(c0, 1.0))[:3]
    T, fit, rmse = register_to_first(surf, pts_i, T_init, c0, ci, 0.12, 0.002)
    dt, dr = pose_error(T, T_true)
    assert dt < 0.1e-3 and math.degrees(dr) < 0.02, (dt, math.degrees(dr))
    assert fit > 0.9 and rmse < 1.2e-3  # Open3D's RMSE is to the nearest 2 mm-voxel point, not the plane


def test_candidate_views_look_at_the_centre_from_the_standoff():
    cfg = HandEyeConfig(standoff_m=0.6, max_tilt_deg=30.0, roll_spread_deg=70.0)
    c, n = np.array([0.5, 0.0, -0.1]), np.array([0.0, 0.0, 1.0])
    Ts = view_targets(c, n, np.array([1.0, 0.0, 0.0]), cfg)
    assert len(Ts) == 24
    tilts, rolls = [], []
    for T in Ts:
        eye, z = T[:3, 3], T[:3, 2]
        assert np.linalg.norm(eye - c) == pytest.approx(0.6)
        assert np.allclose(z, (c - eye) / np.linalg.norm(c - eye))
        tilts.append(math.degrees(math.acos(-z @ n)))
        rolls.append(math.degrees(math.atan2(T[1, 0], T[0, 0])))
    assert max(tilts) == pytest.approx(30.0, abs=1e-6) and min(tilts) > 5.0
    assert max(rolls) - min(rolls) > 90.0  # roll diversity is what conditions the translation


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_calibrate_on_the_bench_finds_the_injected_error(tmp_path, e2e_timing_config):
    out = tmp_path / "handeye.toml"
    js = tmp_path / "handeye.json"
    cmd = [sys.executable, "-m", "woundscan.acquisition.cli", "calibrate", "--sim", "--config", str(e2e_timing_config),
           "--scene", "seymour-stage3", "--seed", "1", "--poses", "10", "--save", str(out), "--json", str(js),
           # real time: the bench's timing budget refuses faster scales (the arm server's watchdog counts
           # sim seconds); the default residual bound: the joint zeros are fitted with the hand-eye now
           "--time-scale", "1",
           "--out", str(tmp_path / "scans"), "--quiet"]
    env = dict(os.environ, PYTHONPATH=str(REPO))
    p = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=560)
    assert p.returncode == 0, f"{p.stdout}\n{p.stderr[-3000:]}"
    r = json.loads(js.read_text())
    t = r["sim_truth"]
    # the bench injects exactly 1 mm / 0.2° and joint zeros of σ 0.02°. Fitting the joint zeros with the
    # hand-eye (issue 19.1), seed 0 measured 0.033 mm / 0.010° after (0.74 mm left by the hand-eye alone
    # on the last tree), the observable zeros to 0.0064° RMS of 0.0195° injected
    assert t["error_before_mm"] == pytest.approx(1.0, abs=1e-6) and t["error_before_deg"] == pytest.approx(0.2, abs=1e-6)
    assert t["error_after_mm"] < 0.12 and t["error_after_deg"] < 0.03, t
    assert r["kinematic"]["ok"] and r["kinematic"]["not_observable"] == ["joint_1_zero", "joint_7_zero"]
    # with the joints averaged over each scan (~250 samples): three runs 0.041-0.044 mm / 0.005° and
    # the zeros to 0.0044-0.0054° RMS of 0.0160° (a single sample per view: 0.125-0.202 mm, 0.0112°)
    assert t["joint_offsets_error_rms_deg"] < 0.5 * t["joint_offsets_rms_deg"], t
    assert min(v["q_samples"] for v in r["views"]) >= 50 and max(v["hold_spread_rad"] for v in r["views"]) < 2e-3
    assert sum(v["used"] for v in r["views"]) >= 7
    # the written section is a valid station config and holds the answer
    from woundscan.acquisition.settings import load_config

    cfg = load_config(out, {})
    assert np.allclose(cfg.calibration.T_flange_scanner, r["T_flange_scanner"], atol=1e-9)
    assert np.allclose(np.degrees(cfg.kinematics.joint_offsets_rad), r["kinematic"]["joint_offsets_deg"], atol=1e-6)
    assert cfg.model.registration.self_calibrate_hand_eye is False
    assert "sim: error to the bench's true calibration" in p.stdout


def test_calibrate_refuses_to_overwrite_bad_pose_counts_and_an_unconfirmed_hardware_bed(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(REPO))
    existing = tmp_path / "handeye.toml"
    existing.write_text("# keep\n")
    for args, needle in ((["--sim", "--save", str(existing)], "file exists"), (["--sim", "--poses", "2"], "--poses 2"),
                         (["--sim", "--max-residual-mm", "0"], "--max-residual-mm 0.0: Input should be greater than 0"),
                         (["--config", str(REPO / "station.hardware.example.toml")], "--no-patient")):
        p = subprocess.run([sys.executable, "-m", "woundscan.acquisition.cli", "calibrate", *args], cwd=REPO, env=env,
                           capture_output=True, text=True, timeout=120)
        assert p.returncode != 0 and needle in p.stderr, (p.stdout, p.stderr)
        assert len(p.stderr.strip().splitlines()) == 1, p.stderr
    assert existing.read_text() == "# keep\n"
