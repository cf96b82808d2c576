"""The next-best-view planner (seed 001, section 5): classify → hypotheses → score → reachability.

``NbvPlanner.initial_view`` gives the first recording pose (perpendicular to the skin at the best
standoff, with the spherical fallback when that pose is unreachable). ``NbvPlanner.plan`` runs one
iteration on the current reconstruction and returns the next view or a stop decision:

* ``view_budget`` — the configured number of views has been taken (issued and not refused);
* ``time_budget`` — the scan has run longer than the configured time;
* ``no_hypotheses`` — no hypothesis (or reachable stand-in) is predicted to see enough: at least
  ``min_visible_points`` and ``min_gain_fraction`` of the model (seed: "no recording hypotheses
  are generated");
* ``all_too_similar`` — every hypothesis (and its spherical alternatives) is near a previous view;
* ``none_reachable`` — every remaining hypothesis and all its alternatives are unreachable;
* not a stop: with ``anchor_min_views`` > 0, a scan whose placement is not verified yet (the in-scan
  hand-eye estimate is wanted and not applied) takes a new reachable view that spreads the views'
  orientations most (what the estimate needs) instead of stopping, until it has that many views
  (reason ``placement_unverified`` on the plan);
* ``saturated`` — only with ``saturation_growth_fraction`` > 0 (off by default; not a seed rule,
  and ``woundscan.acquisition.station.scan.COMPLETE_REASONS`` does not list it yet): the last views each grew the
  model by less than that share.

Three ways to count Nv (``nv_mode``):

* ``"surface"`` (default) — the predicted missing surface a view would measure (``woundscan.nbv.surface_gain``):
  the model triangulated as a height field over the wound plane, its hole-bridging triangles
  sampled where no model point lies within 1 mm, each sample tested against the camera and the
  projector (frustum, range, incidence, ray through the predicted surface); the candidates are the
  ``cap_directions`` views of the wound centre (100 directions × ``cap_standoffs_m`` when 0), the
  best-scoring reachable one is taken; the stop threshold is ``surface.min_gain_fraction``. It
  needs no point classes, frontier clusters or DPlanes. Why it is the default: nbv-eval, seeds 0-2,
  aligned coverage of the reachable-visible surface at the seed's view counts, 'gain' → 'surface':
  the ``nv_mode`` field says what was measured.
* ``"seed"`` — seed 001 literally: frontier points plus the edge points of live DPlanes visible
  from the pose; the first reachable hypothesis in score order is taken.
* ``"gain"`` — what the view is predicted to *add*: frontier points; the still-open
  cells of live DPlanes (the hidden region behind a depth jump, each weighing the points that
  would fill it) seen from in front of the plane; and *grazing* points — model points every view
  so far met at more than ``grazing_rad`` from their normal (sample density falls with cos θ, so a
  steep wall the first view skimmed is under-sampled although dense in voxels), which also make
  their own clustered hypotheses like frontier points; and *step* points (``step_radius_m``, off by
  default until it is cheaper and keeps the seed's view counts, see the field) — a wall only a few millimetres high (a punched-out ulcer) gets the device's normals
  smoothed across rim and floor, so the grazing test thinks it was seen head-on: instead, a rim point
  whose steepest drop to a neighbour crosses an unsampled gap stands for a wall facing that way
  (``step_targets``), open until a view met that wall within ``grazing_rad``; they count like
  grazing points and make their own (smaller) clusters, looked at from 30° off the rim's normal
  towards the wall. A target only counts for a view that looks
  at it at least ``novelty_rad`` away from every earlier view direction (the same look does not fill
  a hole twice), visibility is the expectation over the roll about the axis the IK will choose
  (it puts the projector, hence the shadows, on one side), stand-in poses must themselves see
  enough, and the best of the first ``rescore_top_k`` reachable candidates is taken. Besides the
  frontier, grazing, step and DPlane hypotheses, ``cap_directions`` views of the wound centre from a
  fixed cap of directions and standoffs (the reachable ones, found once) compete on the same score. The
  evaluation harness (``woundscan nbv-eval --nv-mode seed|gain``) measures both.

The planner remembers every view it issued (also ones that were not accepted into the model), so
a view whose scan failed to register is not proposed again. A view the station could not move to
(the safety gate refused the trajectory: nothing was scanned) is reported with ``view_refused``:
it stays remembered, so it is not proposed again, but it does not count against ``max_views``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np
from numpy.typing import NDArray
from pydantic import Field
from scipy.spatial import cKDTree
from threadpoolctl import threadpool_limits

from woundscan.core.config import StrictModel
from woundscan.nbv.baselines import dense_view_samples, reachable_views
from woundscan.nbv.hypotheses import DPlaneSet, HypothesisConfig, cover_mask, frontier_hypotheses, view_pose
from woundscan.nbv.reachability import (ReachabilityChecker, ReachabilityConfig, SelectionStats, spherical_alternatives,
                              too_similar)
from woundscan.nbv.registration import rotation_conditioning_deg
from woundscan.nbv.scoring import ScoringConfig, hypothesis_score, prepare_targets, score_hypotheses
from woundscan.nbv.surface_gain import SurfaceGain, SurfaceGainConfig, predicted_gaps
from woundscan.nbv.types import Box, EdgePoints, PlanResult, PointClass, StopDecision, ViewData, ViewHypothesis, ViewReachability
from woundscan.nbv.visibility import VisibilityConfig, row_norms, visible_mask


class PlannerModel(Protocol):
    """What the planner reads from the reconstruction (``woundscan.nbv.model.ReconstructionModel``)."""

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
    surface: SurfaceGainConfig = SurfaceGainConfig()
    scoring: ScoringConfig = ScoringConfig()
    reachability: ReachabilityConfig = ReachabilityConfig()
    max_views: int = Field(12, ge=1, le=200, description="view budget: stop after this many views taken (issued, not refused)")
    time_budget_s: float = Field(900.0, gt=0.0, le=86400.0, description="stop planning once the scan ran this long")
    min_visible_points: int = Field(15, ge=0, le=1_000_000,
                                    description="a hypothesis must see at least this many target points to be useful")
    occluder_voxel_m: float = Field(0.002, ge=0.0, le=0.02,
                                    description="the model is thinned to one point per voxel this size for the z-buffer "
                                        "(0 = use every point)")
    occluder_margin_m: float = Field(0.15, ge=0.0, le=2.0,
                                     description="model points farther than this from the box around all targets "
                                                 "are not used as occluders (0 = use all); at the PhoXi's viewing "
                                                 "angles a surface that far away would have to tower over the wound")
    voi_margin_m: float = Field(0.005, ge=0.0, le=0.2,
                                description="frontier/edge points this far outside the volume of interest still count")
    nv_mode: Literal["gain", "seed", "surface"] = Field(
        "surface", description="what a view's Nv counts: 'surface' (the predicted missing surface), 'gain' or 'seed' (seed 001 literally)")
    min_gain_fraction: float = Field(0.01, ge=0.0, le=1.0,
                                     description="stop when no reachable view is predicted to add this share of the model's points")
    rescore_top_k: int = Field(4, ge=1, le=50,
                               description="resolve this many hypotheses to reachable poses and take the best "
                                           "scoring one (1 = the seed's first reachable)")
    novelty_rad: float = Field(math.radians(20.0), ge=0.0, le=math.pi,
                               description="gain rule: a target counts only for views looking at it from at least "
                                           "this far from every earlier view direction")
    grazing_rad: float = Field(math.radians(60.0), gt=0.0, le=math.pi / 2,
                               description="gain rule: model points never seen closer to their normal than this are "
                                           "'grazing' (under-sampled: sample density falls with cos θ); they make "
                                           "hypotheses and count for views that see them within this angle "
                                           "(π/2 disables)")
    gap_view_rad: float = Field(math.radians(30.0), gt=0.0, le=math.pi / 2,
                                description="gain rule: an open DPlane cell counts only for views within this angle of its normal, rad")
    gap_depth_m: float = Field(0.0, ge=0.0, le=0.05,
                               description="gain rule: how far behind its plane an open DPlane cell is tested for visibility, m (0 = on the plane)")
    model_point_spacing_m: float = Field(0.001, gt=0.0, le=0.01,
                                         description="model sampling; an open DPlane cell weighs (cell/spacing)² points")
    travel_gain_tolerance: float = Field(
        0.0, ge=0.0, le=0.9,
        description="candidates predicted to add at least (1 − this) of the best gain compete on joint travel (0 = best score wins)")
    saturation_growth_fraction: float = Field(
        0.0, ge=0.0, le=0.5,
        description="not a seed rule (0 = off): stop ('saturated') once each of the last saturation_views "
                    "views grew the model in the VOI by less than this share")
    saturation_views: int = Field(1, ge=1, le=10)
    step_radius_m: float = Field(
        0.0, ge=0.0, le=0.02,
        description="gain rule: pair radius of the 'step' targets on steep walls, m (0 = off)")
    step_min_drop_m: float = Field(0.001, gt=0.0, le=0.05,
                                   description="step targets: smallest drop between the two points (above the "
                                               "scanner noise and the 1 mm model sampling)")
    step_min_slope_rad: float = Field(math.radians(30.0), gt=0.0, lt=math.pi / 2,
                                      description="step targets: the chord between the points is at least this "
                                                  "steep against the upper point's surface")
    step_gap_m: float = Field(0.00075, gt=0.0, le=0.01,
                              description="step targets: no model point within this of the chord's midpoint (the "
                                          "surface between the points was not sampled; a surface sampled at the "
                                          "1 mm model spacing has a point within ~0.71 mm of everywhere on it, a "
                                          "smooth bowl's chord sags < 0.1 mm)")
    step_wall_rad: float = Field(math.radians(80.0), gt=0.0, le=math.pi / 2,
                                 description="step targets: the hidden wall is taken at least this steep (it was "
                                             "too steep to sample, so steeper than the chord)")
    step_voxel_m: float = Field(0.0, ge=0.0, le=0.01,
                                description="step targets: pairs are formed between one model point per voxel "
                                            "this size (0 = every point; see woundscan.nbv.planner.step_targets). 2 mm, "
                                            "one vinnie-neuropathic run: c1/RV after 4 views 96.5 → 90.1 % (a "
                                            "2.4 mm wall's rim and floor points thin out of the pairs), so off")
    step_points_per_cluster: int = Field(
        10, ge=1, le=100000,
        description="step hypotheses: one cluster per this many step targets (one per rim point). A wall "
                    "ring around a pit needs a view per side (each sees the wall facing it), and the rim of "
                    "a 15 mm ulcer is only ~45 points at the 1 mm model spacing, far fewer than a frontier "
                    "cluster's 150")
    step_view_rad: float = Field(math.radians(30.0), ge=0.0, le=math.pi / 2,
                                 description="step hypotheses look at the wall from its upper point's normal "
                                             "turned this far towards the wall normal (a vertical wall seen "
                                             "along its own normal would be looked at across the pit, through "
                                             "the opposite rim)")
    anchor_min_views: int = Field(
        4, ge=0, le=50,
        description="while the model's base-frame placement is unverified, no stop for lack of gain before this many views (0 = off)")
    cap_directions: int = Field(
        0, ge=0, le=2000,
        description="views of the wound centre proposed from this many directions in a cap about the wound normal (0 = 100 in the surface rule, off in the gain rule)")
    cap_max_polar_rad: float = Field(math.radians(65.0), gt=0.0, le=math.pi / 2,
                                     description="cap half-angle of the cap_directions views")
    cap_standoffs_m: tuple[float, ...] = Field((0.50, 0.65, 0.80), min_length=1, max_length=10,
                                               description="standoffs of the cap_directions views (PhoXi "
                                                           "range 0.46-1.12 m)")
    use_frontier: bool = Field(True, description="generate frontier hypotheses")
    use_dplanes: bool = Field(True, description="generate DPlane hypotheses")


SURFACE_CAP_DIRECTIONS = 100  # surface mode's candidate directions when cap_directions is 0
SURFACE_KEEP = 4  # surface mode scores exactly until this many new poses beat every remaining bound
# issue 18.3, less travel: among reachable views whose predicted gain is within this fraction of the best
# one's, the one with the shortest joint move (the slowest joint's |dq| / speed limit) wins
TRAVEL_TIE_FRACTION = 0.05
TRAVEL_CANDIDATES = 3  # reachable views resolved (IK seeded from the current joints) to compare


def move_time_estimate_s(q_from: NDArray | None, q_to: NDArray | None,
                         velocity_rad_s: NDArray = np.array([0.728] * 4 + [1.2218] * 3)) -> float:
    """A move's time at the joint speed limits (the slowest joint's |dq| / v): for ranking, not planning."""
    if q_from is None or q_to is None:
        return 0.0
    return float(np.max(np.abs(np.asarray(q_to) - np.asarray(q_from)) / velocity_rad_s))


def least_travel(found: list[ViewHypothesis], q_from: NDArray | None,
                 tie_fraction: float = TRAVEL_TIE_FRACTION) -> ViewHypothesis:
    """``found`` in preference order: the first one, unless another of (nearly) equal predicted gain is
    reachable with a shorter move from ``q_from``."""
    best = found[0]
    if q_from is None or len(found) == 1:
        return best
    ties = [(i, h) for i, h in enumerate(found) if h.visible >= (1.0 - tie_fraction) * best.visible]
    return min(ties, key=lambda ih: (move_time_estimate_s(q_from, ih[1].q), ih[0]))[1]


def view_T(view: ViewData) -> NDArray[np.float64]:
    """The registered pose of an accepted view (the prior until registration sets ``T_base_scanner``)."""
    T = getattr(view, "T_base_scanner", None)
    return np.asarray(T if T is not None else view.T_base_scanner_prior, dtype=np.float64)


def thin_points(points: NDArray, voxel_m: float) -> NDArray[np.float32]:
    """One point per occupied voxel (Open3D voxel grid), float32, for occlusion tests."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if voxel_m <= 0 or len(p) == 0:
        return p.astype(np.float32)
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
    return np.asarray(pcd.voxel_down_sample(voxel_m).points, dtype=np.float32)


