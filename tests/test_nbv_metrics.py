"""Ground-truth metrics with known answers: coverage, accuracy, sampling, visibility."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from woundscan.drivers.phoxi.convert import PHOXI_M_HALF, PHOXI_M_PROJECTOR_IN_SCANNER_M
from woundscan.core.transforms import apply, look_at
from woundscan.nbv.metrics import GroundTruth, ViewCover, coverage, accuracy, greedy_view_cover, visible_surface_mask
from woundscan.nbv.types import Box


def grid_mesh(x0, x1, y0, y1, n, z=0.0):
    xs, ys = np.linspace(x0, x1, n + 1), np.linspace(y0, y1, n + 1)
    X, Y = np.meshgrid(xs, ys)
    V = np.column_stack([X.ravel(), Y.ravel(), np.full(X.size, z)])
    i = (np.arange(n)[:, None] * (n + 1) + np.arange(n)[None, :]).ravel()
    T = np.concatenate([np.column_stack([i, i + 1, i + n + 1]), np.column_stack([i + 1, i + n + 2, i + n + 1])])
    return V, T


def skin_with_square_wound(half_m=0.010):
    """A 60 mm square of skin (label 0) whose central 2·half_m square is wound (label 1)."""
    V, T = grid_mesh(-0.03, 0.03, -0.03, 0.03, 30)  # 2 mm cells: the wound square is whole cells
    c = V[T].mean(axis=1)
    lab = np.all(np.abs(c[:, :2]) < half_m, axis=1).astype(int)
    return GroundTruth(V, T, lab)


def test_coverage_of_half_a_wound_matches_geometry():
    gt = skin_with_square_wound()
    assert gt.wound_area_m2 == pytest.approx(0.02 * 0.02)
    s = gt.wound_samples(spacing_m=0.0002, seed=1)
    assert len(s) == 10000 and s.area_m2 == pytest.approx(4e-4)
    g = np.arange(-0.03, 0.0 + 1e-9, 0.00025)  # fused points over x ≤ 0 only, 0.1 mm above the skin
    X, Y = np.meshgrid(g, np.arange(-0.03, 0.03, 0.00025))
    fused = np.column_stack([X.ravel(), Y.ravel(), np.full(X.size, 1e-4)])
    cov = coverage(s, fused)
    # covered: x ≤ 0 plus a band as wide as the threshold (less the 0.1 mm lift) on the other side
    for t, got in zip(cov.thresholds_m, cov.fractions):
        band = math.sqrt(t ** 2 - 1e-8)
        assert got == pytest.approx((0.01 + band) / 0.02, abs=0.015), t
    assert cov.at(0.001) == cov.fractions[1] and set(cov.as_dict()) == {"coverage_0.5mm", "coverage_1mm",
                                                                       "coverage_2mm"}
    assert coverage(s, np.zeros((0, 3))).fractions == (0.0, 0.0, 0.0)
    # restricted to a mask: only the covered half → full coverage
    assert coverage(s, fused, mask=s.points[:, 0] < -0.001).at(0.0005) == 1.0


def test_samples_are_area_weighted_and_seeded():
    V = np.array([[0, 0, 0], [0.03, 0, 0], [0, 0.03, 0], [0.1, 0, 0], [0.11, 0, 0], [0.1, 0.01, 0]], float)
    T = np.array([[0, 1, 2], [3, 4, 5]])
    gt = GroundTruth(V, T, [1, 1])
    s = gt.wound_samples(spacing_m=0.0003, seed=4)
    share_big = np.mean(s.triangle == 0)
    assert share_big == pytest.approx(9 / 10, abs=0.01)  # areas 4.5e-4 vs 0.5e-4 m²
    # every sample lies on its triangle
    assert np.all(s.points[s.triangle == 1][:, 0] >= 0.1 - 1e-12)
    assert np.all(s.points[:, 2] == 0.0) and np.allclose(np.abs(s.normals[:, 2]), 1.0)
    again = gt.wound_samples(spacing_m=0.0003, seed=4)
    other = gt.wound_samples(spacing_m=0.0003, seed=5)
    assert np.array_equal(s.points, again.points) and not np.array_equal(s.points, other.points)


def test_accuracy_is_the_distance_to_the_true_surface():
    gt = skin_with_square_wound()
    rng = np.random.default_rng(0)
    xy = rng.uniform(-0.02, 0.02, (2000, 2))
    pts = np.column_stack([xy, np.where(rng.random(2000) < 0.5, 3e-4, -3e-4)])  # ±0.3 mm off the skin
    acc = accuracy(pts, gt)
    assert acc.n_points == 2000
    for v in (acc.mean_m, acc.rms_m, acc.p95_m, acc.max_m):
        assert v == pytest.approx(3e-4, abs=2e-7)
    # points outside the VOI do not count
    stray = np.vstack([pts, [[0.0, 0.0, 0.05]]])
    voi = Box(np.array([-0.025, -0.025, -0.01]), np.array([0.025, 0.025, 0.01]))
    assert accuracy(stray, gt, voi).max_m == pytest.approx(3e-4, abs=2e-7)
    assert accuracy(stray, gt).max_m == pytest.approx(0.05, abs=1e-6)
    assert math.isnan(accuracy(np.zeros((0, 3)), gt).rms_m)


def test_from_scene_uses_the_scene_in_the_base_frame():
    V, T = grid_mesh(0, 0.01, 0, 0.01, 2)
    labels = np.zeros(len(V), int)
    labels[4] = 2  # the centre vertex: every triangle touching it counts as wound
    scene = SimpleNamespace(vertices_base=lambda: V + (0.4, 0.0, -0.2), triangles=T,
                            triangle_labels=lambda: labels[T].max(axis=1))
    gt = GroundTruth.from_scene(scene)
    assert gt.wound_area_m2 == pytest.approx(6 * 0.5 * 0.005 ** 2)
    assert gt.distance(np.array([[0.405, 0.005, -0.19]]))[0] == pytest.approx(0.01, abs=1e-6)


def _analytic_visible(points, eye, roof_lo, roof_hi, roof_z):
    """Does the segment from a z=0 point to ``eye`` pass under the roof rectangle at height roof_z?"""
    s = roof_z / eye[2]
    cross = points[:, :2] + (eye[:2] - points[:, :2]) * s
    return ~np.all((cross >= roof_lo) & (cross <= roof_hi), axis=1)


def test_visible_surface_mask_models_occlusion_shadow_field_of_view_and_range():
    floor_V, floor_T = grid_mesh(-0.4, 0.4, -0.4, 0.4, 40)
    roof_lo, roof_hi, roof_z = np.array([0.02, -0.03]), np.array([0.06, 0.03]), 0.10
    roof_V, roof_T = grid_mesh(roof_lo[0], roof_hi[0], roof_lo[1], roof_hi[1], 2, z=roof_z)
    V = np.vstack([floor_V, roof_V])
    T = np.vstack([floor_T, roof_T + len(floor_V)])
    lab = np.r_[np.ones(len(floor_T)), np.zeros(len(roof_T))].astype(int)
    gt = GroundTruth(V, T, lab)
    s = gt.sample(np.arange(len(T)) < len(floor_T), spacing_m=0.002, seed=0)
    near = np.all(np.abs(s.points[:, :2]) < 0.12, axis=1)
    s = s.subset(near)
    # camera 0.65 m above the origin, image x along base +x: the projector sits at x = +0.35 m
    T_cam = look_at([0.0, 0.0, 0.65], [0.0, 0.0, 0.0], up_hint=(0.0, 1.0, 0.0))
    assert np.allclose(T_cam[:3, 0], (1, 0, 0))
    projector = apply(T_cam, np.asarray(PHOXI_M_PROJECTOR_IN_SCANNER_M))
    got = visible_surface_mask(s, gt, [T_cam], PHOXI_M_HALF)
    cam_ok = _analytic_visible(s.points, T_cam[:3, 3], roof_lo, roof_hi, roof_z)
    pj_ok = _analytic_visible(s.points, projector, roof_lo, roof_hi, roof_z)
    expect = cam_ok & pj_ok
    assert (~cam_ok).sum() > 100 and (cam_ok & ~pj_ok).sum() > 100  # both occlusion kinds occur
    assert np.mean(got == expect) > 0.995
    assert visible_surface_mask(s, gt, [T_cam], PHOXI_M_HALF, projector_in_scanner_m=None).sum() \
        == pytest.approx(cam_ok.sum(), abs=5)
    # too close for the scanner's range, or looking away: nothing
    assert not visible_surface_mask(s, gt, [look_at([0, 0, 0.3], [0, 0, 0], (0, -1, 0))], PHOXI_M_HALF).any()
    assert not visible_surface_mask(s, gt, [look_at([0, 0, 0.65], [0, 0, 1.0], (0, -1, 0))], PHOXI_M_HALF).any()
    # a view far to the side sees the floor too obliquely (85° from the normal)
    eye = np.array([0.65 * math.sin(math.radians(85)), 0.0, 0.65 * math.cos(math.radians(85))])
    assert not visible_surface_mask(s, gt, [look_at(eye, [0, 0, 0], (0, 0, 1))], PHOXI_M_HALF).any()
    # per-view matrix and union agree
    both = visible_surface_mask(s, gt, [T_cam, T_cam], PHOXI_M_HALF, per_view=True)
    assert both.shape == (2, len(s)) and np.array_equal(both.any(axis=0), got)


def test_greedy_view_cover_takes_the_largest_gain_each_step_and_can_start_from_a_given_view():
    # the textbook case where greedy is not optimal: A = {0,1,2,3}, B = {0,1,4}, C = {2,3,5};
    # B + C see all six, greedy takes A (4) first, then B and C add one each (tie: lower index)
    A, B, C = [1, 1, 1, 1, 0, 0, 0], [1, 1, 0, 0, 1, 0, 0], [0, 0, 1, 1, 0, 1, 0]
    blind = [0, 0, 0, 0, 0, 0, 0]  # column 6: no view sees it, it is not part of the total
    m = np.array([blind, A, B, C], dtype=bool)
    cov = greedy_view_cover(m)
    assert cov.order == [1, 2, 3] and cov.seen == [4, 5, 6] and cov.total == 6
    assert cov.share_after(1) == pytest.approx(4 / 6) and cov.share_after(2) == pytest.approx(5 / 6)
    assert cov.share_after(20) == 1.0 and cov.views_to(0.98) == 3 and cov.views_to(0.6) == 1
    # forced to start from B (a planner's fixed first view), the cover is the optimal pair
    fair = greedy_view_cover(m, first=2)
    assert fair.order == [2, 3] and fair.seen == [3, 6] and fair.views_to(0.98) == 2
    # a forced first view that sees nothing still counts as a pick
    assert greedy_view_cover(m, first=0).order == [0, 1, 2, 3]
    assert greedy_view_cover(m, max_views=2).seen == [4, 5]
    # ties go to the lowest row
    assert greedy_view_cover(np.array([blind, C, B], dtype=bool)).seen == [3, 6]
    assert greedy_view_cover(np.array([blind, C, B], dtype=bool)).order == [1, 2]
    assert greedy_view_cover(np.array([B, B], dtype=bool)).order == [0]  # the copy adds nothing
    assert ViewCover([], [], 0).share_after(3) == 0.0 and greedy_view_cover(np.zeros((2, 0), bool)).order == []
    with pytest.raises(ValueError):
        greedy_view_cover(m, first=4)


def test_the_ground_truth_wound_is_the_target_lesion_alone():
    """vinnie-venous-large has a second, smaller ulcer 8 cm away that the scan is not for; counted as
    wound, it held the bench's coverage of a fully scanned target at 70 %."""
    from woundscan.mocks.phantoms import resolve_scene

    scene = resolve_scene("vinnie-venous-large", 0)
    gt = GroundTruth.from_scene(scene)
    target = scene.target_triangle_mask()
    every_wound = scene.triangle_labels() >= 1
    assert 0 < target.sum() < every_wound.sum()
    assert gt.wound_area_m2 == pytest.approx(float(gt.triangle_areas[target].sum()))
    assert gt.wound_area_m2 < 0.8 * float(gt.triangle_areas[every_wound].sum())
    s = gt.wound_samples(spacing_m=0.001, seed=0)
    assert target[s.triangle].all()
    # a scene without lesion ids keeps every wound triangle
    plain = GroundTruth(gt.vertices, gt.triangles, gt.triangle_labels)
    assert plain.wound_area_m2 == pytest.approx(float(gt.triangle_areas[every_wound].sum()))
