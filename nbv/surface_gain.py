"""Predicted-surface gain: what a view would add, judged on a guess of the surface not measured yet.

The ``gain`` rule of ``woundscan.nbv.planner`` counts proxies of missing surface (frontier points, open DPlane
cells, grazing points) and scores them with a point z-buffer. nbv-eval showed the proxies rank
views badly: at the seed's view counts the planner covered 83–93 % of the reachable-visible surface
on the Seymour phantoms where a greedy cover of the same reachable views reaches 98 %, and 4 random
reachable views did better than its 4 on stage 3. What the oracle has and the planner lacks is a
surface to test visibility on. This module gives it one:

1. **The predicted surface.** The model inside the volume of interest, triangulated as a height
   field over the wound plane (2-D Delaunay of the points projected along the wound normal, SciPy's
   Qhull). Wound, rim and surrounding skin are a height field at these scales; where the scanner
   measured nothing (a projector shadow behind a wall, a wall too steep to sample, a glossy dropout,
   the mouth of an undermining) the triangulation bridges the hole with triangles much longer than
   the model spacing. Those *gap triangles* stand in for the missing surface, at roughly the right
   place and slope: a bridge from a rim down to the floor it shadowed faces the views that can see
   that wall. Not gaps: folds (corners whose measured normals disagree, as where an undermining's
   underside projects under its rim) and the bays between the cloud's outline and its hull.
2. **What is missing.** Points sampled on the gap triangles every ``sample_spacing_m`` whose nearest
   model point is farther than ``cover_radius_m`` (DESIGN.md's coverage test): each stands for its
   share of uncovered area, in model points (area / spacing²).
3. **What a view would add.** For each candidate pose the samples inside the camera frustum and range,
   at an incidence the scanner measures, with an unobstructed ray to the camera and to the projector
   through the predicted surface (Open3D ``RaycastingScene``, the same rules as
   ``woundscan.nbv.visibility.MeshVisibility``) — the projector averaged over ``roll_samples`` rolls about the
   optical axis, since the view IK chooses the roll — and weighted down beyond ``full_incidence_rad``
   (a slanted surface is sampled sparsely), to nothing at the visibility's incidence limit.
4. **What a view already tried.** A guess can be wrong (an undermining's mouth is not a surface the
   scanner can reach; 2-D triangulation of a surface that folds over bridges air). Each issued view
   records the samples it was predicted to see; in later iterations a sample still missing near one
   of them weighs ``tried_decay`` times less per view that failed to fill it, so the planner does not
   keep returning to a hole no view fills.

Pure, synchronous, no I/O; deterministic for the same input (fixed-seed sampling).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from pydantic import Field
from scipy.spatial import Delaunay, QhullError, cKDTree

from woundscan.core.config import StrictModel
from woundscan.nbv.baselines import cap_basis
from woundscan.nbv.visibility import (T_SCANNER_PROJECTOR, MeshVisibility, VisibilityConfig, geometric_mask,
                            projector_geometric_mask, roll_about_axis, row_norms)


THINNED_GAP_FACTOR = 2.0  # gap edge / voxel of a thinned cloud (its Delaunay edges reach ~1.6 voxels)


class SurfaceGainConfig(StrictModel):
    """The predicted-surface gain (``PlannerConfig.nv_mode = "surface"``)."""

    mesh_max_points: int = Field(60_000, ge=1000, le=5_000_000,
                                 description="the model is thinned (voxel grid) to about this many points before "
                                             "it is triangulated (Qhull's Delaunay grows faster than the point "
                                             "count: 0.20 s for the 309k-point bench model thinned to 52k, 0.10 s "
                                             "at 27k); the phantoms' scans stay below it, a 300k-point model is "
                                             "triangulated at ~2.6 mm and then only holes wider than 2 voxels "
                                             "count")
    gap_edge_m: float = Field(0.0015, gt=0.0, le=0.05,
                              description="triangles with an edge at least this long are sampled for missing surface, m")
    max_edge_m: float = Field(0.08, gt=0.0, le=0.5,
                              description="longer triangles are not gaps (a wound is not missing a hole this "
                                          "wide)")
    hull_edge_m: float = Field(0.01, gt=0.0, le=0.5,
                               description="triangles longer than this in the wound plane that reach the "
                                           "triangulation's hull "
                                           "through other such triangles are the bays between the cloud's "
                                           "outline and its hull, not missing surface (a narrower gap that "
                                           "runs out to the edge of the volume of interest stays a gap)")
    cover_radius_m: float = Field(0.001, gt=0.0, le=0.01,
                                  description="a gap sample this close to a model point is covered already "
                                              "(DESIGN.md coverage@1 mm)")
    sample_spacing_m: float = Field(0.001, gt=0.0, le=0.01, description="gap samples, one per this spacing squared")
    max_samples: int = Field(6000, ge=100, le=1_000_000,
                             description="visibility is tested on at most this many samples (fixed-seed "
                                         "subsample, weights scaled to the full area)")
    max_raw_samples: int = Field(400_000, ge=1000, le=10_000_000,
                                 description="cap on the samples drawn before the coverage test (the spacing is "
                                             "widened to fit)")
    roll_samples: int = Field(4, ge=1, le=36, description="projector rolls averaged (the IK picks the roll)")
    lift_m: float = Field(2e-4, ge=0.0, le=0.005, description="ray origins lifted off the triangle they lie on")
    tried_radius_m: float = Field(0.001, ge=0.0, le=0.02,
                                  description="a missing sample this close to one an earlier view was predicted "
                                              "to see counts as tried by that view")
    tried_decay: float = Field(0.5, ge=0.0, le=1.0,
                               description="weight factor per earlier view that was predicted to fill a sample "
                                           "and did not (1 = no memory)")
    fold_cos: float = Field(-0.2, ge=-1.0, le=1.0,
                            description="a gap triangle with two corners whose normals are more than acos(this) "
                                        "apart is a fold of the triangulation, not a gap (-1 = keep all)")
    full_incidence_rad: float = Field(math.radians(45.0), ge=0.0, lt=math.pi / 2,
                                      description="a sample seen closer to its normal than this counts fully; "
                                                  "beyond, its weight falls linearly in cos θ to 0 at the "
                                                  "visibility's max_incidence_rad (the scanner samples a "
                                                  "slanted surface more sparsely; 0 = every visible sample "
                                                  "counts fully)")
    min_gain_fraction: float = Field(0.003, ge=0.0, le=1.0,
                                     description="stop (no_hypotheses) when no reachable view is predicted to "
                                                 "add this share of the model's points (at least the planner's "
                                                 "min_visible_points); replaces the planner's "
                                                 "min_gain_fraction in this mode")
    seed: int = Field(0, description="seed of the sampling")


@dataclass
class GapSurface:
    """The predicted surface (``mesh_vertices``/``mesh_triangles``, base frame) and its missing part:
    ``points`` on gap triangles, their ``normals`` (facing the side the model was seen from) and
    ``weights`` (uncovered area each stands for, in model points)."""

    mesh_vertices: NDArray[np.float64]
    mesh_triangles: NDArray[np.int64]
    points: NDArray[np.float64]
    normals: NDArray[np.float64]
    weights: NDArray[np.float64]
    gap_triangle: NDArray[np.bool_] = field(default_factory=lambda: np.zeros(0, dtype=bool))  # per mesh triangle
    gap_area_m2: float = 0.0
    missing_area_m2: float = 0.0
    stats: dict[str, float] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.points)


def _thin(points: NDArray, normals: NDArray, max_points: int) -> tuple[NDArray, NDArray, float]:
    """(points, normals, voxel size used — 0 when the cloud is small enough as it is)."""
    if len(points) <= max_points:
        return points, normals, 0.0
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pcd.normals = o3d.utility.Vector3dVector(normals)
    lo, hi = points.min(axis=0), points.max(axis=0)
    # the voxel that leaves ~max_points of a surface (area ~ N·s² at spacing s)
    spacing = math.sqrt(float(np.prod(np.sort(hi - lo)[1:])) / max_points)
    for _ in range(6):
        down = pcd.voxel_down_sample(spacing)
        if len(down.points) <= max_points:
            break
        spacing *= 1.25
    return np.asarray(down.points, dtype=np.float64), np.asarray(down.normals, dtype=np.float64), spacing


def _longest_edge(vertices: NDArray, tri: NDArray[np.int64]) -> NDArray[np.float64]:
    """Per triangle, its longest edge (vertices in 3-D, or their 2-D projections)."""
    a, b, c = vertices[tri[:, 0]], vertices[tri[:, 1]], vertices[tri[:, 2]]
    sq = lambda d: np.einsum("ij,ij->i", d, d)  # noqa: E731
    return np.sqrt(np.maximum(np.maximum(sq(b - a), sq(c - b)), sq(a - c)))


def _outside(long: NDArray[np.bool_], neighbors: NDArray) -> NDArray[np.bool_]:
    """Long triangles connected to the triangulation's convex hull through long triangles: the
    bays and slivers between the cloud's outline and its hull, not holes in the surface (a hole is
    ringed by measured surface, so its bridges never reach the hull)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    m = len(long)
    rows, cols = [], []
    for k in range(3):
        nb = neighbors[:, k]
        i = np.flatnonzero(long & ((nb < 0) | long[np.maximum(nb, 0)]))
        j = np.where(nb[i] < 0, m, nb[i])  # node m: the outside
        rows.append(i)
        cols.append(j)
    r, c = np.concatenate(rows), np.concatenate(cols)
    g = coo_matrix((np.ones(len(r), dtype=np.int8), (r, c)), shape=(m + 1, m + 1))
    _, label = connected_components(g, directed=False)
    return long & (label[:m] == label[m])


