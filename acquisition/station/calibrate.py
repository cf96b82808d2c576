"""Hand-eye calibration of the PhoXi on the flange (``woundscan calibrate``).

The measurements and the safety gate's scanner body both hang off ``T_flange_scanner``; a station
whose hand-eye calibration is 1 mm / 0.2° off delivers a model displaced by about 2 mm at the
wound (0.2° at 0.65 m), and no registration between views can see it: every view inherits it.
This routine measures it again, at the station, with nothing but the arm, the scanner and a rigid
scene in front of it (the phantom on the bench; at the bedside a calibration object or any rigid,
textured-in-depth surface — never a patient).

Method (classic AX = XB hand-eye calibration, solved by OpenCV's ``calibrateHandEye``):

1. A first scan from the current pose finds the scene's centre and surface normal.
2. The arm visits ``poses`` views around that point at the scanner's standoff, with tilts up to
   ``max_tilt_deg`` and rolls spread about the optical axis (rotation diversity is what makes
   AX = XB well conditioned: small rotations leave the hand-eye translation undetermined). Every
   move goes through the trajectory gate and runs under the supervisor, like a scan's.
3. Each scan is registered to the first one (Open3D point-to-plane ICP, coarse to fine, started
   from the robot's own prediction), giving the scanner's motion ``B_i`` = T_scanner0_scanner_i.
   The flange's motion ``A_i`` comes from the measured joints through the kinematic model.
4. ``calibrateHandEye`` (Park–Martin by default) solves A_i X = X B_i; views whose residual is far
   above the median are dropped once and the rest solved again. A second method (Tsai–Lenz) on the
   same views is reported as a cross-check.

Registration runs in the NBV worker process: Open3D holds the GIL during ICP, and the supervisor
stops the arm when the event loop stalls.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pydantic import Field

from woundscan.core.config import StrictModel
from woundscan.core.errors import WoundscanError
from woundscan.acquisition.station.scan import gated_trajectory
from woundscan.drivers.kinova.motion import MotionError
from woundscan.core.transforms import inv, make_T, pose_error
from woundscan.safety.gate import GateRejection

log = logging.getLogger(__name__)

_METHODS = {"park": "CALIB_HAND_EYE_PARK", "tsai": "CALIB_HAND_EYE_TSAI", "horaud": "CALIB_HAND_EYE_HORAUD",
            "andreff": "CALIB_HAND_EYE_ANDREFF", "daniilidis": "CALIB_HAND_EYE_DANIILIDIS"}


class CalibrationError(WoundscanError):
    """The calibration could not be completed; the message says which step and why."""


class HandEyeConfig(StrictModel):
    poses: int = Field(10, ge=4, le=60, description="views to visit (the first scan's pose included)")
    joint_zeros: bool = Field(True, description="also fit the arm's joint-zero offsets (those the poses determine) "
                                                "with the hand-eye; off: the hand-eye alone (AX = XB)")
    standoff_m: float = Field(0.60, ge=0.45, le=1.0, description="scanner-to-surface distance of the views")
    max_tilt_deg: float = Field(32.0, ge=5.0, le=60.0, description="largest tilt of a view from the surface normal")
    roll_spread_deg: float = Field(70.0, ge=0.0, le=180.0,
                                   description="views' rolls about the optical axis span ± this around the first one")
    crop_radius_m: float = Field(0.12, ge=0.02, le=0.5,
                                 description="only points this close to the scene centre are registered")
    voxel_m: float = Field(0.002, ge=0.0005, le=0.02, description="registration downsampling")
    min_fitness: float = Field(0.5, ge=0.0, le=1.0, description="a view registering worse than this is dropped")
    method: str = Field("park", pattern="^(park|tsai|horaud|andreff|daniilidis)$")
    max_residual_mm: float = Field(0.5, gt=0.0, le=10.0,
                                   description="the calibration fails when the median view residual exceeds this")
    max_residual_deg: float = Field(0.1, gt=0.0, le=5.0)
    max_hold_spread_rad: float = Field(0.002, gt=0.0, le=0.05,
                                       description="a view whose joints moved more than this during the scan is dropped")


@dataclass
class ViewMeasurement:
    index: int
    q: NDArray[np.float64]
    T_base_flange: NDArray[np.float64]
    fitness: float = 0.0
    rmse_m: float = 0.0
    T_s0_si: NDArray[np.float64] | None = None  # scanner motion from the registration
    used: bool = False
    residual_mm: float = math.nan
    residual_deg: float = math.nan
    q_samples: int = 1  # joint samples averaged over the scan
    hold_spread_rad: float = 0.0  # the largest joint's peak-to-peak over the scan
    note: str = ""


@dataclass
class HandEyeResult:
    T_flange_scanner: NDArray[np.float64]
    T_flange_scanner_before: NDArray[np.float64]
    method: str
    views: list[ViewMeasurement]
    change_mm: float
    change_deg: float
    median_residual_mm: float
    median_residual_deg: float
    cross_check_mm: float  # the second method's answer vs this one
    cross_check_deg: float
    rotation_spread_deg: float  # largest angle between the views' flange orientations
    time_s: float
    ok: bool
    reason: str = ""
    sim_truth: dict[str, Any] = field(default_factory=dict)
    # joint zeros fitted with the hand-eye (None when not attempted); when it succeeded,
    # T_flange_scanner and the residuals above are its answer, for the model with these offsets
    kinematic: "KinematicCalibration | None" = None
    joint_offsets_before_rad: NDArray[np.float64] | None = None
    hand_eye_only: NDArray[np.float64] | None = None  # the AX = XB answer (nominal joints)

    def as_dict(self) -> dict[str, Any]:
        return {"kinematic": None if self.kinematic is None else self.kinematic.as_dict(),
                "T_flange_scanner_ax_xb": None if self.hand_eye_only is None else self.hand_eye_only.tolist(),
                "T_flange_scanner": self.T_flange_scanner.tolist(),
                "T_flange_scanner_before": self.T_flange_scanner_before.tolist(), "method": self.method,
                "ok": self.ok, "reason": self.reason, "change_mm": self.change_mm, "change_deg": self.change_deg,
                "median_residual_mm": self.median_residual_mm, "median_residual_deg": self.median_residual_deg,
                "cross_check_mm": self.cross_check_mm, "cross_check_deg": self.cross_check_deg,
                "rotation_spread_deg": self.rotation_spread_deg, "time_s": self.time_s,
                "views": [{"index": v.index, "used": v.used, "fitness": v.fitness, "rmse_mm": v.rmse_m * 1e3,
                           "residual_mm": v.residual_mm, "residual_deg": v.residual_deg, "note": v.note,
                           "q": v.q.tolist(), "q_samples": v.q_samples,
                           "hold_spread_rad": v.hold_spread_rad} for v in self.views],
                "sim_truth": self.sim_truth}


# ---- pure maths (tested on synthetic poses) --------------------------------------------------------------
def solve_hand_eye(T_base_flange: list[NDArray], T_s0_si: list[NDArray], method: str = "park") -> NDArray[np.float64]:
    """X = T_flange_scanner from flange poses and the scanner's motions relative to its first pose.

    OpenCV's convention: gripper→base is T_base_flange, target→camera is T_scanner_i_target; the
    rigid scene seen by the first scan is the target, so T_scanner_i_target = inv(T_s0_si)."""
    import cv2

    if len(T_base_flange) != len(T_s0_si) or len(T_base_flange) < 3:
        raise CalibrationError(f"hand-eye: need at least 3 matched poses, got {len(T_base_flange)}")
    Rg = [np.asarray(T[:3, :3], dtype=np.float64) for T in T_base_flange]
    tg = [np.asarray(T[:3, 3:], dtype=np.float64) for T in T_base_flange]
    Tt = [inv(T) for T in T_s0_si]
    Rt = [T[:3, :3] for T in Tt]
    tt = [T[:3, 3:] for T in Tt]
    R, t = cv2.calibrateHandEye(Rg, tg, Rt, tt, method=getattr(cv2, _METHODS[method]))
    # re-orthonormalise: the solvers' rotations carry float noise
    u, _, vt = np.linalg.svd(R)
    R = u @ vt
    if np.linalg.det(R) < 0:
        raise CalibrationError(f"hand-eye ({method}): the solver returned a reflection")
    return make_T(R, np.asarray(t).reshape(3))


def motion_residuals(X: NDArray, T_base_flange: list[NDArray], T_s0_si: list[NDArray]) -> list[tuple[float, float]]:
    """Per view: (mm, deg) between the measured scanner motion and the one X and the arm predict."""
    F0 = T_base_flange[0]
    out = []
    for F, B in zip(T_base_flange, T_s0_si):
        pred = inv(F0 @ X) @ F @ X
        dt, dr = pose_error(pred, B)
        out.append((dt * 1e3, math.degrees(dr)))
    return out


def rotation_spread_deg(Ts: list[NDArray]) -> float:
    best = 0.0
    for i in range(len(Ts)):
        for j in range(i + 1, len(Ts)):
            best = max(best, math.degrees(pose_error(Ts[i], Ts[j])[1]))
    return best


def register_to_first(points0: NDArray, points_i: NDArray, T_init: NDArray, center_s0: NDArray,
                      center_si: NDArray, radius_m: float, voxel_m: float) -> tuple[NDArray, float, float]:
    """T_s0_si by point-to-plane ICP of view i's points onto the first view's, coarse to fine.

    Both clouds are in their own scanner frames, cropped to ``radius_m`` around the scene centre
    (given in each frame). Runs in the worker process (Open3D holds the GIL)."""
    import open3d as o3d

    def cloud(p, c):
        p = _finite(p)
        p = p[np.linalg.norm(p - c, axis=1) <= radius_m]
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p)).voxel_down_sample(voxel_m)
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=4 * voxel_m, max_nn=30))
        pc.orient_normals_towards_camera_location(np.zeros(3))
        return pc

    tgt, src = cloud(points0, center_s0), cloud(points_i, center_si)
    if len(tgt.points) < 200 or len(src.points) < 200:
        return T_init, 0.0, math.inf
    est = o3d.pipelines.registration.TransformationEstimationPointToPlane()
    crit = o3d.pipelines.registration.ICPConvergenceCriteria(relative_fitness=1e-7, relative_rmse=1e-7,
                                                             max_iteration=80)
    T = np.asarray(T_init, dtype=np.float64)
    res = None
    for dist in (0.010, 0.005, 0.0025):
        res = o3d.pipelines.registration.registration_icp(src, tgt, dist, T, est, crit)
        T = np.asarray(res.transformation)
    return T, float(res.fitness), float(res.inlier_rmse)


def _finite(points: NDArray) -> NDArray[np.float64]:
    """N×3 (or H×W×3 with NaN for invalid pixels) → the valid points, float64."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    return p[np.isfinite(p).all(axis=1)]


