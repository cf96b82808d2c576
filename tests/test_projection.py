"""Colour and masks onto the scan: the right pixels, occlusion by nearer surface, large point counts."""

import numpy as np

from woundscan.acquisition.station.projection import project_onto_points
from woundscan.core.transforms import make_T
from woundscan.core.types import CameraIntrinsics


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


def _wound_seen_from(world, T_base_cam, intr, dirs_cam=None):
    """Ground truth: is the surface each ray of a camera hits wound tissue? (per pixel, or per
    given 3×N direction)"""
    if dirs_cam is None:
        u, v = np.meshgrid(np.arange(intr.width), np.arange(intr.height))
        dirs_cam = np.stack([(u.ravel() - intr.cx) / intr.fx, (v.ravel() - intr.cy) / intr.fy,
                             np.ones(u.size)])
    d = (dirs_cam / np.linalg.norm(dirs_cam, axis=0)).astype(np.float32)
    hits = world.hits_from(T_base_cam, d)
    wound = np.zeros(d.shape[1], bool)
    wound[hits.index] = world.triangle_labels[hits.triangle] > 0
    return wound


def test_a_known_colour_camera_misregistration_moves_the_projected_wound_mask_by_that_much():
    """On the simulated bench (seed 000 §4.2.2, seed 001 §5): the true wound mask of the vision
    module's image, projected onto a PhoXi scan with the *nominal* extrinsics, lands on the wound
    when the calibration is right, and is displaced by the injected error when it is not."""
    from woundscan.mocks.phantoms import resolve_scene
    from woundscan.mocks.phoxi_sim import PhoxiSim, PhoxiSimConfig
    from woundscan.mocks.vision_sim import VISION_COLOR_1280x720
    from woundscan.mocks.world import SimErrorConfig, make_world
    from woundscan.drivers.phoxi.convert import native_to_scanframe
    from woundscan.core.transforms import inv
    from woundscan.core.types import default_calibration

    scene = resolve_scene("seymour-stage3", 0)
    nominal = default_calibration()
    T_color_scanner_nominal = inv(nominal.T_flange_color) @ nominal.T_flange_scanner
    results = {}
    for shift_m in (0.0, 0.006):
        world = make_world(scene, SimErrorConfig.none(), seed=0, calib_nominal=nominal)
        # the injected misregistration: the colour camera really sits shift_m along its own x
        world.calib_true.T_flange_color = world.calib_true.T_flange_color @ make_T(None, (shift_m, 0.0, 0.0))
        T_scan = world.scanner_pose_looking_at(scene.start_look_at, 0.62)
        world.set_T_base_flange(world.flange_for_scanner_pose(T_scan, nominal=False))
        pose = world.snapshot()
        phoxi = PhoxiSim(world, PhoxiSimConfig(resolution="half"), seed=0)
        frame = native_to_scanframe(phoxi.render(pose), phoxi.intrinsics)
        pts = frame.points[frame.valid].astype(np.float64)  # scanner frame
        truth = _wound_seen_from(world, pose.T_base_scanner, None, pts.T)
        image_mask = _wound_seen_from(world, pose.T_base_color, VISION_COLOR_1280x720).reshape(
            VISION_COLOR_1280x720.height, VISION_COLOR_1280x720.width)
        color = np.zeros((*image_mask.shape, 3), np.uint8)
        p = project_onto_points(pts, T_color_scanner_nominal, VISION_COLOR_1280x720, color, image_mask)
        projected = p.mask & p.visible
        f1 = 2 * (truth & projected).sum() / (truth.sum() + projected.sum())
        P = (pose.T_base_scanner[:3, :3] @ pts.T).T + pose.T_base_scanner[:3, 3]
        shift = P[projected].mean(axis=0) - P[truth].mean(axis=0)
        results[shift_m] = (f1, shift)
        print(f"injected {shift_m * 1000:.0f} mm: mask F1 {f1:.3f}, centroid moved {np.linalg.norm(shift) * 1000:.2f} mm")
    f1_ok, shift_ok = results[0.0]
    f1_bad, shift_bad = results[0.006]
    assert f1_ok > 0.95 and np.linalg.norm(shift_ok) < 0.5e-3
    assert 4e-3 < np.linalg.norm(shift_bad) < 8e-3  # the 6 mm error, seen on the skin
    cam_x_base = (world.snapshot().T_base_color[:3, 0])
    assert abs(np.dot(shift_bad, cam_x_base)) / np.linalg.norm(shift_bad) > 0.8  # along the injected axis
    assert f1_bad < f1_ok - 0.03
