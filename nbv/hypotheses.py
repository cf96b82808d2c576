"""View hypotheses (seed 001, section 5, "hypothesis generation").

Two sources:

* **Frontier points** — the border between densely and sparsely sampled surface. Every frontier
  point proposes the pose on its normal at the scanner's best standoff, looking at it. The poses
  are clustered with K-means and each cluster centre becomes one hypothesis whose size Nh is the
  number of frontier points in the cluster. The feature of a pose is its target point (m) and its
  optical axis scaled by ``axis_weight_m``: a pose is a position plus a direction, and this weight
  says how many metres of target displacement one radian of axis change is worth. (The seed
  clusters quaternions; a quaternion carries the free roll about the axis and a sign ambiguity,
  both of which would split clusters of identical views.)

  Cluster count rule: ``k = ceil(n_frontier / frontier_points_per_cluster)`` clamped to
  ``[1, max_frontier_clusters]`` (and never more than one cluster per ``min_cluster_points``
  frontier points) — the seed infers k from the number of frontier points; a cluster should
  stand for roughly one scanner footprint's worth of under-sampled rim.

* **DPlanes** (discontinuity planes) — edge points (depth jumps in a view's 3×3 neighbourhood)
  are clustered with K-means on their (row, col) in the depth image of the view that saw them,
  and a plane is fitted to each cluster with Open3D's RANSAC ``segment_plane``. The two sides
  of a depth jump, joined, span the surface the view could not see (a steep wall, the floor
  hidden behind a rim), so the plane approximates that hidden surface. The plane normal is
  oriented to the outward side of the surface (the mean normal of the edge points; if that is
  ambiguous, towards the camera that saw them). One hypothesis per DPlane: along the normal at
  the best standoff, looking at the cluster centre. If a cluster is (nearly) a line — only one
  side of the jump was measured — the plane is the one through the line and the viewing ray,
  which is where the hidden surface hangs.

  DPlanes persist across views (``DPlaneSet``, stable ids): a view's edge clusters are computed
  once, a new DPlane that coincides with a live one is merged into it, every DPlane is re-fitted
  to the current (re-registered) positions of its edge points, and a DPlane *retires* once its
  hidden region is covered: the rectangle the edge cluster spans on the plane, looked at from
  the plane's hidden side (a slab of ``dplane_slab_m`` behind it), has non-edge, non-outlier
  model points in at least ``dplane_cover_fraction`` of its ``dplane_cell_m`` cells.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from pydantic import Field
from scipy.spatial import cKDTree
from threadpoolctl import threadpool_limits

from woundscan.core.config import StrictModel
from woundscan.core.types import PHOXI_M_BEST_STANDOFF_M
from woundscan.core.transforms import look_at
from woundscan.nbv.types import EdgePoints, PointClass, ViewHypothesis


class HypothesisConfig(StrictModel):
    """How frontier and discontinuity hypotheses are generated."""

    standoff_m: float = Field(PHOXI_M_BEST_STANDOFF_M, ge=0.40, le=1.118,
                              description="distance from the target at which hypotheses are placed (best standoff)")
    frontier_points_per_cluster: int = Field(150, ge=5, le=100000,
                                             description="cluster-count rule: one cluster per this many frontier points")
    max_frontier_clusters: int = Field(24, ge=1, le=200)
    min_cluster_points: int = Field(8, ge=1, le=10000,
                                    description="fewer frontier/edge points than this make no cluster (noise)")
    axis_weight_m: float = Field(0.10, ge=0.0, le=2.0,
                                 description="K-means weight of the unit optical axis against the target position (m)")
    kmeans_max_fit_points: int = Field(4000, ge=100, le=1_000_000,
                                       description="K-means is fitted on at most this many points (fixed-seed subsample)")
    kmeans_n_init: int = Field(3, ge=1, le=50)
    edge_points_per_cluster: int = Field(80, ge=5, le=100000,
                                         description="cluster-count rule for one view's edge pixels")
    max_edge_clusters_per_view: int = Field(16, ge=1, le=200)
    dplane_distance_m: float = Field(0.003, gt=0.0, le=0.05, description="RANSAC inlier distance of a DPlane")
    dplane_ransac_iterations: int = Field(300, ge=10, le=100000)
    dplane_collinear_m: float = Field(0.0015, ge=0.0, le=0.05,
                                      description="a cluster thinner than this (2nd principal std) is treated as a line")
    dplane_min_patch_m: float = Field(0.012, ge=0.001, le=0.2,
                                      description="smallest extent of a DPlane's hidden region along each axis")
    dplane_slab_m: float = Field(0.04, ge=0.001, le=0.5,
                                 description="depth behind the plane in which covering points are looked for")
    dplane_cell_m: float = Field(0.003, ge=0.0005, le=0.05)
    dplane_cover_fraction: float = Field(0.75, gt=0.0, le=1.0,
                                         description="a DPlane retires when this share of its region's cells has points")
    dplane_progress_min: float = Field(0.05, ge=0.0, le=1.0,
                                       description="a view aimed into a DPlane must raise its coverage this much ...")
    dplane_max_attempts: int = Field(2, ge=1, le=100,
                                     description="... or after this many such views the DPlane retires")
    dplane_merge_distance_m: float = Field(0.012, ge=0.0, le=0.2)
    dplane_merge_angle_rad: float = Field(math.radians(20.0), ge=0.0, le=math.pi)
    seed: int = Field(0, ge=0, description="seed of K-means and RANSAC (results are deterministic)")


def view_pose(target: NDArray, axis_out: NDArray, standoff_m: float) -> NDArray[np.float64]:
    """``T_base_scanner`` at ``standoff_m`` along the unit ``axis_out`` from ``target``, looking at it."""
    a = np.asarray(axis_out, dtype=np.float64)
    a = a / np.linalg.norm(a)
    t = np.asarray(target, dtype=np.float64)
    return look_at(t + standoff_m * a, t)


def cluster_count(n: int, per_cluster: int, max_clusters: int, min_points: int) -> int:
    """The documented cluster-count rule (0 when there are too few points to form one cluster)."""
    if n < min_points:
        return 0
    k = math.ceil(n / per_cluster)
    return int(max(1, min(k, max_clusters, n // max(min_points, 1))))


def _kmeans_labels(features: NDArray, k: int, cfg: HypothesisConfig) -> NDArray[np.int64]:
    n = len(features)
    if k <= 1:
        return np.zeros(n, dtype=np.int64)
    from sklearn.cluster import KMeans  # here, not at import: the daemon's config pulls this module in

    km = KMeans(n_clusters=k, n_init=cfg.kmeans_n_init, random_state=cfg.seed)
    # One thread: these fits are small (ms), and OpenMP workers spinning against the registration's
    # threads on a 2-core station made them take up to a second; a fixed thread count is also
    # what makes the clustering reproducible.
    with threadpool_limits(1):
        if n > cfg.kmeans_max_fit_points:
            rng = np.random.default_rng(cfg.seed)
            fit_idx = np.sort(rng.choice(n, cfg.kmeans_max_fit_points, replace=False))
            km.fit(features[fit_idx])
            return km.predict(features).astype(np.int64)
        return km.fit_predict(features).astype(np.int64)


def _unit_rows(v: NDArray) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    v = np.asarray(v, dtype=np.float64)
    n = np.linalg.norm(v, axis=1)
    ok = np.isfinite(n) & (n > 1e-9)
    out = np.zeros_like(v)
    out[ok] = v[ok] / n[ok, None]
    return out, ok


def frontier_hypotheses(points: NDArray, normals: NDArray, config: HypothesisConfig | None = None,
                        kind: str = "frontier") -> list[ViewHypothesis]:
    """Cluster the per-point poses (each point viewed along its normal); one hypothesis per cluster.

    Used for the seed's frontier points and, with ``kind="grazing"``, for points that were only
    ever seen at a grazing angle (the planner's extension, see ``woundscan.nbv.planner``)."""
    cfg = config or HypothesisConfig()
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    n, ok = _unit_rows(np.asarray(normals).reshape(-1, 3))
    ok &= np.all(np.isfinite(p), axis=1)
    p, n = p[ok], n[ok]
    k = cluster_count(len(p), cfg.frontier_points_per_cluster, cfg.max_frontier_clusters, cfg.min_cluster_points)
    if k == 0:
        return []
    labels = _kmeans_labels(np.hstack([p, cfg.axis_weight_m * n]), k, cfg)
    out: list[ViewHypothesis] = []
    for c in range(k):
        m = labels == c
        size = int(m.sum())
        if size < cfg.min_cluster_points:
            continue
        axis = n[m].sum(axis=0)
        if np.linalg.norm(axis) < 1e-6 * size:  # normals cancel: no consistent viewing side
            continue
        target = p[m].mean(axis=0)
        out.append(ViewHypothesis(view_pose(target, axis, cfg.standoff_m), target, kind, size=size,
                                  source_id=c))
    return out


# ----------------------------------------------------------------------------------------- DPlanes

def _pixel_keys(view_index: NDArray, pixels: NDArray) -> NDArray[np.int64]:
    v = np.asarray(view_index, dtype=np.int64)
    px = np.asarray(pixels, dtype=np.int64).reshape(-1, 2)
    return (v << 42) | (px[:, 0] << 21) | px[:, 1]


@dataclass
class DPlane:
    """A discontinuity plane: unit ``normal`` (outward), ``center`` of its edge cluster (base, m).

    ``keys`` identify its edge points (view, row, col) so it follows them across re-registration;
    ``coverage`` is the share of its hidden region found scanned at the last update.
    """

    id: int
    view_index: int
    normal: NDArray[np.float64]
    center: NDArray[np.float64]
    keys: NDArray[np.int64]
    camera_position: NDArray[np.float64]
    line_fit: bool = False
    coverage: float = 0.0
    retired: bool = False
    retired_reason: str = ""
    created_at_update: int = 0
    points: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 3)))
    open_cells: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 3)))  # uncovered cell centres
    attempts: int = 0  # views taken that were predicted to see into this DPlane without covering it

    @property
    def size(self) -> int:
        return int(len(self.keys))

    def hypothesis(self, standoff_m: float) -> ViewHypothesis:
        return ViewHypothesis(view_pose(self.center, self.normal, standoff_m), self.center.copy(), "dplane",
                              size=self.size, source_id=self.id)


