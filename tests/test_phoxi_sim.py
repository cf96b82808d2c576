"""PhoXi M simulator physics on simple known geometry, checked against analytic expectations.

Everything runs at 1032×772 except one full-resolution render.
"""

import asyncio
import math
import time

import numpy as np
import pytest
from pydantic import ValidationError

from woundscan.core.errors import DeviceBusy, DeviceDisconnected, DeviceTimeout
from woundscan.drivers.phoxi.convert import PHOXI_M_HALF, PHOXI_M_RANGE_M, native_to_scanframe
from woundscan.core.transforms import apply, inv, look_at, rotate
from woundscan.core.types import default_calibration
from woundscan.mocks.phoxi_sim import PhoxiSim, PhoxiSimConfig, grid_normals
from woundscan.mocks.world import SimErrorConfig, SimWorld, box_part, make_world, plane_part, scene_from_parts

FLOOR_Z = -0.30
# Scanner straight above the floor point (0.45, 0, -0.30), 0.65 m up; its x axis is base −y.
T_BS = look_at((0.45, 0.0, FLOOR_Z + 0.65), (0.45, 0.0, FLOOR_Z), up_hint=(1.0, 0.0, 0.0))
HALF = PhoxiSimConfig(resolution="half", time_scale=0.0)


def world_at(scene, T_base_scanner=T_BS, errors=None):
    """A world whose *true* scanner sits at T_base_scanner (perfect calibration unless errors given)."""
    w = make_world(scene, errors or SimErrorConfig.none(), seed=11, fk=lambda q: np.eye(4))
    w.set_T_base_flange(w.flange_for_scanner_pose(T_base_scanner, nominal=False))
    return w


def plane_facing_scanner(distance_m, tilt_deg=0.0, size=2.0, label=0, color=(200, 170, 150)):
    """A plane through (0, 0, distance) of the scanner frame, tilted about the scanner x axis."""
    a = math.radians(tilt_deg)
    n_s = np.array([0.0, math.sin(a), -math.cos(a)])
    c_s = np.array([0.0, 0.0, distance_m])
    return plane_part(apply(T_BS, c_s), rotate(T_BS, n_s), size, color=color, label=label), c_s, n_s


def render(world, cfg=HALF):
    sim = PhoxiSim(world, cfg)
    return native_to_scanframe(sim.render(), sim.intrinsics), sim


def ray_plane_depth(intr, c_s, n_s):
    """Analytic depth (z) of every pixel's ray hitting the plane (c_s, n_s) in the scanner frame."""
    rays = intr.pixel_rays()
    t = (c_s @ n_s) / (rays @ n_s)
    return rays * t[..., None]


def lit_by_projector(sim, pts_s):
    """Which scanner-frame points ``pts_s`` (…×3) lie inside the projector's frustum (47.5° × 36°)."""
    q = apply(inv(sim.T_scanner_projector), pts_s.reshape(-1, 3))
    th, tv = (math.tan(math.radians(a) / 2) for a in sim.config.projector_fov_deg)
    return ((q[:, 2] > 0) & (np.abs(q[:, 0]) < th * q[:, 2]) & (np.abs(q[:, 1]) < tv * q[:, 2])).reshape(pts_s.shape[:-1])


def facing_plane_lit(sim, distance_m=0.65):
    """Pixels of the plane facing the scanner at ``distance_m`` that the projector lights."""
    return lit_by_projector(sim, ray_plane_depth(sim.intrinsics, np.array([0, 0, distance_m]), np.array([0, 0, -1.0])))


def fit_plane_residual_std(p):
    A = np.c_[p[:, :2], np.ones(len(p))]
    coef, *_ = np.linalg.lstsq(A, p[:, 2], rcond=None)
    return float(np.std(p[:, 2] - A @ coef))


