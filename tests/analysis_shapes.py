"""Analytic wound shapes as synthetic bundles, straight from their surface functions.

Each shape is a height field h(x, y) (mm) with a wound region; it is sampled densely (jittered
0.2 mm lattice), then fused like the scanner's model: 1 mm voxels, points and normals averaged,
the wound label by majority. The bundle holds what a format-2 bundle holds for the analysis
(manifest.json, cloud.ply with label / label_tight / tissue / n_views), written with plyfile only.
Ground truth is computed from the formulas (closed forms or 1-D quadrature), never measured on the cloud.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
from scipy import integrate, special

from woundscan.mocks.phantoms.visits import voxel_fuse


@dataclass
class Shape:
    name: str
    h: Callable[[np.ndarray, np.ndarray], np.ndarray]  # mm
    inside: Callable[[np.ndarray, np.ndarray], np.ndarray]
    half_extent_mm: float
    truth: dict[str, float]
    tissue: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None


def spherical_cap_dent(a: float = 20.0, d: float = 8.0) -> Shape:
    R = (a * a + d * d) / (2 * d)

    def h(x, y):
        r2 = x * x + y * y
        return np.where(r2 < a * a, (R - d) - np.sqrt(np.maximum(R * R - r2, 0.0)), 0.0)

    truth = {"perimeter_mm": 2 * np.pi * a, "area_mm2": np.pi * a * a, "projected_area_mm2": np.pi * a * a,
             "wound_surface_area_mm2": 2 * np.pi * R * d, "volume_mm3": np.pi * d * d * (3 * R - d) / 3,
             "max_depth_mm": d, "length_mm": 2 * a, "width_mm": 2 * a}
    return Shape("spherical_cap", h, lambda x, y: x * x + y * y < a * a, a + 22.0, truth,
                 tissue=lambda x, y: np.where(x < 0, 1, 2))


def ellipsoidal_bowl_on_cylinder(a: float = 25.0, b: float = 15.0, d: float = 8.0, Rc: float = 60.0,
                                 k: float = 0.75) -> Shape:
    """A scaled-sphere cap (ellipsoidal bowl, depth d at its centre) under the skin of a cylinder
    (radius Rc, axis along x: a leg); depth counted along z from the curved skin."""
    c = d / (1 - np.sqrt(1 - k))

    def skin(y):
        return np.sqrt(Rc * Rc - y * y) - Rc

    def h(x, y):
        rho2 = (x / a) ** 2 + (y / b) ** 2
        dent = np.where(rho2 < 1, c * (np.sqrt(np.maximum(1 - k * rho2, 0.0)) - np.sqrt(1 - k)), 0.0)
        return skin(y) - dent

    vol = a * b * c * (2 * np.pi * (1 - (1 - k) ** 1.5) / (3 * k) - np.pi * np.sqrt(1 - k))
    area = integrate.quad(lambda y: 2 * a * np.sqrt(1 - (y / b) ** 2) * Rc / np.sqrt(Rc * Rc - y * y), -b, b,
                          epsabs=1e-10, limit=200)[0]

    def speed(t):
        y = b * np.sin(t)
        dz = -y / np.sqrt(Rc * Rc - y * y) * b * np.cos(t)
        return np.sqrt((a * np.sin(t)) ** 2 + (b * np.cos(t)) ** 2 + dz * dz)

    per = integrate.quad(speed, 0, 2 * np.pi, epsabs=1e-10, limit=200)[0]
    truth = {"perimeter_mm": per, "area_mm2": area, "projected_area_mm2": np.pi * a * b, "volume_mm3": vol,
             "max_depth_mm": d, "length_mm": 2 * a, "width_mm": 2 * b}
    return Shape("ellipsoidal_bowl_cylinder", h, lambda x, y: (x / a) ** 2 + (y / b) ** 2 < 1, a + 22.0, truth,
                 tissue=lambda x, y: np.where(x * x + y * y < 36, 3, 1))


def flat_patch(a: float = 18.0, b: float = 12.0) -> Shape:
    m = 1 - (b / a) ** 2
    truth = {"perimeter_mm": 4 * a * special.ellipe(m), "area_mm2": np.pi * a * b,
             "projected_area_mm2": np.pi * a * b, "wound_surface_area_mm2": np.pi * a * b, "volume_mm3": 0.0,
             "max_depth_mm": 0.0, "length_mm": 2 * a, "width_mm": 2 * b}
    return Shape("flat_patch", lambda x, y: np.zeros_like(x), lambda x, y: (x / a) ** 2 + (y / b) ** 2 < 1,
                 a + 22.0, truth)


SHAPE_OFFSET_M = np.array([0.45, -0.05, -0.12])  # somewhere in front of the robot base, m
SHAPE_EULER_DEG = (25.0, -15.0, 40.0)  # a patient is not lying along the base axes


def shape_rotation(rotate: bool = True) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_euler("xyz", SHAPE_EULER_DEG, degrees=True).as_matrix() if rotate else np.eye(3)


def to_shape_mm(p_base_m: np.ndarray, *, rotate: bool = True) -> np.ndarray:
    """Base-frame points (m) back into the shape's own frame (mm), where h(x, y) and inside(x, y) hold."""
    return ((np.asarray(p_base_m) - SHAPE_OFFSET_M) @ shape_rotation(rotate)) * 1e3


