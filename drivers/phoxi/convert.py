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

from drivers.errors import BadFrame
from drivers.types import CameraIntrinsics, ScanFrame

# PhoXi M calibration at full resolution. Photoneo publishes the sensor (2064x1544) and field of
# view; this camera matrix matches the M's ~ 0.72 x 0.55 m view at 650 mm. Real units report their
# own matrix (GenICam "CameraMatrix" / phoxi-api CalibrationSettings) and override this.
PHOXI_M_FULL = CameraIntrinsics(2064, 1544, 1860.0, 1860.0, 1031.5, 771.5)
PHOXI_M_HALF = PHOXI_M_FULL.scaled(1032, 772)
PHOXI_M_RANGE_M = (0.458, 1.118)
PHOXI_M_BEST_STANDOFF_M = 0.650
PHOXI_M_BASELINE_M = 0.350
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

    invalid = ~np.isfinite(pc).all(axis=2) | (pc[..., 2] <= 0.0)
    points = pc.astype(np.float32) * np.float32(0.001)
    points[invalid] = np.nan

    normals = np.asarray(native.normal_map, dtype=np.float32).copy()
    nn = np.linalg.norm(normals, axis=2)
    bad_n = invalid | ~np.isfinite(nn) | (nn < 1e-6)
    with np.errstate(invalid="ignore", divide="ignore"):
        normals /= nn[..., None]
    normals[bad_n] = np.nan

    conf = np.asarray(native.confidence_map, dtype=np.float32).copy()
    conf[invalid | ~np.isfinite(conf)] = 0.0
    tex = np.asarray(native.texture, dtype=np.float32)
    intensity = np.clip(np.nan_to_num(tex, nan=0.0) / TEXTURE_FULL_SCALE, 0.0, 1.0).astype(np.float32)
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

# Projector optical centre in the scanner (camera) optical frame. The projector is toed in so its
# axis crosses the camera axis at the best standoff.
PHOXI_M_PROJECTOR_IN_SCANNER_M = (PHOXI_M_BASELINE_M, 0.0, 0.0)
