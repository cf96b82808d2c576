"""Types shared by the NBV modules. Base frame, metres, unless a name says otherwise."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum
from typing import Protocol

import numpy as np
from numpy.typing import NDArray


class PointClass(IntEnum):
    """Seed 001 section 5: every model point inside the volume of interest gets one of these."""

    CORE = 0  # dense neighbourhood
    FRONTIER = 1  # on the border between core and outlier points
    OUTLIER = 2  # sparse neighbourhood
    EDGE = 3  # at a depth discontinuity in some view's 3×3 image neighbourhood


@dataclass(frozen=True)
class Box:
    """Axis-aligned box in the base frame (the volume of interest)."""

    lo: NDArray[np.float64]
    hi: NDArray[np.float64]

    def contains(self, p: NDArray[np.float64]) -> NDArray[np.bool_]:
        p = np.asarray(p)
        lo, hi = np.asarray(self.lo), np.asarray(self.hi)
        if p.ndim == 2 and p.shape[1] == 3 and lo.shape == (3,) and hi.shape == (3,):
            # column by column: the same comparisons without N×3 temporaries (the model and the
            # planner crop 10⁵-10⁶ points per iteration)
            m = p[:, 0] >= lo[0]
            for k in range(3):
                if k:
                    m &= p[:, k] >= lo[k]
                m &= p[:, k] <= hi[k]
            return m
        return np.all((p >= lo) & (p <= hi), axis=-1)

    def inflated(self, margin_m: float) -> "Box":
        return Box(np.asarray(self.lo) - margin_m, np.asarray(self.hi) + margin_m)

    @property
    def center(self) -> NDArray[np.float64]:
        return (np.asarray(self.lo) + np.asarray(self.hi)) / 2


@dataclass
class ViewData:
    """One acquired view as the NBV engine sees it (already converted from ``ScanFrame``).

    ``points``/``normals`` are N×3 in the *scanner* frame (valid pixels only, row-major);
    ``pixels`` N×2 int (row, col) of each point in the scan grid of shape ``grid_shape``;
    ``edge`` N bool, depth discontinuity in the 3×3 neighbourhood (computed by woundscan.nbv.classify);
    ``T_base_scanner_prior`` the pose from measured joints + nominal calibration.
    """

    index: int
    points: NDArray[np.float32]
    normals: NDArray[np.float32]
    pixels: NDArray[np.int32]
    grid_shape: tuple[int, int]
    T_base_scanner_prior: NDArray[np.float64]
    colors: NDArray[np.float32] | None = None  # N×3 in 0..1, if colour was projected onto the scan
    labels: NDArray[np.int32] | None = None  # N, wound mask / tissue label projected onto the scan
    edge: NDArray[np.bool_] | None = None
    timestamp: float = 0.0
    # registered pose, set by ReconstructionModel on the views it accepted (None until then)
    T_base_scanner: NDArray[np.float64] | None = None


@dataclass
class EdgePoints:
    """Model points classified EDGE, with where each was seen (seed 001: DPlanes are clustered in
    image coordinates of the view that saw the discontinuity).

    ``points``/``normals`` N×3 base frame; ``view_index`` N int, the ``ViewData.index`` of the view
    the point came from; ``pixels`` N×2 int (row, col) in that view's scan grid.
    """

    points: NDArray[np.float64]
    normals: NDArray[np.float64]
    view_index: NDArray[np.int32]
    pixels: NDArray[np.int32]

    def __len__(self) -> int:
        return int(np.asarray(self.points).shape[0])


@dataclass
class RegistrationResult:
    """Outcome of registering one view. ``T_base_scanner`` is the corrected pose when accepted."""

    view_index: int
    accepted: bool
    T_base_scanner: NDArray[np.float64]
    fitness: float
    inlier_rmse_m: float
    correction_translation_m: float  # |prior → registered| translation
    correction_rotation_rad: float
    used_global: bool = False  # RANSAC+FPFH was needed because the prior failed the fitness check
    reason: str = ""  # why it was rejected, or "" when accepted
    time_s: float = 0.0


@dataclass
class ViewHypothesis:
    """A candidate scanner pose. ``T_base_scanner`` optical frame, looking at ``target``."""

    T_base_scanner: NDArray[np.float64]
    target: NDArray[np.float64]
    kind: str  # "frontier" | "grazing" | "step" | "dplane" | "spherical" | "initial" | "baseline"
    size: int = 0  # Nh: frontier points in the cluster or edge points in the DPlane
    visible: int = 0  # Nv
    score: float = 0.0
    source_id: int = -1  # cluster / DPlane id
    q: NDArray[np.float64] | None = None  # joint solution once reachability has found one


class ViewReachability(Protocol):
    """What the planner needs from the robot: can the scanner be put at this pose, collision-free?

    Implemented over the Gen3 kinematic model by the acquisition wiring; nbv tests use a fake.
    """

    def solve(self, T_base_scanner: NDArray[np.float64], q_seed: NDArray[np.float64] | None = None
              ) -> NDArray[np.float64] | None:
        """Joint positions that put the scanner's optical axis at the pose (roll about the axis free), or None."""
        ...


@dataclass
class StopDecision:
    stop: bool
    reason: str = ""  # "no_hypotheses" | "none_reachable" | "all_too_similar" | "view_budget" | "time_budget"


@dataclass
class PlanResult:
    """One NBV iteration's answer: the next view (or a stop) plus what the planner considered."""

    next_view: ViewHypothesis | None
    stop: StopDecision
    hypotheses: list[ViewHypothesis] = field(default_factory=list)
    timings_s: dict[str, float] = field(default_factory=dict)
