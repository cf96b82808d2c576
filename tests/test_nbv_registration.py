"""Registration: known perturbations recovered, reproducible, bad views rejected, pose graph applied.

Also home of the small synthetic bench the nbv tests share (``SynthBench``): a torso-like surface
with a steep-walled crater wound on a mattress, and a PhoXi-like renderer (Open3D ray casting
from the camera, projector shadowing, grazing-angle dropout, 0.1 mm depth noise) — independent
of the full simulator so these tests pin the algorithms, not the sim.
"""

from __future__ import annotations

import math

import numpy as np
import open3d as o3d
import pytest

from woundscan.core.config import validate
from woundscan.core.errors import ConfigError
from woundscan.drivers.phoxi.convert import PHOXI_M_HALF, PHOXI_M_PROJECTOR_IN_SCANNER_M, PHOXI_M_RANGE_M
from woundscan.core.transforms import apply, inv, look_at, perturb, pose_error
from woundscan.core.types import CameraIntrinsics, ScanFrame
from woundscan.nbv.convert import scan_to_view
from woundscan.nbv.registration import MultiViewRegistration, RegistrationConfig
from woundscan.nbv.types import Box

WOUND = np.array([0.45, 0.0, -0.16])
# The central 640×480 of the PhoXi M at half resolution: the same 0.7 mm footprint at 0.65 m and
# wide enough (0.45 × 0.34 m) for the registration box, at 40 % of the rays.
PHOXI_HALF_CROP = CameraIntrinsics(640, 480, PHOXI_M_HALF.fx, PHOXI_M_HALF.fy,
                                   PHOXI_M_HALF.cx - (PHOXI_M_HALF.width - 640) / 2,
                                   PHOXI_M_HALF.cy - (PHOXI_M_HALF.height - 480) / 2)


def torso_mesh(step_m: float = 0.002, crater_depth_m: float = 0.012, crater_radius_m: float = 0.025):
    """(vertices, triangles, vertex labels): a half-cylinder 'torso' with skin relief and a crater."""
    xs = np.arange(0.25, 0.65 + 1e-9, step_m)
    ys = np.arange(-0.22, 0.22 + 1e-9, step_m)
    X, Y = np.meshgrid(xs, ys)
    R, cx = 0.17, 0.45
    dx = np.clip(X - cx, -R * 0.999, R * 0.999)
    Z = np.maximum(-0.32 + np.sqrt(R ** 2 - dx ** 2), -0.30)
    Z += 0.004 * np.sin(X * 40) * np.cos(Y * 25)  # relief: all six DoF constrained away from the wound
    r = np.hypot((X - cx) / 1.3, Y - 0.01)
    Z -= crater_depth_m * np.clip((crater_radius_m - r) / 0.004, 0, 1)  # 4 mm-wide steep wall
    lab = (r < crater_radius_m + 0.002).astype(np.int32)
    V = np.column_stack([X.ravel(), Y.ravel(), Z.ravel()])
    ny, nx = X.shape
    i = (np.arange(ny - 1)[:, None] * nx + np.arange(nx - 1)[None, :]).ravel()
    T = np.concatenate([np.column_stack([i, i + 1, i + nx]), np.column_stack([i + 1, i + nx + 1, i + nx])])
    m0 = len(V)
    V = np.vstack([V, [[0.15, -1, -0.30], [1.15, -1, -0.30], [1.15, 1, -0.30], [0.15, 1, -0.30]]])
    T = np.vstack([T, [[m0, m0 + 1, m0 + 2], [m0, m0 + 2, m0 + 3]]])
    return V, T.astype(np.int64), np.concatenate([lab.ravel(), np.zeros(4, np.int32)])


