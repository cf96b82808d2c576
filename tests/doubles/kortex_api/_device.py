"""The controller behind the double's transports: a small Gen3 model that tests script.

Not part of the real kortex_api. ``install(ip)`` puts a ``FakeGen3`` on an address; the transports'
``connect(ip, port)`` find it there. Sessions per connection; BaseCyclic feedback in degrees with
angles in 0…360; Stop and ApplyEmergencyStop abort the action; ClearFaults returns to SERVOING_READY.

Waypoint trajectories: ``ValidateWaypointList`` and ``ExecuteWaypointTrajectory`` apply the same rules
(``_trajectory_errors``; each rule names the Kinova document it comes from). "KDOC" below is
Kinovarobotics/Kinova-kortex2_Gen3_G3L ``api_python/doc/markdown/``; the thread numbers are Kinova
staff answers on GitHub. A list refused at execution is reported the way the arm does it: the call
returns, then ACTION_PREPROCESS_ABORT arrives and GetTrajectoryErrorReport has the elements (ros_kortex
``joint_trajectory_action_server.cpp``). An accepted list plays PREPROCESS_START, START, PREPROCESS_END
(after START, as the real arm may send it), then END or ABORT, from the controller's own thread.
"""

from __future__ import annotations

import threading
import time

from kortex_api.autogen.messages import (Base_pb2, BaseCyclic_pb2, Common_pb2, ControlConfig_pb2, DeviceConfig_pb2,
                                         DeviceManager_pb2, Errors_pb2, VisionConfig_pb2)
from kortex_api.Exceptions.KClientException import KClientException
from kortex_api.Exceptions.KServerException import KServerException

DEVICES: dict[str, "FakeGen3"] = {}
VISION_DEVICE_ID = 9
# Kinova staff, Kinova-kortex2_Gen3_G3L#204: "Waypoints lists only support up to 1000 waypoints".
MAX_WAYPOINTS = 1000
# ros_kortex joint_trajectory_action_server.cpp raises every waypoint duration to >= 0.01 s because
# "very small durations are rejected"; the firmware's own threshold is not published.
MIN_WAYPOINT_DURATION_S = 0.01
# Gen3 user guide joint ranges (J2, J4, J6; the others are continuous), in degrees
POSITION_LIMITS_DEG = (None, 128.9, None, 147.8, None, 120.3, None)


def install(ip: str = "192.168.1.10", **kw) -> "FakeGen3":
    dev = FakeGen3(**kw)
    DEVICES[ip] = dev
    return dev


def uninstall(ip: str = "192.168.1.10") -> None:
    dev = DEVICES.pop(ip, None)
    if dev is not None:
        dev.shutdown()


class Link:
    kind = "tcp"
    PORTS = {"tcp": 10000, "udp": 10001}

    def __init__(self) -> None:
        self._dev: FakeGen3 | None = None

    def connect(self, ip: str, port: int) -> None:
        dev = DEVICES.get(ip)
        if dev is None or not dev.online or port != self.PORTS[self.kind]:
            raise KClientException(Errors_pb2.ERROR_PROTOCOL_CLIENT, Errors_pb2.DEVICE_DISCONNECTED,
                                   f"cannot connect to {ip}:{port}")
        self._dev = dev
        dev.links.append(self)

    def disconnect(self) -> None:
        if self._dev is not None:
            self._dev.sessions.pop(id(self), None)
            if self in self._dev.links:
                self._dev.links.remove(self)
            self._dev = None

    def _require(self) -> "FakeGen3":
        if self._dev is None:
            raise KClientException(Errors_pb2.ERROR_PROTOCOL_CLIENT, Errors_pb2.DEVICE_DISCONNECTED,
                                   "transport not connected")
        return self._dev


def _wrap360(a: float) -> float:
    return a % 360.0


def _ang_diff(a: float, b: float) -> float:
    return (a - b + 180.0) % 360.0 - 180.0


def _signed(a: float) -> float:
    """Degrees in (-180, 180], as the arm states joint limits (ros_kortex#131: J4 ±147.823)."""
    return 180.0 - (180.0 - a) % 360.0


