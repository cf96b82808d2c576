"""Simulated Kinova Gen3 7-DoF: a backend of the arm server (``woundscan arm-server --backend sim``).

The true joint state is integrated at 1 kHz of sim time. Each joint is a critically damped
second-order servo following the commanded position (ramp lag = ``tracking_lag_s``, 15 ms by
default); the daemon only ever sees the *measured* state (encoder noise added, seeded), while the
true state stays here for the sensor simulators (``SimTruth.GetTrueState``).

Kortex-like behaviour: a trajectory is validated on receipt (velocity / acceleration limits, joint
limits, starting point within ``start_tolerance_rad`` of the measured pose, starting speed), then
"preprocessed" for ``preprocess_delay_s`` before it starts; a following error over 3° raises a
warning, over 5° a fault; faults and the e-stop latch until ClearFaults; Stop decelerates every
joint within its acceleration limit. Fault injection (blocked joint, actuator fault, stalled state
stream) is reachable over gRPC through the sim-only ``SimTruth`` service.

Sim time runs ``time_scale`` × wall time so tests can run faster than real time. If the host stalls,
sim time advances at most ``max_wall_gap_s`` × ``time_scale`` per tick: the simulated arm then
pauses with its host instead of jumping ahead (the real arm would not pause — which is exactly why
the server, not the simulator, owns the watchdog).
"""

from __future__ import annotations

import collections
import math
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pydantic import Field, field_validator

from woundscan.core.types import ArmFaultReport, ArmState
from woundscan.core.config import StrictModel, validate
from woundscan.core.errors import ConfigError
from woundscan.drivers.kinova.pb import arm_pb2 as pb
from woundscan.mocks.pb import sim_truth_pb2 as sim_pb
from woundscan.mocks.pb import sim_truth_pb2_grpc as sim_pb_grpc
from woundscan.drivers.kinova.server import (ArmBackend, BackendInfo, BackendRejected, ExecEvent, ExecListener,
                                   fault, VisionCalibration, software_version)
from woundscan.core.trajectory import JointTrajectory

DOF = 7
DEG = math.pi / 180.0
# DESIGN.md "Hardware facts": J2 ±128.9°, J4 ±147.8°, J6 ±120.3°, the continuous joints ±2π here.
GEN3_POSITION_LIMIT_RAD = (2 * math.pi, 128.9 * DEG, 2 * math.pi, 147.8 * DEG, 2 * math.pi, 120.3 * DEG, 2 * math.pi)
GEN3_VELOCITY_LIMIT_RAD_S = (1.3963, 1.3963, 1.3963, 1.3963, 1.2218, 1.2218, 1.2218)
# Kinova does not publish joint acceleration limits in the user guide; these are the values the
# ros2_kortex joint_limits.yaml uses for the large / small actuators (configurable).
GEN3_ACCELERATION_LIMIT_RAD_S2 = (5.19, 5.19, 5.19, 5.19, 9.99, 9.99, 9.99)
# Kinova's "Home" pose (0, 15, 180, 230, 0, 55, 90)° with J4 written inside its ±147.8° range.
GEN3_HOME_RAD = (0.0, 15 * DEG, math.pi, -130 * DEG, 0.0, 55 * DEG, math.pi / 2)
# Supervision trips a joint-limit fault this far beyond a limit (encoder noise must not trip it).
_LIMIT_TRIP_RAD = 1e-3
# Rough effective inertias (kg·m²) so the torque field responds to motion; no gravity model.
_INERTIA = np.array([0.6, 0.9, 0.35, 0.4, 0.06, 0.06, 0.03])


def _seven(v: list[float], name: str) -> list[float]:
    if len(v) != DOF:
        raise ValueError(f"{name} needs {DOF} values, got {len(v)}")
    return v


