"""Locate the detected wound in 3D from the vision module's depth (seed 001 §3: wound centre, initial
recording pose perpendicular to the skin) and derive the volume of interest.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d
from numpy.typing import NDArray

from woundscan.core.errors import WoundscanError
from woundscan.core.transforms import apply
from woundscan.core.types import RgbdFrame
from woundscan.nbv.types import Box


class LocalizationError(WoundscanError):
    """The wound was detected in colour but could not be placed in 3D (no depth on or around it)."""


@dataclass
class WoundLocation:
    center_base: NDArray[np.float64]
    normal_base: NDArray[np.float64]  # unit, pointing out of the skin (towards the camera)
    voi: Box
    wound_points_base: NDArray[np.float64]
    skin_points_base: NDArray[np.float64]
    extent_m: float  # largest in-plane extent of the wound opening


def depth_points_in_color(frame: RgbdFrame, T_color_depth: NDArray[np.float64]
                          ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Back-project every valid depth pixel; returns (N×3 points in the colour frame, N×2 colour pixels)."""
    di = frame.depth_intrinsics
    z = frame.depth_m()
    rays = di.pixel_rays()
    # pixel_rays are unit vectors; depth is the z coordinate, so scale by z / ray_z
    valid = np.isfinite(z)
    r = rays[valid]
    p_d = r * (z[valid] / r[:, 2])[:, None]
    p_c = apply(T_color_depth, p_d)
    uv, _ = frame.color_intrinsics.project(p_c)
    return p_c, uv


def locate_wound(frame: RgbdFrame, mask: NDArray[np.bool_], T_base_color: NDArray[np.float64],
                 T_color_depth: NDArray[np.float64], voi_margin_m: float = 0.03,
                 voi_depth_m: float = 0.06, ring_px: int = 40, seed: int = 0) -> WoundLocation:
    p_c, uv = depth_points_in_color(frame, T_color_depth)
    ci = frame.color_intrinsics
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < ci.width) & (uv[:, 1] >= 0) & (uv[:, 1] < ci.height)
    p_c, uv = p_c[inside], uv[inside]
    ui, vi = uv[:, 0].astype(int), uv[:, 1].astype(int)
    m = np.asarray(mask, dtype=np.uint8)
    ring = cv2.dilate(m, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * ring_px + 1, 2 * ring_px + 1))) > 0
    in_wound = m[vi, ui] > 0
    in_ring = ring[vi, ui] & ~in_wound
    # a 14 mm ulcer seen from 0.6 m covers only ~50 pixels of the 480×270 depth image
    if in_wound.sum() < 5:
        raise LocalizationError(f"only {int(in_wound.sum())} depth pixels fall on the detected wound; "
                                "is the wound within the depth camera's range (0.2–3 m)?")
    if in_ring.sum() < 30:
        raise LocalizationError("no depth on the skin around the wound, cannot estimate the skin normal")
    wound_b = apply(T_base_color, p_c[in_wound])
    skin_b = apply(T_base_color, p_c[in_ring])

    # The skin plane around the wound (not the wound bed) gives the recording direction; RANSAC
    # keeps a neighbouring lesion or the bed edge from tilting it.
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(skin_b))
    o3d.utility.random.seed(seed)
    plane, inliers = pcd.segment_plane(distance_threshold=0.004, ransac_n=3, num_iterations=500)
    n = np.asarray(plane[:3], dtype=np.float64)
    n /= np.linalg.norm(n)
    cam = T_base_color[:3, 3]
    if np.dot(cam - skin_b[inliers].mean(axis=0), n) < 0:
        n = -n
    # Centre: the wound's footprint on the skin plane (the rim centre), not the bed's depth.
    c = np.median(wound_b, axis=0)
    c = c - np.dot(c - skin_b[inliers].mean(axis=0), n) * n
    rel = wound_b - c
    inplane = rel - np.outer(rel @ n, n)
    extent = float(2 * np.percentile(np.linalg.norm(inplane, axis=1), 98))
    lo = np.minimum(wound_b.min(axis=0), c - n * voi_depth_m) - voi_margin_m
    hi = np.maximum(wound_b.max(axis=0), c + n * 0.01) + voi_margin_m
    return WoundLocation(c, n, Box(lo, hi), wound_b, skin_b, extent)
