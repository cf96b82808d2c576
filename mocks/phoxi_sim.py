"""Simulated Photoneo PhoXi M: structured-light physics by ray casting against the sim world.

What the model reproduces, and why each part matters to the NBV loop:

* camera rays are cast from the *true* scanner pose (the daemon only knows the nominal one);
* a pixel is measured only if its surface point is also lit by the projector — the projector sits
  ≈ 350 mm beside the camera, so wound walls and rims shadow the pattern (the missing data in steep
  walls and tunnels the seeds show), the projector has its own field of view, and a surface must
  face it;
* dropout rises with the incidence angle to camera and projector (the decoded pattern degrades on
  grazing surfaces) and on glossy labels (higher base dropout, plus saturation where the mirror
  direction of the projector ray points into the camera);
* depth noise acts along the camera ray with σ ∝ distance² (triangulation) growing with incidence,
  ≈ 0.1 mm at 650 mm on diffuse surfaces at normal incidence;
* the range gate 458–1118 mm is applied to the *measured* depth, as the device does;
* normals are estimated from the noisy grid (as the device computes them from its cloud), the
  confidence falls with the predicted noise, the texture is the albedo under the projector's light.

The frame is produced in device-native form (``PhoxiNativeFrame``: millimetres, zeros where
invalid) and converted by the same ``native_to_scanframe`` every real backend uses.

Cost: two Embree passes over the frame (camera rays, then shadow rays to the projector) plus
per-pixel numpy in ``render_threads`` row bands; scratch buffers are reused between frames.
``bench/bench_phoxi_render.py`` prints the breakdown against a bare ``cast_rays`` of the same rays.
Frames are reproducible: the noise of frame k comes from generators seeded by (seed, k, band).
"""

from __future__ import annotations

import asyncio
import math
import threading
import time
from typing import Literal

import cv2
import numpy as np
from numpy.typing import NDArray
from pydantic import Field, model_validator

from woundscan.core.config import StrictModel
from woundscan.core.errors import DeviceBusy
from woundscan.drivers.phoxi.convert import (
    PHOXI_M_BASELINE_M,
    PHOXI_M_BEST_STANDOFF_M,
    PHOXI_M_FULL,
    PHOXI_M_HALF,
    PHOXI_M_RANGE_M,
    TEXTURE_FULL_SCALE,
    PhoxiNativeFrame,
    native_to_scanframe,
)
from woundscan.core.sensors import Scanner
from woundscan.core.transforms import look_at
from woundscan.core.types import PHOXI_M_PROJECTOR_FOV_DEG, CameraIntrinsics, ScanFrame
from woundscan.mocks.world import FailureInjector, FailureKind, RayHits, SimWorld, Workspace, WorldPose, srgb_to_linear


