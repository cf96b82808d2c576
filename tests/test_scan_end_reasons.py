"""Every way a scan ends early, in process: ScanRun against fakes of the devices it is handed.

A ScanRun gets everything through its StationContext (arm, scanner, camera, detector, compute
worker, gate, supervisor), so the state machine runs here without an arm server, a sensor process
or a worker process. Each test drives one end reason and checks what a clinician and an engineer
rely on: the reason, fault or not, the arm stopped, and a bundle closed incomplete with the reason.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
from dataclasses import dataclass, field
from types import SimpleNamespace

import numpy as np
import pytest

from woundscan.acquisition.settings import load_config
from woundscan.acquisition.station import scan as scanmod
from woundscan.acquisition.station.detection import Detection
from woundscan.acquisition.station.localize import WoundLocation
from woundscan.acquisition.station.scan import ScanRun, StationContext
from woundscan.core.errors import DeviceDisconnected, DeviceTimeout
from woundscan.core.types import VISION_COLOR_1280x720, VISION_DEPTH_480x270, RgbdFrame, default_calibration
from woundscan.drivers.kinova.pb import arm_pb2 as pb
from woundscan.drivers.kinova.client import ArmFault
from woundscan.drivers.kinova.kinematics import Gen3Kinematics
from woundscan.nbv.types import Box, PlanResult, StopDecision, ViewHypothesis
from woundscan.safety.gate import GateRejection

pytestmark = pytest.mark.unit

Q0 = np.array([0.0, 0.35, 3.14, -2.0, 0.0, -0.9, 1.57])


class FakeArm:
    def __init__(self):
        self.info = SimpleNamespace(position_min_rad=np.full(7, -6.0), position_max_rad=np.full(7, 6.0),
                                    velocity_max_rad_s=np.full(7, 1.2))
        self.stops = 0
        self.executed = []
        self.execute_error: BaseException | None = None
        self.settle_error: BaseException | None = None
        self.move_s = 0.0

    def state(self, max_age_s=None):
        return SimpleNamespace(q=Q0.copy(), dq=np.zeros(7))

    async def execute(self, traj):
        self.executed.append(traj)
        await asyncio.sleep(self.move_s)
        if self.execute_error is not None:
            raise self.execute_error

    async def held_q(self, awaitable, max_age_s=None):
        return await awaitable, Q0.copy(), 0.0, 1

    async def wait_state(self, predicate, timeout_s):
        if self.settle_error is not None:
            raise self.settle_error

    async def stop(self, timeout_s=None):
        self.stops += 1


class FakeCamera:
    def __init__(self):
        self.error: BaseException | None = None
        self.block = False

    async def capture(self, timeout_s, max_age_s):
        if self.block:
            await asyncio.sleep(3600)
        if self.error is not None:
            raise self.error
        ci, di = VISION_COLOR_1280x720, VISION_DEPTH_480x270
        return RgbdFrame(color=np.zeros((ci.height, ci.width, 3), np.uint8),
                         depth=np.full((di.height, di.width), 600, np.uint16), color_intrinsics=ci,
                         depth_intrinsics=di, color_timestamp=1.0, depth_timestamp=1.0, device="fake-camera")


class FakeDetector:
    def __init__(self, found: bool):
        self.found = found

    def detect(self, color):
        mask = np.zeros(color.shape[:2], bool)
        if self.found:
            mask[300:360, 600:680] = True
        return Detection(mask=mask, bbox=(600, 300, 80, 60) if self.found else None)


@dataclass
class FakeCompute:
    initial: PlanResult | None = None
    plans: list[PlanResult] = field(default_factory=list)
    calls: list[str] = field(default_factory=list)

    async def new_scan(self, setup):
        self.calls.append("new_scan")

    async def initial_view(self, center, normal, q0):
        self.calls.append("initial_view")
        return self.initial

    async def plan(self, elapsed_s, q):
        self.calls.append("plan")
        return self.plans.pop(0)

    async def view_refused(self):
        self.calls.append("view_refused")


class FakeSupervisor:
    def __init__(self):
        self.is_safe_state = False
        self.reason = ""
        self.trips = []

    def measured_q(self, max_age_s):
        return Q0.copy()

    @contextlib.asynccontextmanager
    async def motion(self, traj):
        yield

    def trip(self, source, kind, detail):
        self.trips.append((source, kind, detail))
        self.is_safe_state, self.reason = True, detail


def _view(q=Q0 + 0.1) -> ViewHypothesis:
    return ViewHypothesis(T_base_scanner=np.eye(4), target=np.array([0.45, 0.0, 0.0]), kind="initial", q=q)


def _location() -> WoundLocation:
    return WoundLocation(center_base=np.array([0.45, 0.0, 0.0]), normal_base=np.array([0.0, 0.0, 1.0]),
                         voi=Box(lo=np.array([0.4, -0.05, -0.06]), hi=np.array([0.5, 0.05, 0.02])),
                         wound_points_base=np.array([[0.45, 0.0, 0.0]]),
                         skin_points_base=np.array([[0.40, 0.0, 0.0], [0.5, 0.0, 0.0]]), extent_m=0.05)


@pytest.fixture
def station(tmp_path, monkeypatch):
    cfg = load_config(None, {"station.out_dir": str(tmp_path / "scans")})
    monkeypatch.setattr(scanmod, "locate_wound", lambda *a, **k: _location())
    arm, camera, supervisor = FakeArm(), FakeCamera(), FakeSupervisor()
    compute = FakeCompute(initial=PlanResult(next_view=_view(), stop=StopDecision(False)))
    ctx = StationContext(cfg=cfg, arm=arm, scanner=SimpleNamespace(), camera=camera, detector=FakeDetector(True),
                         kinematics=Gen3Kinematics(), compute=compute,
                         gate=SimpleNamespace(collision=SimpleNamespace(obstacles=[])), supervisor=supervisor,
                         calibration=default_calibration())
    return ctx


def _passing_gate(monkeypatch):
    monkeypatch.setattr(scanmod, "gated_trajectory", lambda *a, **k: SimpleNamespace(duration_s=1.0))


async def _run(ctx, after=None):
    run = ScanRun(ctx)
    task = asyncio.ensure_future(run.run())
    if after is not None:
        await after(run)
    outcome = await asyncio.wait_for(task, 30)
    manifest = json.loads((outcome.bundle_dir / "manifest.json").read_text())
    return outcome, manifest


def _ended(outcome, manifest, reason, fault: bool):
    assert outcome.reason == reason and not outcome.completed and outcome.views == []
    assert bool(outcome.fault) is fault, outcome.fault
    assert manifest["termination_reason"].startswith(reason), manifest["termination_reason"]
    assert manifest.get("complete") is False


async def test_no_wound_detected(station):
    station.detector = FakeDetector(False)
    outcome, manifest = await _run(station)
    _ended(outcome, manifest, "no_wound_detected", fault=False)
    assert "aim the scanner at the wound" in manifest["termination_reason"]
    assert station.compute.calls == [] and station.arm.executed == []


async def test_initial_pose_unreachable(station):
    station.compute.initial = PlanResult(next_view=None, stop=StopDecision(True, "none_reachable"))
    outcome, manifest = await _run(station)
    _ended(outcome, manifest, "initial_pose_unreachable", fault=False)
    assert station.compute.calls == ["new_scan", "initial_view"] and station.arm.executed == []


async def test_planner_error_when_a_view_has_no_joint_solution(station):
    station.compute.initial = PlanResult(next_view=_view(q=None), stop=StopDecision(False))
    outcome, manifest = await _run(station)
    _ended(outcome, manifest, "planner_error", fault=True)
    assert station.arm.executed == [] and station.arm.stops == 1


async def test_move_refused_before_any_view(station, monkeypatch):
    def refuse(*a, **k):
        raise GateRejection("standoff", 0.4, {"distance_m": 0.399}, "scanner body 0.399 m from the skin")

    monkeypatch.setattr(scanmod, "gated_trajectory", refuse)
    outcome, manifest = await _run(station)
    _ended(outcome, manifest, "move_refused", fault=False)
    assert "standoff" in manifest["termination_reason"] and station.arm.executed == []


async def test_arm_aborted_mid_move(station, monkeypatch):
    _passing_gate(monkeypatch)
    station.arm.execute_error = ArmFault("kinova-arm", "execute", pb.REASON_FOLLOWING_ERROR, "joint_4 5.1° behind")
    outcome, manifest = await _run(station)
    _ended(outcome, manifest, "arm_aborted", fault=True)
    assert "REASON_FOLLOWING_ERROR" in outcome.fault
    assert len(station.arm.executed) == 1 and station.arm.stops == 1


async def test_arm_not_settled(station, monkeypatch):
    _passing_gate(monkeypatch)
    station.arm.settle_error = DeviceTimeout("kinova-arm", "settle", "no answer within 2 s")
    outcome, manifest = await _run(station)
    _ended(outcome, manifest, "arm_not_settled", fault=True)
    assert "settle" in outcome.fault


async def test_operator_abort_while_capturing(station):
    station.camera.block = True

    async def abort_soon(run):
        await asyncio.sleep(0.2)
        run.abort("operator pressed abort")

    outcome, manifest = await _run(station, abort_soon)
    _ended(outcome, manifest, "aborted", fault=False)
    assert "operator pressed abort" in manifest["termination_reason"]


async def test_safety_stop_latched_before_the_scan(station):
    station.supervisor.is_safe_state, station.supervisor.reason = True, "e-stop pressed"
    outcome, manifest = await _run(station)
    _ended(outcome, manifest, "safety_stop", fault=True)
    assert station.camera.block is False and station.compute.calls == []


async def test_a_device_fault_trips_the_supervisor(station):
    station.camera.error = DeviceDisconnected("vision-module", "capture", "stream closed")
    outcome, manifest = await _run(station)
    _ended(outcome, manifest, "fault", fault=True)
    assert station.supervisor.trips and station.supervisor.trips[0][1] == "DeviceDisconnected"
    assert station.arm.stops == 1


class FakeScanner:
    def __init__(self):
        self.frames = 0

    async def scan(self, timeout_s):
        from woundscan.core.types import CameraIntrinsics, ScanFrame

        self.frames += 1
        h, w = 24, 32
        v, u = np.mgrid[0:h, 0:w]
        pts = np.dstack([(u - w / 2) * 1e-3, (v - h / 2) * 1e-3, np.full((h, w), 0.6)]).astype(np.float32)
        nrm = np.zeros((h, w, 3), np.float32)
        nrm[..., 2] = -1.0
        return ScanFrame(points=pts, normals=nrm, intensity=np.full((h, w), 0.5, np.float32),
                         confidence=np.ones((h, w), np.float32), timestamp=float(self.frames), frame_id=self.frames,
                         intrinsics=CameraIntrinsics(width=w, height=h, fx=40.0, fy=40.0, cx=w / 2, cy=h / 2))


class AcquiringCompute(FakeCompute):
    """Accepts every view and fuses what it was given: enough for ScanRun to write views."""

    async def add_view(self, index, scan, rgbd, T_base_scanner_prior):
        from woundscan.acquisition.station.compute import ViewOutcome
        from woundscan.nbv.types import RegistrationResult

        self.calls.append(f"add_view {index}")
        reg = RegistrationResult(index, True, T_base_scanner_prior, 0.9, 1e-4, 0.0, 0.0)
        return ViewOutcome(registration=reg, mask=None, tissue=None, detected=True, view_points=768,
                           model_points=768 * (index + 1), preview=np.zeros((0, 3)), coverage_estimate=0.5,
                           time_s=0.01)

    async def fused_cloud(self, voxel_m=0.001):
        from woundscan.nbv.model import FusedCloud

        p = np.random.default_rng(0).uniform(-0.01, 0.01, (50, 3)) + [0.45, 0.0, 0.0]
        return FusedCloud(points=p, normals=np.tile([0.0, 0.0, 1.0], (50, 1)), colors=np.full((50, 3), 0.5),
                          labels=np.ones(50, np.int32), views=np.ones(50, np.int32))


async def test_a_failed_view_write_ends_the_scan_and_keeps_the_views_written(station, monkeypatch):
    """Views are written behind the next move (issue 18.4): a disk error on view 2 ends the scan as a
    fault naming the view, before view 3 is captured; view 1 stays in the bundle."""
    import errno

    from woundscan.acquisition.recording.bundle import BundleWriter

    _passing_gate(monkeypatch)
    station.arm.move_s = 0.5  # a move takes time: the failed write is seen before the next capture
    station.scanner = FakeScanner()
    station.compute = AcquiringCompute(initial=PlanResult(next_view=_view(), stop=StopDecision(False)),
                                       plans=[PlanResult(next_view=_view(Q0 + 0.2), stop=StopDecision(False)),
                                              PlanResult(next_view=_view(Q0 + 0.3), stop=StopDecision(False)),
                                              PlanResult(next_view=None, stop=StopDecision(True, "max_views"))])
    real_add_view = BundleWriter.add_view
    calls = []

    def add_view(self, **kw):
        calls.append(kw["time_s"])
        if len(calls) == 2:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_add_view(self, **kw)

    monkeypatch.setattr(BundleWriter, "add_view", add_view)
    outcome, manifest = await _run(station)
    assert outcome.reason == "fault" and "writing view 2 to the bundle failed" in outcome.fault, outcome.fault
    assert manifest["termination_reason"] == "fault" and "No space left" in manifest["termination_detail"]
    # view 3 was moved to (the write ran behind that move) but never captured
    assert station.scanner.frames == 2 and calls == [1.0, 2.0]
    assert [v["index"] for v in manifest["views"]] == [0], manifest["views"]
    assert station.supervisor.trips and station.supervisor.trips[0][1] == "BundleWriteFailed"
