"""``ScanFrame`` (what a scanner driver delivers) → ``ViewData`` (what the NBV engine works on).

Keeps the valid pixels in row-major order with their (row, col) in the scan grid, so every model
point can be traced back to the pixel that measured it (DPlanes cluster edge points in image
coordinates), marks depth-discontinuity edges on the organised grid before it is flattened, and
fills normals the device did not deliver.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d
from numpy.typing import NDArray
from pydantic import Field

from woundscan.core.config import StrictModel
from woundscan.core.transforms import check_T
from woundscan.core.types import ScanFrame
from woundscan.nbv.classify import ClassifyConfig, depth_edges
from woundscan.nbv.types import ViewData

UNKNOWN_LABEL = -1


class ConvertConfig(StrictModel):
    """How a scan becomes a view."""

    min_confidence: float = Field(0.0, ge=0.0, description="pixels with lower device confidence are dropped")
    stride: int = Field(1, ge=1, le=8, description="use every n-th row and column (full-res scans are 3.2 Mpx)")
    normal_knn: int = Field(16, ge=4, le=100, description="neighbours for normals the device did not deliver")


def _per_valid(values: NDArray | None, valid: NDArray[np.bool_], grid_rows: NDArray, grid_cols: NDArray,
               shape: tuple[int, int], name: str) -> NDArray | None:
    """Accept either a full grid (H×W[×C]) or one value per valid pixel of the *unstrided* frame."""
    if values is None:
        return None
    v = np.asarray(values)
    if v.shape[:2] == shape:
        return v[grid_rows, grid_cols]
    if v.shape[0] == int(valid.sum()):
        full = np.zeros(shape + v.shape[1:], dtype=v.dtype)
        full[valid] = v
        return full[grid_rows, grid_cols]
    raise ValueError(f"scan_to_view: {name} must be an HxW grid {shape} or one row per valid pixel "
                     f"({int(valid.sum())}), got shape {v.shape}")


def scan_to_view(frame: ScanFrame, index: int, T_base_scanner_prior: NDArray[np.float64], *,
                 colors: NDArray | None = None, labels: NDArray | None = None,
                 cfg: ConvertConfig | None = None, classify_cfg: ClassifyConfig | None = None) -> ViewData:
    """One scan as a view.

    ``T_base_scanner_prior``: the scanner pose from the measured joints and the nominal calibration.
    ``colors`` (0..1 RGB, NaN where the colour camera did not see the point) and ``labels`` (int,
    ``UNKNOWN_LABEL`` where unknown; 0 skin, ≥ 1 wound) are either H×W grids or one entry per valid
    pixel of ``frame`` in row-major order (what ``woundscan.acquisition.station.projection`` returns). Without colours
    the scan's own intensity is used as grey.
    """
    cfg = cfg or ConvertConfig()
    T = check_T(T_base_scanner_prior, "scan_to_view: T_base_scanner_prior")
    h, w = frame.points.shape[:2]
    s = cfg.stride
    valid_full = frame.valid & (frame.confidence >= cfg.min_confidence) if cfg.min_confidence > 0 else frame.valid
    grid = np.where(valid_full[..., None], frame.points, np.nan)[::s, ::s]
    valid = np.isfinite(grid[..., 2])
    gh, gw = valid.shape
    edge_img = depth_edges(grid, frame.intrinsics.fx / s, classify_cfg)
    rows, cols = np.nonzero(valid)
    full_rows, full_cols = rows * s, cols * s

    pts = grid[rows, cols].astype(np.float32)
    nrm = frame.normals[full_rows, full_cols].astype(np.float32)
    bad = ~np.isfinite(nrm).all(axis=1)
    if bad.any() and len(pts) >= cfg.normal_knn:
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts.astype(np.float64)))
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(cfg.normal_knn))
        est = np.asarray(pc.normals, dtype=np.float32)
        nrm[bad] = est[bad]
    elif bad.any():
        nrm[bad] = (0.0, 0.0, -1.0)
    # Normals face the scanner (the surface side it measured); registration and visibility rely on it.
    flip = np.einsum("ij,ij->i", nrm, pts) > 0
    nrm[flip] *= -1.0

    col = _per_valid(colors, frame.valid, full_rows, full_cols, (h, w), "colors")
    grey = frame.intensity[full_rows, full_cols].astype(np.float32)
    if col is None:
        col = np.repeat(grey[:, None], 3, axis=1)
    else:
        col = np.asarray(col, dtype=np.float32).reshape(-1, 3).copy()
        miss = ~np.isfinite(col).all(axis=1)
        col[miss] = grey[miss, None]
    lab = _per_valid(labels, frame.valid, full_rows, full_cols, (h, w), "labels")
    if lab is not None:
        lab = np.asarray(lab, dtype=np.int32).reshape(-1)

    return ViewData(index=int(index), points=pts, normals=nrm,
                    pixels=np.column_stack([rows, cols]).astype(np.int32), grid_shape=(gh, gw),
                    T_base_scanner_prior=T.copy(), colors=col, labels=lab,
                    edge=edge_img[rows, cols], timestamp=float(frame.timestamp))


def labels_from_projection(mask: NDArray[np.bool_], tissue: NDArray[np.integer] | None,
                           visible: NDArray[np.bool_]) -> NDArray[np.int32]:
    """Per-point label from a detection mask and tissue classes: tissue class (≥ 1) inside the mask
    (1 if the class is unknown there), 0 outside, ``UNKNOWN_LABEL`` where the colour camera did not see it."""
    m = np.asarray(mask, dtype=bool)
    out = np.where(m, 1, 0).astype(np.int32)
    if tissue is not None:
        t = np.asarray(tissue).astype(np.int32)
        out = np.where(m & (t >= 1), t, out)
    out[~np.asarray(visible, dtype=bool)] = UNKNOWN_LABEL
    return out