def central(frame, half_px=30):
    h, w = frame.valid.shape
    p = frame.points[h // 2 - half_px:h // 2 + half_px, w // 2 - half_px:w // 2 + half_px].reshape(-1, 3)
    return p[np.isfinite(p[:, 2])].astype(np.float64)


def test_noise_sigma_matches_config_at_650mm_and_grows_quadratically():
    cfg = HALF
    sig = {}
    for d in (0.65, 1.0):
        part, _, _ = plane_facing_scanner(d)
        f, _ = render(world_at(scene_from_parts("p", [part])), cfg)
        p = central(f)
        assert len(p) > 3000
        sig[d] = fit_plane_residual_std(p)
        assert np.mean(p[:, 2]) == pytest.approx(d, abs=2e-4)  # unbiased
    assert sig[0.65] == pytest.approx(cfg.noise_sigma_ref_m, rel=0.2)
    assert sig[1.0] > 1.8 * sig[0.65]
    assert sig[1.0] == pytest.approx(cfg.noise_sigma_ref_m * (1.0 / 0.65) ** 2, rel=0.25)


def test_noise_follows_the_configured_sigma():
    cfg = PhoxiSimConfig(resolution="half", time_scale=0.0, noise_sigma_ref_m=4e-4)
    part, _, _ = plane_facing_scanner(0.65)
    f, _ = render(world_at(scene_from_parts("p", [part])), cfg)
    assert fit_plane_residual_std(central(f)) == pytest.approx(4e-4, rel=0.2)


def test_no_valid_point_outside_the_range_gate():
    # 60° tilt: the plane runs from well inside 0.458 m to beyond 1.118 m across the image
    part, c_s, n_s = plane_facing_scanner(0.75, tilt_deg=60.0, size=4.0)
    w = world_at(scene_from_parts("p", [part]))
    f, sim = render(w)
    truth_z = ray_plane_depth(sim.intrinsics, c_s, n_s)[..., 2]
    truth_z = truth_z[truth_z > 0]
    assert truth_z.min() < PHOXI_M_RANGE_M[0] - 0.02 and truth_z.max() > PHOXI_M_RANGE_M[1] + 0.05
    z = f.points[f.valid][:, 2]
    assert z.min() >= PHOXI_M_RANGE_M[0] and z.max() <= PHOXI_M_RANGE_M[1]
    # and the gate is not tighter than the device's
    assert z.min() < PHOXI_M_RANGE_M[0] + 0.01 and z.max() > PHOXI_M_RANGE_M[1] - 0.02


def _segment_hits_box(p0, p1, lo, hi):
    """Slab test: does the segment p0→p1 (N×3 each) pass through the box [lo, hi]?"""
    d = p1 - p0
    with np.errstate(divide="ignore", invalid="ignore"):
        t0 = (lo - p0) / d
        t1 = (hi - p0) / d
    tmin = np.nanmax(np.minimum(t0, t1), axis=1)
    tmax = np.nanmin(np.maximum(t0, t1), axis=1)
    return (tmax >= np.maximum(tmin, 0.0)) & (tmin <= 1.0)


def test_points_hidden_from_the_projector_behind_a_step_are_absent():
    lo, hi = np.array([0.40, -0.05, FLOOR_Z - 0.01]), np.array([0.50, 0.05, FLOOR_Z + 0.10])
    scene = scene_from_parts("step", [plane_part((0.45, 0.0, FLOOR_Z), (0, 0, 1), 1.5), box_part(lo, hi)])
    w = world_at(scene)
    f, sim = render(w)
    intr = sim.intrinsics
    cam = T_BS[:3, 3]
    proj = apply(T_BS @ sim.T_scanner_projector, np.zeros(3))
    rays_b = rotate(T_BS, intr.pixel_rays().reshape(-1, 3))
    floor_pts = cam + rays_b * ((FLOOR_Z - cam[2]) / rays_b[:, 2])[:, None]
    camera_sees_floor = ~_segment_hits_box(np.broadcast_to(cam, floor_pts.shape), floor_pts, lo, hi)
    # shadow flag, robust to the boundary: the same for the point and its ±2 mm neighbours
    flags = []
    for off in ((0, 0, 0), (0.002, 0, 0), (-0.002, 0, 0), (0, 0.002, 0), (0, -0.002, 0)):
        q = floor_pts + np.array(off)
        flags.append(_segment_hits_box(q, np.broadcast_to(proj, q.shape), lo, hi))
    flags = np.array(flags)
    shadowed = flags.all(axis=0) & camera_sees_floor
    in_pattern = lit_by_projector(sim, apply(inv(T_BS), floor_pts))
    lit = (~flags).all(axis=0) & camera_sees_floor & in_pattern
    shadowed &= in_pattern
    valid = f.valid.reshape(-1)
    assert shadowed.sum() > 2000  # the test geometry really has a visible projector shadow
    assert valid[shadowed].sum() == 0
    assert valid[lit].mean() > 0.95
    # the shadow is on the side away from the projector (scanner +x), as triangulation geometry says
    assert np.mean(floor_pts[shadowed] @ T_BS[:3, 0]) < np.mean(floor_pts[lit] @ T_BS[:3, 0])
    # the camera still sees the shadowed floor: its texture is there, just dark (ambient light only)
    tex = f.intensity.reshape(-1)
    assert np.median(tex[shadowed]) > 0 and np.median(tex[shadowed]) < 0.2 * np.median(tex[lit])


def test_projector_lights_its_documented_angle_not_the_whole_camera_image():
    # Photoneo: projection angle 47.5° × 36.0°, narrower than the camera's 58° × 45°: on a plane at
    # 0.65 m only the pixels inside the pattern's frustum measure, and they nearly all do
    part, _, _ = plane_facing_scanner(0.65, size=2.5)
    f, sim = render(world_at(scene_from_parts("p", [part])))
    lit = facing_plane_lit(sim)
    assert 0.6 < lit.mean() < 0.85  # the pattern misses a good part of the camera image
    assert f.valid[lit].mean() > 0.95 and f.valid[~lit].mean() < 0.002
    # the lit patch's vertical extent through the image centre column: 2·d·tan(18°), d the
    # projector-to-plane distance along its axis
    col = f.points[:, sim.intrinsics.width // 2]
    ys = col[np.isfinite(col[:, 1]), 1]
    d = math.hypot(sim.config.baseline_m, 0.65)
    assert ys.max() - ys.min() == pytest.approx(2 * d * math.tan(math.radians(18.0)), abs=0.01)


def test_valid_share_falls_with_incidence_angle():
    shares = {}
    intr = PHOXI_M_HALF
    cols = np.abs(np.arange(intr.width) - intr.cx) < intr.width / 4
    for tilt in (0.0, 40.0, 70.0):
        part, c_s, n_s = plane_facing_scanner(0.65, tilt_deg=tilt, size=4.0)
        f, sim = render(world_at(scene_from_parts("p", [part])))
        pts = ray_plane_depth(intr, c_s, n_s)
        z = pts[..., 2]
        region = (z > 0.55) & (z < 0.9) & cols[None, :] & lit_by_projector(sim, pts)
        assert region.sum() > 20000
        shares[tilt] = f.valid[region].mean()
    assert shares[0.0] > 0.97
    assert shares[0.0] > shares[40.0] + 0.01
    assert shares[40.0] > shares[70.0] + 0.2


def test_glossy_labels_lose_more_data_and_a_specular_hole_appears_where_physics_puts_it():
    part, _, _ = plane_facing_scanner(0.65, label=1)
    diffuse, _ = render(world_at(scene_from_parts("d", [part])))
    glossy, sim = render(world_at(scene_from_parts("g", [part], glossy_labels=(1,))))
    lit = facing_plane_lit(sim)
    assert diffuse.valid[lit].mean() > 0.95
    assert glossy.valid[lit].mean() < diffuse.valid[lit].mean() - 0.2
    # mirror point on a plane normal to the camera axis: halfway between camera and projector
    intr = sim.intrinsics
    x_spec = sim.config.baseline_m / 2
    u = intr.cx + intr.fx * x_spec / 0.65
    v = intr.cy
    yy, xx = np.mgrid[0:intr.height, 0:intr.width]
    near = (xx - u) ** 2 + (yy - v) ** 2 < 15 ** 2
    far = ((xx - intr.cx + (u - intr.cx)) ** 2 + (yy - v) ** 2) < 15 ** 2  # mirror image of it about the centre
    assert glossy.valid[near].mean() < 0.3
    assert glossy.valid[far].mean() > 0.6
    assert diffuse.valid[near].mean() > 0.95


def test_hand_eye_error_shows_between_nominal_and_true_conversion():
    import open3d as o3d

    # enough structure (slopes facing four ways, a step) to pin all six degrees of freedom
    parts = [plane_part((0.45, 0.0, FLOOR_Z), (0, 0, 1), 1.5),
             box_part((0.42, -0.03, FLOOR_Z - 0.01), (0.48, 0.03, FLOOR_Z + 0.03))]
    for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
        parts.append(plane_part((0.45 + 0.13 * dx, 0.13 * dy, FLOOR_Z + 0.045), (0.7 * dx, 0.7 * dy, 1.0), 0.12))
    scene = scene_from_parts("he", parts)
    errors = SimErrorConfig(hand_eye_translation_m=0.003, hand_eye_rotation_deg=0.5)
    w = make_world(scene, errors, seed=5, fk=lambda q: np.eye(4))
    w.set_T_base_flange(w.flange_for_scanner_pose(T_BS, nominal=True))  # commanded with the nominal model
    sim = PhoxiSim(w, HALF)
    f = native_to_scanframe(sim.render(), sim.intrinsics)
    p_s = f.points[f.valid].astype(np.float64)[::6]
    T_bf = w.T_base_flange_true
    T_true, T_nom = T_bf @ w.calib_true.T_flange_scanner, T_bf @ w.calib_nominal.T_flange_scanner
    p_true, p_nom = apply(T_true, p_s), apply(T_nom, p_s)
    assert np.median(w.distance_to_surface(p_true)) < 2.5e-4  # the sensor really looked from the true pose

    # registering the nominal cloud to the true surface recovers exactly the injected error
    pts, nrms = [], []
    for part in parts:  # the true surface, sampled densely, with its exact normals
        tri = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(part.vertices),
                                        o3d.utility.Vector3iVector(part.triangles))
        tri.compute_triangle_normals()
        sample = tri.sample_points_uniformly(15000, use_triangle_normal=True)
        pts.append(np.asarray(sample.points))
        nrms.append(np.asarray(sample.normals))
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.concatenate(pts)))
    target.normals = o3d.utility.Vector3dVector(np.concatenate(nrms))
    source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p_nom))
    res = o3d.pipelines.registration.registration_icp(
        source, target, 0.01, np.eye(4), o3d.pipelines.registration.TransformationEstimationPointToPlane(),
        o3d.pipelines.registration.ICPConvergenceCriteria(relative_fitness=1e-9, relative_rmse=1e-9,
                                                           max_iteration=100))
    expected = T_true @ inv(T_nom)
    centre = np.array([0.45, 0.0, FLOOR_Z])
    moved_est = apply(res.transformation, centre)
    moved_exp = apply(expected, centre)
    assert np.linalg.norm(moved_exp - centre) > 2e-3  # the error is real at the wound
    assert np.linalg.norm(moved_est - moved_exp) < 5e-4


