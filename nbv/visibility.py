"""Which points a PhoXi M at a given pose would measure.

A structured-light scanner measures a surface point only if the *camera* sees it (inside the
frustum, inside the working range, not at a grazing angle, not hidden behind other surface) and
the *projector* lights it (same conditions from the projector's centre, except the range, which
is the camera's). Two occlusion back ends answer "hidden behind other surface":

* ``visible_mask`` with an occluder point cloud (the current reconstruction): a low-resolution
  z-buffer of the occluders rendered into the hypothetical camera (and projector). Vectorised
  numpy, a few ms for 10⁵ occluders; used by the planner for every hypothesis.
* ``MeshVisibility`` with a triangle mesh (the true phantom geometry): exact ray casting with
  Open3D's ``RaycastingScene``; used by the evaluation harness to decide what any view *could*
  see.

Both share the frustum / range / incidence tests so a point is judged the same way by both.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray
from pydantic import Field

from woundscan.core.config import StrictModel
from woundscan.core.types import (PHOXI_M_BEST_STANDOFF_M, PHOXI_M_FULL, PHOXI_M_PROJECTOR_FOV_DEG, PHOXI_M_PROJECTOR_IN_SCANNER_M,
                                  PHOXI_M_RANGE_M)
from woundscan.core.transforms import make_T
from woundscan.core.types import CameraIntrinsics


class VisibilityConfig(StrictModel):
    """How the planner predicts what a scan would measure."""

    min_range_m: float = Field(PHOXI_M_RANGE_M[0], ge=0.1, le=2.0,
                               description="nearest measurable depth along the camera axis (PhoXi M: 0.458 m)")
    max_range_m: float = Field(PHOXI_M_RANGE_M[1], ge=0.2, le=3.0,
                               description="farthest measurable depth along the camera axis (PhoXi M: 1.118 m)")
    max_incidence_rad: float = Field(math.radians(72.0), gt=0.0, lt=math.pi / 2,
                                     description="largest angle between surface normal and the ray to camera/projector "
                                         "that still returns structured-light data")
    projector_rule: bool = Field(True, description="also require the projector to light the point (shadow rule)")
    projector_fov_deg: tuple[float, float] = Field(PHOXI_M_PROJECTOR_FOV_DEG,
                                                   description="projector's full projection angle, horizontal and "
                                                               "vertical, degrees (Photoneo: 47.5 ± 1° x 36.0 ± 2°; "
                                                               "narrower than the camera's 58° x 45°)")
    zbuffer_width_px: int = Field(344, ge=16, le=2064,
                                  description="width of the occlusion z-buffer; 344 px ≈ 2 mm cells at 0.65 m, "
                                              "matched to the planner's 2 mm occluder spacing (coarser cells hide "
                                              "the far side of every depth jump, finer ones leak through the gaps)")
    depth_tolerance_m: float = Field(0.003, ge=0.0, le=0.05,
                                     description="a point this far behind the z-buffer surface still counts as that surface")
    image_margin_px: float = Field(0.0, ge=0.0, le=200.0,
                                   description="shrink the usable image by this many full-resolution pixels per side")


def scanner_T_projector() -> NDArray[np.float64]:
    """``T_scanner_projector``: the projector's optical frame in the scanner (camera) frame.

    The projector sits at ``PHOXI_M_PROJECTOR_IN_SCANNER_M`` and is toed in so its axis crosses the
    camera axis at the best standoff; its image "down" is the camera's (the bar is horizontal in x).
    """
    p = np.asarray(PHOXI_M_PROJECTOR_IN_SCANNER_M, dtype=np.float64)
    z = np.array([0.0, 0.0, PHOXI_M_BEST_STANDOFF_M]) - p
    z /= np.linalg.norm(z)
    y = np.array([0.0, 1.0, 0.0])
    y -= z * (y @ z)
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    return make_T(np.column_stack([x, y, z]), p)


T_SCANNER_PROJECTOR = scanner_T_projector()


def projector_intrinsics(camera: CameraIntrinsics,
                         fov_deg: tuple[float, float] = PHOXI_M_PROJECTOR_FOV_DEG) -> CameraIntrinsics:
    """The projector as a pinhole on the camera's pixel grid whose image spans the full projection
    angles ``fov_deg`` (horizontal, vertical) — the pattern's frustum, independent of the camera's."""
    h, v = (math.radians(a) / 2.0 for a in fov_deg)
    return CameraIntrinsics(camera.width, camera.height, camera.width / 2.0 / math.tan(h),
                            camera.height / 2.0 / math.tan(v), (camera.width - 1) / 2.0, (camera.height - 1) / 2.0)


def _to_frame(T_base_cam: NDArray[np.float64], points_base: NDArray) -> NDArray[np.float64]:
    R = T_base_cam[:3, :3]
    return (np.asarray(points_base, dtype=np.float64) - T_base_cam[:3, 3]) @ R


def _lowres(intrinsics: CameraIntrinsics, width_px: int) -> CameraIntrinsics:
    w = min(width_px, intrinsics.width)
    h = max(1, int(round(intrinsics.height * w / intrinsics.width)))
    return intrinsics.scaled(w, h)


def _in_image(uv: NDArray, z: NDArray, K: CameraIntrinsics, margin_px: float) -> NDArray[np.bool_]:
    # pixel centres run 0..W-1, so the image spans −0.5..W−0.5
    return ((z > 1e-6) & (uv[:, 0] >= -0.5 + margin_px) & (uv[:, 0] <= K.width - 0.5 - margin_px)
            & (uv[:, 1] >= -0.5 + margin_px) & (uv[:, 1] <= K.height - 0.5 - margin_px))


def row_norms(v: NDArray[np.float64]) -> NDArray[np.float64]:
    """``np.linalg.norm(v, axis=1)`` of N×3 rows, bit for bit (the same squares summed in the same
    order), without its generic-axis overhead: this runs for every eye of every hypothesis."""
    sq = v * v
    return np.sqrt(sq[:, 0] + sq[:, 1] + sq[:, 2])


def _nan_to_minus_one(c: NDArray[np.float64]) -> NDArray[np.float64]:
    """``np.nan_to_num(c, nan=-1.0)``; the full conversion only runs when something is not finite."""
    if not np.isfinite(c).all():
        return np.nan_to_num(c, nan=-1.0)
    return c


def _cos_incidence(points: NDArray, normals: NDArray, eye: NDArray) -> NDArray[np.float64]:
    ray = eye - points
    d = row_norms(ray)
    with np.errstate(invalid="ignore", divide="ignore"):
        c = np.einsum("ij,ij->i", normals, ray) / d
    return _nan_to_minus_one(c)


def _cos_incidence_from_offsets(normals: NDArray, offsets: NDArray) -> NDArray[np.float64]:
    """``_cos_incidence(points, normals, eye)`` given ``offsets = points − eye`` (the ray is their
    negation, which IEEE arithmetic carries through the dot product and the division exactly)."""
    d = row_norms(offsets)
    with np.errstate(invalid="ignore", divide="ignore"):
        c = -(np.einsum("ij,ij->i", normals, offsets) / d)
    return _nan_to_minus_one(c)


def geometric_mask(T_base_scanner: NDArray[np.float64], points: NDArray, normals: NDArray,
                   config: VisibilityConfig, intrinsics: CameraIntrinsics = PHOXI_M_FULL) -> NDArray[np.bool_]:
    """Frustum, range and incidence tests (camera and, with the projector rule, projector); no occlusion."""
    pts = np.asarray(points, dtype=np.float64)
    nrm = np.asarray(normals, dtype=np.float64)
    T = np.asarray(T_base_scanner, dtype=np.float64)
    cos_max = math.cos(config.max_incidence_rad)
    pc = _to_frame(T, pts)
    uv, z = intrinsics.project(pc)
    m = _in_image(uv, z, intrinsics, config.image_margin_px)
    m &= (z >= config.min_range_m) & (z <= config.max_range_m)
    m &= _cos_incidence(pts, nrm, T[:3, 3]) >= cos_max
    if config.projector_rule:
        m &= projector_geometric_mask(T, pts, nrm, config, intrinsics)
    return m


def projector_geometric_mask(T_base_scanner: NDArray[np.float64], points: NDArray, normals: NDArray,
                             config: VisibilityConfig, intrinsics: CameraIntrinsics = PHOXI_M_FULL
                             ) -> NDArray[np.bool_]:
    """The projector's half of ``geometric_mask``: inside its pattern and at an incidence it lights."""
    pts = np.asarray(points, dtype=np.float64)
    Tp = np.asarray(T_base_scanner, dtype=np.float64) @ T_SCANNER_PROJECTOR
    Kp = projector_intrinsics(intrinsics, config.projector_fov_deg)
    uvp, zp = Kp.project(_to_frame(Tp, pts))
    m = _in_image(uvp, zp, Kp, 0.0)
    m &= _cos_incidence(pts, np.asarray(normals, dtype=np.float64), Tp[:3, 3]) >= math.cos(config.max_incidence_rad)
    return m