class SynthBench:
    """A mesh in the base frame and a PhoXi-like renderer over it."""

    def __init__(self, V, T, vertex_labels=None) -> None:
        self.V, self.T = np.asarray(V, float), np.asarray(T, np.int64)
        vl = np.zeros(len(self.V), np.int32) if vertex_labels is None else np.asarray(vertex_labels)
        self.tri_labels = vl[self.T].max(axis=1).astype(np.int64)
        self.rs = o3d.t.geometry.RaycastingScene()
        self.rs.add_triangles(o3d.core.Tensor(self.V.astype(np.float32)), o3d.core.Tensor(self.T.astype(np.uint32)))

    @classmethod
    def torso(cls) -> "SynthBench":
        return cls(*torso_mesh())

    @staticmethod
    def pose(az_deg: float, el_deg: float, standoff_m: float = 0.65, target=WOUND) -> np.ndarray:
        a, e = math.radians(az_deg), math.radians(el_deg)
        eye = np.asarray(target) + standoff_m * np.array([math.sin(e) * math.cos(a), math.sin(e) * math.sin(a),
                                                          math.cos(e)])
        return look_at(eye, target, up_hint=(1.0, 0.0, 0.0))

    def render(self, T_base_scanner, intr: CameraIntrinsics = PHOXI_HALF_CROP, noise_m: float = 1e-4, seed: int = 0,
               max_incidence_deg: float = 80.0) -> tuple[ScanFrame, np.ndarray]:
        """(scan, per-pixel label grid with -1 where unmeasured)."""
        rng = np.random.default_rng(seed)
        d_cam = intr.pixel_rays().reshape(-1, 3)
        Rm, o = T_base_scanner[:3, :3], T_base_scanner[:3, 3]
        d = d_cam @ Rm.T
        ans = self.rs.cast_rays(o3d.core.Tensor(np.hstack([np.broadcast_to(o, d.shape), d]).astype(np.float32)))
        t = ans["t_hit"].numpy().astype(np.float64)
        n = ans["primitive_normals"].numpy().astype(np.float64)
        prim = ans["primitive_ids"].numpy().astype(np.int64)
        hit = np.isfinite(t)
        p = o + d * np.where(hit, t, 0.0)[:, None]
        n[np.einsum("ij,ij->i", n, d) > 0] *= -1
        cos_max = math.cos(math.radians(max_incidence_deg))
        ok = hit & (-np.einsum("ij,ij->i", n, d) > cos_max)
        pj = apply(T_base_scanner, np.asarray(PHOXI_M_PROJECTOR_IN_SCANNER_M))
        hi = np.flatnonzero(ok)
        v = pj - p[hi]
        v /= np.linalg.norm(v, axis=1)[:, None]
        occ = self.rs.test_occlusions(o3d.core.Tensor(np.hstack([p[hi] + v * 2e-4, v]).astype(np.float32)),
                                      tnear=0.0, tfar=10.0).numpy()
        ok[hi[occ | (np.einsum("ij,ij->i", n[hi], v) <= cos_max)]] = False
        pc = apply(inv(T_base_scanner), p) + d_cam * rng.normal(0.0, noise_m, len(p))[:, None]
        ok &= (pc[:, 2] > PHOXI_M_RANGE_M[0]) & (pc[:, 2] < PHOXI_M_RANGE_M[1])
        h, w = intr.height, intr.width
        pts = np.where(ok[:, None], pc, np.nan).astype(np.float32).reshape(h, w, 3)
        nrm = np.where(ok[:, None], n @ Rm, np.nan).astype(np.float32).reshape(h, w, 3)
        frame = ScanFrame(pts, nrm, np.where(ok, 0.5, 0.0).astype(np.float32).reshape(h, w),
                          ok.astype(np.float32).reshape(h, w), 0.0, 0, intr)
        labels = np.where(ok, self.tri_labels[np.where(hit, prim, 0)], -1).reshape(h, w).astype(np.int32)
        return frame, labels


@pytest.fixture(scope="module")
def bench():
    b = SynthBench.torso()
    # the fourth and fifth views tilt about a second axis (hand-eye self-calibration needs two, and
    # the leave-one-out check needs either of them to be enough)
    poses = [b.pose(0, 0), b.pose(90, 25), b.pose(-90, 25), b.pose(180, 25), b.pose(0, 25)]
    frames = [b.render(P, seed=k)[0] for k, P in enumerate(poses)]
    return b, poses, frames


VOI = Box(WOUND - 0.035, WOUND + 0.035)


def _mvr(**kw) -> MultiViewRegistration:
    return MultiViewRegistration(RegistrationConfig(**kw), VOI)


def _register(mvr, k, frame, T_prior):
    v = scan_to_view(frame, k, T_prior)
    return mvr.register(k, v.points, v.normals, T_prior)