def test_normals_are_estimated_from_the_noisy_cloud():
    part, _, n_s = plane_facing_scanner(0.7, tilt_deg=40.0, size=3.0)
    f, _ = render(world_at(scene_from_parts("p", [part])))
    m = f.valid
    n = f.normals[m].astype(np.float64)
    p = f.points[m].astype(np.float64)
    assert np.isfinite(n).all()
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-4)
    assert np.all(np.einsum("ij,ij->i", n, p) < 0)  # facing the camera
    ang = np.degrees(np.arccos(np.clip(n @ n_s, -1, 1)))
    assert np.median(ang) < 2.0
    assert np.mean(ang) > 0.05  # not the mesh normal copied through: noise shows


def test_banded_normals_equal_whole_frame_normals():
    parts = [plane_part((0.45, 0.0, FLOOR_Z), (0, 0, 1), 1.5),
             box_part((0.40, -0.06, FLOOR_Z - 0.01), (0.50, 0.06, FLOOR_Z + 0.05))]
    w = world_at(scene_from_parts("b", parts))
    sim = PhoxiSim(w, PhoxiSimConfig(resolution="half", time_scale=0.0, render_threads=3))
    native = sim.render()
    valid = native.depth_map_mm > 0
    whole = grid_normals(native.depth_map_mm, valid, sim.intrinsics, sim.config.normal_window_px,
                         sim.config.normal_depth_jump_m * 1000.0)
    np.testing.assert_allclose(native.normal_map, whole, atol=1e-6)
    assert np.count_nonzero(np.abs(whole[..., 2]) < 0.9) > 500  # the box edges really bend normals