def fit_dplane(points: NDArray, normals: NDArray, camera_position: NDArray, cfg: HypothesisConfig
               ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.int64], bool] | None:
    """(unit outward normal, centre, inlier indices, line_fit) for one edge cluster, or None."""
    import open3d as o3d

    p = np.asarray(points, dtype=np.float64)
    if len(p) < max(3, cfg.min_cluster_points):
        return None
    cam = np.asarray(camera_position, dtype=np.float64)
    c0 = p.mean(axis=0)
    _, s, vt = np.linalg.svd(p - c0, full_matrices=False)
    std = s / math.sqrt(len(p))
    if std[1] < cfg.dplane_collinear_m:
        ray = c0 - cam
        nrm = np.cross(vt[0], ray)
        if np.linalg.norm(nrm) < 1e-9 * max(np.linalg.norm(ray), 1e-9):
            return None
        nrm /= np.linalg.norm(nrm)
        inliers = np.arange(len(p))
        line_fit = True
    else:
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
        # Open3D's RANSAC samples per worker thread: only one thread makes the seed reproduce the plane
        prev_threads = o3d.utility.get_max_threads()
        o3d.utility.set_max_threads(1)
        try:
            o3d.utility.random.seed(cfg.seed)
            plane, inl = pcd.segment_plane(cfg.dplane_distance_m, 3, cfg.dplane_ransac_iterations)
        finally:
            o3d.utility.set_max_threads(prev_threads)
        inliers = np.asarray(inl, dtype=np.int64)
        if len(inliers) < cfg.min_cluster_points:
            return None
        nrm = np.asarray(plane[:3], dtype=np.float64)
        nrm /= np.linalg.norm(nrm)
        line_fit = False
    center = p[inliers].mean(axis=0)
    nb = np.asarray(normals, dtype=np.float64)[inliers]
    nb = nb[np.all(np.isfinite(nb), axis=1)]
    side = float(nrm @ nb.mean(axis=0)) if len(nb) else 0.0
    if abs(side) < 0.1:  # edge normals do not decide (e.g. a vertical plane between horizontal surfaces)
        side = float(nrm @ (cam - center))
    if side < 0:
        nrm = -nrm
    return nrm, center, inliers, line_fit


