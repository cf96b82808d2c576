"""The NBV engine in its own process.

Open3D holds the GIL inside its C++ calls (ICP, RANSAC, normal estimation, ray casting): measured
here, a point-to-plane ICP on 200k points in a thread stalls the event loop for *seconds*, far past
the supervisor's 50 ms loop-lag limit and the arm server's 100 ms keep-alive watchdog. Threads are
therefore not enough: per-view processing (detection, colour/mask projection, conversion,
registration and fusion) and planning (classification, hypotheses, scoring, IK batches) run in one
worker process that keeps the reconstruction model and the planner between calls. The daemon's
loop only ships arrays to it and awaits the answers.

The worker is a single-process ``ProcessPoolExecutor`` (spawned, so it shares no state or locks with
the daemon); its module-level ``_STATE`` holds the current scan. If the worker dies the scan fails
with a clear error; the bundle keeps every view already written.

Large arrays do not go through the executor's pipe. Pickling a scan frame (tens of MB) there runs in
multiprocessing's queue feeder thread and copies every byte with the GIL held: the stall traces of a
scan showed the daemon's loop waiting behind it for tens of ms at a time. So every call's arguments
are pickled (protocol 5, PEP 574) with the big array buffers kept out of band, those buffers are
copied by numpy (which releases the GIL for large copies) into one ``multiprocessing.shared_memory``
block, on a thread off the loop; the executor carries only the small pickle and the block's name.
The worker copies the buffers out and closes the block; the daemon unlinks it when the call has
ended however it ended (answer, exception, timeout, cancellation, worker death). Should the daemon
itself die, multiprocessing's resource tracker (a separate process) unlinks what it had created.
"""

from __future__ import annotations

import asyncio
import itertools
import logging
import multiprocessing as mp
import os
import pickle
import secrets
import threading
import time
from concurrent.futures import Future, ProcessPoolExecutor, ThreadPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from multiprocessing.shared_memory import SharedMemory
from typing import Any

from woundscan.drivers.priority import in_spawned_child

if in_spawned_child():
    # A spawned worker: give up the daemon's raised priority before the heavy imports below
    # (Open3D, Pinocchio: seconds of CPU that would otherwise compete with the daemon's loop),
    # and leave Ctrl-C and a service stop to the daemon, which ends this worker itself.
    from woundscan.drivers.priority import leave_stop_signals_to_the_daemon, lower_priority

    lower_priority()
    leave_stop_signals_to_the_daemon()

import numpy as np

from woundscan.core.errors import DeviceError, WoundscanError

log = logging.getLogger(__name__)


class ComputeError(WoundscanError):
    """The NBV worker process failed (crashed, or raised); the message says what happened."""


@dataclass
class ScanSetup:
    """Everything the worker needs to plan one scan (all picklable)."""

    voi_lo: np.ndarray
    voi_hi: np.ndarray
    calibration: Any  # woundscan.core.types.Calibration (nominal)
    kinematics_cfg: Any
    limits: tuple[np.ndarray, np.ndarray, np.ndarray] | None  # arm's position min/max, velocity max
    obstacles: list  # woundscan.drivers.kinova.collision.Obstacle
    view_ik_cfg: Any
    skin_points: np.ndarray
    model_cfg: Any
    planner_cfg: Any
    convert_cfg: Any
    detector_cfg: Any
    mask_inflate_px: int
    preview_voxel_m: float
    max_joint_step_rad: float = 2.0
    path_margin_m: float = 0.02
    safety_cfg: Any = None  # woundscan.safety.limits.SafetyConfig: the gate's rules, checked along view paths


@dataclass
class ViewOutcome:
    registration: Any  # woundscan.nbv.types.RegistrationResult
    mask: np.ndarray | None  # inflated detection mask of the view's RGB image (colour grid)
    tissue: np.ndarray | None
    detected: bool
    view_points: int
    model_points: int
    preview: np.ndarray  # model points thinned to preview_voxel_m (live view, gate's skin cloud)
    coverage_estimate: float | None
    time_s: float
    # where the model sits in the base frame after this view: whether the in-scan hand-eye estimate
    # was applied and, if not, why (woundscan.nbv.registration.AnchorReport, as plain values; None = not anchored)
    anchor: dict[str, Any] | None = None
    mask_tight: np.ndarray | None = None  # the detector's mask before inflation (bundle format 2)
    # coverage_estimate's parts (woundscan.nbv.progress): predicted wound area and what of it is missing;
    # density_share: the old figure (share of model points with a dense neighbourhood), for comparison
    progress: dict[str, float] | None = None


