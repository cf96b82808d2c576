"""The simulated bench's single source of truth: scene geometry, true calibration, true arm pose.

Every simulated sensor renders from here. The daemon is only ever told the *nominal* calibration
(``calib_nominal``) and measured joint angles; the sensors look through the *true* one
(``calib_true`` = nominal + injected hand-eye / colour-depth error) from the *true* flange pose
(``fk_true`` = the kinematic model with injected joint offsets), so registration has real work to
do (DESIGN.md "The sim must be honest").

The scene is converted to the base frame once and put into one Open3D ``RaycastingScene``;
all ray casting (PhoXi camera and projector rays, vision-module colour, depth and second-imager
rays) goes through :meth:`SimWorld.hits_from` / :meth:`SimWorld.segments_blocked` (or the plain
:meth:`SimWorld.cast` / :meth:`SimWorld.occluded`), in chunks that let other threads run.

The simulated arm runs in its own process; the bench wiring hands the world a coroutine that
fetches the arm's true joint state (``set_truth_source``) and each sensor calls ``await sync()``
before it renders.
"""

from __future__ import annotations

import asyncio
import math
import threading
import time
from dataclasses import dataclass
from typing import Any, Awaitable, Callable, Literal, Sequence

import numpy as np
import open3d as o3d
from numpy.typing import ArrayLike, NDArray
from pydantic import Field

from woundscan.core.config import StrictModel
from woundscan.core.errors import BadFrame, ConfigError, DeviceDisconnected, DeviceError, DeviceTimeout
from woundscan.core.transforms import check_T, inv, look_at, make_T, perturb
from woundscan.core.types import Calibration, default_calibration
from woundscan.mocks.scene import Scene

FkCallable = Callable[[NDArray[np.float64]], NDArray[np.float64]]
TruthSource = Callable[[], Awaitable[Any]]


class SimErrorConfig(StrictModel):
    """Calibration errors injected into the simulated bench (true = nominal ∘ error).

    Defaults are what a freshly hand-eye-calibrated station typically still has (≈ 1 mm / 0.2°).
    Every magnitude is exact (``woundscan.core.transforms.perturb``); the direction is drawn from the
    world's seeded RNG, so one seed always gives the same bench.
    """

    hand_eye_translation_m: float = Field(0.001, ge=0.0, le=0.05,
                                          description="PhoXi hand-eye (T_flange_scanner) translation error")
    hand_eye_rotation_deg: float = Field(0.2, ge=0.0, le=10.0,
                                         description="PhoXi hand-eye (T_flange_scanner) rotation error")
    vision_translation_m: float = Field(0.002, ge=0.0, le=0.05,
                                        description="vision-module colour frame (T_flange_color) translation error")
    vision_rotation_deg: float = Field(0.3, ge=0.0, le=10.0,
                                       description="vision-module colour frame (T_flange_color) rotation error")
    color_depth_translation_m: float = Field(0.001, ge=0.0, le=0.05,
                                             description="colour/depth misregistration (T_color_depth) translation")
    color_depth_rotation_deg: float = Field(0.3, ge=0.0, le=10.0,
                                            description="colour/depth misregistration (T_color_depth) rotation")
    joint_offset_sigma_deg: float = Field(0.02, ge=0.0, le=2.0,
                                          description="σ of the per-joint zero-offset error of the true kinematics")

    @classmethod
    def none(cls) -> "SimErrorConfig":
        """A perfectly calibrated bench (true == nominal), for tests that need exact geometry."""
        return cls(hand_eye_translation_m=0.0, hand_eye_rotation_deg=0.0, vision_translation_m=0.0,
                   vision_rotation_deg=0.0, color_depth_translation_m=0.0, color_depth_rotation_deg=0.0,
                   joint_offset_sigma_deg=0.0)


@dataclass(frozen=True)
class WorldPose:
    """The true sensor poses at one instant; a render uses one snapshot so a concurrent move can't tear it."""

    T_base_flange: NDArray[np.float64]
    T_base_scanner: NDArray[np.float64]
    T_base_color: NDArray[np.float64]
    T_base_depth: NDArray[np.float64]
    q: NDArray[np.float64] | None
    stamp: float  # time.time() of the last update of the true pose


