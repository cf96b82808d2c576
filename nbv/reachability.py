"""Which hypothesis the robot actually takes next (seed 001, section 5, "recording pose estimation").

Hypotheses are tried best score first. A hypothesis near a previous recording pose (position
*and* optical axis both within thresholds) is omitted. Otherwise its pose goes to the IK
(``woundscan.nbv.types.ViewReachability``: joint solution with collision checks, roll about the optical axis
free). If that fails, *spherical alternatives* are tried: rings of poses on the sphere of radius =
the hypothesis' standoff around its target, at increasing angular offsets from its viewing
direction, all looking at the target; the first reachable one on the smallest ring is the closest
reachable alternative and replaces the hypothesis. The first hypothesis (or alternative) that is
reachable is the next view.

Most of the IK's time goes on poses it cannot solve (~3-5 ms each, every seed and restart spent):
the rings of neighbouring hypotheses — and of the same hypothesis an iteration later — keep
proposing poses in the same unreachable part of view space. The checker remembers every IK
outcome of the scan and answers a pose without the IK when it lies among remembered failures
with no remembered success anywhere near (``_OutcomeMemory``, ``memory_*`` settings); outcomes
only count for queries seeded near their own seed. ``audit_prefilter`` measures what that costs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
from numpy.typing import NDArray
from pydantic import Field

from woundscan.core.config import StrictModel
from woundscan.nbv.types import StopDecision, ViewHypothesis, ViewReachability


Accept = Callable[[ViewHypothesis], bool]


class ReachabilityConfig(StrictModel):
    """Similarity thresholds and the spherical fallback pattern."""

    min_position_change_m: float = Field(0.05, ge=0.0, le=1.0,
                                         description="a hypothesis closer than this to a previous view position ...")
    min_axis_change_rad: float = Field(math.radians(10.0), ge=0.0, le=math.pi,
                                       description="... and with its axis within this angle of that view's is omitted")
    ring_offsets_rad: tuple[float, ...] = Field(
        tuple(math.radians(a) for a in (10.0, 20.0, 30.0, 40.0, 50.0, 60.0, 70.0)),
        min_length=0, max_length=20, description="angular offsets of the spherical alternative rings, ascending")
    poses_per_ring: int = Field(8, ge=1, le=72)
    extra_standoffs_m: tuple[float, ...] = Field(
        (0.55, 0.80), max_length=10,
        description="each ring is also tried on spheres of these radii (after the hypothesis' own standoff): "
                    "the arm reaches some directions only nearer or farther, and the PhoXi measures "
                    "0.46-1.12 m")
    unreachable_cache_m: float = Field(0.002, ge=0.0, le=0.05,
                                       description="poses the IK failed on are remembered for the scan, on a grid of "
                                                   "this size (and unreachable_cache_axis for the axis); the same "
                                                   "DPlane proposes the same alternatives every iteration (0 = off)")
    unreachable_cache_axis: float = Field(0.01, gt=0.0, le=0.5,
                                          description="axis grid (unit-vector components) of that memory")
    max_ik_calls: int = Field(400, ge=1, le=100000,
                              description="IK effort cap per iteration (≈ 3 ms each); when it runs out the "
                                          "search ends with what it found")
    max_hypotheses_checked: int = Field(40, ge=1, le=10000,
                                        description="IK effort cap: hypotheses (with their rings) tried per iteration")
    memory_radius_m: float = Field(0.08, ge=0.0, le=0.2,
                                   description="reachability pre-filter (0 = off): a pose is taken as unreachable "
                                               "without asking the IK when at least memory_min_failures poses the "
                                               "IK failed on lie within this distance (eye) and memory_axis_rad "
                                               "(optical axis) of it and no pose the IK solved lies within "
                                               "memory_clear_factor times that neighbourhood")
    memory_axis_rad: float = Field(math.radians(10.0), gt=0.0, le=math.pi / 2)
    memory_min_failures: int = Field(2, ge=1, le=100,
                                     description="audited on all six phantoms (nbv-eval): 2 → 1192 poses answered "
                                                 "without the IK, none of them reachable; 1 → 4827, 23 reachable")
    memory_clear_factor: float = Field(2.5, ge=1.0, le=20.0)
    memory_seed_tolerance_rad: float = Field(
        0.25, ge=0.0, le=2 * math.pi,
        description="an IK outcome only speaks for queries seeded within this joint distance (max |Δq|) of its "
                    "own seed: the daemon's reachability refuses solutions far from the arm's current pose, so "
                    "a failure seeded elsewhere says nothing about here")
    audit_prefilter: bool = Field(False, description="measurement only: still ask the IK about every pose the "
                                                     "pre-filter rejects and count the ones it could reach")


def _perp_basis(a: NDArray) -> tuple[NDArray, NDArray]:
    h = np.array([0.0, 0.0, 1.0]) if abs(a[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    e1 = np.cross(a, h)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(a, e1)


def spherical_alternatives(hyp: ViewHypothesis, config: ReachabilityConfig | None = None) -> list[ViewHypothesis]:
    """Poses around ``hyp.target`` looking at it, ordered by angular offset from ``hyp`` (closest first);
    within a ring ``hyp``'s own standoff first, then ``extra_standoffs_m``."""
    cfg = config or ReachabilityConfig()
    target = np.asarray(hyp.target, dtype=np.float64)
    eye = hyp.T_base_scanner[:3, 3]
    radius = float(np.linalg.norm(eye - target))
    a = (eye - target) / radius
    e1, e2 = _perp_basis(a)
    radii = [radius] + [float(r) for r in cfg.extra_standoffs_m if abs(float(r) - radius) > 1e-6]
    n = cfg.poses_per_ring
    dirs, rads = [], []
    for ring, theta in enumerate(sorted(cfg.ring_offsets_rad)):
        # stagger alternate rings so successive rings probe new azimuths
        phi = 2 * np.pi * (np.arange(n) + 0.5 * (ring % 2)) / n
        d = (math.cos(theta) * a[None, :]
             + math.sin(theta) * (np.cos(phi)[:, None] * e1[None, :] + np.sin(phi)[:, None] * e2[None, :]))
        for r in radii:
            dirs.append(d)
            rads.append(np.full(n, r))
    if not dirs:
        return []
    D = np.vstack(dirs)
    eyes = target[None, :] + np.concatenate(rads)[:, None] * D
    out: list[ViewHypothesis] = []
    # woundscan.core.transforms.look_at for all poses at once (hundreds per hypothesis, every iteration)
    for T in _look_at_many(eyes, target):
        out.append(ViewHypothesis(T, target.copy(), "spherical", size=hyp.size, visible=hyp.visible,
                                  score=hyp.score, source_id=hyp.source_id))
    return out


