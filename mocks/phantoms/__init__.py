"""The six built-in wound phantoms (VATA Seymour II torso and Vinnie leg wounds of seed 000).

``list_phantoms()`` describes them, ``build_phantom(name, seed)`` builds one as a ``Scene`` (cached
per process), ``resolve_scene(name_or_path)`` accepts a built-in name or a ``.ply`` scene file, and
``phantom_geometry(name, seed)`` returns the ground-truth geometry (rim, virtual skin cap, closed
cavity) for independent checks.

The ground truth stored in ``Scene.ground_truth`` is *measured on the built mesh* (rim length,
cap area, enclosed cavity volume); the shape parameters in ``catalog.py`` were chosen so these
land on the published values of the real models, and the tests check that they do.
"""

from __future__ import annotations

import threading
import time
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import ConvexHull, cKDTree

from woundscan.core.transforms import apply, make_T, rotate
from woundscan.mocks.phantoms import texture
from woundscan.mocks.phantoms.catalog import CATALOG, PhantomSpec
from woundscan.mocks.phantoms.geometry import (WoundMesh, build_skin, build_wound, closed_length, resample_closed,
                                     signed_volume, triangle_areas)
from woundscan.mocks.scene import Scene, SceneError, load_scene, validate_mesh

MATTRESS_TOP_Z_M = -0.30  # bench geometry: the mattress top in the base frame
MATTRESS_X_M = (0.15, 1.15)
MATTRESS_Y_M = (-1.0, 1.0)

__all__ = ["PhantomInfo", "PhantomGeometry", "list_phantoms", "build_phantom", "resolve_scene",
           "phantom_geometry", "phantom_names"]


@dataclass(frozen=True)
class PhantomInfo:
    name: str
    description: str
    body_part: str
    reference: dict[str, float | None]  # perimeter_mm, area_mm2, volume_mm3 from the seeds (None: not published)
    reference_source: str
    seed_view_count: int  # recordings seed 000 needed for this wound
    notes: str = ""


@dataclass
class PhantomGeometry:
    """Ground-truth geometry of a phantom's target wound, base frame, metres."""

    rim_base: NDArray[np.float64]  # N×3 closed polyline (the scene's rim vertices, in order)
    cap_vertices_base: NDArray[np.float64]  # virtual skin over the opening; rows 0..N-1 are the rim
    cap_triangles: NDArray[np.int64]  # oriented away from the body
    cavity_vertices_base: NDArray[np.float64]  # closed cavity = cap + wound surface
    cavity_triangles: NDArray[np.int64]  # oriented outward from the enclosed volume
    wound_center_base: NDArray[np.float64]
    wound_normal_base: NDArray[np.float64]
    rim_vertex_indices: NDArray[np.int64]  # indices of the rim in Scene.vertices


def phantom_names() -> list[str]:
    return list(CATALOG)


def list_phantoms() -> list[PhantomInfo]:
    return [PhantomInfo(s.name, s.description, s.body_part, dict(s.reference), s.reference_source,
                        s.seed_view_count, s.notes) for s in CATALOG.values()]


_cache: dict[tuple[str, int], tuple[Scene, PhantomGeometry]] = {}
_cache_lock = threading.Lock()


def _rng(name: str, salt: int, seed: int) -> np.random.Generator:
    return np.random.default_rng([int(seed), zlib.crc32(name.encode()), salt])


def _Rz(yaw: float) -> NDArray[np.float64]:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _closed_cavity(w: WoundMesh) -> tuple[NDArray, NDArray]:
    n = len(w.rim_xyz)
    v = np.vstack([w.cap_xyz, w.cavity_xyz])
    cav = w.cavity_tris.copy()
    cav = np.where(cav < n, cav, cav - n + len(w.cap_xyz))
    t = np.concatenate([w.cap_tris, cav[:, ::-1]])
    return v, t


