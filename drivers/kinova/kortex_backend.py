"""Kortex bridge: the arm server's backend for the real Kinova Gen3 (``--backend kortex``).

It runs inside the bridge environment that has Kinova's ``kortex_api`` wheel (2.6.0.post3, with
protobuf 3.20; see README.md). Everything Kortex-specific stays in this file: degrees ↔ radians,
0…360° joint readings ↔ (−π, π], Kortex error and sub-error codes ↔ ``arm.proto`` reason codes,
action notifications ↔ execution events. All Kortex calls block; the server host calls this
backend from threads and the feedback loop has a thread of its own.

Connection (Kinova examples ``utilities.DeviceConnection``): TCPTransport on port 10000 +
RouterClient + SessionManager (CreateSessionInfo, session inactivity 60 s, connection inactivity
2 s) for BaseClient and the configuration services; a second UDP connection on port 10001 for
BaseCyclicClient (RefreshFeedback), unless ``cyclic_over_udp = false``.

Trajectories: the samples are resampled at equal intervals of at most ``waypoint_period_s`` into
AngularWaypoints (degrees, duration from the previous position); waypoint 0 is the trajectory's
start, reached from the measured pose in ``start_waypoint_duration_s``. The list is checked with
ValidateWaypointList, then sent with ExecuteWaypointTrajectory; START / PREPROCESS_END (which may
arrive after START) / END / ABORT notifications drive the execution events, and PREPROCESS_ABORT
fetches GetTrajectoryErrorReport. If neither END nor ABORT arrives in time the bridge sends Stop
and reports REASON_TIMEOUT.
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any

import numpy as np
from pydantic import Field, field_validator

from woundscan.core.types import ArmState
from woundscan.core.config import StrictModel, validate
from woundscan.core.errors import ConfigError, DeviceDisconnected
from woundscan.drivers.kinova.pb import arm_pb2 as pb
from woundscan.drivers.kinova.server import (ArmBackend, BackendInfo, BackendRejected, ExecEvent, ExecListener,
                                   fault, VisionCalibration)
from woundscan.core.trajectory import JointTrajectory
from woundscan.core.types import CameraIntrinsics

log = logging.getLogger(__name__)

DEG = math.pi / 180.0
_GEN3_POSITION_LIMIT_RAD = (2 * math.pi, 128.9 * DEG, 2 * math.pi, 147.8 * DEG, 2 * math.pi, 120.3 * DEG, 2 * math.pi)
_GEN3_VELOCITY_LIMIT_RAD_S = (1.3963, 1.3963, 1.3963, 1.3963, 1.2218, 1.2218, 1.2218)
_GEN3_ACCELERATION_LIMIT_RAD_S2 = (5.19, 5.19, 5.19, 5.19, 9.99, 9.99, 9.99)
ENV_USERNAME = "WOUNDSCAN_KORTEX_USERNAME"
ENV_PASSWORD = "WOUNDSCAN_KORTEX_PASSWORD"

# Kortex SubErrorCodes (Errors.proto) → arm.proto reason
_SUB_ERROR_REASON = {
    "CONTROL_INVALID_SPEED": pb.REASON_INVALID_JOINT_SPEED,
    "CONTROL_LARGE_SPEED": pb.REASON_INVALID_JOINT_SPEED,
    "CONTROL_INVALID_ACCELERATION": pb.REASON_INVALID_JOINT_ACCELERATION,
    "CONTROL_WRONG_STARTING_POINT": pb.REASON_CONTROL_WRONG_STARTING_POINT,
    "CONTROL_WRONG_STARTING_SPEED": pb.REASON_WRONG_STARTING_SPEED,
    "ROBOT_IN_FAULT": pb.REASON_ROBOT_IN_FAULT,
    "ROBOT_NOT_READY": pb.REASON_ROBOT_IN_FAULT,
    "ROBOT_IN_EMERGENCY_STOP": pb.REASON_EMERGENCY_STOP,
    "WRONG_SERVOING_MODE": pb.REASON_WRONG_SERVOING_MODE,
    "SINGLE_LEVEL_SERVOING": pb.REASON_WRONG_SERVOING_MODE,
    "LOW_LEVEL_SERVOING": pb.REASON_WRONG_SERVOING_MODE,
    "CONTROL_WRONG_MODE": pb.REASON_WRONG_SERVOING_MODE,
    "CONTROL_JOINT_POSITION_LIMIT": pb.REASON_JOINT_LIMIT,
    "CONTROL_MANUAL_STOP": pb.REASON_STOPPED,
    "ROBOT_MOVEMENT_IN_PROGRESS": pb.REASON_BUSY,
    "CONTROL_ALREADY_RUNNING": pb.REASON_BUSY,
    "SESSION_NOT_IN_CONTROL": pb.REASON_BUSY,
    "SAFETY_THRESHOLD_REACHED": pb.REASON_SAFETY_THRESHOLD,
    "CONTROL_INVALID_DURATION": pb.REASON_INVALID_TRAJECTORY,
    "CONTROL_INVALID_TIME_STEP": pb.REASON_INVALID_TRAJECTORY,
    "CONTROL_LARGE_SIZE": pb.REASON_INVALID_TRAJECTORY,
    "CONTROL_ACTUATOR_COUNT_MISMATCH": pb.REASON_INVALID_TRAJECTORY,
    "CONTROL_OUTSIDE_WORKSPACE": pb.REASON_INVALID_TRAJECTORY,
    "METHOD_TIMEOUT": pb.REASON_TIMEOUT,
}
# Kortex TrajectoryErrorType NUMBER → (arm.proto reason, unit of error/min/max value, joint-specific).
# Base.proto declares it with allow_alias (current and deprecated names share a number, Kinova-kortex2_Gen3_G3L
# api_python/doc/markdown/enums/Base/TrajectoryErrorType.md) and which alias Name() returns depends on the
# protobuf build, so never map by name. Numbers not listed: REASON_INVALID_TRAJECTORY.
_TRAJECTORY_ERROR_REASON = {
    2: (pb.REASON_INVALID_TRAJECTORY, "", False),           # ACTUATOR_COUNT_MISMATCH
    3: (pb.REASON_INVALID_TRAJECTORY, " s", False),         # INVALID_DURATION
    5: (pb.REASON_INVALID_JOINT_SPEED, " °/s", True),       # INVALID_JOINT_SPEED, deprecated INVALID_SPEED
    6: (pb.REASON_INVALID_JOINT_SPEED, " °/s", True),       # LARGE_SPEED (deprecated)
    7: (pb.REASON_INVALID_JOINT_ACCELERATION, " °/s²", True),  # INVALID_JOINT_ACCELERATION, deprecated INVALID_ACCELERATION
    9: (pb.REASON_INVALID_TRAJECTORY, "", False),           # INVALID_TRAJECTORY_SIZE, deprecated LARGE_SIZE
    10: (pb.REASON_WRONG_SERVOING_MODE, "", False),         # WRONG_MODE (deprecated)
    11: (pb.REASON_JOINT_LIMIT, "°", True),                 # INVALID_JOINT_POSITION, deprecated JOINT_POSITION_LIMIT
    15: (pb.REASON_BUSY, "", False),                        # TRAJECTORY_ALREADY_RUNNING, deprecated ALREADY_RUNNING
    16: (pb.REASON_CONTROL_WRONG_STARTING_POINT, "°", True),  # WRONG_STARTING_POINT (deprecated)
    18: (pb.REASON_WRONG_STARTING_SPEED, " °/s", True),     # WRONG_STARTING_SPEED (deprecated)
    24: (pb.REASON_INVALID_TRAJECTORY, " Nm", True),        # INVALID_JOINT_TORQUE
}
# AngularWaypoint.duration is the time "to reach this waypoint from the previous position", so waypoint 0
# (the trajectory's start) is reached from the measured pose and needs a duration too. Kinova's ros_kortex
# (kortex_driver/src/non-generated/driver/joint_trajectory_action_server.cpp) gives it 0.5 s because
# "something too small gives errors" and raises every later one to >= 0.01 s because "very small durations
# are rejected"; Kortex publishes no threshold, so these are the values known to pass a real arm.
START_WAYPOINT_DURATION_S = 0.5
MIN_WAYPOINT_DURATION_S = 0.01
# VisionConfig Resolution enum name → (width, height)
_RESOLUTIONS = {"RESOLUTION_320x240": (320, 240), "RESOLUTION_424x240": (424, 240),
                "RESOLUTION_480x270": (480, 270), "RESOLUTION_640x480": (640, 480),
                "RESOLUTION_1280x720": (1280, 720), "RESOLUTION_1920x1080": (1920, 1080)}


class KortexConfig(StrictModel):
    """``[kortex]`` section of the arm server's config file."""

    ip: str = Field("192.168.1.10", min_length=1, description="arm address (Kinova default 192.168.1.10)")
    tcp_port: int = Field(10000, ge=1, le=65535)
    udp_port: int = Field(10001, ge=1, le=65535)
    cyclic_over_udp: bool = Field(True, description="BaseCyclic feedback over its own UDP connection")
    username: str = Field("admin", min_length=1, description=f"overridden by ${ENV_USERNAME}")
    password: str = Field("admin", description=f"overridden by ${ENV_PASSWORD}; prefer the environment")
    session_inactivity_timeout_ms: int = Field(60000, ge=1000, le=3_600_000)
    connection_inactivity_timeout_ms: int = Field(2000, ge=200, le=60000)
    call_timeout_ms: int = Field(3000, ge=100, le=60000, description="RouterClientSendOptions.timeout_ms")
    feedback_rate_hz: float = Field(200.0, ge=10.0, le=1000.0, description="RefreshFeedback polling rate")
    waypoint_period_s: float = Field(0.05, ge=0.025, le=1.0,
                                     description="longest interval between angular waypoints (≥ 25 ms control cycle)")
    start_waypoint_duration_s: float = Field(START_WAYPOINT_DURATION_S, ge=MIN_WAYPOINT_DURATION_S, le=5.0,
                                             description="duration of waypoint 0: from the measured pose to the "
                                                         "trajectory's start (ros_kortex uses 0.5 s)")
    preprocess_allowance_s: float = Field(5.0, ge=0.05, le=60.0, description="wait for START after sending")
    completion_margin_s: float = Field(5.0, ge=0.05, le=60.0, description="wait for END past the trajectory's end")
    start_tolerance_rad: float = Field(1.0 * DEG, gt=0.0, le=0.2)
    position_limit_rad: list[float] = Field(default_factory=lambda: list(_GEN3_POSITION_LIMIT_RAD))
    velocity_limit_rad_s: list[float] = Field(default_factory=lambda: list(_GEN3_VELOCITY_LIMIT_RAD_S))
    acceleration_limit_rad_s2: list[float] = Field(default_factory=lambda: list(_GEN3_ACCELERATION_LIMIT_RAD_S2))

    @field_validator("position_limit_rad", "velocity_limit_rad_s", "acceleration_limit_rad_s2")
    @classmethod
    def _positive(cls, v: list[float], info) -> list[float]:
        if not v or any(x <= 0 for x in v):
            raise ValueError(f"{info.field_name} must be a non-empty list of positive values")
        return v

    def credentials(self) -> tuple[str, str]:
        return os.environ.get(ENV_USERNAME, self.username), os.environ.get(ENV_PASSWORD, self.password)


