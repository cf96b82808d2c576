"""Hypothesis generation: frontier clustering and DPlanes on synthetic clouds with known answers.

The helpers at the top (a height-field mesh and a ray-cast "scan" of it) are shared by the other
nbv planner tests (``from test_nbv_hypotheses import ...``).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from woundscan.drivers.phoxi.convert import PHOXI_M_FULL
from woundscan.core.transforms import look_at
from woundscan.nbv.hypotheses import (DPlaneSet, HypothesisConfig, cluster_count, dplane_coverage, fit_dplane,
                            frontier_hypotheses)
from woundscan.nbv.types import EdgePoints

WOUND = np.array([0.45, 0.0, -0.15])  # bench geometry: wound ~0.45 m out, skin 0.15 m above the mattress


# ------------------------------------------------------------------------------------ helpers

def heightfield_mesh(z_fn, half_extent_m=0.05, step_m=0.0005, center=WOUND):
    xs = np.arange(-half_extent_m, half_extent_m + 1e-12, step_m)
    X, Y = np.meshgrid(xs, xs, indexing="ij")
    Z = z_fn(X, Y)
    v = np.stack([X + center[0], Y + center[1], Z + center[2]], axis=-1).reshape(-1, 3)
    n = len(xs)
    i, j = np.meshgrid(np.arange(n - 1), np.arange(n - 1), indexing="ij")
    a = (i * n + j).ravel()
    b, c, d = a + n, a + 1, a + n + 1
    tris = np.vstack([np.stack([a, b, c], 1), np.stack([c, b, d], 1)]).astype(np.int32)
    return v, tris


def step_z(height_m=0.02):
    return lambda X, Y: np.where(X < 0, height_m, 0.0)


class SynthScan:
    """A ray-cast scan of a mesh: organised points/normals (base frame), edge flags, pixel grid."""

    def __init__(self, vertices, triangles, T_base_scanner, index, width_px=258, edge_jump_m=0.005):
        import open3d as o3d

        K = PHOXI_M_FULL.scaled(width_px, int(round(PHOXI_M_FULL.height * width_px / PHOXI_M_FULL.width)))
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(triangles.astype(np.uint32)))
        d_cam = K.pixel_rays()
        d_base = d_cam @ T_base_scanner[:3, :3].T
        rays = np.concatenate([np.broadcast_to(T_base_scanner[:3, 3], d_base.shape), d_base], -1).astype(np.float32)
        hit = scene.cast_rays(o3d.core.Tensor(rays))
        t = hit["t_hit"].numpy()
        nrm = hit["primitive_normals"].numpy().astype(np.float64)
        valid = np.isfinite(t)
        pts = T_base_scanner[:3, 3] + d_base * np.where(valid, t, np.nan)[..., None]
        flip = np.einsum("hwk,hwk->hw", nrm, d_base) > 0  # a scanner reports normals facing it
        nrm[flip] *= -1
        depth = np.where(valid, t * d_cam[..., 2], np.nan)
        pad = np.pad(depth, 1, constant_values=np.nan)
        h, w = depth.shape
        edge = np.zeros((h, w), dtype=bool)
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                nb = pad[1 + dr:1 + dr + h, 1 + dc:1 + dc + w]
                with np.errstate(invalid="ignore"):
                    edge |= np.abs(nb - depth) > edge_jump_m
        self.K, self.T = K, T_base_scanner
        self.index = index
        self.valid = valid
        rows, cols = np.nonzero(valid)
        self.pixels = np.stack([rows, cols], 1).astype(np.int32)
        self.points = pts[valid]
        self.normals = nrm[valid]
        self.edge = edge[valid]

    def edge_points(self) -> EdgePoints:
        e = self.edge
        return EdgePoints(self.points[e], self.normals[e], np.full(int(e.sum()), self.index, np.int32),
                          self.pixels[e])


def merge_edges(*eps: EdgePoints) -> EdgePoints:
    return EdgePoints(*(np.concatenate([getattr(e, f) for e in eps])
                        for f in ("points", "normals", "view_index", "pixels")))


def eye_from(direction_deg_from_z, azimuth_deg=180.0, standoff=0.65, target=WOUND):
    th, ph = math.radians(direction_deg_from_z), math.radians(azimuth_deg)
    d = np.array([math.sin(th) * math.cos(ph), math.sin(th) * math.sin(ph), math.cos(th)])
    return look_at(target + standoff * d, target)


# ------------------------------------------------------------------------------------ frontier

def test_cluster_count_rule():
    assert cluster_count(0, 150, 24, 8) == 0
    assert cluster_count(7, 150, 24, 8) == 0  # too few: noise, not a hole
    assert cluster_count(8, 150, 24, 8) == 1
    assert cluster_count(150, 150, 24, 8) == 1
    assert cluster_count(151, 150, 24, 8) == 2
    assert cluster_count(600, 150, 24, 8) == 4
    assert cluster_count(10 ** 6, 150, 24, 8) == 24


def test_frontier_hypotheses_ring_of_a_hole_look_at_the_rim_from_the_standoff():
    ang = np.linspace(0, 2 * np.pi, 600, endpoint=False)
    r = 0.03
    pts = WOUND + np.stack([r * np.cos(ang), r * np.sin(ang), np.zeros_like(ang)], 1)
    nrm = np.tile([0.0, 0.0, 1.0], (len(pts), 1))
    hyps = frontier_hypotheses(pts, nrm, HypothesisConfig())
    assert len(hyps) == 4
    assert sum(h.size for h in hyps) == 600
    for h in hyps:
        eye, axis = h.T_base_scanner[:3, 3], h.T_base_scanner[:3, 2]
        assert np.linalg.norm(eye - h.target) == pytest.approx(0.65, abs=1e-9)
        assert axis @ np.array([0, 0, -1.0]) == pytest.approx(1.0, abs=1e-9)
        rr = np.linalg.norm(h.target[:2] - WOUND[:2])
        assert 0.02 < rr < 0.031  # centroid of a quarter of the rim
        assert h.kind == "frontier" and 100 < h.size < 200
    # the four hypotheses cover four different quarters
    az = sorted(math.degrees(math.atan2(*(h.target[1::-1] - WOUND[1::-1]))) % 360 for h in hyps)
    assert np.all(np.diff(az) > 45)


def test_frontier_clusters_split_by_orientation_not_only_position():
    rng = np.random.default_rng(3)
    pts = WOUND + rng.uniform(-0.004, 0.004, (400, 3))  # one small spot ...
    n1 = np.array([0.0, 0.0, 1.0])
    n2 = np.array([math.sin(math.radians(70)), 0.0, math.cos(math.radians(70))])  # ... seen on two faces
    nrm = np.vstack([np.tile(n1, (200, 1)), np.tile(n2, (200, 1))])
    hyps = frontier_hypotheses(pts, nrm, HypothesisConfig(frontier_points_per_cluster=200))
    assert len(hyps) == 2
    axes = sorted((-h.T_base_scanner[:3, 2] for h in hyps), key=lambda a: a[0])
    assert np.degrees(np.arccos(np.clip(axes[0] @ n1, -1, 1))) < 1.0
    assert np.degrees(np.arccos(np.clip(axes[1] @ n2, -1, 1))) < 1.0
    assert sorted(h.size for h in hyps) == [200, 200]


def test_frontier_hypotheses_ignore_invalid_normals_and_noise():
    pts = WOUND + np.zeros((5, 3))
    assert frontier_hypotheses(pts, np.tile([0, 0, 1.0], (5, 1))) == []
    pts = WOUND + np.random.default_rng(0).normal(0, 0.01, (50, 3))
    nrm = np.tile([0, 0, 1.0], (50, 1))
    nrm[:45] = np.nan
    assert frontier_hypotheses(pts, nrm) == []


# ------------------------------------------------------------------------------------ DPlanes

@pytest.fixture(scope="module")
def step_scene():
    v, t = heightfield_mesh(step_z(0.02))
    left = SynthScan(v, t, eye_from(30, 180), index=0, width_px=516)
    right = SynthScan(v, t, eye_from(40, 0), index=1, width_px=516)
    return v, t, left, right


def test_step_edge_yields_edge_points_and_a_dplane_along_the_step(step_scene):
    _, _, left, _ = step_scene
    ep = left.edge_points()
    assert len(ep) > 100
    # the edges are the rim (x ≈ 0, top) and the far side of the occlusion shadow (x ≈ +11.5 mm, floor)
    x = ep.points[:, 0] - WOUND[0]
    assert np.all((x > -0.003) & (x < 0.016))
    ds = DPlaneSet(HypothesisConfig())
    ds.update(ep, left.points[~left.edge], {0: left.T[:3, 3]})
    assert len(ds.active) >= 1
    for dp in ds.active:
        # along the step: the plane contains the step direction (y) ...
        assert abs(dp.normal[1]) < 0.05
        # ... spans rim and shadow edge: normal ⟂ (11.5 mm, 0, −20 mm), outward = up and towards the low side
        expect = np.array([0.020, 0.0, 0.0115]) / math.hypot(0.020, 0.0115)
        assert math.degrees(math.acos(np.clip(dp.normal @ expect, -1, 1))) < 6.0
        assert -0.002 < dp.center[0] - WOUND[0] < 0.014
        assert not dp.line_fit
        h = dp.hypothesis(0.65)
        assert h.kind == "dplane" and h.size == dp.size
        eye = h.T_base_scanner[:3, 3]
        assert eye[0] - WOUND[0] > 0.4  # the hypothesis looks at the hidden wall from the low side
        assert np.linalg.norm(eye - dp.center) == pytest.approx(0.65)
    ys = [dp.center[1] for dp in ds.active]
    assert len(ds.active) == 1 or np.ptp(ys) > 0.02  # several clusters are segments along the step


def test_dplane_retires_once_the_hidden_side_is_scanned(step_scene):
    _, _, left, right = step_scene
    ds = DPlaneSet(HypothesisConfig())
    cams = {0: left.T[:3, 3]}
    ds.update(left.edge_points(), left.points[~left.edge], cams)
    n0 = len(ds.active)
    assert n0 >= 1 and all(dp.coverage < 0.5 for dp in ds.planes)
    ids = [dp.id for dp in ds.planes]
    # same model again: nothing new, nothing retired, ids stable
    ds.update(left.edge_points(), left.points[~left.edge], cams)
    assert [dp.id for dp in ds.active] == ids
    # the second view sees the wall and the shadowed floor: the planes of view 0 are covered
    cover = np.vstack([left.points[~left.edge], right.points[~right.edge]])
    ds.update(merge_edges(left.edge_points(), right.edge_points()), cover, {0: left.T[:3, 3], 1: right.T[:3, 3]})
    old = [dp for dp in ds.planes if dp.id in ids]
    assert all(dp.retired and dp.retired_reason == "covered" for dp in old), [(d.coverage, d.retired_reason) for d in old]
    assert all(dp.coverage >= 0.75 for dp in old)


def test_dplane_coverage_counts_only_the_hidden_side(step_scene):
    _, _, left, right = step_scene
    ds = DPlaneSet(HypothesisConfig())
    ds.update(left.edge_points(), left.points[~left.edge], {0: left.T[:3, 3]})
    from scipy.spatial import cKDTree

    dp = ds.active[0]
    # points only on the visible (outer) side of the plane do not cover it
    outer = dp.center + dp.normal * 0.01 + np.random.default_rng(0).uniform(-0.01, 0.01, (2000, 3)) * [1, 1, 0]
    assert dplane_coverage(dp, cKDTree(outer), outer, ds.config) == 0.0
    assert dplane_coverage(dp, None, np.zeros((0, 3)), ds.config) == 0.0


def test_one_sided_edge_gives_line_plane_through_the_viewing_ray():
    cam = WOUND + np.array([-0.3, 0.0, 0.55])
    y = np.linspace(-0.02, 0.02, 60)
    pts = WOUND + np.stack([np.zeros_like(y), y, np.zeros_like(y)], 1)
    nrm = np.tile([0, 0, 1.0], (60, 1))
    fit = fit_dplane(pts, nrm, cam, HypothesisConfig())
    assert fit is not None
    normal, center, inl, line_fit = fit
    assert line_fit and len(inl) == 60
    ray = (center - cam) / np.linalg.norm(center - cam)
    assert abs(normal @ ray) < 1e-9 and abs(normal[1]) < 1e-9
    assert normal[2] > 0  # outward (the edge points' normals are up)


def test_dplanes_of_a_new_view_merge_into_a_coinciding_live_one(step_scene):
    _, _, left, _ = step_scene
    ds = DPlaneSet(HypothesisConfig())
    ds.update(left.edge_points(), left.points[~left.edge], {0: left.T[:3, 3]})
    before = {dp.id: dp.size for dp in ds.active}
    # a second view from (almost) the same place sees the same discontinuity
    again = SynthScan(*heightfield_mesh(step_z(0.02)), eye_from(31, 181), index=5, width_px=516)
    ds.update(merge_edges(left.edge_points(), again.edge_points()),
              np.vstack([left.points[~left.edge], again.points[~again.edge]]), {0: left.T[:3, 3], 5: again.T[:3, 3]})
    after = {dp.id: dp.size for dp in ds.active}
    assert set(before) <= set(after)
    assert sum(after[i] for i in before) > sum(before.values())  # merged edge points grew the old planes
    assert len(after) <= len(before) + 2


def test_edge_points_disappearing_retires_their_dplane(step_scene):
    _, _, left, _ = step_scene
    ds = DPlaneSet(HypothesisConfig())
    ds.update(left.edge_points(), left.points[~left.edge], {0: left.T[:3, 3]})
    assert ds.active
    empty = EdgePoints(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, np.int32), np.zeros((0, 2), np.int32))
    ds.update(empty, left.points, {0: left.T[:3, 3]})
    assert not ds.active and all(dp.retired_reason == "edges_gone" for dp in ds.planes)
