"""Registration and pose-graph optimisation of the views (seed 001, section 5, substages 1–2).

Per view (``prepare_view_clouds``): a *fine* cloud (``fine_voxel_m``, 2 mm, scanner normals
averaged per voxel) and, only when global registration is needed, a *coarse* cloud
(``coarse_voxel_m``, 20 mm) with FPFH features.

A new view is registered against the current model — the union of all accepted views' fine
clouds in the base frame (``MultiViewRegistration.register``):

1. **Prior check** — the measured robot pose is the prior. ``evaluate_registration`` at
   ``prior_check_distance_m`` (10 mm) gives the share of the view that already lies on the model.
2. **Global** — only when that share is below ``prior_min_fitness``: RANSAC over FPFH matches
   (``registration_ransac_based_on_feature_matching``) on the coarse clouds, constrained to
   rotations the arm could plausibly be off by (a torso is nearly symmetric; unconstrained
   RANSAC happily finds it upside down). ICP is then run from both the prior and the RANSAC
   answer and the better one (higher final fitness within the correction limits) is kept.
3. **Coarse-to-fine ICP** — point-to-plane (``TransformationEstimationPointToPlane`` with a
   robust kernel) at ``icp_distances_m`` = 10 mm then 5 mm on the fine clouds as in the seed,
   then a last stage at 2 mm on the *fine scan* (``final_voxel_m`` = 1.5 mm): the PhoXi's
   ≈ 0.1 mm noise allows far better than the 5 mm stage's ~0.2 mm, and 2 mm voxels leave
   0.1–0.2 mm of sampling slack on smooth skin. Measured on the PhoXi simulator (two views 25°
   apart, 5 mm / 3° prior error, 4 trials each): worst pose error 0.09 / 0.02 / 0.18 mm
   (stage 3 / neuropathic / dehisced) against 0.22 / 0.02 / 0.22 mm with a 2 mm final cloud,
   at ~1.1× the time (1 mm: similar accuracy at 1.6×).
4. **Acceptance** — a view is rejected, and never touches the model, when it has too few points,
   its final fitness or RMSE is poor, or the correction to the prior exceeds what the arm's
   calibration can be off by. The reason is in ``RegistrationResult.reason``.

From the ``pose_graph_from_views``-th accepted view on (the seed: the third), a pose graph over
all views is optimised (``PoseGraph`` + ``global_optimization`` with Levenberg–Marquardt). Edges
come from pairwise ICP between overlapping views with ``get_information_matrix_from_point_clouds``;
consecutive views are odometry edges, the rest uncertain loop closures the line process may prune.
Pairwise edges are cached: a new view only adds edges to the views before it.

**Anchoring** — registration fixes the views relative to each other; where the whole model sits
in the base frame still comes from the priors. The seed anchors it at the first view's prior,
which puts the model wherever that one pose was wrong (a 1 mm / 0.2° hand-eye error moves the
wound ~1–2 mm: coverage@1 mm and accuracy then fail no matter how well the views agree). We
measure better (``anchor = "priors"``):

* *hand-eye self-calibration* — a hand-eye error ``E`` is the same in every view
  (``T_true = T_prior · E``) while the registered model sits at an unknown rigid offset ``Z``, so
  the registered poses and the priors form the robot-world/hand-eye problem AX = ZB, solved by
  OpenCV's ``calibrateRobotWorldHandEye`` (Shah; ``hand_eye_method = "park"``: ``calibrateHandEye``
  on the relative motions, AX = XB, which kinematic error biased more: 0.97 against 0.55 mm at the
  wound after stage 3's 10 views). It is solved in frames centred on the wound, so small rotation
  errors do not turn into translation errors at the 0.65 m lever. Views whose prior disagrees
  with the others by more than ``anchor_gate_m`` are dropped first. From 3–5 similar views the solve is poorly conditioned (measured: run-to-run the absolute
  placement moved, and on an already calibrated prior the estimate moved the model 2.6 mm the
  wrong way), so it is *applied only when it is trustworthy*, else the priors are kept and
  ``AnchorReport.reason`` says why:

  - *conditioning* — the relative rotations must spread about two axes: the smallest singular
    value of the stacked ``R_ij − I`` over every pair of views (what the translation of the
    relative-motion form AX = XB divides by; zero for parallel axes), per pair as an angle, at least
    ``anchor_min_rotation_deg``;
  - *residual* — with ``E`` the views' priors must agree at the wound to within
    ``hand_eye_max_residual_ratio`` of their disagreement without it: one constant ``E`` has to
    explain what separates them. On an already calibrated station what is left is the arm's
    pose-dependent kinematic error (measured on the bench: ~1 mm between views), which a
    constant ``E`` fits only by error;
  - *leave-one-out* — with each view left out in turn (``hand_eye_min_views`` ≥ 4, so three
    remain) the re-solved estimate must move the wound by at most ``hand_eye_loo_tolerance_m``
    or ``hand_eye_loo_ratio`` of the correction: an answer that hinges on one view is noise
    amplified by the conditioning.

  A later solve that fails a check does not undo an estimate that passed them: the last applied
  estimate stays while it still explains the priors of every view (the residual check), and
  ``reason`` then says it was kept and why the new solve was refused.
* *consensus* — the model is then placed where the (corrected) priors of all consistent views
  put it on average (Open3D point-to-point estimation over the VOI's corners), not where one
  view put it. Without a trusted estimate the consensus uses ``E = I``; a view whose prior is far off
  (a registration correction beyond the gate) does not pull the model.

On the synthetic stage-3 phantom with the sim's 1 mm / 0.2° hand-eye error this takes the fused
cloud's accuracy from 0.95 mm to 0.21 mm RMS (0.19 mm with perfect poses). ``anchor =
"first_view"`` restores the seed's behaviour. The estimated ``hand_eye`` is also used as the
initial guess of later views and is reported (``last_anchor``, and per accepted view in
``anchor_reports``: conditioning, residual, leave-one-out spread) so a drifting station is visible.

Reproducibility: ``o3d.utility.random.seed`` before RANSAC and a fixed Open3D thread count around
it (``o3d.utility.set_max_threads``; RANSAC's per-thread sampling otherwise depends on scheduling).
ICP, FPFH and the pose graph are deterministic. Open3D releases the GIL inside these calls, so
the daemon can run registration in a worker thread without stalling its event loop.
"""