class ZBuffer:
    """Nearest occluder depth per cell of a low-resolution image of one optical centre."""

    def __init__(self, T_base_cam: NDArray[np.float64], occluders_base: NDArray, K: CameraIntrinsics) -> None:
        self.T_base_cam = np.asarray(T_base_cam, dtype=np.float64)
        self.K = K
        self.depth = np.full(K.width * K.height, np.inf, dtype=np.float32)
        if len(occluders_base):
            # float32 and a pinhole folded into one 3×3: this runs once per eye per hypothesis on
            # every model point, so it is the planner's hot loop
            occ = np.asarray(occluders_base)
            if occ.dtype != np.float32:
                occ = occ.astype(np.float32)
            R = self.T_base_cam[:3, :3]
            t = self.T_base_cam[:3, 3]
            P = (K.K @ R.T).astype(np.float32)  # base → homogeneous pixel (u·z, v·z, z)
            off = (-(K.K @ R.T) @ t).astype(np.float32)
            h = occ @ P.T
            h += off
            z = h[:, 2]
            ok = z > 0.05
            with np.errstate(invalid="ignore", divide="ignore"):
                col = np.floor(h[:, 0] / z + 0.5)
                row = np.floor(h[:, 1] / z + 0.5)
            ok &= (col >= 0) & (col < K.width) & (row >= 0) & (row < K.height)
            # row·W + col of in-image cells is an integer below W·H ≪ 2²⁴: exact in float32
            cell = (row * np.float32(K.width) + col)[ok].astype(np.int64)
            # ufunc.at is the unbuffered scatter-min: repeated cells keep the smallest depth
            np.minimum.at(self.depth, cell, z[ok])

    def _pixel(self, pc: NDArray) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        uv, _ = self.K.project(pc)
        return np.floor(uv[:, 0] + 0.5).astype(np.int64), np.floor(uv[:, 1] + 0.5).astype(np.int64)

    def unoccluded(self, points_base: NDArray, cos_incidence: NDArray, tolerance_m: float,
                   max_incidence_rad: float) -> NDArray[np.bool_]:
        """True where a point is not farther than the nearest occluder in its cell (plus a tolerance).

        The tolerance grows with the cell footprint times the tangent of the incidence angle:
        a slanted surface spans that much depth inside one cell, and the cell's minimum may come
        from its near corner.
        """
        pc = _to_frame(self.T_base_cam, points_base)
        col, row = self._pixel(pc)
        inside = (col >= 0) & (col < self.K.width) & (row >= 0) & (row < self.K.height) & (pc[:, 2] > 0.05)
        out = np.zeros(len(pc), dtype=bool)
        if not inside.any():
            return out
        z = pc[inside, 2]
        zb = self.depth[row[inside] * self.K.width + col[inside]]
        cos_i = np.clip(cos_incidence[inside], math.cos(max_incidence_rad), 1.0)
        tan_i = np.sqrt(1.0 - cos_i ** 2) / cos_i
        footprint = z / self.K.fx
        out[inside] = z <= zb + tolerance_m + footprint * tan_i
        return out


