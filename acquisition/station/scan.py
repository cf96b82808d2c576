"""One scan, seed 001 sections 3–5, as an explicit sequence of stages:

initial RGB-D capture → wound detection → 3D wound centre and volume of interest → initial pose
perpendicular to the skin at the scanner's best standoff → NBV loop (move through the safety gate,
RGB + PhoXi scan, colour and masks onto the scan, register and fuse, plan) → finalize (1 mm fused
cloud, bundle, recording).

Every stage can end the scan: an abort (operator), a safety stop (the supervisor latched SAFE), a
device fault or a planning stop. Whatever ends it, the views acquired so far stay in the bundle
and the recording, and the arm is left stopped. Heavy work runs in threads so the event loop stays
free for keep-alives, the supervisor and telemetry.
"""

from __future__ import annotations

import asyncio
import enum
import logging
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from woundscan.acquisition.transport import schemas
from woundscan.acquisition.recording.bundle import BundleCloud, BundleWriter, new_scan_id
from woundscan.acquisition.station.compute import ComputeError, ComputeWorker, ScanSetup, ViewOutcome
from woundscan.acquisition.station.detection import Detection, WoundDetector
from woundscan.acquisition.station.localize import LocalizationError, WoundLocation, locate_wound
from woundscan.acquisition.recording.recorder import Recorder
from woundscan.acquisition.settings import WoundscanConfig
from woundscan.core.errors import DeviceError, WoundscanError
from woundscan.drivers.kinova.client import ArmAborted, ArmClient
from woundscan.drivers.kinova.collision import ViewIKConfig
from woundscan.drivers.kinova.kinematics import Gen3Kinematics
from woundscan.drivers.kinova.motion import MotionError, plan_within
from woundscan.core.sensors import RgbdCamera, Scanner
from woundscan.core.types import Calibration, RgbdFrame, ScanFrame
from woundscan.nbv.types import RegistrationResult, ViewHypothesis
from woundscan.safety.gate import GateContext, GateRejection, TrajectoryGate
from woundscan.safety.limits import SafetyError
from woundscan.safety.supervisor import Supervisor

log = logging.getLogger(__name__)
# stages that run beside the serial ones, and what they overlap
OVERLAPPED_STAGES = {"write": "the next plan and move (view bundle entry and recording, in view order)"}
HOLD_SPREAD_WARN_RAD = 0.002  # joints moving this much during a scan blur it (~1 mm at the scanner)

JOINT_NAMES = [f"joint_{i}" for i in range(1, 8)]


class Stage(str, enum.Enum):
    INITIAL_CAPTURE = "initial_capture"
    DETECT = "detect"
    LOCATE = "locate"
    INITIAL_POSE = "initial_pose"
    MOVE = "move"
    ACQUIRE = "acquire"
    REGISTER = "register"
    PLAN = "plan"
    FINALIZE = "finalize"
    DONE = "done"


class ScanEnded(WoundscanError):
    """Raised inside a scan to end it early; ``reason`` is recorded as the termination reason."""

    def __init__(self, reason: str, detail: str = "", fault: bool = False) -> None:
        self.reason = reason
        self.detail = detail
        self.fault = fault
        super().__init__(f"{reason}: {detail}" if detail else reason)


class BundleWriteFailed(WoundscanError):
    """A view could not be written to the bundle or the recording (disk full, I/O error)."""

    def __init__(self, what: str, cause: OSError) -> None:
        super().__init__(f"writing {what} to the bundle failed: {cause}")


class ViewRefused(WoundscanError):
    """The safety gate (or the motion planner) refused the move to a view; the arm did not move."""


MAX_REFUSED_MOVES = 3


@dataclass
class ScanRequest:
    max_views: int | None = None
    time_budget_s: float | None = None
    request_id: str | None = None
    # who asked for this scan's budgets, recorded in the manifest (e.g. "cmd/start", "woundscan scan --max-views")
    source: str = "request"


@dataclass
class Progress:
    stage: Stage
    view: int
    elapsed_s: float
    coverage_estimate: float | None = None
    message: str = ""


@dataclass
class ViewRecord:
    index: int
    q_measured: np.ndarray
    T_base_flange: np.ndarray
    registration: RegistrationResult
    hypothesis: ViewHypothesis
    points: int
    timings_s: dict[str, float]
    progress: float | None = None  # the truth-free progress figure after this view (woundscan.nbv.progress)


