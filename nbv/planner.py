"""The next-best-view planner (seed 001, section 5): classify → hypotheses → score → reachability.

``NbvPlanner.initial_view`` gives the first recording pose (perpendicular to the skin at the best
standoff, with the spherical fallback when that pose is unreachable). ``NbvPlanner.plan`` runs one
iteration on the current reconstruction and returns the next view or a stop decision:

* ``view_budget`` — the configured number of views has been issued;
* ``time_budget`` — the scan has run longer than the configured time;
* ``no_hypotheses`` — no frontier or live-DPlane hypothesis sees at least ``min_visible_points``
  target points (seed: "no recording hypotheses are generated");
* ``all_too_similar`` — every hypothesis (and its spherical alternatives) is near a previous view;
* ``none_reachable`` — every remaining hypothesis and all its alternatives are unreachable.

The planner remembers every view it issued (also ones that were not accepted into the model), so
a view whose scan failed to register is not proposed again.
"""

from __future__ import annotations

import time
from typing import Protocol

import numpy as np
from numpy.typing import NDArray
from pydantic import Field

from acquisition.config import StrictModel
from nbv.hypotheses import DPlaneSet, HypothesisConfig, cover_mask, frontier_hypotheses, view_pose
from nbv.reachability import ReachabilityChecker, ReachabilityConfig, SelectionStats
from nbv.scoring import ScoringConfig, score_hypotheses
from nbv.types import Box, EdgePoints, PlanResult, PointClass, StopDecision, ViewData, ViewHypothesis, ViewReachability
from nbv.visibility import VisibilityConfig


class PlannerModel(Protocol):
    """What the planner reads from the reconstruction (``nbv.model.ReconstructionModel``)."""

    points: NDArray
    normals: NDArray
    classes: NDArray
    views: list[ViewData]
    voi: Box

    def classify(self) -> object: ...

    def edge_points(self) -> EdgePoints: ...


class PlannerConfig(StrictModel):
    """NBV planner settings: its stages and the stop rules."""

    hypotheses: HypothesisConfig = HypothesisConfig()
    visibility: VisibilityConfig = VisibilityConfig()
    scoring: ScoringConfig = ScoringConfig()
    reachability: ReachabilityConfig = ReachabilityConfig()
    max_views: int = Field(12, ge=1, le=200, description="view budget: stop after this many issued views")
    time_budget_s: float = Field(900.0, gt=0.0, le=86400.0, description="stop planning once the scan ran this long")
    min_visible_points: int = Field(15, ge=0, le=1_000_000,
                                    description="a hypothesis must see at least this many target points to be useful")
    occluder_voxel_m: float = Field(0.001, ge=0.0, le=0.02,
                                    description="the model is thinned to one point per voxel this size for the z-buffer "
                                        "(0 = use every point)")
    voi_margin_m: float = Field(0.005, ge=0.0, le=0.2,
                                description="frontier/edge points this far outside the volume of interest still count")
    use_frontier: bool = Field(True, description="generate frontier hypotheses")
    use_dplanes: bool = Field(True, description="generate DPlane hypotheses")


def view_T(view: ViewData) -> NDArray[np.float64]:
    """The registered pose of an accepted view (the prior until registration sets ``T_base_scanner``)."""
    T = getattr(view, "T_base_scanner", None)
    return np.asarray(T if T is not None else view.T_base_scanner_prior, dtype=np.float64)