def _kortex() -> SimpleNamespace:
    """Import the vendor API late: the module must load (config checks, docs) without the wheel."""
    try:
        from kortex_api.autogen.client_stubs.BaseClientRpc import BaseClient
        from kortex_api.autogen.client_stubs.BaseCyclicClientRpc import BaseCyclicClient
        from kortex_api.autogen.client_stubs.ControlConfigClientRpc import ControlConfigClient
        from kortex_api.autogen.client_stubs.DeviceConfigClientRpc import DeviceConfigClient
        from kortex_api.autogen.client_stubs.DeviceManagerClientRpc import DeviceManagerClient
        from kortex_api.autogen.client_stubs.VisionConfigClientRpc import VisionConfigClient
        from kortex_api.autogen.messages import (Base_pb2, Common_pb2, ControlConfig_pb2, DeviceConfig_pb2, Errors_pb2,
                                                 Session_pb2, VisionConfig_pb2)
        from kortex_api.Exceptions.KException import KException
        from kortex_api.Exceptions.KServerException import KServerException
        from kortex_api.RouterClient import RouterClient, RouterClientSendOptions
        from kortex_api.SessionManager import SessionManager
        from kortex_api.TCPTransport import TCPTransport
        from kortex_api.UDPTransport import UDPTransport
    except ImportError as e:
        raise ConfigError(f"kortex backend: the kortex_api wheel is not importable ({e}); run the bridge in its "
                          "own environment (drivers/kinova/README.md)") from None
    return SimpleNamespace(**{k: v for k, v in locals().items() if k != "e"})