@dataclass
class ScanOutcome:
    scan_id: str
    bundle_dir: Path
    reason: str
    completed: bool  # the NBV loop ended by one of its own stop rules and the bundle is complete
    fault: str = ""
    views: list[ViewRecord] = field(default_factory=list)
    rejected_views: int = 0
    timings_s: dict[str, float] = field(default_factory=dict)
    planning_s: list[float] = field(default_factory=list)
    joint_travel_rad: float = 0.0
    fused_points: int = 0
    wall_time_s: float = 0.0
    loop_lag: dict[str, float] = field(default_factory=dict)
    metrics: dict[str, Any] = field(default_factory=dict)  # simulated bench: against ground truth
    published: dict[str, int] = field(default_factory=dict)
    recorded: dict[str, int] = field(default_factory=dict)
    patient_hold: dict[str, Any] = field(default_factory=dict)  # ScanRun.patient_hold()


# Planner stop reasons that mean "the scan is complete" (seed 001's rules and our budgets).
COMPLETE_REASONS = {"no_hypotheses", "none_reachable", "all_too_similar", "view_budget", "time_budget"}


@dataclass
class StationContext:
    """Everything a scan uses. Built once by the daemon; a scan never constructs devices."""

    cfg: WoundscanConfig
    arm: ArmClient
    scanner: Scanner
    camera: RgbdCamera
    detector: WoundDetector
    kinematics: Gen3Kinematics
    compute: ComputeWorker
    gate: TrajectoryGate
    supervisor: Supervisor
    calibration: Calibration  # nominal
    publish: Callable[[str, Any], None] = lambda topic, msg: None
    sim_info: dict[str, Any] | None = None  # simulated bench: scene name, ground truth hook
    evaluate: Callable[[np.ndarray, Any], Awaitable[dict[str, Any]]] | None = None  # sim: metrics vs truth


def gated_trajectory(ctx: StationContext, q_from: np.ndarray, q_to: np.ndarray, skin_points: np.ndarray | None,
                     label: str, info: dict[str, Any] | None = None):
    """The one way a station move is made: planned with Ruckig at the joint limits of ``[motion]`` (whose
    speeds keep the watchdog stop within its bound), slowed just enough that the gate's patient-zone
    speed is at most 1 − ``motion.patient_speed_margin`` of its limit, then checked by the gate, which
    stays the judge (raises MotionError or GateRejection). ``info``, if given, receives the retiming
    (duration, ratios, scales, joint travel). Blocking: call it with ``asyncio.to_thread``."""
    gctx = GateContext(skin_points=skin_points, label=label)
    timed = plan_within(q_from, q_to, ctx.cfg.motion, lambda tr: ctx.gate.speed_ratio(tr, gctx), dt=0.01,
                        near_patient=True)
    if info is not None:
        info.update(timed.summary())
    return ctx.gate.check(timed.trajectory, q_from, gctx)