def build_spec(spec: PhantomSpec, seed: int) -> tuple[Scene, PhantomGeometry]:
    H = spec.body
    geo_rng = _rng(spec.name, 1, 0)  # geometry does not depend on the seed: neither does ground truth
    wounds = [build_wound(H, w, spec.spacing.fine_m, geo_rng) for w in spec.wounds]
    target = wounds[0]
    c = target.center
    R = _Rz(spec.yaw_rad)
    p_base = np.array([spec.wound_base_xy[0], spec.wound_base_xy[1], MATTRESS_TOP_Z_M + c[2]])
    corners = np.array([[MATTRESS_X_M[0], MATTRESS_Y_M[0]], [MATTRESS_X_M[1], MATTRESS_Y_M[0]],
                        [MATTRESS_X_M[1], MATTRESS_Y_M[1]], [MATTRESS_X_M[0], MATTRESS_Y_M[1]]])
    domain = (corners - p_base[:2]) @ R[:2, :2] + c[:2]  # base xy → body xy (R⁻¹ = Rᵀ)
    skin_v, skin_t, rim_idx = build_skin(H, wounds, domain, spec.spacing, geo_rng)

    verts = [skin_v]
    tris = [skin_t]
    n_total = len(skin_v)
    cavity_ranges = []
    for w, ridx in zip(wounds, rim_idx):
        n = len(w.rim_xyz)
        local = w.cavity_tris
        glob = np.where(local < n, ridx[np.minimum(local, n - 1)], local - n + n_total)
        verts.append(w.cavity_xyz)
        tris.append(glob)
        cavity_ranges.append((n_total, n_total + len(w.cavity_xyz)))
        n_total += len(w.cavity_xyz)
    V = np.vstack(verts)
    T = np.concatenate(tris).astype(np.int32)

    tex_rng = _rng(spec.name, 2, seed)
    labels = np.zeros(len(V), np.int32)
    wound_ids = np.zeros(len(V), np.int32)
    colors = np.empty((len(V), 3))
    ns = len(skin_v)
    rim_tree = cKDTree(np.vstack([resample_closed(w.rim_xyz[:, :2], spec.spacing.fine_m / 3) for w in wounds]))
    rim_dist, _ = rim_tree.query(skin_v[:, :2])
    x, y = skin_v[:, 0], skin_v[:, 1]
    colors[:ns] = texture.skin_colors(skin_v, spec.skin_tone, H.is_body(x, y), H.is_pillow(x, y), rim_dist, tex_rng,
                                      erythema_m=spec.erythema_m, staining=spec.staining)
    for stain, rgb, weight in spec.stains:
        wgt = weight * np.clip(stain(x, y) / stain.amp, 0.0, 1.0)
        colors[:ns] = texture.tint(colors[:ns], rgb, wgt)
    for w, (lo, hi) in zip(wounds, cavity_ranges):
        lab = texture.assign_tissue(w.spec.tissue, w.cavity_xyz, w.cavity_depth, w.cavity_wall, tex_rng)
        labels[lo:hi] = lab
        wound_ids[lo:hi] = w.spec.wound_id
        colors[lo:hi] = texture.tissue_colors(lab, w.cavity_xyz, tex_rng)
    # A vertex-coloured mesh cannot change colour abruptly at the shared rim vertices: give them
    # the mean of the skin and the first wall ring so the visible colour edge is at the rim itself.
    for w, ridx, (lo, _) in zip(wounds, rim_idx, cavity_ranges):
        first_ring = lo + np.arange(len(ridx))  # wall ring 1 follows the rim index by index
        colors[ridx] = 0.5 * (colors[ridx] + colors[first_ring])

    V_scene = V - c[None, :]
    T_base_scene = make_T(R, p_base)
    validate_mesh(V_scene, T, labels, f"builtin:{spec.name}", colors, wound_ids, open3d_checks=False)

    # ground truth, measured on the geometry of the target wound
    to_base = lambda p: apply(T_base_scene, p - c[None, :])  # noqa: E731
    cap_area = float(triangle_areas(target.cap_xyz, target.cap_tris).sum())
    cv, ct = _closed_cavity(target)
    volume = signed_volume(cv, ct)
    if volume <= 0:
        raise RuntimeError(f"phantom {spec.name}: closed cavity has non-positive volume {volume}")
    tl = labels[T].max(axis=1)
    tw = wound_ids[T].max(axis=1)
    tgt = (tl >= 1) & (tw == 1)
    areas = triangle_areas(V, T)
    wound_area = float(areas[tgt].sum())
    tissue = {texture_name: float(areas[tgt & (tl == lab)].sum() / wound_area)
              for lab, texture_name in ((1, "granulation"), (2, "fibrin"), (3, "necrosis"))}
    depth_max = float(target.cavity_depth.max())
    # in the wound's tangent plane: projected area, Feret length and the width across it
    rq = target.rim_q
    projected = 0.5 * abs(float(np.dot(rq[:, 0], np.roll(rq[:, 1], -1)) - np.dot(rq[:, 1], np.roll(rq[:, 0], -1))))
    hull = rq[ConvexHull(rq).vertices]
    dd = np.linalg.norm(hull[:, None, :] - hull[None, :, :], axis=2)
    i, j = np.unravel_index(int(np.argmax(dd)), dd.shape)
    axis = (hull[j] - hull[i]) / dd[i, j]
    width = float(np.ptp(rq @ np.array([-axis[1], axis[0]])))
    gt: dict[str, Any] = {
        "perimeter_mm": closed_length(target.rim_xyz) * 1e3,
        "area_mm2": cap_area * 1e6,
        "volume_mm3": volume * 1e9,
        "wound_surface_area_mm2": wound_area * 1e6,
        "max_depth_mm": depth_max * 1e3,
        "mean_depth_mm": volume / projected * 1e3,
        "projected_area_mm2": projected * 1e6,
        "length_mm": float(dd[i, j]) * 1e3,
        "width_mm": width * 1e3,
        "tissue_area_fraction": tissue,
        "wound_center_base": to_base(c[None, :])[0].tolist(),
        "wound_normal_base": rotate(T_base_scene, target.normal).tolist(),
        "rim_base": to_base(target.rim_xyz).tolist(),
        "target_wound_id": 1,
        "wound_count": len(wounds),
        "reference": dict(spec.reference),
        "reference_source": spec.reference_source,
        "method": "measured on the mesh: rim polyline length; area of the virtual skin cap (the body "
                  "heightfield inside the rim); volume enclosed by cap + wound surface (divergence theorem), "
                  "undermined pocket included",
    }
    scene = Scene(name=spec.name, vertices=V_scene, triangles=T, colors=texture.to_uint8(colors), labels=labels,
                  T_base_scene=T_base_scene, start_look_at=p_base.copy(), glossy_labels=tuple(spec.glossy_labels),
                  ground_truth=gt, source=f"builtin:{spec.name}", wound_ids=wound_ids,
                  extras={"description": spec.description, "body_part": spec.body_part, "seed": int(seed)})
    geom = PhantomGeometry(
        rim_base=to_base(target.rim_xyz), cap_vertices_base=to_base(target.cap_xyz),
        cap_triangles=target.cap_tris.copy(), cavity_vertices_base=to_base(cv), cavity_triangles=ct,
        wound_center_base=to_base(c[None, :])[0], wound_normal_base=rotate(T_base_scene, target.normal),
        rim_vertex_indices=rim_idx[0].astype(np.int64))
    return scene, geom


