"""Vision-module simulator: depth equals the true distance within RealSense-like noise, colours land
on the pixels the nominal calibration predicts, streams have their own timestamps, failures inject."""

import asyncio
import math
import time

import numpy as np
import pytest
from pydantic import ValidationError

from woundscan.core.errors import DeviceDisconnected, DeviceTimeout
from woundscan.core.transforms import apply, inv, look_at, rotate
from woundscan.core.types import VISION_COLOR_1280x720, VISION_DEPTH_480x270
from woundscan.mocks.vision_sim import VisionModuleSim, VisionSimConfig, light_color
from woundscan.mocks.world import SimErrorConfig, box_part, make_world, plane_part, scene_from_parts

FLOOR_Z = -0.30
FAST = VisionSimConfig(time_scale=0.0)


def world_with(scene, errors=None, seed=21):
    return make_world(scene, errors or SimErrorConfig(), seed=seed, fk=lambda q: np.eye(4))


def place_true_depth_camera(w, T_base_depth):
    w.set_T_base_flange(T_base_depth @ inv(w.calib_true.T_flange_depth))


def plane_in_depth_frame(T_bd, distance_m, tilt_deg=0.0, size=3.0, color=(180, 180, 180)):
    a = math.radians(tilt_deg)
    n_d = np.array([0.0, math.sin(a), -math.cos(a)])
    c_d = np.array([0.0, 0.0, distance_m])
    return plane_part(apply(T_bd, c_d), rotate(T_bd, n_d), size, color=color), c_d, n_d


def analytic_depth(intr, c_d, n_d):
    rays = intr.pixel_rays()
    t = (c_d @ n_d) / (rays @ n_d)
    return (rays * t[..., None])[..., 2]


T_BD = look_at((0.45, 0.0, FLOOR_Z + 0.6), (0.45, 0.0, FLOOR_Z), up_hint=(1.0, 0.0, 0.0))


def depth_residual(distance, tilt=0.0, cfg=FAST, size=3.0):
    part, c_d, n_d = plane_in_depth_frame(T_BD, distance, tilt, size=size)
    w = world_with(scene_from_parts("p", [part]))
    place_true_depth_camera(w, T_BD)
    frame = VisionModuleSim(w, cfg).render()
    truth = analytic_depth(frame.depth_intrinsics, c_d, n_d)
    m = frame.depth > 0
    return frame.depth[m].astype(np.float64) / 1000.0 - truth[m], m, frame, truth


def test_depth_equals_the_true_distance_within_realsense_noise():
    cfg = FAST
    res60, m60, frame, _ = depth_residual(0.6)
    assert frame.depth.dtype == np.uint16 and frame.depth.shape == (270, 480)
    assert m60.mean() > 0.97
    sigma60 = cfg.depth_noise_rel_ref * cfg.depth_noise_ref_m
    assert abs(res60.mean()) < 5e-4
    assert res60.std() == pytest.approx(sigma60, rel=0.2)  # ~1 % of z at 0.6 m
    res12, _, _, _ = depth_residual(1.2)
    assert res12.std() == pytest.approx(sigma60 * 4.0, rel=0.25)  # σ ∝ z²
    # a tilted plane: every pixel's value still matches its own true depth (geometry, intrinsics, pose)
    res_t, m_t, _, truth = depth_residual(0.7, tilt=35.0)
    assert truth[m_t].max() - truth[m_t].min() > 0.3
    assert abs(res_t.mean()) < 1e-3
    assert np.abs(res_t).max() < 6 * 0.01 * 0.6 * (truth[m_t].max() / 0.6) ** 2


def test_depth_is_zero_outside_the_working_range():
    # (far: 6 m, where σ ≈ 0.6 m, so even the noise cannot pull a pixel inside the 3 m limit)
    for d in (0.15, 6.0):
        _, m, frame, _ = depth_residual(d, size=20.0)
        assert not frame.depth.any(), d
    _, m, frame, _ = depth_residual(2.5, size=20.0)
    assert m.mean() > 0.9 and frame.depth.max() <= 3000


