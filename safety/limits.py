"""Safety limits: joint position margins, velocity / acceleration / jerk limits, the reduced-speed
profile near the patient, the gate's tolerances — and ``SafetyConfig``, the section that configures
the trajectory gate (limits + zones).

Defaults: positions and velocities are the Gen3 user-guide values (DESIGN.md "Hardware facts");
acceleration and jerk limits are our own, chosen for a scanner moving next to a patient (Kortex
publishes no hard values for them); they are ceilings for the planner, which should plan with
``JointLimitsConfig.planning_limits()`` (a fraction of them) so a plan never lands on the edge of
what the gate accepts.

The gate applies the tighter of these limits and the arm's own (read at connect time), see
``JointLimitsConfig.tightened``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import Field, model_validator

from woundscan.core.config import StrictModel
from woundscan.core.errors import WoundscanError
from woundscan.safety.zones import ZonesConfig

DOF = 7
_TWO_PI = 2.0 * math.pi
GEN3_LOWER_RAD = (-_TWO_PI, -math.radians(128.9), -_TWO_PI, -math.radians(147.8), -_TWO_PI,
                  -math.radians(120.3), -_TWO_PI)
GEN3_UPPER_RAD = tuple(-v for v in GEN3_LOWER_RAD)
GEN3_VELOCITY_RAD_S = (1.3963, 1.3963, 1.3963, 1.3963, 1.2218, 1.2218, 1.2218)


class SafetyError(WoundscanError):
    """Base of the errors the safety layer raises on purpose (refusals, bypass attempts, stops)."""


@dataclass(frozen=True)
class LimitArrays:
    """Per-joint limits as arrays (what the checks use). Position limits already include the margin."""

    lower_rad: NDArray[np.float64]
    upper_rad: NDArray[np.float64]
    velocity_rad_s: NDArray[np.float64]
    acceleration_rad_s2: NDArray[np.float64]
    jerk_rad_s3: NDArray[np.float64]


def _per_joint(name: str, v: list[float], positive: bool = True) -> None:
    if len(v) != DOF:
        raise ValueError(f"{name}: needs {DOF} values (one per joint), got {len(v)}")
    if not all(math.isfinite(x) for x in v):
        raise ValueError(f"{name}: values must be finite")
    if positive and any(x <= 0 for x in v):
        raise ValueError(f"{name}: values must be > 0")


class JointLimitsConfig(StrictModel):
    """Joint-space limits the gate enforces on every trajectory sample."""

    lower_rad: list[float] = Field(list(GEN3_LOWER_RAD), description="Lower position limit per joint (rad).")
    upper_rad: list[float] = Field(list(GEN3_UPPER_RAD), description="Upper position limit per joint (rad).")
    position_margin_rad: float = Field(
        math.radians(1.0), ge=0.0, le=math.radians(20.0),
        description="Samples must stay this far inside the position limits (hard stops, overshoot). Keep "
                    "the IK's own margin (KinematicsConfig.limit_margin_rad, 0.02 rad) at least this large, or "
                    "the gate refuses IK solutions that hug a limit.")
    velocity_rad_s: list[float] = Field(list(GEN3_VELOCITY_RAD_S), description="Max |joint velocity| (rad/s).")
    acceleration_rad_s2: list[float] = Field(
        [3.0] * 4 + [5.0] * 3,
        description="Max |joint acceleration| (rad/s²): our ceiling near a patient (the Gen3 allows 5.2 / 10).")
    jerk_rad_s3: list[float] = Field([20.0] * 4 + [30.0] * 3,
                                     description="Max |joint jerk| (rad/s³), finite differences.")
    planning_fraction: float = Field(
        0.9, gt=0.0, le=1.0,
        description="Planners use this fraction of velocity/acceleration/jerk (headroom to the gate).")

    @model_validator(mode="after")
    def _check(self) -> "JointLimitsConfig":
        _per_joint("lower_rad", self.lower_rad, positive=False)
        _per_joint("upper_rad", self.upper_rad, positive=False)
        for name in ("velocity_rad_s", "acceleration_rad_s2", "jerk_rad_s3"):
            _per_joint(name, getattr(self, name))
        for j in range(DOF):
            if self.lower_rad[j] + self.position_margin_rad >= self.upper_rad[j] - self.position_margin_rad:
                raise ValueError(f"joint_{j + 1}: lower {self.lower_rad[j]:.4f} + margin >= upper "
                                 f"{self.upper_rad[j]:.4f} - margin rad")
            if self.lower_rad[j] < GEN3_LOWER_RAD[j] - 1e-9 or self.upper_rad[j] > GEN3_UPPER_RAD[j] + 1e-9:
                raise ValueError(f"joint_{j + 1}: limits [{self.lower_rad[j]:.4f}, {self.upper_rad[j]:.4f}] rad "
                                 f"exceed the Gen3 hard limits [{GEN3_LOWER_RAD[j]:.4f}, {GEN3_UPPER_RAD[j]:.4f}]")
            if self.velocity_rad_s[j] > GEN3_VELOCITY_RAD_S[j] + 1e-9:
                raise ValueError(f"joint_{j + 1}: velocity {self.velocity_rad_s[j]} rad/s exceeds the Gen3 "
                                 f"limit {GEN3_VELOCITY_RAD_S[j]} rad/s")
        return self

    def arrays(self) -> LimitArrays:
        m = self.position_margin_rad
        return LimitArrays(np.asarray(self.lower_rad) + m, np.asarray(self.upper_rad) - m,
                           np.asarray(self.velocity_rad_s, float), np.asarray(self.acceleration_rad_s2, float),
                           np.asarray(self.jerk_rad_s3, float))

    def planning_limits(self) -> LimitArrays:
        """What a planner should use: position limits with margin, dynamics scaled by ``planning_fraction``."""
        a, f = self.arrays(), self.planning_fraction
        return LimitArrays(a.lower_rad, a.upper_rad, a.velocity_rad_s * f, a.acceleration_rad_s2 * f,
                           a.jerk_rad_s3 * f)

    def tightened(self, lower_rad: ArrayLike | None = None, upper_rad: ArrayLike | None = None,
                  velocity_rad_s: ArrayLike | None = None, acceleration_rad_s2: ArrayLike | None = None
                  ) -> "JointLimitsConfig":
        """The tighter of these limits and the arm's reported ones, joint by joint (None = keep)."""
        def tight(cur: list[float], other, fn) -> list[float]:
            if other is None:
                return list(cur)
            o = np.asarray(other, dtype=np.float64).reshape(-1)
            if o.shape != (DOF,) or not np.all(np.isfinite(o)):
                raise ValueError(f"tightened: expected {DOF} finite values, got {o.tolist()}")
            return [float(x) for x in fn(np.asarray(cur), o)]

        return self.model_copy(update={
            "lower_rad": tight(self.lower_rad, lower_rad, np.maximum),
            "upper_rad": tight(self.upper_rad, upper_rad, np.minimum),
            "velocity_rad_s": tight(self.velocity_rad_s, velocity_rad_s, np.minimum),
            "acceleration_rad_s2": tight(self.acceleration_rad_s2, acceleration_rad_s2, np.minimum),
        })