from __future__ import annotations

import contextlib
import math
import time
from dataclasses import dataclass

import numpy as np
import open3d as o3d
from numpy.typing import NDArray
import cv2
from pydantic import Field, field_validator

from woundscan.core.config import StrictModel
from woundscan.core.transforms import apply, inv, make_T, pose_error
from woundscan.nbv.types import Box, RegistrationResult

reg = o3d.pipelines.registration


class RegistrationConfig(StrictModel):
    """Registration thresholds. Distances in metres, angles in degrees where the name says so."""

    fine_voxel_m: float = Field(0.002, ge=0.0005, le=0.02, description="fine cloud voxel (seed: 2 mm)")
    coarse_voxel_m: float = Field(0.020, ge=0.005, le=0.1, description="coarse cloud voxel for FPFH (seed: 20 mm)")
    final_voxel_m: float = Field(0.0015, ge=0.0005, le=0.02,
                                 description="voxel of the cloud used by the last ICP stage (the fine scan)")
    final_crop_margin_m: float = Field(0.12, ge=0.0, le=1.0,
                                       description="the last ICP stage uses the VOI inflated by this (at most "
                                                   "crop_margin_m); tighter crops leave the rotation weakly "
                                                   "constrained (measured: 6 cm doubles the pose error)")
    crop_margin_m: float = Field(0.12, ge=0.0, le=1.0,
                                 description="views are registered inside the volume of interest inflated by this")
    fpfh_radius_factor: float = Field(5.0, ge=1.0, le=20.0, description="FPFH radius in coarse voxels")
    fpfh_max_nn: int = Field(100, ge=10, le=1000)
    coarse_normal_radius_factor: float = Field(2.0, ge=1.0, le=10.0, description="coarse normal radius in voxels")
    prior_check_distance_m: float = Field(0.010, gt=0.0, le=0.1,
                                          description="evaluate_registration distance of the prior check (seed ICP 1)")
    prior_min_fitness: float = Field(0.5, ge=0.0, le=1.0,
                                     description="below this share of the view on the model, RANSAC is tried too")
    ransac_distance_factor: float = Field(1.5, gt=0.0, le=5.0, description="RANSAC inlier distance in coarse voxels")
    ransac_edge_length: float = Field(0.9, ge=0.5, lt=1.0, description="RANSAC edge-length checker similarity")
    ransac_max_iterations: int = Field(100000, ge=100, le=10_000_000)
    ransac_confidence: float = Field(0.999, gt=0.0, lt=1.0)
    icp_distances_m: tuple[float, ...] = Field((0.010, 0.005), min_length=1,
                                               description="coarse-to-fine ICP on the fine cloud (seed: 10 mm, 5 mm)")
    final_distance_m: float = Field(0.002, gt=0.0, le=0.02,
                                    description="last ICP stage on the final cloud; also the acceptance distance")
    icp_max_iterations: int = Field(40, ge=1, le=1000, description="per ICP stage")
    icp_relative_change: float = Field(1e-6, ge=0.0, le=1e-2, description="ICP stops when fitness/RMSE change less")
    robust_kernel: str = Field("tukey", description="none | tukey | huber | cauchy")
    kernel_scale: float = Field(0.5, gt=0.0, le=2.0, description="kernel parameter as a share of the stage distance")
    min_points: int = Field(500, ge=3, le=10_000_000, description="fewer fine points in the crop → rejected")
    min_fitness: float = Field(0.25, ge=0.0, le=1.0,
                               description="final fitness (share of the view within final_distance_m of the model)")
    min_overlap_points: int = Field(300, ge=3, le=10_000_000,
                                    description="absolute overlap needed (final-cloud points)")
    max_inlier_rmse_m: float = Field(0.0015, gt=0.0, le=0.02)
    max_correction_translation_m: float = Field(0.03, gt=0.0, le=1.0,
                                                description="largest accepted |registered − prior| scanner translation")
    max_correction_rotation_deg: float = Field(6.0, gt=0.0, le=180.0)
    pose_graph_from_views: int = Field(3, ge=2, le=1000, description="optimise the pose graph from this many views")
    pair_min_fitness: float = Field(0.2, ge=0.0, le=1.0, description="pairs overlapping less get no pose-graph edge")
    preference_loop_closure: float = Field(1.0, gt=0.0, le=100.0)
    edge_prune_threshold: float = Field(0.25, ge=0.0, le=1.0)
    pose_graph_max_change_m: float = Field(0.005, gt=0.0, le=0.1,
                                           description="a pose-graph result moving any view's wound point more "
                                                       "than this is discarded (the graph was inconsistent)")
    anchor: str = Field("priors", description="first_view (seed: the first prior fixes the model) | priors "
                                              "(hand-eye self-calibration + consensus of all views' priors)")
    self_calibrate_hand_eye: bool = Field(True, description="estimate the hand-eye error from the views (priors)")
    anchor_gate_m: float = Field(0.0015, gt=0.0, le=0.05,
                                 description="views whose prior disagrees with the others by more than this at "
                                             "the VOI do not take part in anchoring")
    anchor_min_rotation_deg: float = Field(8.0, ge=0.5, le=90.0,
                                           description="AX = XB conditioning the hand-eye estimate needs: the "
                                                       "views' relative rotations must spread about two axes (the "
                                                       "smallest singular value of the stacked R − I of every pair "
                                                       "of views, per pair, as a rotation angle)")
    hand_eye_method: str = Field("shah", description="shah | li: OpenCV calibrateRobotWorldHandEye (AX = ZB on "
                                                     "the views' poses; measured on the bench: 0.55 mm at the "
                                                     "wound after 10 views where park left 0.97 mm) | park: "
                                                     "calibrateHandEye (AX = XB on relative motions)")
    hand_eye_min_views: int = Field(4, ge=4, le=1000,
                                    description="fewer consistent views → no estimate (each leave-one-out solve "
                                                "needs three)")
    hand_eye_loo_tolerance_m: float = Field(0.0002, gt=0.0, le=0.01,
                                            description="leave-one-out: the estimate is applied only if leaving "
                                                        "out any one view moves the model's probe points (the "
                                                        "wound) by at most this, or by hand_eye_loo_ratio of the "
                                                        "correction")
    hand_eye_loo_ratio: float = Field(0.3, ge=0.0, le=1.0,
                                      description="leave-one-out tolerance as a share of the correction at the "
                                                  "probe points (a large correction is worth a proportionate "
                                                  "uncertainty; a small one is not worth any)")
    hand_eye_max_residual_ratio: float = Field(0.5, gt=0.0, le=1.0,
                                               description="residual check: with the estimate, the worst view's "
                                                           "disagreement at the probe points must be at most this "
                                                           "share of the uncorrected priors' (else no constant "
                                                           "hand-eye error is what separates them)")
    max_hand_eye_translation_m: float = Field(0.005, gt=0.0, le=0.05,
                                              description="a larger estimated hand-eye error (at the wound) is "
                                                          "not believed; the consensus falls back to E = I")
    max_hand_eye_rotation_deg: float = Field(1.0, gt=0.0, le=10.0)
    seed: int = Field(0, ge=0, le=2**31 - 1, description="RANSAC seed")
    ransac_threads: int = Field(1, ge=1, le=64, description="Open3D threads during RANSAC (determinism)")

    @field_validator("anchor")
    @classmethod
    def _anchor(cls, v: str) -> str:
        if v not in ("first_view", "priors"):
            raise ValueError("must be first_view or priors")
        return v

    @field_validator("hand_eye_method")
    @classmethod
    def _he_method(cls, v: str) -> str:
        if v not in ("shah", "li", "park"):
            raise ValueError("must be one of shah, li, park")
        return v

    @field_validator("robust_kernel")
    @classmethod
    def _kernel(cls, v: str) -> str:
        if v not in ("none", "tukey", "huber", "cauchy"):
            raise ValueError("must be one of none, tukey, huber, cauchy")
        return v

    @field_validator("icp_distances_m")
    @classmethod
    def _dists(cls, v: tuple[float, ...]) -> tuple[float, ...]:
        if any(not (0.0 < d <= 0.1) for d in v):
            raise ValueError("every ICP distance must be in (0, 0.1] m")
        return v