def predicted_gaps(points: NDArray, normals: NDArray, axis: NDArray, config: SurfaceGainConfig | None = None
                   ) -> GapSurface:
    """The predicted surface and its missing samples (see the module docstring, steps 1–2).

    ``points``/``normals``: the model in the volume of interest (base frame, normals facing the
    views); ``axis``: the wound normal, the height direction of the triangulation.
    """
    cfg = config or SurfaceGainConfig()
    p_all = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    n_all = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    if len(n_all) != len(p_all):
        raise ValueError(f"predicted_gaps: {len(n_all)} normals for {len(p_all)} points")
    empty = GapSurface(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64), np.zeros((0, 3)), np.zeros((0, 3)),
                       np.zeros(0))
    if len(p_all) < 3:
        return empty
    p, n, voxel = _thin(p_all, n_all, cfg.mesh_max_points)
    nn, e1, e2 = cap_basis(np.asarray(axis, dtype=np.float64))
    uv = np.column_stack([p @ e1, p @ e2])
    try:
        dl = Delaunay(uv)
    except QhullError:
        return empty  # all points on a line in the wound plane: nothing to bridge
    tri = dl.simplices.astype(np.int64)
    A, B, C = p[tri[:, 0]], p[tri[:, 1]], p[tri[:, 2]]
    lmax = _longest_edge(p, tri)
    # a thinned cloud's own triangles are longer: only holes well beyond its voxel count
    gap_edge = max(cfg.gap_edge_m, THINNED_GAP_FACTOR * voxel)
    keep = (lmax <= cfg.max_edge_m) & ~_outside(_longest_edge(uv, tri) > max(cfg.hull_edge_m, gap_edge),
                                                 dl.neighbors)
    tri, A, B, C, lmax = tri[keep], A[keep], B[keep], C[keep], lmax[keep]
    cross = np.cross(B - A, C - A)
    area2 = row_norms(cross)
    ok = area2 > 1e-12
    tn = np.zeros_like(cross)
    tn[ok] = cross[ok] / area2[ok, None]
    # face the side the surface was seen from: the mean of the corners' normals (the scanner's
    # normals face their view), the wound normal where those cancel
    vn = n[tri[:, 0]] + n[tri[:, 1]] + n[tri[:, 2]]
    ref = np.where((np.abs(np.einsum("ij,ij->i", vn, tn)) > 1e-6)[:, None], vn, nn[None, :])
    tn *= np.where(np.einsum("ij,ij->i", ref, tn) < 0, -1.0, 1.0)[:, None]
    gap = ok & (lmax > gap_edge)
    if cfg.fold_cos > -1.0:
        # corners whose measured normals disagree: the triangulation folded (a rim over an
        # undermining, seen from above and from the side, projects onto its own underside): the
        # bridge runs through tissue or air, not over missing surface. A bridge from a rim down to
        # the floor it shadowed has both ends facing up.
        na, nb, nc = n[tri[:, 0]], n[tri[:, 1]], n[tri[:, 2]]
        cmin = np.minimum(np.minimum(np.einsum("ij,ij->i", na, nb), np.einsum("ij,ij->i", nb, nc)),
                          np.einsum("ij,ij->i", nc, na))
        gap &= cmin >= cfg.fold_cos
    area = 0.5 * area2
    stats = {"mesh_points": float(len(p)), "triangles": float(len(tri)), "gap_triangles": float(gap.sum())}
    out = GapSurface(p, tri, np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), gap, float(area[gap].sum()), 0.0, stats)
    if not gap.any():
        return out

    gi = np.flatnonzero(gap)
    spacing = cfg.sample_spacing_m
    total = float(area[gi].sum())
    if total / spacing ** 2 > cfg.max_raw_samples:
        spacing = math.sqrt(total / cfg.max_raw_samples)
    k = np.maximum(1, np.ceil(area[gi] / spacing ** 2)).astype(np.int64)
    owner = np.repeat(gi, k)
    rng = np.random.default_rng(cfg.seed)
    r1 = np.sqrt(rng.random(len(owner)))
    r2 = rng.random(len(owner))
    s = ((1.0 - r1)[:, None] * A[owner] + (r1 * (1.0 - r2))[:, None] * B[owner] + (r1 * r2)[:, None] * C[owner])
    w = np.repeat(area[gi] / k, k)  # m² per sample
    d, _ = cKDTree(p_all).query(s, k=1, distance_upper_bound=cfg.cover_radius_m)
    miss = ~np.isfinite(d)
    s, w, owner = s[miss], w[miss], owner[miss]
    out.missing_area_m2 = float(w.sum())
    out.stats["missing_samples"] = float(len(s))
    if len(s) > cfg.max_samples:
        sel = np.sort(rng.choice(len(s), cfg.max_samples, replace=False))
        scale = float(w.sum() / w[sel].sum())
        s, w, owner = s[sel], w[sel] * scale, owner[sel]
    out.points = s
    out.normals = tn[owner]
    out.weights = w / cfg.sample_spacing_m ** 2  # in model points (one per spacing²)
    return out


