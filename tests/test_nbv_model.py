"""ReconstructionModel and ScanFrame → ViewData: fusion, labels, rejection, edges and their resolution."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from woundscan.core.transforms import apply, perturb, pose_error
from woundscan.nbv.convert import UNKNOWN_LABEL, ConvertConfig, labels_from_projection, scan_to_view
from woundscan.nbv.metrics import GroundTruth, accuracy, coverage, visible_surface_mask
from woundscan.nbv.model import ModelConfig, ReconstructionModel
from woundscan.nbv.registration import RegistrationConfig
from woundscan.nbv.types import Box, PointClass
from test_nbv_registration import PHOXI_HALF_CROP, VOI, WOUND, SynthBench


@pytest.fixture(scope="module")
def torso():
    b = SynthBench.torso()
    poses = [b.pose(0, 0), b.pose(90, 25), b.pose(-90, 25)]
    rendered = [b.render(P, seed=k) for k, P in enumerate(poses)]
    return b, poses, rendered


@pytest.fixture(scope="module")
def fused(torso):
    """Three views with 2 mm / 1° prior errors after the first, wound labels projected."""
    b, poses, rendered = torso
    m = ReconstructionModel(VOI)
    rng = np.random.default_rng(11)
    results = []
    for k, (P, (frame, labels)) in enumerate(zip(poses, rendered)):
        T_prior = P if k == 0 else perturb(P, 0.002, math.radians(1.0), rng)
        results.append(m.add_view(scan_to_view(frame, k, T_prior, labels=labels)))
    return m, results


def test_views_fuse_accurately_and_cover_the_visible_wound(torso, fused):
    b, poses, _ = torso
    m, results = fused
    assert all(r.accepted for r in results), [r.reason for r in results]
    assert m.last_pose_graph is not None and m.last_pose_graph.applied
    for v, P in zip(m.views, poses):
        dt, dr = pose_error(v.T_base_scanner, P)
        assert dt <= 0.2e-3 and math.degrees(dr) <= 0.05
    gt = GroundTruth(b.V, b.T, b.tri_labels)
    cloud = m.fused_cloud(0.001)
    acc = accuracy(cloud.points, gt, m.voi)
    assert acc.n_points > 5000 and acc.rms_m <= 0.1e-3, acc
    samples = gt.wound_samples(spacing_m=0.0005, seed=0)
    seen = visible_surface_mask(samples, gt, poses, PHOXI_HALF_CROP)
    assert seen.mean() > 0.9
    assert coverage(samples, cloud.points, mask=seen).at(0.001) >= 0.98
    # one point per voxel, unit normals facing the scanners (up, on this phantom), every point from a view
    ijk = np.floor(cloud.points / 0.001).astype(np.int64)
    assert len(np.unique(ijk, axis=0)) == len(cloud)
    assert np.allclose(np.linalg.norm(cloud.normals, axis=1), 1.0) and np.mean(cloud.normals[:, 2] > 0) > 0.99
    assert cloud.views.min() >= 1 and cloud.views.max() <= 3
    assert m.voi.contains(cloud.points).all()


def test_the_anchor_report_says_why_the_priors_were_kept(fused):
    m, _ = fused
    a = m.last_anchor
    # three views: too few for the hand-eye estimate's leave-one-out check, so the priors place the model
    assert a is not None and a.n_views == 3 and not a.hand_eye_estimated, a
    assert a.reason == "hand-eye not estimated: 3 views, the leave-one-out check needs 4"
    np.testing.assert_array_equal(a.hand_eye, np.eye(4))
    assert len(m.registration.anchor_reports) == 3
    # so the placement is not verified yet: the planner keeps scanning (PlannerConfig.anchor_min_views)
    assert not m.placement_verified
    assert not ReconstructionModel(VOI).placement_verified  # no view yet
    # a station that trusts its calibration, or the seed's first-view anchor, has nothing to verify
    for reg in ({"self_calibrate_hand_eye": False}, {"anchor": "first_view"}):
        cfg = ModelConfig(registration=RegistrationConfig(**reg))
        assert ReconstructionModel(VOI, cfg).placement_verified, reg


def test_labels_follow_the_views_majority(torso, fused):
    b, _, _ = torso
    m, _ = fused
    gt = GroundTruth(b.V, b.T, b.tri_labels)
    cloud = m.fused_cloud(0.001)
    known = cloud.labels != UNKNOWN_LABEL
    assert known.mean() > 0.99
    # the true label of the closest triangle (ray-cast scene) vs the fused majority label
    ans = gt.raycasting.compute_closest_points(np.asarray(cloud.points[known], dtype=np.float32))
    true = b.tri_labels[ans["primitive_ids"].numpy().astype(np.int64)]
    assert np.mean(true == cloud.labels[known]) > 0.97
    assert set(np.unique(m.labels)) <= {0, 1} and (m.labels == 1).sum() > 1000


def test_model_points_are_measured_points_with_provenance(fused):
    m, _ = fused
    views = {v.index: v for v in m.views}
    assert len(m.points) == len(m.normals) == len(m.classes) == len(m.view_index) == len(m.pixels)
    assert m.voi.contains(m.points).all()
    rng = np.random.default_rng(0)
    for i in rng.choice(len(m.points), 200, replace=False):
        v = views[int(m.view_index[i])]
        j = np.flatnonzero(np.all(v.pixels == m.pixels[i], axis=1))
        assert len(j) == 1
        np.testing.assert_allclose(apply(v.T_base_scanner, v.points[j[0]].astype(np.float64)), m.points[i],
                                   atol=1e-6)
    # sampled on the 1 mm model grid: no two model points share a voxel
    ijk = np.floor((m.points - m.context.lo) / m.config.classify.point_voxel_m).astype(np.int64)
    assert len(np.unique(ijk, axis=0)) == len(m.points)
    assert np.mean(m.classes == PointClass.CORE) > 0.8 and m.density.min() >= 1


def test_fused_cloud_round_trips_through_a_ply_file(fused, tmp_path):
    import open3d as o3d

    m, _ = fused
    cloud = m.fused_cloud(0.001)
    path = str(tmp_path / "cloud.ply")
    assert o3d.t.io.write_point_cloud(path, cloud.to_open3d())
    back = o3d.t.io.read_point_cloud(path)
    np.testing.assert_allclose(back.point.positions.numpy(), cloud.points, atol=1e-9)
    np.testing.assert_array_equal(back.point.labels.numpy().ravel(), cloud.labels)
    # the same input gives the same cloud, point for point
    again = m.fused_cloud(0.001)
    np.testing.assert_array_equal(again.points, cloud.points)


def test_a_rejected_view_never_touches_the_model(torso, fused):
    b, poses, rendered = torso
    m, _ = fused
    before = (m.points.copy(), m.classes.copy(), [v.T_base_scanner.copy() for v in m.views], m.revision)
    far = poses[1].copy()
    far[:3, 3] += (0.04, 0.0, 0.0)
    r = m.add_view(scan_to_view(rendered[1][0], 7, far))
    assert not r.accepted and r.reason and m.results[-1] is r
    assert m.revision == before[3] and len(m.views) == 3
    np.testing.assert_array_equal(m.points, before[0])
    np.testing.assert_array_equal(m.classes, before[1])
    for v, T in zip(m.views, before[2]):
        np.testing.assert_array_equal(v.T_base_scanner, T)
    with pytest.raises(ValueError, match="already accepted"):
        m.add_view(scan_to_view(rendered[0][0], 0, poses[0]))
    # a scan with nothing valid in it is rejected, not an exception
    empty = dataclasses.replace(rendered[0][0], points=np.full_like(rendered[0][0].points, np.nan))
    r = m.add_view(scan_to_view(empty, 8, poses[0]))
    assert not r.accepted and r.reason.startswith("too few points") and m.revision == before[3]


# ---------------------------------------------------------------- edges on a step
STEP_C = np.array([0.45, 0.0, -0.20])


def _step_bench() -> SynthBench:
    """A 20 mm step along y at x = 0.45 m (the high side at +x), with a little relief along y."""
    xs, ys = np.arange(0.30, 0.60 + 1e-9, 0.001), np.arange(-0.15, 0.15 + 1e-9, 0.001)
    X, Y = np.meshgrid(xs, ys)
    Z = np.where(X > 0.45, -0.18, -0.20) + 0.002 * np.sin(Y * 60)
    V = np.column_stack([X.ravel(), Y.ravel(), Z.ravel()])
    ny, nx = X.shape
    i = (np.arange(ny - 1)[:, None] * nx + np.arange(nx - 1)[None, :]).ravel()
    T = np.concatenate([np.column_stack([i, i + 1, i + nx]), np.column_stack([i + 1, i + nx + 1, i + nx])])
    return SynthBench(V, T)


@pytest.fixture(scope="module")
def step():
    b = _step_bench()
    poses = {"above": SynthBench.pose(0, 0, 0.65, STEP_C), "almost_above": SynthBench.pose(180, 3, 0.65, STEP_C),
             "into_wall": SynthBench.pose(180, 50, 0.65, STEP_C), "behind": SynthBench.pose(0, 50, 0.65, STEP_C)}
    return b, poses, {k: b.render(P, seed=i)[0] for i, (k, P) in enumerate(poses.items())}


def _step_model(step, names, strip_edges=False):
    _, poses, frames = step
    m = ReconstructionModel(Box(STEP_C - (0.02, 0.02, 0.03), STEP_C + (0.02, 0.02, 0.03)))
    for k, n in enumerate(names):
        v = scan_to_view(frames[n], k, poses[n])
        if strip_edges:
            v = dataclasses.replace(v, edge=None)
        assert m.add_view(v).accepted
    return m


def test_a_step_yields_edge_points_along_it_with_view_pixels(step):
    m = _step_model(step, ["above"])
    e = m.edge_points()
    assert len(e) > 50 and np.all(np.abs(e.points[:, 0] - 0.45) < 0.002)  # on the step line, both sides
    assert np.ptp(e.points[:, 1]) > 0.03  # along its whole length in the VOI
    assert np.all(e.view_index == 0) and e.pixels.shape == (len(e), 2)
    v = m.views[0]
    px = {tuple(p) for p in v.pixels[v.edge]}
    assert all(tuple(p) in px for p in e.pixels)  # every edge point is an edge pixel of its view
    # synthetic views without edge flags get them from their organised grid
    m2 = _step_model(step, ["above"], strip_edges=True)
    assert abs(len(m2.edge_points()) - len(e)) <= 0.1 * len(e)


def test_edges_persist_until_a_view_sees_the_hidden_surface(step):
    n0 = len(_step_model(step, ["above"]).edge_points())
    # nearly the same direction, or from the side where the wall stays hidden: still edges
    assert len(_step_model(step, ["above", "almost_above"]).edge_points()) >= n0
    assert len(_step_model(step, ["above", "behind"]).edge_points()) >= n0
    # a view looking into the wall measures the step as continuous surface: resolved
    m = _step_model(step, ["above", "into_wall"])
    assert len(m.edge_points()) <= 0.05 * n0
    assert m.classes.size and np.mean(m.classes == PointClass.CORE) > 0.9



def test_classes_are_computed_once_per_revision(step, monkeypatch):
    import woundscan.nbv.model as model_mod

    m = _step_model(step, ["above"])
    calls = []
    real = model_mod.classify_points

    def counting(*a, **k):
        calls.append(1)
        return real(*a, **k)

    monkeypatch.setattr(model_mod, "classify_points", counting)
    first = m.classify()
    again = m.classify()
    assert len(calls) == 1 and again is first and m.classes is first  # the planner's call is free
    forced = m.classify(force=True)
    assert len(calls) == 2 and np.array_equal(forced, first)
    n_edges = len(m.edge_points())
    _, poses, frames = step
    assert m.add_view(scan_to_view(frames["into_wall"], 1, poses["into_wall"])).accepted
    after = m.classify()  # a new view: new points, new classes (the step's edges are resolved)
    assert len(calls) == 3 and len(after) == len(m.points) != len(first)
    assert len(m.edge_points()) < n_edges


@pytest.mark.parametrize("big", [False, True])
def test_voxel_order_is_the_lexsort_order(big):
    from woundscan.nbv.model import _voxel_order

    rng = np.random.default_rng(3)
    n = 20000
    key = rng.integers(0, 2 ** 40 if big else 3000, n)  # 2**40 voxels: too wide to pack, lexsort fallback
    edge = rng.random(n) < 0.1
    pos = rng.integers(0, 6, n).astype(np.int32)
    local = rng.permutation(2 ** 22)[:n].astype(np.int64)
    np.testing.assert_array_equal(_voxel_order(key, edge, pos, local), np.lexsort((local, pos, ~edge, key)))

# ---------------------------------------------------------------- conversion
def test_scan_to_view_keeps_pixels_normals_colours_and_labels(torso):
    _, poses, rendered = torso
    frame, labels = rendered[0]
    v = scan_to_view(frame, 3, poses[0], labels=labels)
    assert v.index == 3 and v.grid_shape == frame.points.shape[:2]
    n = int(frame.valid.sum())
    assert len(v.points) == len(v.normals) == len(v.pixels) == len(v.edge) == len(v.colors) == n
    np.testing.assert_array_equal(frame.points[v.pixels[:, 0], v.pixels[:, 1]], v.points)
    assert np.all(np.diff(v.pixels[:, 0] * frame.points.shape[1] + v.pixels[:, 1]) > 0)  # row-major
    assert np.all(np.einsum("ij,ij->i", v.normals, v.points) < 0)  # facing the scanner
    np.testing.assert_allclose(v.colors, 0.5)  # the scan's intensity as grey
    np.testing.assert_array_equal(v.labels, labels[frame.valid])
    # per-valid-pixel arrays (what woundscan.acquisition.station.projection returns) are accepted too, NaN colour → grey
    col = np.tile([1.0, 0.0, 0.0], (n, 1)).astype(np.float32)
    col[:10] = np.nan
    v2 = scan_to_view(frame, 3, poses[0], colors=col, labels=labels[frame.valid])
    np.testing.assert_allclose(v2.colors[:10], 0.5)
    np.testing.assert_allclose(v2.colors[10:], np.tile([1.0, 0.0, 0.0], (n - 10, 1)))
    np.testing.assert_array_equal(v2.labels, v.labels)
    with pytest.raises(ValueError, match="labels"):
        scan_to_view(frame, 3, poses[0], labels=np.zeros(5, np.int32))


def test_scan_to_view_fills_missing_normals_and_strides(torso):
    _, poses, rendered = torso
    frame = rendered[0][0]
    nrm = frame.normals.copy()
    nrm[::2] = np.nan  # half the rows came without normals
    f2 = dataclasses.replace(frame, normals=nrm)
    v = scan_to_view(f2, 0, poses[0])
    assert np.isfinite(v.normals).all()
    ref = scan_to_view(frame, 0, poses[0])
    cos = np.einsum("ij,ij->i", v.normals, ref.normals)
    assert np.median(cos) > 0.99  # estimated normals agree with the device's
    vs = scan_to_view(frame, 0, poses[0], cfg=ConvertConfig(stride=2))
    assert vs.grid_shape == (240, 320) and abs(len(vs.points) - len(ref.points) / 4) < 0.02 * len(ref.points)


def test_labels_from_projection():
    mask = np.array([True, True, False, False, True])
    tissue = np.array([2, 0, 3, 0, 1], np.uint8)
    visible = np.array([True, True, True, True, False])
    assert labels_from_projection(mask, tissue, visible).tolist() == [2, 1, 0, 0, UNKNOWN_LABEL]
    assert labels_from_projection(mask, None, visible).tolist() == [1, 1, 0, 0, UNKNOWN_LABEL]


def test_model_rejects_a_degenerate_detection_box_and_starts_empty():
    with pytest.raises(ValueError, match="lo < hi"):
        ReconstructionModel(Box(WOUND, WOUND))
    m = ReconstructionModel(VOI, ModelConfig(voi_margin_m=0.02))
    assert np.allclose(m.voi.lo, VOI.lo - 0.02)
    assert m.points.shape == (0, 3) and len(m.classes) == 0 and len(m.edge_points()) == 0
    assert len(m.fused_cloud()) == 0 and m.views == []
