"""Point classes on synthetic clouds with known answers: depth edges, core/outlier/frontier."""

from __future__ import annotations

import math

import numpy as np
import pytest

from woundscan.core.config import validate
from woundscan.core.errors import ConfigError
from woundscan.nbv.classify import ClassifyConfig, classify_points, depth_edges, dilate_grid_flags, estimate_focal_px
from woundscan.nbv.types import PointClass

F_PX = 186.0  # a coarse pinhole (3.5 mm footprint at 0.65 m) keeps the grids small


def organised(depth: np.ndarray, f: float = F_PX) -> np.ndarray:
    """H×W×3 points of a pinhole camera from a depth image (NaN stays NaN)."""
    h, w = depth.shape
    u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    cx, cy = (w - 1) / 2, (h - 1) / 2
    return np.stack([(u - cx) / f * depth, (v - cy) / f * depth, depth], axis=-1).astype(np.float32)


def test_step_edge_marks_both_sides_of_the_jump_only():
    depth = np.full((60, 80), 0.65)
    depth[:, 40:] = 0.60  # a 50 mm step between columns 39 and 40
    e = depth_edges(organised(depth), F_PX)
    cols = np.unique(np.nonzero(e)[1])
    assert set(cols) == {39, 40}
    assert e[:, 39].all() and e[:, 40].all()


def test_steep_but_continuous_surface_is_not_an_edge():
    h, w = 60, 80
    u = np.arange(w, dtype=float)
    # a plane at 60° to the optical axis: depth grows ~1.7 footprints per pixel, well under 8
    depth = np.tile(0.65 * (1 + np.tan(np.radians(60)) * (u - w / 2) / F_PX), (h, 1))
    assert not depth_edges(organised(depth), F_PX).any()


def test_unmeasured_regions_make_edges_unless_dropout_or_out_of_range():
    depth = np.full((60, 80), 0.65)
    depth[20:30, 20:30] = np.nan  # a 10×10 shadow inside the surface
    depth[45, 60:62] = np.nan  # a 2-pixel dropout: sensor noise
    e = depth_edges(organised(depth), F_PX)
    ring = np.zeros_like(e)
    ring[19:31, 19:31] = True
    ring[20:30, 20:30] = False
    assert np.array_equal(e, ring)

    far = np.full((60, 80), 1.11)  # at the far end of the 0.458–1.118 m range
    far[20:30, 20:30] = np.nan  # missing because it is out of range, not hidden
    assert not depth_edges(organised(far), F_PX).any()


def test_focal_length_is_recovered_from_an_organised_cloud():
    depth = np.random.default_rng(0).uniform(0.5, 0.8, (30, 40))
    depth[5:8, 5:9] = np.nan
    assert estimate_focal_px(organised(depth, 930.0)) == pytest.approx(930.0, rel=1e-6)
    # the estimate drives the same edges as the true value
    depth2 = np.full((60, 80), 0.65)
    depth2[:, 40:] = 0.60
    g = organised(depth2)
    assert np.array_equal(depth_edges(g), depth_edges(g, F_PX))


def test_dilate_grid_flags_grows_in_image_space():
    px = np.array([[5, 5], [5, 6], [5, 7], [9, 9]])
    grown = dilate_grid_flags(np.array([True, False, False, False]), px, (12, 12), 1)
    assert grown.tolist() == [True, True, False, False]


def _plane_with_hole(hole_radius_m=0.008, half_size_m=0.04, seed=0):
    """A flat patch sampled like the model samples surfaces: one point somewhere in each 1 mm voxel."""
    rng = np.random.default_rng(seed)
    g = np.arange(-half_size_m, half_size_m, 0.001) + 0.0005
    X, Y = np.meshgrid(g, g)
    P = np.column_stack([X.ravel(), Y.ravel(), np.zeros(X.size)])
    P[:, :2] += rng.uniform(-0.0005, 0.0005, (len(P), 2))
    P[:, 2] += rng.normal(0.0, 1e-4, len(P))
    r = np.hypot(P[:, 0], P[:, 1])
    keep = r > hole_radius_m
    return P[keep], r[keep]


def test_plane_with_hole_has_frontier_points_on_the_rim_only():
    cfg = ClassifyConfig()
    P, r = _plane_with_hole()
    # the analysed box sits well inside the patch: the patch's own border is context, not a rim
    analyse = np.all(np.abs(P[:, :2]) < 0.025, axis=1)
    classes, counts = classify_points(P, None, cfg, analyse)
    fr = analyse & (classes == PointClass.FRONTIER)
    assert fr.sum() > 100
    # frontier within the rim band (rim + 2 radii), core everywhere else
    assert r[fr].min() >= 0.008 and r[fr].max() <= 0.008 + 2 * cfg.radius_m + 0.001
    far = analyse & (r > 0.008 + 2 * cfg.radius_m + 0.001)
    assert np.all(classes[far] == PointClass.CORE)
    # all the way round the hole
    ang = np.arctan2(P[fr, 1], P[fr, 0])
    assert np.all(np.histogram(ang, bins=12, range=(-math.pi, math.pi))[0] > 0)
    # points outside the analysed box are not classified
    assert np.all(classes[~analyse] == PointClass.OUTLIER) and np.all(counts[analyse] > 0)


