"""Kinova Gen3 7-DoF kinematic model (Pinocchio) and the scanner view IK.

The arm comes from ``gen3.urdf`` (generated from the published parameters, see ``gen3_urdf.py``);
the tool frames ``scanner`` (PhoXi camera optical frame), ``color`` and ``depth`` (vision module)
are added at load time from the station's ``Calibration``, because hand-eye calibration changes
them without the arm changing.

View IK (seed 001: a view is a scanner position plus an optical axis; the roll about the axis does
not change what is seen) is damped least squares on Pinocchio frame Jacobians over the 5 constrained
directions, with the redundancy (7 joints − 5) pulled toward the seed so solutions stay close to the
current pose. DLS converges from nearby seeds but not reliably from cold starts (DESIGN.md "Library
facts"), so it runs from several seeds: the caller's seed, recent solutions, seeded random restarts.

Pinocchio ``Data`` is scratch memory: each thread gets its own so the arm server, the gate and the
planner can share one ``Gen3Kinematics``.
"""

from __future__ import annotations

import math
import threading
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray
from pydantic import Field, model_validator
from scipy.linalg.lapack import dposv as _dposv

from woundscan.core.config import StrictModel
from woundscan.core.errors import ConfigError
from woundscan.drivers.kinova import gen3_urdf
from woundscan.core.transforms import check_T
from woundscan.core.types import Calibration, default_calibration

DOF = 7
URDF_PATH = gen3_urdf.URDF_PATH
JOINT_NAMES = tuple(f"joint_{i + 1}" for i in range(DOF))
LINK_NAMES = gen3_urdf.LINKS + (gen3_urdf.FLANGE_LINK,)
TOOL_FRAMES = ("scanner", "color", "depth")
# Joints without a mechanical stop (only the cable limits them to ±2π).
CONTINUOUS_JOINTS = (0, 2, 4, 6)

_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
# J2's axis crosses the J1 axis here (up to the shoulder's 5.4 mm lateral offset, added to the reach)
_SHOULDER_PIVOT = np.array([0.0, 0.0, gen3_urdf.JOINT_ORIGINS[0][0][2] - gen3_urdf.JOINT_ORIGINS[1][0][2]])
_REACH_FROM_SHOULDER_M = float(sum(np.linalg.norm(xyz) for xyz, _ in gen3_urdf.JOINT_ORIGINS[2:])
                               + np.linalg.norm(gen3_urdf.FLANGE_ORIGIN[0])
                               + abs(gen3_urdf.JOINT_ORIGINS[1][0][1]))