@dataclass
class ViewClouds:
    """A view's registration clouds in its scanner frame."""

    fine: o3d.geometry.PointCloud
    final: o3d.geometry.PointCloud

    @property
    def n_points(self) -> int:
        return len(self.fine.points)


@dataclass
class PairEdge:
    """Pairwise ICP between accepted views ``i`` < ``j`` (positions in the accepted list)."""

    i: int
    j: int
    T_j_i: NDArray[np.float64]  # maps scanner-i coordinates into scanner-j coordinates
    information: NDArray[np.float64]
    fitness: float


@dataclass
class PoseGraphReport:
    n_nodes: int
    n_edges: int
    applied: bool
    max_change_m: float = 0.0
    reason: str = ""
    time_s: float = 0.0


@dataclass
class AnchorReport:
    """Where the model was placed in the base frame after the latest view, and whether (and why not)
    the hand-eye estimate was applied."""

    n_views: int
    inliers: list[int]  # view ids whose priors placed the model
    hand_eye: NDArray[np.float64]  # estimated T_scannerNominal_scannerTrue (identity when not estimated)
    hand_eye_estimated: bool
    shift_m: float  # how far the wound point of the model moved in this step
    reason: str = ""  # why the new hand-eye estimate was not applied ("" when it was, or was not asked for)
    conditioning_deg: float = 0.0  # AX = XB conditioning of the views the last solve used (0: not reached)
    residual_m: float = float("nan")  # worst view's disagreement at the probe points under the estimate
    loo_spread_m: float = float("nan")  # largest move of the probe points when one view is left out
    loo_view: int | None = None  # the view whose omission moved them most
    correction_m: float = float("nan")  # how far the estimate moves the probe points (in the scanner frame)