def _look_at_many(eyes: NDArray, target: NDArray) -> NDArray[np.float64]:
    """``look_at(eye, target)`` (up hint +z, the same fallback) for every row of ``eyes``."""
    z = target[None, :] - eyes
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    up = np.tile([0.0, 0.0, 1.0], (len(z), 1))
    par = np.abs(z[:, 2]) > 0.99
    up[par] = np.where((np.abs(z[par, 0]) < 0.9)[:, None], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0])
    x = np.cross(-up, z)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(z, x)
    T = np.zeros((len(z), 4, 4))
    T[:, :3, 0], T[:, :3, 1], T[:, :3, 2], T[:, :3, 3], T[:, 3, 3] = x, y, z, eyes, 1.0
    return T


def too_similar(T_base_scanner: NDArray, previous: list[NDArray], config: ReachabilityConfig | None = None) -> bool:
    """Near a previous recording pose in position *and* orientation (optical axis)."""
    cfg = config or ReachabilityConfig()
    p = T_base_scanner[:3, 3]
    z = T_base_scanner[:3, 2]
    cos_max = math.cos(cfg.min_axis_change_rad)
    for T in previous:
        if np.linalg.norm(T[:3, 3] - p) < cfg.min_position_change_m and float(T[:3, 2] @ z) > cos_max:
            return True
    return False


@dataclass
class SelectionStats:
    checked: int = 0
    too_similar: int = 0
    unreachable: int = 0
    ik_calls: int = 0
    spherical_used: bool = False
    prefiltered: int = 0  # poses the reachability memory rejected without an IK call
    prefilter_wrong: int = 0  # of those, reachable after all (only counted with audit_prefilter)


