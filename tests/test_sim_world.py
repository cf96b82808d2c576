"""The sim world: truth vs nominal calibration, arm placement, truth source, ray casting helpers."""

import asyncio
import math

import numpy as np
import pytest
from pydantic import ValidationError

from woundscan.core.errors import BadFrame, ConfigError, DeviceDisconnected, DeviceError, DeviceTimeout
from woundscan.core.transforms import from_xyz_rpy, inv, look_at, pose_error
from woundscan.core.types import default_calibration
from woundscan.mocks.scene import Scene
from woundscan.mocks.world import (FailureInjector, SimErrorConfig, SimWorld, box_part, make_world, plane_part,
                         scene_from_parts)


def floor_scene(z=-0.30):
    return scene_from_parts("floor", [plane_part((0.45, 0.0, z), (0, 0, 1), 1.0)], start_look_at=(0.45, 0.0, z))


def toy_fk(q):
    """A made-up 7-joint chain: enough to check that the world goes through fk_true."""
    q = np.asarray(q, dtype=np.float64)
    T = np.eye(4)
    for i, qi in enumerate(q):
        T = T @ from_xyz_rpy((0.05 * (i % 3), 0.02, 0.08), (qi if i % 2 else 0.0, 0.0, 0.0 if i % 2 else qi))
    return T


def test_make_world_injects_exact_error_magnitudes_and_keeps_nominal_apart():
    errors = SimErrorConfig(hand_eye_translation_m=0.003, hand_eye_rotation_deg=0.5, vision_translation_m=0.002,
                            vision_rotation_deg=0.4, color_depth_translation_m=0.0015, color_depth_rotation_deg=0.25,
                            joint_offset_sigma_deg=0.05)
    w = make_world(floor_scene(), errors, seed=3, fk=toy_fk)
    nominal = default_calibration()
    for name, (dt, dr) in {"T_flange_scanner": (0.003, 0.5), "T_flange_color": (0.002, 0.4),
                           "T_color_depth": (0.0015, 0.25)}.items():
        np.testing.assert_allclose(getattr(w.calib_nominal, name), getattr(nominal, name))
        t_err, r_err = pose_error(getattr(w.calib_nominal, name), getattr(w.calib_true, name))
        assert t_err == pytest.approx(dt, rel=1e-9), name
        assert math.degrees(r_err) == pytest.approx(dr, rel=1e-6), name
    # seeded: the same bench again, a different one for another seed
    w2 = make_world(floor_scene(), errors, seed=3, fk=toy_fk)
    w3 = make_world(floor_scene(), errors, seed=4, fk=toy_fk)
    np.testing.assert_array_equal(w.calib_true.T_flange_scanner, w2.calib_true.T_flange_scanner)
    np.testing.assert_array_equal(w.joint_offsets_rad, w2.joint_offsets_rad)
    assert not np.allclose(w.calib_true.T_flange_scanner, w3.calib_true.T_flange_scanner)


def test_default_errors_are_about_a_millimetre_and_none_is_exact():
    cfg = SimErrorConfig()
    assert 0.0005 <= cfg.hand_eye_translation_m <= 0.002 and 0.1 <= cfg.hand_eye_rotation_deg <= 0.3
    w = make_world(floor_scene(), SimErrorConfig.none(), seed=1, fk=toy_fk)
    np.testing.assert_allclose(w.calib_true.T_flange_scanner, w.calib_nominal.T_flange_scanner, atol=1e-15)
    np.testing.assert_allclose(w.joint_offsets_rad, 0.0)
    with pytest.raises(ValidationError):
        SimErrorConfig(hand_eye_rotation_deg=-1.0)


def test_true_poses_follow_the_true_calibration_and_kinematics():
    w = make_world(floor_scene(), SimErrorConfig(joint_offset_sigma_deg=0.1), seed=2, fk=toy_fk)
    q = np.array([0.1, -0.4, 0.3, 1.2, -0.2, 0.5, 0.05])
    w.set_joint_positions(q)
    T_bf = w.T_base_flange_true
    np.testing.assert_allclose(T_bf, toy_fk(q + w.joint_offsets_rad), atol=1e-12)
    assert pose_error(T_bf, toy_fk(q))[0] > 1e-5  # the joint offsets move the flange
    np.testing.assert_allclose(w.q_true, q)
    c = w.calib_true
    np.testing.assert_allclose(w.T_base_scanner_true, T_bf @ c.T_flange_scanner, atol=1e-12)
    np.testing.assert_allclose(w.T_base_color_true, T_bf @ c.T_flange_color, atol=1e-12)
    np.testing.assert_allclose(w.T_base_depth_true, T_bf @ c.T_flange_color @ c.T_color_depth, atol=1e-12)
    nom = w.nominal_poses()
    np.testing.assert_allclose(nom["T_base_scanner"], T_bf @ w.calib_nominal.T_flange_scanner, atol=1e-12)
    assert pose_error(nom["T_base_scanner"], w.T_base_scanner_true)[0] > 1e-4

    # direct placement forgets the joint state; a look-at helper puts the nominal scanner where asked
    T_bs = SimWorld.scanner_pose_looking_at((0.45, 0.0, -0.3), 0.65)
    np.testing.assert_allclose(T_bs[:3, 3], (0.45, 0.0, 0.35), atol=1e-12)
    np.testing.assert_allclose(T_bs[:3, 2], (0, 0, -1), atol=1e-12)
    w.set_T_base_flange(w.flange_for_scanner_pose(T_bs))
    assert w.q_true is None
    np.testing.assert_allclose(w.nominal_poses()["T_base_scanner"], T_bs, atol=1e-12)
    with pytest.raises(ValueError, match="last row"):
        w.set_T_base_flange(np.zeros((4, 4)))