@dataclass
class RayHits:
    """First hits of a bundle of rays cast from one optical centre.

    Vectors are stored as 3×N (structure of arrays): at PhoXi resolution elementwise maths on
    contiguous rows is several times faster than on N×3. Compressed form (``index`` given): only
    the rays that hit, ``index`` says which. Dense form (``index`` None): one entry per input ray,
    ``hit`` marks the hits and misses carry t = 0, zero normals and triangle 0 — no gathers or
    scatters, the cheapest layout when (as usual) nearly every ray hits.

    ``t_m`` range along the (unit) ray; ``points`` base frame; ``directions`` unit ray directions
    in the base frame; ``normals`` unit triangle normals in the base frame turned to face the
    camera; ``cos_incidence`` between the normal and the reversed ray; ``triangle`` hit triangle
    ids; ``uv`` (2×N) Open3D's barycentric coordinates of the hit in its triangle.
    """

    index: NDArray[np.int64] | None
    hit: NDArray[np.bool_]
    t_m: NDArray[np.float32]
    points: NDArray[np.float32]
    directions: NDArray[np.float32]
    normals: NDArray[np.float32]
    cos_incidence: NDArray[np.float32]
    triangle: NDArray[np.uint32]
    uv: NDArray[np.float32]
    n_rays: int

    def __len__(self) -> int:
        return len(self.t_m)


# Rays per Open3D call: ~10–50 ms of ray casting each, so the GIL (which Open3D's bindings hold
# throughout) is free often enough for an event loop, while each call still feeds Embree's threads.
_RAY_CHUNK = 1 << 16


class Workspace:
    """Scratch arrays a renderer reuses from one render to the next (it renders one frame at a time).

    A fresh array of tens of MB is mapped anew by the allocator on every render and costs a page
    fault per page on first touch; at PhoXi resolution that was about a third of the render's CPU time.
    """

    def __init__(self) -> None:
        self._buffers: dict[str, np.ndarray] = {}

    def get(self, name: str, shape: tuple[int, ...], dtype: Any = np.float32) -> np.ndarray:
        a = self._buffers.get(name)
        if a is None or a.shape != tuple(shape) or a.dtype != np.dtype(dtype):
            a = np.empty(shape, dtype=dtype)
            self._buffers[name] = a
        return a