def test_recovers_5mm_3deg_perturbation_to_sub_0_2mm(bench):
    _, poses, frames = bench
    T_bad = perturb(poses[1], 0.005, math.radians(3.0), np.random.default_rng(7))
    assert pose_error(T_bad, poses[1])[0] == pytest.approx(0.005)
    mvr = _mvr()
    r0 = _register(mvr, 0, frames[0], poses[0])
    assert r0.accepted and r0.fitness == 1.0
    r1 = _register(mvr, 1, frames[1], T_bad)
    assert r1.accepted, r1.reason
    dt, dr = pose_error(r1.T_base_scanner, poses[1])
    assert dt <= 0.2e-3 and math.degrees(dr) <= 0.05, (dt, math.degrees(dr))
    # the reported correction is the perturbation it undid
    assert r1.correction_rotation_rad == pytest.approx(math.radians(3.0), abs=math.radians(0.05))
    assert r1.fitness > 0.5 and 0 < r1.inlier_rmse_m < 1.5e-3


@pytest.fixture(scope="module")
def phantom_pair():
    """Two overlapping PhoXi-simulator scans (half resolution) of a built-in phantom, 25° apart."""
    from woundscan.drivers.phoxi.convert import native_to_scanframe
    from woundscan.mocks.phantoms import build_phantom, phantom_geometry
    from woundscan.mocks.phoxi_sim import PhoxiSim, PhoxiSimConfig
    from woundscan.mocks.world import SimErrorConfig, make_world

    name = "vinnie-neuropathic"
    g = phantom_geometry(name, 0)
    c, n = g.wound_center_base, g.wound_normal_base / np.linalg.norm(g.wound_normal_base)
    world = make_world(build_phantom(name, 0), SimErrorConfig.none(), seed=1, fk=lambda q: np.eye(4))
    sim = PhoxiSim(world, PhoxiSimConfig(resolution="half", time_scale=0.0))
    side = np.cross(n, [1.0, 0.0, 0.0])
    side /= np.linalg.norm(side)
    tilt = math.radians(25.0)
    poses = [look_at(c + 0.65 * d, c, (1.0, 0.0, 0.0)) for d in (n, math.cos(tilt) * n + math.sin(tilt) * side)]
    frames = []
    for P in poses:
        world.set_T_base_flange(world.flange_for_scanner_pose(P, nominal=False))
        frames.append(native_to_scanframe(sim.render(), sim.intrinsics))
    voi = Box(np.minimum(g.rim_base.min(axis=0), c - 0.02) - 0.005, np.maximum(g.rim_base.max(axis=0), c) + 0.005)
    return poses, frames, voi


def test_recovers_5mm_3deg_on_simulated_phantom_scans(phantom_pair):
    poses, frames, voi = phantom_pair
    T_bad = perturb(poses[1], 0.005, math.radians(3.0), np.random.default_rng(2))
    answers = []
    for _ in range(2):
        mvr = MultiViewRegistration(RegistrationConfig(), voi)
        _register(mvr, 0, frames[0], poses[0])
        r = _register(mvr, 1, frames[1], T_bad)
        assert r.accepted, r.reason
        dt, dr = pose_error(r.T_base_scanner, poses[1])
        assert dt <= 0.2e-3 and math.degrees(dr) <= 0.05, (dt, math.degrees(dr))
        answers.append(r.T_base_scanner)
    dt, dr = pose_error(answers[0], answers[1])
    assert dt <= 1e-6 and dr <= 1e-6


def test_same_answer_across_runs_including_ransac(bench):
    _, poses, frames = bench
    T_bad = perturb(poses[1], 0.005, math.radians(3.0), np.random.default_rng(7))
    answers = []
    for _ in range(2):
        mvr = _mvr(prior_min_fitness=1.0)  # forces the RANSAC + FPFH candidate on every view
        _register(mvr, 0, frames[0], poses[0])
        answers.append(_register(mvr, 1, frames[1], T_bad).T_base_scanner)
    dt, dr = pose_error(answers[0], answers[1])
    assert dt <= 1e-6 and dr <= 1e-6


def test_global_registration_rescues_a_prior_icp_cannot_fix(bench):
    _, poses, frames = bench
    # 25 mm / 5° off: ICP from the prior slides into a wrong minimum, RANSAC + FPFH does not
    T_bad = perturb(poses[1], 0.025, math.radians(5.0), np.random.default_rng(1))
    mvr = _mvr()
    _register(mvr, 0, frames[0], poses[0])
    r = _register(mvr, 1, frames[1], T_bad)
    assert r.accepted and r.used_global, r.reason
    dt, dr = pose_error(r.T_base_scanner, poses[1])
    assert dt <= 0.2e-3 and math.degrees(dr) <= 0.05


