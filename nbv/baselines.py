"""Baseline view sets to compare the NBV planner against.

* ``hemisphere_views`` — the pre-programmed approach seed 001 argues against: a fixed hemisphere
  of 21 poses over the wound at the best standoff (1 straight down the wound normal, 8 at 30° and
  12 at 60° from it), all looking at the wound centre. On a real bench only some are reachable;
  ``reachable_views`` keeps those and reports how many.
* ``random_views`` — N random reachable poses in the same cap (fixed seed).
* ``dense_view_samples`` — hundreds of poses over the cap *and* the standoff range, for the
  evaluation harness's "what could any reachable view see" reference.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from woundscan.core.types import PHOXI_M_BEST_STANDOFF_M
from woundscan.core.transforms import look_at
from woundscan.nbv.types import ViewHypothesis, ViewReachability

HEMISPHERE_RINGS = ((0.0, 1), (math.radians(30.0), 8), (math.radians(60.0), 12))


def cap_basis(normal: NDArray) -> tuple[NDArray, NDArray, NDArray]:
    """(unit normal, e1, e2): the right-handed basis the cap's directions are laid out in (azimuth 0 = e1)."""
    n = np.asarray(normal, dtype=np.float64)
    n = n / np.linalg.norm(n)
    h = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(n, h)
    e1 /= np.linalg.norm(e1)
    return n, e1, np.cross(n, e1)


def _pose(target: NDArray, direction: NDArray, standoff_m: float, kind: str, idx: int) -> ViewHypothesis:
    t = np.asarray(target, dtype=np.float64)
    return ViewHypothesis(look_at(t + standoff_m * direction, t), t.copy(), kind, source_id=idx)


def hemisphere_views(target: NDArray, normal: NDArray, standoff_m: float = PHOXI_M_BEST_STANDOFF_M,
                     rings: tuple[tuple[float, int], ...] = HEMISPHERE_RINGS) -> list[ViewHypothesis]:
    """The fixed hemisphere (21 poses by default), ordered top, then ring by ring."""
    n, e1, e2 = cap_basis(normal)
    out: list[ViewHypothesis] = []
    for polar, count in rings:
        for j in range(count):
            phi = 2 * math.pi * j / count
            d = math.cos(polar) * n + math.sin(polar) * (math.cos(phi) * e1 + math.sin(phi) * e2)
            out.append(_pose(target, d, standoff_m, "baseline", len(out)))
    return out


def reachable_views(views: list[ViewHypothesis], reachability: ViewReachability,
                    q_seed: NDArray | None = None, chain_seeds: bool = True) -> list[ViewHypothesis]:
    """Those of ``views`` the robot can take (``q`` set), in order. With ``chain_seeds`` each solve is
    seeded with the previous solution, as the arm would travel from view to view."""
    out = []
    q = None if q_seed is None else np.asarray(q_seed, dtype=np.float64)
    for v in views:
        sol = reachability.solve(v.T_base_scanner, q)
        if sol is None:
            continue
        v.q = np.asarray(sol, dtype=np.float64)
        out.append(v)
        if chain_seeds:
            q = v.q
    return out


def _cap_directions(normal: NDArray, max_polar_rad: float, n: int, rng: np.random.Generator | None
                    ) -> NDArray[np.float64]:
    """``n`` unit directions in the cap of half-angle ``max_polar_rad`` about ``normal``: area-uniform
    random with ``rng``, else a Fibonacci spiral (deterministic, evenly spread)."""
    nn, e1, e2 = cap_basis(normal)
    cos_min = math.cos(max_polar_rad)
    if rng is not None:
        u = rng.uniform(cos_min, 1.0, n)
        phi = rng.uniform(0.0, 2 * math.pi, n)
    else:
        i = np.arange(n) + 0.5
        u = 1.0 - (1.0 - cos_min) * i / n
        phi = math.pi * (1 + 5 ** 0.5) * i
    s = np.sqrt(np.clip(1.0 - u ** 2, 0.0, 1.0))
    return u[:, None] * nn + s[:, None] * (np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2)


def random_views(target: NDArray, normal: NDArray, count: int, reachability: ViewReachability,
                 rng: np.random.Generator, standoff_m: float = PHOXI_M_BEST_STANDOFF_M,
                 max_polar_rad: float = math.radians(60.0), max_tries: int = 2000,
                 q_seed: NDArray | None = None) -> list[ViewHypothesis]:
    """``count`` random reachable poses in the cap (fewer if ``max_tries`` draws do not find them)."""
    out: list[ViewHypothesis] = []
    q = None if q_seed is None else np.asarray(q_seed, dtype=np.float64)
    tries = 0
    while len(out) < count and tries < max_tries:
        batch = _cap_directions(normal, max_polar_rad, 32, rng)
        for d in batch:
            tries += 1
            v = _pose(target, d, standoff_m, "random", tries)
            sol = reachability.solve(v.T_base_scanner, q)
            if sol is not None:
                v.q = np.asarray(sol, dtype=np.float64)
                out.append(v)
                q = v.q
                if len(out) == count:
                    break
            if tries >= max_tries:
                break
    return out


def dense_view_samples(target: NDArray, normal: NDArray, standoffs_m: tuple[float, ...] = (0.5, 0.65, 0.8),
                       directions: int = 150, max_polar_rad: float = math.radians(75.0)) -> list[ViewHypothesis]:
    """A deterministic dense set of poses: ``directions`` Fibonacci directions × each standoff."""
    dirs = _cap_directions(normal, max_polar_rad, directions, None)
    out = []
    for s in standoffs_m:
        for d in dirs:
            out.append(_pose(target, d, float(s), "dense", len(out)))
    return out
