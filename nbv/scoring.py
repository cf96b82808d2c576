"""Hypothesis score (seed 001, section 5): ``h = α·Nv + β·f(d) + γ·Nh``.

* ``Nv`` — frontier points plus edge points of live DPlanes that the scanner would measure from
  the hypothesis (``woundscan.nbv.visibility.visible_mask``: frustum, range, incidence, projector shadow and
  occlusion by the current reconstruction).
* ``Nh`` — the hypothesis size (frontier points in its cluster, edge points of its DPlane).
* ``d`` — distance (m) from the previous recording position to the hypothesis position.
* α = 0.8, β = 100, γ = 0.2 as in the seed.

The seed prints the distance term as "β × e2d" (the superscript was lost). We take
``f(d) = exp(−d / d0)`` with ``d0 = 0.5 m`` (``distance_term = "exp_decay"``):

* it is bounded in (0, 1], so β = 100 means "a short move is worth at most β/α = 125 visible
  points" — a tie-breaker between views that see about as much, which is how the seed describes
  the weights (contributions, experimentally tuned) and what its goal needs (few, quick recordings;
  the patient holds still meanwhile; every metre of arm travel next to a patient costs time);
* a growing term (``e^{2d}``, the literal reading) would reward the far side of the bed without
  bound and dominate Nv for d ≳ 1 m, i.e. it would score *where* a view is rather than what it sees;
* ``d0 = 0.5 m`` is the scale of the moves between useful views here (the views lie on a sphere of
  0.65 m around the wound: a 45° change of viewing direction is a 0.5 m move).

The alternatives stay selectable (``"gaussian"``: exp(−(d/d0)²), ``"exp_growth"``: e^{2d}) so the
evaluation harness can compare them on the phantoms.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Callable, Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import Field

from woundscan.core.config import StrictModel
from woundscan.nbv.types import ViewHypothesis
from woundscan.nbv.visibility import VisibilityConfig, visible_fraction, visible_mask


class ScoringConfig(StrictModel):
    """Weights of the hypothesis score (defaults from seed 001)."""

    alpha: float = Field(0.8, ge=0.0, le=1000.0, description="weight of Nv, the visible frontier + DPlane edge points")
    beta: float = Field(100.0, ge=0.0, le=100000.0, description="weight of the distance term f(d)")
    gamma: float = Field(0.2, ge=0.0, le=1000.0, description="weight of Nh, the hypothesis size")
    distance_term: Literal["exp_decay", "gaussian", "exp_growth"] = Field(
        "exp_decay", description="f(d): exp(-d/d0) | exp(-(d/d0)^2) | exp(2d) (see module docstring)")
    distance_scale_m: float = Field(0.5, gt=0.0, le=10.0, description="d0 of the decaying distance terms")
    projector_roll_samples: int = Field(2, ge=0, le=36,
                                        description="Nv is the expected count over this many rolls about the optical "
                                                    "axis (the IK picks the roll, the roll puts the projector — and "
                                                    "its shadows — on one side); 0 = the hypothesis' own roll")
    max_exact_hypotheses: int = Field(16, ge=0, le=10000,
                                      description="at most this many hypotheses (the best by an occlusion-free upper "
                                                  "bound) get the full visibility test; the others keep the bound and "
                                                  "rank after them (0 = test all)")
    max_target_points: int = Field(8000, ge=100, le=10_000_000,
                                   description="visibility is evaluated on at most this many target points "
                                       "(fixed-seed subsample; Nv is scaled back to the full count)")


def distance_term(d_m: float, config: ScoringConfig | None = None) -> float:
    cfg = config or ScoringConfig()
    d = max(float(d_m), 0.0)
    if cfg.distance_term == "exp_decay":
        return math.exp(-d / cfg.distance_scale_m)
    if cfg.distance_term == "gaussian":
        return math.exp(-((d / cfg.distance_scale_m) ** 2))
    return math.exp(2.0 * d)


def hypothesis_score(visible: float, size: float, d_m: float, config: ScoringConfig | None = None) -> float:
    cfg = config or ScoringConfig()
    return cfg.alpha * float(visible) + cfg.beta * distance_term(d_m, cfg) + cfg.gamma * float(size)


@lru_cache(maxsize=16)
def _subsample(n: int, k: int, seed: int) -> NDArray[np.int64]:
    a = np.sort(np.random.default_rng(seed).choice(n, k, replace=False))
    a.flags.writeable = False
    return a


def target_subsample(n: int, k: int, seed: int) -> NDArray[np.int64]:
    """The fixed-seed subsample (sorted indices) of ``k`` out of ``n`` targets that visibility is
    evaluated on. Cached: the planner scores its hypotheses and then hundreds of stand-in poses
    against the same targets in one iteration, and drawing the sample is a permutation of ``n``."""
    if k >= n:
        return np.arange(n)
    return _subsample(int(n), int(k), int(seed))


GainFilter = Callable[[NDArray[np.float64], NDArray[np.int64]], NDArray[np.bool_]]


@dataclass(frozen=True)
class ScoringTargets:
    """The targets as ``score_hypotheses`` evaluates them: the fixed-seed subsample (``sel``, indices
    into the full arrays) of points, normals and weights, and the factor that scales a subsample
    count back to the full one. ``prepare_targets`` builds it once per planning iteration — the
    planner scores its hypotheses and then up to hundreds of stand-in poses against the same targets."""

    points: NDArray[np.float64]
    normals: NDArray[np.float64]
    weights: NDArray[np.float64]
    sel: NDArray[np.int64]
    scale: float


def prepare_targets(targets: NDArray, target_normals: NDArray, config: ScoringConfig | None = None,
                    seed: int = 0, weights: NDArray | None = None) -> ScoringTargets:
    """The subsampled targets of ``score_hypotheses`` (see ``ScoringTargets``)."""
    cfg = config or ScoringConfig()
    t = np.asarray(targets, dtype=np.float64).reshape(-1, 3)
    tn = np.asarray(target_normals, dtype=np.float64).reshape(-1, 3)
    w = np.ones(len(t)) if weights is None else np.asarray(weights, dtype=np.float64).reshape(-1)
    if len(w) != len(t):
        raise ValueError(f"score_hypotheses: {len(w)} weights for {len(t)} targets")
    scale = 1.0
    sel = np.arange(len(t))
    if len(t) > cfg.max_target_points:
        sel = target_subsample(len(t), cfg.max_target_points, seed)
        scale = float(w.sum() / w[sel].sum())
        t, tn, w = t[sel], tn[sel], w[sel]
    return ScoringTargets(t, tn, w, sel, scale)


def score_hypotheses(hypotheses: list[ViewHypothesis], targets: NDArray, target_normals: NDArray,
                     occluders: NDArray | None, previous_position: NDArray | None,
                     config: ScoringConfig | None = None, visibility: VisibilityConfig | None = None,
                     seed: int = 0, weights: NDArray | None = None,
                     gain_filter: GainFilter | None = None,
                     prepared: ScoringTargets | None = None) -> list[ViewHypothesis]:
    """Set ``visible`` and ``score`` on every hypothesis; return them best first (stable for ties).

    ``weights`` (one per target, default 1) lets a target stand for several points (an open DPlane
    cell stands for the model points that would fill it). ``gain_filter(T_base_scanner, idx)``
    (optional) says which of the targets ``idx`` a view from that pose would actually learn
    something about (e.g. not from the direction they were already seen from); only visible
    targets it accepts count towards Nv. ``previous_position`` None (no view yet) makes d = 0 for
    all, i.e. the distance term neutral. ``prepared`` (``prepare_targets`` of the same targets,
    normals, weights, config and seed) saves subsampling them again on every call.
    """
    cfg = config or ScoringConfig()
    vis = visibility or VisibilityConfig()
    pt = prepared if prepared is not None else prepare_targets(targets, target_normals, cfg, seed, weights)
    t, tn, w, sel, scale = pt.points, pt.normals, pt.weights, pt.sel, pt.scale
    prev = None if previous_position is None else np.asarray(previous_position, dtype=np.float64)

    def nv_of(h: ViewHypothesis, occ: NDArray | None, rolls: int) -> float:
        if not len(t):
            return 0.0
        if rolls > 0:
            f = visible_fraction(h.T_base_scanner, t, tn, occ, vis, roll_samples=rolls)
        else:
            f = visible_mask(h.T_base_scanner, t, tn, occ, vis).astype(np.float64)
        if gain_filter is not None:
            # only visible targets can count: ask the filter about those alone
            nz = np.flatnonzero(f)
            if len(nz):
                f[nz] *= gain_filter(h.T_base_scanner, sel[nz])
        return float(w @ f) * scale

    def finish(h: ViewHypothesis, nv: float) -> None:
        h.visible = int(round(nv))
        d = 0.0 if prev is None else float(np.linalg.norm(h.T_base_scanner[:3, 3] - prev))
        h.score = hypothesis_score(h.visible, h.size, d, cfg)

    exact = list(hypotheses)
    rest: list[ViewHypothesis] = []
    if cfg.max_exact_hypotheses and len(hypotheses) > cfg.max_exact_hypotheses and occluders is not None:
        # Occlusion is what costs (a z-buffer of the model per eye). Without it the count is an upper
        # bound: score exactly only the most promising, the rest keep their bound and rank after.
        for h in hypotheses:
            finish(h, nv_of(h, None, 0))
        order = sorted(hypotheses, key=lambda h: -h.score)
        exact, rest = order[: cfg.max_exact_hypotheses], order[cfg.max_exact_hypotheses:]
    for h in exact:
        finish(h, nv_of(h, occluders, cfg.projector_roll_samples))
    if rest:
        return sorted(exact, key=lambda h: -h.score) + rest
    return sorted(hypotheses, key=lambda h: -h.score)
