"""NBV evaluation harness: the planner against the simulated bench, on every phantom, with baselines.

For each scene it builds the bench the way a scan sees it (DESIGN.md "The sim must be honest"):

* poses go through the kinematic model — the planner's hypothesis is solved by the view IK
  (``woundscan.drivers.kinova.collision.ViewIK``: limits, collisions with bed/pedestal/patient, skin
  standoff); the arm "moves" to that joint solution; the *world* renders from the true
  kinematics (seeded joint-zero offsets) and the true hand-eye calibration (nominal ∘ 1 mm / 0.2°
  error by default); the *model* only gets the measured joints (solution + noise) turned into a
  prior pose by the nominal FK and nominal calibration — registration has real work to do;
* scans come from ``woundscan.mocks.phoxi_sim.PhoxiSim.render`` (synchronous, half resolution by default)
  through the same ``native_to_scanframe`` → ``woundscan.nbv.convert.scan_to_view`` path as the daemon;
* the reconstruction is ``woundscan.nbv.model.ReconstructionModel`` seeded with the wound's bounding box
  (what the detector would give: the labelled wound surface, inflated).

Methods compared: ``nbv`` (``woundscan.nbv.planner.NbvPlanner``), ``hemisphere21`` (the fixed 21-view
program, reachable poses only, in program order) and ``random`` (as many random reachable views
as NBV used). Reported per method: views, coverage@0.5/1/2 mm of the true wound surface, the
same coverage as a share of what reachable views can see at all, accuracy (distance of fused
VOI points to the true surface: mean / RMS / p95), joint travel, planning time per iteration
and the stop reason; for the hemisphere also how many of its views it needs to match NBV.

*Reachable-visible* wound surface: the union, over a dense deterministic set of poses (Fibonacci
directions in a cap about the wound normal × several standoffs across the PhoXi range) that the
view IK accepts, of the wound samples the scanner could measure from the pose the IK actually
reaches, roll included (true mesh, ray casting, camera + projector shadow + incidence rules:
``woundscan.nbv.metrics.visible_surface_mask``). It is what *any* strategy with this arm could scan.

*Oracle*: how much of that surface few views can see at best — the greedy set cover of the dense
reachable views' visibility matrix (``woundscan.nbv.metrics.greedy_view_cover``), free and starting from the
planner's own first view (the fair yardstick: the planner cannot choose its first view). Reported
as the share of RV after k views (k = 1..20, and at the seed's view count) and the views it needs for
98 % of RV, with where each pick looks from (standoff, polar angle, azimuth about the wound normal);
the planner's views get the same geometry and their own visible-share curve. Greedy is within
(1 - 1/e) of the best k views and usually close to them, not the optimum; and visibility is not
coverage at 1 mm (noise, registration), so it is an upper-ish yardstick for c1/RV, not a bound.

Ground truth and metrics are ``woundscan.nbv.metrics`` (area-uniform wound samples, coverage within
0.5/1/2 mm, distance of fused points to the true surface).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import Field

from woundscan.core.config import StrictModel
from woundscan.core.errors import ConfigError
from woundscan.drivers.phoxi.convert import native_to_scanframe
from woundscan.core.transforms import pose_error
from woundscan.nbv.baselines import cap_basis, dense_view_samples, hemisphere_views, random_views, reachable_views
from woundscan.nbv.metrics import GroundTruth, SurfaceSamples, accuracy, coverage, greedy_view_cover, visible_surface_mask
from woundscan.nbv.planner import NbvPlanner, PlannerConfig
from woundscan.nbv.types import Box, ViewHypothesis

COVERAGE_THRESHOLDS_MM = (0.5, 1.0, 2.0)


class EvalConfig(StrictModel):
    """Settings of one evaluation run (the CLI maps its flags onto these)."""

    resolution: Literal["half", "full"] = Field("half", description="PhoXi sim resolution (half = 1032×772)")
    seed: int = Field(0, ge=0, description="seeds the phantoms, the bench errors, joint noise and baselines")
    hand_eye_translation_m: float = Field(0.001, ge=0.0, le=0.05, description="injected hand-eye error")
    hand_eye_rotation_deg: float = Field(0.2, ge=0.0, le=10.0, description="injected hand-eye error")
    joint_offset_sigma_deg: float = Field(0.02, ge=0.0, le=2.0, description="true-kinematics joint-zero error σ")
    joint_noise_deg: float = Field(0.005, ge=0.0, le=1.0, description="measured-joint noise σ per reading")
    planner: PlannerConfig = PlannerConfig()
    detection_margin_m: float = Field(0.01, ge=0.0, le=0.2,
                                      description="the wound's bounding box is inflated by this (detector box)")
    baselines: bool = Field(True, description="also run the baselines")
    baseline_methods: tuple[Literal["hemisphere21", "random"], ...] = Field(
        ("hemisphere21", "random"), min_length=1, max_length=2, description="which baselines to run")
    random_views: int | None = Field(None, ge=1, le=100,
                                     description="random baseline view count (default: as many as NBV used)")
    reference_directions: int = Field(150, ge=1, le=5000,
                                      description="directions of the dense reachable-visible view set")
    reference_standoffs_m: tuple[float, ...] = Field((0.50, 0.65, 0.80, 0.95), min_length=1, max_length=10)
    reference_max_polar_deg: float = Field(80.0, gt=0.0, le=90.0,
                                           description="cap half-angle of the dense view set about the wound normal")
    reference_max_incidence_deg: float = Field(72.0, gt=0.0, lt=90.0,
                                               description="incidence limit of the reachable-visible reference "
                                                           "(the sim loses half the pixels at 68°)")
    gt_samples_per_mm2: float = Field(4.0, gt=0.0, le=50.0, description="density of the wound surface samples")
    gt_max_samples: int = Field(60000, ge=100, le=2_000_000)


# ----------------------------------------------------------------------------------------- bench

def _wound_geometry(scene, seed: int) -> tuple[NDArray, NDArray]:
    """Wound centre and outward normal (base frame): the phantom's own for built-ins, else from labels."""
    if scene.source.startswith("builtin:"):
        from woundscan.mocks.phantoms import phantom_geometry

        g = phantom_geometry(scene.source.split(":", 1)[1], seed)
        return np.asarray(g.wound_center_base, float), np.asarray(g.wound_normal_base, float)
    v = scene.vertices_base()
    wt = scene.triangles[scene.target_triangle_mask()]
    if len(wt) == 0:
        raise ConfigError(f"{scene.source}: the scene has no wound triangles (label >= 1)")
    center = v[np.unique(wt)].mean(axis=0)
    # the skin around the wound says which way is out: area-weighted triangle normals nearby
    radius = float(np.max(np.linalg.norm(v[np.unique(wt)] - center, axis=1))) * 1.5
    tri = v[scene.triangles]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    near = np.linalg.norm(tri.mean(axis=1) - center, axis=1) < radius
    n = cross[near].sum(axis=0)
    n /= np.linalg.norm(n)
    return center, n


