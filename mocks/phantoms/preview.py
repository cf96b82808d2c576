"""A quick colour camera for phantom scenes: Open3D ray casting, vertex colours, simple lighting.

Not the vision-module simulator (``mocks/vision_sim.py`` models the real device); this is what
detector tests, the phantom benchmark and previews use to get an image plus its exact truth
(per-pixel label and lesion id), under controllable lighting.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from woundscan.core.transforms import look_at
from woundscan.core.types import CameraIntrinsics
from woundscan.mocks.scene import Scene


@dataclass(frozen=True)
class Lighting:
    """Global gain, per-channel colour cast, ambient share, light direction (base frame) and noise."""

    gain: float = 1.0
    cast: tuple[float, float, float] = (1.0, 1.0, 1.0)
    ambient: float = 0.55
    direction: tuple[float, float, float] = (0.2, -0.3, -1.0)  # travel direction of the light
    noise_sigma: float = 2.0


@dataclass
class Render:
    rgb: NDArray[np.uint8]  # H×W×3
    label: NDArray[np.int32]  # per-pixel label of the visible triangle, −1 background
    wound_id: NDArray[np.int32]  # per-pixel lesion id (0 none), −1 background
    depth_m: NDArray[np.float32]  # z in the camera frame, NaN background


class PreviewCamera:
    """Holds the Open3D raycasting scene of one Scene (build once, render many)."""

    def __init__(self, scene: Scene) -> None:
        import open3d as o3d

        self.scene = scene
        self._rc = o3d.t.geometry.RaycastingScene()
        v = scene.vertices_base().astype(np.float32)
        self._rc.add_triangles(o3d.core.Tensor(v), o3d.core.Tensor(np.ascontiguousarray(scene.triangles, np.uint32)))
        self._tri_label = scene.triangle_labels()
        self._tri_wid = scene.triangle_wound_ids()
        self._colors = scene.colors.astype(np.float32)

    def render(self, T_base_camera: NDArray, intr: CameraIntrinsics, light: Lighting = Lighting(),
               rng: np.random.Generator | None = None, background_rgb=(40, 40, 44)) -> Render:
        import open3d as o3d

        rays_cam = intr.pixel_rays().reshape(-1, 3)
        R, t = T_base_camera[:3, :3], T_base_camera[:3, 3]
        d = rays_cam @ R.T
        o = np.broadcast_to(t, d.shape)
        ans = self._rc.cast_rays(o3d.core.Tensor(np.hstack([o, d]).astype(np.float32)))
        hit_t = ans["t_hit"].numpy()
        prim = ans["primitive_ids"].numpy().astype(np.int64)
        uv = ans["primitive_uvs"].numpy()
        nrm = ans["primitive_normals"].numpy()
        hit = np.isfinite(hit_t)
        H, W = intr.height, intr.width
        rgb = np.empty((H * W, 3), np.float32)
        rgb[:] = background_rgb
        label = np.full(H * W, -1, np.int32)
        wid = np.full(H * W, -1, np.int32)
        depth = np.full(H * W, np.nan, np.float32)
        if hit.any():
            p = prim[hit]
            tri = self.scene.triangles[p]
            u, v = uv[hit, 0:1], uv[hit, 1:2]
            col = (1 - u - v) * self._colors[tri[:, 0]] + u * self._colors[tri[:, 1]] + v * self._colors[tri[:, 2]]
            n = nrm[hit]
            n = n * np.where((n * d[hit]).sum(axis=1, keepdims=True) > 0, -1.0, 1.0)  # face the camera
            L = -np.asarray(light.direction, dtype=np.float64)
            L /= np.linalg.norm(L)
            shade = light.ambient + (1 - light.ambient) * np.clip(n @ L, 0.0, 1.0)
            col = col * shade[:, None] * light.gain * np.asarray(light.cast, np.float32)[None, :]
            rgb[hit] = col
            label[hit] = self._tri_label[p]
            wid[hit] = self._tri_wid[p]
            depth[hit] = (hit_t[hit] * rays_cam[hit, 2]).astype(np.float32)
        if light.noise_sigma > 0:
            rng = rng or np.random.default_rng(0)
            rgb += rng.normal(0.0, light.noise_sigma, size=rgb.shape).astype(np.float32)
        return Render(np.clip(rgb, 0, 255).astype(np.uint8).reshape(H, W, 3), label.reshape(H, W),
                      wid.reshape(H, W), depth.reshape(H, W))


def view_pose(scene: Scene, distance_m: float = 0.40, tilt_rad: float = 0.0, azimuth_rad: float = 0.0,
              target: NDArray | None = None) -> NDArray[np.float64]:
    """``T_base_camera`` looking at the wound (``start_look_at``) from ``distance_m`` along its normal,
    tilted by ``tilt_rad`` towards the azimuth ``azimuth_rad`` (about the normal)."""
    c = np.asarray(scene.start_look_at if target is None else target, dtype=np.float64)
    n = np.asarray(scene.ground_truth.get("wound_normal_base", (0.0, 0.0, 1.0)), dtype=np.float64)
    n /= np.linalg.norm(n)
    a = np.cross(n, [1.0, 0.0, 0.0])
    if np.linalg.norm(a) < 1e-6:
        a = np.cross(n, [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    side = np.cos(azimuth_rad) * a + np.sin(azimuth_rad) * b
    dirn = np.cos(tilt_rad) * n + np.sin(tilt_rad) * side
    return look_at(c + distance_m * dirn, c, up_hint=(0.0, 1.0, 0.0))