class FakeGen3:
    def __init__(self, angles_deg=(0.0, 15.0, 180.0, 230.0, 0.0, 55.0, 90.0), playback_speed: float = 10.0,
                 username: str = "admin", password: str = "admin") -> None:
        self.lock = threading.RLock()
        self.online = True
        self.links: list[Link] = []
        self.sessions: dict[int, Common_pb2.Empty] = {}
        self.session_infos: list = []
        self.credentials = (username, password)
        self.angles = [float(a) for a in angles_deg]
        self.velocities = [0.0] * 7
        self.arm_state = Common_pb2.ARMSTATE_SERVOING_READY
        self.servoing_mode = Base_pb2.SINGLE_LEVEL_SERVOING
        self.estopped = False
        self.frame_id = 0
        self.playback_speed = playback_speed
        self.speed_limits_deg_s = [80.0] * 4 + [70.0] * 3  # GetKinematicHardLimits
        self.accel_limits_deg_s2 = [290.0] * 4 + [600.0] * 3
        self.soft_speed_limits_deg_s: list[float] | None = None  # ANGULAR_TRAJECTORY soft limits; None: = hard
        self.soft_accel_limits_deg_s2: list[float] | None = None
        self.subscribers: dict[int, object] = {}
        self._next_handle = 1
        self.calls: list[str] = []
        self.executed: list = []  # WaypointLists accepted for execution
        self.error_report = Base_pb2.TrajectoryErrorReport()  # of the last list refused at execution
        # scripted behaviour (one-shot unless noted); extra trajectory errors are
        # (type, waypoint_index, actuator index, message[, error_value, min_value, max_value])
        self.validation_errors: list[tuple] = []
        self.preprocess_errors: list[tuple] = []
        self.execute_error: tuple[int, int] | None = None
        self.abort_at: tuple[float, int] | None = None
        self.silent = False
        self.preprocess_end_after_start = True
        self.vision_present = True
        self._exec: threading.Thread | None = None
        self._abort_with: int | None = None

    # --- plumbing -----------------------------------------------------------------------------

    def call(self, transport, options) -> "FakeGen3":
        import sys

        f = sys._getframe(1)
        self.calls.append((f.f_back if f.f_code.co_name == "_dev" else f).f_code.co_name)
        if id(transport) not in self.sessions:
            raise KServerException(Errors_pb2.ERROR_DEVICE, Errors_pb2.INVALID_SESSION, "no session on this connection")
        return self

    def create_session(self, info, transport):
        if (info.username, info.password) != self.credentials:
            raise KServerException(Errors_pb2.ERROR_DEVICE, Errors_pb2.INVALID_PASSWORD, "wrong username or password")
        self.sessions[id(transport)] = info
        self.session_infos.append(info)
        return info

    def close_session(self, session) -> None:
        for k, v in list(self.sessions.items()):
            if v is session:
                del self.sessions[k]

    def shutdown(self) -> None:
        with self.lock:
            self._abort_with = Errors_pb2.CONTROL_MANUAL_STOP
            t = self._exec
        if t is not None:
            t.join(5.0)

    def _notify(self, event: int, abort_details: int = 0) -> None:
        n = Base_pb2.ActionNotification(action_event=event, abort_details=abort_details)
        n.handle.identifier = 1001
        for cb in list(self.subscribers.values()):
            cb(n)

    # --- Base ---------------------------------------------------------------------------------

    def get_arm_state(self):
        return Base_pb2.ArmStateInformation(active_state=self.arm_state)

    def get_actuator_count(self):
        return Base_pb2.ActuatorInformation(count=7)

    def set_servoing_mode(self, info) -> None:
        self.servoing_mode = info.servoing_mode

    def get_servoing_mode(self):
        return Base_pb2.ServoingModeInformation(servoing_mode=self.servoing_mode)

    def _trajectory_errors(self, wl, scripted=()) -> "Base_pb2.TrajectoryErrorReport":
        report = Base_pb2.TrajectoryErrorReport()

        def err(t, wp, msg, joint=0, value=0.0, lo=0.0, hi=0.0):
            e = report.trajectory_error_elements.add()
            e.error_type, e.waypoint_index, e.index, e.message = t, wp, joint, msg
            e.error_value, e.min_value, e.max_value = float(value), float(lo), float(hi)

        for t, wp, joint, msg, *values in scripted:
            err(t, wp, msg, joint, *values)
        wps = list(wl.waypoints)
        # KDOC enums/Base/TrajectoryErrorType.md INVALID_TRAJECTORY_SIZE (9) "outside the limits";
        # the limit, 1000 waypoints, from Kinova-kortex2_Gen3_G3L#204
        if not 1 <= len(wps) <= MAX_WAYPOINTS:
            err(Base_pb2.TRAJECTORY_ERROR_TYPE_INVALID_TRAJECTORY_SIZE, 0, f"{len(wps)} waypoints",
                value=len(wps), lo=1, hi=MAX_WAYPOINTS)
            return report
        for i, wp in enumerate(wps):
            n, d = len(wp.angular_waypoint.angles), wp.angular_waypoint.duration
            # TrajectoryErrorType.md ACTUATOR_COUNT_MISMATCH (2): one value per actuator
            if n != 7:
                err(Base_pb2.TRAJECTORY_ERROR_TYPE_ACTUATOR_COUNT_MISMATCH, i, f"{n} angles for 7 actuators",
                    value=n, lo=7, hi=7)
            # messages/Base/AngularWaypoint.md: duration "to reach this waypoint from the previous
            # position", so waypoint 0 too (from where the arm stands); TrajectoryErrorType.md
            # INVALID_DURATION (3); the 0.01 s floor from ros_kortex (see MIN_WAYPOINT_DURATION_S)
            if not d >= MIN_WAYPOINT_DURATION_S:
                err(Base_pb2.TRAJECTORY_ERROR_TYPE_INVALID_DURATION, i, f"waypoint {i} duration {d:g} s",
                    value=d, lo=MIN_WAYPOINT_DURATION_S)
        if len(report.trajectory_error_elements) > len(scripted):
            return report  # speeds need durations and a full set of angles
        v_max = self.soft_speed_limits_deg_s or self.speed_limits_deg_s
        a_max = self.soft_accel_limits_deg_s2 or self.accel_limits_deg_s2
        # No starting-point rule: waypoint 0 is reached from where the arm stands (Kinova-kortex2_Gen3_G3L
        # api_python/examples/110-Waypoints starts its list away from Home, 5 s for waypoint 0), so that
        # first segment is held to the speed and acceleration rules like the others.
        prev, v_prev, d_prev = list(self.angles), [0.0] * 7, None  # the arm starts at rest where it stands
        for i, wp in enumerate(wps):
            a, d = list(wp.angular_waypoint.angles), wp.angular_waypoint.duration
            v = [_ang_diff(x, y) / d for x, y in zip(a, prev)]
            for j in range(7):
                # TrajectoryErrorType.md INVALID_JOINT_POSITION (11) "exceeds a limit"; ranges from the
                # Gen3 user guide; limits signed in degrees as ros_kortex#131's report shows
                lim = POSITION_LIMITS_DEG[j]
                if lim is not None and abs(_signed(a[j])) > lim + 1e-6:  # the wire carries float32 angles
                    err(Base_pb2.TRAJECTORY_ERROR_TYPE_INVALID_JOINT_POSITION, i,
                        f"joint position of actuator ({j}) exceeds the joint limits", j, _signed(a[j]), -lim, lim)
                # TrajectoryErrorType.md INVALID_JOINT_SPEED (5), limits in deg/s (AngularWaypoint.md), against
                # the ANGULAR_TRAJECTORY soft limits (ros_kortex raises those to the hard ones before it
                # validates, so they are what the arm checks). The double's model: the mean speed of each
                # segment; Kortex's interpolation between waypoints is not published.
                if abs(v[j]) > v_max[j] * 1.001:
                    err(Base_pb2.TRAJECTORY_ERROR_TYPE_INVALID_JOINT_SPEED, i,
                        f"speed of actuator ({j}) over its maximum on segment ({i})", j, v[j], -v_max[j], v_max[j])
                # TrajectoryErrorType.md INVALID_JOINT_ACCELERATION (7). The double's model: the speed change
                # between segments over half their durations, from rest before waypoint 0 and to rest after
                # the last one.
                acc = [(v[j] - v_prev[j]) / (d / 2 if d_prev is None else (d + d_prev) / 2)]
                if i == len(wps) - 1:
                    acc.append(-v[j] / (d / 2))
                for x in acc:
                    if abs(x) > a_max[j] * 1.001:
                        err(Base_pb2.TRAJECTORY_ERROR_TYPE_INVALID_JOINT_ACCELERATION, i,
                            f"acceleration of actuator ({j}) over its maximum on segment ({i})", j, x,
                            -a_max[j], a_max[j])
                        break
            prev, v_prev, d_prev = a, v, d
        return report

    def validate_waypoint_list(self, wl):
        report = Base_pb2.WaypointValidationReport()
        report.trajectory_error_report.CopyFrom(self._trajectory_errors(wl, self.validation_errors))
        self.validation_errors = []
        return report

    def get_trajectory_error_report(self):
        return self.error_report

    def execute_waypoint_trajectory(self, wl) -> None:
        # refusals as KServerException: Errors.proto SubErrorCodes; SINGLE_LEVEL_SERVOING before a waypoint
        # list as in api_python/examples/110-Waypoints; ROBOT_MOVEMENT_IN_PROGRESS while one plays (assumed:
        # whether the arm raises it or reports TRAJECTORY_ALREADY_RUNNING (15) is not documented)
        with self.lock:
            if self.estopped:
                raise KServerException(Errors_pb2.ERROR_DEVICE, Errors_pb2.ROBOT_IN_EMERGENCY_STOP, "e-stop applied")
            if self.arm_state == Common_pb2.ARMSTATE_IN_FAULT:
                raise KServerException(Errors_pb2.ERROR_DEVICE, Errors_pb2.ROBOT_IN_FAULT, "robot in fault")
            if self.servoing_mode != Base_pb2.SINGLE_LEVEL_SERVOING:
                raise KServerException(Errors_pb2.ERROR_DEVICE, Errors_pb2.WRONG_SERVOING_MODE, "wrong servoing mode")
            if self._exec is not None and self._exec.is_alive():
                raise KServerException(Errors_pb2.ERROR_DEVICE, Errors_pb2.ROBOT_MOVEMENT_IN_PROGRESS, "moving")
            if self.execute_error is not None:
                code, sub = self.execute_error
                self.execute_error = None
                raise KServerException(code, sub, "scripted refusal")
            # Kinova staff, ros_kortex#337: the validation "is also run when ExecuteWaypointList() is called"
            report = self._trajectory_errors(wl, self.preprocess_errors)
            self.preprocess_errors = []
            self._abort_with = None
            if report.trajectory_error_elements:
                self.error_report = report
                self._exec = threading.Thread(target=self._refuse, name="fake-gen3-controller", daemon=True)
            else:
                self.executed.append(wl)
                self._exec = threading.Thread(target=self._play, args=(wl, self.abort_at, self.silent),
                                              name="fake-gen3-controller", daemon=True)
                self.abort_at, self.silent = None, False
            self._exec.start()

    def _refuse(self) -> None:
        self._notify(Base_pb2.ACTION_PREPROCESS_START)
        self._notify(Base_pb2.ACTION_PREPROCESS_ABORT)

    def _play(self, wl, abort_at, silent) -> None:
        self._notify(Base_pb2.ACTION_PREPROCESS_START)
        if not self.preprocess_end_after_start:
            self._notify(Base_pb2.ACTION_PREPROCESS_END)
        self._notify(Base_pb2.ACTION_START)
        if self.preprocess_end_after_start:
            self._notify(Base_pb2.ACTION_PREPROCESS_END)
        total = sum(wp.angular_waypoint.duration for wp in wl.waypoints)
        done = 0.0
        with self.lock:
            prev = list(self.angles)  # waypoint 0 is reached from where the arm stands
        for wp in wl.waypoints:
            target = list(wp.angular_waypoint.angles)
            d = wp.angular_waypoint.duration
            steps = max(1, int(d / self.playback_speed / 0.002))
            for k in range(1, steps + 1):
                with self.lock:
                    reason = self._abort_with
                    if reason is None and abort_at is not None and (done + d * k / steps) / total >= abort_at[0]:
                        reason = abort_at[1]
                    if reason is not None:
                        self.velocities = [0.0] * 7
                if reason is not None:
                    if not silent:
                        self._notify(Base_pb2.ACTION_ABORT, reason)
                    return
                with self.lock:
                    s = k / steps
                    self.angles = [_wrap360(p + s * _ang_diff(t, p)) for p, t in zip(prev, target)]
                    self.velocities = [_ang_diff(t, p) / d for p, t in zip(prev, target)]
                time.sleep(0.002)
            done += d
            prev = target
        with self.lock:
            self.velocities = [0.0] * 7
        if not silent:
            self._notify(Base_pb2.ACTION_END)

    def subscribe_actions(self, callback, options):
        h = Common_pb2.NotificationHandle(identifier=self._next_handle)
        self.subscribers[self._next_handle] = callback
        self._next_handle += 1
        return h

    def unsubscribe(self, handle) -> None:
        self.subscribers.pop(handle.identifier, None)

    def stop(self) -> None:
        with self.lock:
            if self._exec is not None and self._exec.is_alive():
                self._abort_with = Errors_pb2.CONTROL_MANUAL_STOP

    def apply_emergency_stop(self) -> None:
        with self.lock:
            self.estopped = True
            self.arm_state = Common_pb2.ARMSTATE_IN_FAULT
            if self._exec is not None and self._exec.is_alive():
                self._abort_with = Errors_pb2.ROBOT_IN_EMERGENCY_STOP

    def clear_faults(self) -> None:
        with self.lock:
            self.estopped = False
            self.arm_state = Common_pb2.ARMSTATE_SERVOING_READY

    def wait_idle(self, timeout_s: float = 5.0) -> None:
        t = self._exec
        if t is not None:
            t.join(timeout_s)

    # --- BaseCyclic ---------------------------------------------------------------------------

    def refresh_feedback(self):
        with self.lock:
            self.frame_id += 1
            fb = BaseCyclic_pb2.Feedback(frame_id=self.frame_id)
            fb.base.active_state = self.arm_state
            if self.arm_state == Common_pb2.ARMSTATE_IN_FAULT and not self.estopped:
                fb.base.fault_bank_a = 0x1
            for a, v in zip(self.angles, self.velocities):
                act = fb.actuators.add()
                act.position, act.velocity, act.torque = a, v, 0.5
            return fb

    # --- configuration services -----------------------------------------------------------------

    def read_all_devices(self):
        hs = DeviceManager_pb2.DeviceHandles()
        hs.device_handle.add().device_type = DeviceConfig_pb2.BASE
        for i in range(7):
            h = hs.device_handle.add()
            h.device_type = DeviceConfig_pb2.BIG_ACTUATOR if i < 4 else DeviceConfig_pb2.SMALL_ACTUATOR
            h.device_identifier = 2 + i
        if self.vision_present:
            h = hs.device_handle.add()
            h.device_type, h.device_identifier = DeviceConfig_pb2.VISION, VISION_DEVICE_ID
        return hs

    def get_intrinsics(self, sensor_id, device_id):
        if device_id != VISION_DEVICE_ID or not self.vision_present:
            raise KServerException(Errors_pb2.ERROR_DEVICE, Errors_pb2.INVALID_DEVICE, f"no vision device {device_id}")
        p = VisionConfig_pb2.IntrinsicParameters(sensor=sensor_id.sensor)
        if sensor_id.sensor == VisionConfig_pb2.SENSOR_COLOR:
            p.resolution = VisionConfig_pb2.RESOLUTION_1280x720
            p.focal_length_x, p.focal_length_y, p.principal_point_x, p.principal_point_y = 1297.67, 1298.63, 620.91, 238.28
            p.distortion_coeffs.k1 = 0.08
        else:
            p.resolution = VisionConfig_pb2.RESOLUTION_480x270
            p.focal_length_x, p.focal_length_y, p.principal_point_x, p.principal_point_y = 360.01, 360.01, 243.87, 137.92
        return p

    def get_extrinsics(self, device_id):
        if device_id != VISION_DEVICE_ID or not self.vision_present:
            raise KServerException(Errors_pb2.ERROR_DEVICE, Errors_pb2.INVALID_DEVICE, f"no vision device {device_id}")
        e = VisionConfig_pb2.ExtrinsicParameters()
        e.rotation.row1.column1 = e.rotation.row2.column2 = e.rotation.row3.column3 = 1.0
        e.translation.t_x = -0.0275
        return e

    def get_kinematic_hard_limits(self):
        return ControlConfig_pb2.KinematicLimits(joint_speed_limits=self.speed_limits_deg_s,
                                                 joint_acceleration_limits=self.accel_limits_deg_s2)

    def get_kinematic_soft_limits(self, info):
        if info.control_mode != ControlConfig_pb2.ANGULAR_TRAJECTORY:
            raise KServerException(Errors_pb2.ERROR_DEVICE, Errors_pb2.UNSUPPORTED_OPTION, "double: angular only")
        return ControlConfig_pb2.KinematicLimits(
            control_mode=info.control_mode,
            joint_speed_limits=self.soft_speed_limits_deg_s or self.speed_limits_deg_s,
            joint_acceleration_limits=self.soft_accel_limits_deg_s2 or self.accel_limits_deg_s2)

    def get_firmware_version(self):
        return DeviceConfig_pb2.FirmwareVersion(firmware_version=(2 << 16) | (6 << 8) | 0)