@dataclass(frozen=True)
class JointLimits:
    """Position (rad) and velocity (rad/s) limits per joint."""

    lower_rad: NDArray[np.float64]
    upper_rad: NDArray[np.float64]
    velocity_rad_s: NDArray[np.float64]

    def __post_init__(self) -> None:
        for name in ("lower_rad", "upper_rad", "velocity_rad_s"):
            a = np.array(getattr(self, name), dtype=np.float64)
            if a.shape != (DOF,) or not np.all(np.isfinite(a)):
                raise ValueError(f"JointLimits.{name}: expected {DOF} finite values, got {a.tolist()}")
            a.setflags(write=False)
            object.__setattr__(self, name, a)
        if np.any(self.lower_rad >= self.upper_rad):
            j = int(np.argmax(self.lower_rad >= self.upper_rad))
            raise ValueError(f"JointLimits: joint_{j + 1} lower {self.lower_rad[j]:.4f} >= upper "
                             f"{self.upper_rad[j]:.4f} rad")
        if np.any(self.velocity_rad_s <= 0):
            raise ValueError("JointLimits.velocity_rad_s: must be positive")

    @classmethod
    def gen3(cls) -> "JointLimits":
        """The user guide's hard limits (continuous joints as ±2π)."""
        lim = np.array(gen3_urdf.POSITION_LIMITS_RAD)
        return cls(lim[:, 0], lim[:, 1], np.array(gen3_urdf.VELOCITY_LIMITS_RAD_S))

    def tightened(self, lower_rad: ArrayLike | None = None, upper_rad: ArrayLike | None = None,
                  velocity_rad_s: ArrayLike | None = None) -> "JointLimits":
        """The tighter of these limits and the given ones, joint by joint (None = keep)."""
        lo = self.lower_rad if lower_rad is None else np.maximum(self.lower_rad, np.asarray(lower_rad, float))
        hi = self.upper_rad if upper_rad is None else np.minimum(self.upper_rad, np.asarray(upper_rad, float))
        v = (self.velocity_rad_s if velocity_rad_s is None
             else np.minimum(self.velocity_rad_s, np.asarray(velocity_rad_s, float)))
        return JointLimits(lo, hi, v)

    def shrunk(self, margin_rad: float) -> "JointLimits":
        """Position limits pulled in by ``margin_rad`` on both sides."""
        return JointLimits(self.lower_rad + margin_rad, self.upper_rad - margin_rad, self.velocity_rad_s)

    def violations(self, q: ArrayLike, tol_rad: float = 0.0) -> list[tuple[int, float]]:
        """(joint index, value) of every joint outside [lower − tol, upper + tol]."""
        q = np.asarray(q, dtype=np.float64)
        bad = (q < self.lower_rad - tol_rad) | (q > self.upper_rad + tol_rad)
        return [(int(j), float(q[j])) for j in np.flatnonzero(bad)]

    def contains(self, q: ArrayLike, tol_rad: float = 0.0) -> bool:
        q = np.asarray(q, dtype=np.float64)
        return bool(np.all(q >= self.lower_rad - tol_rad) and np.all(q <= self.upper_rad + tol_rad))


def _seven(v: list[float] | None, name: str) -> None:
    if v is not None and len(v) != DOF:
        raise ValueError(f"{name} needs {DOF} values (one per joint), got {len(v)}")


class KinematicsConfig(StrictModel):
    """Arm model settings. Limits here can only tighten the published ones (the tighter wins)."""

    lower_limits_rad: list[float] | None = Field(
        None, description="Per-joint lower position limits (rad); tighter than the Gen3 hard limits to apply.")
    upper_limits_rad: list[float] | None = Field(
        None, description="Per-joint upper position limits (rad).")
    velocity_limits_rad_s: list[float] | None = Field(
        None, description="Per-joint velocity limits (rad/s).")
    limit_margin_rad: float = Field(
        0.02, ge=0.0, le=0.3,
        description="IK keeps this far inside the position limits so a solution never sits on a hard stop.")
    ik_random_restarts: int = Field(8, ge=0, le=200, description="Random seeds tried after the given/cached ones.")
    ik_max_iterations: int = Field(50, ge=5, le=1000, description="DLS iterations per seed.")
    ik_cache_size: int = Field(32, ge=0, le=1000, description="Recent IK solutions kept as seeds.")
    ik_cache_seeds: int = Field(
        3, ge=0, le=100, description="How many cached solutions (nearest to the seed / target) a query tries.")
    ik_rng_seed: int = Field(0, ge=0, description="Seed of the random restarts; each query draws its own from this "
                                                  "seed and the query (target to 0.1 mm / 1e-4, seed to 1 mrad), so an "
                                                  "answer never depends on how many queries ran before it or in which "
                                                  "thread (reproducible runs).")

    joint_offsets_rad: list[float] | None = Field(
        None, description="Per-joint zero offsets (rad) measured by `woundscan calibrate`: the model places the arm "
                          "at q + offset for the reported q (the arm's true joint angle is the encoder's plus this).")

    @model_validator(mode="after")
    def _lengths(self) -> "KinematicsConfig":
        _seven(self.joint_offsets_rad, "joint_offsets_rad")
        _seven(self.lower_limits_rad, "lower_limits_rad")
        _seven(self.upper_limits_rad, "upper_limits_rad")
        _seven(self.velocity_limits_rad_s, "velocity_limits_rad_s")
        return self


