"""Ground-truth metrics of the simulated bench (DESIGN.md "Ground truth and metrics").

* **Coverage** — share of the ground-truth wound surface (the *target* wound's triangles: label ≥ 1
  and, in a scene with several lesions, the target's lesion id; base frame) that has a fused point
  within 0.5 / 1.0 / 2.0 mm. The surface is sampled densely and
  area-weighted with a seeded generator (every sample stands for the same area), so coverage is
  the covered fraction of the samples.
* **Accuracy** — distance of the fused points inside the volume of interest to the true surface
  (Open3D ``RaycastingScene.compute_distance``): mean, RMS, 95th percentile.
* ``visible_surface_mask`` — which samples a set of scanner poses can measure at all (in the
  field of view and range, seen by both camera and projector, not too oblique). The share of
  the wound that the *reachable* views can see is the ceiling any planner is measured against.
* ``greedy_view_cover`` — how few of a set of views see how much of that surface: the greedy set
  cover of ``visible_surface_mask``'s per-view matrix, the yardstick for a planner's view count.

Nothing here imports the simulator: a scene is anything with ``vertices_base()``, ``triangles``
and ``triangle_labels()`` (``woundscan.mocks.scene.Scene`` has them, and ``target_triangle_mask()``),
or plain arrays.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import open3d as o3d
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from woundscan.core.types import PHOXI_M_HALF, PHOXI_M_PROJECTOR_IN_SCANNER_M, PHOXI_M_RANGE_M
from woundscan.core.transforms import apply, inv
from woundscan.core.types import CameraIntrinsics
from woundscan.nbv.types import Box

COVERAGE_THRESHOLDS_M = (0.0005, 0.001, 0.002)


@dataclass
class SurfaceSamples:
    """Area-uniform samples of a surface: every sample stands for ``area_m2 / len`` of it."""

    points: NDArray[np.float64]  # N×3 base frame
    normals: NDArray[np.float64]  # N×3 unit (triangle normals; orientation as the mesh winds)
    triangle: NDArray[np.int64]  # N, source triangle
    area_m2: float

    def __len__(self) -> int:
        return len(self.points)

    def subset(self, mask: NDArray[np.bool_]) -> "SurfaceSamples":
        m = np.asarray(mask, dtype=bool)
        frac = float(m.mean()) if len(m) else 0.0
        return SurfaceSamples(self.points[m], self.normals[m], self.triangle[m], self.area_m2 * frac)


@dataclass
class CoverageResult:
    thresholds_m: tuple[float, ...]
    fractions: tuple[float, ...]  # covered share of the samples, one per threshold
    n_samples: int

    def at(self, threshold_m: float) -> float:
        for t, f in zip(self.thresholds_m, self.fractions):
            if math.isclose(t, threshold_m, rel_tol=1e-9, abs_tol=1e-12):
                return f
        raise KeyError(f"coverage was not computed at {threshold_m} m (have {self.thresholds_m})")

    def as_dict(self) -> dict[str, float]:
        return {f"coverage_{t * 1e3:g}mm": f for t, f in zip(self.thresholds_m, self.fractions)}


@dataclass
class AccuracyResult:
    mean_m: float
    rms_m: float
    p95_m: float
    max_m: float
    n_points: int

    def as_dict(self) -> dict[str, float]:
        return {"accuracy_mean_mm": self.mean_m * 1e3, "accuracy_rms_mm": self.rms_m * 1e3,
                "accuracy_p95_mm": self.p95_m * 1e3, "accuracy_max_mm": self.max_m * 1e3,
                "accuracy_points": self.n_points}


class GroundTruth:
    """The true surface of a scene in the base frame, with per-triangle labels."""

    def __init__(self, vertices_base: NDArray, triangles: NDArray, triangle_labels: NDArray,
                 target_mask: NDArray | None = None) -> None:
        self.vertices = np.asarray(vertices_base, dtype=np.float64).reshape(-1, 3)
        self.triangles = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
        self.triangle_labels = np.asarray(triangle_labels, dtype=np.int64).reshape(-1)
        if len(self.triangle_labels) != len(self.triangles):
            raise ValueError(f"GroundTruth: {len(self.triangles)} triangles but {len(self.triangle_labels)} labels")
        # the wound the scan is for: every wound triangle unless the scene names a target among several
        self.target_mask = (self.triangle_labels >= 1) if target_mask is None else \
            np.asarray(target_mask, dtype=bool).reshape(-1)
        if len(self.target_mask) != len(self.triangles):
            raise ValueError(f"GroundTruth: {len(self.triangles)} triangles but {len(self.target_mask)} target flags")
        if len(self.triangles) and (self.triangles.min() < 0 or self.triangles.max() >= len(self.vertices)):
            raise ValueError("GroundTruth: triangle indices out of range")
        a, b, c = (self.vertices[self.triangles[:, k]] for k in range(3))
        cr = np.cross(b - a, c - a)
        self.triangle_areas = 0.5 * np.linalg.norm(cr, axis=1)
        self.triangle_normals = cr / np.maximum(2.0 * self.triangle_areas, 1e-300)[:, None]
        self._scene: o3d.t.geometry.RaycastingScene | None = None

    @classmethod
    def from_scene(cls, scene) -> "GroundTruth":
        """From a ``woundscan.mocks.scene.Scene`` (or anything with the same three members); with
        ``target_triangle_mask()`` the wound is the target lesion alone (vinnie-venous-large has a
        second ulcer beside it, which the scan is not for: counted, it capped coverage at 70 %)."""
        target = scene.target_triangle_mask() if hasattr(scene, "target_triangle_mask") else None
        return cls(scene.vertices_base(), scene.triangles, scene.triangle_labels(), target)

    @property
    def wound_area_m2(self) -> float:
        return float(self.triangle_areas[self.target_mask].sum())

    @property
    def raycasting(self) -> o3d.t.geometry.RaycastingScene:
        if self._scene is None:
            rs = o3d.t.geometry.RaycastingScene()
            rs.add_triangles(o3d.core.Tensor(self.vertices.astype(np.float32)),
                             o3d.core.Tensor(self.triangles.astype(np.uint32)))
            self._scene = rs
        return self._scene

    def sample(self, triangle_mask: NDArray[np.bool_] | None = None, spacing_m: float = 0.0005,
               seed: int = 0, max_samples: int = 2_000_000) -> SurfaceSamples:
        """Area-uniform random samples of the selected triangles, one per ``spacing_m``² on average."""
        if not spacing_m > 0:
            raise ValueError(f"sample: spacing_m must be positive, got {spacing_m}")
        sel = np.flatnonzero(np.ones(len(self.triangles), bool) if triangle_mask is None
                             else np.asarray(triangle_mask, dtype=bool))
        areas = self.triangle_areas[sel]
        total = float(areas.sum())
        if total <= 0:
            z = np.zeros((0, 3))
            return SurfaceSamples(z, z.copy(), np.zeros(0, np.int64), 0.0)
        n = int(min(max_samples, max(1, math.ceil(total / spacing_m ** 2 - 1e-6))))  # tolerate area round-off
        rng = np.random.default_rng(seed)
        tri = sel[rng.choice(len(sel), size=n, p=areas / total)]
        r1, r2 = rng.random(n), rng.random(n)
        s = np.sqrt(r1)
        w0, w1, w2 = 1.0 - s, s * (1.0 - r2), s * r2  # uniform on the triangle
        v = self.vertices[self.triangles[tri]]
        pts = w0[:, None] * v[:, 0] + w1[:, None] * v[:, 1] + w2[:, None] * v[:, 2]
        return SurfaceSamples(pts, self.triangle_normals[tri], tri.astype(np.int64), total)

    def wound_samples(self, spacing_m: float = 0.0005, seed: int = 0) -> SurfaceSamples:
        """Samples of the target wound's surface (``target_mask``)."""
        return self.sample(self.target_mask, spacing_m, seed)

    def distance(self, points: NDArray) -> NDArray[np.float64]:
        """Unsigned distance of each point to the true surface."""
        p = np.asarray(points, dtype=np.float32).reshape(-1, 3)
        if len(p) == 0:
            return np.zeros(0)
        return self.raycasting.compute_distance(o3d.core.Tensor(p)).numpy().astype(np.float64)