class _OutcomeMemory:
    """Every IK outcome of the scan (eye, optical axis, seed, solved?) for the pre-filter.

    Why it is safe: the spherical rings of neighbouring hypotheses (and of the same hypothesis one
    iteration later, its target moved by millimetres) put many poses into the same unreachable
    region of view space — behind the arm's reach or its joint limits; the IK spends its whole
    seed budget (~3-5 ms) on each before failing. A pose is only rejected inside a *cluster* of
    failures (``memory_min_failures``) that has no success nearby (``memory_clear_factor`` times
    the neighbourhood), i.e. well inside a failed region, never on its border, where reachability
    actually changes. ``ReachabilityConfig.audit_prefilter`` measures what it would have lost."""

    def __init__(self) -> None:
        # grown by doubling (a scan asks the IK hundreds to thousands of times; a vstack per outcome
        # copied the whole memory each time); rows [0, _n) are live
        self._n = 0
        self._eye = np.zeros((64, 3))
        self._axis = np.zeros((64, 3))
        self._ok = np.zeros(64, dtype=bool)
        self._seed_group = np.zeros(64, dtype=np.int64)  # index into _seeds
        self._seeds: list[NDArray | None] = []
        # the seeds as rows, for one vectorised comparison instead of a Python loop per group (None
        # while there is no seed, or when seeds differ in shape: then the loop below decides)
        self._seed_rows: NDArray | None = None
        self._seed_is_none = np.zeros(0, dtype=bool)

    def _stack_seeds(self) -> None:
        shapes = {s.shape for s in self._seeds if s is not None}
        self._seed_is_none = np.array([s is None for s in self._seeds], dtype=bool)
        if len(shapes) != 1 or len(next(iter(shapes))) != 1:
            self._seed_rows = None
            return
        (shape,) = shapes
        rows = np.full((len(self._seeds),) + shape, np.nan)
        for i, s in enumerate(self._seeds):
            if s is not None:
                rows[i] = s
        self._seed_rows = rows

    def _group(self, seed: NDArray | None) -> int:
        for i, s in enumerate(self._seeds):
            if (s is None and seed is None) or (s is not None and seed is not None and np.array_equal(s, seed)):
                return i
        self._seeds.append(None if seed is None else seed.copy())
        self._stack_seeds()
        return len(self._seeds) - 1

    def add(self, T: NDArray, seed: NDArray | None, ok: bool) -> None:
        if self._n == len(self._ok):
            cap = 2 * len(self._ok)
            for name in ("_eye", "_axis", "_ok", "_seed_group"):
                old = getattr(self, name)
                grown = np.zeros((cap,) + old.shape[1:], dtype=old.dtype)
                grown[: self._n] = old[: self._n]
                setattr(self, name, grown)
        i = self._n
        self._eye[i] = T[:3, 3]
        self._axis[i] = T[:3, 2]
        self._ok[i] = ok
        self._seed_group[i] = self._group(seed)
        self._n += 1

    def _compatible_groups(self, seed: NDArray | None, tol: float) -> NDArray[np.bool_]:
        rows = self._seed_rows
        if rows is not None and (seed is None or np.shape(seed) == rows.shape[1:]):
            if seed is None:
                return self._seed_is_none.copy()
            # max |s − seed| over each row, the loop's arithmetic; rows of None groups are NaN
            # (never within tol), as in the loop, where a None group never matches a seed
            with np.errstate(invalid="ignore"):
                return np.abs(rows - seed).max(axis=1) <= tol
        out = np.zeros(len(self._seeds), dtype=bool)
        for i, s in enumerate(self._seeds):
            if s is None or seed is None:
                out[i] = s is None and seed is None
            else:
                out[i] = float(np.max(np.abs(s - seed))) <= tol
        return out

    def likely_unreachable(self, T: NDArray, seed: NDArray | None, cfg: ReachabilityConfig) -> bool:
        n = self._n
        if not n:
            return False
        sel = self._compatible_groups(seed, cfg.memory_seed_tolerance_rad)[self._seed_group[:n]]
        if not sel.any():
            return False
        d = np.linalg.norm(self._eye[:n][sel] - T[:3, 3], axis=1)
        ang = np.arccos(np.clip(self._axis[:n][sel] @ T[:3, 2], -1.0, 1.0))
        ok = self._ok[:n][sel]
        r, a, k = cfg.memory_radius_m, cfg.memory_axis_rad, cfg.memory_clear_factor
        near_fail = int(np.count_nonzero(~ok & (d <= r) & (ang <= a)))
        if near_fail < cfg.memory_min_failures:
            return False
        return not bool(np.any(ok & (d <= k * r) & (ang <= k * a)))


