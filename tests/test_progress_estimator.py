"""The progress figure's parts on synthetic models (``woundscan.nbv.progress``): what counts as the
wound, what counts as missing, and that filling a hole raises it. The bench check is
``tests/test_progress_bench.py``."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from woundscan.nbv.progress import WOUND_MARGIN_M, measured_beside, wound_points, wound_progress

AXIS = np.array([0.0, 0.0, 1.0])


def flat_model(hole_radius_m: float = 0.0, labelled_radius_m: float = 0.025):
    """A 1 mm grid over 80 × 80 mm at z = 0, labelled wound (1) within ``labelled_radius_m`` of the
    centre (a wound and the ring the detector mask's dilation adds), skin (0) outside; no points
    within ``hole_radius_m`` (a glossy dropout)."""
    g = np.arange(-0.040, 0.0401, 0.001)
    x, y = np.meshgrid(g, g)
    p = np.column_stack([x.ravel(), y.ravel(), np.zeros(x.size)])
    r = np.hypot(p[:, 0], p[:, 1])
    keep = r >= hole_radius_m
    p, r = p[keep], r[keep]
    labels = np.where(r <= labelled_radius_m, 1, 0)
    return p, np.tile(AXIS, (len(p), 1)), labels


def test_the_ring_of_labelled_skin_is_not_the_wound():
    p, _, labels = flat_model()
    core = wound_points(p, labels)
    r = np.hypot(p[core, 0], p[core, 1])
    # labelled points at least the margin inside the labelled region's edge
    assert r.max() <= 0.025 - WOUND_MARGIN_M + 0.0011
    assert core.sum() > 0.9 * np.pi * (0.025 - WOUND_MARGIN_M) ** 2 / 1e-6
    # nothing labelled skin: every labelled point is the wound's
    assert wound_points(p, np.ones(len(p), int)).all()
    # a region too narrow for the margin keeps its labelled points rather than none
    narrow = flat_model(labelled_radius_m=0.004)[2]
    assert (wound_points(p, narrow) == (narrow >= 1)).all()


def test_a_hole_in_the_wound_is_missing_and_filling_it_raises_the_figure():
    full = wound_progress(*flat_model(), AXIS)
    holed = wound_progress(*flat_model(hole_radius_m=0.006), AXIS)
    assert full is not None and holed is not None
    assert full.fraction > 0.99 and full.missing_area_m2 < 1e-6
    # the wound is the disc inside the ring (16 mm radius), not the labelled 25 mm one
    assert abs(full.wound_area_m2 - np.pi * (0.025 - WOUND_MARGIN_M) ** 2) < 0.1 * full.wound_area_m2
    # a 6 mm hole: what lies more than 1 mm from its edge is missing (π·5² ≈ 79 mm²)
    assert 50e-6 < holed.missing_area_m2 < 110e-6
    assert holed.fraction < full.fraction - 0.05


def test_no_wound_label_no_figure():
    p, n, labels = flat_model()
    assert wound_progress(p, n, np.zeros_like(labels), AXIS) is None


def test_a_bridge_over_measured_surface_is_not_missing():
    pts = np.array([[0.0005, 0.0, 0.0012],  # 0.5 mm across, 1.2 mm along the normal: the surface is measured
                    [0.0, 0.0, 0.0030],  # straight along the normal, but too far
                    [0.0015, 0.0, 0.0]])  # beside the sample, beyond the radius
    tree = cKDTree(pts)
    n = np.array([[0.0, 0.0, 1.0]])
    assert measured_beside(pts, tree, np.zeros((1, 3)), n, 0.001).tolist() == [True]
    assert measured_beside(pts[1:], cKDTree(pts[1:]), np.zeros((1, 3)), n, 0.001).tolist() == [False]
    assert measured_beside(pts, tree, np.zeros((0, 3)), np.zeros((0, 3)), 0.001).shape == (0,)
