"""Hypothesis score (seed 001, section 5): ``h = α·Nv + β·f(d) + γ·Nh``.

* ``Nv`` — frontier points plus edge points of live DPlanes that the scanner would measure from
  the hypothesis (``nbv.visibility.visible_mask``: frustum, range, incidence, projector shadow and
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
from typing import Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import Field

from acquisition.config import StrictModel
from nbv.types import ViewHypothesis
from nbv.visibility import VisibilityConfig, visible_mask


class ScoringConfig(StrictModel):
    """Weights of the hypothesis score (defaults from seed 001)."""

    alpha: float = Field(0.8, ge=0.0, le=1000.0, description="weight of Nv, the visible frontier + DPlane edge points")
    beta: float = Field(100.0, ge=0.0, le=100000.0, description="weight of the distance term f(d)")
    gamma: float = Field(0.2, ge=0.0, le=1000.0, description="weight of Nh, the hypothesis size")
    distance_term: Literal["exp_decay", "gaussian", "exp_growth"] = Field(
        "exp_decay", description="f(d): exp(-d/d0) | exp(-(d/d0)^2) | exp(2d) (see module docstring)")
    distance_scale_m: float = Field(0.5, gt=0.0, le=10.0, description="d0 of the decaying distance terms")
    max_target_points: int = Field(20000, ge=100, le=10_000_000,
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


def score_hypotheses(hypotheses: list[ViewHypothesis], targets: NDArray, target_normals: NDArray,
                     occluders: NDArray | None, previous_position: NDArray | None,
                     config: ScoringConfig | None = None, visibility: VisibilityConfig | None = None,
                     seed: int = 0) -> list[ViewHypothesis]:
    """Set ``visible`` and ``score`` on every hypothesis; return them best first (stable for ties).

    ``previous_position`` None (no view yet) makes d = 0 for all, i.e. the distance term neutral.
    """
    cfg = config or ScoringConfig()
    vis = visibility or VisibilityConfig()
    t = np.asarray(targets, dtype=np.float64).reshape(-1, 3)
    tn = np.asarray(target_normals, dtype=np.float64).reshape(-1, 3)
    scale = 1.0
    if len(t) > cfg.max_target_points:
        rng = np.random.default_rng(seed)
        sel = np.sort(rng.choice(len(t), cfg.max_target_points, replace=False))
        scale = len(t) / cfg.max_target_points
        t, tn = t[sel], tn[sel]
    prev = None if previous_position is None else np.asarray(previous_position, dtype=np.float64)
    for h in hypotheses:
        nv = int(visible_mask(h.T_base_scanner, t, tn, occluders, vis).sum()) if len(t) else 0
        h.visible = int(round(nv * scale))
        d = 0.0 if prev is None else float(np.linalg.norm(h.T_base_scanner[:3, 3] - prev))
        h.score = hypothesis_score(h.visible, h.size, d, cfg)
    return sorted(hypotheses, key=lambda h: -h.score)