def test_rejects_views_that_cannot_be_registered(bench):
    b, poses, frames = bench
    mvr = _mvr()
    _register(mvr, 0, frames[0], poses[0])
    # a prior 40 mm off: whatever registration finds is a larger correction than the arm can be off by
    far = poses[1].copy()
    far[:3, 3] += (0.04, 0.0, 0.0)
    r = _register(mvr, 1, frames[1], far)
    assert not r.accepted and ("correction too large" in r.reason or "low fitness" in r.reason), r.reason
    # a view whose scan misses the registration box entirely
    away = b.pose(0, 0, target=WOUND + (0.0, 0.6, 0.0))
    f_away, _ = b.render(away)
    r = _register(mvr, 2, f_away, away)
    assert not r.accepted and r.reason.startswith("too few points")
    assert mvr.view_ids == [0] and len(mvr.poses) == 1


def test_pose_graph_from_the_third_view(bench):
    _, poses, frames = bench
    mvr = _mvr()
    rng = np.random.default_rng(3)
    for k in range(3):
        T_prior = poses[k] if k == 0 else perturb(poses[k], 0.002, math.radians(1.0), rng)
        r = _register(mvr, k, frames[k], T_prior)
        assert r.accepted, r.reason
        if k < 2:
            assert mvr.last_pose_graph is None
    rep = mvr.last_pose_graph
    assert rep is not None and rep.applied and rep.n_nodes == 3 and rep.n_edges == 3, rep
    np.testing.assert_allclose(mvr.poses[0], poses[0], atol=1e-12)  # the reference node stays
    for T, P in zip(mvr.poses, poses):
        dt, dr = pose_error(T, P)
        assert dt <= 0.2e-3 and math.degrees(dr) <= 0.05


def _wound_error(T, T_true) -> float:
    """How far a pose misplaces the wound (what accuracy and coverage feel)."""
    return float(np.linalg.norm(apply(T, apply(inv(T_true), WOUND)) - WOUND))


def test_a_constant_hand_eye_error_is_estimated_from_the_views(bench):
    _, poses, frames = bench
    E_true = perturb(np.eye(4), 0.001, math.radians(0.2), np.random.default_rng(5))  # T_nominal_true
    priors = [P @ inv(E_true) for P in poses]  # what the nominal calibration reports
    assert all(_wound_error(T, P) > 1.0e-3 for T, P in zip(priors, poses))
    mvr = _mvr()
    for k in range(5):
        assert _register(mvr, k, frames[k], priors[k]).accepted
        a = mvr.last_anchor
        if k < 3:  # too few views for the leave-one-out check: the consensus of the priors, E = I
            assert not a.hand_eye_estimated and "leave-one-out check needs 4" in a.reason, a
        elif k == 3:  # only view 3 tilts about the second axis: without it the solve is degenerate
            assert not a.hand_eye_estimated and "leaving out view 3" in a.reason, a
            np.testing.assert_array_equal(mvr.hand_eye, np.eye(4))
    assert len(mvr.anchor_reports) == 5
    assert a.hand_eye_estimated and a.inliers == [0, 1, 2, 3, 4] and a.reason == "", a
    assert a.conditioning_deg > 8.0 and a.residual_m <= 0.1e-3 and a.loo_spread_m <= 0.1e-3, a
    assert _wound_error(mvr.hand_eye, E_true) <= 0.15e-3
    assert math.degrees(pose_error(mvr.hand_eye, E_true)[1]) <= 0.02
    for T, P in zip(mvr.poses, poses):  # the seed's first-view anchoring would leave > 1 mm here
        assert _wound_error(T, P) <= 0.2e-3
    # the seed's behaviour on request: the first prior fixes the model
    first = _mvr(anchor="first_view")
    _register(first, 0, frames[0], priors[0])
    np.testing.assert_allclose(first.poses[0], priors[0], atol=1e-12)