def _get(name: str, seed: int) -> tuple[Scene, PhantomGeometry]:
    if name not in CATALOG:
        raise SceneError(f"unknown phantom {name!r}; built-in phantoms: {', '.join(CATALOG)}")
    key = (name, int(seed))
    with _cache_lock:
        hit = _cache.get(key)
        if hit is None:
            t0 = time.perf_counter()
            hit = build_spec(CATALOG[name], int(seed))
            hit[0].extras["build_time_s"] = round(time.perf_counter() - t0, 3)
            _cache[key] = hit
    return hit


def build_phantom(name: str, seed: int = 0) -> Scene:
    """The built-in phantom ``name`` as a Scene (a private copy; built once per (name, seed) per process)."""
    return _get(name, seed)[0].copy()


def phantom_geometry(name: str, seed: int = 0) -> PhantomGeometry:
    """Ground-truth rim, virtual skin cap and closed cavity of a phantom's target wound (base frame)."""
    g = _get(name, seed)[1]
    return PhantomGeometry(**{k: np.array(v, copy=True) for k, v in g.__dict__.items()})


def resolve_scene(name_or_path: str | Path, seed: int = 0) -> Scene:
    """A built-in phantom name, or a path to a ``.ply`` scene file (with its JSON sidecar)."""
    s = str(name_or_path)
    if s in CATALOG:
        return build_phantom(s, seed)
    p = Path(s)
    if p.suffix.lower() == ".ply" or p.exists():
        return load_scene(p)
    raise SceneError(f"{s!r} is neither a built-in phantom nor a .ply scene file; built-in phantoms: "
                     f"{', '.join(CATALOG)}")