def test_full_plane_is_all_core_and_edges_keep_their_class():
    cfg = ClassifyConfig()
    P, r = _plane_with_hole(hole_radius_m=0.0)
    analyse = np.all(np.abs(P[:, :2]) < 0.025, axis=1)
    edge = analyse & (np.abs(P[:, 0]) < 0.0006)  # a line of edge points across the patch
    classes, _ = classify_points(P, edge, cfg, analyse)
    assert np.all(classes[edge] == PointClass.EDGE)
    assert np.all(classes[analyse & ~edge] == PointClass.CORE)


def test_sparse_strip_is_bordered_by_frontier_and_isolated_points_are_outliers():
    cfg = ClassifyConfig()
    P, _ = _plane_with_hole(hole_radius_m=0.0)
    rng = np.random.default_rng(1)
    strip = (P[:, 0] > 0.0) & (P[:, 0] < 0.012)
    P = P[~strip | (rng.random(len(P)) < 0.3)]  # a grazing-angle strip: 30 % sampled
    lonely = np.array([[0.01, 0.02, 0.02]])  # a flying pixel above the surface
    P = np.vstack([P, lonely])
    analyse = np.all(np.abs(P[:, :2]) < 0.025, axis=1)
    classes, _ = classify_points(P, None, cfg, analyse)
    x = P[:, 0]
    fr = analyse & (classes == PointClass.FRONTIER)
    # frontier hugs the strip's two borders; the strip's middle is sparse (outlier), the rest core
    assert np.all((np.abs(x) <= cfg.radius_m + 0.001) | (np.abs(x - 0.012) <= cfg.radius_m + 0.001) | ~fr)
    mid = analyse & (np.abs(x - 0.006) < 0.0015)
    assert np.mean(classes[mid] == PointClass.OUTLIER) > 0.9
    assert classes[-1] == PointClass.OUTLIER
    assert fr[(np.abs(x) < 0.002)].any() and fr[(np.abs(x - 0.012) < 0.002)].any()


def test_min_neighbors_rule_and_ranges():
    cfg = ClassifyConfig()
    assert cfg.min_neighbors() == math.ceil(0.7 * math.pi * 3 ** 2)
    assert ClassifyConfig(core_min_neighbors=5).min_neighbors() == 5
    with pytest.raises(ConfigError, match="radius_m"):
        validate(ClassifyConfig, {"radius_m": -1.0})


def _classes_by_ball_queries(P, edge, cfg, analyse):
    """The rule written out with one ball query per point (independent of classify_points' pair counting)."""
    from scipy.spatial import cKDTree

    tree = cKDTree(P)
    nbrs = tree.query_ball_point(P, cfg.radius_m)
    counts = np.array([len(n) for n in nbrs])
    dense = counts >= cfg.min_neighbors()
    cls = np.full(len(P), PointClass.OUTLIER, dtype=np.int8)
    cls[dense & ~edge] = PointClass.CORE
    cls[edge] = PointClass.EDGE
    for i in np.flatnonzero(analyse & ~edge):
        others = [j for j in nbrs[i] if j != i]
        n_core = sum(1 for j in others if dense[j] and not edge[j])
        n_out = sum(1 for j in others if not dense[j] and not edge[j])
        if n_core >= cfg.frontier_min_each and n_out >= cfg.frontier_min_each:
            cls[i] = PointClass.FRONTIER
    cls[~analyse] = PointClass.OUTLIER
    return cls, counts


@pytest.mark.parametrize("min_each", [1, 3])
def test_pair_counting_gives_the_classes_of_the_per_point_rule(min_each):
    cfg = ClassifyConfig(frontier_min_each=min_each)
    P, _ = _plane_with_hole(hole_radius_m=0.006, half_size_m=0.02)
    rng = np.random.default_rng(5)
    strip = (P[:, 0] > 0.004) & (P[:, 0] < 0.01)
    P = P[~strip | (rng.random(len(P)) < 0.4)]
    edge = rng.random(len(P)) < 0.03
    analyse = np.all(np.abs(P[:, :2]) < 0.015, axis=1)
    classes, counts = classify_points(P, edge, cfg, analyse)
    ref_classes, ref_counts = _classes_by_ball_queries(P, edge, cfg, analyse)
    np.testing.assert_array_equal(counts, ref_counts)
    np.testing.assert_array_equal(classes, ref_classes)
    # the mix is not trivial: every class occurs in the analysed part
    assert set(np.unique(classes[analyse])) == {PointClass.CORE, PointClass.FRONTIER, PointClass.OUTLIER,
                                                 PointClass.EDGE}