def _anchored(view_dirs, E_true, noise=(0.0, 0.0), seed=0, **kw) -> tuple[MultiViewRegistration, list]:
    """Anchoring alone on exact registrations: views looking at the wound from (azimuth, elevation)
    in degrees, priors off by the constant hand-eye error ``E_true`` plus per-view pose noise
    (translation m, rotation rad: the measured joints), the registered model off by an arbitrary
    rigid offset (registration fixes the views only relative to each other)."""
    rng = np.random.default_rng(seed)
    truth = [SynthBench.pose(az, el) for az, el in view_dirs]
    G = perturb(np.eye(4), 0.003, math.radians(0.5), rng)
    mvr = _mvr(**kw)
    for k, T in enumerate(truth):
        P = T @ inv(E_true)
        if noise[0] or noise[1]:
            P = perturb(P, noise[0], noise[1], rng)
        mvr.view_ids.append(k)
        mvr.priors.append(P)
        mvr.poses.append(G @ T)
    mvr.anchor()
    return mvr, truth


E_BENCH = perturb(np.eye(4), 0.001, math.radians(0.2), np.random.default_rng(5))  # the bench's 1 mm / 0.2°
WELL = [(0, 0), (90, 25), (-90, 25), (180, 25), (0, 25)]


def test_a_well_conditioned_view_set_recovers_the_injected_hand_eye_error():
    mvr, truth = _anchored(WELL, E_BENCH, noise=(0.05e-3, math.radians(0.005)))
    a = mvr.last_anchor
    assert a.hand_eye_estimated and a.reason == "" and a.inliers == [0, 1, 2, 3, 4], a
    assert _wound_error(mvr.hand_eye, E_BENCH) <= 0.15e-3
    assert math.degrees(pose_error(mvr.hand_eye, E_BENCH)[1]) <= 0.03
    assert max(_wound_error(T, P) for T, P in zip(mvr.poses, truth)) <= 0.2e-3  # 2.2 mm before
    # deterministic: the same inputs give the same placement bit for bit
    again, _ = _anchored(WELL, E_BENCH, noise=(0.05e-3, math.radians(0.005)))
    for T, T2 in zip(mvr.poses, again.poses):
        np.testing.assert_array_equal(T, T2)


def test_near_parallel_rotation_axes_are_refused_and_the_priors_kept():
    # every view tilts in (nearly) one plane: the relative rotation axes are within a few degrees
    near_parallel = [(0, 0), (90, 12), (90, 25), (-90, 12), (-88, 25), (92, 18)]
    mvr, truth = _anchored(near_parallel, E_BENCH)
    a = mvr.last_anchor
    assert not a.hand_eye_estimated and "poorly conditioned" in a.reason, a
    assert a.conditioning_deg < 8.0
    np.testing.assert_array_equal(mvr.hand_eye, np.eye(4))
    assert a.inliers == list(range(6))
    # the model sits where the priors agree it is: off by the hand-eye error, not by a solver's noise
    prior_err = [_wound_error(P, T) for P, T in zip(mvr.priors, truth)]
    for T, P, e in zip(mvr.poses, truth, prior_err):
        assert abs(_wound_error(T, P) - e) <= 0.2e-3
    # the same views plus one about the second axis: now the estimate is made (or refused for its consistency)
    ok, _ = _anchored(near_parallel + [(180, 25)], E_BENCH)
    assert ok.last_anchor.conditioning_deg > a.conditioning_deg


def test_the_estimate_is_refused_when_a_view_disagrees_or_it_hinges_on_one_view():
    # one view's prior 0.8 mm off on top of the common error (below the anchoring gate): no single
    # hand-eye error explains all priors, so the estimate is not applied
    mvr, _ = _anchored(WELL, E_BENCH)
    rng = np.random.default_rng(1)
    mvr.priors[2] = perturb(mvr.priors[2], 0.0008, 0.0, rng)
    a = mvr.anchor()
    assert not a.hand_eye_estimated and a.reason.startswith("hand-eye not applied: residual"), a
    assert a.residual_m > 0.5e-3
    # per-view pose noise of the measured joints (0.15 mm / 0.015°) amplified by views only 10° apart:
    # the leave-one-out answers disagree by more than the tolerance
    small_tilt = [(0, 0), (90, 10), (-90, 10), (180, 10), (0, 10)]
    noise = (0.15e-3, math.radians(0.015))
    noisy, _ = _anchored(small_tilt, E_BENCH, noise=noise, seed=3)
    b = noisy.last_anchor
    assert not b.hand_eye_estimated and "inconsistent, leaving out view 2" in b.reason, b
    assert b.loo_spread_m > max(0.2e-3, 0.3 * b.correction_m) and b.correction_m > 1.5e-3, b
    np.testing.assert_array_equal(noisy.hand_eye, np.eye(4))