def _wound_box(scene, margin_m: float) -> Box:
    v = scene.vertices_base()
    wv = v[np.unique(scene.triangles[scene.target_triangle_mask()])]
    return Box(wv.min(axis=0) - margin_m, wv.max(axis=0) + margin_m)


def wound_samples(truth: GroundTruth, cfg: EvalConfig) -> SurfaceSamples:
    """Area-uniform samples of the true wound surface (``woundscan.nbv.metrics``), capped at ``gt_max_samples``."""
    spacing = 1e-3 / math.sqrt(cfg.gt_samples_per_mm2)
    n = truth.wound_area_m2 / spacing ** 2
    if n > cfg.gt_max_samples:
        spacing *= math.sqrt(n / cfg.gt_max_samples)
    return truth.wound_samples(spacing_m=spacing, seed=cfg.seed)


@dataclass
class ScanRecord:
    index: int
    kind: str
    q: list[float]
    accepted: bool
    correction_mm: float
    correction_deg: float
    true_pose_error_mm: float  # registered pose vs true scanner pose
    true_pose_error_deg: float
    render_s: float
    register_s: float
    predicted_gain: int = 0  # the planner's Nv for this view (0 for the initial and baseline views)
    model_points_before: int = 0  # model points in the VOI when it was planned


class SimBench:
    """One scene on the simulated bench: true world + PhoXi sim + nominal kinematics and view IK."""

    def __init__(self, scene, cfg: EvalConfig) -> None:
        from woundscan.drivers.kinova.collision import CollisionModel, ViewIK, bench_obstacles
        from woundscan.drivers.kinova.kinematics import Gen3Kinematics
        from woundscan.mocks.phoxi_sim import PhoxiSim, PhoxiSimConfig
        from woundscan.mocks.world import SimErrorConfig, make_world

        self.scene = scene
        self.cfg = cfg
        errors = SimErrorConfig(hand_eye_translation_m=cfg.hand_eye_translation_m,
                                hand_eye_rotation_deg=cfg.hand_eye_rotation_deg,
                                joint_offset_sigma_deg=cfg.joint_offset_sigma_deg)
        self.world = make_world(scene, errors, seed=cfg.seed)
        self.sim_config = PhoxiSimConfig(resolution=cfg.resolution, time_scale=0.0)
        self.sim = PhoxiSim(self.world, self.sim_config, seed=cfg.seed)
        self.kin = Gen3Kinematics(self.world.calib_nominal)
        self.vertices_base = scene.vertices_base()
        self.gt = GroundTruth.from_scene(scene)
        collision = CollisionModel(self.kin, bench_obstacles())
        # the patient is an obstacle and the scanner keeps its standoff from the skin
        collision.set_cloud(self.vertices_base)
        self.ik = ViewIK(self.kin, collision, skin_points=self.vertices_base)
        self.new_ik_cache()

    def new_ik_cache(self) -> None:
        """Start a method from the same state as every other: no earlier IK solutions, the joint
        noise stream, the scanner's frame numbering (its noise) and the view index from the beginning
        (a baseline's figures must not depend on how many views or IK queries the methods before it
        took)."""
        self.kin.clear_cache()
        self.sim.restart_frames()
        self._rng = np.random.default_rng(np.random.SeedSequence([self.cfg.seed, 0xE7A1]))
        self._index = 0

    def scan(self, q: NDArray, kind: str, model) -> ScanRecord:
        from woundscan.nbv.convert import scan_to_view

        q = np.asarray(q, dtype=np.float64)
        self.world.set_joint_positions(q)
        q_meas = q + self._rng.normal(0.0, math.radians(self.cfg.joint_noise_deg), size=q.shape)
        T_prior = self.kin.fk_frame(q_meas, "scanner")
        t0 = time.perf_counter()
        native = self.sim.render()
        frame = native_to_scanframe(native, self.sim.intrinsics, device=self.sim.name)
        t_render = time.perf_counter() - t0
        idx = self._index
        self._index += 1
        view = scan_to_view(frame, idx, T_prior)
        res = model.add_view(view)
        T_reg = res.T_base_scanner if res.accepted else T_prior
        dt, dr = pose_error(T_reg, self.world.T_base_scanner_true)
        return ScanRecord(idx, kind, q.tolist(), bool(res.accepted), res.correction_translation_m * 1e3,
                          math.degrees(res.correction_rotation_rad), dt * 1e3, math.degrees(dr), t_render,
                          res.time_s)

    def achieved_pose(self, q: NDArray) -> NDArray[np.float64]:
        """The nominal scanner pose of a joint solution (the roll about the axis is the IK's choice)."""
        return self.kin.fk_frame(np.asarray(q, dtype=np.float64), "scanner")


