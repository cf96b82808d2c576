"""Device-native PhoXi output → ``ScanFrame``. Every PhoXi backend (GigE Vision, phoxi-api, the
simulator) goes through this one function, so unit conversion and invalid-pixel handling are
written once.

PhoXi conventions (PhoXi Control / GenTL "CalibratedABC_Grid"): point cloud and depth map are
float32 millimetres in the camera's optical frame; an unmeasured pixel is (0, 0, 0); the normal
map is float32 unit vectors, (0, 0, 0) where unmeasured; the confidence map is float32; the
texture is float32 intensity (sensor units, roughly 0..4095 at default exposure).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from woundscan.core.errors import BadFrame
from woundscan.core.types import (PHOXI_M_BASELINE_M, PHOXI_M_BEST_STANDOFF_M, PHOXI_M_FULL, PHOXI_M_HALF,
                                  PHOXI_M_PROJECTOR_IN_SCANNER_M, PHOXI_M_RANGE_M, CameraIntrinsics, ScanFrame)

# The PhoXi M's published facts live in the base layer (woundscan.core.types), where the planner and
# the nominal calibration read them too; re-exported here for the PhoXi backends.
__all__ = ["PHOXI_M_BASELINE_M", "PHOXI_M_BEST_STANDOFF_M", "PHOXI_M_FULL", "PHOXI_M_HALF",
           "PHOXI_M_PROJECTOR_IN_SCANNER_M", "PHOXI_M_RANGE_M", "TEXTURE_FULL_SCALE", "PhoxiNativeFrame",
           "native_to_scanframe", "scanframe_to_native"]

TEXTURE_FULL_SCALE = 4095.0


@dataclass
class PhoxiNativeFrame:
    """A frame exactly as a PhoXi delivers it (see module docstring for units)."""

    point_cloud_mm: NDArray[np.float32]  # H×W×3
    normal_map: NDArray[np.float32]  # H×W×3
    confidence_map: NDArray[np.float32]  # H×W
    texture: NDArray[np.float32]  # H×W
    depth_map_mm: NDArray[np.float32] | None = None  # H×W (optional: derivable from the cloud)
    frame_index: int = 0
    timestamp: float = 0.0


def native_to_scanframe(native: PhoxiNativeFrame, intrinsics: CameraIntrinsics, device: str = "phoxi") -> ScanFrame:
    pc = np.asarray(native.point_cloud_mm)
    if pc.ndim != 3 or pc.shape[2] != 3:
        raise BadFrame(device, "convert", f"point cloud must be HxWx3, got shape {pc.shape}")
    h, w = pc.shape[:2]
    if (w, h) != (intrinsics.width, intrinsics.height):
        raise BadFrame(device, "convert",
                       f"frame is {w}x{h} but the calibration is for {intrinsics.width}x{intrinsics.height}")
    for name, arr, shape in (("normal map", native.normal_map, (h, w, 3)),
                             ("confidence map", native.confidence_map, (h, w)),
                             ("texture", native.texture, (h, w))):
        if np.asarray(arr).shape != shape:
            raise BadFrame(device, "convert", f"{name} must be {shape}, got {np.asarray(arr).shape}")

    # A full PhoXi M frame is 3.2 M pixels: every pass over it costs ~10 ms here, so the work is
    # done in place, with as few passes and temporaries as possible (no np.linalg.norm, which
    # allocates several H×W×3 arrays). The result is the same as the straightforward version.
    pc32 = pc if pc.dtype == np.float32 else pc.astype(np.float32)
    z = pc32[..., 2]
    invalid = ~(z > 0.0)  # NaN z is invalid too
    invalid |= ~np.isfinite(pc32[..., 0]) | ~np.isfinite(pc32[..., 1]) | ~np.isfinite(z)
    points = np.multiply(pc32, np.float32(0.001))
    np.copyto(points, np.float32(np.nan), where=invalid[..., None])

    normals = np.array(native.normal_map, dtype=np.float32, copy=True)
    n2 = np.einsum("ijk,ijk->ij", normals, normals)
    bad_n = invalid | ~(n2 >= 1e-12)  # also catches NaN / inf
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        inv = np.sqrt(n2, out=n2)
        np.divide(np.float32(1.0), inv, out=inv)
        normals *= inv[..., None]
    np.copyto(normals, np.float32(np.nan), where=bad_n[..., None])

    conf = np.array(native.confidence_map, dtype=np.float32, copy=True)
    np.copyto(conf, np.float32(0.0), where=invalid | ~np.isfinite(conf))
    tex = np.asarray(native.texture, dtype=np.float32)
    intensity = np.multiply(tex, np.float32(1.0 / TEXTURE_FULL_SCALE))
    np.nan_to_num(intensity, copy=False, nan=0.0)
    np.clip(intensity, 0.0, 1.0, out=intensity)
    return ScanFrame(points=points, normals=normals, intensity=intensity, confidence=conf,
                     timestamp=float(native.timestamp), frame_id=int(native.frame_index),
                     intrinsics=intrinsics, device=device)


def scanframe_to_native(frame: ScanFrame) -> PhoxiNativeFrame:
    """The inverse, used by the simulator and by test doubles that replay frames as a device would."""
    valid = frame.valid
    pc = np.where(valid[..., None], frame.points * 1000.0, 0.0).astype(np.float32)
    nm = np.where(valid[..., None] & np.isfinite(frame.normals), frame.normals, 0.0).astype(np.float32)
    depth = pc[..., 2].copy()
    return PhoxiNativeFrame(point_cloud_mm=pc, normal_map=nm,
                            confidence_map=np.where(valid, frame.confidence, 0.0).astype(np.float32),
                            texture=(frame.intensity * TEXTURE_FULL_SCALE).astype(np.float32),
                            depth_map_mm=depth, frame_index=frame.frame_id, timestamp=frame.timestamp)