@dataclass
class IKResult:
    q: NDArray[np.float64]
    success: bool
    pos_err_m: float
    axis_err_rad: float
    iterations: int
    seeds_tried: int = 0
    roll_err_rad: float = float("nan")  # only meaningful when a full target rotation was given


@dataclass
class _ViewTarget:
    position: NDArray[np.float64]
    axis: NDArray[np.float64]
    R: NDArray[np.float64] | None  # full rotation, when given (for the optional roll penalty)


def _unit(v: ArrayLike, name: str) -> NDArray[np.float64]:
    v = np.asarray(v, dtype=np.float64).reshape(3)
    n = float(np.linalg.norm(v))
    if not np.isfinite(n) or n < 1e-9:
        raise ValueError(f"{name}: must be a finite non-zero 3-vector")
    return v / n


class Gen3Kinematics:
    """Pinocchio model of the Gen3 plus the station's tool frames."""

    def __init__(self, calibration: Calibration | None = None, config: KinematicsConfig | None = None,
                 urdf_path: str | Path = URDF_PATH) -> None:
        self.config = config or KinematicsConfig()
        self.urdf_path = Path(urdf_path)
        try:
            self.urdf_text = self.urdf_path.read_text(encoding="utf-8")
        except OSError as e:
            raise ConfigError(f"{self.urdf_path}: cannot read the arm URDF: {e.strerror}") from None
        self.model: pin.Model = pin.buildModelFromXML(self.urdf_text)
        if self.model.nq != DOF:
            raise ConfigError(f"{self.urdf_path}: expected a {DOF}-joint arm, got nq={self.model.nq}")
        self._tls = threading.local()
        self._lock = threading.Lock()  # guards model edits (tool frames) and the IK cache
        self.flange_id = self.model.getFrameId(gen3_urdf.FLANGE_LINK)
        self.base_id = self.model.getFrameId("base_link")
        calibration = calibration or default_calibration()
        self._tool_version = 0
        self.frame_ids: dict[str, int] = {}
        for name in TOOL_FRAMES:
            self.frame_ids[name] = self.model.addFrame(
                pin.Frame(name, self.model.frames[self.flange_id].parentJoint, self.flange_id,
                          self.model.frames[self.flange_id].placement, pin.FrameType.OP_FRAME))
        self.set_calibration(calibration)
        for name in LINK_NAMES:
            self.frame_ids[name] = self.model.getFrameId(name)
        self.frame_ids["base"] = self.base_id
        self.frame_ids["flange"] = self.flange_id

        self.joint_offsets_rad = (np.zeros(DOF) if self.config.joint_offsets_rad is None
                                  else np.asarray(self.config.joint_offsets_rad, dtype=np.float64))
        self.hard_limits = JointLimits.gen3()
        self.limits = self.hard_limits.tightened(self.config.lower_limits_rad, self.config.upper_limits_rad,
                                                 self.config.velocity_limits_rad_s)
        # (q, scanner-frame position it reached): ranked by joint distance to the seed, else by target distance
        self._cache: deque[tuple[NDArray[np.float64], NDArray[np.float64]]] = deque(
            maxlen=max(self.config.ik_cache_size, 1))

    # ------------------------------------------------------------------ model state
    @property
    def _data(self) -> pin.Data:
        d = getattr(self._tls, "data", None)
        if d is None or getattr(self._tls, "version", -1) != self._tool_version:
            d = self.model.createData()
            self._tls.data = d
            self._tls.version = self._tool_version
        return d

    @property
    def tool_version(self) -> int:
        """Bumped whenever a tool frame moves (collision models rebuild their tool geometry on change)."""
        return self._tool_version

    def set_calibration(self, calibration: Calibration) -> None:
        self._set_tool(scanner=calibration.T_flange_scanner, color=calibration.T_flange_color,
                       depth=calibration.T_flange_depth)

    @property
    def T_flange_scanner(self) -> NDArray[np.float64]:
        return self.T_flange_frame("scanner")

    @T_flange_scanner.setter
    def T_flange_scanner(self, T: ArrayLike) -> None:
        self._set_tool(scanner=T)

    def T_flange_frame(self, name: str) -> NDArray[np.float64]:
        fl = self.model.frames[self.flange_id].placement
        return (fl.inverse() * self.model.frames[self.frame_ids[name]].placement).homogeneous.copy()

    def _set_tool(self, **T_flange: ArrayLike) -> None:
        fl = self.model.frames[self.flange_id].placement
        with self._lock:
            for name, T in T_flange.items():
                T = check_T(T, f"T_flange_{name}")
                self.model.frames[self.frame_ids[name]].placement = fl * pin.SE3(T[:3, :3].copy(), T[:3, 3].copy())
            self._tool_version += 1

    @property
    def limits(self) -> JointLimits:
        """The limits in force: the tighter of the hard limits, config and the arm's reported ones."""
        return self._limits

    @limits.setter
    def limits(self, limits: JointLimits) -> None:
        ik = limits.shrunk(self.config.limit_margin_rad)
        cont = np.isin(np.arange(DOF), CONTINUOUS_JOINTS)
        # random seeds cover one turn of the continuous joints: other turns are the same poses
        rand_lo = np.where(cont, np.maximum(-math.pi, ik.lower_rad), ik.lower_rad)
        rand_hi = np.where(cont, np.minimum(math.pi, ik.upper_rad), ik.upper_rad)
        self._ik_limits = (ik, rand_lo, rand_hi)
        self._limits = limits

    def set_limits(self, limits: JointLimits) -> None:
        self.limits = limits

    def tighten_limits(self, lower_rad: ArrayLike | None = None, upper_rad: ArrayLike | None = None,
                       velocity_rad_s: ArrayLike | None = None) -> JointLimits:
        """Apply the arm's own limits (read at connect time): the tighter of them and the current ones wins."""
        self.limits = self.limits.tightened(lower_rad, upper_rad, velocity_rad_s)
        return self.limits

    # ------------------------------------------------------------------ forward kinematics
    def _q(self, q: ArrayLike) -> NDArray[np.float64]:
        q = np.asarray(q, dtype=np.float64)
        if q.shape != (DOF,):
            raise ValueError(f"Gen3Kinematics: q must have {DOF} values, got shape {q.shape}")
        return q

    def model_q(self, q: ArrayLike) -> NDArray[np.float64]:
        """The model's joint angles for reported (encoder) angles ``q``: ``q`` + the calibrated zero offsets."""
        return self._q(q) + self.joint_offsets_rad

    def fk(self, q: ArrayLike) -> NDArray[np.float64]:
        """``T_base_flange`` (4×4) at joint positions ``q`` (rad)."""
        return self.fk_frame(q, "flange")

    def fk_frame(self, q: ArrayLike, name: str) -> NDArray[np.float64]:
        """``T_base_<name>`` for a link, ``flange``, ``scanner``, ``color`` or ``depth``."""
        fid = self._frame_id(name)
        d = self._data
        pin.forwardKinematics(self.model, d, self.model_q(q))
        return pin.updateFramePlacement(self.model, d, fid).homogeneous.copy()

    def link_poses(self, q: ArrayLike) -> dict[str, NDArray[np.float64]]:
        """``T_base_<frame>`` of every link and tool frame (the tf tree)."""
        d = self._data
        pin.framesForwardKinematics(self.model, d, self.model_q(q))
        return {name: d.oMf[fid].homogeneous.copy() for name, fid in self.frame_ids.items()}

    def jacobian(self, q: ArrayLike, name: str = "flange", local: bool = False) -> NDArray[np.float64]:
        """6×7 frame Jacobian (linear rows first). World-aligned at the frame origin unless ``local``."""
        rf = pin.ReferenceFrame.LOCAL if local else _LWA
        return pin.computeFrameJacobian(self.model, self._data, self.model_q(q), self._frame_id(name), rf).copy()

    def frame_velocity(self, q: ArrayLike, qd: ArrayLike, name: str = "scanner") -> NDArray[np.float64]:
        """Linear (3) and angular (3) velocity of a frame's origin, base-aligned."""
        return self.jacobian(q, name) @ np.asarray(qd, dtype=np.float64)

    def _frame_id(self, name: str) -> int:
        try:
            return self.frame_ids[name]
        except KeyError:
            raise ValueError(f"Gen3Kinematics: unknown frame {name!r}; known: {sorted(self.frame_ids)}") from None

    # ------------------------------------------------------------------ view IK
    def solve_view(self, target: ArrayLike | tuple[ArrayLike, ArrayLike], q_seed: ArrayLike | None = None, *,
                   frame: str = "scanner", roll_weight: float = 0.0, pos_tol_m: float = 1e-3,
                   axis_tol_rad: float = math.radians(0.5), random_restarts: int | None = None,
                   max_iterations: int | None = None, accept: Callable[[NDArray[np.float64]], bool] | None = None,
                   extra_seeds: Sequence[ArrayLike] = (), remember: bool = True) -> IKResult:
        """Joint positions that put ``frame``'s origin at the target position with its z along the target axis.

        ``target`` is a 4×4 ``T_base_<frame>`` or ``(position, optical_axis)``. The roll about the
        axis is free (``roll_weight`` > 0 pulls it weakly toward a full target's roll). Seeds:
        ``q_seed``, ``extra_seeds``, the cache of recent solutions, then random restarts. A converged
        solution that ``accept`` rejects (e.g. collides) does not end the search. Success means
        within ``pos_tol_m`` / ``axis_tol_rad`` and inside the (margin-shrunk) limits; on failure the
        best attempt is returned with ``success=False``. A target beyond the arm's reach returns at
        once (``iterations == 0``, ``pos_err_m`` = how far beyond).
        """
        tgt = self._view_target(target)
        fid = self._frame_id(frame)
        limits, rand_lo, rand_hi = self._ik_limits
        gap = self.reach_gap_m(tgt.position, tgt.axis, frame)
        if gap > 0.0:  # no configuration can get there: don't spend the seeds
            return IKResult(np.zeros(DOF), False, gap, math.inf, 0, 0)
        n_rand = self.config.ik_random_restarts if random_restarts is None else random_restarts
        n_iter = self.config.ik_max_iterations if max_iterations is None else max_iterations
        seed_pref = None if q_seed is None else np.clip(self._q(q_seed), limits.lower_rad, limits.upper_rad)

        seeds: list[NDArray[np.float64]] = []
        if seed_pref is not None:
            seeds.append(seed_pref)
        seeds.extend(np.clip(self._q(s), limits.lower_rad, limits.upper_rad) for s in extra_seeds)
        with self._lock:
            cached = list(self._cache)
        n_cache = self.config.ik_cache_seeds
        if cached and n_cache > 0:
            if seed_pref is not None:
                cached.sort(key=lambda c: float(np.sum((c[0] - seed_pref) ** 2)))
            else:
                cached.sort(key=lambda c: float(np.sum((c[1] - tgt.position) ** 2)))
            # the batch's previous answer is usually also the newest cache entry: don't run it twice
            fresh = [c[0] for c in cached if not any(np.array_equal(c[0], s) for s in seeds)]
            seeds.extend(fresh[:n_cache])

        best: IKResult | None = None
        total_iter = 0
        tried = 0
        rng = self._query_rng(tgt, seed_pref, frame)

        def seed_iter():
            for s in seeds:
                yield s, seed_pref
            for _ in range(n_rand):
                s = rng.uniform(rand_lo, rand_hi)
                # no posture pull from a random start: it would drag the descent back toward
                # the seed that already failed
                yield s, None

        # the roll error is a report, never a decision: it is computed only for the descent whose
        # result is returned (from that descent's own end point, before the whole-turn shift), not
        # for each of the up to ~10 descents a failing query runs
        best_raw: NDArray[np.float64] | None = None
        # the descent runs in model angles (reported + zero offset; the limits, ~1e-4 rad apart, are
        # not shifted) and answers in reported ones
        off = self.joint_offsets_rad
        for s, pref in seed_iter():
            tried += 1
            q, pe, ae, it = self._dls(tgt, fid, s + off, None if pref is None else pref + off, limits, n_iter,
                                      roll_weight, pos_tol_m, axis_tol_rad)
            q = q - off
            total_iter += it
            if pe <= pos_tol_m and ae <= axis_tol_rad:
                q_raw, q = q, self._nearest_turn(q, seed_pref, limits)
                if accept is not None and not accept(q):
                    if best is None:
                        best, best_raw = IKResult(q, False, pe, ae, 0, 0), q_raw
                    continue
                if remember:
                    self.remember(q)
                return IKResult(q, True, pe, ae, total_iter, tried, self._roll_error(tgt, fid, q_raw + off))
            if best is None or (pe + 0.1 * ae) < (best.pos_err_m + 0.1 * best.axis_err_rad):
                best, best_raw = IKResult(q, False, pe, ae, 0, 0), q
        if best is None:  # no seed at all (no q_seed, empty cache, no restarts)
            return IKResult(np.zeros(DOF), False, float("inf"), float("inf"), 0, 0)
        best.iterations, best.seeds_tried = total_iter, tried
        best.roll_err_rad = self._roll_error(tgt, fid, best_raw + off)
        return best

    def _query_rng(self, tgt: _ViewTarget, seed_pref: NDArray[np.float64] | None, frame: str) -> np.random.Generator:
        """The random restarts of one query: a function of ``ik_rng_seed`` and the query alone (the
        target quantised to 0.1 mm and 1e-4 of the axis, the seed to 1 mrad), never of the queries
        before it — a shared stream made an answer depend on how many solves ran first (an
        evaluation's baselines changed with the planner's history) and, across threads, on timing."""
        key = [int(v) for v in np.round(np.concatenate([tgt.position * 1e4, tgt.axis * 1e4]))]
        if seed_pref is not None:
            key += [int(v) for v in np.round(seed_pref * 1e3)]
        key = [self.config.ik_rng_seed, sum(map(ord, frame))] + [k & 0xFFFFFFFF for k in key]
        return np.random.default_rng(key)

    def reach_gap_m(self, position: ArrayLike, axis: ArrayLike, frame: str = "scanner") -> float:
        """How far (m) a view lies beyond the arm's reach, ≤ 0 if it may be reachable.

        A necessary condition only: with the roll free the flange lies on a circle around the
        optical axis, and no flange position can be farther from the shoulder joint than the
        summed link lengths.
        """
        T_fs = self.T_flange_frame(frame)
        t_sf = -T_fs[:3, :3].T @ T_fs[:3, 3]
        a = np.asarray(axis, dtype=np.float64)
        c = np.asarray(position, dtype=np.float64) + t_sf[2] * a
        rho = math.hypot(t_sf[0], t_sf[1])
        v = _SHOULDER_PIVOT - c
        v_par = float(v @ a)
        v_perp = math.sqrt(max(float(v @ v) - v_par * v_par, 0.0))
        return math.hypot(v_par, v_perp - rho) - _REACH_FROM_SHOULDER_M

    def remember(self, q: ArrayLike) -> None:
        """Add a configuration (e.g. the measured pose) to the IK seed cache."""
        if self.config.ik_cache_size == 0:
            return
        q = self._q(q).copy()
        p = self.fk_frame(q, "scanner")[:3, 3]
        with self._lock:
            self._cache.append((q, p))

    def clear_cache(self) -> None:
        with self._lock:
            self._cache.clear()

    @staticmethod
    def _view_target(target) -> _ViewTarget:
        if isinstance(target, tuple) and len(target) == 2:
            p = np.asarray(target[0], dtype=np.float64).reshape(3)
            if not np.all(np.isfinite(p)):
                raise ValueError("solve_view: target position must be finite")
            return _ViewTarget(p, _unit(target[1], "solve_view: optical axis"), None)
        T = np.asarray(target, dtype=np.float64)
        # a cheaper test than check_T: this runs once per reachability query
        if T.shape != (4, 4) or not np.isfinite(T).all() or \
                np.abs(T[:3, :3].T @ T[:3, :3] - np.eye(3)).max() > 1e-6 or np.linalg.det(T[:3, :3]) < 0 or \
                np.abs(T[3] - (0.0, 0.0, 0.0, 1.0)).max() > 1e-9:
            check_T(T, "solve_view target")  # raises with the precise reason
        return _ViewTarget(T[:3, 3].copy(), T[:3, 2].copy(), T[:3, :3].copy())

    def _nearest_turn(self, q: NDArray[np.float64], ref: NDArray[np.float64] | None,
                      limits: JointLimits) -> NDArray[np.float64]:
        """Shift continuous joints by whole turns toward ``ref`` (or 0): same pose, shorter move."""
        ref = np.zeros(DOF) if ref is None else ref
        q = q.copy()
        for j in CONTINUOUS_JOINTS:
            k = round((ref[j] - q[j]) / (2 * math.pi))
            cand = q[j] + k * 2 * math.pi
            if limits.lower_rad[j] <= cand <= limits.upper_rad[j]:
                q[j] = cand
        return q

    def _dls(self, tgt: _ViewTarget, fid: int, q0: NDArray[np.float64], q_pref: NDArray[np.float64] | None,
             limits: JointLimits, n_iter: int, roll_weight: float, pos_tol_m: float, axis_tol_rad: float):
        """One damped-least-squares descent. Returns (q, pos_err, axis_err, iterations).

        Written for speed (it is the inner loop of reachability): scalar maths instead of small
        numpy calls, whose per-call overhead would dominate a 7-joint problem.
        """
        model, d = self.model, self._data
        lo, hi = limits.lower_rad, limits.upper_rad
        q = q0.copy()
        use_roll = roll_weight > 0.0 and tgt.R is not None
        nrow = 6 if use_roll else 5
        rows = np.empty((nrow, DOF))
        r = np.empty(nrow)
        ax, ay, az = (float(v) for v in tgt.axis)
        tx, ty, tz = (float(v) for v in tgt.position)
        # converge past the acceptance tolerance so the reported error has margin
        p_stop, a_stop = 0.1 * pos_tol_m, 0.1 * axis_tol_rad
        pref = q_pref
        rhs = np.empty((nrow, 2))
        A = np.empty((nrow, nrow))
        A_diag = A.reshape(-1)[::nrow + 1]  # a view: λ is added on the diagonal in place
        best_q, best_p, best_a, best_m = q.copy(), math.inf, math.inf, math.inf
        stall = 0
        it = 0
        for it in range(1, n_iter + 1):
            J6 = pin.computeFrameJacobian(model, d, q, fid, _LWA)
            M = d.oMf[fid]
            # Pinocchio's rotation comes column-major: the products below depend on that layout (read
            # as rows of ``homogeneous``, the roll-weighted descent ends ulps away)
            R = M.rotation
            px, py, pz = M.translation.tolist()
            (x0, y0, z0), (x1, y1, z1), (x2, y2, z2) = R.tolist()  # rows: (x0, x1, x2) is the frame's x axis
            ex, ey, ez = tx - px, ty - py, tz - pz
            # rotation taking the frame's z onto the target axis: axis z × a, angle atan2(|z×a|, z·a)
            cx, cy, cz = z1 * az - z2 * ay, z2 * ax - z0 * az, z0 * ay - z1 * ax
            s = math.sqrt(cx * cx + cy * cy + cz * cz)
            c = z0 * ax + z1 * ay + z2 * az
            theta = math.atan2(s, c)
            if s > 1e-12:
                f = theta / s
                wx, wy, wz = cx * f, cy * f, cz * f
            elif c < 0:  # exactly opposite: any perpendicular rotation axis works
                wx, wy, wz = x0 * math.pi, x1 * math.pi, x2 * math.pi
            else:
                wx = wy = wz = 0.0
            pe = math.sqrt(ex * ex + ey * ey + ez * ez)
            roll_e = float(R[:, 2] @ pin.log3(tgt.R @ R.T)) if use_roll else 0.0
            merit = pe + 0.1 * (theta + roll_weight * abs(roll_e))
            if merit < best_m - 1e-12:
                best_q, best_p, best_a, best_m = q, pe, theta, merit
                stall = 0
            else:
                stall += 1
            if pe <= p_stop and theta <= a_stop and abs(roll_e) <= a_stop:
                break
            if stall > 6:
                break
            Jw = J6[3:]
            rows[:3] = J6[:3]
            # np.dot calls the same BLAS product as ``@`` (bit for bit, checked on the IK probe),
            # with less dispatch per call; ``out`` writes the two rows in place
            np.dot(R[:, :2].T, Jw, out=rows[3:5])
            r[0], r[1], r[2] = ex, ey, ez
            r[3] = x0 * wx + x1 * wy + x2 * wz
            r[4] = y0 * wx + y1 * wy + y2 * wz
            if use_roll:
                rows[5] = roll_weight * (R[:, 2] @ Jw)
                r[5] = roll_weight * roll_e
            # damping grows with the error: full Gauss-Newton steps near the solution, robust far away
            e = min(pe + theta, 1.0)
            np.dot(rows, rows.T, out=A)
            A_diag += 1e-4 + 1e-2 * e * e  # λ on the diagonal, in place
            if pref is None:
                _, y, info = _dposv(A, r)
                dq = np.dot(y, rows)  # rows.T @ y
            else:
                # secondary task in the redundancy: drift toward the preferred posture
                z = 0.1 * (pref - q)
                rhs[:, 0] = r
                rhs[:, 1] = np.dot(rows, z)
                _, y, info = _dposv(A, rhs)
                dq = np.dot(y[:, 0] - y[:, 1], rows) + z  # rows.T @ (…) + z
            if info != 0:  # cannot happen with λ > 0, but never step on garbage
                break
            nrm = max(map(abs, dq.tolist()))  # max |dq_i|: seven scalars, no temporaries
            if nrm > 0.6:
                dq *= 0.6 / nrm
            # pin.integrate on the Gen3's seven revolute (RZ) joints is q + dq, bit for bit; the
            # clamp runs in place on the new array (best_q still holds the previous one)
            q = q + dq
            np.maximum(q, lo, out=q)
            np.minimum(q, hi, out=q)
        return best_q.copy(), best_p, best_a, it

    def _roll_error(self, tgt: _ViewTarget, fid: int, q: NDArray[np.float64]) -> float:
        """Roll (rad) between the frame at ``q`` and a full target's rotation once the optical axis is
        aligned (NaN for a position + axis target)."""
        if tgt.R is None:
            return math.nan
        model, d = self.model, self._data
        pin.forwardKinematics(model, d, q)
        Rb = pin.updateFramePlacement(model, d, fid).rotation.copy()
        zb = Rb[:, 2]
        w = np.cross(zb, tgt.axis)
        sw = float(np.linalg.norm(w))
        if sw > 1e-12:
            Rb = pin.exp3(w * (math.atan2(sw, float(zb @ tgt.axis)) / sw)) @ Rb
        # with the axis aligned, what is left between the frames is a pure roll about it
        return float(abs(pin.log3(tgt.R @ Rb.T) @ tgt.axis))
