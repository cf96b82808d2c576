"""Jerk-limited point-to-point joint motion (Ruckig) and the per-sample trajectory checks.

Ruckig community edition, offline: one ``calculate`` from the current state to a target state,
never intermediate waypoints (those make the community build call a remote service and fail
offline; DESIGN.md "Library facts"). Ruckig ignores ``min/max_position``, so joint limits are
checked here on the trajectory's exact position extrema, before anything is sampled.

The trajectory is sampled at the arm's command period with a duration that is a whole number of
periods (Ruckig's discrete duration), so the last sample is the target itself.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Literal

import numpy as np
import ruckig
from numpy.typing import ArrayLike, NDArray
from pydantic import Field, model_validator

from woundscan.core.config import StrictModel
from woundscan.core.errors import WoundscanError
from woundscan.drivers.kinova import gen3_urdf
from woundscan.drivers.kinova.collision import CollisionModel
from woundscan.drivers.kinova.kinematics import DOF, Gen3Kinematics, JointLimits
from woundscan.core.trajectory import JointTrajectory

# Gen3 user guide: joint acceleration limits 297.94 °/s² (large actuators J1–J4) and 572.95 °/s²
# (small actuators J5–J7). There is no published jerk limit; the defaults below are chosen for
# patient comfort, not the hardware.
HARDWARE_ACCELERATION_RAD_S2 = (5.2, 5.2, 5.2, 5.2, 10.0, 10.0, 10.0)
HARDWARE_VELOCITY_RAD_S = gen3_urdf.VELOCITY_LIMITS_RAD_S


class MotionError(WoundscanError):
    """A motion cannot be planned as asked."""


class JointLimitError(MotionError):
    """The motion would take a joint outside its position limits."""

    def __init__(self, joint: int, value_rad: float, limit_rad: float, t_s: float | None = None,
                 what: str = "trajectory") -> None:
        self.joint, self.value_rad, self.limit_rad, self.t_s = joint, value_rad, limit_rad, t_s
        when = f" at t={t_s:.3f} s" if t_s is not None else ""
        super().__init__(f"{what}: joint_{joint + 1} would reach {value_rad:.4f} rad ({math.degrees(value_rad):.2f} deg)"
                         f"{when}, beyond its limit {limit_rad:.4f} rad ({math.degrees(limit_rad):.2f} deg)")


def _check_seven(v: list[float], name: str, hw: tuple[float, ...] | None) -> None:
    if len(v) != DOF:
        raise ValueError(f"{name} needs {DOF} values (one per joint), got {len(v)}")
    for j, x in enumerate(v):
        if not (math.isfinite(x) and x > 0):
            raise ValueError(f"{name}[{j}] = {x}: must be positive")
        if hw is not None and x > hw[j] + 1e-9:
            raise ValueError(f"{name}[{j}] = {x}: above the Gen3 hardware limit {hw[j]}")


# The watchdog stop (issue 18): after the last keep-alive the arm server waits ``watchdog_timeout_s``,
# then ramps every joint's command to zero at the arm's deceleration; the servo lags the ramp and the
# server polls its watchdog every few ms. Measured on the simulated Gen3 (tests/test_arm_integration.py,
# SIGSTOP / SIGKILL of a cruising client): 0.26 s from 0.69 rad/s on J1 and 0.39 s from 1.39 rad/s,
# i.e. 0.1 s + v / 5.19 rad/s² + ~0.03 s. ``stop_latency_s`` covers the ~0.03 s plus a margin for a
# busy host, so the joint speed a plan may reach is a_stop × (bound − watchdog − latency).
STOP_BOUND_S = 0.300
WATCHDOG_TIMEOUT_S = 0.100
STOP_LATENCY_S = 0.060


def stop_speed_cap_rad_s(deceleration_rad_s2: ArrayLike = HARDWARE_ACCELERATION_RAD_S2,
                         stop_bound_s: float = STOP_BOUND_S, watchdog_timeout_s: float = WATCHDOG_TIMEOUT_S,
                         stop_latency_s: float = STOP_LATENCY_S) -> NDArray[np.float64]:
    """Per-joint speed from which the watchdog stop still ends within ``stop_bound_s`` after the last
    keep-alive (never above the hardware limit)."""
    room = stop_bound_s - watchdog_timeout_s - stop_latency_s
    if room <= 0:
        raise ValueError(f"stop bound {stop_bound_s:g} s leaves no time to decelerate after the "
                         f"{watchdog_timeout_s:g} s watchdog and {stop_latency_s:g} s latency")
    return np.minimum(np.asarray(deceleration_rad_s2, dtype=np.float64) * room, HARDWARE_VELOCITY_RAD_S)


def predicted_stop_s(speed_rad_s: ArrayLike, deceleration_rad_s2: ArrayLike = HARDWARE_ACCELERATION_RAD_S2,
                     watchdog_timeout_s: float = WATCHDOG_TIMEOUT_S, stop_latency_s: float = STOP_LATENCY_S
                     ) -> float:
    """Time from the last keep-alive to rest for joints moving at ``speed_rad_s`` (the model above)."""
    v = np.abs(np.asarray(speed_rad_s, dtype=np.float64))
    return float(watchdog_timeout_s + stop_latency_s + np.max(v / np.asarray(deceleration_rad_s2, dtype=np.float64)))


class MotionLimitsConfig(StrictModel):
    """Joint motion limits. ``speed_scale`` s stretches time: velocity × s, acceleration × s², jerk × s³
    (the same path, just slower); near the patient ``near_patient_scale`` multiplies it further.

    Near a patient the binding rule is Cartesian (250 mm/s TCP and scanner body, the gate's
    ``patient_speed``): the station plans each move at these joint limits and then slows it just
    enough for that rule (``acquisition/station/scan.py`` ``gated_trajectory``), so the blanket
    scales default to 1. What no move may exceed is the joint speed whose watchdog stop still ends
    within ``stop_bound_s``: ``velocity_rad_s × speed_scale`` is validated against it."""

    velocity_rad_s: list[float] = Field(
        default_factory=lambda: stop_speed_cap_rad_s().tolist(),
        description="Per-joint velocity limit (rad/s), at most the Gen3 hardware limit; the default is the "
                    "fastest the watchdog stop bound allows (0.728 rad/s on J1-J4, the hardware 1.2218 on J5-J7).")
    acceleration_rad_s2: list[float] = Field(
        default_factory=lambda: [1.5] * 4 + [2.5] * 3,
        description="Per-joint acceleration limit (rad/s²), at most the Gen3 hardware limit.")
    jerk_rad_s3: list[float] = Field(
        default_factory=lambda: [8.0] * 4 + [12.0] * 3, description="Per-joint jerk limit (rad/s³).")
    speed_scale: float = Field(1.0, gt=0.0, le=1.0, description="Global time scaling of all motions.")
    near_patient_scale: float = Field(
        1.0, gt=0.0, le=1.0, description="Extra scaling for motions close to the patient (the Cartesian "
                                         "retiming already keeps them within the patient speed).")
    patient_speed_margin: float = Field(
        0.1, ge=0.0, lt=0.5, description="A move is slowed until its patient-zone speed is at most "
                                         "(1 - margin) × the gate's limit.")
    stop_bound_s: float = Field(STOP_BOUND_S, gt=0.0, le=1.0,
                                description="The arm must be at rest this long after the last keep-alive.")
    watchdog_timeout_s: float = Field(WATCHDOG_TIMEOUT_S, gt=0.0, le=1.0,
                                      description="The arm server's watchdog ([server] watchdog_timeout_s).")
    stop_latency_s: float = Field(STOP_LATENCY_S, ge=0.0, le=1.0,
                                  description="Watchdog poll, servo lag behind the stop ramp, and margin.")
    stop_deceleration_rad_s2: list[float] = Field(
        default_factory=lambda: list(HARDWARE_ACCELERATION_RAD_S2),
        description="Deceleration of the arm's controlled stop per joint (rad/s²).")

    @model_validator(mode="after")
    def _per_joint(self) -> "MotionLimitsConfig":
        _check_seven(self.velocity_rad_s, "velocity_rad_s", HARDWARE_VELOCITY_RAD_S)
        _check_seven(self.acceleration_rad_s2, "acceleration_rad_s2", HARDWARE_ACCELERATION_RAD_S2)
        _check_seven(self.jerk_rad_s3, "jerk_rad_s3", None)
        _check_seven(self.stop_deceleration_rad_s2, "stop_deceleration_rad_s2", None)
        v = np.asarray(self.velocity_rad_s) * self.speed_scale
        stop = predicted_stop_s(v, self.stop_deceleration_rad_s2, self.watchdog_timeout_s, self.stop_latency_s)
        if stop > self.stop_bound_s + 1e-9:
            cap = stop_speed_cap_rad_s(self.stop_deceleration_rad_s2, self.stop_bound_s, self.watchdog_timeout_s,
                                       self.stop_latency_s)
            j = int(np.argmax(v / np.asarray(self.stop_deceleration_rad_s2)))
            best = float(np.min(cap / np.asarray(self.velocity_rad_s)))
            raise ValueError(
                f"speed_scale {self.speed_scale:g} x velocity_rad_s[{j}] {self.velocity_rad_s[j]:g} = {v[j]:.3f} "
                f"rad/s: a watchdog stop from that speed ends {stop:.3f} s after the last keep-alive, beyond the "
                f"{self.stop_bound_s:g} s stop bound (watchdog {self.watchdog_timeout_s:g} s + latency "
                f"{self.stop_latency_s:g} s + v / {self.stop_deceleration_rad_s2[j]:g} rad/s²); at most "
                f"{cap[j]:.3f} rad/s on joint_{j + 1}, i.e. speed_scale <= {min(best, 1.0):.3f} with these velocities")
        return self

    def profile(self, near_patient: bool = False) -> "MotionProfile":
        s = self.speed_scale * (self.near_patient_scale if near_patient else 1.0)
        return MotionProfile(np.asarray(self.velocity_rad_s) * s, np.asarray(self.acceleration_rad_s2) * s * s,
                             np.asarray(self.jerk_rad_s3) * s ** 3)


@dataclass(frozen=True)
class MotionProfile:
    """Resolved per-joint kinematic limits used for one plan."""

    velocity_rad_s: NDArray[np.float64]
    acceleration_rad_s2: NDArray[np.float64]
    jerk_rad_s3: NDArray[np.float64]

    def __post_init__(self) -> None:
        for name in ("velocity_rad_s", "acceleration_rad_s2", "jerk_rad_s3"):
            a = np.array(getattr(self, name), dtype=np.float64)
            if a.shape != (DOF,) or not np.all(np.isfinite(a)) or np.any(a <= 0):
                raise ValueError(f"MotionProfile.{name}: need {DOF} positive values, got {a.tolist()}")
            a.setflags(write=False)
            object.__setattr__(self, name, a)

    def capped(self, velocity_rad_s: ArrayLike) -> "MotionProfile":
        return MotionProfile(np.minimum(self.velocity_rad_s, velocity_rad_s), self.acceleration_rad_s2,
                             self.jerk_rad_s3)


def _vec(x: ArrayLike | None, name: str) -> NDArray[np.float64]:
    a = np.zeros(DOF) if x is None else np.asarray(x, dtype=np.float64).reshape(-1)
    if a.shape != (DOF,) or not np.all(np.isfinite(a)):
        raise ValueError(f"plan_ptp: {name} must be {DOF} finite values, got {np.asarray(x).tolist()}")
    return a


def plan_ptp(q0: ArrayLike, q1: ArrayLike, limits: MotionLimitsConfig | MotionProfile, dt: float = 0.001,
             qd0: ArrayLike | None = None, qdd0: ArrayLike | None = None, *, near_patient: bool = False,
             joint_limits: JointLimits | None = None, min_duration_s: float | None = None) -> JointTrajectory:
    """Time-optimal jerk-limited move from (q0, qd0, qdd0) to rest at q1, sampled every ``dt`` s.

    Velocities are capped by ``joint_limits`` too (the tighter wins). Raises ``JointLimitError``
    naming the joint if the start, the target or any point of the motion (Ruckig's exact position
    extrema, which catch overshoot from a moving start) leaves ``joint_limits``.
    """
    if not (1e-4 <= dt <= 0.1):
        raise ValueError(f"plan_ptp: dt must be within [1e-4, 0.1] s, got {dt}")
    q0v, q1v = _vec(q0, "q0"), _vec(q1, "q1")
    qd0v, qdd0v = _vec(qd0, "qd0"), _vec(qdd0, "qdd0")
    jl = joint_limits or JointLimits.gen3()
    prof = limits.profile(near_patient) if isinstance(limits, MotionLimitsConfig) else limits
    prof = prof.capped(jl.velocity_rad_s)
    for what, q in (("start", q0v), ("target", q1v)):
        bad = jl.violations(q, tol_rad=1e-9)
        if bad:
            j, v = bad[0]
            lim = jl.upper_rad[j] if v > jl.upper_rad[j] else jl.lower_rad[j]
            raise JointLimitError(j, v, float(lim), None, what)

    otg = ruckig.Ruckig(DOF, dt)
    inp = ruckig.InputParameter(DOF)
    inp.current_position = q0v.tolist()
    inp.current_velocity = qd0v.tolist()
    inp.current_acceleration = qdd0v.tolist()
    inp.target_position = q1v.tolist()
    inp.target_velocity = [0.0] * DOF
    inp.target_acceleration = [0.0] * DOF
    inp.max_velocity = prof.velocity_rad_s.tolist()
    inp.max_acceleration = prof.acceleration_rad_s2.tolist()
    inp.max_jerk = prof.jerk_rad_s3.tolist()
    # a whole number of command periods: the final sample is exactly the target state
    inp.duration_discretization = ruckig.DurationDiscretization.Discrete
    # every joint on one scaled profile: a move from rest follows the straight joint-space segment the
    # planner checked (time synchronisation strays up to 0.04 rad from it), at the same duration
    inp.synchronization = ruckig.Synchronization.Phase
    if min_duration_s is not None:
        if not (min_duration_s >= 0 and math.isfinite(min_duration_s)):
            raise ValueError(f"plan_ptp: min_duration_s must be a finite non-negative number, got {min_duration_s}")
        inp.minimum_duration = float(min_duration_s)
    traj = ruckig.Trajectory(DOF)
    try:
        result = otg.calculate(inp, traj)
    except RuntimeError as e:  # ruckig raises RuckigError (a RuntimeError) on invalid input
        raise MotionError(f"plan_ptp: Ruckig rejected the input: {e}") from e
    if result not in (ruckig.Result.Working, ruckig.Result.Finished):
        raise MotionError(f"plan_ptp: Ruckig could not compute the trajectory ({result})")

    for j, ext in enumerate(traj.position_extrema):
        if ext.max > jl.upper_rad[j] + 1e-9:
            raise JointLimitError(j, float(ext.max), float(jl.upper_rad[j]), float(ext.t_max))
        if ext.min < jl.lower_rad[j] - 1e-9:
            raise JointLimitError(j, float(ext.min), float(jl.lower_rad[j]), float(ext.t_min))
    return _sample(traj, dt)


def _sample(traj: "ruckig.Trajectory", dt: float) -> JointTrajectory:
    duration = float(traj.duration)
    n = int(round(duration / dt))
    if n < 1:  # already at the target, at rest: a two-sample hold
        p, v, a = traj.at_time(0.0)
        q = np.array([p, p], dtype=np.float64)
        return JointTrajectory(np.array([0.0, dt]), q, np.zeros_like(q), np.zeros_like(q))
    t = np.arange(n + 1, dtype=np.float64) * dt
    t[-1] = duration if abs(duration - n * dt) < 1e-9 else n * dt
    q = np.empty((n + 1, DOF))
    qd = np.empty((n + 1, DOF))
    qdd = np.empty((n + 1, DOF))
    at = traj.at_time
    for i, ti in enumerate(t.tolist()):
        p, v, a = at(ti)
        q[i], qd[i], qdd[i] = p, v, a
    return JointTrajectory(t, q, qd, qdd)


def scale_to(trajectory: JointTrajectory, duration_s: float, limits: MotionLimitsConfig | MotionProfile,
             dt: float | None = None, *, near_patient: bool = False,
             joint_limits: JointLimits | None = None) -> JointTrajectory:
    """The same move (start state → target at rest) replanned to take at least ``duration_s``."""
    if dt is None:
        dt = float(trajectory.t_s[1] - trajectory.t_s[0])
    return plan_ptp(trajectory.q[0], trajectory.q[-1], limits, dt, trajectory.qd[0], trajectory.qdd[0],
                    near_patient=near_patient, joint_limits=joint_limits, min_duration_s=duration_s)


@dataclass(frozen=True)
class Retimed:
    """A move planned at the joint limits and slowed just enough for a speed rule (``plan_within``)."""

    trajectory: JointTrajectory
    ratio_at_limits: float  # the rule's speed / limit of the move at the joint limits
    ratio: float  # ... of the returned move
    velocity_scale: float  # joint velocity limits × this (1: at the limits)
    time_scale: float  # then the whole profile's time stretched by 1 / this (1: not needed)
    plans: int  # Ruckig plans made

    def summary(self) -> dict[str, float]:
        return {"duration_s": float(self.trajectory.duration_s), "ratio_at_limits": self.ratio_at_limits,
                "patient_speed_ratio": self.ratio, "velocity_scale": self.velocity_scale,
                "time_scale": self.time_scale, "plans": self.plans,
                "joint_travel_rad": float(np.abs(self.trajectory.q[-1] - self.trajectory.q[0]).sum()),
                "peak_joint_speed_rad_s": float(np.abs(self.trajectory.qd).max())}


def plan_within(q0: ArrayLike, q1: ArrayLike, limits: MotionLimitsConfig | MotionProfile,
                speed_ratio: Callable[[JointTrajectory], float], *, dt: float = 0.01, near_patient: bool = True,
                margin: float | None = None, joint_limits: JointLimits | None = None,
                max_plans: int = 8) -> Retimed:
    """The fastest rest-to-rest move whose ``speed_ratio`` (e.g. the gate's patient-zone speed over its
    limit) is at most 1 − ``margin``: Ruckig at the joint limits first; if that is too fast, the joint
    velocity limits are lowered by the ratio (accelerations kept: the ramps cost little time) and the
    move re-planned; if that does not converge, the whole profile is time-scaled (v·s, a·s², j·s³), which
    for a rest-to-rest move is the same path exactly 1/s slower, so its Cartesian speeds scale by s.
    Raises ``MotionError`` when no scaling gets under the target (the caller's gate would refuse it)."""
    if margin is None:
        margin = limits.patient_speed_margin if isinstance(limits, MotionLimitsConfig) else 0.1
    target = 1.0 - float(margin)
    prof = limits.profile(near_patient) if isinstance(limits, MotionLimitsConfig) else limits
    prof = prof.capped((joint_limits or JointLimits.gen3()).velocity_rad_s)
    traj = plan_ptp(q0, q1, prof, dt, joint_limits=joint_limits)
    r0 = r = float(speed_ratio(traj))
    plans, vs, ts = 1, 1.0, 1.0
    while r > target and plans < max_plans // 2:
        vs *= target / r * 0.98
        traj = plan_ptp(q0, q1, MotionProfile(prof.velocity_rad_s * vs, prof.acceleration_rad_s2, prof.jerk_rad_s3),
                        dt, joint_limits=joint_limits)
        r = float(speed_ratio(traj))
        plans += 1
    while r > target and plans < max_plans:
        ts *= target / r * 0.98
        traj = plan_ptp(q0, q1, MotionProfile(prof.velocity_rad_s * vs * ts, prof.acceleration_rad_s2 * ts * ts,
                                              prof.jerk_rad_s3 * ts ** 3), dt, joint_limits=joint_limits)
        r = float(speed_ratio(traj))
        plans += 1
    if r > target:
        raise MotionError(f"plan_within: the move is still at {r:.2f} of the speed limit after {plans} plans "
                          f"(target {target:.2f})")
    return Retimed(traj, r0, r, vs, ts, plans)


# ---------------------------------------------------------------------- per-sample checks
ViolationKind = Literal["position", "velocity", "acceleration", "jerk", "collision", "tcp_speed", "standoff"]


@dataclass
class SampleViolation:
    index: int
    t_s: float
    kind: ViolationKind
    value: float
    limit: float
    joint: int | None = None  # 0-based; None for non-joint checks
    detail: str = ""

    def __str__(self) -> str:
        who = f"joint_{self.joint + 1} " if self.joint is not None else ""
        extra = f" ({self.detail})" if self.detail else ""
        return f"t={self.t_s:.3f} s: {who}{self.kind} {self.value:.4g} exceeds {self.limit:.4g}{extra}"


def _first_joint_violation(kind: ViolationKind, values: NDArray[np.float64], limit: NDArray[np.float64],
                           t: NDArray[np.float64], tol: float, offset: int = 0) -> SampleViolation | None:
    over = np.abs(values) > limit * (1.0 + tol) + 1e-12
    if not over.any():
        return None
    i, j = np.argwhere(over)[0]
    return SampleViolation(int(i) + offset, float(t[i]), kind, float(values[i, j]), float(limit[j]), int(j))


def check_trajectory(trajectory: JointTrajectory, *, joint_limits: JointLimits | None = None,
                     profile: MotionProfile | None = None, collision: CollisionModel | None = None,
                     kinematics: Gen3Kinematics | None = None, max_tcp_speed_m_s: float | None = None,
                     tcp_frame: str = "scanner", min_standoff_m: float | None = None, collision_stride: int = 1,
                     tcp_stride: int = 1, tol: float = 1e-6, first_only: bool = True) -> list[SampleViolation]:
    """Check the samples: position/velocity (``joint_limits``) and acceleration/jerk (``profile``; jerk by
    finite differences) at every sample; collisions and the scanner-to-skin standoff (``collision``)
    every ``collision_stride``-th sample and the last; the linear speed of ``tcp_frame`` every
    ``tcp_stride``-th sample. Returns the violations found, each with its sample, time and what was
    exceeded (only the first of each kind when ``first_only``)."""
    t = trajectory.t_s
    out: list[SampleViolation] = []

    def add(v: SampleViolation | None) -> None:
        if v is not None:
            out.append(v)

    if joint_limits is not None:
        q = trajectory.q
        hi_bad = q > joint_limits.upper_rad + 1e-9
        lo_bad = q < joint_limits.lower_rad - 1e-9
        if hi_bad.any() or lo_bad.any():
            bad = hi_bad | lo_bad
            i, j = np.argwhere(bad)[0]
            lim = joint_limits.upper_rad[j] if hi_bad[i, j] else joint_limits.lower_rad[j]
            add(SampleViolation(int(i), float(t[i]), "position", float(q[i, j]), float(lim), int(j)))
        add(_first_joint_violation("velocity", trajectory.qd, joint_limits.velocity_rad_s, t, tol))
    if profile is not None:
        add(_first_joint_violation("velocity", trajectory.qd, profile.velocity_rad_s, t, tol))
        add(_first_joint_violation("acceleration", trajectory.qdd, profile.acceleration_rad_s2, t, tol))
        if len(t) > 2:
            jerk = np.diff(trajectory.qdd, axis=0) / np.diff(t)[:, None]
            add(_first_joint_violation("jerk", jerk, profile.jerk_rad_s3, t[1:], 1e-3, offset=1))

    stride = max(1, int(collision_stride))
    idx = list(range(0, len(t), stride))
    if idx[-1] != len(t) - 1:
        idx.append(len(t) - 1)
    if collision is not None:
        for i in idx:
            if collision.in_collision(trajectory.q[i]):
                rep = collision.check(trajectory.q[i])
                detail = ", ".join(f"{a}–{b}" for a, b in rep.pairs)
                add(SampleViolation(i, float(t[i]), "collision", 1.0, 0.0, None, detail))
                if first_only:
                    break
        if min_standoff_m is not None:
            for i in idx:
                sd = collision.scanner_standoff_m(trajectory.q[i], limit_m=min_standoff_m)
                if sd < min_standoff_m:
                    add(SampleViolation(i, float(t[i]), "standoff", sd, min_standoff_m, None,
                                        "scanner closer to skin than allowed (value is the distance)"))
                    if first_only:
                        break
    if max_tcp_speed_m_s is not None:
        kin = kinematics if kinematics is not None else (collision.kin if collision is not None else None)
        if kin is None:
            raise ValueError("check_trajectory: max_tcp_speed_m_s needs kinematics (or a collision model)")
        for i in range(0, len(t), max(1, int(tcp_stride))):
            if not trajectory.qd[i].any():
                continue
            v = kin.frame_velocity(trajectory.q[i], trajectory.qd[i], tcp_frame)[:3]
            speed = float(np.linalg.norm(v))
            if speed > max_tcp_speed_m_s * (1.0 + tol):
                add(SampleViolation(i, float(t[i]), "tcp_speed", speed, max_tcp_speed_m_s, None, tcp_frame))
                if first_only:
                    break
    if not first_only:
        return out
    # one per kind, in trajectory order
    seen: set[str] = set()
    uniq = []
    for v in sorted(out, key=lambda v: v.index):
        if v.kind not in seen:
            seen.add(v.kind)
            uniq.append(v)
    return uniq


def max_tcp_speed(trajectory: JointTrajectory, kinematics: Gen3Kinematics, frame: str = "scanner") -> float:
    """Largest linear speed (m/s) of ``frame``'s origin over the samples."""
    best = 0.0
    for q, qd in zip(trajectory.q, trajectory.qd):
        if qd.any():
            best = max(best, float(np.linalg.norm(kinematics.frame_velocity(q, qd, frame)[:3])))
    return best