def test_confidence_falls_with_distance_and_incidence_and_texture_follows_albedo():
    conf = {}
    for key, (d, tilt) in {"near": (0.65, 0.0), "far": (1.0, 0.0), "tilted": (0.65, 50.0)}.items():
        part, _, _ = plane_facing_scanner(d, tilt_deg=tilt, size=3.0)
        f, _ = render(world_at(scene_from_parts("p", [part])))
        c = f.confidence
        h, wd = c.shape
        conf[key] = float(np.median(c[h // 2 - 30:h // 2 + 30, wd // 2 - 30:wd // 2 + 30]))
        assert np.all(f.confidence[~f.valid] == 0)
    assert conf["near"] == pytest.approx(1.0, rel=0.1)
    assert conf["far"] < 0.6 * conf["near"]
    assert conf["tilted"] < 0.8 * conf["near"]

    white = plane_part(apply(T_BS, (-0.05, 0, 0.65)), rotate(T_BS, (0, 0, -1)), 0.08, color=(240, 240, 240))
    dark = plane_part(apply(T_BS, (0.05, 0, 0.65)), rotate(T_BS, (0, 0, -1)), 0.08, color=(60, 60, 60))
    f, sim = render(world_at(scene_from_parts("wd", [white, dark])))
    intr = sim.intrinsics
    u_w, u_d = int(intr.cx - intr.fx * 0.05 / 0.65), int(intr.cx + intr.fx * 0.05 / 0.65)
    v = int(intr.cy)
    i_w = np.median(f.intensity[v - 5:v + 5, u_w - 5:u_w + 5])
    i_d = np.median(f.intensity[v - 5:v + 5, u_d - 5:u_d + 5])
    assert i_w > 5 * i_d > 0  # linear light: (240/60) in sRGB is ≈ 18× in albedo


def test_full_resolution_render():
    part, _, _ = plane_facing_scanner(0.65, size=2.5)
    cfg = PhoxiSimConfig(resolution="full", time_scale=0.0)
    f, sim = render(world_at(scene_from_parts("p", [part])), cfg)
    assert f.points.shape == (1544, 2064, 3)
    lit = facing_plane_lit(sim)
    assert f.valid[lit].mean() > 0.95 and f.valid[~lit].mean() < 0.002
    assert fit_plane_residual_std(central(f, 60)) == pytest.approx(cfg.noise_sigma_ref_m, rel=0.2)
    assert sim.last_timing["rays"] == 2064 * 1544


def test_frames_do_not_share_buffers_between_renders():
    part, _, _ = plane_facing_scanner(0.65)
    w = world_at(scene_from_parts("p", [part]))
    sim = PhoxiSim(w, HALF)
    first = sim.render()
    fields = ("point_cloud_mm", "normal_map", "confidence_map", "texture", "depth_map_mm")
    kept = {k: getattr(first, k).copy() for k in fields}
    w.set_T_base_flange(w.flange_for_scanner_pose(look_at((0.40, 0.05, FLOOR_Z + 0.8), (0.45, 0, FLOOR_Z)),
                                                  nominal=False))
    second = sim.render()
    for k in fields:
        np.testing.assert_array_equal(getattr(first, k), kept[k], err_msg=k)
    assert second.frame_index == first.frame_index + 1
    assert np.median(second.depth_map_mm[second.depth_map_mm > 0]) > 700.0 > np.median(kept["depth_map_mm"])


def test_frames_are_reproducible_per_seed_whatever_the_thread_timing():
    part, _, _ = plane_facing_scanner(0.65, tilt_deg=30.0)
    w = world_at(scene_from_parts("p", [part]))
    a = PhoxiSim(w, HALF, seed=3).render().point_cloud_mm
    b = PhoxiSim(w, HALF, seed=3).render().point_cloud_mm
    np.testing.assert_array_equal(a, b)
    one_band = PhoxiSim(w, PhoxiSimConfig(resolution="half", time_scale=0.0, render_threads=1), seed=3).render()
    assert not np.array_equal(one_band.point_cloud_mm, a)  # other bands, other streams ...
    va, vb = a[..., 2] > 0, one_band.point_cloud_mm[..., 2] > 0
    assert abs(va.mean() - vb.mean()) < 0.005  # ... same physics


def test_config_validation():
    with pytest.raises(ValidationError, match="range_min_m"):
        PhoxiSimConfig(range_min_m=1.2, range_max_m=1.0)
    with pytest.raises(ValidationError, match="odd"):
        PhoxiSimConfig(normal_window_px=4)
    with pytest.raises(ValidationError):
        PhoxiSimConfig(resolution="quarter")


# ---- the async device ----------------------------------------------------------------------------------
def _scan_world():
    part, _, _ = plane_facing_scanner(0.65)
    return world_at(scene_from_parts("p", [part]))


async def test_scan_takes_the_configured_duration_and_stamps_capture_time():
    sim = PhoxiSim(_scan_world(), PhoxiSimConfig(resolution="half", scan_duration_s=0.5, time_scale=0.8))
    await sim.connect()
    try:
        t_before = time.time()
        t0 = time.monotonic()
        f1 = await sim.scan(timeout_s=10)
        elapsed = time.monotonic() - t0
        assert elapsed >= 0.4
        assert t_before <= f1.timestamp <= t_before + elapsed
        assert f1.device == "phoxi-sim" and f1.intrinsics == PHOXI_M_HALF
        f2 = await sim.scan(timeout_s=10)
        assert f2.frame_id == f1.frame_id + 1 and f2.timestamp > f1.timestamp
        assert f1.valid[facing_plane_lit(sim)].mean() > 0.95
    finally:
        await sim.close()


async def test_failure_hooks_timeout_disconnect_and_busy():
    sim = PhoxiSim(_scan_world(), PhoxiSimConfig(resolution="half", scan_duration_s=0.3, time_scale=1.0))
    sim.fail_next(1, "disconnect", "connect")
    with pytest.raises(DeviceDisconnected, match="phoxi-sim: connect"):
        await sim.connect()
    assert not sim.connected
    await sim.connect()
    try:
        sim.fail_next(1, "timeout")
        with pytest.raises(DeviceTimeout, match="phoxi-sim: scan: no answer within 0.2 s"):
            await sim.scan(timeout_s=0.2)
        sim.fail_next(1, "disconnect")
        with pytest.raises(DeviceDisconnected, match="phoxi-sim: scan: link lost"):
            await sim.scan(timeout_s=5)
        results = await asyncio.gather(sim.scan(timeout_s=10), sim.scan(timeout_s=10), return_exceptions=True)
        assert sum(isinstance(r, DeviceBusy) for r in results) == 1
        assert sum(getattr(r, "valid", None) is not None for r in results) == 1
        assert sim.failures.pending() == 0
    finally:
        await sim.close()


async def test_scan_renders_the_pose_the_truth_source_reports():
    part, _, _ = plane_facing_scanner(0.65)
    w = make_world(scene_from_parts("p", [part]), SimErrorConfig.none(), seed=1, fk=lambda q: np.eye(4))
    raised = look_at((0.45, 0.0, FLOOR_Z + 1.0), (0.45, 0.0, FLOOR_Z), up_hint=(1.0, 0.0, 0.0))
    calls = []

    async def arm_state():  # what the bench wiring does over gRPC
        calls.append(time.monotonic())
        return raised @ inv(w.calib_true.T_flange_scanner)

    w.set_truth_source(arm_state)
    sim = PhoxiSim(w, HALF)
    async with sim:
        f = await sim.scan(timeout_s=10)
    assert len(calls) == 1
    assert np.median(f.points[f.valid][:, 2]) == pytest.approx(1.0, abs=1e-3)


def test_projector_geometry_matches_the_shared_calibration():
    sim = PhoxiSim(_scan_world(), HALF)
    T = sim.T_scanner_projector
    np.testing.assert_allclose(T[:3, 3], (0.35, 0.0, 0.0))
    # toed in: the projector axis crosses the camera axis at the best standoff
    s = 0.35 / T[0, 2] * -1
    np.testing.assert_allclose(T[:3, 3] + s * T[:3, 2], (0.0, 0.0, 0.65), atol=1e-9)
    assert default_calibration().T_flange_scanner[0, 3] == pytest.approx(-0.175)
    assert isinstance(sim.world, SimWorld)