class NbvPlanner:
    """One scan's planner. ``reachability`` is the robot (``ViewIK``) or a fake in tests."""

    def __init__(self, config: PlannerConfig | None = None, reachability: ViewReachability | None = None) -> None:
        if reachability is None:
            raise ValueError("NbvPlanner: a ViewReachability (view IK) is required")
        self.config = config or PlannerConfig()
        self.reachability = reachability
        self.checker = ReachabilityChecker(reachability, self.config.reachability)
        self.dplanes = DPlaneSet(self.config.hypotheses)
        self._step_hcfg = self.config.hypotheses.model_copy(
            update={"frontier_points_per_cluster": self.config.step_points_per_cluster})
        self.issued: list[ViewHypothesis] = []
        self.refused = 0  # issued views the station never took (view_refused): not in the view budget
        self.iterations = 0
        self.last_stats = SelectionStats()  # reachability bookkeeping of the latest iteration
        self._model_sizes: dict[int, int] = {}  # model points in the VOI, by number of views in the model
        self._wound: tuple[NDArray, NDArray] | None = None  # initial_view's centre and normal
        self._cap: list[ViewHypothesis] | None = None  # the reachable cap_directions poses, once found
        self._tried: list[NDArray] = []  # surface mode: the gap samples each issued view was predicted to see

    # ------------------------------------------------------------------ helpers
    def _stop(self, reason: str, timings: dict[str, float], hyps: list[ViewHypothesis] | None = None) -> PlanResult:
        return PlanResult(None, StopDecision(True, reason), hyps or [], timings)

    def _issue(self, hyp: ViewHypothesis) -> ViewHypothesis:
        self.issued.append(hyp)
        return hyp

    def view_refused(self) -> None:
        """The last issued view was not taken (its move was refused, the arm did not move)."""
        if len(self.issued) - self.refused <= 0:
            raise ValueError("view_refused: no issued view left to refuse")
        self.refused += 1

    @property
    def views_taken(self) -> int:
        """Issued views that were not refused: what ``max_views`` counts."""
        return len(self.issued) - self.refused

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
        self._wound = (c.copy(), n / np.linalg.norm(n))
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
        """One NBV iteration on ``model`` (see the module docstring for the stop rules)."""
        # The planner's arithmetic is thousands of skinny (N×3)·(3×3) products: one BLAS thread does
        # them in well under a millisecond; OpenBLAS's worker threads, spinning against the
        # registration and the sensors on a 2-core station, made each of them 20-30× slower.
        with threadpool_limits(limits=1, user_api="blas"):
            return self._plan(model, elapsed_s, q_current)

    def _plan(self, model: PlannerModel, elapsed_s: float, q_current: NDArray | None) -> PlanResult:
        cfg = self.config
        timings: dict[str, float] = {}
        t_start = time.perf_counter()
        self.iterations += 1
        if self.views_taken >= cfg.max_views or len(model.views) >= cfg.max_views:
            return self._stop("view_budget", timings)
        if elapsed_s >= cfg.time_budget_s:
            return self._stop("time_budget", timings)

        if cfg.nv_mode == "surface":
            return self._plan_surface(model, q_current, timings, t_start)

        t = time.perf_counter()
        model.classify()
        timings["classify"] = time.perf_counter() - t

        pts = np.asarray(model.points, dtype=np.float64).reshape(-1, 3)
        nrm = np.asarray(model.normals, dtype=np.float64).reshape(-1, 3)
        cls = np.asarray(model.classes)
        voi = model.voi.inflated(cfg.voi_margin_m)
        in_voi = voi.contains(pts) if len(pts) else np.zeros(0, dtype=bool)
        if self._saturated(len(model.views), len(pts)):
            timings["total"] = time.perf_counter() - t_start
            return self._stop("saturated", timings)

        t = time.perf_counter()
        front = in_voi & (cls == PointClass.FRONTIER)
        hyps: list[ViewHypothesis] = []
        if cfg.use_frontier:
            hyps += frontier_hypotheses(pts[front], nrm[front], cfg.hypotheses)
        cams = np.array([view_T(v)[:3, 3] for v in model.views]).reshape(-1, 3)
        grazing = np.zeros(len(pts), dtype=bool)
        best_cos = np.ones(len(pts))
        if cfg.nv_mode == "gain" and cfg.grazing_rad < math.pi / 2 and len(cams):
            dense = in_voi & ((cls == PointClass.CORE) | (cls == PointClass.FRONTIER))
            cand = dense & ~front  # only these can be grazing: the incidence of the rest is never read
            best_cos[cand] = best_cos_incidence(pts[cand], nrm[cand], cams)
            grazing = cand & (best_cos < math.cos(cfg.grazing_rad))
            hyps += frontier_hypotheses(pts[grazing], nrm[grazing], cfg.hypotheses, kind="grazing")
        graze_w = 1.0 / np.maximum(best_cos[grazing], 0.15) if grazing.any() else np.zeros(0)
        graze_p, graze_n = pts[grazing], nrm[grazing]
        if cfg.nv_mode == "gain" and cfg.step_radius_m > 0 and len(cams):
            upper = in_voi & (cover_mask(cls) | (cls == PointClass.EDGE))
            st = step_targets(pts[upper], nrm[upper], cfg.step_radius_m, cfg.step_min_drop_m,
                              cfg.step_min_slope_rad, cfg.step_gap_m, cfg.step_wall_rad, cfg.step_view_rad,
                              cfg.model_point_spacing_m, cfg.step_voxel_m)
            open_ = best_cos_incidence(st.points, st.normals, cams) < math.cos(cfg.grazing_rad)
            if open_.any():
                hyps += frontier_hypotheses(st.points[open_], st.view_axes[open_], self._step_hcfg, kind="step")
                graze_p = np.vstack([graze_p, st.points[open_]])
                graze_n = np.vstack([graze_n, st.normals[open_]])
                graze_w = np.concatenate([graze_w, st.weights[open_]])
        timings["frontier"] = time.perf_counter() - t

        t = time.perf_counter()
        edges = model.edge_points() if cfg.use_dplanes else None
        edge_targets = np.zeros((0, 3)), np.zeros((0, 3))
        if edges is not None and len(edges):
            e_in = voi.contains(np.asarray(edges.points))
            edges = EdgePoints(np.asarray(edges.points)[e_in], np.asarray(edges.normals)[e_in],
                               np.asarray(edges.view_index)[e_in], np.asarray(edges.pixels)[e_in])
        if edges is not None:
            cam_by_view = {int(v.index): view_T(v)[:3, 3] for v in model.views}
            self.dplanes.update(edges, pts[in_voi & cover_mask(cls)], cam_by_view)
            hyps += self.dplanes.hypotheses()
            if len(edges):
                live = self.dplanes.edge_mask(edges)
                edge_targets = np.asarray(edges.points)[live], np.asarray(edges.normals)[live]
        timings["dplanes"] = time.perf_counter() - t

        if cfg.cap_directions > 0 and cfg.nv_mode == "gain":
            t = time.perf_counter()
            hyps += self._cap_hypotheses(q_current)
            timings["cap"] = time.perf_counter() - t

        if not hyps:
            if self._placement_unverified(model):
                return self._anchoring_plan(model, [], q_current, timings, t_start)
            timings["total"] = time.perf_counter() - t_start
            return self._stop("no_hypotheses", timings)

        t = time.perf_counter()
        # a point seen only at incidence θ stands for ~1/cos θ points' worth of under-sampled surface
        # (graze_w above); step targets weigh the wall they stand for
        targets, target_normals, weights, owner, kinds = self._targets(pts[front], nrm[front], edge_targets,
                                                                       graze_p, graze_n, graze_w)
        occluders = thin_points(pts, cfg.occluder_voxel_m)
        if len(targets) and len(occluders) and cfg.occluder_margin_m > 0:
            near = Box(targets.min(axis=0), targets.max(axis=0)).inflated(cfg.occluder_margin_m)
            occluders = occluders[near.contains(occluders)]
        prev = view_T(model.views[-1])[:3, 3] if model.views else (
            self.issued[-1].T_base_scanner[:3, 3] if self.issued else None)
        eyes = np.vstack([cams, np.array([h.T_base_scanner[:3, 3] for h in self.issued]).reshape(-1, 3)])
        gain = self._gain_filter(targets, target_normals, kinds, eyes) if cfg.nv_mode == "gain" else None
        # every score below is against the same targets: subsample them once
        prepared = prepare_targets(targets, target_normals, cfg.scoring, cfg.hypotheses.seed, weights)
        ranked = score_hypotheses(hyps, targets, target_normals, occluders, prev, cfg.scoring, cfg.visibility,
                                  seed=cfg.hypotheses.seed, weights=weights, gain_filter=gain, prepared=prepared)
        min_gain = max(cfg.min_visible_points, cfg.min_gain_fraction * int(in_voi.sum()))
        useful = [h for h in ranked if h.visible >= min_gain]
        timings["scoring"] = time.perf_counter() - t
        if not useful and cfg.nv_mode == "seed":
            if self._placement_unverified(model):
                return self._anchoring_plan(model, ranked, q_current, timings, t_start)
            timings["total"] = time.perf_counter() - t_start
            return self._stop("no_hypotheses", timings, ranked)

        t = time.perf_counter()
        previous = self._previous_poses(model)
        def bound_ok(h: ViewHypothesis) -> bool:
            # cheap, before the IK (and after the checker's memory of IK failures): a hypothesis' own
            # pose is scored already; a stand-in gets the occlusion-free count, which bounds the real
            # one. At 300k points on stage 4 it passed every stand-in the IK was asked about; moved
            # after the IK all the same, the dehisced scan stopped after 7 views (none_reachable,
            # 86.5 % of the reachable-visible surface instead of ~96 %): where it rejects, it keeps
            # the IK's per-iteration budget for poses worth taking.
            if h.kind != "spherical":
                return h.visible >= min_gain
            score_hypotheses([h], targets, target_normals, None, prev, cfg.scoring, cfg.visibility,
                             seed=cfg.hypotheses.seed, weights=weights, gain_filter=gain, prepared=prepared)
            return h.visible >= min_gain

        def sees_enough(h: ViewHypothesis) -> bool:
            if h.kind != "spherical":
                return True
            score_hypotheses([h], targets, target_normals, occluders, prev, cfg.scoring, cfg.visibility,
                             seed=cfg.hypotheses.seed, weights=weights, gain_filter=gain, prepared=prepared)
            return h.visible >= min_gain

        if cfg.nv_mode == "gain":
            # every hypothesis goes in: one whose own pose repeats an earlier look (and so adds
            # nothing) may still have a stand-in on its rings that does — except cap views that do
            # not add enough: their stand-ins are the other cap views, scored already, and each
            # one's rings would cost the checker's hypothesis budget and a bound per ring pose
            pool = [h for h in ranked if h.kind != "cap" or h.visible >= min_gain]
            found, stop, stats = self.checker.candidates(pool, previous, self._last_q(q_current),
                                                         max(1, cfg.rescore_top_k), sees_enough, bound_ok)
        else:
            found, stop, stats = self.checker.candidates(useful, previous, self._last_q(q_current), 1)
        chosen = None
        if found:
            if len(found) > 1:
                # the seed takes the first reachable one; a lower-ranked hypothesis may see more from
                # where the robot can actually go than the top one's stand-in — compare what is reachable
                best = max(range(len(found)), key=lambda i: (found[i].score, -i))
                chosen = found[best]
                chosen = self._shortest_move(found, chosen, self._last_q(q_current))
            else:
                chosen = found[0]
        timings["reachability"] = time.perf_counter() - t
        self.last_stats = stats
        if chosen is None and self._placement_unverified(model):
            return self._anchoring_plan(model, ranked, q_current, timings, t_start)
        if chosen is None:
            timings["total"] = time.perf_counter() - t_start
            return PlanResult(None, stop, ranked, timings)
        if (owner >= 0).any():
            seen = visible_mask(chosen.T_base_scanner, targets, target_normals, occluders, cfg.visibility)
            if gain is not None:
                seen &= gain(chosen.T_base_scanner, np.arange(len(targets)))
            self.dplanes.looked_at(np.unique(owner[seen & (owner >= 0)]))
        timings["total"] = time.perf_counter() - t_start
        return PlanResult(self._issue(chosen), stop, ranked, timings)

    def _plan_surface(self, model: PlannerModel, q_current: NDArray | None, timings: dict[str, float],
                      t_start: float) -> PlanResult:
        """``nv_mode = "surface"``: every cap view scored by the predicted missing surface it would
        measure (``woundscan.nbv.surface_gain``); the best reachable one that adds at least the stop threshold."""
        cfg = self.config
        t = time.perf_counter()
        pts = np.asarray(model.points, dtype=np.float64).reshape(-1, 3)
        nrm = np.asarray(model.normals, dtype=np.float64).reshape(-1, 3)
        # ~0 when the model was fused as the view was added (the daemon does, for its progress figure)
        timings["fuse"] = time.perf_counter() - t
        t = time.perf_counter()
        voi = model.voi.inflated(cfg.voi_margin_m)
        in_voi = voi.contains(pts) if len(pts) else np.zeros(0, dtype=bool)
        if self._saturated(len(model.views), len(pts)):
            timings["total"] = time.perf_counter() - t_start
            return self._stop("saturated", timings)
        t_surface = time.perf_counter() - t

        t = time.perf_counter()
        hyps = self._cap_hypotheses(q_current)  # about initial_view's wound centre
        timings["cap"] = time.perf_counter() - t
        if not hyps:  # not one cap view is reachable (or initial_view was never asked)
            if self._placement_unverified(model):
                return self._anchoring_plan(model, [], q_current, timings, t_start)
            timings["total"] = time.perf_counter() - t_start
            return self._stop("none_reachable", timings)
        assert self._wound is not None  # the cap views exist
        t = time.perf_counter()
        gaps = predicted_gaps(pts[in_voi], nrm[in_voi], self._wound[1], cfg.surface)
        timings["surface"] = t_surface + time.perf_counter() - t

        t = time.perf_counter()
        cams = np.array([view_T(v)[:3, 3] for v in model.views]).reshape(-1, 3)
        eyes = np.vstack([cams, np.array([h.T_base_scanner[:3, 3] for h in self.issued]).reshape(-1, 3)])
        scorer = SurfaceGain(gaps, cfg.visibility, cfg.surface, eyes, cfg.novelty_rad, self._tried)
        prev = view_T(model.views[-1])[:3, 3] if model.views else (
            self.issued[-1].T_base_scanner[:3, 3] if self.issued else None)
        previous = self._previous_poses(model)
        # exact gains in order of the occlusion-free bound (bound ≥ gain, so α·bound + β bounds the
        # score) until no remaining pose can beat the SURFACE_KEEP-th best new one: the best may be
        # unreachable, the next ones must have been scored
        sc = cfg.scoring
        bounds = [scorer.bound(h.T_base_scanner) for h in hyps]
        order = sorted(range(len(hyps)), key=lambda i: (-bounds[i], i))
        top: list[float] = []  # scores of the best new (not too similar) poses, descending
        exact: list[ViewHypothesis] = []
        for i in order:
            h = hyps[i]
            if len(top) >= SURFACE_KEEP and sc.alpha * bounds[i] + sc.beta < top[SURFACE_KEEP - 1]:
                break
            h.visible = int(round(scorer.gain(h.T_base_scanner)))
            d = 0.0 if prev is None else float(np.linalg.norm(h.T_base_scanner[:3, 3] - prev))
            h.score = hypothesis_score(h.visible, 0, d, sc)
            exact.append(h)
            if not too_similar(h.T_base_scanner, previous, cfg.reachability):
                top = sorted(top + [h.score], reverse=True)[:SURFACE_KEEP]
        ranked = sorted(exact, key=lambda h: -h.score)
        min_gain = max(cfg.min_visible_points, cfg.surface.min_gain_fraction * int(in_voi.sum()))
        useful = [h for h in ranked if h.visible >= min_gain]
        timings["scoring"] = time.perf_counter() - t

        t = time.perf_counter()
        # the near-ties of the best are resolved too, so the shortest move among them can win
        n_ties = sum(1 for h in useful if useful and h.visible >= (1.0 - TRAVEL_TIE_FRACTION) * useful[0].visible)
        found, stop, stats = self.checker.candidates(useful, previous, self._last_q(q_current),
                                                     max(1, min(TRAVEL_CANDIDATES, n_ties)),
                                                     prefilter=lambda p: p.kind == "cap")
        timings["reachability"] = time.perf_counter() - t
        self.last_stats = stats
        if not found:
            if self._placement_unverified(model):
                return self._anchoring_plan(model, ranked, q_current, timings, t_start)
            timings["total"] = time.perf_counter() - t_start
            return PlanResult(None, stop if useful else StopDecision(True, "no_hypotheses"), ranked, timings)
        chosen = least_travel(found, self._last_q(q_current))
        idx, _ = scorer.seen(chosen.T_base_scanner)
        self._tried.append(gaps.points[idx].copy())
        timings["total"] = time.perf_counter() - t_start
        return PlanResult(self._issue(chosen), stop, ranked, timings)

    def _anchoring_plan(self, model: PlannerModel, ranked: list[ViewHypothesis], q_current: NDArray | None,
                        timings: dict[str, float], t_start: float) -> PlanResult:
        """``anchor_min_views``: the planner would stop, but the placement is unverified. The hand-eye
        estimate needs the views' orientations to differ about two axes (``rotation_conditioning_deg``,
        the registration's own test), so the candidates — the first view's spherical alternatives and
        every hypothesis — are tried best-conditioned first; the first reachable new pose is taken."""
        t = time.perf_counter()
        if not self.issued:
            return self._stop("no_hypotheses", timings, ranked)
        first = self.issued[0]
        pool = spherical_alternatives(ViewHypothesis(first.T_base_scanner.copy(), first.target.copy(), "anchoring"),
                                      self.config.reachability) + list(ranked)
        rots = [view_T(v)[:3, :3] for v in model.views]
        cond = [rotation_conditioning_deg(rots + [h.T_base_scanner[:3, :3]]) for h in pool]
        order = sorted(range(len(pool)), key=lambda i: (-round(cond[i], 3), i))
        previous = self._previous_poses(model)
        found, stop, stats = self.checker.candidates([pool[i] for i in order], previous, self._last_q(q_current), 1)
        timings["anchoring"] = time.perf_counter() - t
        timings["total"] = time.perf_counter() - t_start
        self.last_stats = stats
        if not found:
            return PlanResult(None, stop, ranked, timings)
        return PlanResult(self._issue(found[0]), StopDecision(False, "placement_unverified"), ranked, timings)

    def _cap_hypotheses(self, q_current: NDArray | None) -> list[ViewHypothesis]:
        """``cap_directions``: fresh copies (scoring and selection write into them) of the cap views
        the IK reached when first asked, chained from the arm's pose as ``woundscan.nbv.baselines.reachable_views``
        does. Only known wound geometry is used (initial_view's centre and normal), no model."""
        if self._wound is None:
            return []
        if self._cap is None:
            cfg = self.config
            n_dirs = cfg.cap_directions or (SURFACE_CAP_DIRECTIONS if cfg.nv_mode == "surface" else 0)
            poses = dense_view_samples(self._wound[0], self._wound[1], tuple(cfg.cap_standoffs_m),
                                       n_dirs, cfg.cap_max_polar_rad)
            for h in poses:
                h.kind = "cap"
            self._cap = reachable_views(poses, self.reachability, self._last_q(q_current))
        return [ViewHypothesis(h.T_base_scanner.copy(), h.target.copy(), "cap", source_id=h.source_id)
                for h in self._cap]

    def _previous_poses(self, model: PlannerModel) -> list[NDArray]:
        """Every pose a new view must differ from: the accepted views' and every one issued."""
        return [view_T(v) for v in model.views] + [h.T_base_scanner for h in self.issued]

    def _placement_unverified(self, model: PlannerModel) -> bool:
        """``anchor_min_views``: fewer views than that, and the model's placement rests on priors the
        in-scan hand-eye estimate has not confirmed yet (``ReconstructionModel.placement_verified``;
        a model without that attribute counts as verified)."""
        n = self.config.anchor_min_views
        return n > 0 and len(model.views) < n and not getattr(model, "placement_verified", True)

    def _saturated(self, n_views: int, n_points: int) -> bool:
        """``saturation_growth_fraction``: the last ``saturation_views`` views each added less than that
        share to the model (points in the VOI). Only consecutive view counts are compared."""
        self._model_sizes[n_views] = n_points
        f, k = self.config.saturation_growth_fraction, self.config.saturation_views
        if f <= 0:
            return False
        for i in range(n_views - k + 1, n_views + 1):
            a, b = self._model_sizes.get(i - 1), self._model_sizes.get(i)
            if a is None or b is None or a <= 0 or (b - a) >= f * a:
                return False
        return True

    def _shortest_move(self, found: list[ViewHypothesis], best: ViewHypothesis, q_from: NDArray | None
                       ) -> ViewHypothesis:
        """``travel_gain_tolerance``: of the candidates that add nearly as much as ``best``, the one
        the arm reaches with the least joint travel (Σ|Δq|, what the move costs next to the patient)."""
        tol = self.config.travel_gain_tolerance
        if tol <= 0 or q_from is None:
            return best
        floor = (1.0 - tol) * best.visible
        near = [h for h in found if h.visible >= floor and h.q is not None]
        if len(near) < 2:
            return best
        return min(near, key=lambda h: (float(np.abs(np.asarray(h.q) - q_from).sum()), -h.score))

    def _targets(self, front_p: NDArray, front_n: NDArray, edge_targets: tuple[NDArray, NDArray],
                 graze_p: NDArray, graze_n: NDArray, graze_w: NDArray
                 ) -> tuple[NDArray, NDArray, NDArray, NDArray[np.int64], NDArray[np.int8]]:
        """What a hypothesis should see: (points, normals, weights, owning DPlane id or -1, kind).

        kind: 0 frontier point, 1 DPlane edge point (seed mode) or open DPlane cell, 2 grazing point.
        """
        cfg = self.config
        P, N, W, O, K = [front_p], [front_n], [np.ones(len(front_p))], [np.full(len(front_p), -1)], \
            [np.zeros(len(front_p))]
        if cfg.nv_mode == "seed":
            P.append(edge_targets[0])
            N.append(edge_targets[1])
            W.append(np.ones(len(edge_targets[0])))
            O.append(np.full(len(edge_targets[0]), -1))
            K.append(np.ones(len(edge_targets[0])))
        else:
            w = (cfg.hypotheses.dplane_cell_m / cfg.model_point_spacing_m) ** 2
            for dp in self.dplanes.active:
                c = dp.open_cells
                P.append(c - cfg.gap_depth_m * dp.normal)
                N.append(np.tile(dp.normal, (len(c), 1)))
                W.append(np.full(len(c), w))
                O.append(np.full(len(c), dp.id))
                K.append(np.ones(len(c)))
            P.append(graze_p)
            N.append(graze_n)
            W.append(np.asarray(graze_w, dtype=np.float64).reshape(-1))
            O.append(np.full(len(graze_p), -1))
            K.append(np.full(len(graze_p), 2))
        return (np.vstack(P).reshape(-1, 3), np.vstack(N).reshape(-1, 3), np.concatenate(W),
                np.concatenate(O).astype(np.int64), np.concatenate(K).astype(np.int8))

    def _gain_filter(self, targets: NDArray, normals: NDArray, kinds: NDArray, eyes: NDArray):
        """The 'gain' rule: a target counts for a view only if that view looks at it from a direction
        at least ``novelty_rad`` away from every earlier view's (the same look does not fill a hole
        or a gap twice), and a grazing point only if the view sees it within ``grazing_rad``."""
        cfg = self.config
        cos_nov = math.cos(cfg.novelty_rad)
        cos_graze = math.cos(cfg.grazing_rad)
        cos_gap = math.cos(cfg.gap_view_rad)

        # unit directions from every target to every earlier eye, once per iteration: the filter is
        # asked about the same targets for every hypothesis and every stand-in pose
        prev_dirs: NDArray | None = None
        if len(eyes):
            prev_dirs = eyes[None, :, :] - targets[:, None, :]
            prev_dirs /= np.linalg.norm(prev_dirs, axis=2, keepdims=True)

        def accept(T: NDArray, idx: NDArray) -> NDArray[np.bool_]:
            t = targets[idx]
            ray = T[:3, 3] - t
            ray /= row_norms(ray)[:, None]
            k = kinds[idx]
            cos_i = np.einsum("ij,ij->i", ray, normals[idx])
            ok = np.where(k == 2, cos_i >= cos_graze, True)
            # the surface hidden behind a DPlane is steeper than the plane (which contains the grazing
            # ray of the view that saw the jump): only a view well in front of the plane sees it
            ok &= np.where(k == 1, cos_i >= cos_gap, True)
            if prev_dirs is not None:
                # the novelty test gathers every earlier eye's direction per target: only for the
                # targets the incidence tests left (row by row the same products as on all of them)
                live = np.flatnonzero(ok)
                if len(live):
                    ok[live] = np.einsum("nk,nvk->nv", ray[live], prev_dirs[idx[live]]).max(axis=1) <= cos_nov
            return ok

        return accept