class PhoxiSimConfig(StrictModel):
    """Every knob of the simulated PhoXi M. Defaults model a PhoXi M on skin-like matte surfaces."""

    resolution: Literal["full", "half"] = Field("full", description="2064×1544 (full) or 1032×772 (half)")
    scan_duration_s: float = Field(1.0, ge=0.0, le=30.0,
                                   description="trigger-to-frame time of one scan (before time_scale)")
    time_scale: float = Field(1.0, ge=0.0, le=100.0,
                              description="multiplies every simulated duration (0 = as fast as rendering allows)")
    range_min_m: float = Field(PHOXI_M_RANGE_M[0], ge=0.05, le=5.0, description="nearest measured depth")
    range_max_m: float = Field(PHOXI_M_RANGE_M[1], ge=0.05, le=5.0, description="farthest measured depth")
    baseline_m: float = Field(PHOXI_M_BASELINE_M, ge=0.0, le=1.0,
                              description="projector centre along the scanner x axis")
    projector_crossing_m: float = Field(PHOXI_M_BEST_STANDOFF_M, ge=0.1, le=5.0,
                                        description="depth where the toed-in projector axis crosses the camera axis")
    projector_fov_deg: tuple[float, float] = Field(PHOXI_M_PROJECTOR_FOV_DEG,
                                                   description="projector's full projection angle, horizontal and "
                                                               "vertical, degrees (Photoneo: 47.5 ± 1° x 36.0 ± 2°, "
                                                               "narrower than the camera's 58° x 45°)")
    noise_sigma_ref_m: float = Field(1.0e-4, ge=0.0, le=0.01,
                                     description="depth noise σ along the ray at the reference distance, "
                                                 "diffuse surface, normal incidence to the camera")
    noise_ref_distance_m: float = Field(PHOXI_M_BEST_STANDOFF_M, ge=0.1, le=5.0,
                                        description="distance at which noise_sigma_ref_m holds (σ ∝ d²)")
    noise_incidence_exponent: float = Field(1.0, ge=0.0, le=4.0,
                                            description="σ grows as (1/cos θ_camera)^exponent")
    glossy_noise_factor: float = Field(3.0, ge=1.0, le=50.0, description="σ multiplier on glossy labels")
    dropout_base: float = Field(0.002, ge=0.0, le=1.0, description="dropout probability of a diffuse pixel")
    dropout_glossy_base: float = Field(0.25, ge=0.0, le=1.0, description="dropout probability of a glossy pixel")
    dropout_incidence_50_deg: float = Field(68.0, ge=10.0, le=89.9,
                                            description="incidence angle (camera or projector) with 50 % dropout")
    dropout_incidence_width_deg: float = Field(6.0, gt=0.0, le=30.0,
                                               description="width of the logistic incidence-dropout ramp")
    specular_lobe_deg: float = Field(12.0, gt=0.0, le=60.0,
                                     description="angular radius of the specular highlight on glossy labels")
    specular_dropout: float = Field(0.95, ge=0.0, le=1.0,
                                    description="dropout at the centre of the specular highlight")
    occlusion_epsilon_m: float = Field(2.0e-4, gt=0.0, le=0.01,
                                       description="shadow rays stop this short of the surface (self-hit guard)")
    normal_window_px: int = Field(5, ge=3, le=21, description="odd window of the grid normal estimate")
    normal_depth_jump_m: float = Field(0.004, gt=0.0, le=0.1,
                                       description="neighbours further than this in depth are not used for normals")
    texture_exposure: float = Field(3000.0, ge=0.0, le=TEXTURE_FULL_SCALE * 4,
                                    description="texture DN of a white diffuse surface fully lit at 650 mm")
    texture_ambient: float = Field(0.05, ge=0.0, le=1.0, description="ambient light relative to the projector")
    texture_specular_gain: float = Field(2.0, ge=0.0, le=20.0, description="specular highlight on glossy labels")
    texture_noise_dn: float = Field(8.0, ge=0.0, le=500.0, description="texture read noise σ")
    confidence_max: float = Field(4.0, gt=0.0, le=100.0,
                                  description="confidence = σ_ref/σ (1 = reference quality), clipped to this")
    render_threads: int = Field(2, ge=1, le=16,
                                description="image bands shaded in parallel (frames are reproducible per value)")

    @model_validator(mode="after")
    def _check(self) -> "PhoxiSimConfig":
        if self.range_min_m >= self.range_max_m:
            raise ValueError(f"range_min_m ({self.range_min_m}) must be below range_max_m ({self.range_max_m})")
        if self.normal_window_px % 2 != 1:
            raise ValueError(f"normal_window_px must be odd, got {self.normal_window_px}")
        return self


