"""The arm server's own trajectory check: a second, independent line behind the daemon's gate.

The gate (``woundscan.safety.gate``) checks every trajectory in detail, but only trajectories that
go through the daemon. Whoever reaches the arm server, this check runs on every trajectory before
the backend sees it, sim or Kortex alike, and refuses with the rule it broke:

``joint_position``  every sample within the arm's position limits (``REASON_JOINT_LIMIT``); an arm
                    braked beyond a limit (joint-limit fault) may only move back: each sample no
                    further out than the one before, the first no further out than the measured pose
``joint_speed``     every sample's velocity and every segment's mean speed within the velocity limits
                    (``REASON_INVALID_JOINT_SPEED``; the mean speed catches a trajectory that lies in qd)
``workspace``       the flange origin (and any configured tool points) inside an axis-aligned box in
                    the base frame (``REASON_WORKSPACE``), along the whole path

It is deliberately simpler than the gate (no collision model, no patient zone) and shares no code
with it: its forward kinematics is plain numpy on the published joint table (``gen3_urdf``), so it
also runs in the Kortex bridge's environment, which may lack Pinocchio.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from pydantic import Field, field_validator, model_validator

from woundscan.core.config import StrictModel
from woundscan.core.trajectory import JointTrajectory
from woundscan.drivers.kinova import gen3_urdf
from woundscan.drivers.kinova.pb import arm_pb2 as pb

DEG = math.pi / 180.0
# linear densification between samples for the workspace rule (a 1 kHz trajectory needs none)
_MAX_STEP_RAD = 0.01
_MAX_POINTS = 400_000


class WorkspaceBox(StrictModel):
    """``[server.workspace]``: where the flange (and the tool points) may be, base frame, metres."""

    min_m: list[float] = Field(min_length=3, max_length=3, description="x, y, z lower corner (base frame, m)")
    max_m: list[float] = Field(min_length=3, max_length=3, description="x, y, z upper corner (base frame, m)")
    tool_points_m: list[list[float]] = Field(
        default_factory=lambda: [[0.0, 0.0, 0.0]],
        description="points in the flange frame that must stay in the box (default: the flange origin)")

    @field_validator("min_m", "max_m")
    @classmethod
    def _finite(cls, v):
        if not all(math.isfinite(x) and abs(x) <= 3.0 for x in v):
            raise ValueError("corners must be finite and within 3 m of the base (metres, not mm)")
        return v

    @field_validator("tool_points_m")
    @classmethod
    def _points(cls, v):
        if not v or any(len(p) != 3 or not all(math.isfinite(x) and abs(x) <= 1.0 for x in p) for p in v):
            raise ValueError("tool_points_m: one or more [x, y, z] in the flange frame, each within 1 m")
        return v

    @model_validator(mode="after")
    def _ordered(self) -> "WorkspaceBox":
        if any(lo >= hi for lo, hi in zip(self.min_m, self.max_m)):
            raise ValueError(f"min_m {self.min_m} must be below max_m {self.max_m} on every axis")
        return self


def _rx(a: float) -> NDArray[np.float64]:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rpy(r: float, p: float, y: float) -> NDArray[np.float64]:
    cy, sy, cp, sp = math.cos(y), math.sin(y), math.cos(p), math.sin(p)
    Rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    Ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    return Rz @ Ry @ _rx(r)  # URDF convention


_ORIGINS = [(np.array(xyz), _rpy(*rpy)) for xyz, rpy in gen3_urdf.JOINT_ORIGINS]
_FLANGE = (np.array(gen3_urdf.FLANGE_ORIGIN[0]), _rpy(*gen3_urdf.FLANGE_ORIGIN[1]))


def flange_poses(q: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(R N×3×3, p N×3): ``T_base_flange`` for N joint vectors (every joint axis is its child's z)."""
    q = np.atleast_2d(np.asarray(q, dtype=np.float64))
    n = q.shape[0]
    R = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    p = np.zeros((n, 3))
    # flattened products (one BLAS call each) and the z rotation column-wise: stacks of 3×3
    # matmuls cost ~40 ms for 10 000 samples, on the GIL the server's state stream needs
    for j, (xyz, R0) in enumerate(_ORIGINS):
        p += (R.reshape(-1, 3) @ xyz).reshape(n, 3)
        R = (R.reshape(-1, 3) @ R0).reshape(n, 3, 3)
        c, s = np.cos(q[:, j])[:, None], np.sin(q[:, j])[:, None]
        x, y = R[:, :, 0].copy(), R[:, :, 1].copy()
        R[:, :, 0] = c * x + s * y
        R[:, :, 1] = c * y - s * x
    p += (R.reshape(-1, 3) @ _FLANGE[0]).reshape(n, 3)
    return (R.reshape(-1, 3) @ _FLANGE[1]).reshape(n, 3, 3), p


@dataclass(frozen=True)
class Refusal:
    reason: int  # pb.ReasonCode
    rule: str
    text: str