class PatientSpeedConfig(StrictModel):
    """Reduced speed near the patient (collaborative-robot practice, ISO/TS 15066 speed monitoring)."""

    max_tcp_speed_m_s: float = Field(0.250, gt=0.0, le=0.5,
                                     description="Max TCP (flange) speed while anything is in the patient zone.")
    max_body_speed_m_s: float = Field(0.250, gt=0.0, le=0.5,
                                      description="Max speed of any scanner-body point in the patient zone.")


class GateConfig(StrictModel):
    """Tolerances and check spacing of the trajectory gate."""

    start_tolerance_rad: float = Field(
        math.radians(0.5), gt=0.0, le=math.radians(5.0),
        description="A trajectory must start within this of the *measured* joint positions (every joint).")
    rest_velocity_rad_s: float = Field(
        0.01, gt=0.0, le=0.2, description="|qd| at or below this counts as at rest (start and end of a move).")
    rest_acceleration_rad_s2: float = Field(
        0.05, gt=0.0, le=1.0, description="|qdd| at or below this counts as at rest at the end of a move.")
    max_sample_period_s: float = Field(
        0.025, gt=0.0, le=0.1,
        description="Samples further apart than this are refused: what happens between samples is unchecked.")
    max_duration_s: float = Field(120.0, gt=0.0, le=3600.0, description="Longest trajectory the gate accepts.")
    collision_margin_m: float = Field(
        0.020, ge=0.002, le=0.2,
        description="Collision checks use geometry inflated by this margin and are spaced so no point of "
                    "the arm or scanner moves more than the margin between two checks.")
    cloud_resolution_m: float = Field(0.01, ge=0.002, le=0.1, description="Octree leaf size of the scanned cloud.")
    skin_voxel_m: float = Field(
        0.005, ge=0.0, le=0.05,
        description="Skin points are thinned to one per voxel of this size for the distance rules; distances "
                    "are reduced by the voxel diagonal so the thinning never makes the scanner look farther.")
    issue_ttl_s: float = Field(
        30.0, gt=0.0, le=600.0, description="An issued trajectory must be executed within this time or re-checked.")
    recovery_speed_rad_s: float = Field(
        0.1, gt=0.0, le=0.5, description="Joint speed limit of a recovery move (check_recovery: bringing a joint "
                                         "beyond the position margin back inside).")


class SafetyConfig(StrictModel):
    """Configuration of the trajectory gate: limits, patient-zone speeds, keep-out zones, tolerances."""

    joints: JointLimitsConfig = JointLimitsConfig()
    patient_speed: PatientSpeedConfig = PatientSpeedConfig()
    zones: ZonesConfig = ZonesConfig()
    gate: GateConfig = GateConfig()

    def tightened(self, zones_m: float, collision_m: float) -> "SafetyConfig":
        """The gate's geometry with ``zones_m`` more clearance from every zone and the skin and
        ``collision_m`` more collision margin: what a planner checks its sampled paths against, so that a
        path it finds clear is clear at every point, whichever samples the gate takes."""
        g = self.gate.model_copy(update={"collision_margin_m": self.gate.collision_margin_m + collision_m})
        return self.model_copy(update={"zones": self.zones.tightened(zones_m), "gate": g})