class ArmSimConfig(StrictModel):
    """``[sim]`` section of the arm server's config file."""

    tracking_lag_s: float = Field(0.015, ge=0.002, le=0.1,
                                  description="servo lag behind a ramp; natural frequency = 2 / lag")
    encoder_noise_rad: float = Field(1e-4, ge=0.0, le=0.01, description="σ of measured joint positions")
    velocity_noise_rad_s: float = Field(1e-3, ge=0.0, le=0.1, description="σ of measured joint velocities")
    torque_noise_nm: float = Field(0.05, ge=0.0, le=5.0, description="σ of measured joint torques")
    preprocess_delay_s: float = Field(0.5, ge=0.0, le=5.0, description="sim time from accept to START")
    start_tolerance_rad: float = Field(1.0 * DEG, gt=0.0, le=0.2,
                                       description="max |first sample - measured pose| per joint")
    start_speed_tolerance_rad_s: float = Field(0.01, ge=0.0, le=0.5, description="max |qd| of the first sample")
    limit_tolerance: float = Field(0.02, ge=0.0, le=0.2,
                                   description="relative slack on velocity / acceleration limits")
    following_warning_rad: float = Field(3.0 * DEG, gt=0.0, le=0.5)
    following_fault_rad: float = Field(5.0 * DEG, gt=0.0, le=0.5)
    brake_deceleration_rad_s2: float = Field(25.0, ge=1.0, le=200.0,
                                             description="deceleration on e-stop and faults")
    settle_tolerance_rad: float = Field(0.1 * DEG, gt=0.0, le=0.05,
                                        description="END is reported once every joint is this close")
    settle_timeout_s: float = Field(0.5, ge=0.0, le=5.0, description="END at the latest this long after t_end")
    progress_period_s: float = Field(0.05, ge=0.005, le=1.0)
    max_wall_gap_s: float = Field(0.02, ge=0.002, le=0.5)
    initial_positions_rad: list[float] = Field(default_factory=lambda: list(GEN3_HOME_RAD))
    position_limit_rad: list[float] = Field(default_factory=lambda: list(GEN3_POSITION_LIMIT_RAD))
    velocity_limit_rad_s: list[float] = Field(default_factory=lambda: list(GEN3_VELOCITY_LIMIT_RAD_S))
    acceleration_limit_rad_s2: list[float] = Field(default_factory=lambda: list(GEN3_ACCELERATION_LIMIT_RAD_S2))

    @field_validator("initial_positions_rad", "position_limit_rad", "velocity_limit_rad_s",
                     "acceleration_limit_rad_s2")
    @classmethod
    def _check7(cls, v: list[float], info) -> list[float]:
        _seven(v, info.field_name)
        if info.field_name != "initial_positions_rad" and any(x <= 0 for x in v):
            raise ValueError(f"{info.field_name} must be positive")
        return v


@dataclass
class _Execution:
    traj: JointTrajectory
    listener: ExecListener
    accepted_t: float
    start_t: float | None = None
    max_following_error: float = 0.0
    next_progress_t: float = 0.0
    end_t: float | None = None


# Arm modes (internal; mapped onto pb.ArmState)
_READY, _PREPROCESS, _MOVING, _STOPPING, _BRAKING, _FAULT, _ESTOP = range(7)
_STATE_PB = {_READY: pb.ARM_STATE_READY, _PREPROCESS: pb.ARM_STATE_PREPROCESSING, _MOVING: pb.ARM_STATE_MOVING,
             _STOPPING: pb.ARM_STATE_STOPPING, _BRAKING: pb.ARM_STATE_STOPPING, _FAULT: pb.ARM_STATE_IN_FAULT,
             _ESTOP: pb.ARM_STATE_EMERGENCY_STOPPED}