class PhoxiSim(Scanner):
    """``Scanner`` backend rendering from a ``SimWorld``. See the module docstring for the physics."""

    def __init__(self, world: SimWorld, config: PhoxiSimConfig | None = None, name: str = "phoxi-sim",
                 seed: int | None = None) -> None:
        super().__init__(name)
        self.world = world
        self.config = config or PhoxiSimConfig()
        self._seed = int(world.seed if seed is None else seed)
        self._render_lock = threading.Lock()  # a cancelled scan's render thread may still be running
        self._scanning = False
        self._frame_index = 0
        self.failures = FailureInjector(name, ("scan", "connect"))
        self.last_timing: dict[str, float] = {}
        self._ws = Workspace()

        intr = self.intrinsics
        self._rays_cam_T = np.ascontiguousarray(intr.pixel_rays().reshape(-1, 3).T, dtype=np.float32)
        lin = srgb_to_linear(world.vertex_rgb)
        lum = (lin @ np.array([0.2126, 0.7152, 0.0722], dtype=np.float32)).astype(np.float32)
        self._lum_corners = world.corner_table(lum)

        c = self.config
        # Projector optical frame in the scanner frame: toed in so its axis meets the camera axis.
        self.T_scanner_projector = look_at((c.baseline_m, 0.0, 0.0), (0.0, 0.0, c.projector_crossing_m),
                                           up_hint=(0.0, -1.0, 0.0))
        # the pattern's frustum: half-angle tangents of the documented projection angle
        self._proj_tan = (np.float32(math.tan(math.radians(c.projector_fov_deg[0]) / 2.0)),
                          np.float32(math.tan(math.radians(c.projector_fov_deg[1]) / 2.0)))
        # Per quantised cos(incidence): probability that the pattern decodes, and the noise factor
        # σ_ref/d_ref² · (1/cos θ)^exponent (so σ = table · d²).
        cos_bins = (np.arange(_TABLE_BINS, dtype=np.float64) + 0.5) / (_TABLE_BINS - 1)
        ang = np.degrees(np.arccos(np.clip(cos_bins, 0.0, 1.0)))
        self._keep_table = (1.0 - 1.0 / (1.0 + np.exp(-np.clip(
            (ang - c.dropout_incidence_50_deg) / c.dropout_incidence_width_deg, -60, 60)))).astype(np.float32)
        self._noise_table = (c.noise_sigma_ref_m / c.noise_ref_distance_m ** 2
                             * np.maximum(np.minimum(cos_bins, 1.0), 0.05) ** (-c.noise_incidence_exponent)
                             ).astype(np.float32)

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return PHOXI_M_FULL if self.config.resolution == "full" else PHOXI_M_HALF

    def fail_next(self, n: int = 1, kind: FailureKind = "timeout", operation: str = "scan") -> None:
        """Make the next ``n`` calls of ``operation`` ("scan" or "connect") fail with ``kind``."""
        self.failures.fail_next(n, kind, operation)

    # ---- Device primitives -------------------------------------------------------------------------
    async def _connect(self) -> None:
        await self.failures.check("connect")

    async def _close(self) -> None:
        return None

    async def _scan(self) -> ScanFrame:
        if self._scanning:
            raise DeviceBusy(self.name, "scan", "a scan is already running")
        self._scanning = True
        try:
            await self.failures.check("scan")
            t0 = time.monotonic()
            await self.world.sync()
            pose = self.world.snapshot()
            t_capture = time.time()
            # render and convert off the event loop: a full frame is ~1 s of CPU and the daemon's
            # loop must keep serving the arm watchdog meanwhile
            frame = await asyncio.to_thread(self._render_frame, pose, t_capture)
            remaining = self.config.scan_duration_s * self.config.time_scale - (time.monotonic() - t0)
            if remaining > 0:
                await asyncio.sleep(remaining)
            return frame
        finally:
            self._scanning = False

    def _render_frame(self, pose: WorldPose, timestamp: float) -> ScanFrame:
        return native_to_scanframe(self.render(pose, timestamp), self.intrinsics, device=self.name)

    # ---- the physics ---------------------------------------------------------------------------------
    def restart_frames(self) -> None:
        """Number the next frame 1 again, so it draws the noise the first frame did (an evaluation
        starts every method from the same noise, whatever the methods before it rendered)."""
        with self._render_lock:
            self._frame_index = 0

    def render(self, pose: WorldPose | None = None, timestamp: float | None = None) -> PhoxiNativeFrame:
        """Render one scan synchronously from ``pose`` (default: the world's current true pose)."""
        with self._render_lock:
            return self._render(pose or self.world.snapshot(), time.time() if timestamp is None else timestamp)

    def _render(self, pose: WorldPose, timestamp: float) -> PhoxiNativeFrame:
        c = self.config
        intr = self.intrinsics
        H, W = intr.height, intr.width
        n_px = H * W
        timing: dict[str, float] = {}
        t_start = time.perf_counter()
        mark = _Stopwatch(timing, t_start)
        ws = self._ws
        frame_index = self._frame_index + 1

        T_bs = pose.T_base_scanner
        hits = self.world.hits_from(T_bs, self._rays_cam_T, dense=True, workspace=ws)  # one entry per pixel
        mark("cast_s")

        # Per-pixel physics in row bands on parallel threads (numpy and Embree release the GIL);
        # every band draws from its own generator seeded by (seed, frame, band), so a frame does
        # not depend on thread timing.
        n_bands = max(1, min(c.render_threads, H))
        rows = np.linspace(0, H, n_bands + 1).astype(int)
        pc_T = ws.get("pc", (3, n_px))
        conf = np.empty(n_px, dtype=np.float32)
        tex = np.empty(n_px, dtype=np.float32)
        keep = np.empty(n_px, dtype=bool)
        T_bp = T_bs @ self.T_scanner_projector
        band_timing: list[dict[str, float]] = [{} for _ in range(n_bands)]

        def band(k: int) -> None:
            a, b = rows[k] * W, rows[k + 1] * W
            rng = np.random.default_rng([self._seed, 0x9400, frame_index, k])
            self._shade(hits, slice(a, b), T_bp, rng, pc_T[:, a:b], conf[a:b], tex[a:b], keep[a:b],
                        ws, f"band{k}", band_timing[k])

        _in_parallel(n_bands, band, self.name)
        mark("shade_s")
        for k, v in band_timing[0].items():
            timing[f"band0_{k}"] = v

        valid = keep.reshape(H, W)
        pc_planes = pc_T.reshape(3, H, W)
        depth = pc_planes[2]
        normals = np.empty((H, W, 3), dtype=np.float32)
        halo = 2 * (c.normal_window_px // 2)  # box filter + central difference reach

        def band_normals(k: int) -> None:
            r0, r1 = rows[k], rows[k + 1]
            s0, s1 = max(0, r0 - halo), min(H, r1 + halo)
            sub = CameraIntrinsics(W, s1 - s0, intr.fx, intr.fy, intr.cx, intr.cy - s0)
            n_sub = grid_normals(depth[s0:s1], valid[s0:s1], sub, c.normal_window_px,
                                 c.normal_depth_jump_m * 1000.0, ws, tag=f"band{k}")
            normals[r0:r1] = n_sub[r0 - s0:r1 - s0]

        _in_parallel(n_bands, band_normals, self.name)
        mark("normals_s")
        pc = np.ascontiguousarray(np.moveaxis(pc_planes, 0, -1))
        mark("pack_s")
        timing["total_s"] = time.perf_counter() - t_start
        timing["rays"] = float(n_px)
        timing["hits"] = float(np.count_nonzero(hits.hit))
        timing["valid"] = float(np.count_nonzero(keep))
        self.last_timing = timing
        self._frame_index = frame_index
        return PhoxiNativeFrame(point_cloud_mm=pc, normal_map=normals, confidence_map=conf.reshape(H, W),
                                texture=tex.reshape(H, W), depth_map_mm=pc[..., 2].copy(),
                                frame_index=frame_index, timestamp=timestamp)

    def _shade(self, hits: RayHits, px: slice, T_bp: NDArray[np.float64], rng: np.random.Generator,
               pc_out: NDArray[np.float32], conf_out: NDArray[np.float32], tex_out: NDArray[np.float32],
               keep_out: NDArray[np.bool_], ws: Workspace, tag: str, timing: dict[str, float]) -> None:
        """Projector visibility, texture, decoding, noise and range gate for the pixels ``px``;
        writes the band's point cloud (mm, 0 where invalid), confidence, texture and validity."""
        c = self.config
        f32 = np.float32
        mark = _Stopwatch(timing, time.perf_counter())
        nrm, d_c, pts = hits.normals[:, px], hits.directions[:, px], hits.points[:, px]
        t_m, cos_c, tri, hit = hits.t_m[px], hits.cos_incidence[px], hits.triangle[px], hits.hit[px]
        rays_cam = self._rays_cam_T[:, px]
        n = len(t_m)

        # --- the projector: lit = inside its frustum, facing it, and nothing in between --------------
        P = T_bp[:3, 3].astype(f32)
        to_proj = np.subtract(P[:, None], pts, out=ws.get(f"{tag}.to_proj", (3, n)))  # surface → projector
        d2_proj = to_proj[0] * to_proj[0]
        d2_proj += to_proj[1] * to_proj[1]
        d2_proj += to_proj[2] * to_proj[2]
        d_proj = np.sqrt(d2_proj)
        cos_p = nrm[0] * to_proj[0]
        cos_p += nrm[1] * to_proj[1]
        cos_p += nrm[2] * to_proj[2]
        cos_p /= np.maximum(d_proj, f32(1e-9))
        # surface point in the projector frame
        in_proj = np.matmul((-T_bp[:3, :3].T).astype(f32), to_proj, out=ws.get(f"{tag}.in_proj", (3, n)))
        zp = in_proj[2]
        lit = cos_p > 0  # (a miss has a zero normal: never lit)
        lit &= np.abs(in_proj[0]) < self._proj_tan[0] * zp
        lit &= np.abs(in_proj[1]) < self._proj_tan[1] * zp
        del in_proj, zp
        li = np.flatnonzero(lit)
        mark("projector_s")
        if len(li) > 0.8 * n:
            # from each point towards the projector: anything in between shadows the point (when
            # nearly every pixel is a candidate, testing them all beats gathering the candidates)
            lit &= ~self.world.segments_blocked(pts, to_proj, None, skip_start_m=c.occlusion_epsilon_m)
        elif len(li):
            lit[li[self.world.segments_blocked(pts, to_proj, li, skip_start_m=c.occlusion_epsilon_m)]] = False
        mark("shadow_s")
        np.clip(cos_p, 0.0, 1.0, out=cos_p)

        # --- glossy surfaces: highlight where the projector's mirror ray enters the camera -----------
        gi = np.flatnonzero(self.world.triangle_glossy[tri])
        highlight = None
        if len(gi):
            w_in = to_proj[:, gi] / d_proj[gi]
            refl = 2.0 * cos_p[gi] * nrm[:, gi] - w_in
            cos_spec = -np.einsum("ij,ij->j", refl, d_c[:, gi])
            ang = np.degrees(np.arccos(np.clip(cos_spec, -1.0, 1.0)))
            highlight = (np.exp(-(ang / c.specular_lobe_deg) ** 2) * lit[gi]).astype(f32)
        del to_proj

        # --- texture: every pixel the camera sees, lit by the projector (plus ambient) ---------------
        tex_v = self.world.interpolate(self._lum_corners, tri, hits.uv[:, px])  # linear albedo
        irr = cos_p * f32(PHOXI_M_BEST_STANDOFF_M ** 2)
        irr /= np.maximum(d2_proj, f32(1e-6))
        irr *= lit
        irr += f32(c.texture_ambient)
        tex_v *= irr
        if highlight is not None:
            tex_v[gi] += f32(c.texture_specular_gain) * highlight
        tex_v *= f32(c.texture_exposure)
        tex_v *= hit
        noise = rng.standard_normal(n, dtype=f32)
        noise *= f32(c.texture_noise_dn)
        tex_v += noise
        np.clip(tex_v, 0.0, TEXTURE_FULL_SCALE, out=tex_out)
        del irr, d2_proj, d_proj, tex_v, noise
        mark("texture_s")

        # --- which pixels decode: incidence to camera and projector, gloss, specular saturation -------
        ic = (cos_c * f32(_TABLE_BINS - 1)).astype(np.int32)
        ip = (cos_p * f32(_TABLE_BINS - 1)).astype(np.int32)
        p_keep = self._keep_table[ic]
        p_keep *= self._keep_table[ip]
        p_keep *= f32(1.0 - c.dropout_base)
        if highlight is not None:
            p_keep[gi] *= f32((1.0 - c.dropout_glossy_base) / max(1.0 - c.dropout_base, 1e-9)) \
                * (1.0 - f32(c.specular_dropout) * highlight)
        keep = keep_out
        np.less(rng.random(n, dtype=f32), p_keep, out=keep)
        keep &= lit
        del p_keep, ip, lit

        # --- range noise along the ray, then the device's range gate on the measured depth -----------
        sigma = t_m * t_m
        sigma *= self._noise_table[ic]  # = σ_ref/d_ref² · incidence factor, so σ = table · d²
        if highlight is not None:
            sigma[gi] *= f32(c.glossy_noise_factor)
        r_meas = rng.standard_normal(n, dtype=f32)
        r_meas *= sigma
        r_meas += t_m
        z_meas = r_meas * rays_cam[2]
        keep &= z_meas >= f32(c.range_min_m)
        keep &= z_meas <= f32(c.range_max_m)
        del z_meas
        mark("decode_s")

        # --- the device's organised output (mm, zeros where invalid) ---------------------------------
        np.maximum(sigma, f32(1e-12), out=sigma)
        np.divide(f32(c.noise_sigma_ref_m), sigma, out=conf_out)
        np.minimum(conf_out, f32(c.confidence_max), out=conf_out)
        conf_out *= keep
        r_meas *= f32(1000.0)
        r_meas *= keep
        np.multiply(rays_cam, r_meas, out=pc_out)
        mark("scatter_s")


def _in_parallel(n: int, fn, name: str) -> None:
    """``fn(0) … fn(n-1)`` on n threads (this one included); the first exception is re-raised here."""
    errors: list[BaseException] = []

    def run(k: int) -> None:
        try:
            fn(k)
        except BaseException as e:
            errors.append(e)

    helpers = [threading.Thread(target=run, args=(k,), name=f"{name}-band{k}", daemon=True) for k in range(1, n)]
    for t in helpers:
        t.start()
    run(0)
    for t in helpers:
        t.join()
    if errors:
        raise errors[0]


class _Stopwatch:
    """Records the time since the previous mark under a name (the bench prints the breakdown)."""

    def __init__(self, out: dict[str, float], t0: float) -> None:
        self.out, self.t = out, t0

    def __call__(self, name: str) -> None:
        now = time.perf_counter()
        self.out[name] = now - self.t
        self.t = now


# Incidence-dependent quantities are looked up by quantised cosine (1/1023 steps: < 0.06° near
# grazing, where the ramps live) — a table gather is ~10× cheaper than arccos + exp per pixel.
_TABLE_BINS = 1024


def grid_normals(depth: NDArray[np.float32], valid: NDArray[np.bool_], intrinsics: CameraIntrinsics,
                 window_px: int, depth_jump: float, workspace: Workspace | None = None,
                 tag: str = "normals") -> NDArray[np.float32]:
    """Normals of an organised cloud the way a structured-light device computes them: from the
    measured depth map, smoothed over ``window_px`` (valid pixels only), differentiated
    ``h = window_px // 2`` pixels either side (one-sided where a neighbour has no data or lies
    across a depth jump larger than ``depth_jump``).

    For the pinhole point P(u, v) = z·((u−cx)/fx, (v−cy)/fy, 1) the tangents' cross product is
    ∝ (fx·z_u, fy·z_v, −((u−cx)·z_u + (v−cy)·z_v + z)), which faces the camera by construction.
    Returns H×W×3 unit vectors in the optical frame, zeros where invalid; a valid pixel with no
    usable neighbour along u or v gets the reversed view ray (the only direction its data supports).
    ``depth`` and ``depth_jump`` share units.
    """
    H, W = valid.shape
    h = window_px // 2
    k = (window_px, window_px)
    ws = workspace or Workspace()
    f32 = np.float32
    cnt = cv2.boxFilter(valid.astype(f32), -1, k, normalize=False, borderType=cv2.BORDER_CONSTANT)
    zs = cv2.boxFilter(np.ascontiguousarray(depth), -1, k, normalize=False,
                       borderType=cv2.BORDER_CONSTANT)  # depth is 0 where invalid
    ok = cnt > 0.5
    np.maximum(cnt, f32(1.0), out=cnt)
    zs /= cnt
    zp = ws.get(f"{tag}.zp", (H + 2 * h, W + 2 * h))
    okp = ws.get(f"{tag}.okp", (H + 2 * h, W + 2 * h), bool)
    zp[:h], zp[H + h:], zp[:, :h], zp[:, W + h:] = 0.0, 0.0, 0.0, 0.0
    okp[:h], okp[H + h:], okp[:, :h], okp[:, W + h:] = False, False, False, False
    zp[h:H + h, h:W + h] = zs
    okp[h:H + h, h:W + h] = ok

    def derivative(fwd: tuple[slice, slice], bwd: tuple[slice, slice]) -> NDArray[np.float32]:
        zf, zb = zp[fwd], zp[bwd]
        gf = okp[fwd] & (np.abs(zf - zs) < depth_jump)
        gb = okp[bwd] & (np.abs(zs - zb) < depth_jump)
        d = np.where(gf, zf, zs)
        d -= np.where(gb, zb, zs)
        span = gf.astype(f32)
        span += gb
        span *= f32(h)
        with np.errstate(invalid="ignore", divide="ignore"):
            d /= span  # 0/0 = NaN marks "no usable neighbour on either side"
        return d

    z_u = derivative((slice(h, H + h), slice(2 * h, W + 2 * h)), (slice(h, H + h), slice(0, W)))
    z_v = derivative((slice(2 * h, H + 2 * h), slice(h, W + h)), (slice(0, H), slice(h, W + h)))
    du = (np.arange(W, dtype=f32) - f32(intrinsics.cx))[None, :]
    dv = (np.arange(H, dtype=f32) - f32(intrinsics.cy))[:, None]
    nz = du * z_u
    nz += dv * z_v
    nz += zs
    np.negative(nz, out=nz)
    nx = z_u
    nx *= f32(intrinsics.fx)
    ny = z_v
    ny *= f32(intrinsics.fy)
    nn = nx * nx
    nn += ny * ny
    nn += nz * nz
    np.sqrt(nn, out=nn)
    with np.errstate(invalid="ignore", divide="ignore"):
        np.divide(f32(1.0), nn, out=nn)
    out = np.empty((H, W, 3), dtype=f32)
    np.multiply(nx, nn, out=out[..., 0])
    np.multiply(ny, nn, out=out[..., 1])
    np.multiply(nz, nn, out=out[..., 2])
    bad = valid & ~np.isfinite(nn)
    if bad.any():
        yy, xx = np.nonzero(bad)
        r = np.stack([(xx - intrinsics.cx) / intrinsics.fx, (yy - intrinsics.cy) / intrinsics.fy,
                      np.ones(len(xx))], axis=-1)
        out[yy, xx] = -r / np.linalg.norm(r, axis=1, keepdims=True)
    out[~valid] = 0.0
    return out


__all__ = ["PhoxiSim", "PhoxiSimConfig", "grid_normals"]