def thin_points(points: NDArray, voxel_m: float) -> NDArray[np.float64]:
    """One point per occupied voxel (Open3D voxel grid), for occlusion tests."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if voxel_m <= 0 or len(p) == 0:
        return p
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
    return np.asarray(pcd.voxel_down_sample(voxel_m).points)


class NbvPlanner:
    """One scan's planner. ``reachability`` is the robot (``ViewIK``) or a fake in tests."""

    def __init__(self, config: PlannerConfig | None = None, reachability: ViewReachability | None = None) -> None:
        if reachability is None:
            raise ValueError("NbvPlanner: a ViewReachability (view IK) is required")
        self.config = config or PlannerConfig()
        self.reachability = reachability
        self.checker = ReachabilityChecker(reachability, self.config.reachability)
        self.dplanes = DPlaneSet(self.config.hypotheses)
        self.issued: list[ViewHypothesis] = []
        self.iterations = 0
        self.last_stats = SelectionStats()  # reachability bookkeeping of the latest iteration

    # ------------------------------------------------------------------ helpers
    def _stop(self, reason: str, timings: dict[str, float], hyps: list[ViewHypothesis] | None = None) -> PlanResult:
        return PlanResult(None, StopDecision(True, reason), hyps or [], timings)

    def _issue(self, hyp: ViewHypothesis) -> ViewHypothesis:
        self.issued.append(hyp)
        return hyp

    def _last_q(self, q_current: NDArray | None) -> NDArray | None:
        if q_current is not None:
            return np.asarray(q_current, dtype=np.float64)
        for h in reversed(self.issued):
            if h.q is not None:
                return h.q
        return None

    # ------------------------------------------------------------------ initial view
    def initial_view(self, wound_center: NDArray, wound_normal: NDArray, q_seed: NDArray | None = None
                     ) -> PlanResult:
        """Perpendicular to the skin at the best standoff, or the closest reachable spherical alternative."""
        t0 = time.perf_counter()
        c = np.asarray(wound_center, dtype=np.float64)
        n = np.asarray(wound_normal, dtype=np.float64)
        if not (np.all(np.isfinite(c)) and np.all(np.isfinite(n)) and np.linalg.norm(n) > 1e-9):
            raise ValueError("initial_view: wound centre and normal must be finite, normal non-zero")
        hyp = ViewHypothesis(view_pose(c, n, self.config.hypotheses.standoff_m), c.copy(), "initial")
        stats = SelectionStats()
        chosen, status = self.checker.resolve(hyp, [], q_seed, stats)
        timings = {"reachability": time.perf_counter() - t0}
        timings["total"] = timings["reachability"]
        if chosen is None:
            return self._stop("none_reachable", timings, [hyp])
        return PlanResult(self._issue(chosen), StopDecision(False, ""), [hyp], timings)

    # ------------------------------------------------------------------ one iteration
    def plan(self, model: PlannerModel, elapsed_s: float = 0.0, q_current: NDArray | None = None) -> PlanResult:
        cfg = self.config
        timings: dict[str, float] = {}
        t_start = time.perf_counter()
        self.iterations += 1
        if len(self.issued) >= cfg.max_views or len(model.views) >= cfg.max_views:
            return self._stop("view_budget", timings)
        if elapsed_s >= cfg.time_budget_s:
            return self._stop("time_budget", timings)

        t = time.perf_counter()
        model.classify()
        timings["classify"] = time.perf_counter() - t

        pts = np.asarray(model.points, dtype=np.float64).reshape(-1, 3)
        nrm = np.asarray(model.normals, dtype=np.float64).reshape(-1, 3)
        cls = np.asarray(model.classes)
        voi = model.voi.inflated(cfg.voi_margin_m)
        in_voi = voi.contains(pts) if len(pts) else np.zeros(0, dtype=bool)

        t = time.perf_counter()
        front = in_voi & (cls == PointClass.FRONTIER)
        hyps: list[ViewHypothesis] = []
        if cfg.use_frontier:
            hyps += frontier_hypotheses(pts[front], nrm[front], cfg.hypotheses)
        timings["frontier"] = time.perf_counter() - t

        t = time.perf_counter()
        edges = model.edge_points() if cfg.use_dplanes else None
        edge_targets = np.zeros((0, 3)), np.zeros((0, 3))
        if edges is not None and len(edges):
            e_in = voi.contains(np.asarray(edges.points))
            edges = EdgePoints(np.asarray(edges.points)[e_in], np.asarray(edges.normals)[e_in],
                               np.asarray(edges.view_index)[e_in], np.asarray(edges.pixels)[e_in])
            cams = {int(v.index): view_T(v)[:3, 3] for v in model.views}
            self.dplanes.update(edges, pts[in_voi & cover_mask(cls)], cams)
            hyps += self.dplanes.hypotheses()
            live = self.dplanes.edge_mask(edges)
            edge_targets = np.asarray(edges.points)[live], np.asarray(edges.normals)[live]
        timings["dplanes"] = time.perf_counter() - t

        if not hyps:
            timings["total"] = time.perf_counter() - t_start
            return self._stop("no_hypotheses", timings)

        t = time.perf_counter()
        targets = np.vstack([pts[front], edge_targets[0]])
        target_normals = np.vstack([nrm[front], edge_targets[1]])
        occluders = thin_points(pts, cfg.occluder_voxel_m)
        prev = view_T(model.views[-1])[:3, 3] if model.views else (
            self.issued[-1].T_base_scanner[:3, 3] if self.issued else None)
        ranked = score_hypotheses(hyps, targets, target_normals, occluders, prev, cfg.scoring, cfg.visibility,
                                  seed=cfg.hypotheses.seed)
        useful = [h for h in ranked if h.visible >= cfg.min_visible_points]
        timings["scoring"] = time.perf_counter() - t
        if not useful:
            timings["total"] = time.perf_counter() - t_start
            return self._stop("no_hypotheses", timings, ranked)

        t = time.perf_counter()
        previous = [view_T(v) for v in model.views] + [h.T_base_scanner for h in self.issued]
        chosen, stop, stats = self.checker.select(useful, previous, self._last_q(q_current))
        timings["reachability"] = time.perf_counter() - t
        timings["total"] = time.perf_counter() - t_start
        self.last_stats = stats
        if chosen is None:
            return PlanResult(None, stop, ranked, timings)
        return PlanResult(self._issue(chosen), stop, ranked, timings)


__all__ = ["NbvPlanner", "PlannerConfig", "PlannerModel", "view_T", "thin_points"]