# --- array transport through shared memory ---------------------------------------------------

SHM_PREFIX = "wsnbv"  # /dev/shm/wsnbv_<daemon pid>_<token>_<n>: whose blocks they are, at a glance
# a buffer smaller than this stays in the pickle: a block costs syscalls and page faults, and
# copying a few hundred kB with the GIL held is short
SHM_MIN_BUFFER_BYTES = 256 * 2**10
_ALIGN = 64
_names = itertools.count()
_token = secrets.token_hex(3)  # a recycled pid never meets a leftover block of the same name


@dataclass(frozen=True)
class Packed:
    """A call's arguments: the pickle stream, and where its out-of-band buffers sit in ``block``
    (``layout``: offset and length of each, in pickling order). ``block`` None: all in band."""

    data: bytes
    block: str | None = None
    layout: tuple[tuple[int, int], ...] = ()


def _new_block_name() -> str:
    return f"{SHM_PREFIX}_{os.getpid()}_{_token}_{next(_names)}"


def pack(obj: Any, min_buffer_bytes: int = SHM_MIN_BUFFER_BYTES) -> tuple[Packed, SharedMemory | None]:
    """Pickle ``obj`` with its large buffers (numpy arrays) in a new shared-memory block.

    Returns the packed form and the block (already closed here: only its name lives on), which
    the caller must ``unlink`` once the receiver is done with it."""
    bufs: list[pickle.PickleBuffer] = []

    def out_of_band(b: pickle.PickleBuffer) -> bool:
        with b.raw() as m:
            if m.nbytes < min_buffer_bytes:
                return True  # true: serialised in band
        bufs.append(b)
        return False

    data = pickle.dumps(obj, protocol=5, buffer_callback=out_of_band)
    if not bufs:
        return Packed(data), None
    layout, off = [], 0
    for b in bufs:
        with b.raw() as m:
            layout.append((off, m.nbytes))
            off += -(-m.nbytes // _ALIGN) * _ALIGN
    shm = SharedMemory(name=_new_block_name(), create=True, size=max(off, 1))
    try:
        for b, (o, n) in zip(bufs, layout):
            with b.raw() as m:
                # numpy copies with the GIL released (a bytes/memoryview slice copy would hold it)
                np.copyto(np.ndarray((n,), np.uint8, shm.buf, o), np.frombuffer(m, np.uint8))
        shm.close()
    except BaseException:
        _discard(shm)
        raise
    return Packed(data, shm.name, tuple(layout)), shm


def unpack(p: Packed) -> Any:
    """The object ``pack`` packed; its arrays are private copies (the block may go any time after)."""
    if p.block is None:
        return pickle.loads(p.data)
    shm = SharedMemory(name=p.block)
    try:
        buffers = [np.frombuffer(shm.buf, np.uint8, n, o).copy() for o, n in p.layout]
    finally:
        shm.close()
    return pickle.loads(p.data, buffers=buffers)


def _discard(shm: SharedMemory | None) -> None:
    if shm is None:
        return
    try:
        shm.close()
    except BufferError:  # a view of it kept alive by an exception mid-copy: the unlink is what matters
        pass
    try:
        shm.unlink()
    except FileNotFoundError:
        pass


def _w_call_packed(fn, packed: Packed):
    return fn(*unpack(packed))


_STATE: dict[str, Any] = {}


def _worker_init() -> None:
    # The worker does the heavy lifting on its own; one BLAS/OpenMP pool per core is plenty and
    # keeps results reproducible.
    os.environ.setdefault("OMP_NUM_THREADS", "2")
    logging.basicConfig(level=logging.WARNING)
    # Below the daemon and the arm server: on a loaded host the safety-relevant processes (state
    # stream, keep-alives, supervisor) must get the CPU first; heavy compute only gets slower.
    # Absolute, not relative: the daemon that spawned this runs at a raised priority.
    from woundscan.drivers.priority import leave_stop_signals_to_the_daemon, lower_priority

    lower_priority()
    leave_stop_signals_to_the_daemon()  # again: a worker spawned where the import-time block did not run
    # A daemon killed outright (SIGKILL, OOM) leaves the executor's worker waiting on its call queue
    # forever: it holds that queue's write end itself, so it never sees EOF. It would keep its memory
    # and the resource tracker's pipe, and the tracker unlinks a dead daemon's shared-memory blocks
    # only once every holder of that pipe is gone. So the worker leaves with its parent.
    parent = mp.parent_process()
    if parent is not None:
        threading.Thread(target=_exit_with_parent, args=(parent.sentinel,), name="nbv-worker-parent-watch",
                         daemon=True).start()


def _exit_with_parent(sentinel: int) -> None:
    from multiprocessing.connection import wait

    wait([sentinel])  # readable once the parent process has gone
    os._exit(1)


def _w_new_scan(setup: ScanSetup) -> None:
    from woundscan.acquisition.station.detection import make_detector
    from woundscan.drivers.kinova.collision import CollisionConfig, CollisionModel, ViewIK
    from woundscan.drivers.kinova.kinematics import Gen3Kinematics
    from woundscan.nbv.model import ReconstructionModel
    from woundscan.nbv.planner import NbvPlanner
    from woundscan.nbv.types import Box

    kin = Gen3Kinematics(calibration=setup.calibration, config=setup.kinematics_cfg)
    if setup.limits is not None:
        kin.tighten_limits(*setup.limits)
    ik = ViewIK(kin, CollisionModel(kin, setup.obstacles), setup.view_ik_cfg, skin_points=setup.skin_points)
    path_collision = CollisionModel(kin, setup.obstacles, CollisionConfig(
        env_margin_m=setup.path_margin_m, self_margin_m=setup.path_margin_m))
    segment_check = None
    if setup.safety_cfg is not None:
        segment_check = gate_segment_check(setup.safety_cfg, kin, setup.obstacles, lambda: ik.skin_points)
    reach = NearbyViewIK(ik, setup.max_joint_step_rad, path_collision, segment_check=segment_check)
    _STATE.clear()
    _STATE.update(setup=setup, kin=kin, ik=ik, detector=make_detector(setup.detector_cfg),
                  model=ReconstructionModel(Box(setup.voi_lo, setup.voi_hi), setup.model_cfg),
                  planner=NbvPlanner(setup.planner_cfg, reach))


def gate_segment_check(safety_cfg, kin, obstacles, skin_points, spacing_m: float = 0.004,
                       collision_margin_m: float = 0.005):
    """(q0, q1) -> "" or the first thing the gate's geometry rules (workspace, keep-out, standoff,
    collision) find on the straight joint segment between them; ``skin_points`` gives the current skin
    cloud. A distance sampled every ``spacing_m`` of motion is at most half that above its true
    minimum, so the zones are tightened by half the spacing; collisions get ``collision_margin_m`` more
    margin and are checked every twice that. Either way a path accepted here keeps the gate's limits
    at every point, wherever the gate's own samples fall."""
    from woundscan.drivers.kinova.collision import CollisionModel
    from woundscan.safety.gate import GateContext, TrajectoryGate

    gate = TrajectoryGate(safety_cfg.tightened(spacing_m / 2, collision_margin_m), kin, CollisionModel(kin, obstacles))
    gate.check_spacing_m = min(gate.check_spacing_m, 2.0 * collision_margin_m)
    rules = frozenset({"workspace", "keep_out", "standoff", "collision"})

    def check(q0, q1) -> str:
        found = gate.segment_violations(q0, q1, GateContext(skin_points=skin_points()), rules=rules,
                                        spacing_m=spacing_m)
        return f"{found[0].rule}: {found[0].message}" if found else ""
    return check


class NearbyViewIK:
    """The planner's reachability, restricted to joint solutions near the arm's current pose.

    A view IK may answer with a solution on another branch (elbow or wrist flipped) when the nearby
    one collides; the joint-space move between branches sweeps the long scanner bar through the
    workspace and the gate refuses it. Treating such views as unreachable lets the planner pick the
    spherical alternative that *is* reachable from here (seed 001's own fallback)."""

    def __init__(self, ik, max_joint_step_rad: float, path_collision=None, path_step_rad: float = 0.05,
                 segment_check=None) -> None:
        self.ik = ik
        self.max_step = max_joint_step_rad
        self.path_collision = path_collision
        self.path_step = path_step_rad
        self.segment_check = segment_check  # (q0, q1) -> "" or what the gate's geometry rules find on the way

    def solve(self, T_base_scanner, q_seed=None):
        q = self.ik.solve(T_base_scanner, q_seed)
        if q is None or q_seed is None:
            return q
        q, q0 = np.asarray(q), np.asarray(q_seed)
        span = float(np.max(np.abs(q - q0)))
        if span > self.max_step:
            return None
        # A rest-to-rest joint move stays close to the straight joint-space segment: if that segment
        # collides (with the gate's margins) the gate would refuse the move, so the view is not
        # reachable from here and the planner should try an alternative instead.
        if self.path_collision is not None:
            n = max(2, int(np.ceil(span / self.path_step)) + 1)
            for s in np.linspace(0.0, 1.0, n)[1:-1]:
                if self.path_collision.in_collision(q0 + s * (q - q0)):
                    return None
        # the gate checks the standoff, zones and collisions along the whole move at its own spacing:
        # a move between two views near the standoff limit can dip below it on the way
        if self.segment_check is not None and self.segment_check(q0, q):
            return None
        return q


def _w_initial_view(center, normal, q_seed):
    _STATE["wound_axis"] = np.asarray(normal, dtype=np.float64)  # the progress figure's height direction
    return _STATE["planner"].initial_view(center, normal, q_seed)


def _thin(points: np.ndarray, voxel: float) -> np.ndarray:
    if len(points) == 0:
        return np.zeros((0, 3))
    keys = np.floor(points / voxel).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    return points[np.sort(first)]


def _w_add_view(index: int, scan, rgbd, T_base_scanner_prior) -> ViewOutcome:
    import time

    from woundscan.acquisition.station.detection import inflate_mask
    from woundscan.acquisition.station.projection import project_onto_points
    from woundscan.core.transforms import inv
    from woundscan.nbv.convert import labels_from_projection, scan_to_view

    t0 = time.perf_counter()
    s: ScanSetup = _STATE["setup"]
    model = _STATE["model"]
    det = _STATE["detector"].detect(rgbd.color)
    mask = inflate_mask(det.mask, s.mask_inflate_px) if det.found else None
    from woundscan.acquisition.station.colour_labels import ColourView

    T_cs = inv(s.calibration.T_flange_color) @ s.calibration.T_flange_scanner
    # the tight mask goes onto the fused cloud at the end, from the view's registered pose then
    _STATE.setdefault("colour_views", {})[index] = ColourView(
        np.eye(4), T_cs, rgbd.color_intrinsics, det.mask if det.found else None, det.tissue)
    pts, _, _ = scan.valid_points()
    cal = s.calibration
    T_color_scanner = inv(cal.T_flange_color) @ cal.T_flange_scanner
    proj = project_onto_points(pts, T_color_scanner, rgbd.color_intrinsics, rgbd.color,
                               mask if mask is not None else np.zeros(rgbd.color.shape[:2], bool), det.tissue)
    labels = labels_from_projection(proj.mask, proj.tissue, proj.visible)
    view = scan_to_view(scan, index, T_base_scanner_prior, colors=proj.colors, labels=labels,
                        cfg=s.convert_cfg, classify_cfg=s.model_cfg.classify)
    result = model.add_view(view)
    model_pts = np.asarray(model.points) if model.views else np.zeros((0, 3))
    preview = _thin(model_pts, s.preview_voxel_m)
    if len(model_pts):
        _STATE["ik"].set_skin_points(np.vstack([s.skin_points, preview]))
    cov, progress = None, None
    if model.views:
        cls = np.asarray(model.classes)
        density = float(np.mean(cls == 0)) if len(cls) else None
        # the truth-free progress figure: 1 - predicted missing wound area / predicted wound area
        # (woundscan.nbv.progress); the density share above falls as views add sparse wall points
        axis = _STATE.get("wound_axis")
        if axis is not None and len(model_pts):
            from woundscan.nbv.progress import wound_progress

            inside = np.all((model_pts >= s.voi_lo) & (model_pts <= s.voi_hi), axis=1)
            surface = getattr(s.planner_cfg, "surface", None)
            wp = wound_progress(model_pts[inside], np.asarray(model.normals)[inside],
                                np.asarray(model.labels)[inside], axis, surface)
            if wp is not None:
                cov = wp.fraction
                progress = {**wp.as_dict(), "density_share": density}
    a = model.last_anchor if result.accepted else None
    anchor = None
    if a is not None:
        def value(x: float) -> float | None:  # a check not reached is NaN: null in the bundle's JSON
            return float(x) if np.isfinite(x) else None

        anchor = {"hand_eye_applied": bool(a.hand_eye_estimated), "reason": a.reason, "views": int(a.n_views),
                  "inlier_views": [int(i) for i in a.inliers], "shift_m": value(a.shift_m),
                  "correction_m": value(a.correction_m), "conditioning_deg": value(a.conditioning_deg),
                  "residual_m": value(a.residual_m), "loo_spread_m": value(a.loo_spread_m)}
    return ViewOutcome(result, mask, det.tissue, det.found, len(view.points), len(model_pts), preview, cov,
                       time.perf_counter() - t0, anchor, det.mask if det.found else None, progress)


def _w_plan(elapsed_s: float, q_current):
    return _STATE["planner"].plan(_STATE["model"], elapsed_s, q_current)


def _w_view_refused() -> int:
    planner = _STATE["planner"]
    planner.view_refused()
    return planner.views_taken


def _w_fused(voxel_m: float):
    return _STATE["model"].fused_cloud(voxel_m)


def _w_colour_labels(points):
    """Tight wound label and tissue class of each fused point, voted by the accepted views."""
    from dataclasses import replace

    from woundscan.acquisition.station.colour_labels import fuse_colour_labels

    known = _STATE.get("colour_views", {})
    views = [replace(known[v.index], T_base_scanner=v.T_base_scanner) for v in _STATE["model"].views
             if v.index in known and v.T_base_scanner is not None]
    return fuse_colour_labels(points, views)


def _w_setup_evaluator(scene) -> None:
    from woundscan.acquisition.simbench.evaluate import Evaluator

    _STATE_EVAL["evaluator"] = Evaluator(scene)


def _w_evaluate(points, voi) -> dict[str, Any]:
    return _STATE_EVAL["evaluator"](points, voi)


_STATE_EVAL: dict[str, Any] = {}


def _w_ping() -> int:
    return os.getpid()


def _w_warm() -> float:
    """Import what a scan's first call needs (Open3D, Pinocchio/coal, scikit-learn, the detector):
    seconds of work that otherwise sat between the wound's detection and the first move."""
    t = time.perf_counter()
    import woundscan.acquisition.station.detection  # noqa: F401
    import woundscan.drivers.kinova.collision  # noqa: F401
    import woundscan.nbv.model  # noqa: F401
    import woundscan.nbv.planner  # noqa: F401
    import sklearn.cluster  # noqa: F401  (woundscan.nbv.hypotheses imports it where it clusters, not at import)

    return time.perf_counter() - t


class ComputeWorker:
    """Daemon side of the worker. Every call has a timeout and names the operation that failed."""

    name = "nbv-worker"

    def __init__(self, call_timeout_s: float = 300.0) -> None:
        self.call_timeout_s = call_timeout_s
        self._pool: ProcessPoolExecutor | None = None
        self._warm: Future | None = None
        # packs arguments off the loop; one thread, so big copies do not compete with each other
        self._packer: ThreadPoolExecutor | None = None
        self.pid: int | None = None

    async def start(self, timeout_s: float = 60.0) -> None:
        self._pool = ProcessPoolExecutor(max_workers=1, mp_context=mp.get_context("spawn"), initializer=_worker_init)
        # the packing thread starts with the worker, not inside the first scan: a station's threads
        # are all there once it is up (the test suite's leak check relies on it, an operator's top too)
        if self._packer is None:
            self._packer = ThreadPoolExecutor(1, thread_name_prefix=f"{self.name}-pack")
        self._packer.submit(int).result()
        self.pid = await self._call("start", _w_ping, timeout_s=timeout_s)
        # not awaited here: the imports run while the daemon connects its devices; the daemon waits for
        # them (``warmed``) before it says ready, so they are not on the first patient's clock (a scan
        # started at once queued its setup 3-11 s behind them)
        self._warm = self._pool.submit(_w_warm)
        self._warm.add_done_callback(self._warmed)

    async def warmed(self, timeout_s: float = 60.0) -> None:
        """Wait for the start's warm-up imports; a failure or a timeout is logged, not raised (the
        first call that needs them says what is wrong)."""
        if self._warm is None:
            return
        try:
            await asyncio.wait_for(asyncio.shield(asyncio.wrap_future(self._warm)), timeout_s)
        except (asyncio.TimeoutError, TimeoutError):
            log.warning("%s: warm-up imports still running after %.0f s", self.name, timeout_s)
        except Exception:
            pass  # logged by _warmed

    def _warmed(self, fut) -> None:
        if fut.cancelled():
            return
        e = fut.exception()
        if isinstance(e, BrokenProcessPool):
            return  # the worker is gone (the daemon closing or killed): the next call says so
        if e is not None:  # the scan's first call will fail with the real error; say it early too
            log.warning("%s: warm-up imports failed: %s: %s", self.name, type(e).__name__, e)
        else:
            log.debug("%s: warm-up imports took %.2f s", self.name, fut.result())

    async def close(self) -> None:
        if self._pool is not None:
            pool, self._pool = self._pool, None
            await asyncio.to_thread(pool.shutdown, True, cancel_futures=True)
        if self._packer is not None:
            packer, self._packer = self._packer, None
            await asyncio.to_thread(packer.shutdown, True)

    async def _pack(self, op: str, args: tuple) -> tuple[Packed, SharedMemory | None]:
        if self._packer is None:
            self._packer = ThreadPoolExecutor(1, thread_name_prefix=f"{self.name}-pack")
        cf: Future = self._packer.submit(pack, args)
        try:
            return await asyncio.wrap_future(cf)
        except asyncio.CancelledError:
            # the packing thread may still finish: its block then goes at once
            cf.add_done_callback(lambda f: f.cancelled() or f.exception() or _discard(f.result()[1]))
            raise
        except Exception as e:
            raise ComputeError(f"{self.name}: {op}: cannot send the arguments: {type(e).__name__}: {e}") from e

    async def _call(self, op: str, fn, *args, timeout_s: float | None = None):
        if self._pool is None:
            raise ComputeError(f"{self.name}: {op}: worker not started")
        loop = asyncio.get_running_loop()
        shm = None
        try:
            if args:
                packed, shm = await self._pack(op, args)
                fut = loop.run_in_executor(self._pool, _w_call_packed, fn, packed)
            else:
                fut = loop.run_in_executor(self._pool, fn)
            return await asyncio.wait_for(fut, timeout_s or self.call_timeout_s)
        except BrokenProcessPool as e:
            raise ComputeError(f"{self.name}: {op}: the worker process died") from e
        except (asyncio.TimeoutError, TimeoutError) as e:
            raise ComputeError(f"{self.name}: {op}: no answer within {timeout_s or self.call_timeout_s:.0f} s") from e
        except (WoundscanError, DeviceError):
            raise
        except Exception as e:
            raise ComputeError(f"{self.name}: {op}: {type(e).__name__}: {e}") from e
        finally:
            # the worker has copied the arrays out, failed, died or is no longer waited for: in
            # each case the block has served (a worker still attaching finds it gone and fails)
            _discard(shm)

    async def call(self, op: str, fn, *args, timeout_s: float | None = None):
        """Run a module-level function in the worker (heavy Open3D work off the event loop's GIL)."""
        return await self._call(op, fn, *args, timeout_s=timeout_s)

    async def new_scan(self, setup: ScanSetup) -> None:
        await self._call("new_scan", _w_new_scan, setup)

    async def initial_view(self, center, normal, q_seed):
        return await self._call("initial_view", _w_initial_view, center, normal, q_seed)

    async def add_view(self, index: int, scan, rgbd, T_base_scanner_prior) -> ViewOutcome:
        return await self._call("add_view", _w_add_view, index, scan, rgbd, T_base_scanner_prior)

    async def plan(self, elapsed_s: float, q_current):
        return await self._call("plan", _w_plan, elapsed_s, q_current)

    async def view_refused(self) -> int:
        """The planner's last view was not taken (its move was refused): it leaves the view budget.
        Returns the views taken so far by the planner's count."""
        return await self._call("view_refused", _w_view_refused)

    async def setup_evaluator(self, scene) -> None:
        """Simulated bench only: the phantom's ground truth (the bench's ``Scene``, pickled in
        milliseconds — rebuilding it here took seconds of the scan's start) for ``evaluate``."""
        await self._call("setup_evaluator", _w_setup_evaluator, scene)

    async def evaluate(self, points, voi) -> dict[str, Any]:
        return await self._call("evaluate", _w_evaluate, points, voi)

    async def fused_cloud(self, voxel_m: float = 0.001):
        return await self._call("fused_cloud", _w_fused, voxel_m)

    async def colour_labels(self, points) -> tuple[np.ndarray, np.ndarray]:
        """(label_tight, tissue) per fused point (base frame): see woundscan.acquisition.station.colour_labels."""
        return await self._call("colour_labels", _w_colour_labels, points)