# ----------------------------------------------------------------------------------------- metrics

@dataclass
class CloudMetrics:
    coverage: dict[str, float]  # "0.5", "1", "2" (mm) → share of the wound surface
    coverage_of_reachable: dict[str, float]  # same, as a share of the reachable-visible surface
    accuracy_mean_mm: float
    accuracy_rms_mm: float
    accuracy_p95_mm: float


@dataclass
class Metrics:
    """``absolute``: the fused cloud as delivered, in the base frame (DESIGN.md metrics).
    ``aligned``: the same cloud after one rigid ICP fit to the true surface — it removes the offset
    every view inherits from the first view's prior pose (hand-eye + kinematic error, which no
    registration can observe), leaving what the views and their registration to each other achieved."""

    views: int
    accepted: int
    fused_points: int
    absolute: CloudMetrics
    aligned: CloudMetrics
    alignment_mm: float  # translation of that rigid fit
    alignment_deg: float

    @property
    def coverage(self) -> dict[str, float]:
        return self.absolute.coverage


def _key(t: float) -> str:
    return f"{t:g}"


def _cloud_metrics(points: NDArray, gt: GroundTruth, samples: SurfaceSamples, rv_mask: NDArray[np.bool_]
                   ) -> CloudMetrics:
    th = tuple(t * 1e-3 for t in COVERAGE_THRESHOLDS_MM)
    cov = coverage(samples, points, th)
    cov_rv = coverage(samples, points, th, mask=rv_mask)  # covered ∩ RV as a share of RV
    acc = accuracy(points, gt)
    return CloudMetrics({_key(t): f for t, f in zip(COVERAGE_THRESHOLDS_MM, cov.fractions)},
                        {_key(t): f for t, f in zip(COVERAGE_THRESHOLDS_MM, cov_rv.fractions)},
                        acc.mean_m * 1e3, acc.rms_m * 1e3, acc.p95_m * 1e3)