class SurfaceGain:
    """Scores candidate views on one ``GapSurface`` (step 3) with the memory of tried samples (step 4)."""

    def __init__(self, gaps: GapSurface, visibility: VisibilityConfig, config: SurfaceGainConfig | None = None,
                 earlier_eyes: NDArray | None = None, novelty_rad: float = 0.0,
                 tried: list[NDArray] | None = None) -> None:
        self.cfg = config or SurfaceGainConfig()
        self.gaps = gaps
        self.vis = visibility
        self._cam_only = visibility.model_copy(update={"projector_rule": False})
        # the bridges occlude too: the rim that cast a shadow is there, and so is the overhang of an
        # undermining (nbv-eval: leaving them out, or starting the rays 3 mm behind them, did no better).
        # One thread: the planner runs beside registration and the sensors on a 2-core station.
        self._mesh = (MeshVisibility(gaps.mesh_vertices, gaps.mesh_triangles, visibility, nthreads=1)
                      if len(gaps.mesh_triangles) else None)
        self.weights = np.asarray(gaps.weights, dtype=np.float64).copy()
        self.tried_views = np.zeros(len(gaps), dtype=np.int64)
        if tried and len(gaps) and self.cfg.tried_decay < 1.0 and self.cfg.tried_radius_m > 0:
            for pts in tried:
                if len(pts):
                    d, _ = cKDTree(pts).query(gaps.points, k=1, distance_upper_bound=self.cfg.tried_radius_m)
                    self.tried_views += np.isfinite(d)
            self.weights *= self.cfg.tried_decay ** self.tried_views
        self._origins = gaps.points + self.cfg.lift_m * gaps.normals
        self._cos_nov = math.cos(novelty_rad)
        self._prev_dirs: NDArray | None = None
        eyes = np.zeros((0, 3)) if earlier_eyes is None else np.asarray(earlier_eyes, dtype=np.float64).reshape(-1, 3)
        if novelty_rad > 0 and len(eyes) and len(gaps):
            d = eyes[None, :, :] - gaps.points[:, None, :]
            self._prev_dirs = d / np.linalg.norm(d, axis=2, keepdims=True)

    def _unoccluded(self, idx: NDArray[np.int64], eye: NDArray) -> NDArray[np.bool_]:
        if self._mesh is None or len(idx) == 0:
            return np.ones(len(idx), dtype=bool)
        return ~self._mesh.occluded(self._origins[idx], eye)

    def _camera_candidates(self, T: NDArray) -> NDArray[np.int64]:
        g = self.gaps
        m = geometric_mask(T, g.points, g.normals, self._cam_only)
        idx = np.flatnonzero(m & (self.weights > 0))
        if self._prev_dirs is not None and len(idx):
            ray = T[:3, 3] - g.points[idx]
            ray /= row_norms(ray)[:, None]
            fresh = np.einsum("nk,nvk->nv", ray, self._prev_dirs[idx]).max(axis=1) <= self._cos_nov
            idx = idx[fresh]
        return idx

    def bound(self, T_base_scanner: NDArray) -> float:
        """Occlusion- and projector-free upper bound of ``gain``."""
        idx = self._camera_candidates(np.asarray(T_base_scanner, dtype=np.float64))
        return float(self.weights[idx].sum())

    def seen(self, T_base_scanner: NDArray) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
        """Samples the view would measure and the expected share of each it fills (projector rolls
        that light it, times the incidence weight)."""
        T = np.asarray(T_base_scanner, dtype=np.float64)
        g = self.gaps
        idx = self._camera_candidates(T)
        if len(idx):
            idx = idx[self._unoccluded(idx, T[:3, 3])]
        f = np.ones(len(idx))
        if len(idx) and self.vis.projector_rule:
            lit = np.zeros(len(idx))
            for k in range(self.cfg.roll_samples):
                Tr = roll_about_axis(T, 2.0 * math.pi * k / self.cfg.roll_samples)
                # the projector's pattern and incidence at this roll, then its ray
                sub = np.flatnonzero(projector_geometric_mask(Tr, g.points[idx], g.normals[idx], self.vis))
                Tp = Tr @ T_SCANNER_PROJECTOR
                ok = np.zeros(len(idx), dtype=bool)
                ok[sub[self._unoccluded(idx[sub], Tp[:3, 3])]] = True
                lit += ok
            keep = lit > 0
            idx, f = idx[keep], lit[keep] / self.cfg.roll_samples
        c_full, c_max = math.cos(self.cfg.full_incidence_rad), math.cos(self.vis.max_incidence_rad)
        if self.cfg.full_incidence_rad > 0 and c_full > c_max and len(idx):
            ray = T[:3, 3] - g.points[idx]
            cos_i = np.einsum("ij,ij->i", ray, g.normals[idx]) / row_norms(ray)
            f = f * np.clip((cos_i - c_max) / (c_full - c_max), 0.0, 1.0)
        return idx, f

    def gain(self, T_base_scanner: NDArray) -> float:
        """Predicted missing surface the view would measure, in model points."""
        idx, f = self.seen(T_base_scanner)
        return float(self.weights[idx] @ f) if len(idx) else 0.0


__all__ = ["SurfaceGainConfig", "GapSurface", "SurfaceGain", "predicted_gaps"]