def fused_cloud(shape: Shape, *, voxel_mm: float = 1.0, spacing_mm: float = 0.2, seed: int = 0,
                rotate: bool = True, label_inside: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
                bed_noise_mm: float = 0.0):
    """Points (m, base frame), normals, labels of the shape after 1 mm voxel fusion. ``label_inside``
    (default the shape's own region) is where the colour label says wound: an eroded or dilated
    region stands for a detector whose mask misses the lip. ``bed_noise_mm``: white Gaussian noise
    along the normal on the fused wound points (the bench's glossy beds: ~0.3 mm, the skin ~0.07 mm)."""
    rng = np.random.default_rng(seed)
    L = shape.half_extent_mm
    g = np.arange(-L, L, spacing_mm)
    X, Y = np.meshgrid(g, g)
    x = X.ravel() + rng.uniform(0, spacing_mm, X.size)
    y = Y.ravel() + rng.uniform(0, spacing_mm, Y.size)
    z = shape.h(x, y)
    e = 1e-4
    hx = (shape.h(x + e, y) - shape.h(x - e, y)) / (2 * e)
    hy = (shape.h(x, y + e) - shape.h(x, y - e)) / (2 * e)
    nrm = np.column_stack([-hx, -hy, np.ones_like(x)])
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    p = np.column_stack([x, y, z])
    wound = (label_inside or shape.inside)(x, y)
    tissue = (shape.tissue(x, y) if shape.tissue is not None else np.ones_like(x)).astype(np.int64)
    tissue = np.where(wound, tissue, 0)
    P, N, T, W = voxel_fuse(p, nrm, wound, tissue, voxel_mm, rng)
    if bed_noise_mm > 0:
        P = P + np.where(W, rng.normal(0.0, bed_noise_mm, len(P)), 0.0)[:, None] * N
    R = shape_rotation(rotate)
    P_base = (P * 1e-3) @ R.T + SHAPE_OFFSET_M
    return P_base, N @ R.T, T.astype(np.int32), W


def write_bundle(out: Path, shape: Shape, *, version: int = 2, **kw) -> Path:
    P, N, T, W = fused_cloud(shape, **kw)
    return write_cloud_bundle(out, shape.name, P, N, T, W, shape.truth, version=version)


def write_cloud_bundle(out: Path, name: str, P, N, T, W, truth: dict, *, version: int = 2) -> Path:
    from plyfile import PlyData, PlyElement

    out.mkdir(parents=True, exist_ok=True)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4"),
              ("red", "u1"), ("green", "u1"), ("blue", "u1"), ("label", "<i4")]
    if version >= 2:
        fields += [("label_tight", "<i4"), ("tissue", "<i4"), ("n_views", "<i4")]
    arr = np.empty(len(P), dtype=fields)
    # float32 in metres, as the bundle stores them (0.1 µm steps at 0.5 m)
    arr["x"], arr["y"], arr["z"] = P[:, 0], P[:, 1], P[:, 2]
    arr["nx"], arr["ny"], arr["nz"] = N[:, 0], N[:, 1], N[:, 2]
    col = np.where(W[:, None], [180, 40, 40], [220, 180, 160]).astype(np.uint8)
    arr["red"], arr["green"], arr["blue"] = col[:, 0], col[:, 1], col[:, 2]
    arr["label"] = T
    if version >= 2:
        arr["label_tight"] = T
        arr["tissue"] = T
        arr["n_views"] = 3
    PlyData([PlyElement.describe(arr, "vertex")], text=False, byte_order="<").write(str(out / "cloud.ply"))
    manifest = {"format": "woundscan-bundle", "format_version": version, "scan_id": f"synthetic-{name}",
                "complete": True, "end_time_utc": "2026-12-25T00:00:00.000Z",
                "cloud": {"file": "cloud.ply", "frame": "base", "voxel_size_m": 0.001, "n_points": len(P)},
                "views": [], "sim": {"scene": name, "ground_truth": truth}}
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1))
    return out


def phantom_cloud(name: str, *, spacing_mm: float = 0.25, tilt_deg: float = 30.0, seed: int = 0):
    """A built-in phantom as the scanner would fuse it, without the robot: orthographic ray casts
    (Open3D) along the wound normal and four directions tilted by ``tilt_deg`` (what those views
    see, occlusion included: an undermined pocket stays mostly hidden), then 1 mm voxel fusion.
    Returns points (m, base frame), normals, labels, wound mask and the phantom's ground truth."""
    from woundscan.mocks import phantoms
    from woundscan.mocks.phantoms.visits import raycast_views, scene_triangles

    scene = phantoms.build_phantom(name)
    gt = scene.ground_truth
    c = np.asarray(gt["wound_center_base"]) * 1e3
    radius = np.linalg.norm(np.asarray(gt["rim_base"]) * 1e3 - c, axis=1).max() + 30.0
    p, nm, lb, _ = raycast_views(*scene_triangles(scene), center_mm=c, normal=gt["wound_normal_base"],
                                 radius_mm=radius, spacing_mm=spacing_mm, tilt_deg=tilt_deg)
    P, N, T, W = voxel_fuse(p, nm, lb >= 1, lb, 1.0, np.random.default_rng(seed))
    truth = {k: v for k, v in gt.items() if k != "rim_base"}
    return P * 1e-3, N, T, W, truth


SHAPES = {"spherical_cap": spherical_cap_dent, "ellipsoidal_bowl_cylinder": ellipsoidal_bowl_on_cylinder,
          "flat_patch": flat_patch}