def align_to_truth(points: NDArray, truth) -> NDArray[np.float64]:
    """Rigid transform (point-to-plane ICP, Open3D) taking ``points`` onto the true surface samples."""
    import open3d as o3d

    if len(points) < 10:
        return np.eye(4)
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    est = o3d.pipelines.registration.TransformationEstimationPointToPlane()
    crit = o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=60)
    T = np.eye(4)
    for dist in (0.005, 0.002):
        T = o3d.pipelines.registration.registration_icp(src, truth, dist, T, est, crit).transformation
    return np.asarray(T)


def truth_cloud(bench: "SimBench", box: Box, seed: int, per_mm2: float = 4.0):
    """Dense samples (with normals) of the true scene surface inside ``box``, as an Open3D cloud."""
    import open3d as o3d

    v = bench.vertices_base
    t = bench.scene.triangles
    keep = box.contains(v[t].mean(axis=1))
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(t[keep]))
    mesh.remove_unreferenced_vertices()
    mesh.compute_triangle_normals()
    n = int(max(1000, min(400000, mesh.get_surface_area() * 1e6 * per_mm2)))
    o3d.utility.random.seed(seed)
    return mesh.sample_points_uniformly(n, use_triangle_normal=True)


def evaluate_model(model, bench: SimBench, samples: SurfaceSamples, rv_mask: NDArray[np.bool_], n_views: int,
                   truth=None) -> Metrics:
    from woundscan.core.transforms import apply

    fused = model.fused_cloud(voxel_m=0.001)
    absolute = _cloud_metrics(fused.points, bench.gt, samples, rv_mask)
    T = align_to_truth(fused.points, truth) if truth is not None else np.eye(4)
    aligned = _cloud_metrics(apply(T, fused.points) if len(fused) else fused.points, bench.gt, samples, rv_mask)
    dt, dr = pose_error(T, np.eye(4))
    return Metrics(n_views, len(model.views), len(fused), absolute, aligned, dt * 1e3, math.degrees(dr))


@dataclass
class DenseViews:
    """The dense reachable view set: the poses the IK reached and what each can measure."""

    poses: list[NDArray]  # achieved T_base_scanner of each reachable pose
    visible: NDArray[np.bool_]  # len(poses) × samples (``visible_surface_mask(..., per_view=True)``)
    tried: int

    @property
    def mask(self) -> NDArray[np.bool_]:
        return self.visible.any(axis=0)


def dense_reachable_views(bench: SimBench, samples: SurfaceSamples, center: NDArray, normal: NDArray,
                          cfg: EvalConfig) -> DenseViews:
    """The dense reference poses the view IK reaches, with their per-view visibility matrix."""
    poses = dense_view_samples(center, normal, tuple(cfg.reference_standoffs_m), cfg.reference_directions,
                               math.radians(cfg.reference_max_polar_deg))
    reached = []
    q_prev = None
    for h in poses:
        q = bench.ik.solve(h.T_base_scanner, q_prev)
        if q is None:
            continue
        q_prev = q
        reached.append(bench.achieved_pose(q))
    return DenseViews(reached, _visible(bench, samples, reached, cfg), len(poses))


def _visible(bench: SimBench, samples: SurfaceSamples, poses: list[NDArray], cfg: EvalConfig) -> NDArray[np.bool_]:
    return visible_surface_mask(samples, bench.gt, poses, intrinsics=bench.sim.intrinsics,
                                range_m=(bench.sim_config.range_min_m, bench.sim_config.range_max_m),
                                max_incidence_deg=cfg.reference_max_incidence_deg, per_view=True)


def reachable_visible(bench: SimBench, samples: SurfaceSamples, center: NDArray, normal: NDArray,
                      cfg: EvalConfig) -> tuple[NDArray[np.bool_], int, int]:
    """(mask of wound samples some reachable view can measure, reachable poses, poses tried)."""
    dense = dense_reachable_views(bench, samples, center, normal, cfg)
    return dense.mask, len(dense.poses), dense.tried