def coverage(samples: SurfaceSamples | NDArray, fused_points: NDArray,
             thresholds_m: Sequence[float] = COVERAGE_THRESHOLDS_M,
             mask: NDArray[np.bool_] | None = None) -> CoverageResult:
    """Share of the samples (optionally only those in ``mask``) with a fused point within each threshold."""
    sp = samples.points if isinstance(samples, SurfaceSamples) else np.asarray(samples, dtype=np.float64)
    sp = sp.reshape(-1, 3)
    if mask is not None:
        sp = sp[np.asarray(mask, dtype=bool)]
    th = tuple(float(t) for t in thresholds_m)
    fp = np.asarray(fused_points, dtype=np.float64).reshape(-1, 3)
    if len(sp) == 0:
        return CoverageResult(th, tuple(0.0 for _ in th), 0)
    if len(fp) == 0:
        return CoverageResult(th, tuple(0.0 for _ in th), len(sp))
    d, _ = cKDTree(fp).query(sp, k=1, distance_upper_bound=max(th) * 1.0001)
    return CoverageResult(th, tuple(float(np.mean(d <= t)) for t in th), len(sp))


def accuracy(fused_points: NDArray, truth: GroundTruth, voi: Box | None = None) -> AccuracyResult:
    """Distances of the fused points (inside ``voi`` if given) to the true surface."""
    p = np.asarray(fused_points, dtype=np.float64).reshape(-1, 3)
    if voi is not None:
        p = p[voi.contains(p)]
    if len(p) == 0:
        return AccuracyResult(math.nan, math.nan, math.nan, math.nan, 0)
    d = truth.distance(p)
    return AccuracyResult(float(d.mean()), float(np.sqrt(np.mean(d ** 2))), float(np.percentile(d, 95)),
                          float(d.max()), len(p))