def _stage(T_eye: NDArray, K_full: CameraIntrinsics, pts: NDArray, nrm: NDArray, occ: NDArray | None,
           cfg: VisibilityConfig, camera: bool) -> NDArray[np.bool_]:
    """One optical centre's test: frustum (+ range for the camera), incidence, then occlusion."""
    # _to_frame, CameraIntrinsics.project, _in_image and _cos_incidence inlined, same arithmetic in
    # the same order: the offsets from the eye serve the frame change and the incidence alike
    d = pts - T_eye[:3, 3]
    pc = d @ T_eye[:3, :3]
    z = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K_full.fx * pc[:, 0] / z + K_full.cx
        v = K_full.fy * pc[:, 1] / z + K_full.cy
    margin = cfg.image_margin_px if camera else 0.0
    m = ((z > 1e-6) & (u >= -0.5 + margin) & (u <= K_full.width - 0.5 - margin)
         & (v >= -0.5 + margin) & (v <= K_full.height - 0.5 - margin))
    if camera:
        m &= (z >= cfg.min_range_m) & (z <= cfg.max_range_m)
    cos_i = _cos_incidence_from_offsets(nrm, d)
    m &= cos_i >= math.cos(cfg.max_incidence_rad)
    if occ is None or not m.any():
        return m
    idx = np.flatnonzero(m)
    zb = ZBuffer(T_eye, occ, _lowres(K_full, cfg.zbuffer_width_px))
    ok = zb.unoccluded(pts[idx], cos_i[idx], cfg.depth_tolerance_m, cfg.max_incidence_rad)
    m[idx[~ok]] = False
    return m


