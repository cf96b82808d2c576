"""The controller behind the double's transports: a small Gen3 model that tests script.

Not part of the real kortex_api. ``install(ip)`` puts a ``FakeGen3`` on an address; the transports'
``connect(ip, port)`` find it there. Behaviour follows the Kortex documentation and examples:
sessions per connection, ValidateWaypointList reports (starting point, speed, duration, count),
ExecuteWaypointTrajectory refused in fault / e-stop / wrong servoing mode / while moving, action
notifications from the controller's own thread (START, then PREPROCESS_END — after START, as
the real arm may send it — then END or ABORT), Stop and ApplyEmergencyStop abort the action,
ClearFaults returns to SERVOING_READY, BaseCyclic feedback in degrees with angles in 0…360.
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
        self.speed_limits_deg_s = [80.0] * 4 + [70.0] * 3
        self.accel_limits_deg_s2 = [290.0] * 4 + [600.0] * 3
        self.subscribers: dict[int, object] = {}
        self._next_handle = 1
        self.calls: list[str] = []
        self.executed: list = []  # WaypointLists accepted for execution
        # scripted behaviour (one-shot unless noted)
        self.validation_errors: list[tuple[int, int, str]] = []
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

    def validate_waypoint_list(self, wl):
        report = Base_pb2.WaypointValidationReport()
        errs = report.trajectory_error_report.trajectory_error_elements

        def err(t, i, msg, **kw):
            e = errs.add()
            e.error_type, e.index, e.message = t, i, msg
            for k, v in kw.items():
                setattr(e, k, v)

        for t, i, msg in self.validation_errors:
            err(t, i, msg)
        self.validation_errors = []
        prev = self.angles
        for i, wp in enumerate(wl.waypoints):
            a = list(wp.angular_waypoint.angles)
            if len(a) != 7:
                err(Base_pb2.TRAJECTORY_ERROR_TYPE_ACTUATOR_COUNT_MISMATCH, i, f"{len(a)} angles for 7 actuators")
                continue
            d = wp.angular_waypoint.duration
            if i == 0:
                off = max(abs(_ang_diff(x, y)) for x, y in zip(a, self.angles))
                if off > 1.0:
                    err(Base_pb2.TRAJECTORY_ERROR_TYPE_WRONG_STARTING_POINT, 0, f"first waypoint {off:.2f} deg away",
                        error_value=off, max_value=1.0)
            elif d <= 0:
                err(Base_pb2.TRAJECTORY_ERROR_TYPE_INVALID_DURATION, i, "waypoint duration must be positive")
            else:
                for j, (x, y) in enumerate(zip(a, prev)):
                    v = abs(_ang_diff(x, y)) / d
                    if v > self.speed_limits_deg_s[j] * 1.001:
                        err(Base_pb2.TRAJECTORY_ERROR_TYPE_INVALID_SPEED, i, f"joint {j} {v:.1f} deg/s",
                            error_identifier=Base_pb2.TRAJECTORY_ERROR_IDENTIFIER_VELOCITY, error_value=v,
                            max_value=self.speed_limits_deg_s[j])
                        break
            prev = a
        return report

    def execute_waypoint_trajectory(self, wl) -> None:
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
            self.executed.append(wl)
            self._abort_with = None
            self._exec = threading.Thread(target=self._play, args=(wl, self.abort_at, self.silent),
                                          name="fake-gen3-controller", daemon=True)
            self.abort_at, self.silent = None, False
            self._exec.start()

    def _play(self, wl, abort_at, silent) -> None:
        self._notify(Base_pb2.ACTION_START)
        if self.preprocess_end_after_start:
            self._notify(Base_pb2.ACTION_PREPROCESS_END)
        total = sum(wp.angular_waypoint.duration for wp in wl.waypoints[1:]) or 1e-9
        done = 0.0
        prev = list(wl.waypoints[0].angular_waypoint.angles)
        for wp in wl.waypoints[1:]:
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

    def get_firmware_version(self):
        return DeviceConfig_pb2.FirmwareVersion(firmware_version=(2 << 16) | (6 << 8) | 0)