def visible_surface_mask(samples: SurfaceSamples, truth: GroundTruth, poses: Sequence[NDArray],
                         intrinsics: CameraIntrinsics = PHOXI_M_HALF,
                         range_m: tuple[float, float] = PHOXI_M_RANGE_M,
                         projector_in_scanner_m: Sequence[float] | None = PHOXI_M_PROJECTOR_IN_SCANNER_M,
                         max_incidence_deg: float = 80.0, occlusion_tolerance_m: float = 0.0005,
                         per_view: bool = False) -> NDArray[np.bool_]:
    """Samples that at least one of ``poses`` (``T_base_scanner``) can measure.

    A sample is measurable from a pose when it projects into the image, its depth is inside the
    scanner's range, the camera ray reaches it first (within ``occlusion_tolerance_m``), the
    projector sees it unobstructed (structured light needs both; pass ``None`` to skip) and both
    rays meet the surface within ``max_incidence_deg`` of its normal. With ``per_view`` the
    result is the len(poses)×N matrix instead of the union.
    """
    pts = np.asarray(samples.points, dtype=np.float64)
    nrm = np.asarray(samples.normals, dtype=np.float64)
    n = len(pts)
    out = np.zeros((len(poses), n), dtype=bool)
    if n == 0:
        return out if per_view else np.zeros(0, dtype=bool)
    rs = truth.raycasting
    cos_max = math.cos(math.radians(max_incidence_deg))
    for k, T in enumerate(poses):
        T = np.asarray(T, dtype=np.float64)
        pc = apply(inv(T), pts)
        uv, z = intrinsics.project(pc)
        with np.errstate(invalid="ignore"):
            ok = (z >= range_m[0]) & (z <= range_m[1]) & (uv[:, 0] >= -0.5) & (uv[:, 0] <= intrinsics.width - 0.5) \
                & (uv[:, 1] >= -0.5) & (uv[:, 1] <= intrinsics.height - 0.5)
        idx = np.flatnonzero(ok)
        if len(idx) == 0:
            continue
        cam = T[:3, 3]
        ray = pts[idx] - cam
        dist = np.linalg.norm(ray, axis=1)
        ray /= dist[:, None]
        # two-sided: mesh winding need not be consistent, the camera decides which side is outside
        good = np.abs(np.einsum("ij,ij->i", nrm[idx], ray)) >= cos_max
        hits = rs.cast_rays(o3d.core.Tensor(np.hstack([np.broadcast_to(cam, ray.shape), ray]).astype(np.float32)))
        t_hit = hits["t_hit"].numpy().astype(np.float64)
        good &= t_hit >= dist - occlusion_tolerance_m
        if projector_in_scanner_m is not None:
            pj = apply(T, np.asarray(projector_in_scanner_m, dtype=np.float64))
            to_pj = pj - pts[idx]
            dpj = np.linalg.norm(to_pj, axis=1)
            to_pj /= dpj[:, None]
            good &= np.abs(np.einsum("ij,ij->i", nrm[idx], to_pj)) >= cos_max
            # from the projector towards the sample: the first hit must be the sample itself
            back = rs.cast_rays(o3d.core.Tensor(np.hstack([np.broadcast_to(pj, to_pj.shape), -to_pj])
                                                .astype(np.float32)))["t_hit"].numpy().astype(np.float64)
            good &= back >= dpj - occlusion_tolerance_m
        out[k, idx[good]] = True
    return out if per_view else out.any(axis=0)