def _prep(points, normals, occluders):
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    nrm = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    occ = None
    if occluders is not None:
        # the z-buffer projects occluders in float32; a float32 cloud (the planner's thinned model)
        # stays as it is instead of a float64 round trip per eye
        occ = np.asarray(occluders)
        if occ.dtype != np.float32:
            occ = occ.astype(np.float64)
        occ = occ.reshape(-1, 3)
    return pts, nrm, occ


def visible_mask(T_base_scanner: NDArray[np.float64], points: NDArray, normals: NDArray,
                 occluders: NDArray | None = None, config: VisibilityConfig | None = None,
                 intrinsics: CameraIntrinsics = PHOXI_M_FULL) -> NDArray[np.bool_]:
    """Points (N×3 base) with outward normals the scanner at ``T_base_scanner`` would measure.

    ``occluders`` (M×3 base) is the surface that may hide them — usually the reconstruction itself
    (the points may be part of it). ``None`` skips the occlusion test.
    """
    cfg = config or VisibilityConfig()
    pts, nrm, occ = _prep(points, normals, occluders)
    T = np.asarray(T_base_scanner, dtype=np.float64)
    m = _stage(T, intrinsics, pts, nrm, occ, cfg, camera=True)
    if cfg.projector_rule and m.any():
        idx = np.flatnonzero(m)
        Kp = projector_intrinsics(intrinsics, cfg.projector_fov_deg)
        lit = _stage(T @ T_SCANNER_PROJECTOR, Kp, pts[idx], nrm[idx], occ, cfg, camera=False)
        m[idx[~lit]] = False
    return m


def roll_about_axis(T: NDArray[np.float64], roll_rad: float) -> NDArray[np.float64]:
    """The same optical axis and centre, rotated by ``roll_rad`` about the axis."""
    c, s = math.cos(roll_rad), math.sin(roll_rad)
    return np.asarray(T, dtype=np.float64) @ make_T(np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]))