def view_geometry(T: NDArray, center: NDArray, normal: NDArray) -> dict[str, float]:
    """Where a scanner pose looks from, about the wound: standoff of the eye from the wound centre,
    polar angle of the eye from the wound normal and its azimuth in ``woundscan.nbv.baselines``' cap basis
    (the same basis the dense directions are laid out in), in m and degrees."""
    n, e1, e2 = cap_basis(normal)
    d = np.asarray(T, dtype=np.float64)[:3, 3] - np.asarray(center, dtype=np.float64)
    r = float(np.linalg.norm(d))
    u = d / max(r, 1e-12)
    return {"standoff_m": r, "polar_deg": math.degrees(math.acos(float(np.clip(u @ n, -1.0, 1.0)))),
            "azimuth_deg": math.degrees(math.atan2(float(u @ e2), float(u @ e1))) % 360.0}


ORACLE_CURVE_VIEWS = 20
ORACLE_TARGET_SHARE = 0.98


def oracle_report(dense: DenseViews, first_view: NDArray[np.bool_] | None, first_pose: NDArray | None,
                  center: NDArray, normal: NDArray) -> dict[str, Any]:
    """The greedy view cover of the reachable-visible surface from the dense reachable views
    (``woundscan.nbv.metrics.greedy_view_cover``): ``free`` picks every view, ``fair`` starts from the planner's
    own first view (``first_view``: its visibility row; the planner cannot choose it). Per variant: the
    share of RV seen after k = 1..20 views, the views it needs for 98 % of RV and for all of it, and
    where each pick looks from. Greedy, so near the best k views but not the optimum; visibility, so
    an upper-ish yardstick for c1/RV (noise and registration lose some of what a view sees)."""
    rv = dense.mask
    out: dict[str, Any] = {"dense_views": len(dense.poses), "rv_samples": int(rv.sum())}
    variants: list[tuple[str, NDArray[np.bool_], list[NDArray], int | None]] = [
        ("free", dense.visible, dense.poses, None)]
    if first_view is not None and first_pose is not None:
        # only RV counts: the share is of what the dense set sees, as c1/RV is
        variants.append(("fair", np.vstack([first_view[None, :] & rv, dense.visible]),
                         [first_pose] + list(dense.poses), 0))
    for name, m, poses, first in variants:
        cov = greedy_view_cover(m[:, rv], first=first)
        total = int(rv.sum())
        picks = []
        for k, i in enumerate(cov.order[:ORACLE_CURVE_VIEWS]):
            g = view_geometry(poses[i], center, normal)
            picks.append({"row": int(i) - (1 if first is not None else 0),  # dense index; -1 = planner's first
                          "gain": cov.seen[k] - (cov.seen[k - 1] if k else 0), **g})
        out[name] = {"curve": [cov.share_after(k) if total else 0.0 for k in range(1, ORACLE_CURVE_VIEWS + 1)],
                     "views_to_98": cov.views_to(ORACLE_TARGET_SHARE) if total else None,
                     "views_to_all": len(cov.order) if total else None,  # greedy goes on until RV is seen
                     "picks": picks}
    return out


# ----------------------------------------------------------------------------------------- runs

@dataclass
class MethodResult:
    method: str
    metrics: Metrics
    joint_travel_rad: float
    plan_time_per_iter_s: float | None
    plan_time_max_s: float | None
    stop_reason: str
    scans: list[ScanRecord] = field(default_factory=list)
    coverage_curve_1mm: list[float] = field(default_factory=list)  # aligned, after each view
    extra: dict[str, Any] = field(default_factory=dict)
    # covered at 1 mm as a share of the reachable-visible surface, after each view: as fused (base
    # frame) and after the rigid fit to the truth; what a planner achieved with k views
    rv_curve_1mm: list[float] = field(default_factory=list)
    rv_curve_1mm_aligned: list[float] = field(default_factory=list)

    def rv_at(self, n_views: int | None, aligned: bool = False) -> float | None:
        """c1/RV after ``n_views`` views (the last value if the method took fewer)."""
        curve = self.rv_curve_1mm_aligned if aligned else self.rv_curve_1mm
        if n_views is None or not curve:
            return None
        return curve[min(n_views, len(curve)) - 1]


def _travel(qs: list[NDArray]) -> float:
    return float(sum(np.abs(np.asarray(b) - np.asarray(a)).sum() for a, b in zip(qs[:-1], qs[1:])))