def test_an_applied_estimate_is_kept_while_it_explains_the_priors_and_dropped_when_not():
    """Measured on the bench (stage 3): the estimate passed every check at 4 views, the 5-view solve
    failed the leave-one-out check, and falling back to the priors left 1.3 mm RMS instead of 0.15."""
    mvr, truth = _anchored(WELL, E_BENCH, noise=(0.05e-3, math.radians(0.005)))
    assert mvr.last_anchor.hand_eye_estimated and mvr.last_anchor.reason == "", mvr.last_anchor
    E_applied = mvr.hand_eye.copy()
    # a sixth view; a leave-one-out tolerance no solve meets stands in for a noisy one
    rng = np.random.default_rng(7)
    T5 = SynthBench.pose(45, 20)
    mvr.view_ids.append(5)
    mvr.priors.append(perturb(T5 @ inv(E_BENCH), 0.05e-3, math.radians(0.005), rng))
    mvr.poses.append(mvr.poses[0] @ inv(truth[0]) @ T5)
    mvr.cfg = mvr.cfg.model_copy(update={"hand_eye_loo_tolerance_m": 1e-9, "hand_eye_loo_ratio": 1e-6})
    a = mvr.anchor()
    assert a.hand_eye_estimated and a.reason.startswith("kept the previous hand-eye estimate"), a
    assert "inconsistent, leaving out view" in a.reason and a.inliers == [0, 1, 2, 3, 4, 5], a
    np.testing.assert_array_equal(mvr.hand_eye, E_applied)
    assert max(_wound_error(T, P) for T, P in zip(mvr.poses, truth + [T5])) <= 0.2e-3  # priors: > 2 mm
    # the station's error is gone (priors now exact): the old estimate no longer explains them
    mvr.priors = list(truth + [T5])
    a = mvr.anchor()
    assert not a.hand_eye_estimated and "kept" not in a.reason, a
    np.testing.assert_array_equal(mvr.hand_eye, np.eye(4))
    assert max(_wound_error(T, P) for T, P in zip(mvr.poses, truth + [T5])) <= 0.05e-3


def test_an_already_calibrated_prior_is_not_moved_by_the_noise_of_an_estimate():
    small_tilt = [(0, 0), (90, 10), (-90, 10), (180, 10), (0, 10)]
    noise = (0.15e-3, math.radians(0.015))
    mvr, truth = _anchored(small_tilt, np.eye(4), noise=noise, seed=3)
    a = mvr.last_anchor
    # the priors disagree only by their noise: no constant hand-eye error explains that
    assert not a.hand_eye_estimated and a.reason.startswith("hand-eye not applied: residual"), a
    assert max(_wound_error(T, P) for T, P in zip(mvr.poses, truth)) <= 0.3e-3
    # without the checks the estimate fits the noise and moves the model the wrong way
    ungated, _ = _anchored(small_tilt, np.eye(4), noise=noise, seed=3, hand_eye_max_residual_ratio=1.0,
                           hand_eye_loo_tolerance_m=0.01)
    assert ungated.last_anchor.hand_eye_estimated
    assert max(_wound_error(T, P) for T, P in zip(ungated.poses, truth)) > 0.6e-3


def test_config_ranges_are_enforced():
    with pytest.raises(ConfigError, match="robust_kernel"):
        validate(RegistrationConfig, {"robust_kernel": "gauss"})
    with pytest.raises(ConfigError, match="icp_distances_m"):
        validate(RegistrationConfig, {"icp_distances_m": [0.01, 0.5]})
    with pytest.raises(ConfigError, match="anchor"):
        validate(RegistrationConfig, {"anchor": "last_view"})
    with pytest.raises(ConfigError, match="hand_eye_method"):
        validate(RegistrationConfig, {"hand_eye_method": "tsai"})
    with pytest.raises(ConfigError, match="hand_eye_min_views"):
        validate(RegistrationConfig, {"hand_eye_min_views": 3})
    with pytest.raises(ConfigError, match="fine_voxel_m"):
        validate(RegistrationConfig, {"fine_voxel_m": 0.5})