def test_holes_appear_at_grazing_angles():
    holes = {}
    for tilt in (0.0, 80.0):
        part, c_d, n_d = plane_in_depth_frame(T_BD, 0.8, tilt, size=8.0)
        w = world_with(scene_from_parts("p", [part]))
        place_true_depth_camera(w, T_BD)
        frame = VisionModuleSim(w, FAST).render()
        truth = analytic_depth(frame.depth_intrinsics, c_d, n_d)
        region = (truth > 0.4) & (truth < 2.5)
        assert region.sum() > 10000
        holes[tilt] = float((frame.depth[region] == 0).mean())
    assert holes[0.0] < 0.02
    assert holes[80.0] > 0.3


def test_second_stereo_imager_shadows_the_floor_beside_a_step():
    lo, hi = (0.42, -0.04, FLOOR_Z - 0.01), (0.48, 0.04, FLOOR_Z + 0.12)
    scene = scene_from_parts("step", [plane_part((0.45, 0, FLOOR_Z), (0, 0, 1), 2.0), box_part(lo, hi)])
    counts = {}
    for baseline in (0.0, 0.05):
        w = world_with(scene)
        place_true_depth_camera(w, T_BD)
        frame = VisionModuleSim(w, VisionSimConfig(time_scale=0.0, stereo_baseline_m=baseline)).render()
        counts[baseline] = frame
    extra = (counts[0.05].depth == 0) & (counts[0.0].depth > 0)
    assert extra.sum() > 300
    # the shadow lies on the side away from the second imager (which sits at +x of the depth frame)
    box_u = apply(inv(T_BD), [(0.45, 0.0, FLOOR_Z + 0.12)])
    u_box = VISION_DEPTH_480x270.project(box_u)[0][0, 0]
    assert np.mean(np.nonzero(extra)[1]) < u_box


def test_colours_land_where_the_nominal_calibration_projects_them():
    patches = {"red": ((0.40, -0.08), (200, 30, 30)), "green": ((0.50, 0.0), (30, 170, 40)),
               "blue": ((0.42, 0.09), (30, 40, 190))}
    parts = [plane_part((0.45, 0, FLOOR_Z), (0, 0, 1), 2.0, color=(150, 150, 150))]
    for (x, y), rgb in patches.values():
        parts.append(plane_part((x, y, FLOOR_Z + 0.001), (0, 0, 1), 0.06, color=rgb, label=1))
    w = world_with(scene_from_parts("patches", parts))  # default (nonzero) calibration errors
    T_bc_nominal = look_at((0.45, 0.0, FLOOR_Z + 0.5), (0.45, 0.0, FLOOR_Z), up_hint=(1.0, 0.0, 0.0))
    w.set_T_base_flange(T_bc_nominal @ inv(w.calib_nominal.T_flange_color))
    frame = VisionModuleSim(w, FAST).render()
    assert frame.color.shape == (720, 1280, 3) and frame.color.dtype == np.uint8
    intr = VISION_COLOR_1280x720
    T_cb = inv(w.nominal_poses()["T_base_color"])
    for name, ((x, y), rgb) in patches.items():
        (u, v), = intr.project(apply(T_cb, [(x, y, FLOOR_Z + 0.001)]))[0]
        assert 10 < u < intr.width - 10 and 10 < v < intr.height - 10, name
        px = np.median(frame.color[int(v) - 3:int(v) + 4, int(u) - 3:int(u) + 4].reshape(-1, 3), axis=0)
        k = int(np.argmax(rgb))
        others = np.delete(px, k)
        assert np.argmax(px) == k, (name, px)
        assert px[k] > 1.8 * others.max(), (name, px)
    # the floor between the patches is grey (only a slight colour cast from the light)
    (u, v), = intr.project(apply(T_cb, [(0.55, -0.1, FLOOR_Z)]))[0]
    g = np.median(frame.color[int(v) - 3:int(v) + 4, int(u) - 3:int(u) + 4].reshape(-1, 3), axis=0)
    assert g.max() < 1.3 * g.min() and 60 < g.mean() < 250