def _to_pcd(points: NDArray, normals: NDArray | None = None) -> o3d.geometry.PointCloud:
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    if normals is not None:
        pc.normals = o3d.utility.Vector3dVector(np.asarray(normals, dtype=np.float64))
    return pc


def _down(pc: o3d.geometry.PointCloud, voxel_m: float) -> o3d.geometry.PointCloud:
    d = pc.voxel_down_sample(voxel_m)
    if d.has_normals():
        d.normalize_normals()
    return d


def prepare_view_clouds(points_scanner: NDArray, normals_scanner: NDArray, cfg: RegistrationConfig,
                        T_base_scanner: NDArray | None = None, crop: Box | None = None,
                        final_crop: Box | None = None) -> ViewClouds:
    """Fine/final clouds of one view (scanner frame), cropped to ``crop`` / ``final_crop`` (base frame)
    through the pose. Without a usable final crop the final cloud is the fine cloud's region."""
    p = np.asarray(points_scanner, dtype=np.float64)
    n = np.asarray(normals_scanner, dtype=np.float64)
    pb = apply(T_base_scanner, p) if T_base_scanner is not None and len(p) else None
    if crop is not None and pb is not None:
        keep = crop.contains(pb)
        p, n, pb = p[keep], n[keep], pb[keep]
    raw = _to_pcd(p, n)
    fine = _down(raw, cfg.fine_voxel_m)
    fp, fn = p, n
    if final_crop is not None and pb is not None:
        keep = final_crop.contains(pb)
        if keep.sum() >= cfg.min_points:
            fp, fn = p[keep], n[keep]
    if math.isclose(cfg.final_voxel_m, cfg.fine_voxel_m) and len(fp) == len(p):
        return ViewClouds(fine, fine)
    final = _down(_to_pcd(fp, fn), cfg.final_voxel_m)
    return ViewClouds(fine, final if len(final.points) >= 3 else fine)


def _kernel(cfg: RegistrationConfig, distance_m: float):
    k = cfg.kernel_scale * distance_m
    return {"none": None, "tukey": lambda: reg.TukeyLoss(k=k), "huber": lambda: reg.HuberLoss(k=k),
            "cauchy": lambda: reg.CauchyLoss(k=k)}[cfg.robust_kernel]


def _point_to_plane(cfg: RegistrationConfig, distance_m: float):
    kern = _kernel(cfg, distance_m)
    return reg.TransformationEstimationPointToPlane(kern()) if kern else reg.TransformationEstimationPointToPlane()


@contextlib.contextmanager
def _open3d_threads(n: int):
    prev = o3d.utility.get_max_threads()
    o3d.utility.set_max_threads(n)
    try:
        yield
    finally:
        o3d.utility.set_max_threads(prev)


def _coarse_features(fine_base: o3d.geometry.PointCloud, cfg: RegistrationConfig):
    c = fine_base.voxel_down_sample(cfg.coarse_voxel_m)
    # coarse normals from the coarse geometry: averaged fine normals blur across 20 mm cells
    c.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(cfg.coarse_normal_radius_factor * cfg.coarse_voxel_m, 30))
    f = reg.compute_fpfh_feature(c, o3d.geometry.KDTreeSearchParamHybrid(cfg.fpfh_radius_factor * cfg.coarse_voxel_m,
                                                                          cfg.fpfh_max_nn))
    return c, f


def icp_chain(source: ViewClouds, target_fine: o3d.geometry.PointCloud, target_final: o3d.geometry.PointCloud,
              T_init: NDArray[np.float64], cfg: RegistrationConfig, distances: tuple[float, ...] | None = None):
    """Coarse-to-fine point-to-plane ICP; returns the Open3D result of the last (final-cloud) stage."""
    T = np.asarray(T_init, dtype=np.float64)
    crit = reg.ICPConvergenceCriteria(cfg.icp_relative_change, cfg.icp_relative_change, cfg.icp_max_iterations)
    for d in (cfg.icp_distances_m if distances is None else distances):
        T = reg.registration_icp(source.fine, target_fine, d, T, _point_to_plane(cfg, d), crit).transformation
    return reg.registration_icp(source.final, target_final, cfg.final_distance_m, T,
                                _point_to_plane(cfg, cfg.final_distance_m), crit)


def rotation_conditioning_deg(rotations: list[NDArray]) -> float:
    """How well a set of orientations conditions AX = XB (see ``MultiViewRegistration._conditioning_deg``):
    the smallest singular value of the stacked R_a^T R_b − I over every pair, per pair, as the angle
    of one rotation with that |R − I|. 0 with fewer than 3 orientations or all rotation axes parallel."""
    R = [np.asarray(r, dtype=np.float64) for r in rotations]
    M = [R[a].T @ R[b] - np.eye(3) for a in range(len(R)) for b in range(a + 1, len(R))]
    if len(M) < 2:
        return 0.0
    s = float(np.linalg.svd(np.vstack(M), compute_uv=False)[-1]) / math.sqrt(len(M))
    return math.degrees(2.0 * math.asin(min(s / 2.0, 1.0)))