class _Curves:
    """Coverage@1 mm of the model as it stands after each view: of the whole wound (aligned to the
    truth when ``truth`` is given, as ``coverage_curve_1mm`` always was) and of the reachable-visible
    surface, as fused and aligned."""

    def __init__(self, samples: SurfaceSamples, rv_mask: NDArray[np.bool_], truth=None) -> None:
        self.samples, self.rv_mask, self.truth = samples, rv_mask, truth
        self.whole: list[float] = []
        self.rv: list[float] = []
        self.rv_aligned: list[float] = []

    def add(self, model) -> None:
        from woundscan.core.transforms import apply

        fused = model.fused_cloud(voxel_m=0.001)
        if not len(fused):
            self.whole.append(0.0)
            self.rv.append(0.0)
            self.rv_aligned.append(0.0)
            return
        aligned = fused.points if self.truth is None else apply(align_to_truth(fused.points, self.truth),
                                                               fused.points)
        self.whole.append(coverage(self.samples, aligned, (1e-3,)).fractions[0])
        self.rv.append(coverage(self.samples, fused.points, (1e-3,), mask=self.rv_mask).fractions[0])
        self.rv_aligned.append(coverage(self.samples, aligned, (1e-3,), mask=self.rv_mask).fractions[0])

    def into(self, result: "MethodResult") -> "MethodResult":
        result.coverage_curve_1mm = self.whole
        result.rv_curve_1mm = self.rv
        result.rv_curve_1mm_aligned = self.rv_aligned
        return result


def run_nbv(bench: SimBench, detection_box: Box, center: NDArray, normal: NDArray, samples: SurfaceSamples,
            rv_mask: NDArray, cfg: EvalConfig, truth=None) -> MethodResult:
    from woundscan.nbv.model import ReconstructionModel

    bench.new_ik_cache()
    model = ReconstructionModel(detection_box)
    planner = NbvPlanner(cfg.planner, bench.ik)
    t_start = time.perf_counter()
    result = planner.initial_view(center, normal)
    scans: list[ScanRecord] = []
    qs: list[NDArray] = []
    plan_times: list[float] = []
    curves = _Curves(samples, rv_mask, truth)
    q_meas = None
    while result.next_view is not None:
        q = np.asarray(result.next_view.q)
        qs.append(q)
        n_before = len(model.points) if model.views else 0
        rec = bench.scan(q, result.next_view.kind, model)
        rec.predicted_gain = int(result.next_view.visible)
        rec.model_points_before = int(n_before)
        scans.append(rec)
        curves.add(model)
        q_meas = q
        result = planner.plan(model, elapsed_s=time.perf_counter() - t_start, q_current=q_meas)
        if "total" in result.timings_s:
            plan_times.append(result.timings_s["total"])
    metrics = evaluate_model(model, bench, samples, rv_mask, len(scans), truth)
    return curves.into(MethodResult(
        "nbv", metrics, _travel(qs), float(np.mean(plan_times)) if plan_times else None,
        float(np.max(plan_times)) if plan_times else None, result.stop.reason, scans,
        extra={"dplanes_total": len(planner.dplanes.planes),
               "dplanes_retired": sum(p.retired for p in planner.dplanes.planes),
               "kinds": [s.kind for s in scans],
               # where the final model sits: the absolute figures depend on whether the in-scan
               # hand-eye estimate was applied (the aligned ones do not)
               "hand_eye_applied": bool(model.last_anchor and model.last_anchor.hand_eye_estimated),
               "anchor_reason": model.last_anchor.reason if model.last_anchor else "no view"}))


def run_fixed(name: str, bench: SimBench, views: list[ViewHypothesis], detection_box: Box, samples: SurfaceSamples,
              rv_mask: NDArray, stop_reason: str, truth=None) -> MethodResult:
    from woundscan.nbv.model import ReconstructionModel

    model = ReconstructionModel(detection_box)
    scans, qs = [], []
    curves = _Curves(samples, rv_mask, truth)
    for v in views:
        qs.append(np.asarray(v.q))
        scans.append(bench.scan(v.q, v.kind, model))
        curves.add(model)
    metrics = evaluate_model(model, bench, samples, rv_mask, len(scans), truth)
    return curves.into(MethodResult(name, metrics, _travel(qs), None, None, stop_reason, scans))


@dataclass
class SceneReport:
    scene: str
    seed_view_count: int | None
    wound_samples: int
    reachable_visible_share: float
    reference_poses_reachable: int
    reference_poses_total: int
    hemisphere_reachable: int | None
    hemisphere_views_to_match_nbv: int | None  # None: never reached NBV's coverage@1 mm
    methods: list[MethodResult]
    time_s: float
    # the greedy view cover of RV from the dense reachable views (``oracle_report``)
    oracle: dict[str, Any] = field(default_factory=dict)

    def oracle_at(self, n_views: int | None, variant: str = "fair") -> float | None:
        """Share of RV the oracle's first ``n_views`` views see (None without that variant or count)."""
        curve = self.oracle.get(variant, {}).get("curve")
        if n_views is None or not curve:
            return None
        return curve[min(n_views, len(curve)) - 1]