@dataclass
class StepTargets:
    """Steep walls inferred from pairs of model points (``step_targets``): one row per upper point."""

    points: NDArray[np.float64]  # the chord's midpoint, in the unsampled gap beside the wall
    normals: NDArray[np.float64]  # the wall's unit normal (outward, towards the open side)
    view_axes: NDArray[np.float64]  # the direction to look at it from (upper normal turned towards the wall's)
    weights: NDArray[np.float64]  # wall length / model spacing: the samples the wall would hold


def step_targets(points: NDArray, normals: NDArray, radius_m: float, min_drop_m: float, min_slope_rad: float,
                 gap_m: float, wall_rad: float, view_rad: float, spacing_m: float = 0.001,
                 voxel_m: float = 0.0) -> StepTargets:
    """Walls hidden between model points (see ``PlannerConfig.step_radius_m``).

    A pair (a, b) within ``radius_m`` makes a step when b lies ``h ≥ min_drop_m`` below a along a's
    normal ``n``, the chord a→b is steeper than ``min_slope_rad`` against a's surface, and no model
    point lies within ``gap_m`` of the chord's midpoint: a surface as gentle as the chord would have
    been sampled there (on a smooth bowl the chord's sag is a fraction of a millimetre), so the surface
    in between is steeper than any view so far could sample — a wall. Its slope is taken as
    ``σ = max(chord slope, wall_rad)``, facing ``n·cos σ + d·sin σ`` (``d``: the unit tangential
    direction a→b — a rim's wall faces into the pit); the target is the chord's midpoint, in the
    gap (points a row or two behind the rim make targets too: a deeper wall has more of them). The view direction ``n·cos β + d·sin β``, ``β = min(σ, view_rad)``, meets it at ``σ − β``
    without looking across the pit through the opposite rim. Per upper point the steepest step counts.

    ``voxel_m`` > 0: the pairs are formed between one measured point per voxel of that size (the first
    in input order — real points, not averages, which would put a fake wall point in every voxel a
    rim straddles); the gap test still asks every point, and each target weighs ``voxel_m / spacing_m``
    times more (it stands for that many rim points). At 1 mm spacing the 4 mm pairs of 300k points
    are ~14 M rows to gather; one point per 2 mm voxel makes them ~16× fewer."""
    p_all = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    n_all, ok_all = _unit(np.asarray(normals, dtype=np.float64).reshape(-1, 3))
    empty = StepTargets(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0))
    if len(p_all) < 2 or radius_m <= 0:
        return empty
    rep_w = 1.0
    tree = None
    if voxel_m > 0:
        ijk = np.floor((p_all - p_all.min(axis=0)) / voxel_m).astype(np.int64)
        dims = ijk.max(axis=0) + 1
        _, first_idx = np.unique((ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2], return_index=True)
        sel = np.sort(first_idx)
        p, n, ok = p_all[sel], n_all[sel], ok_all[sel]
        rep_w = voxel_m / spacing_m
    else:
        p, n, ok = p_all, n_all, ok_all
        tree = cKDTree(p_all, balanced_tree=False, compact_nodes=False)
    pairs = (tree if tree is not None else cKDTree(p, balanced_tree=False, compact_nodes=False)).query_pairs(
        radius_m, output_type="ndarray")
    if len(pairs) == 0:
        return empty
    # both directions of every pair, in blocks: only the few rows that drop far enough are kept (at
    # 1 mm spacing a 4 mm ball holds ~50 points; the full 2 × pairs × 3 gathers would be GBs at 300k)
    keep_a, keep_b = [], []
    for s0 in range(0, len(pairs), 1 << 20):
        blk = pairs[s0:s0 + (1 << 20)]
        for i, j in ((blk[:, 0], blk[:, 1]), (blk[:, 1], blk[:, 0])):
            h = -np.einsum("ij,ij->i", p[j] - p[i], n[i])  # drop of j below i
            m = ok[i] & (h >= min_drop_m)
            keep_a.append(i[m])
            keep_b.append(j[m])
    a, b = np.concatenate(keep_a), np.concatenate(keep_b)
    if len(a) == 0:
        return empty
    D = p[b] - p[a]
    h = -np.einsum("ij,ij->i", D, n[a])
    tv = D + h[:, None] * n[a]
    t = row_norms(tv)
    keep = h >= t * math.tan(min_slope_rad)
    a, b, h, t, tv = a[keep], b[keep], h[keep], t[keep], tv[keep]
    if len(a) == 0:
        return empty
    # per upper point its steepest drop, the most local one (ties by the lower index: deterministic);
    # only that chord is tested for a gap: from a rim, a chord out over the floor always floats in the
    # air of the corner, while the steepest one runs down the wall where a sampled wall has points
    order = np.lexsort((b, -np.round(np.arctan2(h, t), 9), a))
    first = np.ones(len(order), dtype=bool)
    first[1:] = a[order][1:] != a[order][:-1]
    k = order[first]
    a, b, h, t, tv = a[k], b[k], h[k], t[k], tv[k]
    if tree is None:
        tree = cKDTree(p_all, balanced_tree=False, compact_nodes=False)
    gap, _ = tree.query(0.5 * (p[a] + p[b]), k=1, distance_upper_bound=gap_m)
    keep = ~np.isfinite(gap)  # nothing within gap_m of the midpoint
    a, b, h, t, tv = a[keep], b[keep], h[keep], t[keep], tv[keep]
    if len(a) == 0:
        return empty
    mid = 0.5 * (p[a] + p[b])
    d = np.where(t[:, None] > 1e-9, tv / np.maximum(t, 1e-12)[:, None], 0.0)
    sigma = np.maximum(np.arctan2(h, t), wall_rad)
    cs, ss = np.cos(sigma)[:, None], np.sin(sigma)[:, None]
    wall_n = n[a] * cs + d * ss
    beta = np.minimum(sigma, view_rad)
    axis = n[a] * np.cos(beta)[:, None] + d * np.sin(beta)[:, None]
    length = h / np.maximum(ss[:, 0], 1e-9)
    return StepTargets(mid, wall_n, axis, rep_w * length / spacing_m)


def _unit(v: NDArray) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    ln = np.linalg.norm(v, axis=1)
    ok = np.isfinite(ln) & (ln > 1e-9)
    out = np.zeros_like(v)
    out[ok] = v[ok] / ln[ok, None]
    return out, ok


def best_cos_incidence(points: NDArray, normals: NDArray, eyes: NDArray) -> NDArray[np.float64]:
    """Per point, the cosine of the smallest incidence angle from any of ``eyes`` (facing only)."""
    p = np.asarray(points, dtype=np.float64)
    if len(p) == 0 or len(eyes) == 0:
        return np.full(len(p), -1.0)
    best = np.full(len(p), -1.0)
    for e in np.asarray(eyes, dtype=np.float64):
        r = e - p
        best = np.maximum(best, np.einsum("ij,ij->i", normals, r) / row_norms(r))
    return best


__all__ = ["NbvPlanner", "PlannerConfig", "PlannerModel", "StepTargets", "view_T", "thin_points",
           "best_cos_incidence", "step_targets"]