class MultiViewRegistration:
    """Registers views one by one against the union of the accepted ones; optimises the pose graph.

    ``poses[k]`` is the registered ``T_base_scanner`` of the k-th accepted view (``view_ids[k]``).
    Not thread-safe; one instance per scan, called from one thread.
    """

    def __init__(self, cfg: RegistrationConfig | None = None, crop: Box | None = None) -> None:
        self.cfg = cfg or RegistrationConfig()
        self.crop = crop.inflated(self.cfg.crop_margin_m) if crop is not None else None
        self.final_crop = crop.inflated(min(self.cfg.final_crop_margin_m, self.cfg.crop_margin_m)) \
            if crop is not None else None
        self.pivot = crop.center if crop is not None else None  # the wound: where pose changes are measured
        self.view_ids: list[int] = []
        self.poses: list[NDArray[np.float64]] = []
        self.priors: list[NDArray[np.float64]] = []
        self.clouds: list[ViewClouds] = []
        self.hand_eye = np.eye(4)  # current estimate of T_scannerNominal_scannerTrue
        self._applied_hand_eye: NDArray[np.float64] | None = None  # the last estimate that passed every check
        self.last_anchor: AnchorReport | None = None
        self.anchor_reports: list[AnchorReport] = []  # one per accepted view (anchor = "priors")
        self.edges: dict[tuple[int, int], PairEdge | None] = {}
        self.last_pose_graph: PoseGraphReport | None = None
        self._target: tuple[o3d.geometry.PointCloud, o3d.geometry.PointCloud] | None = None
        self._target_coarse = None

    # ----- target (the current model) -----
    def _target_clouds(self) -> tuple[o3d.geometry.PointCloud, o3d.geometry.PointCloud]:
        if self._target is None:
            fine, final = o3d.geometry.PointCloud(), o3d.geometry.PointCloud()
            for c, T in zip(self.clouds, self.poses):
                fine += o3d.geometry.PointCloud(c.fine).transform(T)
                final += o3d.geometry.PointCloud(c.final).transform(T)
            fine = _down(fine, self.cfg.fine_voxel_m)
            final = _down(final, self.cfg.final_voxel_m)
            self._target = (fine, final)
            self._target_coarse = None
        return self._target

    def _invalidate(self) -> None:
        self._target = None
        self._target_coarse = None

    def _pivot_move(self, T_a: NDArray, T_b: NDArray, pivot: NDArray | None = None) -> float:
        """How far the view's wound point moves between two poses of the view."""
        c = self.pivot if pivot is None else pivot
        if c is None:
            return pose_error(T_a, T_b)[0]
        local = apply(inv(T_a), c)
        return float(np.linalg.norm(apply(T_b, local) - c))

    # ----- one view -----
    def register(self, view_index: int, points_scanner: NDArray, normals_scanner: NDArray,
                 T_base_scanner_prior: NDArray[np.float64]) -> RegistrationResult:
        """Register one view; if accepted it joins the model (and the pose graph is optimised)."""
        t0 = time.perf_counter()
        cfg = self.cfg
        T_prior = np.asarray(T_base_scanner_prior, dtype=np.float64)
        # the best guess: the measured pose with the hand-eye error estimated from earlier views
        T_init = T_prior @ self.hand_eye
        clouds = prepare_view_clouds(points_scanner, normals_scanner, cfg, T_init, self.crop, self.final_crop)

        def result(accepted: bool, T: NDArray, fitness: float, rmse: float, used_global: bool, reason: str):
            dt, dr = pose_error(T_prior, T)
            return RegistrationResult(view_index=int(view_index), accepted=accepted, T_base_scanner=T.copy(),
                                      fitness=float(fitness), inlier_rmse_m=float(rmse),
                                      correction_translation_m=dt, correction_rotation_rad=dr,
                                      used_global=used_global, reason=reason, time_s=time.perf_counter() - t0)

        if clouds.n_points < cfg.min_points:
            return result(False, T_prior, 0.0, 0.0, False,
                          f"too few points: {clouds.n_points} fine points in the registration box "
                          f"(need {cfg.min_points})")
        if not self.poses:
            self._accept(view_index, clouds, T_init, T_prior)
            if cfg.anchor == "priors":
                self.anchor()
            return result(True, self.poses[-1], 1.0, 0.0, False, "")

        tgt_fine, tgt_final = self._target_clouds()
        prior_fit = reg.evaluate_registration(clouds.fine, tgt_fine, cfg.prior_check_distance_m, T_init).fitness
        candidates = [(icp_chain(clouds, tgt_fine, tgt_final, T_init, cfg), False)]
        if prior_fit < cfg.prior_min_fitness:
            T_glob = self._global(clouds, T_init)
            # ICP from a RANSAC answer inside the basin of the prior's ICP answer ends where that did
            if T_glob is not None and self._pivot_move(np.asarray(candidates[0][0].transformation), T_glob) \
                    > cfg.icp_distances_m[0]:
                candidates.append((icp_chain(clouds, tgt_fine, tgt_final, T_glob, cfg), True))

        max_rot = math.radians(cfg.max_correction_rotation_deg)
        best, best_reason = None, ""
        for r, used_global in candidates:
            T = np.asarray(r.transformation)
            dt, dr = pose_error(T_init, T)
            overlap = int(round(r.fitness * len(clouds.final.points)))
            if dt > cfg.max_correction_translation_m or dr > max_rot:
                why = (f"correction too large: {dt * 1e3:.1f} mm / {math.degrees(dr):.2f}° "
                       f"(limits {cfg.max_correction_translation_m * 1e3:.0f} mm / {cfg.max_correction_rotation_deg}°)")
            elif r.fitness < cfg.min_fitness or overlap < cfg.min_overlap_points:
                why = (f"low fitness: {r.fitness:.3f} ({overlap} final-cloud points) within "
                       f"{cfg.final_distance_m * 1e3:.1f} mm "
                       f"(need {cfg.min_fitness} and {cfg.min_overlap_points} points)")
            elif r.inlier_rmse > cfg.max_inlier_rmse_m:
                why = f"inlier RMSE {r.inlier_rmse * 1e3:.2f} mm above {cfg.max_inlier_rmse_m * 1e3:.2f} mm"
            else:
                why = ""
            if not why and (best is None or r.fitness > best[0].fitness):
                best = (r, used_global)
            elif why and not best_reason:
                best_reason = why
        if best is None:
            r, used_global = max(candidates, key=lambda c: c[0].fitness)
            return result(False, np.asarray(r.transformation), r.fitness, r.inlier_rmse, used_global,
                          best_reason + f" (prior check fitness {prior_fit:.3f})")
        r, used_global = best
        T_reg = np.asarray(r.transformation).copy()
        self._accept(view_index, clouds, T_reg, T_prior)
        if len(self.poses) >= cfg.pose_graph_from_views:
            self.optimize_pose_graph()
        if cfg.anchor == "priors":
            self.anchor()
        return result(True, self.poses[-1], r.fitness, r.inlier_rmse, used_global, "")

    def _accept(self, view_index: int, clouds: ViewClouds, T: NDArray, T_prior: NDArray) -> None:
        self.view_ids.append(int(view_index))
        self.poses.append(np.asarray(T, dtype=np.float64).copy())
        self.priors.append(np.asarray(T_prior, dtype=np.float64).copy())
        self.clouds.append(clouds)
        self._invalidate()

    def _global(self, clouds: ViewClouds, T_prior: NDArray) -> NDArray[np.float64] | None:
        """RANSAC + FPFH of the view (placed by its prior) against the model; None if it finds nothing."""
        cfg = self.cfg
        tgt_fine, _ = self._target_clouds()
        if self._target_coarse is None:
            self._target_coarse = _coarse_features(tgt_fine, cfg)
        tc, tf = self._target_coarse
        sc, sf = _coarse_features(o3d.geometry.PointCloud(clouds.fine).transform(T_prior), cfg)
        if len(sc.points) < 3 or len(tc.points) < 3:
            return None
        d = cfg.ransac_distance_factor * cfg.coarse_voxel_m
        lim = math.radians(cfg.max_correction_rotation_deg)
        checkers = [reg.CorrespondenceCheckerBasedOnEdgeLength(cfg.ransac_edge_length),
                    reg.CorrespondenceCheckerBasedOnDistance(d),
                    # the prior is never off by more than the accepted correction: rule out mirror solutions
                    reg.CorrespondenceCheckerBasedOnSourceRotation(np.full((3, 1), lim))]
        with _open3d_threads(cfg.ransac_threads):
            o3d.utility.random.seed(cfg.seed)
            r = reg.registration_ransac_based_on_feature_matching(
                sc, tc, sf, tf, True, d, reg.TransformationEstimationPointToPoint(False), 3, checkers,
                reg.RANSACConvergenceCriteria(cfg.ransac_max_iterations, cfg.ransac_confidence))
        if r.fitness <= 0.0:
            return None
        return np.asarray(r.transformation) @ T_prior

    # ----- pose graph -----
    def _pair(self, i: int, j: int) -> PairEdge | None:
        key = (i, j)
        if key not in self.edges:
            cfg = self.cfg
            src, dst = self.clouds[i], self.clouds[j]
            T0 = inv(self.poses[j]) @ self.poses[i]
            # both views are registered to the model already: only the final stage is needed
            r = icp_chain(src, dst.fine, dst.final, T0, cfg, distances=())
            edge = None
            if r.fitness >= cfg.pair_min_fitness:
                T = np.asarray(r.transformation).copy()
                info = reg.get_information_matrix_from_point_clouds(src.final, dst.final, cfg.final_distance_m, T)
                edge = PairEdge(i, j, T, np.asarray(info).copy(), float(r.fitness))
            self.edges[key] = edge
        return self.edges[key]

    def optimize_pose_graph(self) -> PoseGraphReport:
        """Optimise all accepted poses; the first view is the fixed reference."""
        t0 = time.perf_counter()
        cfg = self.cfg
        n = len(self.poses)
        edges = [e for i in range(n) for j in range(i + 1, n) if (e := self._pair(i, j)) is not None]
        # every view must hang on the graph, or the optimiser leaves it wherever it was
        linked = {0}
        changed = True
        while changed:
            changed = False
            for e in edges:
                if (e.i in linked) != (e.j in linked):
                    linked |= {e.i, e.j}
                    changed = True
        if len(linked) < n:
            rep = PoseGraphReport(n, len(edges), False, reason=f"views {sorted(set(range(n)) - linked)} share no "
                                  "overlap with the others", time_s=time.perf_counter() - t0)
            self.last_pose_graph = rep
            return rep
        pg = reg.PoseGraph()
        for T in self.poses:
            pg.nodes.append(reg.PoseGraphNode(np.asarray(T)))
        for e in edges:
            pg.edges.append(reg.PoseGraphEdge(e.i, e.j, e.T_j_i, e.information, uncertain=(e.j != e.i + 1)))
        option = reg.GlobalOptimizationOption(max_correspondence_distance=cfg.final_distance_m,
                                              edge_prune_threshold=cfg.edge_prune_threshold,
                                              preference_loop_closure=cfg.preference_loop_closure,
                                              reference_node=0)
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            reg.global_optimization(pg, reg.GlobalOptimizationLevenbergMarquardt(),
                                    reg.GlobalOptimizationConvergenceCriteria(), option)
        new = [np.asarray(pg.nodes[k].pose).copy() for k in range(n)]
        move = max(self._pivot_move(a, b) for a, b in zip(self.poses, new))
        if not all(np.all(np.isfinite(T)) for T in new) or move > cfg.pose_graph_max_change_m:
            rep = PoseGraphReport(n, len(edges), False, move,
                                  f"discarded: moved a view by {move * 1e3:.2f} mm "
                                  f"(limit {cfg.pose_graph_max_change_m * 1e3:.1f} mm)", time.perf_counter() - t0)
        else:
            self.poses = new
            self._invalidate()
            rep = PoseGraphReport(n, len(edges), True, move, "", time.perf_counter() - t0)
        self.last_pose_graph = rep
        return rep

    # ----- anchoring -----
    def _probe_points(self) -> NDArray[np.float64]:
        """Where anchoring errors are measured: the VOI centre and corners (the wound)."""
        if self.crop is None:
            c = np.mean([T[:3, 3] for T in self.poses], axis=0)
            return c[None, :]
        box = self.crop.inflated(-self.cfg.crop_margin_m)
        lo, hi = np.asarray(box.lo), np.asarray(box.hi)
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        return np.vstack([box.center, corners])

    def _conditioning_deg(self, idx: list[int]) -> float:
        """AX = XB conditioning of the priors' relative motions over every pair of views in ``idx``.

        The translation part of AX = XB is (R_ij − I)·t = …: stacked over the pairs, its smallest
        singular value is what a translation error is divided by — zero when all rotation axes are
        parallel (nothing fixes the hand-eye translation along them, nor its rotation about them).
        Reported per pair as the angle of a single rotation with that |R − I| (2·asin(s/2))."""
        return rotation_conditioning_deg([self.priors[i][:3, :3] for i in idx])

    def _solve_hand_eye(self, idx: list[int], Tc: NDArray) -> NDArray[np.float64] | None:
        """The hand-eye error (nominal scanner frame) from views ``idx``, solved in wound-centred frames."""
        C = np.ascontiguousarray
        cfg = self.cfg
        PW = [self.priors[i] @ Tc for i in idx]
        RW = [inv(self.poses[i] @ Tc) for i in idx]
        try:
            if cfg.hand_eye_method == "park":
                R, t = cv2.calibrateHandEye([C(P[:3, :3]) for P in PW], [C(P[:3, 3:4]) for P in PW],
                                            [C(Q[:3, :3]) for Q in RW], [C(Q[:3, 3:4]) for Q in RW],
                                            method=cv2.CALIB_HAND_EYE_PARK)
                E_w = make_T(R, np.asarray(t).ravel())
            else:
                # AX = ZB on the absolute poses: model→true scanner · base→model = nominal→true scanner ·
                # base→nominal scanner, both unknowns at once (no differenced relative motions)
                BW = [inv(P) for P in PW]
                method = {"shah": cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH, "li": cv2.CALIB_ROBOT_WORLD_HAND_EYE_LI}
                _, _, R, t = cv2.calibrateRobotWorldHandEye(
                    [C(Q[:3, :3]) for Q in RW], [C(Q[:3, 3:4]) for Q in RW],
                    [C(B[:3, :3]) for B in BW], [C(B[:3, 3:4]) for B in BW], method=method[cfg.hand_eye_method])
                E_w = inv(make_T(R, np.asarray(t).ravel()))
        except cv2.error:
            return None
        if not np.all(np.isfinite(E_w)) or abs(np.linalg.det(E_w[:3, :3]) - 1.0) > 1e-6:
            return None
        ang = pose_error(np.eye(4), E_w)[1]
        if np.linalg.norm(E_w[:3, 3]) > cfg.max_hand_eye_translation_m or \
                ang > math.radians(cfg.max_hand_eye_rotation_deg):
            return None
        return Tc @ E_w @ inv(Tc)

    def anchor(self) -> AnchorReport:
        """Place the registered model where the (hand-eye corrected) priors agree it is."""
        cfg = self.cfg
        n = len(self.poses)
        q = self._probe_points()
        pivot = q[0]
        # wound-centred frames: the VOI centre along each view's optical axis (same offset for all views)
        depth = float(np.mean([apply(inv(P), pivot)[2] for P in self.priors]))
        Tc = make_T(None, (0.0, 0.0, depth))

        def G_points(E: NDArray, i: int) -> NDArray:
            """Where view i's prior (with hand-eye E) says the model's probe points really are."""
            return apply(self.priors[i] @ E @ inv(self.poses[i]), q)

        def deviations(E: NDArray, views: list[int]) -> NDArray:
            """Per view: how far its prior (with hand-eye E) puts the probe points from the views' mean."""
            pts = np.stack([G_points(E, i) for i in views])
            return np.linalg.norm(pts - pts.mean(axis=0), axis=2).max(axis=1)

        def local(i: int) -> NDArray:
            """The probe points in view i's (registered) scanner frame."""
            return apply(inv(self.poses[i]), q)

        E, estimated, reason = np.eye(4), False, ""
        cond, residual, loo, loo_view, correction = 0.0, float("nan"), float("nan"), None, float("nan")
        idx = list(range(n))
        if cfg.self_calibrate_hand_eye:
            need = cfg.hand_eye_min_views
            if n < need:
                reason = f"hand-eye not estimated: {n} views, the leave-one-out check needs {need}"
            while n >= need:
                if len(idx) < need:
                    reason = reason or f"hand-eye not estimated: fewer than {need} mutually consistent views"
                    break
                cond = self._conditioning_deg(idx)
                if cond < cfg.anchor_min_rotation_deg:
                    reason = (f"hand-eye not estimated: poorly conditioned, the views' rotation axes spread "
                              f"{cond:.1f}° (need {cfg.anchor_min_rotation_deg:g}°)")
                    break
                E_try = self._solve_hand_eye(idx, Tc)
                if E_try is None:
                    reason = "hand-eye not estimated: no plausible solution"
                    break
                res = deviations(E_try, idx)
                worst = int(np.argmax(res))
                if res[worst] > cfg.anchor_gate_m:
                    idx.pop(worst)  # that view's prior disagrees with the others: leave it out and retry
                    continue
                residual = float(res[worst])
                residual_i = float(deviations(np.eye(4), idx).max())
                if residual > cfg.hand_eye_max_residual_ratio * residual_i:
                    reason = (f"hand-eye not applied: residual {residual * 1e3:.2f} mm at view "
                              f"{self.view_ids[idx[worst]]} against {residual_i * 1e3:.2f} mm without it "
                              f"(limit {cfg.hand_eye_max_residual_ratio:g}×)")
                    break
                correction = max(float(np.linalg.norm(apply(E_try, local(i)) - local(i), axis=1).max())
                                 for i in idx)
                # leave-one-out: the answer must not hinge on any single view
                loo = 0.0
                for k in idx:
                    E_k = self._solve_hand_eye([i for i in idx if i != k], Tc)
                    d = math.inf if E_k is None else max(
                        float(np.linalg.norm(apply(E_k, local(i)) - apply(E_try, local(i)), axis=1).max())
                        for i in idx)
                    if d > loo:
                        loo, loo_view = d, self.view_ids[k]
                tol = max(cfg.hand_eye_loo_tolerance_m, cfg.hand_eye_loo_ratio * correction)
                if loo > tol:
                    reason = (f"hand-eye not applied: inconsistent, leaving out view {loo_view} moves the wound "
                              f"{loo * 1e3:.2f} mm (tolerance {tol * 1e3:.2f} mm for a "
                              f"{correction * 1e3:.2f} mm correction)")
                    break
                E, estimated = E_try, True
                break
            if not estimated and self._applied_hand_eye is not None:
                # A later solve that fails a check is no evidence against the estimate that passed
                # them before: the leave-one-out spread of a view set can grow with a view (measured on
                # stage 3: applied at 4 views, refused at 5 — and the priors left 1.3 mm RMS against
                # 0.15). Keep the previous estimate while it still explains the priors' disagreement
                # on every view, the new one included; drop it (priors) once it does not.
                E_prev = self._applied_hand_eye
                every = list(range(n))
                dev_p = deviations(E_prev, every)
                spread_i = float(deviations(np.eye(4), every).max())
                keep = [i for i in every if dev_p[i] <= cfg.anchor_gate_m]
                spread_p = float(dev_p[keep].max()) if keep else math.inf
                if len(keep) >= 2 and spread_p <= cfg.hand_eye_max_residual_ratio * spread_i:
                    E, estimated, idx, residual = E_prev, True, keep, spread_p
                    reason = (f"kept the previous hand-eye estimate ({spread_p * 1e3:.2f} mm residual against "
                              f"{spread_i * 1e3:.2f} mm without it); the new solve was refused: {reason}")
        if estimated:
            self._applied_hand_eye = E
            inliers = idx
        else:
            # the largest set of views whose priors agree with each other (ties: the earliest view)
            pts = np.stack([G_points(E, i) for i in range(n)])
            best: list[int] = []
            for i in range(n):
                agree = [j for j in range(n) if np.linalg.norm(pts[j] - pts[i], axis=1).max() <= cfg.anchor_gate_m]
                if len(agree) > len(best):
                    best = agree
            inliers = best
        src = np.vstack([q] * len(inliers))
        dst = np.vstack([G_points(E, i) for i in inliers])
        corr = o3d.utility.Vector2iVector(np.column_stack([np.arange(len(src)), np.arange(len(src))]))
        G = np.asarray(reg.TransformationEstimationPointToPoint(False).compute_transformation(
            _to_pcd(src), _to_pcd(dst), corr))
        shift = float(np.linalg.norm(apply(G, pivot) - pivot))
        self.poses = [G @ T for T in self.poses]
        self.hand_eye = E
        self._invalidate()
        rep = AnchorReport(n, [self.view_ids[i] for i in inliers], E.copy(), estimated, shift, reason, cond,
                           residual, loo, loo_view, correction)
        self.last_anchor = rep
        self.anchor_reports.append(rep)
        return rep
