"""Meshing for the wound phantoms: body heightfield + wound cavities, as one edge-manifold mesh.

Construction (all lengths in metres, "body frame": mattress top is z = 0, the patient lies along y):

* The skin and the bed are one heightfield ``z = H(x, y)``, triangulated by Delaunay in the xy plane
  from a graded point set: ≈ 0.6 mm spacing within ~25 mm of every wound rim, growing to a few
  mm on the body and ~25 mm on the bare mattress.
* Each wound is defined in the tangent plane of the skin at its centre (coordinates ``q``): a rim
  curve, a wall profile per rim point (steep walls; an outward bulge under the rim where the
  wound is undermined) and a floor (a bowl with granulation bumps). The wall is a structured band
  of rings from the rim down to the wall foot; the floor is a Delaunay triangulation inside the
  foot ring. A point at tangent coordinates ``q`` and depth ``d`` is ``S(q) − d·n``, where ``S``
  lifts ``q`` onto the (virtual) skin, so depth is measured from the undisturbed skin.
* The rim vertices are shared by skin and wall, the foot-ring vertices by wall and floor, so the
  result has no cracks. Shared polylines survive the Delaunay steps because no other point comes
  closer to them than their own spacing (every chord is then a Gabriel edge); this is checked,
  not assumed.
* The virtual skin cap over each wound (the same heightfield inside the rim, triangulated on its
  own) closes the cavity: perimeter = rim length, area = cap area, volume = volume enclosed by
  cap + wound surface (undermined pocket included).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from numpy.typing import NDArray
from scipy.interpolate import CubicSpline
from scipy.ndimage import binary_dilation
from scipy.spatial import Delaunay, cKDTree

Heightfield = Callable[[NDArray[np.float64], NDArray[np.float64]], NDArray[np.float64]]


class MeshingError(RuntimeError):
    """A phantom's parameters produced a mesh that breaks the construction's invariants."""


# ----------------------------------------------------------------------------------------------
# small numeric helpers


def smax(a: NDArray, b: NDArray, k: float) -> NDArray:
    """Smooth maximum (C∞): a fillet of size ~k where the two surfaces meet."""
    return 0.5 * (a + b + np.sqrt((a - b) ** 2 + k * k))


def smoothstep(x: NDArray) -> NDArray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def height_gradient(H: Heightfield, x: NDArray, y: NDArray, eps: float = 2e-4) -> tuple[NDArray, NDArray]:
    hx = (H(x + eps, y) - H(x - eps, y)) / (2 * eps)
    hy = (H(x, y + eps) - H(x, y - eps)) / (2 * eps)
    return hx, hy


def smooth_noise(points: NDArray, rng: np.random.Generator, scale_m: float, n_waves: int = 16) -> NDArray:
    """Band-limited random field (sum of plane waves), ~zero mean, unit variance, deterministic per rng."""
    p = np.atleast_2d(np.asarray(points, dtype=np.float64))
    dim = p.shape[1]
    dirs = rng.normal(size=(n_waves, dim))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    k = (2 * np.pi / scale_m) * np.exp(rng.normal(0.0, 0.3, size=n_waves))
    phase = rng.uniform(0, 2 * np.pi, size=n_waves)
    return np.cos(p @ (dirs * k[:, None]).T + phase).sum(axis=1) * np.sqrt(2.0 / n_waves)


def hex_grid(xmin: float, xmax: float, ymin: float, ymax: float, spacing: float,
             rng: np.random.Generator | None = None, jitter: float = 0.08) -> NDArray[np.float64]:
    """Points of a hexagonal lattice covering the box (slightly jittered: avoids co-circular ties)."""
    dy = spacing * np.sqrt(3.0) / 2.0
    ys = np.arange(ymin, ymax + dy, dy)
    xs = np.arange(xmin, xmax + spacing, spacing)
    X, Y = np.meshgrid(xs, ys)
    X = X + (np.arange(len(ys))[:, None] % 2) * spacing / 2.0
    pts = np.column_stack([X.ravel(), Y.ravel()])
    if rng is not None and jitter > 0:
        pts = pts + rng.uniform(-jitter * spacing, jitter * spacing, size=pts.shape)
    return pts


def resample_closed(poly: NDArray, spacing: float) -> NDArray:
    """Resample a closed polyline (no repeated end point) at ~uniform arc-length spacing."""
    closed = np.vstack([poly, poly[:1]])
    seg = np.linalg.norm(np.diff(closed, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(8, int(round(s[-1] / spacing)))
    st = np.linspace(0.0, s[-1], n, endpoint=False)
    return np.column_stack([np.interp(st, s, closed[:, k]) for k in range(poly.shape[1])])


def closed_length(poly: NDArray) -> float:
    return float(np.linalg.norm(np.diff(np.vstack([poly, poly[:1]]), axis=0), axis=1).sum())


def polygon_normals_2d(poly: NDArray) -> NDArray:
    """Unit inward normals of a CCW closed 2D polyline (left of the direction of travel)."""
    t = np.roll(poly, -1, axis=0) - np.roll(poly, 1, axis=0)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    return np.column_stack([-t[:, 1], t[:, 0]])


def points_in_polygon(pts: NDArray, poly: NDArray) -> NDArray[np.bool_]:
    """Inside test for a closed 2D polyline (no repeated end point).

    Every polygon here is star-shaped about its centroid (rims, foot rings, the mattress), which
    allows an exact O(M log N) test: find the edge spanning each point's polar angle and check
    the side. Other polygons fall back to the even-odd rule.
    """
    pts = np.asarray(pts, dtype=np.float64)
    centre = poly.mean(axis=0)
    ang = np.arctan2(poly[:, 1] - centre[1], poly[:, 0] - centre[0])
    unwrapped = np.unwrap(ang)
    steps = np.diff(np.concatenate([unwrapped, unwrapped[:1] + 2 * np.pi]))
    if not (np.all(steps > 0) and abs(unwrapped[-1] - unwrapped[0] + steps[-1] - 2 * np.pi) < 1e-6):
        return _points_in_polygon_evenodd(pts, poly)
    start = int(np.argmin(ang))
    P = np.roll(poly, -start, axis=0)
    A = np.roll(ang, -start)
    A = np.unwrap(A)  # strictly increasing from min(ang)
    phi = np.arctan2(pts[:, 1] - centre[1], pts[:, 0] - centre[0])
    phi = np.where(phi < A[0], phi + 2 * np.pi, phi)
    k = np.searchsorted(A, phi, side="right") - 1
    k = np.clip(k, 0, len(P) - 1)
    a = P[k]
    b = P[(k + 1) % len(P)]
    cross = (b[:, 0] - a[:, 0]) * (pts[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (pts[:, 0] - a[:, 0])
    return cross > 0


def _points_in_polygon_evenodd(pts: NDArray, poly: NDArray) -> NDArray[np.bool_]:
    inside = np.zeros(len(pts), dtype=bool)
    a = poly
    b = np.roll(poly, -1, axis=0)
    for lo in range(0, len(pts), 4096):
        p = pts[lo:lo + 4096]
        px, py = p[:, 0:1], p[:, 1:2]
        cond = (a[None, :, 1] > py) != (b[None, :, 1] > py)
        with np.errstate(divide="ignore", invalid="ignore"):
            xint = a[None, :, 0] + (py - a[None, :, 1]) * (b[None, :, 0] - a[None, :, 0]) / (b[None, :, 1] - a[None, :, 1])
        inside[lo:lo + 4096] = (np.count_nonzero(cond & (px < xint), axis=1) % 2) == 1
    return inside


def orient_ccw_2d(pts: NDArray, tris: NDArray) -> NDArray:
    a, b, c = pts[tris[:, 0]], pts[tris[:, 1]], pts[tris[:, 2]]
    cross = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    out = tris.copy()
    neg = cross < 0
    out[neg, 1], out[neg, 2] = tris[neg, 2], tris[neg, 1]
    return out


def edge_keys(tris: NDArray, n: int) -> NDArray[np.int64]:
    e = np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]]).astype(np.int64)
    e.sort(axis=1)
    return e[:, 0] * n + e[:, 1]


def require_loop_edges(tris: NDArray, loop_idx: NDArray, n: int, what: str) -> None:
    """The closed vertex loop must appear as edges of the triangulation (shared polylines)."""
    a = loop_idx.astype(np.int64)
    b = np.roll(a, -1)
    keys = np.minimum(a, b) * n + np.maximum(a, b)
    on_loop = np.zeros(n, bool)
    on_loop[a] = True
    near = tris[on_loop[tris].sum(axis=1) >= 2]  # only triangles that can hold a loop edge
    missing = ~np.isin(keys, edge_keys(near, n))
    if missing.any():
        raise MeshingError(f"{what}: {int(missing.sum())} of {len(a)} loop edges missing from the triangulation")


def triangle_areas(v: NDArray, t: NDArray) -> NDArray:
    return 0.5 * np.linalg.norm(np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]]), axis=1)


def signed_volume(v: NDArray, t: NDArray) -> float:
    """Divergence theorem: volume enclosed by a closed, consistently oriented triangle surface."""
    return float(np.einsum("ij,ij->i", v[t[:, 0]], np.cross(v[t[:, 1]], v[t[:, 2]])).sum() / 6.0)


# ----------------------------------------------------------------------------------------------
# wound description


@dataclass(frozen=True)
class RimSpec:
    """Rim curve in the tangent plane: x = A cos t, y = B sgn(sin t)|sin t|^p (p = 1 ellipse, 2 lens),
    radially modulated by 1 + Σ a_k cos(kθ + φ_k), then smoothed along its length."""

    a_m: float
    b_m: float
    p: float = 1.0
    harmonics: tuple[tuple[int, float, float], ...] = ()
    smooth_m: float = 0.0015


@dataclass(frozen=True)
class WoundSpec:
    name: str
    center_xy: tuple[float, float]  # body frame
    rim: RimSpec
    depth_m: float  # wall-foot depth below the virtual skin
    depth_harmonics: tuple[tuple[int, float, float], ...] = ()
    orientation_rad: float = 0.0  # rim's first axis, about the normal, from the body's +y axis
    wall_run: float = 0.3  # inward run of the wall per unit depth (0: vertical)
    wall_run_min_m: float = 0.0
    bowl_m: float = 0.0  # extra depth at the floor's deepest point
    bowl_center: tuple[float, float] = (0.0, 0.0)  # tangent-plane q of the deepest point
    undermine: tuple[tuple[float, float, float], ...] = ()  # (centre θ rad, half width rad, extent m)
    bumps_m: float = 0.0004
    bumps_scale_m: float = 0.004
    tissue: str = "granulation"  # pattern name, see texture.assign_tissue
    wound_id: int = 1


@dataclass
class WoundMesh:
    spec: WoundSpec
    center: NDArray[np.float64]  # body frame, on the skin
    normal: NDArray[np.float64]
    e1: NDArray[np.float64]
    e2: NDArray[np.float64]
    rim_q: NDArray[np.float64]  # N×2
    rim_xyz: NDArray[np.float64]  # N×3
    # cavity vertices other than the rim (wall rings 1..J, then floor interior), their depth and
    # normalised position, and the cavity triangles in *local* numbering: 0..N-1 are the rim,
    # N.. are ``cavity_xyz`` rows.
    cavity_xyz: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 3)))
    cavity_depth: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))
    cavity_wall: NDArray[np.bool_] = field(default_factory=lambda: np.zeros(0, bool))
    cavity_tris: NDArray[np.int64] = field(default_factory=lambda: np.zeros((0, 3), np.int64))
    cap_xyz: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 3)))  # rim first
    cap_tris: NDArray[np.int64] = field(default_factory=lambda: np.zeros((0, 3), np.int64))


def _fourier(theta: NDArray, harmonics) -> NDArray:
    out = np.ones_like(theta)
    for k, a, ph in harmonics:
        out = out + a * np.cos(k * theta + ph)
    return out


def rim_curve(spec: RimSpec, spacing: float) -> NDArray[np.float64]:
    """CCW rim polyline in tangent-plane coordinates, uniformly resampled at ``spacing``."""
    t = np.linspace(0.0, 2 * np.pi, 4096, endpoint=False)
    s = np.sin(t)
    pts = np.column_stack([spec.a_m * np.cos(t), spec.b_m * np.sign(s) * np.abs(s) ** spec.p])
    theta = np.arctan2(pts[:, 1], pts[:, 0])
    pts *= _fourier(theta, spec.harmonics)[:, None]
    pts = resample_closed(pts, spacing / 8.0)
    if spec.smooth_m > 0:
        # Gaussian smoothing along the arc length rounds the lens tips (real wound ends are not cusps)
        ds = closed_length(pts) / len(pts)
        sig = spec.smooth_m / ds
        half = int(np.ceil(3 * sig))
        k = np.exp(-0.5 * (np.arange(-half, half + 1) / sig) ** 2)
        k /= k.sum()
        ext = np.vstack([pts[-half:], pts, pts[:half]])
        pts = np.column_stack([np.convolve(ext[:, c], k, mode="valid") for c in range(2)])
    return resample_closed(pts, spacing)


def wound_frame(H: Heightfield, center_xy, orientation_rad: float):
    x, y = np.array([center_xy[0]]), np.array([center_xy[1]])
    c = np.array([x[0], y[0], H(x, y)[0]])
    hx, hy = height_gradient(H, x, y)
    n = np.array([-hx[0], -hy[0], 1.0])
    n /= np.linalg.norm(n)
    ref = np.array([0.0, 1.0, 0.0])
    e1 = ref - ref.dot(n) * n
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    ca, sa = np.cos(orientation_rad), np.sin(orientation_rad)
    e1, e2 = ca * e1 + sa * e2, -sa * e1 + ca * e2
    return c, n, e1, e2


def lift(H: Heightfield, c, e1, e2, q: NDArray) -> NDArray[np.float64]:
    """S(q): the skin point vertically above/below the tangent-plane point c + q1 e1 + q2 e2."""
    p = c[None, :2] + q[:, 0:1] * e1[None, :2] + q[:, 1:2] * e2[None, :2]
    return np.column_stack([p, H(p[:, 0], p[:, 1])])


def _strip(outer: NDArray, inner: NDArray) -> NDArray[np.int64]:
    """Triangles between two rings with the same count (CCW rings, outer → inner, normal +n)."""
    i0, i1 = outer, np.roll(outer, -1)
    j0, j1 = inner, np.roll(inner, -1)
    return np.concatenate([np.column_stack([i0, i1, j0]), np.column_stack([i1, j1, j0])])


def _interior_points(boundary_q: NDArray, spacing: float, rng: np.random.Generator, margin: float) -> NDArray:
    lo, hi = boundary_q.min(axis=0), boundary_q.max(axis=0)
    cand = hex_grid(lo[0], hi[0], lo[1], hi[1], spacing, rng)
    cand = cand[points_in_polygon(cand, boundary_q)]
    dense = resample_closed(boundary_q, spacing / 4.0)
    d, _ = cKDTree(dense).query(cand)
    return cand[d > margin]


def _delaunay_fill(boundary_q: NDArray, interior_q: NDArray, what: str) -> NDArray[np.int64]:
    """Triangulate the polygon ``boundary_q`` (indices 0..N-1) plus interior points (N..)."""
    pts = np.vstack([boundary_q, interior_q])
    tri = Delaunay(pts).simplices.astype(np.int64)
    cen = pts[tri].mean(axis=1)
    tri = tri[points_in_polygon(cen, boundary_q)]
    tri = orient_ccw_2d(pts, tri)
    require_loop_edges(tri, np.arange(len(boundary_q)), len(pts), what)
    return tri


def build_wound(H: Heightfield, spec: WoundSpec, h: float, rng: np.random.Generator) -> WoundMesh:
    """Rim, wall rings, floor and cap of one wound (see module docstring)."""
    c, n, e1, e2 = wound_frame(H, spec.center_xy, spec.orientation_rad)
    rim_q = rim_curve(spec.rim, h)
    nrim = len(rim_q)
    rim_xyz = lift(H, c, e1, e2, rim_q)
    theta = np.arctan2(rim_q[:, 1], rim_q[:, 0])
    inward = polygon_normals_2d(rim_q)

    D = spec.depth_m * _fourier(theta, spec.depth_harmonics)
    W = np.maximum(spec.wall_run * D, spec.wall_run_min_m)
    U = np.zeros(nrim)
    for th0, half, ext in spec.undermine:
        dth = np.angle(np.exp(1j * (theta - th0)))
        U += ext * 0.5 * (1 + np.cos(np.pi * np.clip(dth / half, -1, 1)))

    # wall profile: vertical at the rim, turning horizontal at the foot; undermining pushes the
    # middle of the wall outward (u < 0) under the rim, so depth stays monotone (a simple curve)
    tau = np.linspace(0.0, 1.0, 97)
    u = W[:, None] * (1 - np.cos(np.pi * tau / 2))[None, :] - U[:, None] * (np.sin(np.pi * tau) ** 1.5)[None, :]
    d = D[:, None] * np.sin(np.pi * tau / 2)[None, :]
    seg = np.hypot(np.diff(u, axis=1), np.diff(d, axis=1))
    arc = np.concatenate([np.zeros((nrim, 1)), np.cumsum(seg, axis=1)], axis=1)
    J = max(2, int(np.ceil(arc[:, -1].max() / h)))
    frac = np.linspace(0.0, 1.0, J + 1)
    ring_u = np.empty((J + 1, nrim))
    ring_d = np.empty((J + 1, nrim))
    for i in range(nrim):
        target = frac * arc[i, -1]
        ring_u[:, i] = np.interp(target, arc[i], u[i])
        ring_d[:, i] = np.interp(target, arc[i], d[i])
    ring_u[0] = 0.0
    ring_d[0] = 0.0

    # local vertex numbering: rim 0..N-1, wall ring j (1..J) at N + (j-1)N + i
    wall_q = rim_q[None, :, :] + ring_u[1:, :, None] * inward[None, :, :]  # J×N×2
    wall_xyz = lift(H, c, e1, e2, wall_q.reshape(-1, 2)) - ring_d[1:].reshape(-1, 1) * n[None, :]
    rings = [np.arange(nrim)] + [nrim + (j - 1) * nrim + np.arange(nrim) for j in range(1, J + 1)]
    wall_tris = np.concatenate([_strip(rings[j], rings[j + 1]) for j in range(J)])

    # floor: Delaunay inside the foot ring, depth = boundary depths interpolated + bowl + bumps
    foot_q = wall_q[-1]
    foot_idx = rings[-1]
    interior = _interior_points(foot_q, h, rng, margin=0.75 * h)
    floor_local = _delaunay_fill(foot_q, interior, f"wound {spec.name}: floor")
    # inverse-distance weighting of the foot depths over the nearest boundary samples: smooth
    # enough (the weights of far samples are negligible) and O(n log n)
    k = min(48, len(foot_q))
    dist, nn = cKDTree(foot_q).query(interior, k=k)
    w = 1.0 / np.maximum(dist, 1e-6) ** 2
    d_edge = (w * D[nn]).sum(axis=1) / w.sum(axis=1)
    d_min_edge = dist[:, 0]
    bc = np.asarray(spec.bowl_center)
    rel_b = foot_q - bc
    ang_b = np.arctan2(rel_b[:, 1], rel_b[:, 0])
    order = np.argsort(ang_b)
    ang_s, rad_s = ang_b[order], np.linalg.norm(rel_b, axis=1)[order]
    ang_s = np.concatenate([ang_s[-1:] - 2 * np.pi, ang_s, ang_s[:1] + 2 * np.pi])
    rad_s = np.concatenate([rad_s[-1:], rad_s, rad_s[:1]])
    rel_i = interior - bc
    rb = np.interp(np.arctan2(rel_i[:, 1], rel_i[:, 0]), ang_s, rad_s)
    shape = np.clip(1.0 - (np.linalg.norm(rel_i, axis=1) / rb) ** 2, 0.0, 1.0)
    taper = smoothstep(d_min_edge / (4 * h + 0.002))
    floor_d = d_edge + spec.bowl_m * shape + spec.bumps_m * smooth_noise(interior, rng, spec.bumps_scale_m) * taper
    floor_xyz = lift(H, c, e1, e2, interior) - floor_d[:, None] * n[None, :]
    base_floor = nrim + J * nrim
    remap = np.concatenate([foot_idx, base_floor + np.arange(len(interior))])
    floor_tris = remap[floor_local]

    cavity_xyz = np.vstack([wall_xyz, floor_xyz])
    cavity_depth = np.concatenate([ring_d[1:].ravel(), floor_d])
    cavity_wall = np.concatenate([np.ones(J * nrim, bool), np.zeros(len(interior), bool)])
    cavity_tris = np.concatenate([wall_tris, floor_tris])

    # cap: the same skin heightfield inside the rim
    cap_int = _interior_points(rim_q, h, rng, margin=0.75 * h)
    cap_local = _delaunay_fill(rim_q, cap_int, f"wound {spec.name}: cap")
    cap_xyz = np.vstack([rim_xyz, lift(H, c, e1, e2, cap_int)])

    return WoundMesh(spec, c, n, e1, e2, rim_q, rim_xyz, cavity_xyz, cavity_depth, cavity_wall, cavity_tris,
                     cap_xyz, cap_local)


# ----------------------------------------------------------------------------------------------
# skin + bed


@dataclass(frozen=True)
class SkinSpacing:
    fine_m: float = 0.0006  # at the rims
    fine_band_m: float = 0.012  # finest spacing this far out from every rim
    near_band_m: float = 0.018  # then slowly coarser over this distance (≈ 1 mm at 30 mm from the rim)
    near_growth: float = 0.025  # spacing increase per metre of distance in the near band
    growth: float = 0.25  # spacing increase per metre of distance beyond both bands
    body_max_m: float = 0.008
    bed_max_m: float = 0.025
    body_height_m: float = 0.012  # above this height a point counts as body, not bed


def build_skin(H: Heightfield, wounds: list[WoundMesh], domain_xy: NDArray, spacing: SkinSpacing,
               rng: np.random.Generator) -> tuple[NDArray, NDArray, list[NDArray]]:
    """Heightfield skin + bed with a hole at every rim.

    ``domain_xy`` is the convex outline (CCW polygon, body frame) of the mattress top. Returns
    (vertices N×3, triangles M×3 oriented +z, per wound the vertex indices of its rim in order).
    """
    h = spacing.fine_m
    rims = [w.rim_xyz[:, :2] for w in wounds]
    rim_idx = []
    parts = []
    off = 0
    for r in rims:
        rim_idx.append(off + np.arange(len(r)))
        parts.append(r)
        off += len(r)
    # two offset rings outside each rim keep background points away from it (Gabriel rim edges)
    for r in rims:
        outward = -polygon_normals_2d(r)
        for k in (1.0, 2.0):
            parts.append(resample_closed(r + k * h * outward, h))
    guard = np.vstack(parts)
    rim_tree = cKDTree(resample_closed_many(rims, h / 3.0))

    lo, hi = domain_xy.min(axis=0), domain_xy.max(axis=0)

    def target_spacing(p: NDArray) -> NDArray:
        d, _ = rim_tree.query(p)
        beyond = d - spacing.fine_band_m
        s = spacing.fine_m + spacing.near_growth * np.clip(beyond, 0.0, spacing.near_band_m) + \
            spacing.growth * np.maximum(0.0, beyond - spacing.near_band_m)
        on_body = H(p[:, 0], p[:, 1]) > spacing.body_height_m
        s = np.minimum(s, np.where(on_body, spacing.body_max_m, spacing.bed_max_m))
        # spacing is meant along the surface: steep flanks need proportionally denser xy samples
        gx, gy = height_gradient(H, p[:, 0], p[:, 1], eps=1e-3)
        return np.maximum(s / np.sqrt(1.0 + gx * gx + gy * gy), spacing.fine_m), d

    kept = [guard]
    kept_tree = cKDTree(guard)
    levels = [spacing.fine_m * np.sqrt(2.0) ** k for k in range(40)]
    levels = [s for s in levels if s <= spacing.bed_max_m * 1.01]
    # a coarse map of the target spacing tells each level where it can apply
    cell = 0.005
    gx_ = np.arange(lo[0], hi[0] + cell, cell)
    gy_ = np.arange(lo[1], hi[1] + cell, cell)
    GX, GY = np.meshgrid(gx_, gy_)
    coarse_ts = target_spacing(np.column_stack([GX.ravel(), GY.ravel()]))[0].reshape(GX.shape)
    for L, s in enumerate(levels):
        s_next = levels[L + 1] if L + 1 < len(levels) else np.inf
        near = (coarse_ts >= s / 1.6) & (coarse_ts < s_next * 1.6)
        if not near.any():
            continue
        near = binary_dilation(near, iterations=1 + int((s_next if np.isfinite(s_next) else s) // cell))
        rows, cols = np.nonzero(near)
        blo = np.maximum(lo, [gx_[cols.min()] - cell, gy_[rows.min()] - cell])
        bhi = np.minimum(hi, [gx_[cols.max()] + cell, gy_[rows.max()] + cell])
        if np.any(bhi <= blo):
            continue
        cand = hex_grid(blo[0], bhi[0], blo[1], bhi[1], s, rng)
        ci = np.clip(np.rint((cand[:, 0] - lo[0]) / cell).astype(np.int64), 0, len(gx_) - 1)
        ri = np.clip(np.rint((cand[:, 1] - lo[1]) / cell).astype(np.int64), 0, len(gy_) - 1)
        cand = cand[near[ri, ci]]
        cand = cand[points_in_polygon(cand, domain_xy)]
        if not len(cand):
            continue
        ts, d = target_spacing(cand)
        sel = (ts >= s * 0.999) & (ts < s_next * 0.999) & (d > 2.6 * h)
        cand = cand[sel]
        if not len(cand):
            continue
        dd, _ = kept_tree.query(cand)
        cand = cand[dd > 0.6 * s]
        if len(cand):
            kept.append(cand)
            kept_tree = cKDTree(np.vstack(kept))
    # mattress outline (convex: it is the Delaunay hull)
    outline = resample_closed(domain_xy, spacing.bed_max_m)
    dd, _ = kept_tree.query(outline)
    kept.append(outline[dd > 0.3 * spacing.bed_max_m])
    pts = np.vstack(kept)
    # drop interior points that ended up inside a rim (the guard rings are outside by construction)
    inside_any = np.zeros(len(pts), bool)
    for r in rims:
        inside_any |= points_in_polygon(pts, r)
    for idx in rim_idx:
        inside_any[idx] = False
    if inside_any[: len(guard)].any():
        raise MeshingError("skin: an offset ring around one wound falls inside another wound's rim")
    keep = ~inside_any
    new_index = np.cumsum(keep) - 1
    pts = pts[keep]
    rim_idx = [new_index[i] for i in rim_idx]

    tri = Delaunay(pts).simplices.astype(np.int64)
    cen = pts[tri].mean(axis=1)
    hole = np.zeros(len(tri), bool)
    for r in rims:
        hole |= points_in_polygon(cen, r)
    tri = orient_ccw_2d(pts, tri[~hole])
    for k, idx in enumerate(rim_idx):
        require_loop_edges(tri, idx, len(pts), f"skin around wound {wounds[k].spec.name}")
    verts = np.column_stack([pts, H(pts[:, 0], pts[:, 1])])
    # the rim vertices must be exactly the wound's lifted rim (shared with the wall)
    for k, idx in enumerate(rim_idx):
        verts[idx] = wounds[k].rim_xyz
    return verts, tri, rim_idx


def resample_closed_many(polys: list[NDArray], spacing: float) -> NDArray:
    return np.vstack([resample_closed(p, spacing) for p in polys])


def radius_profile(y_knots, r_knots) -> Callable[[NDArray], NDArray]:
    """Smooth limb radius along its axis (clamped outside the knots)."""
    cs = CubicSpline(np.asarray(y_knots), np.asarray(r_knots), bc_type="natural")
    y0, y1 = float(y_knots[0]), float(y_knots[-1])
    return lambda y: cs(np.clip(y, y0, y1))
