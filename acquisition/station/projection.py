"""Colour, detection mask and tissue labels onto the scanner's grid (seed 000 §4.2.2, seed 001 §5).

Each valid scan point is moved into the colour camera with the calibrated extrinsics and projected
with its intrinsics. A point is coloured only if it is the surface the colour camera actually sees
there: a z-buffer over the projected scan points (at a coarser grid, since the scan is denser than
the colour image near the wound) rejects points lying behind a nearer surface, e.g. the far wall of
an undermined cavity that the scanner saw but the offset colour camera cannot.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from woundscan.core.transforms import apply
from woundscan.core.types import CameraIntrinsics


@dataclass
class Projection:
    colors: NDArray[np.float32]  # N×3 in 0..1 (NaN where not visible to the colour camera)
    mask: NDArray[np.bool_]  # N, inside the (inflated) detection mask
    tissue: NDArray[np.uint8] | None  # N, tissue label (0 where unknown)
    visible: NDArray[np.bool_]  # N, seen by the colour camera (in image, not occluded)


def project_onto_points(points_scanner: NDArray[np.floating], T_color_scanner: NDArray[np.float64],
                        color_intrinsics: CameraIntrinsics, color: NDArray[np.uint8],
                        mask: NDArray[np.bool_] | None = None, tissue: NDArray[np.uint8] | None = None,
                        zbuffer_cell_px: int = 4, occlusion_tolerance_m: float = 0.003) -> Projection:
    """Colour/mask/tissue for every point (N×3, scanner frame)."""
    p_c = apply(T_color_scanner, np.asarray(points_scanner, dtype=np.float64))
    uv, z = color_intrinsics.project(p_c)
    w, h = color_intrinsics.width, color_intrinsics.height
    with np.errstate(invalid="ignore"):
        inside = (z > 1e-3) & (uv[:, 0] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= h - 1)
    idx = np.flatnonzero(inside)
    visible = np.zeros(len(p_c), dtype=bool)
    if len(idx):
        cell = max(1, int(zbuffer_cell_px))
        cu = (uv[idx, 0] / cell).astype(np.int64)
        cv = (uv[idx, 1] / cell).astype(np.int64)
        gw = w // cell + 1
        flat = cv * gw + cu
        zbuf = np.full((h // cell + 1) * gw, np.inf)
        np.minimum.at(zbuf, flat, z[idx])
        visible[idx] = z[idx] <= zbuf[flat] + occlusion_tolerance_m

    n = len(p_c)
    colors = np.full((n, 3), np.nan, dtype=np.float32)
    out_mask = np.zeros(n, dtype=bool)
    out_tissue = np.zeros(n, dtype=np.uint8) if tissue is not None else None
    vi = np.flatnonzero(visible)
    if len(vi):
        # cv2.remap takes maps of < 32767 rows/cols: lay the samples out as a W-wide image
        m, width = len(vi), 1024
        rows = -(-m // width)
        map_x = np.zeros(rows * width, np.float32)
        map_y = np.zeros(rows * width, np.float32)
        map_x[:m] = uv[vi, 0]
        map_y[:m] = uv[vi, 1]
        # bilinear for colour; nearest for label images so classes are never blended
        sampled = cv2.remap(color, map_x.reshape(rows, width), map_y.reshape(rows, width), cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_REPLICATE)
        colors[vi] = sampled.reshape(-1, 3)[:m].astype(np.float32) / 255.0
        ui = np.rint(uv[vi, 0]).astype(np.int64).clip(0, w - 1)
        vj = np.rint(uv[vi, 1]).astype(np.int64).clip(0, h - 1)
        if mask is not None:
            out_mask[vi] = np.asarray(mask, dtype=bool)[vj, ui]
        if tissue is not None:
            out_tissue[vi] = np.asarray(tissue, dtype=np.uint8)[vj, ui]
    return Projection(colors, out_mask, out_tissue, visible)
