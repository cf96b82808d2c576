"""Synthetic bundles of a phantom *placed* on the bed (issue 20: visits and merges; tests and bench).

Like ``analysis_shapes.phantom_cloud`` — orthographic Open3D ray casts along the wound normal and
tilted directions, then 1 mm voxel fusion — but of any Scene (a healed phantom too), moved rigidly
by ``T_place`` (the patient lies differently at this visit), with the mesh's colours, over a fixed
radius about the wound, and from a chosen subset of the directions (a scan that sees one side).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from woundscan.core.transforms import apply


def placement(yaw_deg: float, shift_m, about) -> np.ndarray:
    """Rotation by ``yaw_deg`` about the vertical through ``about`` (base frame, m), then a shift."""
    a = np.radians(yaw_deg)
    R = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    T = np.eye(4)
    T[:3, :3] = R
    about = np.asarray(about, float)
    T[:3, 3] = about - R @ about + np.asarray(shift_m, float)
    return T


def voxel_fuse(p, nrm, wound, tissue, voxel_mm, rng, colors=None):
    """Points averaged per voxel (grid offset drawn from ``rng``, as the model's fusion does), normals
    renormalised, wound mask and tissue class by majority (a wound voxel's class at least 1). Returns
    (points, normals, tissue, wound) and, given ``colors``, their per-voxel means as uint8 too."""
    off = rng.uniform(0, voxel_mm, 3)
    keys = np.floor((p + off) / voxel_mm).astype(np.int64)
    _, inv, cnt = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    m = len(cnt)

    def mean(a):
        return np.column_stack([np.bincount(inv, a[:, k], m) for k in range(a.shape[1])]) / cnt[:, None]

    P, N = mean(p), mean(nrm)
    N /= np.maximum(np.linalg.norm(N, axis=1, keepdims=True), 1e-12)
    W = np.bincount(inv, np.asarray(wound).astype(float), m) / cnt > 0.5
    T = np.zeros(m, np.int64)
    for t in np.unique(tissue):
        share = np.bincount(inv, (tissue == t).astype(float), m) / cnt
        T = np.where(share > 0.5, t, T)
    T = np.where(W, np.maximum(T, 1), 0).astype(np.int32)
    if colors is None:
        return P, N, T, W
    return P, N, T, W, np.clip(mean(np.asarray(colors).astype(float)), 0, 255).astype(np.uint8)


TILTED = ("n", "+e1", "-e1", "+e2", "-e2")  # along the wound normal, then tilted toward ±e1, ±e2


def raycast_views(V_mm, F, tri_label, tri_wound, *, center_mm, normal, radius_mm: float, spacing_mm: float,
                  tilt_deg: float = 30.0, directions=TILTED, standoff_mm: float = 200.0, target_id: int = 1,
                  colors=None):
    """Orthographic Open3D ray casts of the mesh ``(V_mm, F)`` over a square grid about ``center_mm``
    (radius ``radius_mm``), one per named direction: the hits within the radius, unfused. Returns
    points (mm), normals (facing the rays), labels (0 off the ``target_id`` wound) and, with vertex
    ``colors``, the colours interpolated at each hit (else None)."""
    import open3d as o3d

    c = np.asarray(center_mm, dtype=np.float64)
    n = np.asarray(normal, dtype=np.float64)
    n = n / np.linalg.norm(n)
    rs = o3d.t.geometry.RaycastingScene()
    rs.add_triangles(o3d.core.Tensor(np.asarray(V_mm).astype(np.float32)), o3d.core.Tensor(F.astype(np.uint32)))
    e1 = np.cross(n, [1.0, 0, 0]) if abs(n[0]) < 0.9 else np.cross(n, [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    g = np.arange(-radius_mm, radius_mm, spacing_mm)
    GU, GV = np.meshgrid(g, g)
    grid = c + GU.reshape(-1, 1) * e1 + GV.reshape(-1, 1) * e2
    t = np.radians(tilt_deg)
    named = {"n": n, "+e1": np.cos(t) * n + np.sin(t) * e1, "-e1": np.cos(t) * n - np.sin(t) * e1,
             "+e2": np.cos(t) * n + np.sin(t) * e2, "-e2": np.cos(t) * n - np.sin(t) * e2}
    cols = None if colors is None else np.asarray(colors, dtype=np.float64)
    pts, nrm, lab, col = [], [], [], []
    for key in directions:
        d = named[key]
        origin = grid + standoff_mm * d
        rays = np.hstack([origin, np.tile(-d, (len(origin), 1))]).astype(np.float32)
        hit = rs.cast_rays(o3d.core.Tensor(rays))
        th = hit["t_hit"].numpy()
        ok = np.isfinite(th)
        p = origin[ok] - th[ok, None] * d
        inside = np.linalg.norm(p - c, axis=1) < radius_mm
        ids = hit["primitive_ids"].numpy()[ok].astype(np.int64)[inside]
        pts.append(p[inside])
        nn = hit["primitive_normals"].numpy()[ok][inside]
        nrm.append(np.where((nn @ d)[:, None] > 0, nn, -nn))
        lab.append(np.where(tri_wound[ids] == target_id, tri_label[ids], 0))
        if cols is not None:
            uv = hit["primitive_uvs"].numpy()[ok][inside]
            w = np.column_stack([1 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]])
            col.append(np.einsum("ij,ijk->ik", w, cols[F[ids]]))
    return np.vstack(pts), np.vstack(nrm), np.concatenate(lab), (np.vstack(col) if cols is not None else None)


def scene_triangles(scene, T_place=None):
    """(vertices in mm, base frame after ``T_place``; triangles; per-triangle label; per-triangle lesion id)."""
    T_place = np.eye(4) if T_place is None else np.asarray(T_place)
    F = scene.triangles
    tw = scene.wound_ids[F].max(axis=1) if scene.wound_ids is not None else np.ones(len(F), int)
    return apply(T_place, scene.vertices_base()) * 1e3, F, scene.labels[F].max(axis=1), tw


def scene_cloud(scene, T_place=None, *, center_base, normal_base, radius_mm: float, spacing_mm: float = 0.3,
                tilt_deg: float = 30.0, directions=TILTED, seed: int = 0):
    """Points (m, base frame after ``T_place``), normals, labels, wound mask, colours."""
    T_place = np.eye(4) if T_place is None else np.asarray(T_place)
    V, F, tl, tw = scene_triangles(scene, T_place)
    c = apply(T_place, np.asarray(center_base, float)[None, :])[0] * 1e3
    n = T_place[:3, :3] @ np.asarray(normal_base, float)
    p, nrm, lab, col = raycast_views(V, F, tl, tw, center_mm=c, normal=n, radius_mm=radius_mm,
                                     spacing_mm=spacing_mm, tilt_deg=tilt_deg, directions=directions,
                                     standoff_mm=300.0, colors=scene.colors)
    P, N, T, W, C = voxel_fuse(p, nrm, lab >= 1, lab, 1.0, np.random.default_rng(seed), colors=col)
    return P * 1e-3, N, T, W, C


def write_visit_bundle(out: Path, scan_id: str, P, N, T, C, truth: dict, *, version: int = 2,
                       end_time: str = "2026-12-25T00:00:00.000Z", views: list | None = None) -> Path:
    from plyfile import PlyData, PlyElement

    out.mkdir(parents=True, exist_ok=True)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4"),
              ("red", "u1"), ("green", "u1"), ("blue", "u1"), ("label", "<i4")]
    if version >= 2:
        fields += [("label_tight", "<i4"), ("tissue", "<i4"), ("n_views", "<i4")]
    arr = np.empty(len(P), dtype=fields)
    arr["x"], arr["y"], arr["z"] = P[:, 0], P[:, 1], P[:, 2]
    arr["nx"], arr["ny"], arr["nz"] = N[:, 0], N[:, 1], N[:, 2]
    arr["red"], arr["green"], arr["blue"] = C[:, 0], C[:, 1], C[:, 2]
    arr["label"] = T
    if version >= 2:
        arr["label_tight"] = T
        arr["tissue"] = T
        arr["n_views"] = 3
    PlyData([PlyElement.describe(arr, "vertex")], text=False, byte_order="<").write(str(out / "cloud.ply"))
    manifest = {"format": "woundscan-bundle", "format_version": version, "scan_id": scan_id, "complete": True,
                "end_time_utc": end_time,
                "cloud": {"file": "cloud.ply", "frame": "base", "voxel_size_m": 0.001, "n_points": len(P)},
                "views": views or [], "sim": {"scene": scan_id, "ground_truth": truth}}
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1))
    return out


def true_height_map(scene, T_place, origin_mm, e1, e2, n, u, v) -> np.ndarray:
    """Height (mm, along ``n``) of the top surface of ``scene`` placed by ``T_place`` at the grid
    (u, v) of the frame (origin, e1, e2, n) — all base frame, mm. NaN where no surface."""
    import open3d as o3d

    V = apply(np.asarray(T_place), scene.vertices_base()) * 1e3
    rs = o3d.t.geometry.RaycastingScene()
    rs.add_triangles(o3d.core.Tensor(V.astype(np.float32)), o3d.core.Tensor(scene.triangles.astype(np.uint32)))
    U, VV = np.meshgrid(u, v)
    o = origin_mm + U.reshape(-1, 1) * e1 + VV.reshape(-1, 1) * e2 + 200.0 * n
    rays = np.hstack([o, np.tile(-n, (len(o), 1))]).astype(np.float32)
    th = rs.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    return (200.0 - th).reshape(U.shape)


def placed_scene(scene, T_place: np.ndarray):
    """``scene`` with the patient moved by ``T_place`` (base frame): a later visit on the simulated
    bench. The mesh, the clinician's start aim and the ground truth's base-frame entries move with it."""
    from woundscan.core.transforms import rotate

    s = scene.copy()
    T = np.asarray(T_place, dtype=np.float64)
    s.T_base_scene = T @ s.T_base_scene
    s.start_look_at = apply(T, s.start_look_at[None, :])[0]
    for k, v in list(s.ground_truth.items()):
        if k.endswith("_base") and v is not None:
            a = np.asarray(v, dtype=np.float64)
            moved = rotate(T, a.reshape(-1, 3)) if "normal" in k else apply(T, a.reshape(-1, 3))
            s.ground_truth[k] = moved.reshape(a.shape).tolist()
    return s
