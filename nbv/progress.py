"""A truth-free progress figure that rises as the wound fills (issue 18.5).

The old live figure, the share of model points with a dense neighbourhood, *falls* as views add
sparse wall points (91.8 → 87.4 % over a scan whose true coverage rose). This one asks the surface
rule's question instead: of the wound's predicted surface (``woundscan.nbv.surface_gain``: the model
triangulated as a height field, holes bridged by gap triangles), how much has no measured point
within the coverage radius? ``1 − missing wound area / predicted wound area``. A view that fills a
hole removes missing area and the figure rises; new wall points add area that is measured.

The wound is the model's labelled points (the detector's mask projected onto each view, label ≥ 1)
less the ring the mask's dilation adds: the station dilates the mask by ``scan.mask_inflate_px``
(25 px) before projecting it, so the labelled region is the wound plus a ring of skin 25 px wide in
the colour image — 12–18 mm at the bench's colour-camera distances (0.63–0.92 m, fx ≈ 1300 px),
7.7 mm at the closest standoff the planner proposes (0.40 m). That skin is flat and measured by
every view; counted as wound it doubled or tripled the predicted wound area (seymour-stage3:
8500 mm² for a 4100 mm² wound surface; a 630 mm² leg crater: 3300 for 1030) and held the figure
near 90 % whatever the views did. A wound point is a labelled one at least ``WOUND_MARGIN_M`` (9 mm)
from the nearest point labelled skin (0): on both bench wounds every point of the true wound was
at least 9.4 mm from one. A model with no such point keeps every labelled point. A triangle or a
missing sample belongs to the wound when its nearest model point does.

A bridge is a chord: across a sampled steep wall or a curved floor it passes more than the coverage
radius from every point although the surface under it is measured. A missing sample with a model
point within the radius across its triangle's normal and ``BRIDGE_DEPTH_M`` along it is therefore
not missing (``measured_beside``); after the last view of a seymour-stage3 scan these were an
eighth of the missing area (1.7 points of the figure), where the truth had filled.

Measured on the bench (``tests/test_progress_bench.py``, seed 1, two runs each; progress / true
coverage@1 mm after each view, the true one rebuilt from the bundle's views):

* seymour-stage3: 81.7/66.4 83.2/74.7 82.5/82.5 83.6/85.7 87.6/90.2 87.7/91.1, bench 90.3;
  81.0/67.9 82.9/74.8 83.2/80.4 84.2/85.0 85.5/86.9 87.7/90.5, bench 90.0
* a leg crater (not a built-in phantom): 87.6/70.2 87.4/77.7 88.3/79.5 90.0/86.7, bench 85.9;
  86.8/68.4 87.4/76.5 93.0/89.6 94.2/92.7, bench 91.8

Over the whole labelled region (the first version) the figure ended 5.8 points above the truth on
the crater; with the ring left out but no ``measured_beside``, 5.4 below it on a stage-3 run that
fell 2.4 points in one view.

Limits. Early in a scan it reads high (81–88 % after the first view where 66–70 % of the true surface has a point
within 1 mm): a bridge over a hidden wall is smaller than the wall, and what the height field cannot
hold (an undermining's roof, a vertical wall) is not predicted at all. Not in the test, and not
within 5 points: seymour-dehisced (84° walls) 61.4/43.7 69.9/60.1 80.9/72.8 89.9/82.1 89.7/82.3,
bench 81.4 — it rises with the truth but ends 8 points high; vinnie-neuropathic (7 mm radius,
vertical walls) 97 and 99.6 % after views 3–4 where the truth was 88.5 % (views 1–2: no wound
detected, no figure). A model misplaced by more than the radius is beyond any truth-free figure: a
dehisced run whose in-scan hand-eye estimate was refused (RMS 1.15 mm) ended at 87.8 % against a
coverage@1 mm of 35 %.

Pure, synchronous, no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from woundscan.nbv.surface_gain import SurfaceGainConfig, predicted_gaps

WOUND_MARGIN_M = 0.009  # the mask dilation's ring of skin left out (see the module docstring)
BRIDGE_DEPTH_M = 0.0015  # a bridge sample with a model point this far along its normal (and 1 mm across) is measured
_BRIDGE_NEIGHBOURS = 16


@dataclass(frozen=True)
class WoundProgress:
    fraction: float  # 1 − missing / predicted wound area, 0..1
    wound_area_m2: float  # predicted wound surface (measured + bridged)
    missing_area_m2: float

    def as_dict(self) -> dict[str, float]:
        return {"fraction": self.fraction, "wound_area_mm2": self.wound_area_m2 * 1e6,
                "missing_area_mm2": self.missing_area_m2 * 1e6}


def wound_points(points: NDArray, labels: NDArray, margin_m: float = WOUND_MARGIN_M) -> NDArray[np.bool_]:
    """Which model points are the wound's: labelled (≥ 1) and at least ``margin_m`` from the nearest
    point labelled skin (0); every labelled point when that leaves none."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    lab = np.asarray(labels).reshape(-1)
    labelled = lab >= 1
    skin = lab == 0
    if margin_m <= 0 or not skin.any() or not labelled.any():
        return labelled
    d, _ = cKDTree(p[skin]).query(p[labelled], k=1, distance_upper_bound=margin_m)
    core = labelled.copy()
    core[labelled] = ~np.isfinite(d)  # no skin point within the margin
    return core if core.any() else labelled


def measured_beside(points: NDArray, tree: cKDTree, samples: NDArray, normals: NDArray, radius_m: float,
                    depth_m: float = BRIDGE_DEPTH_M) -> NDArray[np.bool_]:
    """Which bridge samples have a model point within ``radius_m`` across their triangle's normal and
    ``depth_m`` along it: the surface under a bridge that cuts a corner (a chord across a sampled wall
    or a curved floor) is measured even where the chord passes more than ``radius_m`` from every point."""
    s = np.asarray(samples, dtype=np.float64).reshape(-1, 3)
    if len(s) == 0 or depth_m <= 0:
        return np.zeros(len(s), dtype=bool)
    k = min(_BRIDGE_NEIGHBOURS, len(points))
    d, idx = tree.query(s, k=k, distance_upper_bound=float(np.hypot(radius_m, depth_m)))
    d, idx = d.reshape(len(s), k), idx.reshape(len(s), k)
    found = np.isfinite(d)
    v = np.asarray(points)[np.where(found, idx, 0)] - s[:, None, :]
    h = np.einsum("ijk,ik->ij", v, np.asarray(normals, dtype=np.float64).reshape(-1, 3))
    across2 = np.einsum("ijk,ijk->ij", v, v) - h * h
    return np.any(found & (across2 <= radius_m ** 2) & (np.abs(h) <= depth_m), axis=1)


def wound_progress(points: NDArray, normals: NDArray, labels: NDArray, axis: NDArray,
                   config: SurfaceGainConfig | None = None, margin_m: float = WOUND_MARGIN_M) -> WoundProgress | None:
    """The figure for a model (base frame, points in the volume of interest, their labels and the
    wound normal ``axis``); None when the model holds no wound point yet. ``margin_m``: the ring of
    labelled skin left out (``wound_points``)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    lab = np.asarray(labels).reshape(-1)
    if len(p) < 3 or not (lab >= 1).any():
        return None
    wound_pt = wound_points(p, lab, margin_m)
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
        keep = wound_pt[j] & ~measured_beside(p, tree, gaps.points, gaps.normals, cfg.cover_radius_m)
        missing = float(per_sample_m2[keep].sum())
    return WoundProgress(float(np.clip(1.0 - missing / total, 0.0, 1.0)), total, missing)