class ServerGuard:
    """The server's check; ``check(trajectory)`` returns None or the first broken rule."""

    def __init__(self, position_min_rad, position_max_rad, velocity_max_rad_s,
                 workspace: WorkspaceBox | None, speed_tolerance: float = 1e-3,
                 position_tolerance_rad: float = 1e-6) -> None:
        self.lo = np.asarray(position_min_rad, dtype=np.float64)
        self.hi = np.asarray(position_max_rad, dtype=np.float64)
        self.vmax = np.asarray(velocity_max_rad_s, dtype=np.float64)
        self.workspace = workspace
        self.speed_tolerance = speed_tolerance
        self.position_tolerance_rad = position_tolerance_rad

    @staticmethod
    def _refuse(reason: int, rule: str, text: str) -> Refusal:
        return Refusal(reason, rule, f"arm server check {rule}: {text}")

    def check(self, tr: JointTrajectory, q_measured: NDArray[np.float64] | None = None,
              start_tolerance_rad: float = 0.0) -> Refusal | None:
        r = self._positions(tr, q_measured, start_tolerance_rad)
        for rule in (self._speeds, self._workspace):
            if r is not None:
                return r
            r = rule(tr)
        return r

    def _positions(self, tr: JointTrajectory, q_measured: NDArray[np.float64] | None,
                   start_tolerance_rad: float) -> Refusal | None:
        tol = self.position_tolerance_rad
        excess = np.maximum(self.lo - tr.q, tr.q - self.hi)  # > 0: beyond a limit
        if q_measured is not None:
            held = np.maximum(self.lo - q_measured, q_measured - self.hi)
            first = np.where(held > 0, held + start_tolerance_rad, 0.0)
        else:
            first = np.zeros(tr.dof)
        before = np.vstack([first, np.maximum(excess[:-1], 0.0)])
        bad = (excess > tol) & (excess > before + tol)
        if not bad.any():
            return None
        i, j = map(int, np.argwhere(bad)[0])
        return self._refuse(pb.REASON_JOINT_LIMIT, "joint_position",
                            f"sample {i} (t = {tr.t_s[i]:.3f} s): J{j + 1} = {tr.q[i, j] / DEG:.2f}°, permitted "
                            f"{self.lo[j] / DEG:.2f} … {self.hi[j] / DEG:.2f}°")

    def _speeds(self, tr: JointTrajectory) -> Refusal | None:
        lim = self.vmax * (1.0 + self.speed_tolerance)
        bad = np.abs(tr.qd) > lim
        if bad.any():
            i, j = map(int, np.argwhere(bad)[0])
            return self._refuse(pb.REASON_INVALID_JOINT_SPEED, "joint_speed",
                                f"sample {i} (t = {tr.t_s[i]:.3f} s): J{j + 1} velocity {tr.qd[i, j] / DEG:.1f}°/s, "
                                f"permitted ±{self.vmax[j] / DEG:.1f}°/s")
        if len(tr.t_s) > 1:
            mean = np.diff(tr.q, axis=0) / np.diff(tr.t_s)[:, None]
            bad = np.abs(mean) > lim
            if bad.any():
                i, j = map(int, np.argwhere(bad)[0])
                return self._refuse(pb.REASON_INVALID_JOINT_SPEED, "joint_speed",
                                    f"samples {i}-{i + 1} (t = {tr.t_s[i]:.3f} … {tr.t_s[i + 1]:.3f} s): J{j + 1} "
                                    f"moves at {mean[i, j] / DEG:.1f}°/s between them, permitted "
                                    f"±{self.vmax[j] / DEG:.1f}°/s")
        return None

    def _workspace(self, tr: JointTrajectory) -> Refusal | None:
        ws = self.workspace
        if ws is None:
            return None
        q, t = tr.q, tr.t_s
        if len(t) > 1:  # the path between samples counts too
            steps = np.ceil(np.abs(np.diff(q, axis=0)).max(axis=1) / _MAX_STEP_RAD).astype(int)
            steps = np.maximum(steps, 1)
            if steps.sum() > _MAX_POINTS:
                return self._refuse(pb.REASON_INVALID_TRAJECTORY, "workspace",
                                    f"path too coarse to check ({int(steps.sum())} points at {_MAX_STEP_RAD} rad)")
            if steps.max() > 1:  # vectorised: this runs on the server's GIL, beside its state stream
                seg = np.repeat(np.arange(len(steps)), steps)
                starts = np.cumsum(steps) - steps
                frac = (np.arange(int(steps.sum())) - np.repeat(starts, steps)) / np.repeat(steps, steps)
                q = np.vstack([q[seg] + frac[:, None] * (q[seg + 1] - q[seg]), q[-1:]])
                t = np.concatenate([t[seg] + frac * (t[seg + 1] - t[seg]), t[-1:]])
        R, p = flange_poses(q)
        tool = np.asarray(ws.tool_points_m, dtype=np.float64)  # K×3 in the flange frame
        pts = p[:, None, :] + np.einsum("nij,kj->nki", R, tool)  # N×K×3 in the base frame
        lo, hi = np.asarray(ws.min_m), np.asarray(ws.max_m)
        bad = (pts < lo) | (pts > hi)
        if not bad.any():
            return None
        n, k, ax = map(int, np.argwhere(bad)[0])
        x = pts[n, k]
        side = f"below the box's {'xyz'[ax]} min {lo[ax]:.3f} m" if x[ax] < lo[ax] else \
            f"above the box's {'xyz'[ax]} max {hi[ax]:.3f} m"
        what = "flange" if not tool[k].any() else f"tool point {tool[k].round(3).tolist()}"
        return self._refuse(pb.REASON_WORKSPACE, "workspace",
                            f"t = {t[n]:.3f} s: {what} at ({x[0]:.3f}, {x[1]:.3f}, {x[2]:.3f}) m, {side} "
                            f"(box {lo.round(3).tolist()} … {hi.round(3).tolist()} m)")