def test_without_kinematics_joint_placement_is_a_clear_error():
    w = SimWorld(floor_scene(), default_calibration(), default_calibration())
    with pytest.raises(ConfigError, match="no kinematic model"):
        w.set_joint_positions(np.zeros(7))


async def test_truth_source_is_pulled_by_sync_with_a_timeout():
    w = make_world(floor_scene(), SimErrorConfig.none(), seed=0, fk=toy_fk)
    await w.sync()  # no source: nothing happens
    q = np.array([0.2, 0.1, -0.1, 0.9, 0.0, 0.3, 0.0])

    async def joints():
        await asyncio.sleep(0)
        return q.tolist()

    w.set_truth_source(joints)
    await w.sync()
    np.testing.assert_allclose(w.q_true, q)
    np.testing.assert_allclose(w.T_base_flange_true, toy_fk(q), atol=1e-12)

    T = look_at((0.4, 0.1, 0.4), (0.45, 0, -0.3)) @ inv(w.calib_nominal.T_flange_scanner)

    async def pose():
        return T

    w.set_truth_source(pose)
    await w.sync()
    np.testing.assert_allclose(w.T_base_flange_true, T)
    assert w.q_true is None

    async def hung():
        await asyncio.sleep(10)

    w.set_truth_source(hung)
    with pytest.raises(DeviceTimeout, match="sim-world: sync: .*within 0.05 s"):
        await w.sync(timeout_s=0.05)

    async def broken():
        raise ConnectionResetError("arm server went away")

    w.set_truth_source(broken)
    with pytest.raises(DeviceError, match="sync: arm truth source failed: ConnectionResetError"):
        await w.sync()


def test_hits_face_the_camera_whatever_the_winding():
    part = plane_part((0.45, 0.0, -0.30), (0, 0, 1), 0.5)
    flipped = plane_part((0.45, 0.0, -0.30), (0, 0, 1), 0.5)
    flipped.triangles = flipped.triangles[:, ::-1].copy()
    T = look_at((0.45, 0.0, 0.35), (0.45, 0.0, -0.30))
    rays = np.array([[0.0, 0.0, 1.0], [0.1, 0.0, 1.0], [0.0, 2.0, 1.0]], dtype=np.float32)
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    for p in (part, flipped):
        w = SimWorld(scene_from_parts("p", [p]), default_calibration(), default_calibration())
        h = w.hits_from(T, np.ascontiguousarray(rays.T))
        assert h.index.tolist() == [0, 1]  # the third ray misses the 0.5 m square
        np.testing.assert_allclose(h.t_m, [0.65, 0.65 / rays[1, 2]], rtol=1e-5)
        np.testing.assert_allclose(h.normals.T, [[0, 0, 1], [0, 0, 1]], atol=1e-6)
        np.testing.assert_allclose(h.cos_incidence, [1.0, rays[1, 2]], rtol=1e-5)
        np.testing.assert_allclose(h.points[:, 0], (0.45, 0.0, -0.30), atol=1e-6)


def test_vertex_interpolation_uses_open3d_barycentrics():
    V = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    scene = Scene("tri", V, np.array([[0, 1, 2]], np.int32), np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255]], np.uint8),
                  np.array([0, 1, 2], np.int32))
    w = SimWorld(scene, default_calibration(), default_calibration())
    T = look_at((0.2, 0.5, 1.0), (0.2, 0.5, 0.0))
    h = w.hits_from(T, np.array([[0.0], [0.0], [1.0]], dtype=np.float32))
    rgb = w.interpolate(w.corner_table(w.vertex_rgb), h.triangle, h.uv)[0]
    np.testing.assert_allclose(rgb, [0.3, 0.2, 0.5], atol=1e-5)  # (1-u-v, u, v) = (0.3, 0.2, 0.5)
    assert w.triangle_labels.tolist() == [2]