def evaluate_scene(scene_name_or_path: str, cfg: EvalConfig, log=print) -> SceneReport:
    from woundscan.mocks.phantoms import list_phantoms, resolve_scene

    t0 = time.perf_counter()
    scene = resolve_scene(scene_name_or_path, cfg.seed)
    seed_views = {p.name: p.seed_view_count for p in list_phantoms()}.get(scene_name_or_path)
    bench = SimBench(scene, cfg)
    center, normal = _wound_geometry(scene, cfg.seed)
    box = _wound_box(scene, cfg.detection_margin_m)
    samples = wound_samples(bench.gt, cfg)
    dense = dense_reachable_views(bench, samples, center, normal, cfg)
    rv, n_reach, n_ref = dense.mask, len(dense.poses), dense.tried
    log(f"[{scene.name}] reachable-visible {rv.mean():.1%} of the wound from {n_reach}/{n_ref} reachable poses")

    truth = truth_cloud(bench, box.inflated(0.02), cfg.seed)
    methods = [run_nbv(bench, box, center, normal, samples, rv, cfg, truth)]
    nbv = methods[0]
    plan_s = ("-" if nbv.plan_time_per_iter_s is None else
              f"{nbv.plan_time_per_iter_s:.3f} s per iteration (max {nbv.plan_time_max_s:.3f} s)")
    log(f"[{scene.name}] nbv: {nbv.metrics.views} views, cov@1mm {nbv.metrics.absolute.coverage['1']:.1%} "
        f"(aligned {nbv.metrics.aligned.coverage['1']:.1%}), stop {nbv.stop_reason}; planning {plan_s}")
    # what the planner's own poses could measure (the same visibility rules as RV): separates views
    # that look from the wrong place from views whose points fusion/registration lost
    nbv_poses = [bench.achieved_pose(np.asarray(sc.q)) for sc in nbv.scans]
    nbv_vis = _visible(bench, samples, nbv_poses, cfg) if nbv_poses else np.zeros((0, len(samples)), bool)
    n_rv = max(1, int(rv.sum()))
    nbv.extra["rv_visible_curve"] = [float((nbv_vis[:k + 1].any(axis=0) & rv).sum() / n_rv)
                                     for k in range(len(nbv_poses))]
    nbv.extra["view_geometry"] = [view_geometry(T, center, normal) for T in nbv_poses]
    oracle = oracle_report(dense, nbv_vis[0] if nbv_poses else None, nbv_poses[0] if nbv_poses else None,
                           center, normal)
    k_seed = seed_views
    log(f"[{scene.name}] oracle (greedy cover of RV from {n_reach} dense views): "
        + ", ".join(f"{v} {_pct(oracle[v]['curve'][k_seed - 1] if k_seed else None)} @seed, "
                    f"{oracle[v]['views_to_98']} views to 98 %" for v in ("fair", "free") if v in oracle))
    hemi_reach = hemi_match = None
    if cfg.baselines and "hemisphere21" in cfg.baseline_methods:
        bench.new_ik_cache()
        hemi = reachable_views(hemisphere_views(center, normal), bench.ik)
        hemi_reach = len(hemi)
        methods.append(run_fixed("hemisphere21", bench, hemi, box, samples, rv, "program_end", truth))
        target = nbv.metrics.aligned.coverage["1"]
        hemi_match = next((i + 1 for i, c in enumerate(methods[-1].coverage_curve_1mm) if c >= target - 1e-9),
                          None)
        log(f"[{scene.name}] hemisphere21: {hemi_reach}/21 reachable, needs "
            f"{hemi_match if hemi_match else '>' + str(hemi_reach)} views for NBV's coverage")
    if cfg.baselines and "random" in cfg.baseline_methods:
        bench.new_ik_cache()
        n_rand = cfg.random_views or max(1, nbv.metrics.views)
        rnd = random_views(center, normal, n_rand, bench.ik, np.random.default_rng(cfg.seed),
                           max_polar_rad=math.radians(60.0))
        methods.append(run_fixed("random", bench, rnd, box, samples, rv, "program_end", truth))
    return SceneReport(scene.name, seed_views, len(samples), float(rv.mean()), n_reach, n_ref, hemi_reach, hemi_match,
                       methods, time.perf_counter() - t0, oracle)


