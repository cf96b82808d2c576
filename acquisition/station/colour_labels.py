"""The detector's *tight* mask and tissue classes onto the fused cloud (bundle format 2).

The model fuses one label per point, from the inflated mask (the planner wants the wound's
surroundings too). The analysis needs the wound's own edge: every fused point is projected into
each accepted view's colour image (with that view's registered pose, and the z-buffer of
``project_onto_points`` over the fused points themselves, so a point hidden from a view's colour
camera takes no vote from it), and the views vote (seed 001 §6, "visual data projection").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from woundscan.acquisition.station.projection import project_onto_points
from woundscan.core.transforms import apply, inv
from woundscan.core.types import CameraIntrinsics

UNSEEN = -1
N_CLASSES = 4  # 0 skin/background, 1 granulation, 2 fibrin, 3 necrosis


@dataclass
class ColourView:
    """What one view contributes: its registered pose, the colour camera and the masks."""

    T_base_scanner: NDArray[np.float64]
    T_color_scanner: NDArray[np.float64]
    intrinsics: CameraIntrinsics
    mask_tight: NDArray[np.bool_] | None  # colour grid; None = the detector found nothing in this view
    tissue: NDArray[np.uint8] | None


def fuse_colour_labels(points_base: NDArray[np.floating], views: list[ColourView]
                       ) -> tuple[NDArray[np.int32], NDArray[np.int32]]:
    """Per point: ``label_tight`` (tissue class ≥ 1 inside the tight mask by majority of the views
    that saw it — 1 where the class is unknown —, 0 outside, −1 seen by no colour camera whose
    detector found the wound) and ``tissue`` (majority class of the views that saw it, −1 none)."""
    p = np.asarray(points_base, dtype=np.float64)
    n = len(p)
    seen = np.zeros(n, np.int32)
    wound = np.zeros(n, np.int32)
    votes = np.zeros((n, N_CLASSES), np.int32)
    tissue_seen = np.zeros(n, np.int32)
    dummy = np.zeros((1, 1, 3), np.uint8)  # colour is not needed here, only visibility and the label images
    for v in views:
        if n == 0:
            break
        if v.mask_tight is None and v.tissue is None:
            continue
        h, w = v.intrinsics.height, v.intrinsics.width
        mask = v.mask_tight if v.mask_tight is not None else np.zeros((h, w), bool)
        proj = project_onto_points(apply(inv(v.T_base_scanner), p), v.T_color_scanner, v.intrinsics, dummy,
                                   mask, v.tissue)
        vis = proj.visible
        if v.mask_tight is not None:  # a view whose detector found nothing is no evidence of skin
            seen += vis
            wound += proj.mask & vis
        if proj.tissue is not None:
            t = np.clip(proj.tissue.astype(np.int64), 0, N_CLASSES - 1)
            idx = np.flatnonzero(vis)
            np.add.at(votes, (idx, t[idx]), 1)
            tissue_seen += vis
    tissue = np.where(tissue_seen > 0, np.argmax(votes, axis=1), UNSEEN).astype(np.int32)
    in_wound = 2 * wound > seen
    wound_class = np.argmax(votes[:, 1:], axis=1) + 1
    wound_class = np.where(votes[:, 1:].max(axis=1) > 0, wound_class, 1)
    label = np.where(seen == 0, UNSEEN, np.where(in_wound, wound_class, 0)).astype(np.int32)
    return label, tissue