def kortex_error_reason(k: SimpleNamespace, exc: Exception) -> tuple[int, str]:
    """(arm.proto reason, text naming the Kortex codes) for a Kortex exception."""
    code = getattr(exc, "get_error_code", lambda: 0)()
    sub = getattr(exc, "get_error_sub_code", lambda: 0)()
    try:
        code_name = k.Errors_pb2.ErrorCodes.Name(code)
    except ValueError:
        code_name = str(code)
    try:
        sub_name = k.Errors_pb2.SubErrorCodes.Name(sub)
    except ValueError:
        sub_name = str(sub)
    return _SUB_ERROR_REASON.get(sub_name, pb.REASON_BACKEND_ERROR), f"Kortex {code_name}/{sub_name}: {exc}"


def trajectory_error(k: SimpleNamespace, e, times: np.ndarray | None = None) -> tuple[int, str]:
    """(arm.proto reason, text) for one Kortex TrajectoryErrorElement: the type, the waypoint (and its time in
    the trajectory), the joint, the value and the permitted range. Fields per TrajectoryErrorElement.md:
    ``index`` is the actuator (0-based), ``waypoint_index`` the waypoint."""
    number = int(e.error_type)
    try:
        name = k.Base_pb2.TrajectoryErrorType.Name(number).removeprefix("TRAJECTORY_ERROR_TYPE_")
    except ValueError:
        name = f"TrajectoryErrorType {number}"
    reason, unit, per_joint = _TRAJECTORY_ERROR_REASON.get(number, (pb.REASON_INVALID_TRAJECTORY, "", False))
    wp = int(e.waypoint_index)
    where = f"waypoint {wp}"
    if times is not None and 0 <= wp < len(times):
        where += f" (t = {times[wp]:.3f} s)"
    if per_joint:
        where += f", J{int(e.index) + 1}"
    lo, hi = float(e.min_value), float(e.max_value)
    text = f"{name} at {where}: {float(e.error_value):.6g}{unit}"
    if hi > lo:
        text += f", permitted {lo:.6g} … {hi:.6g}{unit}"
    elif lo:
        text += f", minimum {lo:.6g}{unit}"
    return reason, text + (f" ({e.message})" if e.message else "")