def _patch_axes(dp: DPlane) -> tuple[NDArray, NDArray]:
    """In-plane axes: ``b`` points away from the camera that saw the jump (into the hidden region)."""
    ray = dp.center - dp.camera_position
    w = ray - dp.normal * (ray @ dp.normal)
    if np.linalg.norm(w) < 1e-3 * max(np.linalg.norm(ray), 1e-9):  # plane faces the camera: any axis
        w = np.cross(dp.normal, [1.0, 0.0, 0.0])
        if np.linalg.norm(w) < 1e-6:
            w = np.cross(dp.normal, [0.0, 1.0, 0.0])
    b = w / np.linalg.norm(w)
    a = np.cross(dp.normal, b)
    return a, b


def dplane_cells(dp: DPlane, tree: cKDTree | None, cover_points: NDArray, cfg: HypothesisConfig
                 ) -> tuple[float, NDArray[np.float64]]:
    """(share of the DPlane's hidden-region cells that hold a covering model point, centres of the
    cells that do not — the still-open part of the gap, on the plane; see module doc)."""
    if len(dp.points) == 0:
        return 0.0, np.zeros((0, 3))
    a, b = _patch_axes(dp)
    rel = dp.points - dp.center
    ca, cb = rel @ a, rel @ b
    a_lo, a_hi = float(ca.min()), float(ca.max())
    b_lo, b_hi = float(cb.min()), float(cb.max())
    if a_hi - a_lo < cfg.dplane_min_patch_m:
        mid = (a_lo + a_hi) / 2
        a_lo, a_hi = mid - cfg.dplane_min_patch_m / 2, mid + cfg.dplane_min_patch_m / 2
    if b_hi - b_lo < cfg.dplane_min_patch_m:
        b_hi = b_lo + cfg.dplane_min_patch_m  # grow away from the camera, where the hidden surface is
    na = max(1, int(math.ceil((a_hi - a_lo) / cfg.dplane_cell_m)))
    nb = max(1, int(math.ceil((b_hi - b_lo) / cfg.dplane_cell_m)))
    occupied = np.zeros(na * nb, dtype=bool)
    if tree is not None and len(cover_points):
        # the smallest ball about the centre holding the whole slab box below (a, b and the normal
        # are orthonormal; the 1e-9 covers their rounding): only points inside it can fall in a cell
        radius = math.sqrt(max(abs(a_lo), abs(a_hi)) ** 2 + max(abs(b_lo), abs(b_hi)) ** 2
                           + max(cfg.dplane_slab_m, cfg.dplane_distance_m / 3) ** 2) * (1.0 + 1e-9)
        idx = tree.query_ball_point(dp.center, radius)
        if idx:
            q = cover_points[np.asarray(idx, dtype=np.int64)] - dp.center
            s = q @ dp.normal
            qa, qb = q @ a, q @ b
            m = (s >= -cfg.dplane_slab_m) & (s <= cfg.dplane_distance_m / 3) & (qa >= a_lo) & (qa < a_hi) \
                & (qb >= b_lo) & (qb < b_hi)
            ia = np.minimum(((qa[m] - a_lo) / cfg.dplane_cell_m).astype(np.int64), na - 1)
            ib = np.minimum(((qb[m] - b_lo) / cfg.dplane_cell_m).astype(np.int64), nb - 1)
            occupied[ia * nb + ib] = True
    open_idx = np.flatnonzero(~occupied)
    ua = a_lo + (open_idx // nb + 0.5) * cfg.dplane_cell_m
    ub = b_lo + (open_idx % nb + 0.5) * cfg.dplane_cell_m
    centres = dp.center + ua[:, None] * a + ub[:, None] * b
    return float(occupied.mean()), centres


def dplane_coverage(dp: DPlane, tree: cKDTree | None, cover_points: NDArray, cfg: HypothesisConfig) -> float:
    """Share of the DPlane's hidden-region cells that hold a covering model point (see module doc)."""
    if tree is None or len(cover_points) == 0:
        return 0.0
    return dplane_cells(dp, tree, cover_points, cfg)[0]


class DPlaneSet:
    """The persistent set of DPlanes of one scan (ids are stable; retired planes are kept for reports)."""

    def __init__(self, config: HypothesisConfig | None = None) -> None:
        self.config = config or HypothesisConfig()
        self.planes: list[DPlane] = []
        self._views_done: set[int] = set()
        self._next_id = 0
        self.updates = 0
        self._looked_at: set[int] = set()

    @property
    def active(self) -> list[DPlane]:
        return [p for p in self.planes if not p.retired]

    def _new_planes_for_view(self, v: int, sel: NDArray[np.int64], edges: EdgePoints, keys: NDArray[np.int64],
                             camera: NDArray) -> list[DPlane]:
        cfg = self.config
        k = cluster_count(len(sel), cfg.edge_points_per_cluster, cfg.max_edge_clusters_per_view,
                          cfg.min_cluster_points)
        if k == 0:
            return []
        px = np.asarray(edges.pixels, dtype=np.float64)[sel]
        labels = _kmeans_labels(px, k, cfg)
        pts = np.asarray(edges.points, dtype=np.float64)
        nrm = np.asarray(edges.normals, dtype=np.float64)
        out = []
        for c in range(k):
            idx = sel[labels == c]
            fit = fit_dplane(pts[idx], nrm[idx], camera, cfg)
            if fit is None:
                continue
            normal, center, inl, line_fit = fit
            use = idx[inl]
            out.append(DPlane(-1, v, normal, center, np.sort(keys[use]), np.asarray(camera, dtype=np.float64),
                              line_fit=line_fit, created_at_update=self.updates, points=pts[use]))
        return out

    def _merge_target(self, dp: DPlane) -> DPlane | None:
        cfg = self.config
        cos_max = math.cos(cfg.dplane_merge_angle_rad)
        best, best_d = None, np.inf
        for p in self.active:
            d = float(np.linalg.norm(p.center - dp.center))
            if d <= cfg.dplane_merge_distance_m and float(p.normal @ dp.normal) >= cos_max and d < best_d:
                best, best_d = p, d
        return best

    def update(self, edges: EdgePoints | None, cover_points: NDArray, camera_positions: dict[int, NDArray]) -> None:
        """Fold in the edge points of views not seen before, refresh every live plane, retire covered ones.

        ``cover_points``: the model points that may cover a hidden region (non-edge, non-outlier).
        ``camera_positions``: view index → scanner position (base) of that view.
        """
        cfg = self.config
        self.updates += 1
        if edges is not None and len(edges):
            keys = _pixel_keys(edges.view_index, edges.pixels)
            order = np.argsort(keys, kind="stable")
            sorted_keys = keys[order]
            pts = np.asarray(edges.points, dtype=np.float64)
            nrm = np.asarray(edges.normals, dtype=np.float64)
            vidx = np.asarray(edges.view_index, dtype=np.int64)
            # refresh live planes from the current positions of their edge points
            for dp in self.active:
                pos = np.searchsorted(sorted_keys, dp.keys)
                pos = np.minimum(pos, len(sorted_keys) - 1)
                found = sorted_keys[pos] == dp.keys
                if found.sum() < cfg.min_cluster_points:
                    dp.retired, dp.retired_reason = True, "edges_gone"
                    continue
                rows = order[pos[found]]
                dp.keys = dp.keys[found]
                fit = fit_dplane(pts[rows], nrm[rows], dp.camera_position, cfg)
                if fit is None:
                    dp.retired, dp.retired_reason = True, "degenerate"
                    continue
                dp.normal, dp.center, inl, dp.line_fit = fit
                dp.points = pts[rows]
            for v in sorted(set(int(x) for x in np.unique(vidx)) - self._views_done):
                cam = camera_positions.get(v)
                if cam is None:
                    continue  # that view is not (yet) accepted into the model
                self._views_done.add(v)
                sel = np.flatnonzero(vidx == v)
                for dp in self._new_planes_for_view(v, sel, edges, keys, cam):
                    tgt = self._merge_target(dp)
                    if tgt is not None:
                        tgt.keys = np.union1d(tgt.keys, dp.keys)
                        tgt.points = np.vstack([tgt.points, dp.points])
                        continue
                    dp.id = self._next_id
                    self._next_id += 1
                    self.planes.append(dp)
        else:
            for dp in self.active:
                dp.retired, dp.retired_reason = True, "edges_gone"
        cover = np.asarray(cover_points, dtype=np.float64).reshape(-1, 3)
        live = self.active
        if len(cover) and live:
            # only the points near some live plane can cover it: a box around every plane's query
            # ball (dplane_cells: its patch's bounding radius plus the slab, bounded here from the
            # edge points' spread) — at 300k model points the tree over everything cost ~0.1 s
            lo = np.full(3, np.inf)
            hi = np.full(3, -np.inf)
            for dp in live:
                if len(dp.points) == 0:
                    continue
                spread = float(np.max(np.linalg.norm(dp.points - dp.center, axis=1)))
                r = 1.5 * (spread + cfg.dplane_min_patch_m) + cfg.dplane_slab_m
                lo, hi = np.minimum(lo, dp.center - r), np.maximum(hi, dp.center + r)
            cover = cover[np.all((cover >= lo) & (cover <= hi), axis=1)] if np.all(np.isfinite(lo)) else cover[:0]
        # built once per update for a few dozen ball queries: the unbalanced tree builds in half the time
        tree = cKDTree(cover, balanced_tree=False, compact_nodes=False) if len(cover) else None
        for dp in self.active:
            before = dp.coverage
            dp.coverage, dp.open_cells = dplane_cells(dp, tree, cover, cfg)
            if dp.coverage >= cfg.dplane_cover_fraction:
                dp.retired, dp.retired_reason = True, "covered"
            elif dp.id in self._looked_at:
                # a view was taken that should have seen into this gap; if it did not close it the
                # hidden surface is out of the scanner's reach (tunnel, undermining, gloss)
                if dp.coverage - before < cfg.dplane_progress_min:
                    dp.attempts += 1
                    if dp.attempts >= cfg.dplane_max_attempts:
                        dp.retired, dp.retired_reason = True, "unreachable_gap"
        self._looked_at = set()

    def looked_at(self, ids) -> None:
        """The view just issued is predicted to see into these DPlanes (judged at the next update)."""
        self._looked_at = set(int(i) for i in ids)

    def hypotheses(self) -> list[ViewHypothesis]:
        return [p.hypothesis(self.config.standoff_m) for p in self.active]

    def edge_mask(self, edges: EdgePoints) -> NDArray[np.bool_]:
        """Which of ``edges`` belong to a live DPlane (they count towards Nv)."""
        if edges is None or not len(edges) or not self.active:
            return np.zeros(0 if edges is None else len(edges), dtype=bool)
        keys = _pixel_keys(edges.view_index, edges.pixels)
        live = np.concatenate([p.keys for p in self.active])
        return np.isin(keys, live)


def cover_mask(classes: NDArray) -> NDArray[np.bool_]:
    """Model points that can cover a hidden region: measured densely enough, not on a jump."""
    c = np.asarray(classes)
    return (c == PointClass.CORE) | (c == PointClass.FRONTIER)