def default_scenes() -> list[str]:
    from woundscan.mocks.phantoms import phantom_names

    return phantom_names()


def run_eval(scenes: list[str] | None, cfg: EvalConfig, log=print) -> list[SceneReport]:
    return [evaluate_scene(s, cfg, log) for s in (scenes or default_scenes())]


# ----------------------------------------------------------------------------------------- output

def format_table(reports: list[SceneReport]) -> str:
    head = (f"{'scene':<20} {'method':<12} {'views':>5} {'seed':>4} {'RV':>6} {'cov.5':>6} {'cov1':>6} {'cov2':>6} "
            f"{'c1/RV':>6} {'rms':>6} | {'a.cov1':>6} {'a.c1/RV':>7} {'a.rms':>6} | {'@seed':>6} {'a.@seed':>7} | "
            f"{'or@seed':>7} {'or98':>4} | {'travel':>6} stop")
    lines = [head, "-" * len(head)]
    for r in reports:
        for m in r.methods:
            a, al = m.metrics.absolute, m.metrics.aligned
            seed = str(r.seed_view_count) if (r.seed_view_count is not None and m.method == "nbv") else ""
            # the oracle is per scene: on the NBV row, the cover that starts from the planner's first view
            o_seed = _pct(r.oracle_at(r.seed_view_count)) if m.method == "nbv" and r.oracle else ""
            o98 = "" if m.method != "nbv" or "fair" not in r.oracle else str(r.oracle["fair"]["views_to_98"] or "-")
            lines.append(
                f"{r.scene:<20} {m.method:<12} {m.metrics.views:>5} {seed:>4} {r.reachable_visible_share:>6.1%} "
                f"{a.coverage['0.5']:>6.1%} {a.coverage['1']:>6.1%} {a.coverage['2']:>6.1%} "
                f"{a.coverage_of_reachable['1']:>6.1%} {a.accuracy_rms_mm:>6.3f} | {al.coverage['1']:>6.1%} "
                f"{al.coverage_of_reachable['1']:>7.1%} {al.accuracy_rms_mm:>6.3f} | "
                f"{_pct(m.rv_at(r.seed_view_count)):>6} {_pct(m.rv_at(r.seed_view_count, aligned=True)):>7} | "
                f"{o_seed:>7} {o98:>4} | {m.joint_travel_rad:>6.2f} {m.stop_reason}"
                + ("" if "hand_eye_applied" not in m.extra else
                   f" (hand-eye {'applied' if m.extra['hand_eye_applied'] else 'not applied'})"))
        if r.hemisphere_reachable is not None:
            match = r.hemisphere_views_to_match_nbv
            lines.append(f"{'':<20} hemisphere21: {r.hemisphere_reachable}/21 reachable; views it needs to match "
                         f"NBV's aligned coverage@1mm: {match if match is not None else 'never'}")
    lines.append("RV = share of the true wound surface any reachable view can measure; cov.5/cov1/cov2 = share with a "
                 "fused point within 0.5/1/2 mm (base frame); c1/RV = covered at 1 mm as a share of RV; rms = fused "
                 "VOI points to the true surface (mm); a.* = the same after one rigid fit of the cloud to the truth "
                 "(removes the first view's calibration offset); @seed / a.@seed = c1/RV / a.c1/RV after the seed's view "
                 "count (after all views if the method took fewer); or@seed = share of RV the oracle's first seed-count views "
                 "can see (greedy set cover of RV from the dense reachable views, starting from the planner's first "
                 "view: an upper-ish yardstick for a.@seed, near-best but not the optimum; the JSON's oracle has the "
                 "free-first-view cover too and the curves for 1-20 views); or98 = oracle views to see 98 % of RV; "
                 "hand-eye = whether the final model uses the in-scan "
                 "hand-eye estimate (the JSON's anchor_reason says why not); travel = summed |dq| between views (rad); "
                 "seed = views seed 000 needed for this wound. Planning times vary from run to run, so they are "
                 "in the progress log and the JSON, not here: the table is the same every run")
    return "\n".join(lines)


def _pct(f: float | None) -> str:
    return "-" if f is None else f"{f:.1%}"


def reports_to_json(reports: list[SceneReport], cfg: EvalConfig) -> dict:
    return {"config": json.loads(cfg.model_dump_json()), "scenes": [asdict(r) for r in reports]}


def write_json(path: str | Path, reports: list[SceneReport], cfg: EvalConfig) -> None:
    Path(path).write_text(json.dumps(reports_to_json(reports, cfg), indent=1), encoding="utf-8")