def test_bad_scene_is_a_config_error():
    good = floor_scene()
    bad = Scene("bad", good.vertices, good.triangles + 100, good.colors, good.labels)
    with pytest.raises(ConfigError, match="triangle indices"):
        SimWorld(bad, default_calibration(), default_calibration())


def test_distance_to_surface_of_a_box():
    w = SimWorld(scene_from_parts("b", [box_part((0, 0, 0), (0.1, 0.1, 0.1))]), default_calibration(),
                 default_calibration())
    d = w.distance_to_surface([[0.05, 0.05, 0.2], [0.05, 0.05, 0.05]])
    np.testing.assert_allclose(d, [0.1, 0.05], atol=1e-6)


async def test_failure_injector_kinds_and_validation():
    f = FailureInjector("dev", ("scan", "connect"))
    with pytest.raises(ValueError, match="kind"):
        f.fail_next(1, "explode")
    with pytest.raises(ValueError, match="inject"):
        f.fail_next(1, "timeout", "capture")
    f.fail_next(1, "disconnect")
    f.fail_next(1, "bad_frame")
    f.fail_next(1, "timeout", "connect")
    assert f.pending() == 3 and f.pending("scan") == 2
    with pytest.raises(DeviceDisconnected, match="dev: scan: link lost"):
        await f.check("scan")
    with pytest.raises(BadFrame, match="dev: scan"):
        await f.check("scan")
    await f.check("scan")  # consumed: passes
    with pytest.raises(asyncio.TimeoutError):
        await asyncio.wait_for(f.check("connect"), 0.05)
    assert f.pending() == 0


@pytest.mark.parametrize("call", ["cast", "occluded"])
def test_ray_casting_lets_other_threads_run(call):
    """Open3D holds the GIL per call; the world casts in chunks so an event loop keeps running.

    Deterministic form: a proxy around the raycasting scene records every Open3D call's size,
    and between calls a waiting thread must get the GIL (it is handed over through a condition,
    not left to the OS scheduler, so a loaded CI host cannot make this flaky).
    """
    import threading

    from woundscan.mocks.world import _RAY_CHUNK

    w = SimWorld(floor_scene(), default_calibration(), default_calibration())
    real = w._rc
    sizes: list[int] = []
    handoffs: list[bool] = []
    ran = threading.Event()
    want = threading.Event()
    stop = threading.Event()

    def other_thread():
        while not stop.is_set():
            if want.wait(0.01):
                want.clear()
                ran.set()

    class Proxy:
        def _between(self):
            # Ask the other thread to run; it can only do so if this thread is in Python, not
            # inside one long Open3D call.
            ran.clear()
            want.set()
            handoffs.append(ran.wait(5.0))

        def cast_rays(self, t):
            sizes.append(int(t.shape[0]))
            out = real.cast_rays(t)
            self._between()
            return out

        def test_occlusions(self, t, **kw):
            sizes.append(int(t.shape[0]))
            out = real.test_occlusions(t, **kw)
            self._between()
            return out

    w._rc = Proxy()
    th = threading.Thread(target=other_thread, name="gil-probe", daemon=True)
    th.start()
    n = 1_200_000
    rays = np.zeros((n, 6), np.float32)
    rays[:, 0] = np.linspace(-0.55, 1.45, n)  # the 1 m floor spans x = -0.05..0.95
    rays[:, 2] = 0.5
    rays[:, 5] = -1.0
    try:
        out = w.cast(rays) if call == "cast" else w.occluded(rays)
    finally:
        stop.set()
        th.join()
    assert sum(sizes) == n
    assert max(sizes) <= _RAY_CHUNK and len(sizes) >= n // _RAY_CHUNK
    assert all(handoffs)
    hit = np.isfinite(out["t_hit"]) if call == "cast" else out
    assert hit.mean() == pytest.approx(0.5, abs=0.01)


def test_a_render_process_that_cannot_build_its_scene_raises_that_error_in_the_parent(tmp_path):
    """The bench starts its render process beside the others; a scene the worker cannot load reaches
    the caller as the scene's own error (not a broken pool and a worker traceback)."""
    from woundscan.mocks.phoxi_sim import PhoxiSimConfig
    from woundscan.mocks.scene import SceneError
    from woundscan.mocks.sensor_process import SensorProcess
    from woundscan.mocks.vision_sim import VisionSimConfig

    bad = tmp_path / "bad.ply"
    bad.write_text("ply\nformat ascii 1.0\nend_header\n")
    proc = SensorProcess(str(bad), 0, SimErrorConfig(), PhoxiSimConfig(), VisionSimConfig(), default_calibration())
    try:
        with pytest.raises(SceneError, match="bad.ply"):
            proc.start(timeout_s=120.0)
    finally:
        proc.close()
