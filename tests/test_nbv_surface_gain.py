"""The predicted-surface gain (``woundscan.nbv.surface_gain``, planner ``nv_mode="surface"``) on synthetic clouds
with known answers: where the missing surface is, how much of it there is, which side a view must
look from to measure it, and the memory of views that failed to fill it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from woundscan.core.transforms import look_at
from woundscan.nbv.planner import NbvPlanner, PlannerConfig
from woundscan.nbv.surface_gain import SurfaceGain, SurfaceGainConfig, predicted_gaps
from woundscan.nbv.visibility import VisibilityConfig
from scipy.spatial import cKDTree

from woundscan.nbv.types import Box
from test_nbv_hypotheses import WOUND, heightfield_mesh, step_z
from test_nbv_planner import FakeModel, FakeReach

UP = np.array([0.0, 0.0, 1.0])


def grid(x0, x1, y0, y1, z, step=0.001):
    xs = np.arange(x0, x1 + 1e-9, step)
    ys = np.arange(y0, y1 + 1e-9, step)
    X, Y = np.meshgrid(xs, ys)
    return np.column_stack([X.ravel(), Y.ravel(), np.full(X.size, z)])


def test_a_plane_with_a_hole_is_missing_the_hole_and_nothing_else():
    p = grid(-0.04, 0.04, -0.04, 0.04, 0.0) + WOUND
    r = np.hypot(p[:, 0] - WOUND[0], p[:, 1] - WOUND[1])
    p = p[r > 0.010]  # a 10 mm hole: 314 mm² not measured
    n = np.tile(UP, (len(p), 1))
    g = predicted_gaps(p, n, UP)
    assert len(g) > 0
    rs = np.hypot(g.points[:, 0] - WOUND[0], g.points[:, 1] - WOUND[1])
    assert rs.max() < 0.0101  # every missing sample is inside the hole
    # the hole (its rim points lie 10-11 mm out on the 1 mm grid) less the 1 mm they cover:
    # between π (9 mm)² = 254 mm² and π (10 mm)² = 314 mm²
    assert math.pi * 9.0 ** 2 < g.missing_area_m2 * 1e6 < math.pi * 10.0 ** 2
    assert g.weights.sum() == pytest.approx(g.missing_area_m2 * 1e6, rel=1e-6)
    assert np.allclose(g.normals, UP)  # the bridge faces the side the plane was seen from
    # a whole plane misses nothing
    full = grid(-0.04, 0.04, -0.04, 0.04, 0.0) + WOUND
    assert len(predicted_gaps(full, np.tile(UP, (len(full), 1)), UP)) == 0


def _step_cloud():
    """A 10 mm step at x = 0 seen from above with the shadow beside it: the block top (x < 0) and the
    floor from x = 6 mm on were measured; the wall and the floor strip 0..6 mm were not."""
    top = grid(-0.03, -0.0005, -0.02, 0.02, 0.010)
    floor = grid(0.006, 0.03, -0.02, 0.02, 0.0)
    p = np.vstack([top, floor]) + WOUND
    return p, np.tile(UP, (len(p), 1))


def test_the_bridge_over_a_shadowed_step_faces_the_views_that_can_measure_the_wall():
    p, n = _step_cloud()
    g = predicted_gaps(p, n, UP)
    assert len(g) > 0
    x = g.points[:, 0] - WOUND[0]
    assert x.min() > -0.0012 and x.max() < 0.0061  # the gap is the unmeasured strip
    # the bridge from the top edge down to the floor tilts towards +x
    assert np.all(g.normals[:, 0] > 0.5) and np.all(g.normals[:, 2] > 0.3)
    sg = SurfaceGain(g, VisibilityConfig())
    from_plus = look_at(WOUND + 0.65 * np.array([math.sin(0.7), 0.0, math.cos(0.7)]), WOUND)
    from_minus = look_at(WOUND + 0.65 * np.array([-math.sin(0.7), 0.0, math.cos(0.7)]), WOUND)
    top = look_at(WOUND + 0.65 * UP, WOUND)
    g_plus, g_minus, g_top = sg.gain(from_plus), sg.gain(from_minus), sg.gain(top)
    assert g_plus > 0.5 * g.weights.sum()
    assert g_minus == 0.0  # the block hides the strip, and the bridge faces away
    assert g_plus > g_top
    assert sg.bound(from_plus) >= g_plus - 1e-9


def test_a_gap_seen_at_a_slant_counts_less_with_the_incidence_weight():
    p, n = _step_cloud()
    g = predicted_gaps(p, n, UP)
    plain = SurfaceGain(g, VisibilityConfig(), SurfaceGainConfig(full_incidence_rad=0.0))
    slant = SurfaceGain(g, VisibilityConfig(), SurfaceGainConfig(full_incidence_rad=math.radians(45.0)))
    # the bridge's normal is ~59° from vertical (10 mm down over 6 mm): seen head-on from 40° towards
    # +x it counts fully; from straight above at ~59°, (cos 59° − cos 72°) / (cos 45° − cos 72°) ≈ 0.52 of it
    side = look_at(WOUND + 0.65 * np.array([math.sin(0.7), 0.0, math.cos(0.7)]), WOUND)
    top = look_at(WOUND + 0.65 * UP, WOUND)
    assert slant.gain(side) == pytest.approx(plain.gain(side), rel=1e-9)
    assert plain.gain(top) > 0
    assert 0.4 < slant.gain(top) / plain.gain(top) < 0.75  # some bridges are less steep


def test_a_view_that_failed_to_fill_a_gap_counts_less_next_time():
    p, n = _step_cloud()
    g = predicted_gaps(p, n, UP)
    sg = SurfaceGain(g, VisibilityConfig())
    T = look_at(WOUND + 0.65 * np.array([math.sin(0.7), 0.0, math.cos(0.7)]), WOUND)
    idx, _ = sg.seen(T)
    fresh = sg.gain(T)
    cfg = SurfaceGainConfig(tried_decay=0.25)
    again = SurfaceGain(g, VisibilityConfig(), cfg, tried=[g.points[idx]])
    assert again.gain(T) == pytest.approx(0.25 * fresh, rel=1e-6)
    twice = SurfaceGain(g, VisibilityConfig(), cfg, tried=[g.points[idx], g.points[idx]])
    assert twice.gain(T) == pytest.approx(0.0625 * fresh, rel=1e-6)
    # novelty: from the direction an earlier view looked, nothing counts
    near = SurfaceGain(g, VisibilityConfig(), earlier_eyes=T[:3, 3][None], novelty_rad=math.radians(20))
    assert near.gain(T) == 0.0


def test_a_fold_of_the_triangulation_is_not_a_gap():
    # a rim over an undermining: the overhang's top (normals up) and, measured from the side, its
    # underside 4 mm lower (normals down) project onto the same part of the wound plane
    top = grid(-0.02, 0.02, -0.02, 0.02, 0.004)
    under = grid(-0.02, 0.0, -0.02, 0.02, 0.0, step=0.0017)
    p = np.vstack([top, under]) + WOUND
    n = np.vstack([np.tile(UP, (len(top), 1)), np.tile(-UP, (len(under), 1))])
    folded = predicted_gaps(p, n, UP, SurfaceGainConfig(fold_cos=-1.0))
    kept = predicted_gaps(p, n, UP, SurfaceGainConfig(fold_cos=-0.2))
    assert folded.missing_area_m2 > 200e-6  # the triangulation zig-zags between the two layers
    assert kept.missing_area_m2 < 0.05 * folded.missing_area_m2


def test_predicted_gaps_are_deterministic_and_refuse_mismatched_normals():
    p, n = _step_cloud()
    a, b = predicted_gaps(p, n, UP), predicted_gaps(p, n, UP)
    assert np.array_equal(a.points, b.points) and np.array_equal(a.weights, b.weights)
    with pytest.raises(ValueError, match="normals"):
        predicted_gaps(p, n[:-1], UP)
    assert len(predicted_gaps(p[:2], n[:2], UP)) == 0


def _step_world():
    """A 20 mm step (the wall at x = 0 faces +x): the top view cannot measure the vertical wall."""
    v, t = heightfield_mesh(step_z(0.02), half_extent_m=0.04, step_m=0.0005)
    zs = np.arange(0.001, 0.0195, 0.0005)
    wall = np.array([[0.0, y, z] for y in np.arange(-0.04, 0.04 + 1e-9, 0.0005) for z in zs]) + WOUND
    voi = Box(WOUND - [0.04, 0.04, 0.01], WOUND + [0.04, 0.04, 0.03])
    return v, t, wall, voi


def _loop(cfg, max_views):
    v, t, wall, voi = _step_world()
    model = FakeModel(v, t, voi, width_px=1032)  # the half-resolution PhoXi: ~0.6 mm pixels at 0.65 m
    planner = NbvPlanner(cfg, FakeReach())
    r = planner.initial_view(WOUND, UP)
    covs, results = [], []
    while r.next_view is not None and len(covs) < max_views:
        model.add_scan(r.next_view.T_base_scanner)
        d, _ = cKDTree(model.points).query(wall)
        covs.append(float((d < 0.001).mean()))
        r = planner.plan(model)
        results.append(r)
    return planner, covs, results


def test_surface_mode_looks_at_the_wall_the_first_view_could_not_measure():
    cfg = PlannerConfig(nv_mode="surface", anchor_min_views=0, max_views=3)
    planner, covs, results = _loop(cfg, 3)
    assert covs[0] < 0.15  # a vertical wall seen from straight above: only its top and foot millimetre
    first = results[0]
    assert {"surface", "cap", "scoring", "reachability", "total"} <= set(first.timings_s)
    assert "classify" not in first.timings_s  # the point classes are not needed
    assert [h.score for h in first.hypotheses] == sorted((h.score for h in first.hypotheses), reverse=True)
    nxt = planner.issued[1]
    assert nxt.kind == "cap" and nxt.T_base_scanner[0, 3] > WOUND[0] + 0.1  # from the side the wall faces
    assert covs[1] > 0.7
    # what the wall-facing view was predicted to add is about the wall's area (20 × 80 mm, less the
    # millimetre its rim and foot cover: 1440 mm²), in model points (one per mm²)
    assert 1200 < nxt.visible < 1700
    # deterministic
    again, covs2, _ = _loop(cfg, 3)
    assert covs2 == covs
    for x, y in zip(planner.issued, again.issued):
        assert np.abs(x.T_base_scanner - y.T_base_scanner).max() < 1e-12


def test_surface_mode_stops_when_no_view_adds_enough():
    p = grid(-0.04, 0.04, -0.04, 0.04, 0.0) + WOUND

    class Flat:
        points = p
        normals = np.tile(UP, (len(p), 1))
        views: list = []
        voi = Box(WOUND - [0.04, 0.04, 0.01], WOUND + [0.04, 0.04, 0.01])

    planner = NbvPlanner(PlannerConfig(nv_mode="surface", anchor_min_views=0), FakeReach())
    planner.initial_view(WOUND, UP)
    r = planner.plan(Flat())
    assert r.next_view is None and r.stop.reason == "no_hypotheses"


def test_surface_mode_with_no_reachable_cap_view_stops_none_reachable():
    class FirstOnly(FakeReach):  # the initial pose, then nothing
        def solve(self, T, q_seed=None):
            self.calls += 1
            return np.zeros(7) if self.calls == 1 else None

    p, n = _step_cloud()

    class Step:
        points, normals, views = p, n, []
        voi = Box(WOUND - [0.04, 0.04, 0.01], WOUND + [0.04, 0.04, 0.03])

    planner = NbvPlanner(PlannerConfig(nv_mode="surface", anchor_min_views=0), FirstOnly())
    assert planner.initial_view(WOUND, UP).next_view is not None
    r = planner.plan(Step())
    assert r.next_view is None and r.stop.reason == "none_reachable"