def trajectory_report(k: SimpleNamespace, elements, times: np.ndarray | None = None) -> tuple[int, str] | None:
    """Reason and text of a TrajectoryErrorReport's elements (the first decides the reason); None if empty."""
    elements = list(elements)
    if not elements:
        return None
    reason, text = trajectory_error(k, elements[0], times)
    return reason, text + (f" (+{len(elements) - 1} more)" if len(elements) > 1 else "")


def wrap_pi(a_rad: np.ndarray) -> np.ndarray:
    """Angles in (−π, π]: π stays π (a plain (a + π) mod 2π − π would give −π)."""
    return math.pi - (math.pi - np.asarray(a_rad)) % (2 * math.pi)


def resample(traj: JointTrajectory, period_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(times, positions) at equal intervals of at most ``period_s``, first and last sample kept: no short
    last interval (Kortex rejects very short waypoint durations)."""
    T = traj.duration_s
    n = max(1, int(math.ceil(T / period_s - 1e-9)))
    t = np.linspace(0.0, T, n + 1)
    q = np.column_stack([np.interp(t, traj.t_s, traj.q[:, j]) for j in range(traj.dof)])
    return t, q


@dataclass
class _Run:
    listener: ExecListener
    duration_s: float  # of the trajectory, after the start waypoint's lead_s
    sent_t: float
    lead_s: float = 0.0
    times: np.ndarray | None = None  # trajectory time of each waypoint
    start_t: float | None = None
    done: threading.Event = None  # type: ignore[assignment]
    stop_reason: tuple[int, str] | None = None
    handle: Any = None
    preprocess_end_seen: bool = False

    def __post_init__(self) -> None:
        self.done = threading.Event()


class KortexBackend(ArmBackend):
    def __init__(self, config: KortexConfig | None = None) -> None:
        self.config = config or KortexConfig()
        self.device = f"kinova-gen3@{self.config.ip}"
        self._k: SimpleNamespace | None = None
        self._lock = threading.RLock()
        self._links: list[list[Any]] = []  # [transport, router, session manager or None]
        self._base = self._cyclic = self._vision = self._devices = None
        self._dof = 7
        self._info: BackendInfo | None = None
        self._sample: ArmState | None = None
        self._feedback_errors = 0
        self._halt = threading.Event()
        self._feedback: threading.Thread | None = None
        self._run: _Run | None = None
        self._watcher: threading.Thread | None = None
        self._estop_latched = False

    # --- connection ---------------------------------------------------------------------------

    def _options(self):
        o = self._k.RouterClientSendOptions()
        o.timeout_ms = self.config.call_timeout_ms
        return o

    def _open(self, transport_cls, port: int):
        k, cfg = self._k, self.config
        transport = transport_cls()
        router = k.RouterClient(transport, k.RouterClient.basicErrorCallback)
        transport.connect(cfg.ip, port)
        session = k.SessionManager(router)
        link = [transport, router, None]
        self._links.append(link)  # so a failed session still closes the transport
        info = k.Session_pb2.CreateSessionInfo()
        info.username, info.password = cfg.credentials()
        info.session_inactivity_timeout = cfg.session_inactivity_timeout_ms
        info.connection_inactivity_timeout = cfg.connection_inactivity_timeout_ms
        session.CreateSession(info)
        link[2] = session
        return router

    def start(self) -> None:
        self._k = k = _kortex()
        cfg = self.config
        try:
            router = self._open(k.TCPTransport, cfg.tcp_port)
            cyclic_router = self._open(k.UDPTransport, cfg.udp_port) if cfg.cyclic_over_udp else router
            self._base = k.BaseClient(router)
            self._cyclic = k.BaseCyclicClient(cyclic_router)
            self._vision = k.VisionConfigClient(router)
            self._devices = k.DeviceManagerClient(router)
            opts = self._options()
            self._dof = int(self._base.GetActuatorCount(options=opts).count)
            control = k.ControlConfigClient(router)
            hard = control.GetKinematicHardLimits(options=opts)
            # the arm validates waypoint lists against its ANGULAR_TRAJECTORY soft limits (ros_kortex's
            # action server raises them to the hard ones before ValidateWaypointList for that reason)
            try:
                mode = k.ControlConfig_pb2.ControlModeInformation()
                mode.control_mode = k.ControlConfig_pb2.ANGULAR_TRAJECTORY
                soft = control.GetKinematicSoftLimits(mode, options=opts)
            except k.KException as e:
                log.warning("kortex: GetKinematicSoftLimits(ANGULAR_TRAJECTORY) failed (%s); using the hard limits", e)
                soft = None
            try:
                v = k.DeviceConfigClient(router).GetFirmwareVersion(options=opts).firmware_version
                firmware = f"{(v >> 16) & 0xFF}.{(v >> 8) & 0xFF}.{v & 0xFF}"
            except k.KException:
                firmware = "unknown"
        except k.KException as e:
            self._disconnect()
            reason, text = kortex_error_reason(k, e)
            raise DeviceDisconnected(self.device, "connect", text) from e
        except Exception as e:  # transport errors of the wheel are not all KExceptions
            self._disconnect()
            raise DeviceDisconnected(self.device, "connect", f"{type(e).__name__}: {e}") from e
        self._info = self._limits_info(hard, soft, firmware)
        self._read_feedback()
        self._halt.clear()
        self._feedback = threading.Thread(target=self._feedback_loop, name="kortex-feedback", daemon=True)
        self._feedback.start()
        log.info("kortex: connected to %s (%d actuators, firmware %s)", cfg.ip, self._dof, firmware)

    def _limits_info(self, hard, soft, firmware: str) -> BackendInfo:
        cfg, n = self.config, self._dof

        def cfg_arr(v: list[float]) -> np.ndarray:
            a = np.asarray(v, dtype=np.float64)
            if a.size != n:
                raise ConfigError(f"kortex: limits list has {a.size} values, the arm {n} actuators")
            return a

        vel = cfg_arr(cfg.velocity_limit_rad_s)
        acc = cfg_arr(cfg.acceleration_limit_rad_s2)
        # the tightest of the arm's hard limits, its angular-trajectory soft limits and the configured ones
        for lim in (hard, soft):
            if lim is None:
                continue
            lv = np.asarray(list(lim.joint_speed_limits), dtype=np.float64) * DEG
            la = np.asarray(list(lim.joint_acceleration_limits), dtype=np.float64) * DEG
            if lv.size == n:
                vel = np.minimum(vel, lv)
            if la.size == n:
                acc = np.minimum(acc, la)
        pos = cfg_arr(cfg.position_limit_rad)
        return BackendInfo(model=f"Kinova Gen3 {n}-DoF", dof=n, position_min_rad=-pos, position_max_rad=pos,
                           velocity_max_rad_s=vel, acceleration_max_rad_s2=acc, firmware_version=firmware,
                           backend="kortex", device=self.device, time_scale=1.0,
                           start_tolerance_rad=cfg.start_tolerance_rad)

    def _disconnect(self) -> None:
        opts = self._k.RouterClientSendOptions() if self._k else None
        if opts is not None:
            opts.timeout_ms = 1000
        for transport, _, session in reversed(self._links):
            try:
                if session is not None:
                    session.CloseSession(opts)
            except Exception:
                pass
            try:
                transport.disconnect()
            except Exception:
                pass
        self._links.clear()

    def close(self) -> None:
        with self._lock:
            run = self._run
        if run is not None:
            self.stop(pb.REASON_SHUTDOWN, "arm server shutting down")
            run.done.wait(2.0)
        self._halt.set()
        for t in (self._feedback, self._watcher):
            if t is not None:
                t.join(3.0)
        self._disconnect()

    def info(self) -> BackendInfo:
        if self._info is None:
            raise DeviceDisconnected(self.device, "info", "not connected")
        return self._info

    def clock(self) -> float:
        return time.monotonic()

    # --- feedback -----------------------------------------------------------------------------

    def _read_feedback(self) -> None:
        k = self._k
        fb = self._cyclic.RefreshFeedback(options=self._options())
        now_wall, now = time.time(), time.monotonic()
        acts = list(fb.actuators)
        q = wrap_pi(np.array([a.position for a in acts]) * DEG)
        dq = np.array([a.velocity for a in acts]) * DEG
        tau = np.array([a.torque for a in acts], dtype=np.float64)
        faults = []
        if fb.base.fault_bank_a or fb.base.fault_bank_b:
            faults.append(fault(pb.REASON_ROBOT_IN_FAULT, -1, f"base fault banks A=0x{fb.base.fault_bank_a:x} "
                                                                  f"B=0x{fb.base.fault_bank_b:x}"))
        for j, a in enumerate(acts):
            if a.fault_bank_a or a.fault_bank_b:
                faults.append(fault(pb.REASON_ACTUATOR_FAULT, j, f"actuator {j + 1} fault banks "
                                                                     f"A=0x{a.fault_bank_a:x} B=0x{a.fault_bank_b:x}"))
        with self._lock:
            run = self._run
            estop = self._estop_latched
        executing = run is not None
        state = fb.base.active_state
        if estop:
            arm_state = pb.ARM_STATE_EMERGENCY_STOPPED
            faults.append(fault(pb.REASON_EMERGENCY_STOP, -1, "emergency stop applied"))
        elif state == k.Common_pb2.ARMSTATE_IN_FAULT:
            arm_state = pb.ARM_STATE_IN_FAULT
        elif executing:
            arm_state = pb.ARM_STATE_MOVING if run.start_t is not None else pb.ARM_STATE_PREPROCESSING
        elif state in (k.Common_pb2.ARMSTATE_SERVOING_READY, k.Common_pb2.ARMSTATE_IDLE):
            arm_state = pb.ARM_STATE_READY
        else:
            arm_state = pb.ARM_STATE_UNSPECIFIED
        self._sample = ArmState(capture_time_s=now_wall, backend_time_s=now, q=q, dq=dq, tau=tau,
                                arm_state=pb.ArmState.Name(arm_state),
                                 faults=tuple(faults), executing=executing)

    def _feedback_loop(self) -> None:
        period = 1.0 / self.config.feedback_rate_hz
        next_t = time.monotonic()
        while not self._halt.is_set():
            try:
                self._read_feedback()
                self._feedback_errors = 0
            except Exception as e:
                self._feedback_errors += 1
                if self._feedback_errors in (1, 10, 100):
                    log.error("kortex: RefreshFeedback failed (%d in a row): %s", self._feedback_errors, e)
            next_t += period
            delay = next_t - time.monotonic()
            if delay < -period:
                next_t, delay = time.monotonic(), 0.0
            self._halt.wait(max(delay, 0.0))

    def read_state(self) -> ArmState | None:
        return self._sample

    def is_executing(self) -> bool:
        with self._lock:
            return self._run is not None

    # --- trajectories -------------------------------------------------------------------------

    def waypoint_list(self, traj: JointTrajectory):
        """The Kortex WaypointList for a trajectory (angles in degrees 0…360, each duration from the previous
        position) and the trajectory time of each waypoint. Waypoint 0 is the trajectory's start, reached from
        the measured pose in ``start_waypoint_duration_s``; the others are ≥ ``MIN_WAYPOINT_DURATION_S`` apart
        (begin_trajectory refuses shorter trajectories)."""
        k = self._k
        t, q = resample(traj, self.config.waypoint_period_s)
        wl = k.Base_pb2.WaypointList()
        wl.duration = 0.0
        wl.use_optimal_blending = False
        for i in range(len(t)):
            wp = wl.waypoints.add()
            wp.name = f"woundscan_{i}"
            wp.angular_waypoint.angles.extend([float(a) for a in np.mod(np.degrees(q[i]), 360.0)])
            wp.angular_waypoint.duration = float(t[i] - t[i - 1]) if i else self.config.start_waypoint_duration_s
        return wl, t

    def begin_trajectory(self, trajectory: JointTrajectory, listener: ExecListener) -> None:
        k = self._k
        if trajectory.dof != self._dof:
            raise BackendRejected(pb.REASON_INVALID_TRAJECTORY, f"{trajectory.dof} joints, the arm has {self._dof}")
        if trajectory.duration_s < MIN_WAYPOINT_DURATION_S:
            raise BackendRejected(pb.REASON_INVALID_TRAJECTORY,
                                  f"{trajectory.duration_s * 1000:.1f} ms trajectory: Kortex rejects waypoint durations "
                                  f"under {MIN_WAYPOINT_DURATION_S * 1000:.0f} ms")
        with self._lock:
            if self._run is not None:
                raise BackendRejected(pb.REASON_BUSY, "a trajectory is already executing")
            if self._estop_latched:
                raise BackendRejected(pb.REASON_EMERGENCY_STOP, "emergency stop is latched (ClearFaults)")
        s = self._sample
        if s is not None:
            off = np.abs(wrap_pi(trajectory.q[0] - s.q))
            if np.any(off > self.config.start_tolerance_rad):
                j = int(np.argmax(off))
                raise BackendRejected(pb.REASON_CONTROL_WRONG_STARTING_POINT,
                                      f"J{j + 1} starts {off[j] / DEG:.2f}° from the measured pose")
        opts = self._options()
        try:
            if self._base.GetArmState(options=opts).active_state == k.Common_pb2.ARMSTATE_IN_FAULT:
                raise BackendRejected(pb.REASON_ROBOT_IN_FAULT, "the arm reports ARMSTATE_IN_FAULT (ClearFaults)")
            mode = k.Base_pb2.ServoingModeInformation()
            mode.servoing_mode = k.Base_pb2.SINGLE_LEVEL_SERVOING
            self._base.SetServoingMode(mode, options=opts)
            wl, times = self.waypoint_list(trajectory)
            report = self._base.ValidateWaypointList(wl, options=opts)
            refused = trajectory_report(k, report.trajectory_error_report.trajectory_error_elements, times)
            if refused is not None:
                raise BackendRejected(refused[0], f"ValidateWaypointList: {refused[1]}")
            run = _Run(listener, trajectory.duration_s, time.monotonic(), lead_s=self.config.start_waypoint_duration_s,
                       times=times)
            run.handle = self._base.OnNotificationActionTopic(self._on_action, k.Base_pb2.NotificationOptions(),
                                                              options=opts)
            with self._lock:
                self._run = run
            try:
                self._base.ExecuteWaypointTrajectory(wl, options=opts)
            except BaseException:
                with self._lock:
                    self._run = None
                self._unsubscribe(run)
                raise
        except k.KException as e:
            reason, text = kortex_error_reason(k, e)
            raise BackendRejected(reason, text) from e
        self._watcher = threading.Thread(target=self._watch, args=(run,), name="kortex-execution", daemon=True)
        self._watcher.start()

    def _unsubscribe(self, run: _Run) -> None:
        if run.handle is None:
            return
        try:
            self._base.Unsubscribe(run.handle, options=self._options())
        except Exception as e:
            log.warning("kortex: Unsubscribe failed: %s", e)
        run.handle = None

    def _finish(self, run: _Run, phase: int, reason: int = pb.REASON_NONE, text: str = "") -> None:
        with self._lock:
            if run.done.is_set():
                return
            run.done.set()
            if self._run is run:
                self._run = None
        elapsed = time.monotonic() - run.start_t if run.start_t is not None else 0.0
        s = self._sample
        run.listener(ExecEvent(phase=phase, progress=self._progress(run, elapsed), elapsed_s=elapsed, reason=reason,
                               text=text, q=tuple(s.q.tolist()) if s is not None else ()))

    @staticmethod
    def _progress(run: _Run, elapsed: float) -> float:
        """Fraction of the trajectory done; the start waypoint's lead-in counts as none of it."""
        return min(max((elapsed - run.lead_s) / run.duration_s, 0.0), 1.0) if run.duration_s else 1.0

    def _on_action(self, notification) -> None:
        """Kortex notification thread: never block here."""
        k = self._k
        with self._lock:
            run = self._run
        if run is None or run.done.is_set():
            return
        ev = notification.action_event
        if ev == k.Base_pb2.ACTION_START:
            if run.start_t is None:
                run.start_t = time.monotonic()
                run.listener(ExecEvent(phase=pb.EXECUTION_PHASE_STARTED))
        elif ev == k.Base_pb2.ACTION_PREPROCESS_END:
            if not run.preprocess_end_seen:  # may come before or after START
                run.preprocess_end_seen = True
                run.listener(ExecEvent(phase=pb.EXECUTION_PHASE_PREPROCESS_END))
        elif ev == k.Base_pb2.ACTION_END:
            self._finish(run, pb.EXECUTION_PHASE_COMPLETED)
        elif ev in (k.Base_pb2.ACTION_ABORT, k.Base_pb2.ACTION_PREPROCESS_ABORT):
            if run.stop_reason is not None:  # we asked for it (Stop, watchdog, e-stop): say why
                reason, text = run.stop_reason
            elif ev == k.Base_pb2.ACTION_PREPROCESS_ABORT:
                # the arm refused the list while preprocessing: its reasons are in GetTrajectoryErrorReport
                # (as ros_kortex's action server does); that is a blocking call, so not on this thread
                threading.Thread(target=self._preprocess_aborted, args=(run,), name="kortex-error-report",
                                 daemon=True).start()
                return
            else:
                try:
                    sub_name = k.Errors_pb2.SubErrorCodes.Name(notification.abort_details)
                except ValueError:
                    sub_name = str(notification.abort_details)
                reason = _SUB_ERROR_REASON.get(sub_name, pb.REASON_BACKEND_ERROR)
                text = f"Kortex ACTION_ABORT ({sub_name})"
            self._finish(run, pb.EXECUTION_PHASE_ABORTED, reason, text)

    def _preprocess_aborted(self, run: _Run) -> None:
        k = self._k
        try:
            report = self._base.GetTrajectoryErrorReport(options=self._options())
            refused = trajectory_report(k, report.trajectory_error_elements, run.times)
            reason, text = refused if refused is not None else (pb.REASON_INVALID_TRAJECTORY, "no error elements")
        except Exception as e:  # the abort stands; say why its report is missing
            reason, text = pb.REASON_BACKEND_ERROR, f"GetTrajectoryErrorReport failed: {e}"
        self._finish(run, pb.EXECUTION_PHASE_ABORTED, reason, f"Kortex ACTION_PREPROCESS_ABORT: {text}")

    def _watch(self, run: _Run) -> None:
        """Progress while it runs; Stop + TIMEOUT if the arm never says END or ABORT."""
        cfg = self.config
        while not run.done.wait(0.05):
            now = time.monotonic()
            if run.start_t is None:
                if now - run.sent_t > cfg.preprocess_allowance_s:
                    self._timeout(run, f"no ACTION_START within {cfg.preprocess_allowance_s:g} s")
                    break
                continue
            elapsed = now - run.start_t
            if elapsed > run.lead_s + run.duration_s + cfg.completion_margin_s:
                self._timeout(run, f"no ACTION_END / ACTION_ABORT within {cfg.completion_margin_s:g} s "
                                   f"of the trajectory's end ({run.lead_s:.2f} s + {run.duration_s:.2f} s)")
                break
            s = self._sample
            with self._lock:  # never after the terminal event (_finish sets done under this lock)
                if not run.done.is_set():
                    run.listener(ExecEvent(phase=pb.EXECUTION_PHASE_PROGRESS,
                                           progress=self._progress(run, elapsed), elapsed_s=elapsed,
                                           q=tuple(s.q.tolist()) if s is not None else ()))
        self._unsubscribe(run)

    def _timeout(self, run: _Run, text: str) -> None:
        log.error("kortex: %s; sending Stop", text)
        try:
            self._base.Stop(options=self._options())
        except Exception as e:
            log.error("kortex: Stop after timeout failed: %s", e)
        self._finish(run, pb.EXECUTION_PHASE_ABORTED, pb.REASON_TIMEOUT, text)

    # --- commands -----------------------------------------------------------------------------

    def _call(self, operation: str, fn) -> None:
        k = self._k
        try:
            fn(options=self._options())
        except k.KException as e:
            reason, text = kortex_error_reason(k, e)
            raise BackendRejected(reason, f"{operation}: {text}") from e

    def stop(self, reason: int = pb.REASON_STOPPED, text: str = "stop requested") -> None:
        with self._lock:
            run = self._run
            if run is not None and run.stop_reason is None:
                run.stop_reason = (reason, text)
        # Kortex decelerates within its limits and then reports ACTION_ABORT
        self._call("Stop", self._base.Stop)

    def emergency_stop(self) -> None:
        with self._lock:
            self._estop_latched = True
            run = self._run
            if run is not None:
                run.stop_reason = (pb.REASON_EMERGENCY_STOP, "emergency stop")
        self._call("ApplyEmergencyStop", self._base.ApplyEmergencyStop)

    def clear_faults(self) -> None:
        with self._lock:
            if self._run is not None:
                raise BackendRejected(pb.REASON_BUSY, "a trajectory is still executing")
        self._call("ClearFaults", self._base.ClearFaults)
        with self._lock:
            self._estop_latched = False

    def camera_calibration(self) -> VisionCalibration:
        k = self._k
        opts = self._options()
        try:
            handles = [h for h in self._devices.ReadAllDevices(options=opts).device_handle
                       if h.device_type == k.DeviceConfig_pb2.VISION]
            if len(handles) != 1:
                raise BackendRejected(pb.REASON_BACKEND_ERROR, f"{len(handles)} vision modules found, expected 1")
            dev = handles[0].device_identifier
            intr = {}
            for name, sensor in (("color", k.VisionConfig_pb2.SENSOR_COLOR), ("depth", k.VisionConfig_pb2.SENSOR_DEPTH)):
                sid = k.VisionConfig_pb2.SensorIdentifier()
                sid.sensor = sensor
                p = self._vision.GetIntrinsicParameters(sid, dev, options=opts)
                res = k.VisionConfig_pb2.Resolution.Name(p.resolution)
                if res not in _RESOLUTIONS:
                    raise BackendRejected(pb.REASON_BACKEND_ERROR, f"{name} sensor reports resolution {res}")
                w, h = _RESOLUTIONS[res]
                d = p.distortion_coeffs
                intr[name] = CameraIntrinsics(w, h, p.focal_length_x, p.focal_length_y, p.principal_point_x,
                                              p.principal_point_y, (d.k1, d.k2, d.p1, d.p2, d.k3))
            e = self._vision.GetExtrinsicParameters(dev, options=opts)
        except k.KException as ex:
            reason, text = kortex_error_reason(k, ex)
            raise BackendRejected(reason, f"VisionConfig: {text}") from ex
        r = e.rotation
        T = np.eye(4)
        T[:3, :3] = [[r.row1.column1, r.row1.column2, r.row1.column3],
                     [r.row2.column1, r.row2.column2, r.row2.column3],
                     [r.row3.column1, r.row3.column2, r.row3.column3]]
        T[:3, 3] = [e.translation.t_x, e.translation.t_y, e.translation.t_z]
        return VisionCalibration(intr["color"], intr["depth"], T)


def create_backend(section: dict[str, Any], source: str, time_scale: float, seed: int | None) -> KortexBackend:
    """Backend factory used by ``woundscan arm-server --backend kortex``."""
    if time_scale != 1.0:
        raise ConfigError("kortex backend: the real arm runs in real time (--time-scale must be 1)")
    return KortexBackend(validate(KortexConfig, section, f"{source} [kortex]"))


__all__ = ["KortexBackend", "KortexConfig", "MIN_WAYPOINT_DURATION_S", "START_WAYPOINT_DURATION_S", "create_backend",
           "kortex_error_reason", "resample", "trajectory_error", "trajectory_report", "wrap_pi"]