class SimGen3Backend(ArmBackend):
    """The simulated arm. ``threaded=False`` leaves time to the caller (``advance``): unit tests."""

    DT_S = 0.001

    def __init__(self, config: ArmSimConfig | None = None, time_scale: float = 1.0, seed: int | None = None,
                 threaded: bool = True) -> None:
        if not (0.01 <= time_scale <= 100.0):
            raise ConfigError(f"sim arm: time_scale {time_scale} outside 0.01 … 100")
        self.config = cfg = config or ArmSimConfig()
        self.time_scale = float(time_scale)
        self._rng = np.random.default_rng(seed)
        self._threaded = threaded
        self._lock = threading.RLock()
        self._deliver_lock = threading.Lock()
        self._q = np.array(cfg.initial_positions_rad, dtype=np.float64)
        self._dq = np.zeros(DOF)
        self._ddq = np.zeros(DOF)
        self._r = self._q.copy()  # commanded position
        self._rd = np.zeros(DOF)  # commanded velocity
        self._lim_q = np.array(cfg.position_limit_rad)
        self._lim_v = np.array(cfg.velocity_limit_rad_s)
        self._lim_a = np.array(cfg.acceleration_limit_rad_s2)
        # |q| beyond which supervision faults, per joint: lim + trip normally; after ClearFaults left a
        # joint beyond its limit, where it is (+ trip), ratcheting back as it moves inside (_supervise)
        self._trip_q = self._lim_q + _LIMIT_TRIP_RAD
        self._wn = 2.0 / cfg.tracking_lag_s
        self._t = 0.0
        self._mode = _READY
        self._after_brake = _FAULT
        self._exec: _Execution | None = None
        self._abort: tuple[int, str] | None = None  # reason for the running execution once stopped
        self._faults: list[ArmFaultReport] = []
        self._warnings: list[ArmFaultReport] = []
        self._blocked = np.zeros(DOF, dtype=bool)
        self._blocked_until = np.full(DOF, np.inf)
        self._stall_until = -1.0
        self._thread: threading.Thread | None = None
        self._halt = threading.Event()
        self._pending: list[tuple[ExecListener, ExecEvent]] = []
        self._debt_s = 0.0
        self._resting = False
        # 1 kHz (sim) history of the true state, noise added when read: what the encoders reported
        self._history: collections.deque = collections.deque(maxlen=512)

    # --- lifecycle ---------------------------------------------------------------------------

    def start(self) -> None:
        if self._threaded and self._thread is None:
            self._halt.clear()
            self._thread = threading.Thread(target=self._run, name="arm-sim-physics", daemon=True)
            self._thread.start()

    def close(self) -> None:
        self._halt.set()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None

    def info(self) -> BackendInfo:
        return BackendInfo(
            model="Kinova Gen3 7-DoF (simulated)", dof=DOF, position_min_rad=-self._lim_q.copy(),
            position_max_rad=self._lim_q.copy(), velocity_max_rad_s=self._lim_v.copy(),
            acceleration_max_rad_s2=self._lim_a.copy(), firmware_version=f"sim-{software_version()}",
            backend="sim", device="kinova-gen3-sim", time_scale=self.time_scale,
            start_tolerance_rad=self.config.start_tolerance_rad)

    def clock(self) -> float:
        return self._t

    # --- time ---------------------------------------------------------------------------------

    def _run(self) -> None:
        last = time.monotonic()
        while not self._halt.is_set():
            # at rest the history is filled in 5 ms batches (still 1 kHz of sim time); moving, every ms
            time.sleep(0.005 if self._resting else 0.001)
            now = time.monotonic()
            gap = min(now - last, self.config.max_wall_gap_s)
            last = now
            self.advance(gap * self.time_scale)

    def advance(self, sim_s: float) -> None:
        """Integrate ``sim_s`` seconds of sim time (the physics thread calls this; tests may too)."""
        with self._lock:
            self._debt_s += sim_s
            n = int(self._debt_s / self.DT_S + 1e-9)
            self._debt_s -= n * self.DT_S
            wall = time.time()
            self._resting = self._at_rest()
            if n and self._resting:
                # nothing moves and nothing is commanded: integrating would change nothing, so only
                # time advances (an idle simulator must not eat a core of a shared test machine)
                q, dq, ddq = self._q.copy(), self._dq.copy(), self._ddq.copy()
                faults, warnings = tuple(self._faults), tuple(self._warnings)
                for _ in range(min(n, self._history.maxlen)):
                    self._t += self.DT_S
                    self._history.append((self._t, wall, q, dq, ddq, self._mode, False, faults, warnings))
                self._t += self.DT_S * max(n - self._history.maxlen, 0)
                n = 0
            for _ in range(n):
                self._step()
                self._history.append((self._t, wall, self._q.copy(), self._dq.copy(), self._ddq.copy(), self._mode,
                                      self._exec is not None, tuple(self._faults), tuple(self._warnings)))
        self._flush()

    def _at_rest(self) -> bool:
        if self._exec is not None or self._mode not in (_READY, _FAULT, _ESTOP):
            return False
        if self._mode == _READY:
            if np.max(np.abs(self._dq)) > 1e-9 or np.max(np.abs(self._r - self._q)) > 1e-9 or np.any(self._rd):
                return False
            self._q = self._r.copy()  # settled to within 1e-9 rad: snap, so the state is exactly constant
        self._dq = np.zeros(DOF)
        self._ddq = np.zeros(DOF)
        return True

    # --- physics ------------------------------------------------------------------------------

    def _emit(self, phase: int, **kw: Any) -> None:
        ex = self._exec
        if ex is None:
            return
        elapsed = (self._t - ex.start_t) if ex.start_t is not None else 0.0
        progress = min(max(elapsed / ex.traj.duration_s, 0.0), 1.0) if ex.start_t is not None else 0.0
        ev = ExecEvent(phase=phase, progress=progress, elapsed_s=elapsed, max_following_error_rad=ex.max_following_error,
                       q=tuple(self._measured_q().tolist()), **kw)
        self._pending.append((ex.listener, ev))
        if phase in (pb.EXECUTION_PHASE_COMPLETED, pb.EXECUTION_PHASE_ABORTED):
            self._exec = None

    def _reference(self, ex: _Execution, tau: float) -> tuple[NDArray, NDArray]:
        tr = ex.traj
        if tau >= tr.duration_s:
            return tr.q[-1].copy(), np.zeros(DOF)
        i = int(np.searchsorted(tr.t_s, tau, side="right")) - 1
        i = min(max(i, 0), len(tr.t_s) - 2)
        h = tr.t_s[i + 1] - tr.t_s[i]
        s = (tau - tr.t_s[i]) / h
        q0, q1, v0, v1 = tr.q[i], tr.q[i + 1], tr.qd[i], tr.qd[i + 1]
        # cubic Hermite on position (samples carry velocities), linear on velocity
        h00, h10, h01, h11 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s, -2 * s**3 + 3 * s**2, s**3 - s**2
        return h00 * q0 + h10 * h * v0 + h01 * q1 + h11 * h * v1, v0 + s * (v1 - v0)

    def _finish_abort(self, default_reason: int, default_text: str) -> None:
        if self._exec is not None:
            reason, text = self._abort or (default_reason, default_text)
            self._emit(pb.EXECUTION_PHASE_ABORTED, reason=reason, text=text)
        self._abort = None

    def _begin_stop(self, reason: int, text: str) -> None:
        """Controlled stop: ramp the command velocity to zero within the joint acceleration limits."""
        if self._exec is not None and self._abort is None:
            self._abort = (reason, text)
        if self._mode == _PREPROCESS:  # nothing moves yet: end at once
            self._mode = _READY
            self._finish_abort(reason, text)
        elif self._mode == _MOVING:
            self._mode = _STOPPING  # ramps from the current command (_r, _rd): continuous

    def _begin_brake(self, reason: int, text: str, then: int) -> None:
        """Fault / e-stop: the brakes decelerate the joints whatever the command; latched in ``then``."""
        if self._exec is not None and self._abort is None:
            self._abort = (reason, text)
        self._mode = _BRAKING
        self._after_brake = then

    def _fault(self, code: int, joint: int, text: str) -> None:
        self._faults.append(fault(code, joint, text))
        self._begin_brake(code, text, _FAULT)

    def _step(self) -> None:
        dt = self.DT_S
        t = self._t + dt
        self._t = t
        ex = self._exec
        cfg = self.config
        mode = self._mode
        if mode == _PREPROCESS and ex is not None and t - ex.accepted_t >= cfg.preprocess_delay_s:
            ex.start_t = t
            ex.next_progress_t = t
            self._mode = mode = _MOVING
            self._emit(pb.EXECUTION_PHASE_PREPROCESS_END)
            self._emit(pb.EXECUTION_PHASE_STARTED)
        if mode == _MOVING and ex is not None:
            self._r, self._rd = self._reference(ex, t - ex.start_t)
        elif mode == _STOPPING:
            dv = np.minimum(np.abs(self._rd), self._lim_a * dt)
            self._rd = self._rd - np.sign(self._rd) * dv
            self._r = self._r + self._rd * dt
        if mode in (_FAULT, _ESTOP):
            # brakes engaged: the arm holds where it stopped
            ddq = np.zeros(DOF)
            self._dq[:] = 0.0
            self._r, self._rd = self._q.copy(), np.zeros(DOF)
        elif mode == _BRAKING:
            ddq = -np.sign(self._dq) * np.minimum(np.abs(self._dq) / dt, cfg.brake_deceleration_rad_s2)
        else:
            # critically damped servo on the command, no feed-forward: that is where the lag comes from
            wn = self._wn
            ddq = wn * wn * (self._r - self._q) - 2.0 * wn * self._dq
        self._blocked &= ~(self._blocked_until <= t)
        ddq[self._blocked] = 0.0
        self._dq = self._dq + ddq * dt
        self._dq[self._blocked] = 0.0
        self._q = self._q + self._dq * dt
        self._ddq = ddq
        if mode == _BRAKING:
            self._r, self._rd = self._q.copy(), np.zeros(DOF)
            if not np.any(self._dq):
                self._mode = self._after_brake
                self._finish_abort(pb.REASON_ROBOT_IN_FAULT, "arm fault")
        elif mode == _STOPPING and not np.any(self._rd) and np.all(np.abs(self._dq) < 1e-3):
            self._mode = _READY
            # a stopped Gen3 holds where it *is*: a joint that lagged its reference (obstructed)
            # must not spring to it once the obstruction goes away
            self._r = self._q.copy()
            self._finish_abort(pb.REASON_STOPPED, "stopped")
        self._supervise(t)

    def _supervise(self, t: float) -> None:
        cfg = self.config
        if self._mode not in (_READY, _PREPROCESS, _MOVING, _STOPPING):
            self._warnings = []
            return
        err = np.abs(self._r - self._q)
        ex = self._exec
        if ex is not None and self._mode in (_MOVING, _STOPPING):
            ex.max_following_error = max(ex.max_following_error, float(err.max()))
        self._warnings = [fault(pb.REASON_FOLLOWING_ERROR, int(j), f"J{j + 1} following error {err[j] / DEG:.2f}°")
                          for j in np.flatnonzero(err > cfg.following_warning_rad)]
        bad = np.flatnonzero(err > cfg.following_fault_rad)
        if bad.size:
            j = int(bad[0])
            self._fault(pb.REASON_FOLLOWING_ERROR, j,
                        f"J{j + 1} following error {err[j] / DEG:.1f}° over the {cfg.following_fault_rad / DEG:.1f}° "
                        "fault threshold")
            return
        aq = np.abs(self._q)
        over = np.flatnonzero(aq > self._trip_q)
        if over.size:
            j = int(over[0])
            self._fault(pb.REASON_JOINT_LIMIT, j,
                        f"J{j + 1} at {self._q[j] / DEG:.1f}° beyond its limit ±{self._lim_q[j] / DEG:.1f}°")
            return
        # a joint cleared beyond its limit may only head back: its trip point follows it inward, never out
        self._trip_q = np.maximum(self._lim_q + _LIMIT_TRIP_RAD, np.minimum(self._trip_q, aq + _LIMIT_TRIP_RAD))
        if ex is not None and self._mode == _MOVING and ex.start_t is not None:
            if t >= ex.next_progress_t:
                ex.next_progress_t = t + cfg.progress_period_s
                self._emit(pb.EXECUTION_PHASE_PROGRESS)
            t_end = ex.start_t + ex.traj.duration_s
            if t >= t_end and (float(np.max(np.abs(ex.traj.q[-1] - self._q))) < cfg.settle_tolerance_rad
                               or t >= t_end + cfg.settle_timeout_s):
                self._mode = _READY
                self._r, self._rd = ex.traj.q[-1].copy(), np.zeros(DOF)
                self._emit(pb.EXECUTION_PHASE_COMPLETED)

    # --- measurement --------------------------------------------------------------------------

    def _measured_q(self) -> NDArray[np.float64]:
        return self._q + self._rng.normal(0.0, self.config.encoder_noise_rad, DOF)

    def _sample(self, t: float, wall: float, q, dq, ddq, mode: int, executing: bool, faults, warnings) -> ArmState:
        cfg = self.config
        return ArmState(capture_time_s=wall, backend_time_s=t, q=q + self._rng.normal(0.0, cfg.encoder_noise_rad, DOF),
                         dq=dq + self._rng.normal(0.0, cfg.velocity_noise_rad_s, DOF),
                         tau=_INERTIA * ddq + self._rng.normal(0.0, cfg.torque_noise_nm, DOF),
                         arm_state=pb.ArmState.Name(_STATE_PB[mode]), faults=faults, warnings=warnings, executing=executing)

    def read_state(self) -> ArmState | None:
        with self._lock:
            if self._t < self._stall_until:
                return None
            return self._sample(self._t, time.time(), self._q, self._dq, self._ddq, self._mode, self._exec is not None,
                                tuple(self._faults), tuple(self._warnings))

    def read_states_since(self, backend_time_s: float) -> list[ArmState]:
        with self._lock:
            if self._t < self._stall_until:
                return []
            # samples "taken" during a stall were never sent: the encoder link was down
            since = max(backend_time_s, self._stall_until - 1e-9)
            rows = [h for h in self._history if h[0] > since]
            if not rows and self._t > backend_time_s:  # not stepped yet (threaded=False): the present
                return [self.read_state()]
            return [self._sample(*h) for h in rows]

    def is_executing(self) -> bool:
        with self._lock:
            return self._exec is not None

    def true_state(self) -> tuple[float, NDArray[np.float64], NDArray[np.float64], int, NDArray[np.float64]]:
        """(sim time, true q, true dq, pb.ArmState, commanded q) — for the sensor simulators and tests."""
        with self._lock:
            return self._t, self._q.copy(), self._dq.copy(), _STATE_PB[self._mode], self._r.copy()

    # --- commands -----------------------------------------------------------------------------

    def _validate(self, tr: JointTrajectory) -> None:
        cfg = self.config
        if tr.dof != DOF:
            raise BackendRejected(pb.REASON_INVALID_TRAJECTORY, f"{tr.dof} joints in the trajectory, the arm has {DOF}")
        slack = 1.0 + cfg.limit_tolerance
        dt = np.diff(tr.t_s)[:, None]
        fd_v = np.diff(tr.q, axis=0) / dt
        fd_a = np.diff(tr.qd, axis=0) / dt
        for name, arr, lim, reason in (("velocity", np.vstack([tr.qd, fd_v]), self._lim_v, pb.REASON_INVALID_JOINT_SPEED),
                                       ("acceleration", np.vstack([tr.qdd, fd_a]), self._lim_a,
                                        pb.REASON_INVALID_JOINT_ACCELERATION)):
            peak = np.max(np.abs(arr), axis=0)
            bad = np.flatnonzero(peak > lim * slack)
            if bad.size:
                j = int(bad[0])
                raise BackendRejected(reason, f"J{j + 1} {name} {peak[j]:.3f} over its limit {lim[j]:.3f}")
        # Every sample must be inside the limits, except on a joint the arm holds beyond its limit (braked
        # there by a joint-limit fault, then ClearFaults): there a sample may be beyond the limit if it is
        # no further beyond than the sample before, the "sample before" the first being the pose the arm
        # holds (+ the supervision's trip margin: the planner started from a noisy reading of it). So a
        # move back inside is accepted; one going further out, or starting inside and leaving, is refused.
        excess = np.abs(tr.q) - self._lim_q  # > 0: beyond the limit
        held = np.abs(self._q) - self._lim_q  # where the arm is (not noise) decides whether it is held out
        before = np.vstack([np.where(held > 0, held + _LIMIT_TRIP_RAD, 0.0), excess[:-1]])
        over = np.flatnonzero(np.any((excess > 0) & (excess > before), axis=0))
        if over.size:
            j = int(over[0])
            where = (f" (held at {self._q[j] / DEG:.2f}°: only moves back inside are accepted)" if held[j] > 0
                     else "")
            raise BackendRejected(pb.REASON_JOINT_LIMIT,
                                  f"J{j + 1} reaches {np.max(np.abs(tr.q[:, j])) / DEG:.1f}°, limit "
                                  f"±{self._lim_q[j] / DEG:.1f}°{where}")
        if np.any(np.abs(tr.qd[0]) > cfg.start_speed_tolerance_rad_s):
            raise BackendRejected(pb.REASON_WRONG_STARTING_SPEED, "the first sample must be at rest")
        off = np.abs(tr.q[0] - self._measured_q())
        if np.any(off > cfg.start_tolerance_rad):
            j = int(np.argmax(off))
            raise BackendRejected(pb.REASON_CONTROL_WRONG_STARTING_POINT,
                                  f"J{j + 1} starts {off[j] / DEG:.2f}° from the measured pose "
                                  f"(tolerance {cfg.start_tolerance_rad / DEG:.2f}°)")

    def begin_trajectory(self, trajectory: JointTrajectory, listener: ExecListener) -> None:
        with self._lock:
            if self._mode == _ESTOP:
                raise BackendRejected(pb.REASON_EMERGENCY_STOP, "emergency stop is latched (ClearFaults)")
            if self._mode == _FAULT:
                raise BackendRejected(pb.REASON_ROBOT_IN_FAULT,
                                      "arm in fault: " + "; ".join(f.text for f in self._faults))
            if self._exec is not None or self._mode != _READY:
                raise BackendRejected(pb.REASON_BUSY, "a trajectory is already executing")
            self._validate(trajectory)
            self._exec = _Execution(trajectory, listener, accepted_t=self._t)
            self._mode = _PREPROCESS

    def stop(self, reason: int = pb.REASON_STOPPED, text: str = "stop requested") -> None:
        with self._lock:
            self._begin_stop(reason, text)
        self._flush()

    def _flush(self) -> None:
        """Deliver events outside the state lock (listeners may call back) but in order across threads."""
        with self._deliver_lock:
            with self._lock:
                pending, self._pending = self._pending, []
            for listener, ev in pending:
                try:
                    listener(ev)
                except Exception:  # a listener's failure must not stop the physics
                    pass

    def emergency_stop(self) -> None:
        with self._lock:
            if self._mode == _ESTOP or (self._mode == _BRAKING and self._after_brake == _ESTOP):
                return
            self._abort = (pb.REASON_EMERGENCY_STOP, "emergency stop") if self._exec is not None else None
            self._faults.append(fault(pb.REASON_EMERGENCY_STOP, -1, "emergency stop applied"))
            self._begin_brake(pb.REASON_EMERGENCY_STOP, "emergency stop", _ESTOP)
        if not self._threaded:
            self.advance(0.0)
        self._flush()

    def clear_faults(self) -> None:
        with self._lock:
            if self._mode in (_STOPPING, _BRAKING):
                raise BackendRejected(pb.REASON_BUSY, "the arm is still stopping")
            if self._mode in (_FAULT, _ESTOP):
                # A joint braked beyond its limit stays there: the arm reports READY with no fault (a
                # Gen3 a hair past a limit accepts a joint-angle command back "in bounds" but refuses a
                # trajectory that is out of bounds: Kinova on ros_kortex issue #134), and only moves
                # back inside are accepted (_validate) and tolerated by the supervision (_trip_q).
                # Re-raising the fault at once instead would leave the sim's arm no way back at all.
                self._faults.clear()
                self._blocked[:] = False
                self._r, self._rd = self._q.copy(), np.zeros(DOF)
                self._trip_q = np.maximum(self._lim_q, np.abs(self._q)) + _LIMIT_TRIP_RAD
                self._mode = _READY

    def camera_calibration(self) -> VisionCalibration:
        from woundscan.core.types import VISION_COLOR_1280x720, VISION_DEPTH_480x270, default_calibration

        return VisionCalibration(VISION_COLOR_1280x720, VISION_DEPTH_480x270, default_calibration().T_color_depth)

    def inject(self, fault: int, joint: int, duration_s: float) -> None:
        with self._lock:
            until = self._t + duration_s if duration_s > 0 else np.inf
            if fault == sim_pb.INJECTED_FAULT_NONE:
                self._blocked[:] = False
                self._stall_until = -1.0
            elif not (0 <= joint < DOF) and fault in (sim_pb.INJECTED_FAULT_BLOCK_JOINT, sim_pb.INJECTED_FAULT_ACTUATOR):
                raise BackendRejected(pb.REASON_INVALID_TRAJECTORY, f"joint index {joint} outside 0 … {DOF - 1}")
            elif fault == sim_pb.INJECTED_FAULT_BLOCK_JOINT:
                self._blocked[joint] = True
                self._blocked_until[joint] = until
            elif fault == sim_pb.INJECTED_FAULT_ACTUATOR:
                self._fault(pb.REASON_ACTUATOR_FAULT, joint, f"J{joint + 1} actuator fault (injected)")
            elif fault == sim_pb.INJECTED_FAULT_STALL_STATE:
                self._stall_until = until
        self._flush()

    def register_services(self, server, host) -> None:
        sim_pb_grpc.add_SimTruthServicer_to_server(_SimTruthServicer(self, host), server)


class _SimTruthServicer(sim_pb_grpc.SimTruthServicer):
    def __init__(self, sim: SimGen3Backend, host) -> None:
        self.sim = sim
        self.host = host

    async def GetTrueState(self, request, context):
        t, q, dq, state, r = self.sim.true_state()
        return sim_pb.TrueState(backend_time_s=t, positions_rad=q.tolist(), velocities_rad_s=dq.tolist(),
                            last_keepalive_backend_s=self.host.last_keepalive_backend_s(), arm_state=state,
                            commanded_positions_rad=r.tolist())

    async def InjectFault(self, request, context):
        try:
            self.sim.inject(request.fault, request.joint, request.duration_s)
        except BackendRejected as e:
            return pb.CommandReply(ok=False, reason=e.reason, text=e.text)
        return pb.CommandReply(ok=True)


def create_backend(section: dict[str, Any], source: str, time_scale: float, seed: int | None) -> SimGen3Backend:
    """Backend factory used by ``woundscan arm-server --backend sim``."""
    return SimGen3Backend(validate(ArmSimConfig, section, f"{source} [sim]"), time_scale=time_scale, seed=seed)
