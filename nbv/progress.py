"""A truth-free progress figure that rises as the wound fills (issue 18.5).

The old live figure, the share of model points with a dense neighbourhood, *falls* as views add
sparse wall points (91.8 → 87.4 % over a scan whose true coverage rose). This one asks the surface
rule's question instead: of the wound's predicted surface (``woundscan.nbv.surface_gain``: the model
triangulated as a height field, holes bridged by gap triangles), how much has no measured point
within the coverage radius? ``1 − missing wound area / predicted wound area``. A view that fills a
hole removes missing area and the figure rises; new wall points add area that is measured.

The wound is the model's labelled points (the detector's inflated mask projected onto each view,
label ≥ 1): a triangle or a missing sample belongs to it when its nearest model point does.

Pure, synchronous, no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from woundscan.nbv.surface_gain import SurfaceGainConfig, predicted_gaps


@dataclass(frozen=True)
class WoundProgress:
    fraction: float  # 1 − missing / predicted wound area, 0..1
    wound_area_m2: float  # predicted wound surface (measured + bridged)
    missing_area_m2: float

    def as_dict(self) -> dict[str, float]:
        return {"fraction": self.fraction, "wound_area_mm2": self.wound_area_m2 * 1e6,
                "missing_area_mm2": self.missing_area_m2 * 1e6}


def wound_progress(points: NDArray, normals: NDArray, labels: NDArray, axis: NDArray,
                   config: SurfaceGainConfig | None = None) -> WoundProgress | None:
    """The figure for a model (base frame, points in the volume of interest, their labels and the
    wound normal ``axis``); None when the model holds no wound point yet."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    lab = np.asarray(labels).reshape(-1)
    wound_pt = lab >= 1
    if len(p) < 3 or not wound_pt.any():
        return None
    cfg = config or SurfaceGainConfig()
    gaps = predicted_gaps(p, normals, axis, cfg)
    if len(gaps.mesh_triangles) == 0:
        return None
    tree = cKDTree(p)
    V, T = gaps.mesh_vertices, gaps.mesh_triangles
    centroid = V[T].mean(axis=1)
    area = 0.5 * np.linalg.norm(np.cross(V[T[:, 1]] - V[T[:, 0]], V[T[:, 2]] - V[T[:, 0]]), axis=1)
    _, i = tree.query(centroid, k=1)
    wound_tri = wound_pt[i]
    total = float(area[wound_tri].sum())
    if total <= 0:
        return None
    missing = 0.0
    if len(gaps.points):
        _, j = tree.query(gaps.points, k=1)
        per_sample_m2 = gaps.weights * cfg.sample_spacing_m ** 2
        missing = float(per_sample_m2[wound_pt[j]].sum())
    return WoundProgress(float(np.clip(1.0 - missing / total, 0.0, 1.0)), total, missing)