class ReachabilityChecker:
    """Applies the seed's selection rule with a ``ViewReachability`` (the Gen3 view IK, or a fake)."""

    def __init__(self, reachability: ViewReachability, config: ReachabilityConfig | None = None) -> None:
        self.reachability = reachability
        self.config = config or ReachabilityConfig()
        self._unreachable: set[tuple] = set()
        self._mem = _OutcomeMemory()

    def _key(self, T: NDArray) -> tuple:
        c = self.config
        return (tuple(np.round(T[:3, 3] / c.unreachable_cache_m).astype(np.int64)),
                tuple(np.round(T[:3, 2] / c.unreachable_cache_axis).astype(np.int64)))

    def _known_unreachable(self, T: NDArray, q_seed: NDArray | None, stats: SelectionStats) -> bool:
        """Microseconds, before anything else is spent on the pose: failed before (same grid cell),
        or deep inside a region the IK failed on (``_OutcomeMemory``)."""
        c = self.config
        if c.unreachable_cache_m > 0 and self._key(T) in self._unreachable:
            return True
        seed = None if q_seed is None else np.asarray(q_seed, dtype=np.float64)
        if c.memory_radius_m > 0 and self._mem.likely_unreachable(T, seed, c):
            stats.prefiltered += 1
            if c.audit_prefilter and self.reachability.solve(T, q_seed) is not None:
                stats.prefilter_wrong += 1
            return True
        return False

    def _solve(self, T: NDArray, q_seed: NDArray | None, stats: SelectionStats) -> NDArray | None:
        if self._known_unreachable(T, q_seed, stats):
            return None
        return self._ik(T, q_seed, stats)

    def _ik(self, T: NDArray, q_seed: NDArray | None, stats: SelectionStats) -> NDArray | None:
        stats.ik_calls += 1
        q = self.reachability.solve(T, q_seed)
        self._mem.add(T, None if q_seed is None else np.asarray(q_seed, dtype=np.float64), q is not None)
        if q is None:
            if self.config.unreachable_cache_m > 0:
                self._unreachable.add(self._key(T))
            return None
        return np.asarray(q, dtype=np.float64)

    def forget_unreachable(self) -> None:
        """Drop the remembered failures (e.g. after the collision model changed)."""
        self._unreachable.clear()
        self._mem = _OutcomeMemory()

    def resolve(self, hyp: ViewHypothesis, previous: list[NDArray], q_seed: NDArray | None,
                stats: SelectionStats | None = None, accept: Accept | None = None,
                prefilter: Accept | None = None) -> tuple[ViewHypothesis | None, str]:
        """(the hypothesis or its closest reachable alternative with ``q`` set, status).

        ``prefilter`` (optional, cheap) vets a pose before the IK is asked, ``accept`` (optional)
        vets a reachable pose (e.g. "still sees enough"); a rejected pose does not end the search,
        the next alternative is tried.
        status: "reachable" | "spherical" | "too_similar" | "unreachable" | "useless" (reachable
        poses existed but were all rejected) | "budget" (the IK call budget ran out).
        """
        st = stats or SelectionStats()
        if too_similar(hyp.T_base_scanner, previous, self.config):
            return None, "too_similar"
        tried = rejected = False
        for pose in [hyp] + spherical_alternatives(hyp, self.config):
            if pose is not hyp and too_similar(pose.T_base_scanner, previous, self.config):
                continue
            if self._known_unreachable(pose.T_base_scanner, q_seed, st):
                tried = True  # an unreachable pose, known without the IK
                continue
            if prefilter is not None and not prefilter(pose):
                continue
            if st.ik_calls >= self.config.max_ik_calls:
                return None, "budget"
            tried = True
            q = self._ik(pose.T_base_scanner, q_seed, st)
            if q is None:
                continue
            pose.q = q
            if accept is None or accept(pose):
                return pose, "reachable" if pose is hyp else "spherical"
            rejected = True
        # useless: reachable poses were turned down, or none was worth asking the IK about
        return None, "unreachable" if tried and not rejected else "useless"

    def candidates(self, ranked: list[ViewHypothesis], previous: list[NDArray], q_seed: NDArray | None,
                   count: int = 1, accept: Accept | None = None, prefilter: Accept | None = None
                   ) -> tuple[list[ViewHypothesis], StopDecision, SelectionStats]:
        """Up to ``count`` reachable (and accepted) hypotheses or closest alternatives, in ``ranked``
        order; if there is none, the stop reason: ``none_reachable`` if some hypothesis had no
        reachable pose at all, else ``no_hypotheses`` if reachable poses were all rejected by
        ``accept``, else ``all_too_similar``."""
        st = SelectionStats()
        if not ranked:
            return [], StopDecision(True, "no_hypotheses"), st
        found: list[ViewHypothesis] = []
        useless = 0
        for hyp in ranked[: self.config.max_hypotheses_checked]:
            st.checked += 1
            chosen, status = self.resolve(hyp, previous + [f.T_base_scanner for f in found], q_seed, st, accept,
                                          prefilter)
            if chosen is not None:
                found.append(chosen)
                if len(found) >= count:
                    break
                continue
            if status == "budget":
                st.unreachable += 1
                break
            if status == "too_similar":
                st.too_similar += 1
            elif status == "useless":
                useless += 1
            else:
                st.unreachable += 1
        if found:
            return found, StopDecision(False, ""), st
        reason = "none_reachable" if st.unreachable else ("no_hypotheses" if useless else "all_too_similar")
        return [], StopDecision(True, reason), st

    def select(self, ranked: list[ViewHypothesis], previous: list[NDArray], q_seed: NDArray | None
               ) -> tuple[ViewHypothesis | None, StopDecision, SelectionStats]:
        """The first reachable hypothesis in ``ranked`` order (seed 001), or the stop reason."""
        found, stop, st = self.candidates(ranked, previous, q_seed, 1)
        if found:
            st.spherical_used = found[0].kind == "spherical"
            return found[0], stop, st
        return None, stop, st
