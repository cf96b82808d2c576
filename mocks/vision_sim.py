"""Simulated Kinova Gen3 vision module (RealSense D410 inside): a colour and a depth stream.

Both streams are ray cast from their *true* optical frames (``SimWorld.T_base_color_true`` /
``T_base_depth_true``); the true colour→depth transform carries the injected misregistration, so
projecting depth onto colour with the nominal calibration is off by a few pixels exactly as the
seeds complain about real RGB-D cameras.

Colour: barycentric interpolation of the hit triangle's vertex colours (linear light), Lambertian
shading by a room light whose intensity, direction and colour temperature vary per capture
(seeded), a Blinn-Phong highlight on glossy labels, a slight optical blur, shot + read noise,
sRGB encoding. Depth: z in millimetres (uint16, 0 = no data) with RealSense-like noise
(σ ∝ z², spatially correlated over the stereo matching window), holes at grazing angles, on glossy
surfaces, where the second stereo imager cannot see the point, at random speckles, and outside
the working range.

The two streams run at their own phase like two independent RTSP streams; ``capture(max_age_s)``
returns the newest frame pair whose frames are both younger than ``max_age_s`` (waiting for the
next frame if needed), each with its own timestamp.
"""

from __future__ import annotations

import asyncio
import math
import threading
import time

import cv2
import numpy as np
from numpy.typing import NDArray
from pydantic import Field, model_validator

from woundscan.core.config import StrictModel
from woundscan.core.sensors import RgbdCamera
from woundscan.core.types import VISION_COLOR_1280x720, VISION_DEPTH_480x270, CameraIntrinsics, RgbdFrame
from woundscan.mocks.world import FailureInjector, FailureKind, SimWorld, WorldPose, srgb_to_linear


class VisionSimConfig(StrictModel):
    """Every knob of the simulated vision module."""

    fps: float = Field(30.0, ge=1.0, le=90.0, description="frame rate of each stream")
    time_scale: float = Field(1.0, ge=0.0, le=100.0,
                              description="multiplies every simulated wait (0 = never wait for a frame)")
    transport_latency_s: float = Field(0.03, ge=0.0, le=5.0,
                                       description="exposure-to-host latency of a frame (RTSP + decode)")
    depth_noise_rel_ref: float = Field(0.01, ge=0.0, le=0.2,
                                       description="depth noise σ/z at depth_noise_ref_m (σ ∝ z²)")
    depth_noise_ref_m: float = Field(0.6, ge=0.1, le=5.0, description="depth where depth_noise_rel_ref holds")
    depth_noise_correlation_px: float = Field(1.0, ge=0.0, le=10.0,
                                              description="Gaussian σ (px) of the noise's spatial correlation")
    depth_min_m: float = Field(0.2, ge=0.05, le=5.0, description="nearest reported depth")
    depth_max_m: float = Field(3.0, ge=0.1, le=20.0, description="farthest reported depth")
    depth_grazing_50_deg: float = Field(75.0, ge=10.0, le=89.9, description="incidence angle with 50 % holes")
    depth_grazing_width_deg: float = Field(4.0, gt=0.0, le=30.0, description="width of the grazing-hole ramp")
    depth_glossy_dropout: float = Field(0.2, ge=0.0, le=1.0, description="hole probability on glossy labels")
    depth_speckle_dropout: float = Field(0.003, ge=0.0, le=1.0, description="random isolated holes")
    stereo_baseline_m: float = Field(0.050, ge=0.0, le=0.5,
                                     description="second stereo imager along +x of the depth frame (0 = off)")
    occlusion_epsilon_m: float = Field(3.0e-4, gt=0.0, le=0.01, description="shadow-ray self-hit guard")
    light_direction: tuple[float, float, float] = Field(
        (0.3, 0.2, -1.0), description="direction the room light travels, base frame (need not be unit)")
    light_direction_jitter_deg: float = Field(10.0, ge=0.0, le=90.0, description="per-capture direction jitter")
    light_intensity: float = Field(1.0, ge=0.0, le=10.0, description="diffuse light intensity")
    light_intensity_jitter: float = Field(0.15, ge=0.0, le=0.9,
                                          description="per-capture relative intensity variation (uniform ±)")
    color_temperature_min_k: float = Field(3500.0, ge=1500.0, le=12000.0, description="per-capture light colour")
    color_temperature_max_k: float = Field(6500.0, ge=1500.0, le=12000.0, description="per-capture light colour")
    white_balance_residual: float = Field(0.3, ge=0.0, le=1.0,
                                          description="share of the light's colour cast auto white balance leaves")
    ambient: float = Field(0.35, ge=0.0, le=1.0, description="ambient share of the illumination")
    exposure: float = Field(1.0, ge=0.0, le=10.0, description="linear gain before sRGB encoding")
    specular_strength: float = Field(0.5, ge=0.0, le=5.0, description="highlight strength on glossy labels")
    specular_shininess: float = Field(40.0, ge=1.0, le=1000.0, description="Blinn-Phong exponent")
    color_read_noise_dn: float = Field(1.5, ge=0.0, le=50.0, description="colour read noise σ (8-bit DN)")
    color_shot_noise: float = Field(0.15, ge=0.0, le=5.0, description="shot noise: σ² grows by this × DN")
    color_blur_sigma_px: float = Field(0.7, ge=0.0, le=10.0, description="optical blur (Gaussian σ)")
    background_rgb: tuple[int, int, int] = Field((30, 30, 34), description="colour where no surface is hit")

    @model_validator(mode="after")
    def _check(self) -> "VisionSimConfig":
        if self.depth_min_m >= self.depth_max_m:
            raise ValueError(f"depth_min_m ({self.depth_min_m}) must be below depth_max_m ({self.depth_max_m})")
        if self.color_temperature_min_k > self.color_temperature_max_k:
            raise ValueError("color_temperature_min_k must not exceed color_temperature_max_k")
        if not np.linalg.norm(self.light_direction) > 0:
            raise ValueError("light_direction must be a non-zero vector")
        if any(not 0 <= v <= 255 for v in self.background_rgb):
            raise ValueError("background_rgb values must be 0..255")
        return self


