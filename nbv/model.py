"""The reconstruction model: registered views fused inside the volume of interest, with point classes.

``ReconstructionModel(detection_box)`` takes the 3D box of the detected wound (base frame); its
``voi`` is that box inflated by ``voi_margin_m`` so the model can grow beyond the first view's
idea of the wound (seed 001). Every view goes through ``add_view``: it is registered against the
views accepted so far (``woundscan.nbv.registration``), and only if accepted does it join the model.

Representation — the model keeps each accepted view's own points (scanner frame, cropped to the
VOI and a context band around it) and its registered pose, so a pose-graph update simply re-fuses. The *model
points* the planner works on are one measured point per ``classify.point_voxel_m`` voxel (default
1 mm) inside the VOI: a real sample with a source view and pixel (DPlanes need both), a density
that does not grow with the number of overlapping views, and a size bounded by the wound's area
rather than by the number of scans. Per-voxel labels are the majority over every view's points in
the voxel, colours the mean. ``fused_cloud`` is the deliverable: *all* points inside the VOI
voxel-averaged by Open3D (``voxel_down_sample``), labels by majority.

Edges — each view marks depth-discontinuity pixels (``ViewData.edge``, from ``woundscan.nbv.convert``).
Those marks persist, but an edge is *resolved* once another view has measured the same spot as
continuous surface: the nearest point of that view within ``edge_resolve_radius_m`` exists and
lies at least ``edge_resolve_clearance_px`` pixels away from any discontinuity in its own image.
A second view from nearly the same direction sees the same rim as a discontinuity again and does
not resolve it; a view that looks into the occluded wall or fills a glossy hole does. Resolution
is checked both ways when a view arrives (new views can resolve old edges and vice versa).

Everything is synchronous and deterministic; heavy lifting happens in Open3D / SciPy.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import numpy as np
import open3d as o3d
from numpy.typing import NDArray
from pydantic import Field
from scipy.spatial import cKDTree

from woundscan.core.config import StrictModel
from woundscan.core.transforms import apply, check_T, inv, rotate
from woundscan.nbv.classify import ClassifyConfig, classify_points, depth_edges, dilate_grid_flags
from woundscan.nbv.convert import UNKNOWN_LABEL
from woundscan.nbv.registration import AnchorReport, MultiViewRegistration, PoseGraphReport, RegistrationConfig
from woundscan.nbv.types import Box, EdgePoints, PointClass, RegistrationResult, ViewData


class ModelConfig(StrictModel):
    """The reconstruction model: VOI, registration, point classes and edge resolution."""

    voi_margin_m: float = Field(0.01, ge=0.0, le=0.5,
                                description="the detection box is inflated by this to give the volume of interest")
    registration: RegistrationConfig = RegistrationConfig()
    classify: ClassifyConfig = ClassifyConfig()
    edge_resolve_radius_m: float = Field(0.001, gt=0.0, le=0.02,
                                         description="another view's point this close to an edge point can resolve it")
    edge_resolve_clearance_px: int = Field(1, ge=0, le=10,
                                           description="...if it is at least this many pixels from a discontinuity "
                                                       "in its own scan")


@dataclass
class FusedCloud:
    """The output cloud (base frame, metres): voxel-averaged points, unit normals, colours 0..1, labels."""

    points: NDArray[np.float64]
    normals: NDArray[np.float64]
    colors: NDArray[np.float64]
    labels: NDArray[np.int32]  # majority label per voxel; UNKNOWN_LABEL where no view knew
    views: NDArray[np.int32]  # how many views contributed to each voxel

    def __len__(self) -> int:
        return len(self.points)

    def to_open3d(self) -> o3d.t.geometry.PointCloud:
        """As an Open3D tensor cloud with ``labels`` as an extra attribute (``o3d.t.io.write_point_cloud``)."""
        pc = o3d.t.geometry.PointCloud(o3d.core.Tensor(self.points))
        pc.point.normals = o3d.core.Tensor(self.normals.astype(np.float32))
        pc.point.colors = o3d.core.Tensor(self.colors.astype(np.float32))
        pc.point.labels = o3d.core.Tensor(self.labels.reshape(-1, 1).astype(np.int32))
        return pc


@dataclass
class _Stored:
    """One accepted view as the model keeps it (cropped to the VOI and its context band, scanner frame)."""

    view: ViewData  # cropped copy with T_base_scanner set
    pos: int  # position in the accepted list (pose index of the registration)
    edge: NDArray[np.bool_]  # discontinuity marks
    near_edge: NDArray[np.bool_]  # marks grown by edge_resolve_clearance_px in the scan grid
    resolved: NDArray[np.bool_]  # persistent: some other view saw this edge point as continuous surface
    tree: cKDTree  # scanner-frame KD-tree (stays valid when the pose changes)


def _voxel_order(key: NDArray[np.int64], edge: NDArray[np.bool_], pos: NDArray, local: NDArray[np.int64]
                 ) -> NDArray[np.int64]:
    """``np.lexsort((local, pos, ~edge, key))``: by voxel, live edges first, then earliest view, then
    pixel. (view position, pixel) is unique per point, so the four keys packed into one int64 sort to
    the same order with one argsort — a third of the lexsort's time on 10⁶ points."""
    widths = [int(max(int(a.max()), 1)).bit_length() for a in (key, pos, local)]
    if sum(widths) + 1 > 63:
        return np.lexsort((local, pos, ~edge, key))
    wk, wp, wl = widths
    packed = (key.astype(np.int64) << (1 + wp + wl)) | ((~edge).astype(np.int64) << (wp + wl)) \
        | (pos.astype(np.int64) << wl) | local.astype(np.int64)
    return np.argsort(packed)