def first_view_geometry(points_s: NDArray, T_base_scanner: NDArray, max_skin_points: int = 20000
                        ) -> tuple[NDArray, NDArray, NDArray]:
    """(scene centre and normal in the scanner frame, a subsample of the surface in the base frame
    for the gate's keep-out). Runs in the worker: the first frame is a million points."""
    c, n = scene_centre(points_s)
    p = _finite(points_s)
    p = p[:: max(1, len(p) // max_skin_points)]
    return c, n, p @ T_base_scanner[:3, :3].T + T_base_scanner[:3, 3]


def solve_view_batch(calibration, kinematics_cfg, targets: list[NDArray], q_seed: NDArray,
                     roll_weight: float = 1.0) -> list[NDArray | None]:
    """Joint solutions for ``targets`` (None where unreachable), each seeded from the previous one.

    Runs in the worker process: pinocchio holds the GIL for the length of its calls."""
    from woundscan.drivers.kinova.kinematics import Gen3Kinematics

    kin = Gen3Kinematics(calibration=calibration, config=kinematics_cfg)
    out: list[NDArray | None] = []
    q = np.asarray(q_seed, dtype=np.float64)
    for T in targets:
        r = kin.solve_view(T, q, roll_weight=roll_weight)
        out.append(r.q.copy() if r.success else None)
        if r.success:
            q = r.q
    return out


def scene_centre(points_s: NDArray, radius_px_fraction: float = 0.15) -> tuple[NDArray, NDArray]:
    """(centre, normal toward the scanner), scanner frame: the points around the optical axis."""
    p = _finite(points_s)
    if len(p) < 100:
        raise CalibrationError("first scan: fewer than 100 valid points; is there a surface in front of the scanner?")
    ang = np.linalg.norm(p[:, :2] / p[:, 2:3], axis=1)
    near = p[ang <= np.quantile(ang, radius_px_fraction)]
    c = np.median(near, axis=0)
    _, _, vt = np.linalg.svd(near - near.mean(axis=0), full_matrices=False)
    n = vt[2]
    if n @ (-c) < 0:
        n = -n
    return c, n / np.linalg.norm(n)


def view_targets(center: NDArray, normal: NDArray, x_ref: NDArray, cfg: HandEyeConfig) -> list[NDArray]:
    """Candidate T_base_scanner looking at ``center``: tilts on rings round the normal, rolls spread."""
    n = normal / np.linalg.norm(normal)
    a = x_ref - (x_ref @ n) * n
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    out = []
    # three rings of eight: the gate and the arm's reach refuse many of them next to a bed
    tilts = [cfg.max_tilt_deg * f for f in (0.4, 0.7, 1.0)]
    k = 0
    for ring, tilt in enumerate(tilts):
        for j in range(8):
            az = math.radians(45.0 * j + 15.0 * ring)
            t = math.radians(tilt)
            d = math.cos(t) * n + math.sin(t) * (math.cos(az) * a + math.sin(az) * b)  # surface → eye
            z = -d
            roll = math.radians(cfg.roll_spread_deg) * (1.0 if k % 2 == 0 else -1.0) * (0.5 + 0.5 * (k % 3) / 2)
            k += 1
            x0 = a - (a @ z) * z
            x0 /= np.linalg.norm(x0)
            y0 = np.cross(z, x0)
            x = math.cos(roll) * x0 + math.sin(roll) * y0
            y = np.cross(z, x)
            out.append(make_T(np.column_stack([x, y, z]), center + cfg.standoff_m * d))
    return out


# ---- the station routine ---------------------------------------------------------------------------------
class HandEyeCalibration:
    """Runs on a started daemon's ``StationContext`` (arm, scanner, gate, supervisor, worker)."""

    def __init__(self, ctx, config: HandEyeConfig | None = None,
                 on_progress: Callable[[str], None] | None = None) -> None:
        self.ctx = ctx
        self.config = config or HandEyeConfig()
        self._say = on_progress or (lambda s: None)

    async def _scan_here(self, index: int) -> tuple[ViewMeasurement, NDArray]:
        ctx, cfg = self.ctx, self.ctx.cfg
        # the joints averaged over the exposure: a single sample's encoder noise was the largest
        # term left in the bench's after-calibration error (seed 1: 0.12-0.20 mm run to run)
        frame, q, spread, n = await ctx.arm.held_q(ctx.scanner.scan(cfg.scan.scan_timeout_s), cfg.arm.state_max_age_s)
        v = ViewMeasurement(index, q, ctx.kinematics.fk(q), q_samples=n, hold_spread_rad=spread)
        if spread > self.config.max_hold_spread_rad:
            v.note = f"the arm moved {spread:.4f} rad during the scan (max {self.config.max_hold_spread_rad:g})"
        # the H×W×3 grid as it came (NaN = invalid): filtering a million points here would stall
        # the event loop; the worker does it
        return v, frame.points

    async def _move(self, q_to: NDArray, skin: NDArray, label: str) -> None:
        ctx, cfg = self.ctx, self.ctx.cfg
        q_from = ctx.supervisor.measured_q(cfg.arm.state_max_age_s)
        traj = await asyncio.to_thread(gated_trajectory, ctx, q_from, q_to, skin, label)
        async with ctx.supervisor.motion(traj):
            await ctx.arm.execute(traj)
        await ctx.arm.wait_state(lambda s: float(np.abs(s.dq).max()) < cfg.arm.settle_speed_rad_s,
                                 timeout_s=cfg.arm.settle_timeout_s)

    async def run(self) -> HandEyeResult:
        ctx, hc = self.ctx, self.config
        t0 = time.perf_counter()
        X0 = np.asarray(ctx.calibration.T_flange_scanner, dtype=np.float64)
        ok, why = ctx.supervisor.motion_permitted()
        if not ok:
            raise CalibrationError(f"motion not permitted: {why}")

        self._say("view 1: scan from the current pose")
        first, pts0 = await self._scan_here(0)
        if first.note:
            raise CalibrationError(f"view 1: {first.note}; let the arm settle and try again")
        T_b_s0 = first.T_base_flange @ X0
        # skin: the gate keeps the scanner clear of the surface just scanned
        c_s0, n_s0, skin = await ctx.compute.call("calibration: first view", first_view_geometry, pts0, T_b_s0)
        center = T_b_s0[:3, :3] @ c_s0 + T_b_s0[:3, 3]
        normal = T_b_s0[:3, :3] @ n_s0
        views = [first]

        async def register(v: ViewMeasurement, pts: NDArray) -> None:
            T_init = inv(first.T_base_flange @ X0) @ v.T_base_flange @ X0
            c_si = inv(T_init) @ np.append(c_s0, 1.0)
            T, fit, rmse = await ctx.compute.call("calibration registration", register_to_first, pts0, pts, T_init,
                                                  c_s0, c_si[:3], hc.crop_radius_m, hc.voxel_m)
            v.T_s0_si, v.fitness, v.rmse_m = T, fit, rmse
            v.used = fit >= hc.min_fitness and not v.note
            if v.note:
                return
            if not v.used:
                v.note = f"registration fitness {fit:.2f} < {hc.min_fitness}"

        # each view registers in the worker process while the arm moves on to the next one
        registrations: list[asyncio.Task] = []
        try:
            targets = view_targets(center, normal, T_b_s0[:3, 0], hc)
            self._say(f"solving IK for {len(targets)} candidate views")
            solutions = await ctx.compute.call("calibration IK", solve_view_batch, ctx.calibration,
                                               ctx.cfg.kinematics, targets, first.q)
            for k, q_k in enumerate(solutions):
                if len(views) >= hc.poses:
                    break
                label = f"calibration view {len(views) + 1}"
                if q_k is None:
                    log.info("%s candidate %d: no IK solution", label, k)
                    continue
                self._say(f"{label}: moving (candidate {k + 1})")
                try:
                    await self._move(q_k, skin, label)
                except (GateRejection, MotionError) as e:
                    # the batch's answer was seeded along the candidate list, not from where the arm
                    # is now: ask again from here with the roll free (the nearest posture that sees
                    # the same point), whose straight joint move is shorter and often clear
                    log.info("%s candidate %d refused: %s; re-solving from the current pose", label, k, e)
                    q_here = ctx.supervisor.measured_q(ctx.cfg.arm.state_max_age_s)
                    (q_alt,) = await ctx.compute.call("calibration IK", solve_view_batch, ctx.calibration,
                                                      ctx.cfg.kinematics, [targets[k]], q_here, 0.0)
                    if q_alt is None:
                        continue
                    try:
                        await self._move(q_alt, skin, label)
                    except (GateRejection, MotionError) as e2:
                        log.info("%s candidate %d refused again: %s", label, k, e2)
                        continue
                self._say(f"{label}: scanning")
                v, pts = await self._scan_here(len(views))
                views.append(v)
                registrations.append(asyncio.create_task(register(v, pts)))
            # back where the operator left the arm (the scene's first view), through the gate like any move
            if len(views) > 1:
                self._say("returning to the first view's pose")
                try:
                    await self._move(first.q, skin, "calibration: return to start")
                except (GateRejection, MotionError) as e:
                    log.warning("calibration: not returning to the start pose: %s", e)
            if len(views) < 4:
                raise CalibrationError(f"only {len(views)} views reachable through the gate (need 4); "
                                       "move the arm so the scene is centred at about 0.6 m and try again")
            self._say(f"registering {len(views) - 1} views to the first")
            await asyncio.gather(*registrations)
        finally:  # a failed or cancelled calibration leaves no registration running
            for t in registrations:
                t.cancel()
            await asyncio.gather(*registrations, return_exceptions=True)
        first.T_s0_si, first.fitness, first.used = np.eye(4), 1.0, True
        return self._solve(views, X0, t0)

    def _solve(self, views: list[ViewMeasurement], X0: NDArray, t0: float) -> HandEyeResult:
        hc = self.config
        used = [v for v in views if v.used]
        if len(used) < 4:
            raise CalibrationError(f"only {len(used)} views registered (need 4): " +
                                   "; ".join(f"view {v.index}: {v.note}" for v in views if not v.used))
        X = solve_hand_eye([v.T_base_flange for v in used], [v.T_s0_si for v in used], hc.method)
        res = motion_residuals(X, [v.T_base_flange for v in used], [v.T_s0_si for v in used])
        med_mm = float(np.median([r[0] for r in res[1:]]))
        med_deg = float(np.median([r[1] for r in res[1:]]))
        # one outlier pass: a view that slid in registration disagrees with all the others
        drop = [v for v, r in zip(used[1:], res[1:])
                if r[0] > 3 * max(med_mm, 0.05) or r[1] > 3 * max(med_deg, 0.01)]
        if drop and len(used) - len(drop) >= 4:
            for v in drop:
                v.used = False
                v.note = "outlier: residual far above the median"
            used = [v for v in views if v.used]
            X = solve_hand_eye([v.T_base_flange for v in used], [v.T_s0_si for v in used], hc.method)
        res_all = motion_residuals(X, [v.T_base_flange for v in views if v.T_s0_si is not None],
                                   [v.T_s0_si for v in views if v.T_s0_si is not None])
        for v, r in zip([v for v in views if v.T_s0_si is not None], res_all):
            v.residual_mm, v.residual_deg = r
        used_res = [(v.residual_mm, v.residual_deg) for v in used[1:]]
        med_mm = float(np.median([r[0] for r in used_res]))
        med_deg = float(np.median([r[1] for r in used_res]))
        other = "tsai" if hc.method != "tsai" else "park"
        X2 = solve_hand_eye([v.T_base_flange for v in used], [v.T_s0_si for v in used], other)
        xm, xd = pose_error(X2, X)
        cm, cd = pose_error(X, X0)
        kc = None
        X_axxb = X
        kin = getattr(self.ctx, "kinematics", None)
        if hc.joint_zeros and kin is not None:
            kc = solve_kinematic_calibration(kin, [v.q for v in used], [v.T_s0_si for v in used], X0)
            if kc.ok:
                X = kc.T_flange_scanner
                for v, r in zip(used, kc.residual_after):
                    v.residual_mm, v.residual_deg = r
                med_mm = float(np.median([r[0] for r in kc.residual_after[1:]]))
                med_deg = float(np.median([r[1] for r in kc.residual_after[1:]]))
                cm, cd = pose_error(X, X0)
        ok = med_mm <= hc.max_residual_mm and med_deg <= hc.max_residual_deg
        reason = "" if ok else (f"median view residual {med_mm:.3f} mm / {med_deg:.3f}° exceeds "
                                f"{hc.max_residual_mm} mm / {hc.max_residual_deg}°")
        if kc is not None and not kc.ok:
            reason = (reason + "; " if reason else "") + f"joint zeros not fitted: {kc.reason}"
        return HandEyeResult(X, X0, hc.method, views, cm * 1e3, math.degrees(cd), med_mm, med_deg, xm * 1e3,
                             math.degrees(xd), rotation_spread_deg([v.T_base_flange for v in used]),
                             time.perf_counter() - t0, ok, reason, kinematic=kc,
                             joint_offsets_before_rad=None if kin is None else np.asarray(kin.joint_offsets_rad),
                             hand_eye_only=X_axxb)


def calibration_toml(X: NDArray, joint_offsets_rad: NDArray | None = None) -> str:
    rows = ",\n    ".join("[" + ", ".join(f"{x:.9f}" for x in row) + "]" for row in np.asarray(X))
    kin = "" if joint_offsets_rad is None else (
        "# the arm's joint-zero offsets fitted with it (the hand-eye holds only with these)\n"
        "[kinematics]\njoint_offsets_rad = [" + ", ".join(f"{x:.9f}" for x in np.asarray(joint_offsets_rad)) + "]\n\n")
    return ("# PhoXi hand-eye calibration written by `woundscan calibrate`; include in the station config\n"
            f"[calibration]\nT_flange_scanner = [\n    {rows},\n]\n\n" + kin +
            "# The hand-eye is measured now: the scan's own estimate from its few, similar views is noisier\n"
            "# than this (on the bench one such estimate moved a calibrated model by 2.6 mm).\n"
            "[model.registration]\nself_calibrate_hand_eye = false\n")


__all__ = ["HandEyeCalibration", "HandEyeConfig", "HandEyeResult", "CalibrationError", "solve_hand_eye",
           "motion_residuals", "register_to_first", "view_targets", "scene_centre", "calibration_toml",
           "KinematicCalibration", "solve_kinematic_calibration", "identifiable"]


# ---- kinematic calibration: joint zeros with the hand-eye (issue 19.1) -------------------------------------
JOINT_NAMES = tuple(f"joint_{i + 1}_zero" for i in range(7))
HAND_EYE_NAMES = ("hand_eye_x", "hand_eye_y", "hand_eye_z", "hand_eye_rx", "hand_eye_ry", "hand_eye_rz")
OBJECT_NAMES = ("object_x", "object_y", "object_z", "object_rx", "object_ry", "object_rz")
# what one unit of each parameter is for the observability test (a typical error's size): joint zeros
# 0.01°, hand-eye and object 0.1 mm / 0.01°
_PARAM_UNITS = np.r_[np.full(7, math.radians(0.01)), np.full(3, 1e-4), np.full(3, math.radians(0.01)),
                     np.full(3, 1e-4), np.full(3, math.radians(0.01))]
_LEVER_MM = 600.0  # rotation residuals weigh as the displacement they make at the standoff


@dataclass
class KinematicCalibration:
    """Joint-zero offsets and the hand-eye, fitted together to the scans of a rigid object."""

    joint_offsets_rad: NDArray[np.float64]  # 7, total (the model's before + the fitted change; unchanged where not observable)
    T_flange_scanner: NDArray[np.float64]
    T_base_object: NDArray[np.float64]  # the first scan's frame as the object frame
    observable: list[str]
    not_observable: list[str]
    singular_values: list[float]  # of the unit-scaled Jacobian over the fitted parameters (largest first)
    residual_before: list[tuple[float, float]]  # per view (mm, deg): nominal joints, hand-eye-only fit
    residual_after: list[tuple[float, float]]
    cost_before_mm: float
    cost_after_mm: float
    ok: bool
    reason: str = ""

    def as_dict(self) -> dict[str, Any]:
        return {"joint_offsets_deg": np.degrees(self.joint_offsets_rad).tolist(),
                "T_flange_scanner": self.T_flange_scanner.tolist(), "observable": self.observable,
                "not_observable": self.not_observable, "singular_values": self.singular_values,
                "residual_before": [list(r) for r in self.residual_before],
                "residual_after": [list(r) for r in self.residual_after], "ok": self.ok, "reason": self.reason}


def _se3(T: NDArray):
    import pinocchio as pin

    return pin.SE3(np.asarray(T[:3, :3], dtype=np.float64).copy(), np.asarray(T[:3, 3], dtype=np.float64).copy())


def _kincal_model(kin, qs: list[NDArray], T_s0_si: list[NDArray], X0: NDArray, O0: NDArray):
    """Residuals and their Jacobian (from Pinocchio's local flange Jacobians) of the rigid-object
    constraint F_i(q_i + δ) · X = O · T_s0_si for every view, with X = X0·Exp(ξx), O = Exp(ξo)·O0.
    Rows per view: translation (mm) then rotation (mm at the lever); columns δ (7), ξx (6), ξo (6)."""
    import pinocchio as pin

    W = np.r_[np.full(3, 1e3), np.full(3, _LEVER_MM)]

    def parts(p: NDArray):
        d, xx, xo = p[:7], p[7:13], p[13:19]
        X = _se3(X0) * pin.exp6(xx)
        O = pin.exp6(xo) * _se3(O0)
        return d, X, O

    def fun(p: NDArray) -> NDArray:
        d, X, O = parts(p)
        out = []
        for q, B in zip(qs, T_s0_si):
            F = _se3(kin.fk(q + d))
            out.append(W * pin.log6((O * _se3(B)).inverse() * F * X).vector)
        return np.concatenate(out)

    def jac(p: NDArray) -> NDArray:
        d, X, O = parts(p)
        Xi = X.inverse()
        rows = []
        for q, B in zip(qs, T_s0_si):
            F = _se3(kin.fk(q + d))
            Jq = kin.jacobian(q + d, "flange", local=True)  # flange twist per joint, flange frame
            Jd = Xi.action @ Jq
            Jx = np.eye(6)
            Jo = -(F * X).inverse().action
            rows.append(W[:, None] * np.hstack([Jd, Jx, Jo]))
        return np.vstack(rows)

    return fun, jac, parts


def identifiable(J: NDArray, order: list[int], rel_tol: float = 0.02) -> tuple[list[int], NDArray]:
    """Which columns of ``J`` (in parameter units) the data determine, trying them in ``order``
    (the object's pose, the hand-eye, then the joints): a column is kept when at least ``rel_tol`` of
    its effect lies outside the span of the columns kept before it — the rest are directions the
    poses cannot tell apart from those (the base joint's zero from where the object stands, the last
    joint's from the hand-eye's roll). Returns (kept column indices, singular values of the kept
    columns, largest first)."""
    kept: list[int] = []
    Q = np.zeros((J.shape[0], 0))
    for c in order:
        v = J[:, c]
        n = float(np.linalg.norm(v))
        if n == 0.0:
            continue
        r = v - Q @ (Q.T @ v)
        r = r - Q @ (Q.T @ r)  # twice: orthogonal to working precision
        if float(np.linalg.norm(r)) >= rel_tol * n:
            kept.append(c)
            Q = np.column_stack([Q, r / np.linalg.norm(r)])
    kept.sort()
    sv = np.linalg.svd(J[:, kept], compute_uv=False) if kept else np.zeros(0)
    return kept, sv


def solve_kinematic_calibration(kin, qs: list[NDArray], T_s0_si: list[NDArray], X0: NDArray,
                                fit_joints: bool = True, loss_scale_mm: float = 0.1,
                                min_share: float = 0.02) -> KinematicCalibration:
    """Fit the joint-zero offsets and the hand-eye to the scanner motions of a rigid object.

    ``qs``: measured joints per view; ``T_s0_si``: view i's scanner pose in the first view's scanner
    frame (registration); ``X0`` the current hand-eye. SciPy's ``least_squares`` (trust region,
    soft-L1 loss of scale ``loss_scale_mm``) with the Jacobian from Pinocchio. Which parameters the
    poses determine comes from the Jacobian (``identifiable``): the base joint's zero is always
    confounded with where the object stands, the last joint's with the hand-eye's roll; those are
    reported and held at zero. The hand-eye must be fully identifiable, else the result is refused
    (``ok`` False, ``reason`` says which)."""
    from scipy.optimize import least_squares

    qs = [np.asarray(q, dtype=np.float64) for q in qs]
    if len(qs) < 4:
        raise CalibrationError(f"kinematic calibration: need at least 4 views, got {len(qs)}")
    O0 = kin.fk(qs[0]) @ X0 @ inv(np.asarray(T_s0_si[0], dtype=np.float64))
    fun, jac, parts = _kincal_model(kin, qs, T_s0_si, X0, O0)
    names = list(JOINT_NAMES + HAND_EYE_NAMES + OBJECT_NAMES)
    p0 = np.zeros(19)

    def fit(cols: list[int]):
        def f(x):
            p = p0.copy()
            p[cols] = x
            return fun(p)

        def j(x):
            p = p0.copy()
            p[cols] = x
            return jac(p)[:, cols]

        r = least_squares(f, np.zeros(len(cols)), jac=j, loss="soft_l1", f_scale=loss_scale_mm,
                          x_scale=_PARAM_UNITS[cols], method="trf")
        p = p0.copy()
        p[cols] = r.x
        return p

    def per_view(p):
        r = fun(p).reshape(-1, 6)
        return [(float(np.linalg.norm(v[:3])), math.degrees(float(np.linalg.norm(v[3:])) / _LEVER_MM)) for v in r]

    # before: the hand-eye (and object) alone, the joints as the nominal model has them
    he_cols = list(range(7, 19))
    p_he = fit(he_cols)
    before = per_view(p_he)
    # the object's pose first (always unknown), then the hand-eye, then the joints: a parameter is
    # observable when the poses separate it from everything tried before it
    cand = list(range(13, 19)) + list(range(7, 13)) + (list(range(7)) if fit_joints else [])
    keep, sv = identifiable(jac(p_he) * _PARAM_UNITS, cand, min_share)
    obs = [names[c] for c in keep]
    not_obs = [names[c] for c in cand if c not in keep]
    missing_he = [n for n in HAND_EYE_NAMES if n not in obs]
    p = fit(keep) if not missing_he else p_he
    after = per_view(p)
    d, X, Op = parts(p)
    O = np.asarray(Op.homogeneous)
    ok = not missing_he
    reason = "" if ok else ("the poses visited do not determine the hand-eye's " + ", ".join(missing_he)
                            + ": more rotation between the views is needed")

    def cost(res):
        return float(np.sqrt(np.mean([r[0] ** 2 for r in res])))

    # the fit is relative to the model's offsets in force; what a station config carries is the total
    total = np.asarray(kin.joint_offsets_rad, dtype=np.float64) + np.where(np.isin(np.arange(7), keep), d, 0.0)
    return KinematicCalibration(total, np.asarray(X.homogeneous), O, obs,
                                not_obs, sv.tolist(), before, after, cost(before), cost(after), ok, reason)