class ScanRun:
    def __init__(self, ctx: StationContext, request: ScanRequest | None = None,
                 on_progress: Callable[[Progress], None] | None = None) -> None:
        self.ctx = ctx
        self.cfg = ctx.cfg
        self.request = request or ScanRequest()
        self._on_progress = on_progress or (lambda p: None)
        self.scan_id = new_scan_id()
        self._abort = asyncio.Event()
        self._abort_reason = ""
        self.stage = Stage.INITIAL_CAPTURE
        self.views: list[ViewRecord] = []
        self.rejected = 0
        self.refused_moves = 0  # views the gate refused to move to: not taken, not in the view budget
        self.coverage_estimate: float | None = None
        self._t0 = time.monotonic()
        self._bundle: BundleWriter | None = None
        self._recorder: Recorder | None = None
        self._recording = True  # False once the scan's recording is being closed
        self._preview: np.ndarray = np.zeros((0, 3))
        self._skin_points: np.ndarray | None = None
        self.timings: dict[str, float] = {}
        self._writes: asyncio.Future[None] | None = None  # the newest queued bundle write (they chain)
        self._bundle_voi = None
        # the patient's time (issue 18.6): first capture (the initial RGB-D frame the wound is located
        # in) to the end of the last PhoXi scan, and what the stages took inside that window
        self._t_first_capture: float | None = None
        self._t_last_capture: float | None = None
        self._events: list[tuple[str, float, float]] = []  # (stage, start, end) perf_counter
        self._last_motion: dict[str, Any] = {}

    # ------------------------------------------------------------------ control
    def abort(self, reason: str) -> None:
        if not self._abort.is_set():
            self._abort_reason = reason
            self._abort.set()

    @property
    def elapsed_s(self) -> float:
        return time.monotonic() - self._t0

    def _progress(self, stage: Stage, message: str = "") -> None:
        self.stage = stage
        log.debug("stage %s at %.2f s: %s", stage.value, self.elapsed_s, message)
        self._on_progress(Progress(stage, len(self.views), self.elapsed_s, self.coverage_estimate, message))

    def _check_abort(self) -> None:
        sup = self.ctx.supervisor
        if sup.is_safe_state:
            raise ScanEnded("safety_stop", sup.reason, fault=True)
        if self._abort.is_set():
            raise ScanEnded("aborted", self._abort_reason)

    async def _interruptible(self, aw):
        """Await ``aw`` but end early on abort or a safety stop (the arm is stopped by whoever tripped)."""
        task = asyncio.ensure_future(aw)
        waiter = asyncio.ensure_future(self._abort.wait())
        try:
            done, _ = await asyncio.wait({task, waiter}, return_when=asyncio.FIRST_COMPLETED)
            if task in done:
                return task.result()
            task.cancel()
            try:
                await task
            except (asyncio.CancelledError, Exception):
                pass
            self._check_abort()
            raise ScanEnded("aborted", self._abort_reason)
        finally:
            waiter.cancel()

    def budget(self) -> dict[str, Any]:
        """The scan's budgets and who set each: the request's, else the station config's planner section.
        ``views_taken`` counts views scanned (accepted or rejected by registration); a view whose move
        the gate refused was not taken (``views_refused_by_gate``) and is not in the budget."""
        def who(value, name: str) -> str:
            if value is None:
                return f"config planner.{name}"
            return f"{self.request.source} (request_id {self.request.request_id})" if self.request.request_id \
                else self.request.source
        p = self.cfg.planner
        return {"max_views": self.request.max_views if self.request.max_views is not None else p.max_views,
                "max_views_set_by": who(self.request.max_views, "max_views"),
                "time_budget_s": self.request.time_budget_s if self.request.time_budget_s is not None
                else p.time_budget_s,
                "time_budget_s_set_by": who(self.request.time_budget_s, "time_budget_s"),
                "views_taken": len(self.views) + self.rejected, "views_refused_by_gate": self.refused_moves}

    def _timed(self, key: str, dt: float) -> None:
        self.timings[key] = self.timings.get(key, 0.0) + dt
        self._events.append((key, time.perf_counter() - dt, time.perf_counter()))

    def patient_hold(self) -> dict[str, Any]:
        """``patient_hold_s`` (first to last capture) and its stage breakdown: the part of each timed
        stage inside that window (the last plan, the bundle and the final fusion come after it)."""
        if self._t_first_capture is None or self._t_last_capture is None:
            return {"patient_hold_s": None, "stages_s": {}}
        a, b = self._t_first_capture, self._t_last_capture
        stages: dict[str, float] = {}
        behind: dict[str, float] = {}
        for key, t0, t1 in self._events:
            inside = min(t1, b) - max(t0, a)
            if inside > 0:
                into = behind if key in OVERLAPPED_STAGES else stages
                into[key] = into.get(key, 0.0) + inside
        hold = b - a
        out = {k: round(v, 3) for k, v in sorted(stages.items(), key=lambda kv: -kv[1])}
        out["other"] = round(max(0.0, hold - sum(stages.values())), 3)
        return {"patient_hold_s": round(hold, 3), "stages_s": out,
                "from": "initial RGB-D capture", "to": "end of the last PhoXi scan",
                # stages that ran while the arm moved or planned (issue 18.4): not in the sum above
                "overlapped": [{"stage": k, "inside_s": round(v, 3), "with": OVERLAPPED_STAGES[k]}
                               for k, v in behind.items()]}

    # ------------------------------------------------------------------ the scan
    async def run(self) -> ScanOutcome:
        ctx, cfg = self.ctx, self.cfg
        out_dir = Path(cfg.station.out_dir)
        def open_outputs() -> tuple[BundleWriter, Recorder]:
            # file creation, fsyncs and version lookups: tens of ms, so not on the event loop
            bundle = BundleWriter(out_dir / self.scan_id, self.scan_id, config=cfg.model_dump(mode="json"),
                                  calibration=ctx.calibration, sim=ctx.sim_info)
            recorder = Recorder(bundle.recording_path, cfg.recorder).start()
            recorder.add_metadata("scan", {"scan_id": self.scan_id, "station": cfg.station.name, "mode": cfg.mode})
            recorder.add_calibration(ctx.calibration)
            return bundle, recorder

        bundle, recorder = await asyncio.to_thread(open_outputs)
        self._bundle, self._recorder = bundle, recorder
        # written with the manifest's next update (the volume of interest, a view, the end)
        bundle.manifest["budget"] = self.budget()
        reason, fault, completed = "completed", "", False
        outcome_metrics: dict[str, Any] = {}
        fused_n = 0
        planning_s: list[float] = []
        self._planning_s = planning_s
        try:
            try:
                reason = await self._scan()
                await self._writes_done()
                completed = reason in COMPLETE_REASONS
                self._progress(Stage.FINALIZE, "fusing and writing the bundle")
                fused_n, outcome_metrics = await self._finalize(reason)
            except ScanEnded as e:
                reason = e.reason
                fault = e.detail if e.fault else ""
                log.warning("scan %s ended: %s", self.scan_id, e)
                await self._safe_stop()
                fused_n, outcome_metrics = await self._finalize(reason, detail=e.detail)
            except (DeviceError, SafetyError, MotionError, LocalizationError, ComputeError, BundleWriteFailed) as e:
                reason, fault = "fault", str(e)
                log.error("scan %s failed: %s", self.scan_id, e)
                self.ctx.supervisor.trip("daemon", type(e).__name__, str(e)) \
                    if not self.ctx.supervisor.is_safe_state else None
                await self._safe_stop()
                fused_n, outcome_metrics = await self._finalize(reason, detail=str(e))
        finally:
            await self._writes_settled()  # a cancelled scan keeps the views it acquired
            self._recording = False  # before the close: late telemetry must not write to a closed file
            await recorder.close()
        self._progress(Stage.DONE, reason)
        return ScanOutcome(
            scan_id=self.scan_id, bundle_dir=bundle.dir, reason=reason, completed=completed, fault=fault,
            views=self.views, rejected_views=self.rejected, timings_s=dict(self.timings), planning_s=planning_s,
            joint_travel_rad=self._joint_travel(), fused_points=fused_n, wall_time_s=self.elapsed_s,
            metrics=outcome_metrics, recorded=recorder.counts(), patient_hold=self.patient_hold())

    async def _safe_stop(self) -> None:
        try:
            await self.ctx.arm.stop(timeout_s=2.0)
        except Exception as e:  # the supervisor also stops; log, never mask the original reason
            log.warning("stop after scan end failed: %s", e)

    def _joint_travel(self) -> float:
        qs = [v.q_measured for v in self.views]
        return float(sum(np.abs(b - a).sum() for a, b in zip(qs, qs[1:])))

    async def _scan(self) -> str:
        ctx, cfg = self.ctx, self.cfg
        self._check_abort()
        # --- initial capture and detection (seed 001 §3) ---
        self._progress(Stage.INITIAL_CAPTURE, "RGB-D capture from the clinician's start pose")
        q0 = self._measured_q()
        self._t_first_capture = time.perf_counter()
        t = time.perf_counter()
        rgbd = await self._interruptible(ctx.camera.capture(cfg.scan.capture_timeout_s, cfg.scan.capture_max_age_s))
        await asyncio.to_thread(self._record_rgbd, rgbd, q0)
        self._timed("acquire", time.perf_counter() - t)
        self._progress(Stage.DETECT, "wound detection")
        t = time.perf_counter()
        det: Detection = await asyncio.to_thread(ctx.detector.detect, rgbd.color)
        self._timed("detect", time.perf_counter() - t)
        if det.mask is None or not det.mask.any():
            raise ScanEnded("no_wound_detected", "no wound found in the vision module's image; aim the scanner "
                                                 "at the wound and start again")
        self._progress(Stage.LOCATE, f"{len(det.candidates)} wound candidate(s), scanning the largest")
        t = time.perf_counter()
        T_base_color = ctx.kinematics.fk(q0) @ ctx.calibration.T_flange_color
        loc: WoundLocation = await asyncio.to_thread(
            locate_wound, rgbd, det.mask, T_base_color, ctx.calibration.T_color_depth,
            cfg.scan.voi_margin_m, cfg.scan.voi_depth_m)
        await asyncio.to_thread(self._bundle.set_volume_of_interest, loc.voi)
        self._timed("locate", time.perf_counter() - t)
        self._bundle_voi = loc.voi
        self._skin_points = np.vstack([loc.skin_points_base, loc.wound_points_base])
        self._skin_initial = self._skin_points
        log.info("wound at %s, normal %s, extent %.0f mm", loc.center_base.round(3), loc.normal_base.round(3),
                 loc.extent_m * 1000)

        planner_cfg = cfg.planner
        upd = {}
        if self.request.max_views is not None:
            upd["max_views"] = self.request.max_views
        if self.request.time_budget_s is not None:
            upd["time_budget_s"] = self.request.time_budget_s
        if upd:
            planner_cfg = planner_cfg.model_copy(update=upd)
        info = ctx.arm.info
        t = time.perf_counter()
        await ctx.compute.new_scan(ScanSetup(
            voi_lo=np.asarray(loc.voi.lo), voi_hi=np.asarray(loc.voi.hi), calibration=ctx.calibration,
            kinematics_cfg=cfg.kinematics,
            limits=(info.position_min_rad, info.position_max_rad, info.velocity_max_rad_s),
            obstacles=list(ctx.gate.collision.obstacles),
            view_ik_cfg=ViewIKConfig(min_standoff_m=cfg.safety.zones.min_standoff_m),
            skin_points=self._skin_points, model_cfg=cfg.model, planner_cfg=planner_cfg, convert_cfg=cfg.convert,
            detector_cfg=cfg.detection, mask_inflate_px=cfg.scan.mask_inflate_px,
            preview_voxel_m=cfg.scan.live_model_voxel_m, max_joint_step_rad=cfg.scan.max_joint_step_rad,
            path_margin_m=min(cfg.safety.gate.collision_margin_m, 0.05), safety_cfg=cfg.safety))
        self._timed("setup", time.perf_counter() - t)

        # --- initial recording pose (perpendicular to the skin at the best standoff) ---
        self._progress(Stage.INITIAL_POSE, "initial recording pose")
        t = time.perf_counter()
        plan = await self._interruptible(ctx.compute.initial_view(loc.center_base, loc.normal_base, q0))
        self._planning_s.append(time.perf_counter() - t)
        self._timed("plan", time.perf_counter() - t)
        if plan.next_view is None:
            raise ScanEnded("initial_pose_unreachable", "no reachable, collision-free pose looks at the wound "
                                                        "perpendicular to the skin (or any spherical alternative)")
        hyp = plan.next_view
        # --- NBV loop ---
        refused = 0
        while True:
            self._check_abort()
            self._check_writes()
            try:
                await self._move(hyp)
            except ViewRefused as e:
                # The gate refused the move to this view (e.g. the joint path grazes a margin):
                # the planner already counts it as issued, so replanning from the measured pose
                # yields a different view. The scan ends only if that keeps happening.
                refused += 1
                self.refused_moves += 1
                if not self.views or refused > MAX_REFUSED_MOVES:
                    raise ScanEnded("move_refused", str(e)) from e
                log.warning("move refused, replanning (%d/%d): %s", refused, MAX_REFUSED_MOVES, e)
                # nothing was scanned: the view leaves the budget (it gave 2 views for max_views 3)
                await self._interruptible(ctx.compute.view_refused())
                plan = await self._interruptible(ctx.compute.plan(self.elapsed_s, self._measured_q()))
                if plan.stop.stop:
                    return plan.stop.reason
                hyp = plan.next_view
                continue
            refused = 0
            await self._acquire(hyp)
            self._check_abort()
            self._progress(Stage.PLAN, "next best view")
            t = time.perf_counter()
            plan = await self._interruptible(ctx.compute.plan(self.elapsed_s, self._measured_q()))
            dt = time.perf_counter() - t
            self._planning_s.append(dt)
            self._timed("plan", dt)
            # a scipy rotation per hypothesis, on the loop in a stall trace: Python in a thread yields the GIL
            t = time.perf_counter()
            await asyncio.to_thread(self._publish_hypotheses, plan.hypotheses, plan.next_view)
            self._timed("publish", time.perf_counter() - t)
            if plan.stop.stop:
                log.info("NBV stop: %s after %d views", plan.stop.reason, len(self.views))
                return plan.stop.reason
            hyp = plan.next_view

    # ------------------------------------------------------------------ stages
    def _write_behind(self, what: str, fn: Callable[[], None]) -> None:
        """Run ``fn`` in a thread after the writes queued before it; a failure ends the scan at the
        next ``_check_writes`` (the next capture) or at the end, naming ``what``."""
        prev = self._writes

        async def run() -> None:
            if prev is not None:
                await prev
            t = time.perf_counter()
            try:
                await asyncio.to_thread(fn)
            except OSError as e:
                raise BundleWriteFailed(what, e) from e
            self._timed("write", time.perf_counter() - t)

        self._writes = asyncio.ensure_future(run())

    def _check_writes(self) -> None:
        w = self._writes
        if w is not None and w.done() and not w.cancelled() and w.exception() is not None:
            raise w.exception()  # type: ignore[misc]

    async def _writes_done(self) -> None:
        """Wait for every queued write; raises the first write's failure."""
        if self._writes is not None:
            await asyncio.shield(self._writes)

    async def _writes_settled(self) -> None:
        """Wait for every queued write, whatever its outcome (a failure was logged or raised already)."""
        if self._writes is not None:
            try:
                await asyncio.shield(self._writes)
            except asyncio.CancelledError:
                if not self._writes.done():
                    raise
            except Exception as e:  # raised to the scan already, or the scan is ending for another reason
                log.error("%s", e)

    def _measured_q(self) -> np.ndarray:
        return self.ctx.arm.state(self.cfg.arm.state_max_age_s).q.copy()

    async def _move(self, hyp: ViewHypothesis) -> None:
        ctx, cfg = self.ctx, self.cfg
        self._progress(Stage.MOVE, f"moving to view {len(self.views) + 1} ({hyp.kind})")
        t = time.perf_counter()
        q_from = ctx.supervisor.measured_q(cfg.arm.state_max_age_s)
        if hyp.q is None:
            raise ScanEnded("planner_error", "planner returned a view without a joint solution", fault=True)
        label = f"view {len(self.views) + 1} ({hyp.kind})"

        info: dict[str, Any] = {}
        try:
            traj = await asyncio.to_thread(gated_trajectory, ctx, q_from, hyp.q, self._skin_points, label,
                                           info=info)
        except (GateRejection, MotionError) as e:
            # a refused move is not a fault of the arm: nothing moved; the loop picks another view
            raise ViewRefused(f"{label}: {e}") from e
        try:
            async with ctx.supervisor.motion(traj):
                await self._interruptible(ctx.arm.execute(traj))
        except ArmAborted as e:
            self._check_abort()
            raise ScanEnded("arm_aborted", str(e), fault=True) from e
        move_s = time.perf_counter() - t
        self._timed("move", move_s)
        t = time.perf_counter()
        await self._settle()
        settle_s = time.perf_counter() - t
        self._timed("settle", settle_s)
        # per view in the manifest: the move's plan (duration, retiming) and what it took on the clock
        self._last_motion = {**info, "move_s": round(move_s, 3), "settle_s": round(settle_s, 3),
                             "joint_travel_measured_rad": float(np.abs(self._measured_q() - q_from).sum())}

    async def _settle(self) -> None:
        """Wait until every joint is below the settle speed; the time is measured (never assumed)."""
        cfg = self.cfg.arm
        try:
            await self.ctx.arm.wait_state(lambda s: float(np.abs(s.dq).max()) < cfg.settle_speed_rad_s,
                                          timeout_s=cfg.settle_timeout_s)
        except DeviceError as e:
            raise ScanEnded("arm_not_settled", str(e), fault=True) from e

    async def _acquire(self, hyp: ViewHypothesis) -> None:
        ctx, cfg = self.ctx, self.cfg
        index = len(self.views) + self.rejected
        self._progress(Stage.ACQUIRE, f"view {index + 1}: RGB + PhoXi scan")
        t = time.perf_counter()
        self._measured_q()  # a stale arm state is the arm's fault, named before the sensors are asked
        self._check_writes()  # a failed write of the last view ends the scan before the patient waits for more
        try:
            rgbd = await self._interruptible(ctx.camera.capture(cfg.scan.capture_timeout_s, cfg.scan.capture_max_age_s))
        except DeviceError as e:
            ctx.supervisor.sensor_lost("camera", str(e))
            raise
        try:
            # the view's pose from the joints averaged over the exposure, not one noisy sample
            scan, q, spread, _n = await ctx.arm.held_q(
                self._interruptible(ctx.scanner.scan(cfg.scan.scan_timeout_s)), cfg.arm.state_max_age_s)
        except DeviceError as e:
            ctx.supervisor.sensor_lost("scanner", str(e))
            raise
        if spread > HOLD_SPREAD_WARN_RAD:
            log.warning("view %d: the joints moved %.4f rad during the scan", index + 1, spread)
        T_base_flange = ctx.kinematics.fk(q)
        self._timed("acquire", time.perf_counter() - t)
        self._t_last_capture = time.perf_counter()
        self._check_abort()

        self._progress(Stage.REGISTER, f"view {index + 1}: colour, masks and registration")
        # the live view gets the frames now, not after registration and the bundle write (2-3 s
        # later); built in a thread while the worker process registers (the recording keeps its order)
        live = asyncio.ensure_future(asyncio.to_thread(self._publish_live, scan, rgbd))
        t = time.perf_counter()
        T_base_scanner_prior = T_base_flange @ ctx.calibration.T_flange_scanner
        try:
            out: ViewOutcome = await self._interruptible(ctx.compute.add_view(index, scan, rgbd,
                                                                              T_base_scanner_prior))
        finally:
            await asyncio.gather(live, return_exceptions=True)
        self._timed("register", time.perf_counter() - t)
        result = out.registration
        T_base_scanner = result.T_base_scanner if result.accepted else T_base_scanner_prior

        hold_s = None if self._t_first_capture is None else round(self._t_last_capture - self._t_first_capture, 3)
        # taken now: the write runs behind the next plan and move, which replace these
        extra = {"hypothesis": hyp.kind, "score": float(hyp.score), "wound_detected": out.detected,
                 "motion": dict(self._last_motion), "progress": getattr(out, "progress", None),
                 "patient_hold_s": hold_s}

        def write_view() -> None:
            t_w = time.perf_counter()
            # masking a full frame's three grids took 50-100 ms on the loop (seen in stall traces)
            pts, nrm, inten = scan.valid_points()
            self._bundle.add_view(
                time_s=scan.timestamp, q_measured=q, T_base_flange=T_base_flange,
                T_base_scanner=T_base_scanner, T_base_scanner_prior=T_base_scanner_prior, scan_points=pts,
                scan_normals=nrm, scan_intensity=inten, color=rgbd.color, depth=rgbd.depth, mask=out.mask,
                mask_tight=getattr(out, "mask_tight", None),
                tissue=out.tissue, registration={**_registration_dict(result), "anchor": out.anchor},
                coverage=out.coverage_estimate, extra=extra)
            t_r = time.perf_counter()
            # building a full-resolution PointCloud takes 0.2–0.4 s: never on the event loop
            self._record_view(scan, rgbd, q, T_base_flange, T_base_scanner)
            log.info("view %d written behind: bundle %.2f s, recording %.2f s", index + 1, t_r - t_w,
                     time.perf_counter() - t_r)

        # written behind: the next plan and move do not wait for the disk (issue 18.4); in view order
        self._write_behind(f"view {index + 1}", write_view)
        if out.anchor is not None:
            a = out.anchor
            if a["hand_eye_applied"] and a["reason"]:
                log.info("view %d: model placed by views %s; %s", index, a["inlier_views"], a["reason"])
            elif a["hand_eye_applied"]:
                log.info("view %d: model placed with the in-scan hand-eye estimate (%.2f mm correction, views %s)",
                         index, (a["correction_m"] or 0.0) * 1e3, a["inlier_views"])
            elif a["reason"]:
                log.info("view %d: model placed by the priors of views %s; %s", index, a["inlier_views"], a["reason"])
        if result.accepted:
            self.views.append(ViewRecord(index, q, T_base_flange, result, hyp, out.view_points,
                                         {"register": result.time_s, "process": out.time_s},
                                         out.coverage_estimate))
            self._preview = out.preview
            # the gate keeps the scanner clear of everything scanned so far, not only the first estimate
            self._skin_points = np.vstack([self._skin_initial, out.preview])
            self.coverage_estimate = out.coverage_estimate
        else:
            self.rejected += 1
            log.warning("view %d rejected: %s", index, result.reason)
        t = time.perf_counter()
        self._publish_model()
        self._timed("publish", time.perf_counter() - t)

    async def _finalize(self, reason: str, detail: str = "") -> tuple[int, dict[str, Any]]:
        """Fuse at 1 mm, write cloud.ply and the report; if nothing was fused, close the bundle incomplete."""
        bundle = self._bundle
        await self._writes_settled()  # the manifest below is written after every view's entry
        bundle.manifest["budget"] = self.budget()  # with the final counts
        if detail:  # what ended it, in words (a complete bundle's termination_reason is the reason alone)
            bundle.manifest["termination_detail"] = detail
        for k, v in self.timings.items():
            await asyncio.to_thread(bundle.add_timing, k, v)
        bundle.manifest["patient_hold"] = self.patient_hold()
        if not self.views:
            await asyncio.to_thread(bundle.close_incomplete, reason if not detail else f"{reason}: {detail}")
            return 0, {}
        t = time.perf_counter()
        fused = await self.ctx.compute.fused_cloud(0.001)
        metrics: dict[str, Any] = {}
        if self.ctx.evaluate is not None:
            metrics = await self.ctx.evaluate(fused.points, self._bundle_voi)
        tight = tissue = None
        if hasattr(self.ctx.compute, "colour_labels"):  # bundle format 2: the wound's own edge, for the analysis
            tight, tissue = await self.ctx.compute.colour_labels(fused.points)
        cloud = BundleCloud(points=fused.points, normals=fused.normals, colors=fused.colors, labels=fused.labels,
                            labels_tight=tight, tissue=tissue, n_views=fused.views)
        await asyncio.to_thread(bundle.finish, cloud, reason, metrics=metrics or None)
        self._timed("finalize", time.perf_counter() - t)
        await asyncio.to_thread(self._publish_model, fused.points)
        return len(fused.points), metrics

    # ------------------------------------------------------------------ telemetry and recording
    def record(self, topic: str, msg: Any) -> None:
        """Record a message of the running scan (the daemon's telemetry: joint states, tf, status)."""
        if self._recorder is not None and self._recording:
            self._recorder.write(topic, msg)

    def _emit(self, topic: str, msg: Any, record: bool = True, publish: bool = True) -> None:
        """Record and/or publish one message. Thread-safe (Recorder.write and Bus.publish are)."""
        if record and self._recorder is not None and self._recording:
            self._recorder.write(topic, msg)
        if publish:
            self.ctx.publish(topic, msg)

    def _record_rgbd(self, rgbd: RgbdFrame, q: np.ndarray, publish: bool = True) -> None:
        self._emit("camera/color_raw", schemas.rgb_to_raw_image(rgbd.color, timestamp=rgbd.color_timestamp),
                   publish=False)
        self._emit("camera/depth", schemas.depth_to_raw_image(rgbd.depth, timestamp=rgbd.depth_timestamp),
                   publish=False)
        if publish:
            self._publish_color(rgbd)

    def _publish_color(self, rgbd: RgbdFrame) -> None:
        self._emit("camera/color", schemas.rgb_to_compressed_image(rgbd.color, timestamp=rgbd.color_timestamp,
                                                                   fmt="jpeg"), record=False)

    def _publish_live(self, scan: ScanFrame, rgbd: RgbdFrame) -> None:
        """A view's live frames (downsampled cloud, JPEG), published only (the recording gets full ones)."""
        self._emit("scanner/cloud", schemas.scanframe_to_pointcloud(
            scan, stride=self.cfg.scan.live_cloud_stride, timestamp=scan.timestamp), record=False)
        self._publish_color(rgbd)

    def _record_view(self, scan: ScanFrame, rgbd: RgbdFrame, q, T_base_flange, T_base_scanner) -> None:
        ctx = self.ctx
        ts = scan.timestamp
        if self._recorder is not None and self._recording:
            # built and serialised by the recorder's writer process: here its copies (tobytes, the
            # protobuf field, serialising) held the GIL for tens of ms per view (stall traces)
            self._recorder.write_built("scanner/cloud_full", schemas.PointCloud, schemas.scanframe_to_pointcloud, scan,
                                       stride=1, timestamp=ts)
        self._record_rgbd(rgbd, q, publish=False)  # published at capture (_publish_live)
        self._emit("tf", schemas.transforms_to_frame_transforms([
            ("base", "flange", T_base_flange),
            ("flange", "scanner", ctx.calibration.T_flange_scanner),
            ("flange", "color", ctx.calibration.T_flange_color),
            ("color", "depth", ctx.calibration.T_color_depth),
            ("base", "scanner_registered", T_base_scanner)], timestamp=ts))
        self._emit("scanner/pose", schemas.pose_in_frame(T_base_scanner, frame_id="base", timestamp=ts),
                   publish=False)

    def _publish_model(self, final: np.ndarray | None = None) -> None:
        pts = self._preview if final is None else final
        if len(pts) == 0:
            return
        if final is not None:
            keys = np.floor(np.asarray(pts) / self.cfg.scan.live_model_voxel_m).astype(np.int64)
            _, first = np.unique(keys, axis=0, return_index=True)
            pts = np.asarray(pts)[first]
        msg = schemas.points_to_pointcloud(pts, timestamp=time.time(), frame_id="base")
        self._emit("model", msg, record=final is not None)

    def _publish_hypotheses(self, hyps: list[ViewHypothesis], chosen: ViewHypothesis | None) -> None:
        if not hyps and chosen is None:
            return
        hyps = list(hyps)
        selected = None
        if chosen is not None:
            selected = next((i for i, h in enumerate(hyps) if h is chosen), None)
            if selected is None:  # a spherical alternative replaced the scored hypothesis
                hyps.append(chosen)
                selected = len(hyps) - 1
        msg = schemas.hypotheses_to_scene_update(hyps, timestamp=time.time(), selected=selected)
        self._emit("nbv/hypotheses", msg)


def _registration_dict(r: RegistrationResult) -> dict[str, Any]:
    return {"accepted": r.accepted, "fitness": r.fitness, "inlier_rmse_m": r.inlier_rmse_m,
            "correction_translation_m": r.correction_translation_m,
            "correction_rotation_rad": r.correction_rotation_rad, "used_global": r.used_global,
            "reason": r.reason, "time_s": r.time_s}