@dataclass
class ViewCover:
    """A greedy view cover: the picked rows in order and the samples seen after each pick."""

    order: list[int]  # row indices of the per-view matrix, in the order picked
    seen: list[int]  # samples seen by the first k picks, k = 1..len(order)
    total: int  # samples seen by any row (what a complete cover reaches)

    def share_after(self, k: int) -> float:
        """Share of ``total`` the first ``k`` picks see (all picks' share once k exceeds them)."""
        if self.total == 0 or k <= 0 or not self.seen:
            return 0.0
        return self.seen[min(k, len(self.seen)) - 1] / self.total

    def views_to(self, share: float) -> int | None:
        """Fewest picks that see at least ``share`` of ``total`` (None: the cover never gets there)."""
        for i, n in enumerate(self.seen):
            if n >= share * self.total - 1e-9:
                return i + 1
        return None


def greedy_view_cover(visible: NDArray[np.bool_], first: int | None = None, max_views: int | None = None
                      ) -> ViewCover:
    """Greedy set cover of the views' visibility (``visible``: P views × N samples, e.g.
    ``visible_surface_mask(..., per_view=True)``): each step takes the view that sees most samples
    no earlier pick saw (ties: the lowest row index, so the answer is deterministic), until no view
    adds any or ``max_views`` are picked. ``first`` forces the first pick (a planner that cannot
    choose its first view is measured against the cover that starts from the same view).

    Greedy is the standard approximation of maximum coverage with k sets: after k picks it sees at
    least (1 - 1/e) of what the best k views could, and on visibility matrices it is usually close
    to the best; it is not the optimum. Visibility is not coverage at 1 mm either (scanner noise and
    registration lose some of what a view sees), so the share it reaches is an upper-ish yardstick
    for a planner's covered share, not a bound."""
    m = np.asarray(visible, dtype=bool)
    if m.ndim != 2:
        raise ValueError(f"greedy_view_cover: expected a views × samples matrix, got shape {m.shape}")
    if first is not None and not 0 <= first < len(m):
        raise ValueError(f"greedy_view_cover: first={first} is not a row of the {len(m)}-view matrix")
    left = m[:, m.any(axis=0)]  # only samples some view sees can be covered
    total = left.shape[1]
    order: list[int] = []
    seen: list[int] = []
    n_seen = 0
    limit = len(m) if max_views is None else max(0, min(max_views, len(m)))
    while len(order) < limit:
        if first is not None and not order:
            pick = first
        else:
            gains = left.sum(axis=1)
            pick = int(np.argmax(gains))  # the first of the largest: lowest index wins ties
            if gains[pick] == 0:
                break
        new = left[pick]
        n_seen += int(new.sum())
        order.append(pick)
        seen.append(n_seen)
        left = left[:, ~new]  # drop the samples now seen: later gains count only what is still unseen
    return ViewCover(order, seen, total)
