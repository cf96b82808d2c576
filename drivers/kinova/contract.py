"""The arm contract in Python (Polymetis' spirit: one service, sim and hardware behind it): the types
arm.proto's messages carry, and every conversion between those messages and woundscan's types, both
ways, in one place — the server and the client use these, nothing else builds or reads arm messages.
SI units on both sides; ReasonCode and ArmState travel as numbers and live in Python as their names."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from woundscan.core.trajectory import JointTrajectory
from woundscan.core.types import ArmFaultReport, ArmState, CameraIntrinsics
from woundscan.drivers.kinova.pb import arm_pb2 as pb


@dataclass(frozen=True)
class ArmInfo:
    model: str
    dof: int
    position_min_rad: NDArray[np.float64]
    position_max_rad: NDArray[np.float64]
    velocity_max_rad_s: NDArray[np.float64]
    acceleration_max_rad_s2: NDArray[np.float64]
    firmware_version: str
    bridge_version: str
    protocol_version: int
    time_scale: float
    backend: str
    device: str
    watchdog_timeout_s: float
    lease_timeout_s: float
    start_tolerance_rad: float
    server_identity: str = ""


@dataclass(frozen=True)
class VisionCalibration:
    """The vision module's calibration as Kortex VisionConfig reports it."""

    color: CameraIntrinsics
    depth: CameraIntrinsics
    T_color_depth: NDArray[np.float64] = field(default_factory=lambda: np.eye(4))


def fault(code: int, joint: int, text: str) -> ArmFaultReport:
    """An ``ArmFaultReport`` from a backend's ReasonCode number (backends think in arm.proto's enums)."""
    return ArmFaultReport(pb.ReasonCode.Name(code), joint, text)


def transform_msg(T: NDArray[np.float64] | None) -> pb.Transform:
    return pb.Transform(m=[] if T is None else np.asarray(T, dtype=np.float64).ravel().tolist())


def intrinsics_msg(ci: CameraIntrinsics) -> pb.CameraIntrinsics:
    d = tuple(ci.distortion) + (0.0,) * (5 - len(ci.distortion))
    k1, k2, p1, p2, k3 = d[:5]  # OpenCV order inside woundscan
    return pb.CameraIntrinsics(width=ci.width, height=ci.height, fx=ci.fx, fy=ci.fy, cx=ci.cx, cy=ci.cy,
                               k1=k1, k2=k2, k3=k3, p1=p1, p2=p2)


def trajectory_to_msg(traj: JointTrajectory) -> pb.JointTrajectory:
    return pb.JointTrajectory(dof=traj.dof, t_s=traj.t_s.tolist(), q_rad=traj.q.ravel().tolist(),
                              qd_rad_s=traj.qd.ravel().tolist(), qdd_rad_s2=traj.qdd.ravel().tolist())


def trajectory_from_msg(msg: pb.JointTrajectory) -> JointTrajectory:
    """Decode; raise ValueError naming the problem (sizes, NaN, timing)."""
    dof, n = int(msg.dof), len(msg.t_s)
    if dof <= 0:
        raise ValueError("trajectory dof must be positive")
    for name in ("q_rad", "qd_rad_s", "qdd_rad_s2"):
        if len(getattr(msg, name)) != n * dof:
            raise ValueError(f"trajectory {name} has {len(getattr(msg, name))} values, expected {n}x{dof}")
    return JointTrajectory(
        t_s=np.asarray(msg.t_s, dtype=np.float64),
        q=np.asarray(msg.q_rad, dtype=np.float64).reshape(n, dof),
        qd=np.asarray(msg.qd_rad_s, dtype=np.float64).reshape(n, dof),
        qdd=np.asarray(msg.qdd_rad_s2, dtype=np.float64).reshape(n, dof),
    )


def info_from_msg(m: pb.ArmInfo) -> ArmInfo:
    lim = m.limits
    return ArmInfo(m.model, m.dof, np.array(lim.position_min_rad), np.array(lim.position_max_rad),
                   np.array(lim.velocity_max_rad_s), np.array(lim.acceleration_max_rad_s2), m.firmware_version,
                   m.bridge_version, m.protocol_version, m.time_scale or 1.0, m.backend, m.device,
                   m.watchdog_timeout_s, m.lease_timeout_s, m.start_tolerance_rad, m.server_identity)


def faults_from_msg(fs) -> tuple[ArmFaultReport, ...]:
    return tuple(ArmFaultReport(pb.ReasonCode.Name(f.code), f.joint, f.text) for f in fs)


def intrinsics_from_msg(m: pb.CameraIntrinsics) -> CameraIntrinsics:
    return CameraIntrinsics(m.width, m.height, m.fx, m.fy, m.cx, m.cy, (m.k1, m.k2, m.p1, m.p2, m.k3))


def state_to_msg(s: ArmState, seq: int, T_base_flange: NDArray[np.float64] | None) -> pb.JointState:
    def faults(fs: tuple[ArmFaultReport, ...]) -> list[pb.Fault]:
        return [pb.Fault(code=pb.ReasonCode.Value(f.reason), joint=f.joint, text=f.text) for f in fs]

    dq = s.dq if s.dq is not None else np.zeros_like(s.q)
    tau = s.tau if s.tau is not None else np.zeros_like(s.q)
    return pb.JointState(
        sequence=seq, capture_time_s=s.capture_time_s, backend_time_s=s.backend_time_s,
        positions_rad=s.q.tolist(), velocities_rad_s=dq.tolist(), torques_nm=tau.tolist(),
        arm_state=pb.ArmState.Value(s.arm_state), executing=s.executing, active_faults=faults(s.faults),
        warnings=faults(s.warnings), tool_pose=transform_msg(T_base_flange))


def state_from_msg(m: pb.JointState, receive_time_s: float) -> ArmState:
    return ArmState(
        q=np.array(m.positions_rad), dq=np.array(m.velocities_rad_s), tau=np.array(m.torques_nm),
        arm_state=pb.ArmState.Name(m.arm_state), faults=faults_from_msg(m.active_faults),
        warnings=faults_from_msg(m.warnings), executing=m.executing,
        T_base_flange=np.array(m.tool_pose.m).reshape(4, 4) if len(m.tool_pose.m) == 16 else None,
        capture_time_s=m.capture_time_s, backend_time_s=m.backend_time_s, receive_time_s=receive_time_s,
        sequence=m.sequence)