class ReconstructionModel:
    """Fused, classified reconstruction of the volume of interest (see module docstring)."""

    STORE_MARGIN_M = 0.005

    def __init__(self, detection_box: Box, config: ModelConfig | None = None) -> None:
        self.config = config or ModelConfig()
        lo, hi = np.asarray(detection_box.lo, dtype=np.float64), np.asarray(detection_box.hi, dtype=np.float64)
        if lo.shape != (3,) or hi.shape != (3,) or not np.all(np.isfinite(lo)) or not np.all(np.isfinite(hi)) \
                or np.any(hi <= lo):
            raise ValueError(f"ReconstructionModel: detection box must have lo < hi, got lo={lo} hi={hi}")
        self.detection_box = Box(lo, hi)
        self.voi = self.detection_box.inflated(self.config.voi_margin_m)
        c = self.config.classify
        # neighbours of a VOI point need their own full neighbourhood to be classified right
        self.context = self.voi.inflated(2.0 * c.radius_m + c.point_voxel_m)
        self.registration = MultiViewRegistration(self.config.registration, self.voi)
        self.results: list[RegistrationResult] = []  # every view offered, accepted or not
        self._stored: list[_Stored] = []
        self.revision = 0  # bumps whenever points, poses or classes may have changed
        self.timings_s: dict[str, float] = {}
        self._fused: dict[str, NDArray] | None = None
        self._classes: NDArray[np.int8] | None = None
        self._density: NDArray[np.int64] | None = None

    # ------------------------------------------------------------------ views
    @property
    def views(self) -> list[ViewData]:
        """Accepted views (cropped to the VOI and its context band; pixels keep their scan-grid
        coordinates) with their registered ``T_base_scanner``."""
        return [s.view for s in self._stored]

    @property
    def last_pose_graph(self) -> PoseGraphReport | None:
        return self.registration.last_pose_graph

    @property
    def last_anchor(self) -> AnchorReport | None:
        """Where the latest accepted view left the model in the base frame: whether the in-scan hand-eye
        estimate was applied, and if not, why (``reason``)."""
        return self.registration.last_anchor

    @property
    def placement_verified(self) -> bool:
        """False while the model's place in the base frame rests on uncorrected priors although the
        in-scan hand-eye estimate was asked for (``registration.anchor = "priors"`` with
        ``self_calibrate_hand_eye``) and has not been applied yet: the planner then keeps scanning
        (``PlannerConfig.anchor_min_views``). A station calibrated by ``woundscan calibrate`` turns the
        estimate off and trusts its calibration; ``anchor = "first_view"`` trusts the first prior."""
        cfg = self.registration.cfg
        if cfg.anchor != "priors" or not cfg.self_calibrate_hand_eye:
            return True
        a = self.last_anchor
        return a is not None and a.hand_eye_estimated

    def add_view(self, view: ViewData) -> RegistrationResult:
        """Register ``view``; if accepted, fuse it and update edge resolution. Never raises for bad data:
        a view that cannot be registered comes back with ``accepted=False`` and the reason."""
        t0 = time.perf_counter()
        if any(s.view.index == view.index for s in self._stored):
            raise ValueError(f"ReconstructionModel.add_view: view {view.index} was already accepted")
        T_prior = check_T(view.T_base_scanner_prior, f"view {view.index}: T_base_scanner_prior")
        pts = np.asarray(view.points, dtype=np.float32).reshape(-1, 3)
        nrm = np.asarray(view.normals, dtype=np.float32).reshape(-1, 3)
        if len(nrm) != len(pts) or len(view.pixels) != len(pts):
            raise ValueError(f"view {view.index}: points, normals and pixels differ in length")
        finite = np.isfinite(pts).all(axis=1) & np.isfinite(nrm).all(axis=1)
        crop = self.registration.crop
        if crop is not None:
            # One pass over the full scan. Registration only uses points inside its box under the
            # initial guess, and the VOI sits crop_margin_m inside that box, so nothing the model
            # keeps is lost; the box test is repeated with the registered pose when storing.
            T_guess = T_prior @ self.registration.hand_eye
            finite[finite] = crop.contains(apply(T_guess, pts[finite].astype(np.float64)))
        res = self.registration.register(view.index, pts[finite], nrm[finite], T_prior)
        self.results.append(res)
        if not res.accepted:
            self.timings_s = {"add_view": time.perf_counter() - t0}
            return res
        self._store(view, finite, len(self.registration.poses) - 1)
        self._sync_poses()
        self._update_resolution(self._stored[-1])
        self._dirty()
        self.timings_s = {"add_view": time.perf_counter() - t0, "register": res.time_s}
        return res

    def _store(self, view: ViewData, finite: NDArray[np.bool_], pos: int) -> None:
        T = self.registration.poses[pos]
        # the registration keeps its own clouds; the model needs the VOI and its context band
        # (plus room for later pose-graph / anchoring adjustments, which are sub-millimetre)
        keep = finite.copy()
        keep[finite] = self.context.inflated(self.STORE_MARGIN_M).contains(
            apply(T, np.asarray(view.points, dtype=np.float64)[finite]))
        edge_full = view.edge
        if edge_full is None:
            edge_full = self._edges_from_grid(view)
        edge_full = np.asarray(edge_full, dtype=bool)
        grown_full = dilate_grid_flags(edge_full, view.pixels, view.grid_shape,
                                       self.config.edge_resolve_clearance_px)

        def sub(a):
            return None if a is None else np.asarray(a)[keep].copy()

        cropped = dataclasses.replace(
            view, points=np.asarray(view.points, dtype=np.float32)[keep].copy(),
            normals=np.asarray(view.normals, dtype=np.float32)[keep].copy(), pixels=sub(view.pixels),
            colors=sub(view.colors), labels=sub(view.labels), edge=edge_full[keep].copy(),
            T_base_scanner=T.copy())
        self._stored.append(_Stored(cropped, pos, cropped.edge, grown_full[keep].copy(),
                                    np.zeros(int(keep.sum()), dtype=bool),
                                    cKDTree(cropped.points.astype(np.float64))))

    @staticmethod
    def _edges_from_grid(view: ViewData) -> NDArray[np.bool_]:
        """Depth edges for a view that came without them (synthetic data): rebuild the organised grid."""
        grid = np.full(tuple(view.grid_shape) + (3,), np.nan, dtype=np.float32)
        px = np.asarray(view.pixels)
        grid[px[:, 0], px[:, 1]] = view.points
        try:
            img = depth_edges(grid)
        except ValueError:
            return np.zeros(len(px), dtype=bool)
        return img[px[:, 0], px[:, 1]]

    def _sync_poses(self) -> None:
        for s in self._stored:
            s.view.T_base_scanner = self.registration.poses[s.pos].copy()

    def _update_resolution(self, new: _Stored) -> None:
        """Edges of earlier views that ``new`` sees continuously are resolved, and vice versa."""
        r = self.config.edge_resolve_radius_m
        for old in self._stored[:-1]:
            for a, b in ((old, new), (new, old)):
                cand = np.flatnonzero(a.edge & ~a.resolved)
                if len(cand) == 0:
                    continue
                # a's edge points in b's scanner frame
                q = apply(inv(b.view.T_base_scanner) @ a.view.T_base_scanner, a.view.points[cand])
                d, nn = b.tree.query(q, k=1, distance_upper_bound=r)
                hit = np.isfinite(d)
                ok = np.zeros(len(cand), dtype=bool)
                ok[hit] = ~b.near_edge[nn[hit]]
                a.resolved[cand[ok]] = True

    def _dirty(self) -> None:
        self._fused = None
        self._classes = None
        self._density = None
        self.revision += 1

    # ------------------------------------------------------------------ fusion
    @staticmethod
    def _view_colors(v: ViewData, idx: NDArray[np.int64]) -> NDArray[np.float64]:
        return np.asarray(v.colors, dtype=np.float64)[idx] if v.colors is not None else np.full((len(idx), 3), 0.5)

    @staticmethod
    def _view_labels(v: ViewData, idx: NDArray[np.int64]) -> NDArray[np.int64]:
        return np.asarray(v.labels, dtype=np.int64)[idx] if v.labels is not None \
            else np.full(len(idx), UNKNOWN_LABEL, dtype=np.int64)

    def _gather(self, box: Box, extras: bool = True) -> dict[str, NDArray]:
        """Every stored point inside ``box`` in the base frame, with its provenance; colours and
        labels only with ``extras``."""
        keys = ("p", "n", "c", "l", "edge", "view", "pos", "local") if extras else \
            ("p", "n", "edge", "view", "pos", "local")
        if not self._stored:
            empty = {"p": np.zeros((0, 3)), "n": np.zeros((0, 3)), "c": np.zeros((0, 3)),
                     "l": np.zeros(0, np.int64), "edge": np.zeros(0, bool), "view": np.zeros(0, np.int32),
                     "pos": np.zeros(0, np.int32), "local": np.zeros(0, np.int64)}
            return {k: empty[k] for k in keys}
        # the kept rows of every view are written straight into arrays of the final size: a list of
        # per-view parts concatenated at the end copied the ~10⁶ gathered points (p, n) once more
        sel = []
        for s in self._stored:
            pb = apply(s.view.T_base_scanner, s.view.points)
            sel.append((s, pb, np.flatnonzero(box.contains(pb))))
        total = sum(len(idx) for _, _, idx in sel)
        out = {"p": np.empty((total, 3)), "n": np.empty((total, 3)), "edge": np.empty(total, dtype=bool),
               "view": np.empty(total, dtype=np.int32), "pos": np.empty(total, dtype=np.int32),
               "local": np.empty(total, dtype=np.int64)}
        c_parts, l_parts = [], []
        a = 0
        for s, pb, idx in sel:
            v, T = s.view, s.view.T_base_scanner
            b = a + len(idx)
            np.take(pb, idx, axis=0, out=out["p"][a:b])
            out["n"][a:b] = rotate(T, v.normals[idx])
            if extras:
                c_parts.append(self._view_colors(v, idx))
                l_parts.append(self._view_labels(v, idx))
            np.logical_and(s.edge[idx], ~s.resolved[idx], out=out["edge"][a:b])
            out["view"][a:b] = v.index
            out["pos"][a:b] = s.pos
            out["local"][a:b] = idx
            a = b
        if extras:
            out["c"], out["l"] = np.concatenate(c_parts), np.concatenate(l_parts)
        return {k: out[k] for k in keys}

    def _fuse(self) -> dict[str, NDArray]:
        if self._fused is not None:
            return self._fused
        t0 = time.perf_counter()
        # colours and labels (means / majorities over each voxel) wait until someone reads them
        # (``_fuse_extras``): classes and the planner need neither, and they are a fifth of the fusion
        g = self._gather(self.context, extras=False)
        vox = self.config.classify.point_voxel_m
        n = len(g["p"])
        if n == 0:
            self._fused = {"p": g["p"], "n": g["n"], "c": np.zeros((0, 3)), "l": np.zeros(0, np.int32),
                           "edge": g["edge"], "view": g["view"], "pixel": np.zeros((0, 2), np.int32),
                           "in_voi": np.zeros(0, bool)}
            return self._fused
        # the same subtraction, division and floor as np.floor((p - lo) / vox), in one buffer
        ijk = g["p"] - self.context.lo
        ijk /= vox
        ijk = np.floor(ijk, out=ijk).astype(np.int64)
        dims = ijk.max(axis=0) + 1
        key = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
        # The representative of a voxel: a live edge point if there is one (edges must survive
        # thinning), else the earliest view's point; ties by pixel order — deterministic.
        order = _voxel_order(key, g["edge"], g["pos"], g["local"])
        ks = key[order]
        first = np.ones(n, dtype=bool)
        first[1:] = ks[1:] != ks[:-1]
        rep = order[first]
        group = np.cumsum(first) - 1  # voxel id of every sorted point
        m = len(rep)
        gid = np.empty(n, dtype=np.int64)
        gid[order] = group  # voxel id of every gathered point (group scattered back, not gathered by an inverse)
        # bincount copies strided weights to a contiguous buffer: one transposed copy serves all three
        n_cols = np.ascontiguousarray(g["n"].T)
        nsum = np.column_stack([np.bincount(gid, n_cols[k], m) for k in range(3)])
        nlen = np.linalg.norm(nsum, axis=1)
        normals = np.where(nlen[:, None] > 1e-6, nsum / np.maximum(nlen, 1e-12)[:, None], g["n"][rep])
        pix = np.zeros((m, 2), dtype=np.int32)
        pos_rep, local_rep = g["pos"][rep], g["local"][rep]
        for s in self._stored:
            sel = pos_rep == s.pos
            pix[sel] = s.view.pixels[local_rep[sel]]
        p_rep = g["p"][rep]
        self._fused = {"p": p_rep, "n": normals, "edge": g["edge"][rep],
                       "view": g["view"][rep], "pixel": pix, "in_voi": self.voi.contains(p_rep),
                       "_gid": gid, "_pos": g["pos"], "_local": g["local"]}
        self.timings_s["fuse"] = time.perf_counter() - t0
        return self._fused

    def _fuse_extras(self) -> dict[str, NDArray]:
        """``_fuse`` with the per-voxel mean colour ("c") and majority label ("l") filled in, from
        the same gathered points in the same order as the rest of the fusion."""
        f = self._fuse()
        if "c" in f:
            return f
        gid, pos, local = f["_gid"], f["_pos"], f["_local"]
        m = len(f["p"])
        c_parts, l_parts = [], []
        for s in self._stored:
            idx = local[pos == s.pos]  # this view's gathered points, in gathering order
            c_parts.append(self._view_colors(s.view, idx))
            l_parts.append(self._view_labels(s.view, idx))
        c, lab = np.concatenate(c_parts), np.concatenate(l_parts)
        f["c"] = np.column_stack([np.bincount(gid, c[:, k], m) for k in range(3)]) / \
            np.bincount(gid, minlength=m)[:, None]
        f["l"] = self._majority(gid, lab, m)
        return f

    @staticmethod
    def _majority(gid: NDArray[np.int64], labels: NDArray[np.int64], m: int) -> NDArray[np.int32]:
        """Most frequent known label per group (UNKNOWN_LABEL where none is known; ties → lower label)."""
        out = np.full(m, UNKNOWN_LABEL, dtype=np.int32)
        known = labels >= 0
        if not known.any():
            return out
        L = int(labels[known].max()) + 1
        counts = np.bincount(gid[known] * L + labels[known], minlength=m * L).reshape(m, L)
        has = counts.sum(axis=1) > 0
        out[has] = np.argmax(counts[has], axis=1)
        return out

    # ------------------------------------------------------------------ classes
    def classify(self, force: bool = False) -> NDArray[np.int8]:
        """The point classes of the model points (``PointClass`` values, one per point).

        Computed once per model revision: the daemon reads the classes right after a view is added
        (progress figure) and the planner asks again when it plans — the second call is free.
        ``force`` recomputes anyway (benchmarks)."""
        if self._classes is not None and not force:
            return self._classes
        t0 = time.perf_counter()
        f = self._fuse()
        classes, counts = classify_points(f["p"], f["edge"], self.config.classify, f["in_voi"])
        self._classes = classes[f["in_voi"]]
        self._density = counts[f["in_voi"]]
        self.timings_s["classify"] = time.perf_counter() - t0
        return self._classes

    def _get(self, k: str) -> NDArray:
        f = self._fuse_extras() if k in ("c", "l") else self._fuse()
        return f[k][f["in_voi"]]

    @property
    def points(self) -> NDArray[np.float64]:
        """N×3 model points in the VOI (base frame), one measured point per point_voxel_m voxel."""
        return self._get("p")

    @property
    def normals(self) -> NDArray[np.float64]:
        return self._get("n")

    @property
    def colors(self) -> NDArray[np.float64]:
        return self._get("c")

    @property
    def labels(self) -> NDArray[np.int32]:
        return self._get("l")

    @property
    def view_index(self) -> NDArray[np.int32]:
        """``ViewData.index`` of the view each model point was measured in."""
        return self._get("view")

    @property
    def pixels(self) -> NDArray[np.int32]:
        """(row, col) of each model point in its view's scan grid."""
        return self._get("pixel")

    @property
    def classes(self) -> NDArray[np.int8]:
        if self._classes is None:
            self.classify()
        return self._classes

    @property
    def density(self) -> NDArray[np.int64]:
        """Model points within ``classify.radius_m`` of each model point (itself included)."""
        if self._density is None:
            self.classify()
        return self._density

    def edge_points(self) -> EdgePoints:
        """Model points of class EDGE with the view and pixel that saw them."""
        m = self.classes == PointClass.EDGE
        f = self._fuse()
        idx = np.flatnonzero(f["in_voi"])[m]  # one selection instead of four whole-VOI copies
        return EdgePoints(f["p"][idx], f["n"][idx], f["view"][idx], f["pixel"][idx])

    # ------------------------------------------------------------------ output
    def fused_cloud(self, voxel_m: float = 0.001) -> FusedCloud:
        """All registered points inside the VOI, voxel-averaged (Open3D), labels by majority."""
        if not (voxel_m > 0):
            raise ValueError(f"fused_cloud: voxel_m must be positive, got {voxel_m}")
        g = self._gather(self.voi)
        if len(g["p"]) == 0:
            z = np.zeros((0, 3))
            return FusedCloud(z, z.copy(), z.copy(), np.zeros(0, np.int32), np.zeros(0, np.int32))
        labels = g["l"]
        L = int(max(labels.max(), -1)) + 2  # one-hot column 0 = unknown, column k+1 = label k
        onehot = np.zeros((len(labels), L), dtype=np.float32)
        onehot[np.arange(len(labels)), labels + 1] = 1.0
        n_views = len(self._stored)
        view_hot = np.zeros((len(labels), n_views), dtype=np.float32)
        view_hot[np.arange(len(labels)), g["pos"]] = 1.0
        pc = o3d.t.geometry.PointCloud(o3d.core.Tensor(g["p"]))
        pc.point.normals = o3d.core.Tensor(g["n"].astype(np.float32))
        pc.point.colors = o3d.core.Tensor(g["c"].astype(np.float32))
        pc.point.onehot = o3d.core.Tensor(onehot)
        pc.point.viewhot = o3d.core.Tensor(view_hot)
        d = pc.voxel_down_sample(voxel_m)
        pts = d.point.positions.numpy().astype(np.float64)
        # Open3D's output order comes from a hash map; sort so equal inputs give equal files
        order = np.lexsort(np.floor(pts / voxel_m).astype(np.int64).T[::-1])
        pts = pts[order]
        nrm = d.point.normals.numpy().astype(np.float64)[order]
        nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
        hot = d.point.onehot.numpy()[order]
        known = hot[:, 1:]
        if known.shape[1]:
            lab = np.where(known.max(axis=1) > 0, np.argmax(known, axis=1), UNKNOWN_LABEL).astype(np.int32)
        else:
            lab = np.full(len(pts), UNKNOWN_LABEL, dtype=np.int32)
        nv = (d.point.viewhot.numpy()[order] > 0).sum(axis=1).astype(np.int32)
        col = np.clip(d.point.colors.numpy().astype(np.float64)[order], 0.0, 1.0)
        return FusedCloud(pts, nrm, col, lab, nv)