def visible_fraction(T_base_scanner: NDArray[np.float64], points: NDArray, normals: NDArray,
                     occluders: NDArray | None = None, config: VisibilityConfig | None = None,
                     intrinsics: CameraIntrinsics = PHOXI_M_FULL, roll_samples: int = 4) -> NDArray[np.float64]:
    """Expected visibility (0..1) when the roll about the optical axis is not known yet.

    The view IK leaves the roll free, and the roll decides on which side of the camera the
    projector sits — i.e. which walls it shadows. The camera test is done once; the projector
    test is averaged over ``roll_samples`` rolls evenly spread over the full turn.
    """
    cfg = config or VisibilityConfig()
    pts, nrm, occ = _prep(points, normals, occluders)
    T = np.asarray(T_base_scanner, dtype=np.float64)
    cam = _stage(T, intrinsics, pts, nrm, occ, cfg, camera=True)
    out = cam.astype(np.float64)
    if not cfg.projector_rule or not cam.any() or roll_samples < 1:
        return out
    idx = np.flatnonzero(cam)
    Kp = projector_intrinsics(intrinsics, cfg.projector_fov_deg)
    lit = np.zeros(len(idx))
    p_cam, n_cam = pts[idx], nrm[idx]
    for k in range(roll_samples):
        Tr = roll_about_axis(T, 2.0 * math.pi * k / roll_samples)
        lit += _stage(Tr @ T_SCANNER_PROJECTOR, Kp, p_cam, n_cam, occ, cfg, camera=False)
    out[idx] = lit / roll_samples
    return out


class MeshVisibility:
    """Exact visibility against a triangle mesh (Open3D ray casting), same geometric rules.

    ``vertices`` in the base frame. A point is occluded if a ray from it (lifted
    ``lift_m`` off the surface along its normal, so it does not hit its own triangle) towards the
    camera — and, with the projector rule, towards the projector — hits the mesh first.
    """

    def __init__(self, vertices_base: NDArray, triangles: NDArray, config: VisibilityConfig | None = None,
                 intrinsics: CameraIntrinsics = PHOXI_M_FULL, lift_m: float = 2e-4, nthreads: int = 0) -> None:
        import open3d as o3d

        self.config = config or VisibilityConfig()
        self.intrinsics = intrinsics
        self.lift_m = float(lift_m)
        self.nthreads = int(nthreads)
        self._o3c = o3d.core
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(o3d.core.Tensor(np.asarray(vertices_base, dtype=np.float32)),
                                  o3d.core.Tensor(np.asarray(triangles, dtype=np.uint32)))

    def occluded(self, origins: NDArray, eye: NDArray) -> NDArray[np.bool_]:
        """Whether the segment from each origin (N×3 base) to ``eye`` hits the mesh."""
        rays = np.empty((len(origins), 6), dtype=np.float32)
        rays[:, :3] = origins
        rays[:, 3:] = eye - origins  # unnormalised: t = 1 reaches the eye
        hit = self._scene.test_occlusions(self._o3c.Tensor(rays), tnear=0.0, tfar=1.0, nthreads=self.nthreads)
        return hit.numpy().astype(bool)

    def visible(self, T_base_scanner: NDArray[np.float64], points: NDArray, normals: NDArray) -> NDArray[np.bool_]:
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        nrm = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
        T = np.asarray(T_base_scanner, dtype=np.float64)
        m = geometric_mask(T, pts, nrm, self.config, self.intrinsics)
        idx = np.flatnonzero(m)
        if len(idx) == 0:
            return m
        origins = pts[idx] + self.lift_m * nrm[idx]
        occ = self.occluded(origins, T[:3, 3])
        if self.config.projector_rule:
            keep = ~occ
            sub = np.flatnonzero(keep)
            occ_p = self.occluded(origins[sub], (T @ T_SCANNER_PROJECTOR)[:3, 3])
            occ[sub[occ_p]] = True
        m[idx[occ]] = False
        return m


def camera_position(T_base_scanner: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.asarray(T_base_scanner, dtype=np.float64)[:3, 3].copy()


def optical_axis(T_base_scanner: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.asarray(T_base_scanner, dtype=np.float64)[:3, 2].copy()


__all__ = ["VisibilityConfig", "ZBuffer", "MeshVisibility", "visible_mask", "visible_fraction", "geometric_mask",
           "projector_geometric_mask",
           "roll_about_axis", "row_norms",
           "T_SCANNER_PROJECTOR", "scanner_T_projector", "camera_position", "optical_axis"]