class SimWorld:
    """Scene + true calibration + true arm configuration. See the module docstring."""

    def __init__(self, scene: Scene, calib_true: Calibration, calib_nominal: Calibration,
                 fk_true: FkCallable | None = None, seed: int = 0, name: str = "sim-world") -> None:
        self.name = name
        self.scene = scene
        self.calib_true = calib_true.copy()
        self.calib_nominal = calib_nominal.copy()
        self.fk_true = fk_true
        self.seed = int(seed)
        # Injected per-joint zero offsets of fk_true (make_world fills this in; informational).
        self.joint_offsets_rad: NDArray[np.float64] | None = None

        V = np.asarray(scene.vertices_base(), dtype=np.float64)
        F = np.asarray(scene.triangles)
        if V.ndim != 2 or V.shape[1] != 3 or len(V) == 0:
            raise ConfigError(f"scene {scene.name!r}: vertices must be a non-empty N×3 array, got {V.shape}")
        if F.ndim != 2 or F.shape[1] != 3 or len(F) == 0:
            raise ConfigError(f"scene {scene.name!r}: triangles must be a non-empty M×3 array, got {F.shape}")
        if F.min() < 0 or F.max() >= len(V):
            raise ConfigError(f"scene {scene.name!r}: triangle indices outside 0..{len(V) - 1}")
        if not np.all(np.isfinite(V)):
            raise ConfigError(f"scene {scene.name!r}: vertices contain NaN or infinite values")
        self.vertices_base = V
        self.triangles = F.astype(np.int64)
        self.triangle_labels = scene.triangle_labels()
        self.triangle_glossy = np.isin(self.triangle_labels, np.asarray(scene.glossy_labels, dtype=np.int64))
        cols = np.asarray(scene.colors, dtype=np.float32)
        if cols.shape != (len(V), 3):
            raise ConfigError(f"scene {scene.name!r}: colors must be {(len(V), 3)}, got {cols.shape}")
        self.vertex_rgb = cols / np.float32(255.0)  # sRGB-encoded albedo, 0..1

        self._rc = o3d.t.geometry.RaycastingScene()
        self._rc.add_triangles(o3d.core.Tensor(V.astype(np.float32)),
                               o3d.core.Tensor(self.triangles.astype(np.uint32)))
        # The BVH is committed lazily on the first query; do it now, single-threaded, so two sensors
        # rendering concurrently never race on the commit.
        self._rc.cast_rays(o3d.core.Tensor(np.array([[0, 0, 0, 0, 0, 1]], dtype=np.float32)))

        self._lock = threading.Lock()
        self._q: NDArray[np.float64] | None = None
        self._stamp = time.time()
        self._truth_source: TruthSource | None = None
        # Until someone places the arm, the nominal scanner looks straight down at the scene's
        # start point from the best standoff — a sensible snapshot, never an undefined pose.
        self._T_base_flange = self.flange_for_scanner_pose(
            self.scanner_pose_looking_at(np.asarray(scene.start_look_at, dtype=np.float64), 0.65))

    # ---- placing the arm -------------------------------------------------------------------------
    def set_T_base_flange(self, T_base_flange: ArrayLike) -> None:
        """Place the flange directly (snapshots, tests). The joint configuration becomes unknown."""
        T = check_T(T_base_flange, "SimWorld.set_T_base_flange").copy()
        with self._lock:
            self._T_base_flange = T
            self._q = None
            self._stamp = time.time()

    def set_joint_positions(self, q: ArrayLike) -> None:
        """Set the true joint configuration; the flange follows through the true kinematics."""
        if self.fk_true is None:
            raise ConfigError(f"{self.name}: no kinematic model (fk_true) — place the flange with set_T_base_flange")
        qa = np.asarray(q, dtype=np.float64).reshape(-1).copy()
        if not np.all(np.isfinite(qa)):
            raise ValueError(f"{self.name}: joint positions contain NaN or infinite values")
        T = check_T(self.fk_true(qa), f"{self.name}: fk_true(q)").copy()
        with self._lock:
            self._T_base_flange = T
            self._q = qa
            self._stamp = time.time()

    def set_truth_source(self, source: TruthSource | None) -> None:
        """``source()`` returns the arm's true joint positions (7 floats) or a 4×4 ``T_base_flange``."""
        self._truth_source = source

    async def sync(self, timeout_s: float = 2.0) -> None:
        """Pull the arm's true state from the truth source (if any) so the next render sees it."""
        if self._truth_source is None:
            return
        try:
            state = await asyncio.wait_for(self._truth_source(), timeout_s)
        except (asyncio.TimeoutError, TimeoutError) as e:
            raise DeviceTimeout(self.name, "sync", f"arm truth source gave no state within {timeout_s:.3g} s") from e
        except DeviceError:
            raise
        except Exception as e:
            raise DeviceError(self.name, "sync", f"arm truth source failed: {type(e).__name__}: {e}") from e
        a = np.asarray(state, dtype=np.float64)
        if a.shape == (4, 4):
            self.set_T_base_flange(a)
        else:
            self.set_joint_positions(a)

    # ---- the truth -------------------------------------------------------------------------------
    def snapshot(self) -> WorldPose:
        with self._lock:
            T_bf = self._T_base_flange.copy()
            q = None if self._q is None else self._q.copy()
            stamp = self._stamp
        c = self.calib_true
        T_bc = T_bf @ c.T_flange_color
        return WorldPose(T_bf, T_bf @ c.T_flange_scanner, T_bc, T_bc @ c.T_color_depth, q, stamp)

    @property
    def q_true(self) -> NDArray[np.float64] | None:
        with self._lock:
            return None if self._q is None else self._q.copy()

    @property
    def T_base_flange_true(self) -> NDArray[np.float64]:
        return self.snapshot().T_base_flange

    @property
    def T_base_scanner_true(self) -> NDArray[np.float64]:
        return self.snapshot().T_base_scanner

    @property
    def T_base_color_true(self) -> NDArray[np.float64]:
        return self.snapshot().T_base_color

    @property
    def T_base_depth_true(self) -> NDArray[np.float64]:
        return self.snapshot().T_base_depth

    def nominal_poses(self, T_base_flange: ArrayLike | None = None) -> dict[str, NDArray[np.float64]]:
        """What the daemon would compute from a flange pose with the nominal calibration."""
        T_bf = self.T_base_flange_true if T_base_flange is None else np.asarray(T_base_flange, np.float64)
        c = self.calib_nominal
        return {"T_base_flange": T_bf, "T_base_scanner": T_bf @ c.T_flange_scanner,
                "T_base_color": T_bf @ c.T_flange_color, "T_base_depth": T_bf @ c.T_flange_depth}

    # ---- placement helpers (snapshots, tests) ---------------------------------------------------
    @staticmethod
    def scanner_pose_looking_at(target: ArrayLike, standoff_m: float,
                                view_normal: ArrayLike | None = None) -> NDArray[np.float64]:
        """Optical-frame pose ``standoff_m`` from ``target`` along ``view_normal`` (default: straight down
        onto the target, i.e. the camera above it), looking at it."""
        if not (standoff_m > 0):
            raise ValueError(f"standoff must be positive, got {standoff_m}")
        n = np.array([0.0, 0.0, 1.0]) if view_normal is None else np.asarray(view_normal, dtype=np.float64)
        nn = np.linalg.norm(n)
        if not np.isfinite(nn) or nn < 1e-9:
            raise ValueError("view normal must be a non-zero vector")
        target = np.asarray(target, dtype=np.float64)
        # Image "up" towards the robot's far side (+x) keeps snapshots of the bed consistently oriented.
        return look_at(target + n / nn * standoff_m, target, up_hint=(1.0, 0.0, 0.0))

    def flange_for_scanner_pose(self, T_base_scanner: ArrayLike, nominal: bool = True) -> NDArray[np.float64]:
        """The flange pose that puts the (nominal or true) scanner frame at ``T_base_scanner``."""
        c = self.calib_nominal if nominal else self.calib_true
        return np.asarray(T_base_scanner, dtype=np.float64) @ inv(c.T_flange_scanner)

    # ---- ray casting ------------------------------------------------------------------------------
    def cast(self, rays: NDArray[np.float32], workspace: Workspace | None = None) -> dict[str, NDArray]:
        """Open3D ``cast_rays`` on N×6 float32 rays; returns numpy arrays (t_hit inf on a miss).

        Open3D's bindings hold the GIL for the whole call, so a PhoXi frame (3.2 M rays) would
        freeze the daemon's event loop for up to a second; the rays go in chunks so other threads
        run in between. With a ``workspace`` the outputs live in its buffers.
        """
        r = np.ascontiguousarray(rays, dtype=np.float32)
        n = len(r)
        ws = workspace or Workspace()
        out = {"t_hit": ws.get("cast.t", (n,)), "primitive_ids": ws.get("cast.ids", (n,), np.uint32),
               "primitive_uvs": ws.get("cast.uv", (n, 2)), "primitive_normals": ws.get("cast.n", (n, 3))}
        for i in range(0, n, _RAY_CHUNK):
            res = self._rc.cast_rays(o3d.core.Tensor.from_numpy(r[i:i + _RAY_CHUNK]))
            for k, a in out.items():
                a[i:i + _RAY_CHUNK] = res[k].numpy()
        return out

    def occluded(self, rays: NDArray[np.float32], tnear: float = 0.0, tfar: float = math.inf) -> NDArray[np.bool_]:
        """Open3D ``test_occlusions``: does anything lie on each ray between tnear and tfar
        (in units of the ray direction's length)? Chunked for the same reason as ``cast``."""
        r = np.ascontiguousarray(rays, dtype=np.float32)
        out = np.empty(len(r), dtype=bool)
        for i in range(0, len(r), _RAY_CHUNK):
            chunk = o3d.core.Tensor.from_numpy(r[i:i + _RAY_CHUNK])
            out[i:i + _RAY_CHUNK] = self._rc.test_occlusions(chunk, tnear=tnear, tfar=tfar).numpy()
        return out

    def segments_blocked(self, start: NDArray[np.float32], vec_T: NDArray[np.float32],
                         index: NDArray[np.int64] | None = None, skip_start_m: float = 0.0,
                         skip_end_m: float = 0.0) -> NDArray[np.bool_]:
        """Does the scene cut the segment ``start → start + vec_T[:, i]`` (``vec_T`` 3×N; ``start``
        a 3-vector or 3×N per-segment starts; optionally only the columns ``index``)?

        At least ``skip_start_m`` / ``skip_end_m`` at either end are ignored (so the surface a
        segment starts or ends on does not block it; longer segments skip proportionally more).
        The rays are assembled chunk by chunk (cache-sized, no full N×6 copy) and cast
        unnormalised, so every segment spans t ∈ [0, 1] and one scalar tnear/tfar serves all.
        """
        cols = np.arange(vec_T.shape[1]) if index is None else index
        n = len(cols)
        out = np.empty(n, dtype=bool)
        if n == 0:
            return out
        v = vec_T if index is None else vec_T[:, cols]
        length = np.sqrt(np.einsum("ij,ij->j", v, v))
        tnear = skip_start_m / max(float(length.min()), 1e-9)
        tfar = 1.0 - skip_end_m / max(float(length.max()), 1e-9)
        per_ray_start = np.ndim(start) == 2
        buf = np.empty((min(n, _RAY_CHUNK), 6), dtype=np.float32)
        if not per_ray_start:
            buf[:, :3] = start
        for i in range(0, n, _RAY_CHUNK):
            c = cols[i:i + _RAY_CHUNK]
            b = buf[:len(c)]
            if per_ray_start:
                b[:, :3] = start[:, c].T
            b[:, 3:] = vec_T[:, c].T
            out[i:i + len(c)] = self._rc.test_occlusions(o3d.core.Tensor.from_numpy(b), tnear=tnear,
                                                         tfar=tfar).numpy()
        return out

    def distance_to_surface(self, points: ArrayLike) -> NDArray[np.float32]:
        """Unsigned distance of base-frame points to the scene mesh (ground-truth checks)."""
        p = np.ascontiguousarray(np.asarray(points, dtype=np.float32).reshape(-1, 3))
        return self._rc.compute_distance(o3d.core.Tensor(p)).numpy()

    def hits_from(self, T_base_cam: NDArray[np.float64], rays_cam_T: NDArray[np.float32],
                  dense: bool = False, workspace: Workspace | None = None) -> RayHits:
        """Cast rays from the optical centre of ``T_base_cam`` along ``rays_cam_T`` (3×N unit
        directions in the optical frame); see ``RayHits`` for the compressed and dense forms.

        With a ``workspace`` the dense result's vectors live in its buffers (valid until the next
        call with that workspace). Rays are assembled and results transposed chunk by chunk, in
        cache-sized pieces (Open3D takes and returns N×k arrays, the maths here wants k×N).
        """
        ws = workspace or Workspace()
        R = np.asarray(T_base_cam[:3, :3], dtype=np.float32)
        C = np.asarray(T_base_cam[:3, 3], dtype=np.float32)
        n_rays = rays_cam_T.shape[1]
        d_T = np.matmul(R, rays_cam_T, out=ws.get("hits.d", (3, n_rays)))
        t = ws.get("hits.t", (n_rays,))
        tri = ws.get("hits.tri", (n_rays,), np.uint32)
        uv = ws.get("hits.uv", (2, n_rays))
        nrm = ws.get("hits.n", (3, n_rays))
        buf = ws.get("hits.rays", (min(n_rays, _RAY_CHUNK), 6))
        buf[:, :3] = C
        for i in range(0, n_rays, _RAY_CHUNK):
            j = min(i + _RAY_CHUNK, n_rays)
            b = buf[:j - i]
            b[:, 3:] = d_T[:, i:j].T
            res = self._rc.cast_rays(o3d.core.Tensor.from_numpy(b))
            t[i:j] = res["t_hit"].numpy()
            tri[i:j] = res["primitive_ids"].numpy()
            uv[:, i:j] = res["primitive_uvs"].numpy().T
            nrm[:, i:j] = res["primitive_normals"].numpy().T
        hit = np.isfinite(t)
        idx = None
        if not hit.all():
            if dense:
                miss = ~hit
                t[miss] = 0.0
                tri[miss] = 0  # Open3D: zero normal and uv on a miss; the id must still index arrays
            else:
                idx = np.flatnonzero(hit)
                t, d_T, nrm, tri, uv = t[idx], d_T[:, idx], nrm[:, idx], tri[idx], uv[:, idx]
                hit = np.ones(len(idx), dtype=bool)
        if idx is None and not dense:
            idx = np.arange(n_rays)
        pts = np.multiply(d_T, t, out=ws.get("hits.pts", d_T.shape))
        pts += C[:, None]
        # Open3D returns unit geometric normals; triangle winding is arbitrary in scene files, and
        # the surface we see faces us.
        cos_i = nrm[0] * d_T[0]
        cos_i += nrm[1] * d_T[1]
        cos_i += nrm[2] * d_T[2]
        flip = np.where(cos_i > 0, np.float32(-1.0), np.float32(1.0))
        nrm *= flip
        np.abs(cos_i, out=cos_i)
        np.minimum(cos_i, np.float32(1.0), out=cos_i)
        return RayHits(idx, hit, t, pts, d_T, nrm, cos_i, tri, uv, n_rays)

    def corner_table(self, values: ArrayLike) -> NDArray:
        """A per-vertex quantity (N or N×C) laid out per triangle corner (3×M or 3×M×C), so that
        interpolating it at hits costs three gathers instead of a triangle lookup plus three."""
        v = np.asarray(values)
        return np.stack([v[self.triangles[:, j]] for j in range(3)])

    @staticmethod
    def interpolate(corners: NDArray, triangle: NDArray[np.int64], uv: NDArray[np.float32]) -> NDArray:
        """Barycentric interpolation of a ``corner_table`` at hit points (``uv`` 2×N, Embree/Open3D
        convention: p = (1-u-v)·v0 + u·v1 + v·v2)."""
        v0, v1, v2 = corners[0][triangle], corners[1][triangle], corners[2][triangle]
        u, w = uv[0], uv[1]
        if v0.ndim == 2:
            u, w = u[:, None], w[:, None]
        v1 -= v0
        v1 *= u
        v2 -= v0
        v2 *= w
        v0 += v1
        v0 += v2
        return v0


