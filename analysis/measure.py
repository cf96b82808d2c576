"""Wound measurement from the fused cloud (seed 000 §5, seed 001 §6, adapted).

Pipeline, all in millimetres in a *wound frame* (origin and normal fitted to the periwound skin,
``e1`` along the wound's major axis; ``h`` is the height along the skin normal):

1. **frame** — PCA plane of the periwound skin ring (skin points 2–12 mm from the wound points);
2. **lid** — the virtual skin over the wound, fitted to that ring: thin-plate spline
   (``scipy.interpolate.RBFInterpolator``, follows a leg's curvature; default), a quadric
   (least squares) or the seed's Delaunay cover through the rim (baselines);
3. **boundary** — the tight wound label as a field over the plane (linear on the Delaunay
   triangulation of the points), its 0.5 iso-line (``contourpy``, sub-pixel), low-passed along its
   length (harmonics shorter than ``boundary_cutoff_mm`` removed: the voxel staircase, not the
   shape) and lifted onto the lid; with ``boundary="geometry"`` that rim is then moved along its
   normals to the lip where the surface leaves the lid (an active contour, ``_refine_rim``; the
   colour label stays where the surface is flat) and the lid is refitted to the ring outside it
   (docs/decisions/0007);
4. **surfaces** — the lid mesh and the wound bed mesh (Delaunay over the plane of every point
   inside the boundary plus the rim; holes are bridged linearly, and reported as unmeasured);
5. **values** — perimeter (3-D rim length), lid area, bed surface area, projected area, volume
   between lid and bed twice (signed tetrahedra of the closed lid + bed surface, and grid
   integration of lid − bed), max/mean depth, length/width (Feret, in the plane), tissue shares by
   bed area, share of the bed actually measured;
6. **uncertainty** — re-measured with the boundary moved out and in by its estimated error,
   the lid's fit residual over the projected area, the two volume methods' disagreement;
7. **flags** — bed coverage below threshold, lid fit residual too high, undermining suspected
   (wound normals facing away from the skin normal), boundary open / several wound regions.

The bed is treated as a height field over the wound plane: an undermined pocket is not measured
(it is flagged).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any, Callable

import numpy as np
from numpy.typing import NDArray

from woundscan.analysis.bundle_io import UNSEEN, BundleData
from woundscan.analysis.errors import AnalysisError

LID_METHODS = ("tps", "quadric", "delaunay")
BOUNDARY_METHODS = ("geometry", "colour")
TISSUE_NAMES = {0: "skin", 1: "granulation", 2: "fibrin", 3: "necrosis"}


@dataclass(frozen=True)
class MeasureParams:
    lid: str = "tps"
    ring_inner_mm: float = 2.0  # skin closer than this to a wound point is left out of the lid fit (rim rounding)
    ring_width_mm: float = 10.0
    ring_max_points: int = 1200  # the spline's dense solve is O(n^3): thin the ring to this
    # a "skin" point of the ring this far below a quadric through the ring is wound the colour labels
    # missed (a steep wall seen obliquely): it leaves the lid fit, which it would pull into the wound
    ring_reject_below_mm: float = 1.0
    max_ring_sunken_share: float = 0.05  # more than this share left out raises wound_labelled_as_skin
    tps_smoothing: float = 1.0  # RBFInterpolator smoothing (mm^2 scale): scanner noise is not skin shape
    raster_mm: float = 0.25  # label-field raster for the iso-line
    label_blur_mm: float = 0.5
    boundary_cutoff_mm: float = 5.0  # boundary wiggles shorter than this are staircase, not wound
    boundary_spacing_mm: float = 0.5
    boundary_error_mm: float | None = None  # default: voxel / sqrt(12) (colour) or from the refinement (geometry)
    # the rim: "colour" = the tight label's iso-line (the baseline, see docs/decisions/0007);
    # "geometry" = that rim moved along its normals to the lip where the surface leaves the virtual skin,
    # the colour label kept where the surface is flat
    boundary: str = "geometry"
    refine_band_mm: float = 4.0  # search band along the normals, each pass
    refine_max_move_mm: float = 6.0  # no node ends farther than this from the colour rim
    refine_passes: int = 4  # each from the last pass's rim, with fresh normals
    refine_step_mm: float = 0.1  # profile sampling along the normal
    refine_noise_k: float = 3.0  # depth threshold = max(refine_depth_min_mm, k x the ring's RMS residual)
    refine_depth_min_mm: float = 0.4
    refine_wall_fit_mm: float = 1.0  # wall samples this far deeper than the threshold are fitted ...
    refine_wall_run_mm: float = 1.5  # ... over at most this run, and extended to the skin level (the lip)
    refine_flat_mm: float = 1.5  # the surface 1-3 mm inside the lip is less than this deep: no evidence
    refine_full_mm: float = 3.0  # ... this deep: full weight to the geometry
    refine_deep_weight: float = 0.3  # wound over the whole band: push outward with this weight
    refine_sigma_mm: float = 0.3  # scale of the lip's misplacement (data term ...
    refine_robust: float = 2.0  # ... robust, soft-L1, beyond this many times it)
    refine_smooth_mm: float = 1.0  # stiffness length of the contour (2 mm cut the dehisced wound's tips)
    colour_error_mm: float = 1.0  # the colour label's placement error where the geometry cannot check it
    refine_ring: bool = True  # refit the lid to the skin ring outside the refined rim
    refine_wall_fit: bool = True  # the lip from the wall's points (else from the top-facing profile alone)
    refine_ribbon_mm: float = 1.0  # wall points this close to the normal line (half width) ...
    refine_wall_depth_mm: float = 2.0  # ... and this deep below the threshold are fitted
    refine_up_cos: float = 0.5  # points facing up more than this (cosine with the skin normal) form the top surface
    refine_occlude_radius_mm: float = 0.6  # ... unless another point this close in the plane ...
    refine_occlude_drop_mm: float = 1.5  # ... lies this much higher (a pocket's floor under the skin)
    # max depth from a local weighted quadric of the bed (Gaussian sigma, window radius) at the vertices
    # this close to the deepest one; 0 = the deepest vertex itself (docs/decisions/0008)
    depth_fit_mm: float = 0.75
    depth_window_mm: float = 2.0
    depth_candidates_mm: float = 2.0
    lid_mesh_mm: float = 1.0
    grid_mm: float = 0.25  # volume grid integration / coverage samples
    coverage_radius_mm: float = 1.5  # a bed sample is measured if a point lies this close (in the plane)
    min_bed_coverage: float = 0.90
    max_lid_residual_mm: float = 0.5
    overhang_cos: float = -0.1  # a wound normal this far below the skin plane faces an undercut
    max_overhang_share: float = 0.02
    hidden_radius_mm: float = 0.75  # a wound point with skin this close in the plane ...
    hidden_drop_mm: float = 1.5  # ... and this much higher lies under the skin: an undermined pocket
    hidden_clear_mm: float = 2.0  # ... if it is this far from the wound seen from above (not a steep wall)
    max_hidden_share: float = 0.01
    volume_methods_tolerance: float = 0.02
    min_ring_sectors: float = 0.9  # share of 10° sectors around the wound that hold periwound skin

    def __post_init__(self) -> None:
        if self.lid not in LID_METHODS:
            raise AnalysisError(f"lid method {self.lid!r}: one of {', '.join(LID_METHODS)}")
        if self.boundary not in BOUNDARY_METHODS:
            raise AnalysisError(f"boundary method {self.boundary!r}: one of {', '.join(BOUNDARY_METHODS)}")


@dataclass
class Frame:
    origin: NDArray[np.float64]  # mm, base frame
    e1: NDArray[np.float64]
    e2: NDArray[np.float64]
    n: NDArray[np.float64]

    def to_local(self, p: NDArray) -> NDArray:
        d = p - self.origin
        return np.column_stack([d @ self.e1, d @ self.e2, d @ self.n])

    def to_base(self, q: NDArray) -> NDArray:
        q = np.asarray(q, dtype=np.float64)
        return self.origin + q[:, :1] * self.e1 + q[:, 1:2] * self.e2 + q[:, 2:3] * self.n


@dataclass
class Mesh:
    vertices: NDArray[np.float64]  # local (u, v, h), mm
    triangles: NDArray[np.int64]

    def areas(self) -> NDArray:
        v = self.vertices[self.triangles]
        return 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)


@dataclass
class Result:
    values: dict[str, float | None]
    uncertainty: dict[str, float | None]
    tissue_area_fraction: dict[str, float]
    flags: dict[str, bool]
    notes: list[str]
    params: dict[str, Any]
    frame: Frame
    rim: NDArray[np.float64]  # local, closed polyline (no repeated point)
    lid: Mesh
    bed: Mesh
    bed_depth: NDArray[np.float64]  # per bed vertex, mm
    bed_tissue: NDArray[np.int32]  # per bed triangle, -1 unknown
    deepest_local: NDArray[np.float64]
    depth_grid: dict[str, NDArray] = field(default_factory=dict)  # u, v axes and depth raster (NaN outside)
    diagnostics: dict[str, Any] = field(default_factory=dict)


# ---------------------------------------------------------------------------------------------
# geometry helpers (thin wrappers over scipy / matplotlib / contourpy)


def _closed_length(poly: NDArray) -> float:
    return float(np.linalg.norm(np.diff(np.vstack([poly, poly[:1]]), axis=0), axis=1).sum())


def _shoelace(uv: NDArray) -> float:
    u, v = uv[:, 0], uv[:, 1]
    return 0.5 * float(np.dot(u, np.roll(v, -1)) - np.dot(v, np.roll(u, -1)))


def _resample_closed(poly: NDArray, spacing: float) -> NDArray:
    closed = np.vstack([poly, poly[:1]])
    seg = np.linalg.norm(np.diff(closed, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    m = max(16, int(np.ceil(s[-1] / spacing)))
    t = np.linspace(0.0, s[-1], m, endpoint=False)
    return np.column_stack([np.interp(t, s, closed[:, k]) for k in range(closed.shape[1])])


def _lowpass_closed(uv: NDArray, cutoff_mm: float) -> NDArray:
    """Keep the harmonics of the closed curve whose wavelength is at least ``cutoff_mm``."""
    z = uv[:, 0] + 1j * uv[:, 1]
    length = _closed_length(uv)
    Z = np.fft.fft(z)
    k = np.fft.fftfreq(len(z), d=1.0 / len(z))  # harmonic number
    keep = np.abs(k) <= max(2.0, length / cutoff_mm)
    z = np.fft.ifft(np.where(keep, Z, 0.0))
    return np.column_stack([z.real, z.imag])


def _outward_normals(uv: NDArray) -> NDArray:
    """Unit outward normals of a counter-clockwise closed polygon."""
    t = np.roll(uv, -1, axis=0) - np.roll(uv, 1, axis=0)
    nrm = np.column_stack([t[:, 1], -t[:, 0]])
    return nrm / np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)


def _inside(poly_uv: NDArray, q: NDArray) -> NDArray[np.bool_]:
    from matplotlib.path import Path as MplPath

    return MplPath(poly_uv, closed=True).contains_points(q)


def _triangulate_region(poly_uv: NDArray, inner_uv: NDArray, poly_h: NDArray, inner_h: NDArray,
                        clearance: float) -> Mesh:
    """Delaunay over the rim plus the inner points farther than ``clearance`` from it, triangles
    outside the rim dropped; heights carried along."""
    from scipy.spatial import Delaunay, cKDTree

    if len(inner_uv):
        d, _ = cKDTree(_resample_closed(poly_uv, clearance / 2)).query(inner_uv)
        ok = d > clearance
        inner_uv, inner_h = inner_uv[ok], inner_h[ok]
    uv = np.vstack([poly_uv, inner_uv])
    h = np.concatenate([poly_h, inner_h])
    tri = Delaunay(uv).simplices.astype(np.int64)
    cen = uv[tri].mean(axis=1)
    tri = tri[_inside(poly_uv, cen)]
    # counter-clockwise seen from +h: the lid's outward side
    a, b, c = uv[tri[:, 0]], uv[tri[:, 1]], uv[tri[:, 2]]
    cw = ((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])) < 0
    tri[cw] = tri[cw][:, [0, 2, 1]]
    return Mesh(np.column_stack([uv, h]), tri)


def _signed_volume(m: Mesh) -> float:
    v = m.vertices[m.triangles]
    return float(np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])).sum() / 6.0)


# ---------------------------------------------------------------------------------------------
# stages


def _fit_frame(p: NDArray, label: NDArray, normals: NDArray | None, prm: MeasureParams) -> tuple[Frame, NDArray]:
    from scipy.spatial import cKDTree

    wound = p[label >= 1]
    skin_idx = np.flatnonzero(label == 0)
    d, _ = cKDTree(wound).query(p[skin_idx], distance_upper_bound=prm.ring_inner_mm + prm.ring_width_mm + 1)
    ring = skin_idx[(d >= prm.ring_inner_mm) & (d <= prm.ring_inner_mm + prm.ring_width_mm)]
    if len(ring) < 30:
        raise AnalysisError(f"cloud.ply: only {len(ring)} skin points within {prm.ring_inner_mm:g}-"
                            f"{prm.ring_inner_mm + prm.ring_width_mm:g} mm of the wound: no periwound skin ring "
                            "to fit the virtual skin to (is the cloud cropped to the wound?)")
    rp = p[ring]
    c = rp.mean(axis=0)
    _, _, vt = np.linalg.svd(rp - c, full_matrices=False)
    n = vt[2]
    if normals is not None:
        s = float(np.sum(normals[ring] @ n))
    else:  # no normals: the wound lies below the skin
        s = -float(np.mean((wound - c) @ n))
    if s < 0:
        n = -n
    wq = wound - c
    wq = wq - np.outer(wq @ n, n)
    _, _, wt = np.linalg.svd(wq - wq.mean(axis=0), full_matrices=False)
    e1 = wt[0] - (wt[0] @ n) * n
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    return Frame(c, e1, e2, n), ring


def _under_skin(q: NDArray, label: NDArray, prm: MeasureParams) -> NDArray[np.bool_]:
    from scipy.spatial import cKDTree

    hidden = np.zeros(len(q), bool)
    skin = np.flatnonzero(label == 0)
    wound = np.flatnonzero(label >= 1)
    if len(skin) == 0 or len(wound) == 0:
        return hidden
    d, nn = cKDTree(q[skin, :2]).query(q[wound, :2], k=8, distance_upper_bound=prm.hidden_radius_mm)
    ok = np.isfinite(d)
    h_above = np.where(ok, q[skin[np.minimum(nn, len(skin) - 1)], 2], -np.inf).max(axis=1)
    below = np.zeros(len(q), bool)
    below[wound] = h_above - q[wound, 2] > prm.hidden_drop_mm
    if not below.any():
        return hidden
    # a steep wall's points lie under the rim's skin too, but right beside where the wound is seen
    # from above: only points farther than ``hidden_clear_mm`` from the top-seen wound are a pocket
    from scipy.ndimage import distance_transform_edt

    cell = 1.0
    ij = np.floor((q[:, :2] - q[:, :2].min(axis=0)) / cell).astype(np.int64)
    shape = tuple(ij.max(axis=0) + 1)
    flat = ij[:, 0] * shape[1] + ij[:, 1]
    order = np.lexsort((q[:, 2], flat))
    last = np.r_[flat[order][1:] != flat[order][:-1], True]
    top = order[last]  # the highest point of each occupied cell
    top_wound = np.zeros(shape[0] * shape[1], bool)
    top_wound[flat[top]] = label[top] >= 1
    dist = distance_transform_edt(~top_wound.reshape(shape)).ravel() * cell
    return below & (dist[flat] >= prm.hidden_clear_mm)


def _reject_sunken_ring(q: NDArray, ring: NDArray, prm: MeasureParams) -> tuple[NDArray, int]:
    """Drop ring points well below a quadric through the ring (refitted without them, a few rounds)."""
    if prm.ring_reject_below_mm <= 0:
        return ring, 0
    n0 = len(ring)
    for _ in range(4):
        quad = _fit_lid(q[ring], MeasureParams(lid="quadric"))
        res = q[ring, 2] - quad(q[ring, :2])
        keep = res > -prm.ring_reject_below_mm
        if keep.all() or keep.sum() < max(30, 0.5 * n0):
            break
        ring = ring[keep]
    return ring, n0 - len(ring)


def _fit_lid(ring_q: NDArray, prm: MeasureParams) -> Callable[[NDArray], NDArray]:
    from scipy.interpolate import RBFInterpolator

    q = ring_q
    if len(q) > prm.ring_max_points:
        q = q[np.random.default_rng(0).choice(len(q), prm.ring_max_points, replace=False)]
    if prm.lid == "quadric":
        def basis(uv: NDArray) -> NDArray:
            u, v = uv[:, 0], uv[:, 1]
            return np.column_stack([np.ones_like(u), u, v, u * u, u * v, v * v])

        coef, *_ = np.linalg.lstsq(basis(q[:, :2]), q[:, 2], rcond=None)
        return lambda uv: basis(np.asarray(uv)) @ coef
    # the thin-plate spline (the Delaunay lid uses it only for the ring residual; its cover goes through the rim)
    rbf = RBFInterpolator(q[:, :2], q[:, 2], kernel="thin_plate_spline", smoothing=prm.tps_smoothing, degree=1)
    return lambda uv: rbf(np.asarray(uv, dtype=np.float64))


def _boundary(q: NDArray, label: NDArray, prm: MeasureParams) -> tuple[NDArray, dict[str, Any]]:
    import contourpy
    from scipy.interpolate import LinearNDInterpolator
    from scipy.ndimage import gaussian_filter
    from scipy.spatial import Delaunay

    seen = label != UNSEEN
    uv = q[seen, :2]
    ind = (label[seen] >= 1).astype(np.float64)
    w_uv = uv[ind > 0]
    lo, hi = w_uv.min(axis=0) - 5.0, w_uv.max(axis=0) + 5.0
    r = prm.raster_mm
    gu = np.arange(lo[0], hi[0] + r, r)
    gv = np.arange(lo[1], hi[1] + r, r)
    GU, GV = np.meshgrid(gu, gv)
    field_ = LinearNDInterpolator(Delaunay(uv), ind, fill_value=0.0)(GU, GV)
    if prm.label_blur_mm > 0:
        field_ = gaussian_filter(field_, prm.label_blur_mm / r, mode="constant")
    lines = contourpy.contour_generator(gu, gv, field_, line_type=contourpy.LineType.Separate).lines(0.5)
    loops = []
    for ln in lines:
        ln = np.asarray(ln, dtype=np.float64)
        closed = len(ln) > 3 and np.linalg.norm(ln[0] - ln[-1]) < 1e-9
        pts = ln[:-1] if closed else ln
        if len(pts) >= 8:
            loops.append((abs(_shoelace(pts)), closed, pts))
    if not loops:
        raise AnalysisError("cloud.ply: the wound label has no boundary line (too few wound points?)")
    loops.sort(key=lambda t: -t[0])
    area0, closed, rim = loops[0]
    regions = sum(1 for a, _, _ in loops if a >= 5.0 and a > 0.02 * area0)
    if _shoelace(rim) < 0:
        rim = rim[::-1]
    rim = _resample_closed(rim, r)
    rim = _lowpass_closed(rim, prm.boundary_cutoff_mm)
    rim = _resample_closed(rim, prm.boundary_spacing_mm)
    return rim, {"closed": bool(closed), "regions": int(regions), "raw_area_mm2": float(area0)}


# ---------------------------------------------------------------------------------------------
# boundary refinement on the geometry (seed 000 §4.2.5's active contour, on depth below the lid)


def _seen_from_above(q: NDArray, nh: NDArray | None, prm: MeasureParams) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """(top, visible): ``visible`` — not lying under an upward-facing point close by in the plane (a
    pocket's floor or an undercut wall seen through the opening); ``top`` — visible and facing up
    (skin and floor, not a wall: a voxel on a vertical wall projects onto the lip line, many deep
    points where the skin has one, and would make the depth profile jump outside the lip)."""
    from scipy.spatial import cKDTree

    up = np.ones(len(q), bool) if nh is None else nh > prm.refine_up_cos
    visible = np.ones(len(q), bool)
    pairs = cKDTree(q[:, :2]).query_pairs(prm.refine_occlude_radius_mm, output_type="ndarray")
    if len(pairs):
        a, b = pairs[:, 0], pairs[:, 1]
        dh = q[a, 2] - q[b, 2]
        low = np.concatenate([a[(dh < -prm.refine_occlude_drop_mm) & up[b]], b[(dh > prm.refine_occlude_drop_mm) & up[a]]])
        visible[np.unique(low)] = False
    return up & visible, visible


def _signed_distance(pts: NDArray, poly: NDArray) -> NDArray:
    """Distance in the plane from ``pts`` to the closed polyline ``poly``, positive outside it."""
    from scipy.spatial import cKDTree

    dense = _resample_closed(poly, 0.05)
    d, _ = cKDTree(dense).query(pts)
    return np.where(_inside(poly, pts), -d, d)


def _edge_on_profiles(t: NDArray, dep: NDArray, tau: float, prm: MeasureParams
                      ) -> tuple[NDArray, NDArray, NDArray, NDArray]:
    """Per profile (depth below the lid along a rim normal, sampled at ``t``, outward positive):
    the lip — the outermost-scoring downward crossing of ``tau`` above the local skin level, moved
    out along the wall's tangent to where it meets the skin level —, its weight (how deep the
    surface is 1-3 mm inside it: no wall, no evidence), a code (0 edge, 1 deep over the whole
    band, 2 flat over the whole band or no data) and the skin level outside the lip."""
    dt = float(t[1] - t[0])
    n, m = dep.shape
    edge = np.full(n, np.nan)
    level = np.zeros(n)
    weight = np.zeros(n)
    kind = np.full(n, 2, np.int8)
    k_out0, k_out1 = int(round(0.5 / dt)), int(round(2.5 / dt))
    k_in0, k_in1 = int(round(1.0 / dt)), int(round(3.0 / dt))
    k_fit = int(round(prm.refine_wall_run_mm / dt))
    span = max(prm.refine_full_mm - prm.refine_flat_mm, 1e-6)
    for i in range(n):
        d = dep[i]
        ok = np.isfinite(d)
        if ok.sum() < 0.5 * m:
            continue
        above = ok & (d > tau)
        cross = np.flatnonzero(above[:-1] & ok[1:] & (d[1:] <= tau))
        if len(cross) == 0:
            if above[ok].all():
                kind[i] = 1
            continue
        best, best_score, best_base = -1, -np.inf, 0.0
        for jj in cross:
            j = int(jj)
            outer = d[j + 1 + k_out0: j + 1 + k_out1]
            outer = outer[np.isfinite(outer)]
            base = float(np.median(outer)) if len(outer) else 0.0
            inner = d[max(0, j - k_in1): max(0, j - k_in0) + 1]
            inner = inner[np.isfinite(inner)]
            if not len(inner):
                continue
            score = float(inner.max()) - base - 0.05 * abs(float(t[j]))
            if score > best_score:
                best, best_score, best_base = j, score, base
        if best < 0:
            continue
        j, base = best, best_base
        tc = t[j] + (d[j] - tau) / max(d[j] - d[j + 1], 1e-9) * dt
        # the wall just inside the crossing, extended to the skin level (unbiased for a straight
        # wall rounded by the voxel fusion, where the crossing itself lies inside the lip)
        seg = np.arange(max(0, j - k_fit), j + 1)
        seg = seg[np.isfinite(d[seg]) & (d[seg] - base <= tau + prm.refine_wall_fit_mm)]
        te = tc
        if len(seg) >= 2:
            slope, icpt = np.polyfit(t[seg], d[seg], 1)
            if slope < -1e-3:
                te = float(np.clip((base - icpt) / slope, tc, tc + prm.refine_wall_run_mm))
        edge[i] = te
        level[i] = base
        kind[i] = 0
        weight[i] = float(np.clip((best_score + 0.05 * abs(float(t[j])) - prm.refine_flat_mm) / span, 0.0, 1.0))
    return edge, weight, kind, level


def _lip_on_wall(rim: NDArray, nrm: NDArray, edge: NDArray, level: NDArray, tau: float, pts: NDArray,
                 depth: NDArray, prm: MeasureParams) -> NDArray:
    """The lip where the wall meets the skin: the visible points of the wall beside each node (a
    ribbon ``refine_ribbon_mm`` wide along the normal), their offset along the normal fitted as a
    straight line of their depth between ``tau`` and ``tau + refine_wall_depth_mm`` and taken at the
    skin level. A vertical wall's points stand on the lip line; the top-facing profile alone puts the
    lip at the last skin point, up to a voxel outside it; wall points farther out than that (an
    undercut's, under the skin) are left out. Nodes with too few wall points keep ``edge``."""
    from scipy.spatial import cKDTree

    out = edge.copy()
    todo = np.flatnonzero(np.isfinite(edge))
    if not len(todo):
        return out
    tree = cKDTree(pts)
    centre = rim[todo] + edge[todo, None] * nrm[todo]
    R = prm.refine_wall_run_mm + prm.refine_ribbon_mm + 1.0
    for i, idx in zip(todo, tree.query_ball_point(centre, R)):
        if len(idx) < 4:
            continue
        idx = np.asarray(idx)
        rel = pts[idx] - rim[i]
        tn = rel @ nrm[i]
        lat = rel @ np.array([-nrm[i, 1], nrm[i, 0]])
        d = depth[idx] - level[i]
        sel = ((np.abs(lat) < prm.refine_ribbon_mm) & (d >= tau) & (d <= tau + prm.refine_wall_depth_mm)
               & (tn >= edge[i] - prm.refine_wall_run_mm - 1.0) & (tn <= edge[i] + 0.25))
        if sel.sum() < 4 or np.ptp(d[sel]) < 0.3 * prm.refine_wall_depth_mm:
            continue
        c, a = np.polyfit(d[sel], tn[sel], 1)
        out[i] = float(np.clip(a + c * 0.0, edge[i] - 1.0, edge[i] + 1.0))
    return out


def _simple_loop(poly: NDArray, prm: MeasureParams) -> NDArray:
    """The outer edge of the region a moved rim encloses, as one simple closed curve: nodes moved
    along converging normals (a notch in the colour label pushed out) cross and leave small loops,
    which would count in the perimeter. Rasterised at ``raster_mm``, the region's 0.5 iso-line."""
    import contourpy

    r = prm.raster_mm
    lo, hi = poly.min(axis=0) - 2.0, poly.max(axis=0) + 2.0
    gu, gv = np.arange(lo[0], hi[0] + r, r), np.arange(lo[1], hi[1] + r, r)
    GU, GV = np.meshgrid(gu, gv)
    ind = _inside(poly, np.column_stack([GU.ravel(), GV.ravel()])).reshape(GU.shape).astype(np.float64)
    lines = contourpy.contour_generator(gu, gv, ind, line_type=contourpy.LineType.Separate).lines(0.5)
    best = None
    for ln in lines:
        pts = np.asarray(ln, dtype=np.float64)
        if len(pts) > 3 and np.linalg.norm(pts[0] - pts[-1]) < 1e-9:
            pts = pts[:-1]
        if len(pts) >= 8 and (best is None or abs(_shoelace(pts)) > abs(_shoelace(best))):
            best = pts
    if best is None:
        return poly
    if _shoelace(best) < 0:
        best = best[::-1]
    out = _resample_closed(best, r)
    out = _lowpass_closed(out, prm.boundary_cutoff_mm)
    return _resample_closed(out, prm.boundary_spacing_mm)


def _smooth_offsets(rim: NDArray, nrm: NDArray, target: NDArray, w: NDArray, prior: NDArray, lo: NDArray,
                    hi: NDArray, prm: MeasureParams) -> NDArray:
    """The snake's step: offsets ``s`` of the nodes along their normals (x = rim + s n) minimising
    w (s - edge)^2 / sg^2 + (1 - w) (s - prior)^2 / sc^2 + (l / h)^4 |second difference of x|^2 / sg^2
    — a stiff contour (seed 000's smoothing energy, on the contour's own shape, so the colour label's
    wiggles are not kept) pulled to the lip where the wall is deep enough to show it and left on the
    colour label where it is not. Linear residuals, a robust (soft-L1) loss on the lip term:
    SciPy's ``least_squares`` (trf, sparse, bounded)."""
    from scipy import sparse
    from scipy.optimize import least_squares

    n = len(target)
    h = _closed_length(rim) / n
    sg, sc = prm.refine_sigma_mm, prm.colour_error_mm
    has = np.isfinite(target)
    tgt = np.where(has, target, 0.0)
    wd = np.where(has, np.sqrt(w), 0.0) / sg
    wp = np.sqrt(np.clip(1.0 - np.where(has, w, 0.0), 0.02, 1.0)) / sc
    k = (prm.refine_smooth_mm / h) ** 2 / sg
    d2 = sparse.diags([1.0, -2.0, 1.0], [-1, 0, 1], shape=(n, n), format="lil")
    d2[0, n - 1] = 1.0
    d2[n - 1, 0] = 1.0
    d2 = d2.tocsr()
    eye = sparse.identity(n, format="csr")
    A = sparse.vstack([sparse.diags(wd) @ eye, sparse.diags(wp) @ eye,
                       k * (d2 @ sparse.diags(nrm[:, 0])), k * (d2 @ sparse.diags(nrm[:, 1]))]).tocsr()
    b = np.concatenate([wd * tgt, wp * prior, -k * (d2 @ rim[:, 0]), -k * (d2 @ rim[:, 1])])

    def fun(s: NDArray) -> NDArray:
        return np.asarray(A @ s - b)

    c2 = prm.refine_robust ** 2

    def loss(z: NDArray) -> NDArray:
        # soft-L1 on the data term only (a lip found on the wrong feature is an outlier); the prior
        # and the stiffness stay quadratic, or the robust loss would let the contour zigzag
        out = np.empty((3, len(z)))
        out[0], out[1], out[2] = z, 1.0, 0.0
        zd = z[:n] / c2
        root = np.sqrt(1.0 + zd)
        out[0, :n] = 2.0 * c2 * (root - 1.0)
        out[1, :n] = 1.0 / root
        out[2, :n] = -0.5 / (c2 * root ** 3)
        return out

    x0 = np.clip(np.where(has & (w > 0.5), tgt, prior), lo + 1e-6, hi - 1e-6)
    sol = least_squares(fun, x0, jac=lambda s: A, bounds=(lo, hi), method="trf", loss=loss, tr_solver="lsmr",
                        max_nfev=100)
    return np.asarray(sol.x)


def _refine_rim(rim0: NDArray, q: NDArray, nh: NDArray | None, lid: Callable[[NDArray], NDArray], noise_mm: float,
                prm: MeasureParams) -> tuple[NDArray, dict[str, Any], NDArray]:
    """Move the colour label's rim along its normals to the lip the geometry shows (a few snake
    passes, each within ``refine_band_mm``, all within ``refine_max_move_mm`` of the colour rim).
    Returns the rim, the figures for the report, and a per-node boundary error (mm)."""
    from scipy.interpolate import LinearNDInterpolator

    pad = prm.refine_max_move_mm + prm.refine_band_mm + 0.5  # inside the lid's table (``_cached``)
    lo_b, hi_b = rim0.min(axis=0) - pad, rim0.max(axis=0) + pad
    near = np.all((q[:, :2] >= lo_b) & (q[:, :2] <= hi_b), axis=1)
    qn = q[near]
    top, visible = _seen_from_above(qn, None if nh is None else nh[near], prm)
    surf = LinearNDInterpolator(qn[top, :2], qn[top, 2])
    # every point may be on the wall (the occlusion test would drop a vertical wall under its lip)
    wall_pts = qn[:, :2]
    wall_depth = lid(wall_pts) - qn[:, 2]

    def lips(rim: NDArray, nrm: NDArray, dep: NDArray, thr: float) -> tuple[NDArray, NDArray, NDArray]:
        edge, w, kind, level = _edge_on_profiles(t, dep, thr, prm)
        if prm.refine_wall_fit:
            edge = _lip_on_wall(rim, nrm, edge, level, thr, wall_pts, wall_depth, prm)
        return edge, w, kind
    tau = max(prm.refine_depth_min_mm, prm.refine_noise_k * noise_mm)
    B = prm.refine_band_mm
    t = np.arange(-B, B + 0.5 * prm.refine_step_mm, prm.refine_step_mm)
    rim = rim0
    info: dict[str, Any] = {"threshold_mm": float(tau), "noise_mm": float(noise_mm)}
    for _ in range(max(1, prm.refine_passes)):
        nrm = _outward_normals(rim)
        X = (rim[:, None, :] + t[None, :, None] * nrm[:, None, :]).reshape(-1, 2)
        dep = (lid(X) - surf(X)).reshape(len(rim), len(t))
        edge, w, kind = lips(rim, nrm, dep, tau)
        deep = kind == 1  # wound over the whole band: the lip lies further out (a balloon force)
        edge = np.where(deep, B, edge)
        w = np.where(deep, prm.refine_deep_weight, w)
        sd = _signed_distance(rim, rim0)
        lo = np.maximum(-B, -prm.refine_max_move_mm - sd)
        hi = np.minimum(B, prm.refine_max_move_mm - sd)
        lo = np.minimum(lo, hi - 1e-3)
        s = _smooth_offsets(rim, nrm, edge, w, -sd, lo, hi, prm)
        rim = _simple_loop(rim + s[:, None] * nrm, prm)
    # the last pass's evidence, on the final rim: where the lip was found and how well the rim fits it
    nrm = _outward_normals(rim)
    X = (rim[:, None, :] + t[None, :, None] * nrm[:, None, :]).reshape(-1, 2)
    dep = (lid(X) - surf(X)).reshape(len(rim), len(t))
    edge, w, kind = lips(rim, nrm, dep, tau)
    edge2, _, _ = lips(rim, nrm, dep, 2.0 * tau)
    geo = (kind == 0) & (w > 0)
    move = _signed_distance(rim, rim0)
    colour_off = -move  # where the colour rim lies along the final normals
    if geo.sum() >= 8:
        ww = w[geo]
        resid = edge[geo]
        # localisation: the robust scatter of the lips about the smooth rim and their mean offset from
        # it; definition: half of how far the lip moves when the threshold doubles (a rounded lip)
        mad = float(np.median(np.abs(resid - np.median(resid)))) * 1.4826
        bias = float(np.average(resid, weights=ww))
        both = geo & np.isfinite(edge2)
        definition = 0.5 * float(abs(np.average(edge2[both] - edge[both], weights=w[both]))) if both.any() else 0.0
        sigma_geo = float(np.sqrt(mad ** 2 + bias ** 2 + definition ** 2))
        # the colour label's error, measured where the geometry shows the lip: its offset from the rim
        colour_err = float(np.sqrt(np.average((colour_off[geo] - 0.0) ** 2, weights=ww)))
    else:
        mad = bias = definition = 0.0
        sigma_geo = prm.refine_sigma_mm
        colour_err = prm.colour_error_mm
    wf = np.where(geo, w, 0.0)
    sigma_node = np.sqrt(wf * sigma_geo ** 2 + (1.0 - wf) * max(colour_err, prm.refine_sigma_mm) ** 2)
    # varied smoothly along the rim (over ~10 mm), or the moved rims would zigzag and lengthen
    from scipy.ndimage import uniform_filter1d

    sigma_node = uniform_filter1d(sigma_node, max(1, int(round(10.0 / prm.boundary_spacing_mm))), mode="wrap")
    info.update({
        "mean_move_mm": float(np.mean(np.abs(move))), "max_move_mm": float(np.max(np.abs(move))),
        "mean_signed_move_mm": float(np.mean(move)),
        "geometric_share": float(np.mean(wf)), "nodes_on_lip": float(np.mean(geo)),
        "nodes_deep_band": float(np.mean(kind == 1)), "nodes_flat": float(np.mean(kind == 2)),
        "lip_scatter_mm": mad, "lip_bias_mm": bias, "lip_definition_mm": definition,
        "lip_error_mm": sigma_geo, "colour_error_mm": colour_err,
        "boundary_error_mean_mm": float(np.mean(sigma_node)),
    })
    return rim, info, sigma_node


@dataclass
class _Surface:
    q: NDArray  # every local point (u, v, h)
    label: NDArray
    tissue: NDArray
    lid: Callable[[NDArray], NDArray]
    prm: MeasureParams
    surface_h: Callable[[NDArray], NDArray]  # linear interpolation of the measured surface


def _measure_rim(s: _Surface, rim_uv: NDArray, *, full: bool) -> dict[str, Any]:
    from scipy.interpolate import LinearNDInterpolator
    from scipy.spatial import ConvexHull, cKDTree
    from scipy.spatial.distance import pdist

    prm = s.prm
    if prm.lid == "delaunay":
        rim_h = s.surface_h(rim_uv)
        rim_h = np.where(np.isfinite(rim_h), rim_h, np.nanmedian(rim_h))
        cover = LinearNDInterpolator(rim_uv, rim_h)

        def _cover_lid(uv: NDArray) -> NDArray:
            out = cover(uv)
            return np.where(np.isfinite(out), out, np.nanmedian(rim_h))
        lid: Callable[[NDArray], NDArray] = _cover_lid
    else:
        lid = s.lid
        rim_h = lid(rim_uv)
    rim3 = np.column_stack([rim_uv, rim_h])
    out: dict[str, Any] = {"perimeter_mm": _closed_length(rim3), "projected_area_mm2": _shoelace(rim_uv)}
    # lid mesh: rim + a lattice inside
    lo, hi = rim_uv.min(axis=0), rim_uv.max(axis=0)
    g = prm.lid_mesh_mm
    LU, LV = np.meshgrid(np.arange(lo[0], hi[0] + g, g), np.arange(lo[1], hi[1] + g, g))
    lat = np.column_stack([LU.ravel(), LV.ravel()])
    lat = lat[_inside(rim_uv, lat)]
    lid_mesh = _triangulate_region(rim_uv, lat, rim_h, lid(lat) if len(lat) else np.zeros(0), 0.5 * g)
    out["area_mm2"] = float(lid_mesh.areas().sum())
    # bed mesh: rim + every measured point inside it
    inner = _inside(rim_uv, s.q[:, :2])
    bed = _triangulate_region(rim_uv, s.q[inner, :2], rim_h, s.q[inner, 2], 0.3)
    out["wound_surface_area_mm2"] = float(bed.areas().sum())
    # volume 1: the closed surface lid + reversed bed (shared rim), divergence theorem
    nr = len(rim_uv)
    verts = np.vstack([lid_mesh.vertices, bed.vertices[nr:]])
    bt = bed.triangles.copy()
    bt = np.where(bt < nr, bt, bt - nr + len(lid_mesh.vertices))
    closed = Mesh(verts - np.array([rim_uv[:, 0].mean(), rim_uv[:, 1].mean(), rim_h.mean()]),
                  np.vstack([lid_mesh.triangles, bt[:, [0, 2, 1]]]))
    out["volume_mm3"] = _signed_volume(closed)
    # volume 2: grid integration of lid − bed
    gg = prm.grid_mm
    GU, GV = np.meshgrid(np.arange(lo[0] + gg / 2, hi[0], gg), np.arange(lo[1] + gg / 2, hi[1], gg))
    cells = np.column_stack([GU.ravel(), GV.ravel()])
    in_cells = _inside(rim_uv, cells)
    c_in = cells[in_cells]
    bed_at = LinearNDInterpolator(bed.vertices[:, :2], bed.vertices[:, 2])(c_in)
    lid_at = lid(c_in)
    depth_c = lid_at - bed_at
    ok = np.isfinite(depth_c)
    out["volume_grid_mm3"] = float(np.nansum(depth_c[ok]) * gg * gg)
    # length and width: Feret diameter and the extent across it, in the wound plane
    hull = rim_uv[ConvexHull(rim_uv).vertices]
    dmat = pdist(hull)
    out["length_mm"] = float(dmat.max())
    if not full:
        i, j = np.triu_indices(len(hull), 1)
        k = int(np.argmax(dmat))
        d = hull[j[k]] - hull[i[k]]
        d /= np.linalg.norm(d)
        perp = np.array([-d[1], d[0]])
        out["width_mm"] = float(np.ptp(rim_uv @ perp))
        return out
    i, j = np.triu_indices(len(hull), 1)
    k = int(np.argmax(dmat))
    d = hull[j[k]] - hull[i[k]]
    d /= np.linalg.norm(d)
    perp = np.array([-d[1], d[0]])
    out["width_mm"] = float(np.ptp(rim_uv @ perp))
    out["length_axis_local"] = d
    # depth: the deepest point of the bed as a local quadric sees it (the deepest single point is
    # the noisiest one: +0.3 ... +1.0 mm on the bench's glossy wound beds, docs/decisions/0008)
    bed_depth = lid(bed.vertices[:, :2]) - bed.vertices[:, 2]
    bed_depth[:nr] = 0.0
    kmax, dmax, dsd = _deepest(bed.vertices[nr:, :2], bed_depth[nr:], prm)
    out["max_depth_mm"], out["max_depth_fit_sd_mm"] = dmax, dsd
    out["mean_depth_mm"] = out["volume_mm3"] / max(out["projected_area_mm2"], 1e-9)
    out["deepest_local"] = bed.vertices[nr + kmax].copy() if kmax >= 0 else bed.vertices[0].copy()
    out["deepest_local"][2] = float(lid(out["deepest_local"][None, :2])[0]) - dmax
    # measured share: bed samples with a point close by in the plane
    tree = cKDTree(s.q[:, :2])
    dist, nn = tree.query(c_in, distance_upper_bound=prm.coverage_radius_mm)
    near = np.isfinite(dist)
    out["bed_measured_fraction"] = float(near.mean()) if len(near) else 0.0
    seen_col = np.zeros(len(c_in), bool)
    seen_col[near] = s.label[nn[near]] != UNSEEN
    out["bed_colour_fraction"] = float(seen_col.mean()) if len(seen_col) else 0.0
    # tissue by bed area: the class of the nearest colour-seen point to each triangle's centre
    known = np.flatnonzero(s.tissue >= 0)
    tri_t = np.full(len(bed.triangles), -1, np.int32)
    if len(known):
        cen = bed.vertices[bed.triangles].mean(axis=1)
        dd, ii = cKDTree(s.q[known, :2]).query(cen[:, :2], distance_upper_bound=prm.coverage_radius_mm)
        hit = np.isfinite(dd)
        tri_t[hit] = s.tissue[known[ii[hit]]]
    areas = bed.areas()
    total = float(areas.sum()) or 1.0
    shares = {name: float(areas[tri_t == k].sum() / total) for k, name in TISSUE_NAMES.items()}
    shares["unknown"] = float(areas[tri_t < 0].sum() / total)
    out["tissue"] = shares
    out["lid_mesh"], out["bed_mesh"], out["bed_depth"], out["bed_tissue"] = lid_mesh, bed, bed_depth, tri_t
    raster = np.full(GU.shape, np.nan)
    flat = raster.ravel()
    idx = np.flatnonzero(in_cells)
    flat[idx[ok]] = depth_c[ok]
    out["depth_grid"] = {"u": GU[0], "v": GV[:, 0], "depth": flat.reshape(GU.shape)}
    return out


def _deepest(uv: NDArray, depth: NDArray, prm: MeasureParams) -> tuple[int, float, float]:
    """(vertex, depth, its noise sd) of the deepest bed point after a local weighted quadric fit.

    The fit's intercept at each candidate vertex replaces the vertex's own depth: the max of n noisy
    samples overshoots by ~σ·sqrt(2 ln n), the fit's intercept by a fraction of that, and a quadric
    keeps a bowl's curvature (a local mean would flatten the peak). The window is the smallest a quadric
    fits over on 1 mm voxels: wider, it smooths the real 1-2 mm relief of a floor away."""
    from scipy.spatial import cKDTree

    if len(depth) == 0:
        return -1, 0.0, 0.0
    raw = int(np.argmax(depth))
    if prm.depth_fit_mm <= 0:
        return raw, float(depth[raw]), 0.0
    cand = np.flatnonzero(depth > depth[raw] - prm.depth_candidates_mm)
    tree = cKDTree(uv)
    best, best_d, best_sd = raw, -np.inf, 0.0
    for i, nb in zip(cand, tree.query_ball_point(uv[cand], prm.depth_window_mm)):
        nb = np.asarray(nb)
        if len(nb) < 12:  # a quadric (6 terms) with some noise averaging
            continue
        x = uv[nb] - uv[i]
        sw = np.exp(-0.25 * (x ** 2).sum(axis=1) / prm.depth_fit_mm ** 2)  # sqrt of the Gaussian weight
        A = np.column_stack([np.ones(len(nb)), x[:, 0], x[:, 1], x[:, 0] ** 2, x[:, 0] * x[:, 1], x[:, 1] ** 2])
        coef, *_ = np.linalg.lstsq(A * sw[:, None], depth[nb] * sw, rcond=None)
        # never deeper than the window's deepest point (a wall in the window can tip the quadric)
        d = min(float(coef[0]), float(depth[nb].max()))
        if d > best_d:
            w = sw ** 2
            noise2 = float(np.sum(w * (depth[nb] - A @ coef) ** 2) / np.sum(w)) * len(nb) / (len(nb) - 6)
            g = np.linalg.pinv(A * sw[:, None])[0] * sw  # the intercept as weights on the samples
            best, best_d, best_sd = int(i), d, float(np.sqrt(noise2 * np.sum(g ** 2)))
    if not np.isfinite(best_d):  # too sparse a bed for the fit anywhere
        return raw, float(depth[raw]), 0.0
    return best, best_d, best_sd


def _fit_lid_stage(q: NDArray, ring: NDArray, prm: MeasureParams) -> tuple[Callable[[NDArray], NDArray], float, float]:
    """The lid fitted to the ring, its RMS residual there, and a quadric's (is the ring smooth skin?)."""
    lid_fit = _fit_lid(q[ring], prm) if prm.lid != "delaunay" else _fit_lid(q[ring], MeasureParams(lid="tps"))
    ring_res = q[ring, 2] - lid_fit(q[ring, :2])
    lid_rms = float(np.sqrt(np.mean(ring_res ** 2)))
    # the spline follows whatever the ring does; a quadric shows whether the ring is smooth skin
    quad = _fit_lid(q[ring], MeasureParams(lid="quadric"))
    ring_rms_quadric = float(np.sqrt(np.mean((q[ring, 2] - quad(q[ring, :2])) ** 2)))
    return lid_fit, lid_rms, ring_rms_quadric


def _cached(f: Callable[[NDArray], NDArray], rim_uv: NDArray, *, margin: float, step: float
            ) -> Callable[[NDArray], NDArray]:
    """``f`` tabulated on a raster over the rim's box (bilinear in between, ``f`` itself outside):
    a thin-plate spline over a thousand centres costs ~0.3 s per 10⁴ evaluations."""
    from scipy.interpolate import RegularGridInterpolator

    lo, hi = rim_uv.min(axis=0) - margin, rim_uv.max(axis=0) + margin
    gu, gv = np.arange(lo[0], hi[0] + step, step), np.arange(lo[1], hi[1] + step, step)
    GU, GV = np.meshgrid(gu, gv, indexing="ij")
    table = f(np.column_stack([GU.ravel(), GV.ravel()])).reshape(GU.shape)
    rgi = RegularGridInterpolator((gu, gv), table, method="linear", bounds_error=False, fill_value=np.nan)

    def g(uv: NDArray) -> NDArray:
        uv = np.asarray(uv, dtype=np.float64)
        out = rgi(uv)
        bad = ~np.isfinite(out)
        if bad.any():
            out[bad] = f(uv[bad])
        return out

    return g


MAIN_KEYS = ("perimeter_mm", "area_mm2", "wound_surface_area_mm2", "projected_area_mm2", "volume_mm3",
             "length_mm", "width_mm")


def measure(data: BundleData, prm: MeasureParams | None = None,
            progress: Callable[[str], None] | None = None) -> Result:
    """Measure the wound of one bundle. Raises ``AnalysisError`` when it cannot."""
    from scipy.interpolate import LinearNDInterpolator
    from scipy.spatial import cKDTree

    prm = prm or MeasureParams()
    say = progress or (lambda _s: None)
    p = data.points * 1e3
    label = data.wound_label
    # the region around the wound: the wound points and the skin ring around them
    wound = p[label >= 1]
    d, _ = cKDTree(wound).query(p, distance_upper_bound=prm.ring_inner_mm + prm.ring_width_mm + 8.0)
    region = np.isfinite(d)
    p, label = p[region], label[region]
    tissue = data.tissue[region]
    normals = data.normals[region] if data.normals is not None else None
    say("frame: periwound skin plane")
    frame, ring = _fit_frame(p, label, normals, prm)
    q = frame.to_local(p)
    # points under the skin (an undermined pocket seen through the opening) are not the surface
    # the boundary and the height-field bed are made of
    hidden = _under_skin(q, label, prm)
    label_all = label
    keep = ~hidden
    ring = ring[keep[ring]]
    remap = np.cumsum(keep) - 1
    q, label, tissue = q[keep], label[keep], tissue[keep]
    ring = remap[ring]
    ring, ring_rejected = _reject_sunken_ring(q, ring, prm)
    say(f"lid: {prm.lid} fit to {len(ring)} ring points ({ring_rejected} below the skin left out)")
    lid_fit, lid_rms, ring_rms_quadric = _fit_lid_stage(q, ring, prm)
    say("boundary: tight label iso-line")
    rim, binfo = _boundary(q, label, prm)
    surf_interp = LinearNDInterpolator(q[:, :2], q[:, 2])
    refining = prm.boundary == "geometry"
    margin = prm.refine_max_move_mm + prm.refine_band_mm + 1.0 if refining else 3.0
    lid_fast = _cached(lid_fit, rim, margin=margin, step=0.5)
    # the label changes between neighbouring fused points, a voxel apart: uniform placement error
    sigma_voxel = data.voxel_size_m * 1e3 / np.sqrt(12)
    sigma_node: NDArray | float = prm.boundary_error_mm if prm.boundary_error_mm is not None else sigma_voxel
    refine: dict[str, Any] = {"method": prm.boundary}
    colour_rim = rim
    if refining:
        say("boundary: moved to the lip on the geometry")
        nh = None if normals is None else (normals[keep] @ frame.n)
        rim, refine_info, node_sigma = _refine_rim(colour_rim, q, nh, lid_fast, lid_rms, prm)
        refine.update(refine_info)
        if prm.boundary_error_mm is None:
            sigma_node = np.hypot(node_sigma, sigma_voxel)
        if prm.refine_ring:
            # the skin ring again, now from the rim the geometry shows: where the colour label lies inside
            # the wound, its 'skin' ring began on the wall and the lid sat low
            sd_all = _signed_distance(q[:, :2], rim)
            ring2 = np.flatnonzero((sd_all >= prm.ring_inner_mm) & (sd_all <= prm.ring_inner_mm + prm.ring_width_mm)
                                   & ~((label >= 1) & (sd_all > prm.refine_max_move_mm)))
            ring2, rejected2 = _reject_sunken_ring(q, ring2, prm)
            if len(ring2) >= 30:
                refine["ring_points_before"] = int(len(ring))
                ring, ring_rejected = ring2, rejected2
                lid_old = lid_fast
                lid_fit, lid_rms, ring_rms_quadric = _fit_lid_stage(q, ring, prm)
                lid_fast = _cached(lid_fit, rim, margin=3.0, step=0.5)
                refine["lid_change_mm"] = float(np.mean(lid_fast(rim) - lid_old(rim)))
                say(f"lid: refitted to {len(ring)} ring points outside the refined rim")
    wc = q[label >= 1, :2].mean(axis=0)
    ang = np.arctan2(q[ring, 1] - wc[1], q[ring, 0] - wc[0])
    sectors = float(len(np.unique(np.floor((ang + np.pi) / (2 * np.pi) * 36).astype(int) % 36)) / 36)
    s = _Surface(q, label, tissue, lid_fast, prm, lambda uv: surf_interp(uv))
    say("surfaces and values")
    main = _measure_rim(s, rim, full=True)
    sigma_b = float(np.mean(sigma_node))
    say(f"uncertainty: boundary moved by ±{sigma_b:.2f} mm")
    nrm = _outward_normals(rim)
    step = np.asarray(sigma_node, dtype=np.float64).reshape(-1, 1)
    outer = _measure_rim(s, rim + step * nrm, full=False)
    inner = _measure_rim(s, rim - step * nrm, full=False)
    if refining:  # the baseline's figures beside the refined ones: what the refinement changed
        base = _measure_rim(s, colour_rim, full=False)
        refine["colour_only"] = {k: float(base[k]) for k in ("perimeter_mm", "area_mm2", "volume_mm3")}

    values: dict[str, float | None] = {k: float(main[k]) for k in MAIN_KEYS}
    values.update(volume_grid_mm3=float(main["volume_grid_mm3"]), max_depth_mm=main["max_depth_mm"],
                  mean_depth_mm=float(main["mean_depth_mm"]), bed_measured_fraction=main["bed_measured_fraction"],
                  bed_colour_fraction=main["bed_colour_fraction"], lid_fit_rms_mm=lid_rms)
    unc: dict[str, float | None] = {}
    for k in MAIN_KEYS:
        unc[k] = abs(float(outer[k]) - float(inner[k])) / 2.0
    vol_methods = abs(main["volume_mm3"] - main["volume_grid_mm3"])
    vol_boundary = abs(float(outer["volume_mm3"]) - float(inner["volume_mm3"])) / 2.0
    vol_unc = float(np.sqrt(vol_boundary ** 2 + (lid_rms * main["projected_area_mm2"]) ** 2 + (vol_methods / 2) ** 2))
    unc["volume_mm3"] = vol_unc
    point_err = data.voxel_size_m * 1e3 / np.sqrt(12.0)
    unc["max_depth_mm"] = float(np.sqrt(lid_rms ** 2 + point_err ** 2 + main["max_depth_fit_sd_mm"] ** 2))
    unc["mean_depth_mm"] = vol_unc / max(main["projected_area_mm2"], 1e-9)

    notes = list(data.warnings)
    flags: dict[str, bool] = {}
    flags["bed_coverage_low"] = main["bed_measured_fraction"] < prm.min_bed_coverage
    flags["lid_residual_high"] = max(lid_rms, ring_rms_quadric) > prm.max_lid_residual_mm
    flags["skin_ring_incomplete"] = sectors < prm.min_ring_sectors
    hidden_share = float(hidden[label_all >= 1].mean()) if (label_all >= 1).any() else 0.0
    overhang = None
    if normals is not None:
        wn = normals[label_all >= 1]
        wn = wn / np.maximum(np.linalg.norm(wn, axis=1, keepdims=True), 1e-12)
        overhang = float(np.mean(wn @ frame.n < prm.overhang_cos)) if len(wn) else 0.0
        flags["undermining_suspected"] = overhang > prm.max_overhang_share
    else:
        flags["undermining_suspected"] = False
        notes.append("no normals: undercut walls not checked")
    if hidden_share > prm.max_hidden_share:
        flags["undermining_suspected"] = True
    flags["boundary_open"] = not binfo["closed"]
    flags["several_wound_regions"] = binfo["regions"] > 1
    flags["volume_methods_disagree"] = vol_methods > prm.volume_methods_tolerance * max(abs(main["volume_mm3"]), 1.0)
    flags["legacy_bundle"] = data.format_version < 2
    ring_sunken_share = ring_rejected / max(len(ring) + ring_rejected, 1)
    flags["wound_labelled_as_skin"] = ring_sunken_share > prm.max_ring_sunken_share
    if flags["bed_coverage_low"]:
        notes.append(f"only {main['bed_measured_fraction']:.0%} of the wound bed has a measured point within "
                     f"{prm.coverage_radius_mm:g} mm; the rest is bridged linearly")
    if flags["lid_residual_high"]:
        notes.append(f"the periwound ring is not smooth skin: {lid_rms:.2f} mm RMS from the virtual skin, "
                     f"{ring_rms_quadric:.2f} mm from a quadric (> {prm.max_lid_residual_mm:g} mm): uneven skin, or "
                     "wound labelled as skin (a tight mask smaller than the wound)")
    if flags["wound_labelled_as_skin"]:
        notes.append(f"{ring_sunken_share:.0%} of the periwound 'skin' points lie over {prm.ring_reject_below_mm:g} mm "
                     "below the skin around them: wound the colour labels missed (steep walls); they were left out "
                     "of the virtual skin, and the boundary may lie inside the wound")
    if flags["skin_ring_incomplete"]:
        notes.append(f"periwound skin was measured on {sectors:.0%} of the way round the wound: the virtual skin is "
                     "extrapolated over the rest (more views of the wound's surroundings are needed)")
    if flags["undermining_suspected"]:
        notes.append(f"{hidden_share:.1%} of the wound points lie under the skin and {overhang or 0:.1%} face away "
                     "from it (undercut walls): an undermined pocket is not measured by the height-field bed")
    if refine.get("method") == "geometry" and "mean_move_mm" in refine:
        notes.append(f"the geometry moved the colour label's rim by {refine['mean_move_mm']:.1f} mm on average "
                     f"(at most {refine['max_move_mm']:.1f} mm; colour label {refine['colour_error_mm']:.1f} mm RMS from the "
                     f"lip where the wall shows it); the colour label decided {1 - refine['geometric_share']:.0%} of the rim")
    if flags["several_wound_regions"]:
        notes.append(f"{binfo['regions']} separate wound regions in the label; the largest is measured")
    params = {**asdict(prm), "boundary_error_mm": float(sigma_b), "voxel_size_m": data.voxel_size_m,
              "ring_points": int(len(ring)), "ring_points_below_skin_left_out": int(ring_rejected), "region_points": int(len(p)),
              "wound_points": int((label_all >= 1).sum()), "overhang_share": overhang,
              "under_skin_share": hidden_share, "ring_rms_quadric_mm": ring_rms_quadric,
              "ring_sector_share": sectors}
    return Result(values=values, uncertainty=unc, tissue_area_fraction=main["tissue"], flags=flags, notes=notes,
                  params=params, frame=frame, rim=np.column_stack([rim, lid_fast(rim) if prm.lid != "delaunay"
                                                                   else main["lid_mesh"].vertices[:len(rim), 2]]),
                  lid=main["lid_mesh"], bed=main["bed_mesh"], bed_depth=main["bed_depth"],
                  bed_tissue=main["bed_tissue"], deepest_local=main["deepest_local"], depth_grid=main["depth_grid"],
                  diagnostics={"boundary": binfo, "length_axis_local": main["length_axis_local"].tolist(),
                               "boundary_refinement": refine, "colour_rim": colour_rim})
