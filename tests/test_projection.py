"""Colour and masks onto the scan: the right pixels, occlusion by nearer surface, large point counts."""

import numpy as np

from acquisition.projection import project_onto_points
from drivers.transforms import make_T
from drivers.types import CameraIntrinsics


def test_projects_colour_and_mask_and_rejects_occluded_points():
    intr = CameraIntrinsics(640, 480, 500.0, 500.0, 319.5, 239.5)
    color = np.zeros((480, 640, 3), np.uint8)
    color[:, :320] = (255, 0, 0)  # left half red
    color[:, 320:] = (0, 0, 255)  # right half blue
    mask = np.zeros((480, 640), bool)
    mask[200:280, 280:360] = True
    # a 200k-point grid (more rows than cv2.remap accepts in one column) on a plane at 0.6 m ...
    xs, ys = np.meshgrid(np.linspace(-0.2, 0.2, 500), np.linspace(-0.15, 0.15, 400))
    pts = np.column_stack([xs.ravel(), ys.ravel(), np.full(xs.size, 0.6)])
    # ... and two points hidden behind it from the camera's view
    hidden = np.array([[0.1, 0.0, 0.9], [-0.1, 0.0, 0.9]])
    p = project_onto_points(np.vstack([pts, hidden]), make_T(), intr, color, mask)
    assert p.visible[:-2].mean() > 0.99 and not p.visible[-2:].any()
    left = pts[:, 0] < -0.01
    right = pts[:, 0] > 0.01
    np.testing.assert_allclose(np.nanmean(p.colors[:-2][left], axis=0), (1, 0, 0), atol=0.02)
    np.testing.assert_allclose(np.nanmean(p.colors[:-2][right], axis=0), (0, 0, 1), atol=0.02)
    u = 500 * pts[:, 0] / 0.6 + 319.5
    v = 500 * pts[:, 1] / 0.6 + 239.5
    inside = (u > 281) & (u < 358) & (v > 201) & (v < 278)
    assert p.mask[:-2][inside].all() and not p.mask[:-2][(u < 270) | (u > 370)].any()
    assert np.isnan(p.colors[-2:]).all()