def srgb_to_linear(c: ArrayLike) -> NDArray[np.float32]:
    """sRGB-encoded 0..1 values (scene vertex colours) to linear light, where shading is physical."""
    c = np.asarray(c, dtype=np.float32)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4).astype(np.float32)


# ---- failure injection, shared by the simulated sensors ---------------------------------------------
FailureKind = Literal["timeout", "disconnect", "bad_frame"]
_FAILURE_KINDS = ("timeout", "disconnect", "bad_frame")


class FailureInjector:
    """Queued failures for a simulated device: ``fail_next(n, kind, operation)``.

    ``timeout`` never returns (the caller's timeout must fire); ``disconnect`` raises
    ``DeviceDisconnected``; ``bad_frame`` raises ``BadFrame``. Each queued failure is consumed by
    one call of the named operation.
    """

    def __init__(self, device: str, operations: Sequence[str]) -> None:
        self.device = device
        self._operations = tuple(operations)
        self._queue: dict[str, list[str]] = {op: [] for op in self._operations}
        self._lock = threading.Lock()

    def fail_next(self, n: int = 1, kind: FailureKind = "timeout", operation: str | None = None) -> None:
        op = operation or self._operations[0]
        if op not in self._queue:
            raise ValueError(f"{self.device}: can only inject failures into {self._operations}, not {op!r}")
        if kind not in _FAILURE_KINDS:
            raise ValueError(f"{self.device}: failure kind must be one of {_FAILURE_KINDS}, not {kind!r}")
        if n < 0:
            raise ValueError(f"{self.device}: n must be >= 0, got {n}")
        with self._lock:
            self._queue[op].extend([kind] * n)

    def clear(self) -> None:
        with self._lock:
            for q in self._queue.values():
                q.clear()

    def pending(self, operation: str | None = None) -> int:
        with self._lock:
            if operation is None:
                return sum(len(q) for q in self._queue.values())
            return len(self._queue.get(operation, ()))

    async def check(self, operation: str) -> None:
        with self._lock:
            q = self._queue.get(operation)
            kind = q.pop(0) if q else None
        if kind is None:
            return
        if kind == "timeout":
            await asyncio.Event().wait()  # a hung device: only the caller's timeout ends this
        if kind == "disconnect":
            raise DeviceDisconnected(self.device, operation, "link lost (simulated)")
        raise BadFrame(self.device, operation, "device returned a corrupt frame (simulated)")