def test_warm_light_tints_red_and_cool_light_blue():
    warm, cool = light_color(3000.0), light_color(8000.0)
    assert warm[0] > 1.0 > warm[2] and cool[2] > 1.0 > cool[0]
    np.testing.assert_allclose(light_color(5500.0), 1.0)


def test_light_varies_per_capture_and_the_seed_reproduces_it():
    scene = scene_from_parts("p", [plane_part((0.45, 0, FLOOR_Z), (0, 0, 1), 2.0, color=(170, 150, 140))])
    w = world_with(scene)
    a = VisionModuleSim(w, FAST, seed=3)
    b = VisionModuleSim(w, FAST, seed=3)
    f1, f2 = a.render(), a.render()
    assert a.last_light["intensity"] != pytest.approx(1.0, abs=1e-9)
    assert abs(float(f1.color.mean()) - float(f2.color.mean())) > 0.5  # intensity / colour temperature changed
    g1 = b.render()
    np.testing.assert_array_equal(g1.color, f1.color)
    np.testing.assert_array_equal(g1.depth, f1.depth)
    c = VisionModuleSim(w, FAST, seed=4).render()
    assert not np.array_equal(c.color, f1.color)


async def test_capture_returns_fresh_frames_with_their_own_timestamps():
    scene = scene_from_parts("p", [plane_part((0.45, 0, FLOOR_Z), (0, 0, 1), 2.0)])
    sim = VisionModuleSim(world_with(scene), VisionSimConfig(fps=30, time_scale=1.0, transport_latency_s=0.02))
    async with sim:
        for max_age in (0.5, 0.03):
            t_call = time.time()
            f = await sim.capture(timeout_s=5, max_age_s=max_age)
            t_ret = time.time()
            for ts in (f.color_timestamp, f.depth_timestamp):
                assert t_call - max_age - 1e-3 <= ts <= t_ret
        assert f.color_timestamp != f.depth_timestamp  # two independent streams
        assert f.device == "vision-sim" and f.depth_intrinsics == VISION_DEPTH_480x270
        with pytest.raises(DeviceTimeout, match="vision-sim: capture: no answer within 0.1 s"):
            await sim.capture(timeout_s=0.1, max_age_s=0.01)  # fresher than the transport can deliver


async def test_capture_failure_hooks():
    scene = scene_from_parts("p", [plane_part((0.45, 0, FLOOR_Z), (0, 0, 1), 2.0)])
    sim = VisionModuleSim(world_with(scene), FAST)
    async with sim:
        sim.fail_next(1, "disconnect")
        with pytest.raises(DeviceDisconnected, match="vision-sim: capture: link lost"):
            await sim.capture(timeout_s=2)
        sim.fail_next(1, "timeout")
        with pytest.raises(DeviceTimeout):
            await sim.capture(timeout_s=0.1)
        f = await sim.capture(timeout_s=5)
        assert (f.depth > 0).mean() > 0.9


async def test_capture_syncs_the_world_first():
    part, _, _ = plane_in_depth_frame(T_BD, 0.6)
    w = world_with(scene_from_parts("p", [part]))
    far = look_at((0.45, 0.0, FLOOR_Z + 1.0), (0.45, 0.0, FLOOR_Z), up_hint=(1.0, 0.0, 0.0))

    async def arm_state():
        await asyncio.sleep(0)
        return far @ inv(w.calib_true.T_flange_depth)

    w.set_truth_source(arm_state)
    async with VisionModuleSim(w, FAST) as sim:
        f = await sim.capture(timeout_s=5)
    assert np.median(f.depth[f.depth > 0]) == pytest.approx(1000.0, abs=5.0)


def test_config_validation():
    with pytest.raises(ValidationError, match="depth_min_m"):
        VisionSimConfig(depth_min_m=2.0, depth_max_m=1.0)
    with pytest.raises(ValidationError, match="light_direction"):
        VisionSimConfig(light_direction=(0.0, 0.0, 0.0))
    with pytest.raises(ValidationError):
        VisionSimConfig(fps=0)