# Blackbody colour (linear sRGB, normalised to G = 1) at a few temperatures; interpolated in between.
_BLACKBODY_K = np.array([1500.0, 2500.0, 3500.0, 4500.0, 5500.0, 6500.0, 8000.0, 12000.0])
_BLACKBODY_RGB = np.array([
    [3.60, 1.0, 0.05], [1.95, 1.0, 0.33], [1.47, 1.0, 0.58], [1.22, 1.0, 0.78],
    [1.07, 1.0, 0.93], [0.96, 1.0, 1.05], [0.85, 1.0, 1.19], [0.73, 1.0, 1.42]])
_REFERENCE_WHITE_K = 5500.0


def light_color(temperature_k: float) -> NDArray[np.float64]:
    """Relative linear RGB of a blackbody at ``temperature_k``, divided by that of 5500 K daylight."""
    rgb = np.array([np.interp(temperature_k, _BLACKBODY_K, _BLACKBODY_RGB[:, i]) for i in range(3)])
    ref = np.array([np.interp(_REFERENCE_WHITE_K, _BLACKBODY_K, _BLACKBODY_RGB[:, i]) for i in range(3)])
    return rgb / ref


def _linear_to_srgb(c: NDArray) -> NDArray[np.float32]:
    c = np.clip(np.asarray(c, dtype=np.float32), 0.0, 1.0)
    return np.where(c <= 0.0031308, c * 12.92, 1.055 * np.power(c, 1 / 2.4) - 0.055).astype(np.float32)