# ---- building a world ------------------------------------------------------------------------------
class _LazyGen3Fk:
    """The Gen3 kinematic model, imported on first use (pinocchio is slow to import and not every
    world needs joints)."""

    def __init__(self, joint_offsets_rad: NDArray[np.float64]) -> None:
        self.joint_offsets_rad = joint_offsets_rad
        self._fk: FkCallable | None = None

    def __call__(self, q: NDArray[np.float64]) -> NDArray[np.float64]:
        if self._fk is None:
            try:
                from woundscan.drivers.kinova.kinematics import Gen3Kinematics
            except ImportError as e:
                raise ConfigError(f"sim world: joint positions need the Gen3 kinematic model "
                                  f"(woundscan.drivers.kinova.kinematics), which is not available: {e}") from e
            self._fk = Gen3Kinematics().fk
        q = np.asarray(q, dtype=np.float64)
        if q.shape != self.joint_offsets_rad.shape:
            raise ValueError(f"sim world: expected {self.joint_offsets_rad.shape[0]} joint positions, got {q.shape}")
        return self._fk(q + self.joint_offsets_rad)


def make_world(scene: Scene, errors: SimErrorConfig | None = None, seed: int = 0,
               calib_nominal: Calibration | None = None, fk: FkCallable | None = None, dof: int = 7) -> SimWorld:
    """A bench with seeded calibration errors.

    ``calib_nominal`` defaults to ``woundscan.core.types.default_calibration()``. ``fk`` is the nominal
    kinematic model (``q -> T_base_flange``); the true kinematics is ``fk(q + offsets)`` with
    per-joint offsets ~ N(0, joint_offset_sigma). Without ``fk`` the Gen3 model is loaded lazily on
    the first ``set_joint_positions``.
    """
    errors = errors or SimErrorConfig()
    nominal = (calib_nominal or default_calibration()).copy()
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x5EED_3A1D]))
    deg = math.pi / 180.0
    true = nominal.copy()
    true.T_flange_scanner = perturb(nominal.T_flange_scanner, errors.hand_eye_translation_m,
                                    errors.hand_eye_rotation_deg * deg, rng)
    true.T_flange_color = perturb(nominal.T_flange_color, errors.vision_translation_m,
                                  errors.vision_rotation_deg * deg, rng)
    true.T_color_depth = perturb(nominal.T_color_depth, errors.color_depth_translation_m,
                                 errors.color_depth_rotation_deg * deg, rng)
    offsets = rng.normal(0.0, errors.joint_offset_sigma_deg * deg, size=dof)
    if fk is None:
        fk_true: FkCallable = _LazyGen3Fk(offsets)
    else:
        nominal_fk = fk

        def fk_true(q: NDArray[np.float64]) -> NDArray[np.float64]:
            return nominal_fk(np.asarray(q, dtype=np.float64) + offsets)

        fk_true.joint_offsets_rad = offsets  # type: ignore[attr-defined]
    world = SimWorld(scene, true, nominal, fk_true=fk_true, seed=seed)
    world.joint_offsets_rad = offsets
    return world


# ---- simple known geometry (tests, calibration targets, sanity checks of a bench) -------------------
@dataclass
class MeshPart:
    vertices: NDArray[np.float64]
    triangles: NDArray[np.int32]
    color: tuple[int, int, int]
    label: int


def grid_part(origin: ArrayLike, u_axis: ArrayLike, v_axis: ArrayLike, n_u: int = 2, n_v: int = 2,
              color: tuple[int, int, int] = (200, 170, 150), label: int = 0) -> MeshPart:
    """A flat parallelogram ``origin + s·u_axis + t·v_axis`` (s, t ∈ [0, 1]) as an n_u×n_v vertex grid."""
    o, u, v = (np.asarray(a, dtype=np.float64) for a in (origin, u_axis, v_axis))
    s, t = np.meshgrid(np.linspace(0, 1, n_u), np.linspace(0, 1, n_v), indexing="ij")
    V = o + s.reshape(-1, 1) * u + t.reshape(-1, 1) * v
    idx = np.arange(n_u * n_v).reshape(n_u, n_v)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    F = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    return MeshPart(V, F.astype(np.int32), color, label)


def plane_part(center: ArrayLike, normal: ArrayLike, size_m: float | tuple[float, float],
               color: tuple[int, int, int] = (200, 170, 150), label: int = 0, n: int = 2,
               in_plane_x: ArrayLike | None = None) -> MeshPart:
    """A square (or rectangle) of ``size_m`` centred at ``center`` with the given normal."""
    nrm = np.asarray(normal, dtype=np.float64)
    nrm = nrm / np.linalg.norm(nrm)
    if in_plane_x is None:
        ref = np.array([1.0, 0.0, 0.0]) if abs(nrm[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    else:
        ref = np.asarray(in_plane_x, dtype=np.float64)
    ex = ref - nrm * np.dot(ref, nrm)
    ex /= np.linalg.norm(ex)
    ey = np.cross(nrm, ex)
    sx, sy = (size_m, size_m) if np.isscalar(size_m) else size_m
    c = np.asarray(center, dtype=np.float64)
    return grid_part(c - ex * sx / 2 - ey * sy / 2, ex * sx, ey * sy, n, n, color, label)


def box_part(lo: ArrayLike, hi: ArrayLike, color: tuple[int, int, int] = (200, 170, 150),
             label: int = 0) -> MeshPart:
    """A closed axis-aligned box (12 triangles)."""
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    V = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    F = np.array([[a, b, c] for a, b, c, d in quads] + [[a, c, d] for a, b, c, d in quads], dtype=np.int32)
    return MeshPart(V, F, color, label)


def scene_from_parts(name: str, parts: Sequence[MeshPart], start_look_at: ArrayLike = (0.45, 0.0, -0.15),
                     glossy_labels: Sequence[int] = (), T_base_scene: ArrayLike | None = None) -> Scene:
    """Merge parts into one ``Scene`` (vertices are not shared between parts, so colours stay crisp)."""
    Vs, Fs, Cs, Ls = [], [], [], []
    off = 0
    for p in parts:
        Vs.append(p.vertices)
        Fs.append(p.triangles + off)
        Cs.append(np.tile(np.asarray(p.color, dtype=np.uint8), (len(p.vertices), 1)))
        Ls.append(np.full(len(p.vertices), p.label, dtype=np.int32))
        off += len(p.vertices)
    return Scene(name=name, vertices=np.concatenate(Vs), triangles=np.concatenate(Fs).astype(np.int32),
                 colors=np.concatenate(Cs), labels=np.concatenate(Ls),
                 T_base_scene=make_T() if T_base_scene is None else np.asarray(T_base_scene, dtype=np.float64),
                 start_look_at=np.asarray(start_look_at, dtype=np.float64), glossy_labels=tuple(glossy_labels),
                 source=f"test:{name}")