class VisionModuleSim(RgbdCamera):
    """``RgbdCamera`` backend rendering from a ``SimWorld``. See the module docstring."""

    def __init__(self, world: SimWorld, config: VisionSimConfig | None = None, name: str = "vision-sim",
                 seed: int | None = None) -> None:
        super().__init__(name)
        self.world = world
        self.config = config or VisionSimConfig()
        ss = np.random.SeedSequence([world.seed if seed is None else seed, 0x715])
        self._rng = np.random.default_rng(ss)
        phase_rng = np.random.default_rng(ss.spawn(1)[0])
        period = 1.0 / self.config.fps
        self._phase_s = (float(phase_rng.uniform(0, period)), float(phase_rng.uniform(0, period)))
        self._render_lock = threading.Lock()
        self._frame_index = 0
        self.failures = FailureInjector(name, ("capture", "connect"))
        self.last_timing: dict[str, float] = {}
        self.last_light: dict[str, float | list[float]] = {}

        ci, di = self.color_intrinsics, self.depth_intrinsics
        self._rays_color_T = np.ascontiguousarray(ci.pixel_rays().reshape(-1, 3).T, dtype=np.float32)
        self._rays_depth_T = np.ascontiguousarray(di.pixel_rays().reshape(-1, 3).T, dtype=np.float32)
        self._albedo_corners = world.corner_table(srgb_to_linear(world.vertex_rgb))
        c = self.config
        cos_bins = (np.arange(1024, dtype=np.float64) + 0.5) / 1023
        ang = np.degrees(np.arccos(np.clip(cos_bins, 0.0, 1.0)))
        self._depth_keep_table = (1.0 - 1.0 / (1.0 + np.exp(-np.clip(
            (ang - c.depth_grazing_50_deg) / c.depth_grazing_width_deg, -60, 60)))).astype(np.float32)
        self._noise_gain = 1.0
        if c.depth_noise_correlation_px > 0:
            # blurring white noise shrinks its σ by the kernel's L2 norm; undo that so σ stays as configured
            g = cv2.getGaussianKernel(_odd_kernel(c.depth_noise_correlation_px), c.depth_noise_correlation_px)
            self._noise_gain = 1.0 / float(np.sqrt(np.sum(np.outer(g, g) ** 2)))

    @property
    def color_intrinsics(self) -> CameraIntrinsics:
        return self.world.calib_true.color_intrinsics or VISION_COLOR_1280x720

    @property
    def depth_intrinsics(self) -> CameraIntrinsics:
        return self.world.calib_true.depth_intrinsics or VISION_DEPTH_480x270

    def fail_next(self, n: int = 1, kind: FailureKind = "timeout", operation: str = "capture") -> None:
        """Make the next ``n`` calls of ``operation`` ("capture" or "connect") fail with ``kind``."""
        self.failures.fail_next(n, kind, operation)

    # ---- Device primitives -------------------------------------------------------------------------
    async def _connect(self) -> None:
        await self.failures.check("connect")

    async def _close(self) -> None:
        return None

    async def _capture(self, max_age_s: float) -> RgbdFrame:
        c = self.config
        await self.failures.check("capture")
        if c.transport_latency_s > max_age_s:
            # No frame can ever be that fresh; a real stream reader waits until its timeout.
            await asyncio.Event().wait()
        period = 1.0 / c.fps
        ages = [self._frame_age(period, ph) for ph in self._phase_s]
        wait = max((period - (a - c.transport_latency_s)) if a > max_age_s else 0.0 for a in ages)
        if wait > 0 and c.time_scale > 0:
            await asyncio.sleep(wait * c.time_scale)
            ages = [self._frame_age(period, ph) for ph in self._phase_s]
        await self.world.sync()
        pose = self.world.snapshot()
        now = time.time()
        stamps = (now - min(ages[0], max_age_s), now - min(ages[1], max_age_s))
        return await asyncio.to_thread(self.render, pose, stamps[0], stamps[1])

    def _frame_age(self, period: float, phase: float) -> float:
        """Age of the newest frame of a stream whose exposures start at ``phase + k·period``."""
        return (time.time() - phase) % period + self.config.transport_latency_s

    # ---- rendering -----------------------------------------------------------------------------------
    def render(self, pose: WorldPose | None = None, color_timestamp: float | None = None,
               depth_timestamp: float | None = None) -> RgbdFrame:
        """Render one colour + depth pair synchronously from ``pose`` (default: the current truth)."""
        with self._render_lock:
            pose = pose or self.world.snapshot()
            now = time.time()
            t0 = time.perf_counter()
            color = self._render_color(pose.T_base_color)
            t1 = time.perf_counter()
            depth = self._render_depth(pose.T_base_depth)
            t2 = time.perf_counter()
            self.last_timing = {"color_s": t1 - t0, "depth_s": t2 - t1}
            self._frame_index += 1
            return RgbdFrame(color=color, depth=depth, color_intrinsics=self.color_intrinsics,
                             depth_intrinsics=self.depth_intrinsics,
                             color_timestamp=now if color_timestamp is None else color_timestamp,
                             depth_timestamp=now if depth_timestamp is None else depth_timestamp,
                             frame_id=self._frame_index, device=self.name)

    def _draw_light(self) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        """Per-capture light: (unit direction towards the light, linear RGB intensity)."""
        c, rng = self.config, self._rng
        L = np.asarray(c.light_direction, dtype=np.float64)
        L = L / np.linalg.norm(L)
        if c.light_direction_jitter_deg > 0:
            axis = rng.normal(size=3)
            axis -= L * np.dot(axis, L)
            axis /= max(np.linalg.norm(axis), 1e-12)
            a = math.radians(rng.uniform(0, c.light_direction_jitter_deg))
            L = L * math.cos(a) + np.cross(axis, L) * math.sin(a)
        intensity = c.light_intensity * (1.0 + rng.uniform(-c.light_intensity_jitter, c.light_intensity_jitter))
        temp_k = rng.uniform(c.color_temperature_min_k, c.color_temperature_max_k)
        cast = 1.0 + c.white_balance_residual * (light_color(temp_k) - 1.0)
        self.last_light = {"direction": (-L).tolist(), "intensity": float(intensity),
                           "temperature_k": float(temp_k), "rgb_gain": cast.tolist()}
        return (-L).astype(np.float32), (intensity * cast).astype(np.float32)

    def _render_color(self, T_base_color: NDArray[np.float64]) -> NDArray[np.uint8]:
        c, rng = self.config, self._rng
        intr = self.color_intrinsics
        H, W = intr.height, intr.width
        to_light, light_rgb = self._draw_light()
        hits = self.world.hits_from(T_base_color, self._rays_color_T)
        n = hits.normals
        lambert = np.maximum(n[0] * to_light[0] + n[1] * to_light[1] + n[2] * to_light[2], 0.0)
        shade = np.float32(c.ambient) + np.float32(1.0 - c.ambient) * lambert
        albedo = self.world.interpolate(self._albedo_corners, hits.triangle, hits.uv)  # N×3 linear
        lin = albedo * (shade[:, None] * light_rgb[None, :] * np.float32(c.exposure))
        glossy = self.world.triangle_glossy[hits.triangle]
        gi = np.flatnonzero(glossy)
        if len(gi) and c.specular_strength > 0:
            half = to_light[:, None] - hits.directions[:, gi]
            half /= np.linalg.norm(half, axis=0, keepdims=True)
            ndh = np.maximum(np.einsum("ij,ij->j", n[:, gi], half), 0.0)
            lin[gi] += (c.specular_strength * ndh ** c.specular_shininess)[:, None] * light_rgb[None, :]
        img = np.empty((H * W, 3), dtype=np.float32)
        img[:] = srgb_to_linear(np.asarray(c.background_rgb, dtype=np.float32) / 255.0)
        img[hits.index] = lin
        img = img.reshape(H, W, 3)
        if c.color_blur_sigma_px > 0:
            img = cv2.GaussianBlur(img, (0, 0), c.color_blur_sigma_px)
        dn = _linear_to_srgb(img) * np.float32(255.0)
        sigma = np.sqrt(np.float32(c.color_read_noise_dn ** 2) + np.float32(c.color_shot_noise) * dn)
        dn += sigma * rng.standard_normal(dn.shape, dtype=np.float32)
        return np.clip(np.rint(dn), 0, 255).astype(np.uint8)

    def _render_depth(self, T_base_depth: NDArray[np.float64]) -> NDArray[np.uint16]:
        c, rng = self.config, self._rng
        intr = self.depth_intrinsics
        H, W = intr.height, intr.width
        hits = self.world.hits_from(T_base_depth, self._rays_depth_T)
        n_hit = len(hits.index)
        z = hits.t_m * self._rays_depth_T[2, hits.index]
        keep = rng.random(n_hit, dtype=np.float32) < \
            self._depth_keep_table[(hits.cos_incidence * 1023).astype(np.int32)] * np.float32(1 - c.depth_speckle_dropout)
        glossy = self.world.triangle_glossy[hits.triangle]
        if glossy.any():
            keep &= ~glossy | (rng.random(n_hit, dtype=np.float32) >= c.depth_glossy_dropout)
        if c.stereo_baseline_m > 0 and n_hit:
            # The depth frame is the left imager; the right one must see the point too.
            I2 = (T_base_depth @ np.array([c.stereo_baseline_m, 0.0, 0.0, 1.0]))[:3].astype(np.float32)
            to_i2 = I2[:, None] - hits.points
            facing = np.einsum("ij,ij->j", hits.normals, to_i2) > 0
            keep &= facing & ~self.world.segments_blocked(hits.points, to_i2, skip_start_m=c.occlusion_epsilon_m)
        noise = rng.standard_normal((H, W), dtype=np.float32)
        if c.depth_noise_correlation_px > 0:
            s = c.depth_noise_correlation_px
            noise = cv2.GaussianBlur(noise, (_odd_kernel(s), _odd_kernel(s)), s) * np.float32(self._noise_gain)
        sigma = np.float32(c.depth_noise_rel_ref * c.depth_noise_ref_m) * (z / np.float32(c.depth_noise_ref_m)) ** 2
        z_meas = z + sigma * noise.reshape(-1)[hits.index]
        keep &= (z_meas >= c.depth_min_m) & (z_meas <= c.depth_max_m)
        depth = np.zeros(H * W, dtype=np.uint16)
        depth[hits.index[keep]] = np.rint(z_meas[keep] * 1000.0).astype(np.uint16)
        return depth.reshape(H, W)


def _odd_kernel(sigma_px: float) -> int:
    return 2 * int(math.ceil(3.0 * sigma_px)) + 1
