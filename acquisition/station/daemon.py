"""The acquisition daemon: owns the devices, the safety layer and the bus; runs scans.

States: unconfigured → connecting → ready ⇄ scanning; any safety stop → safe (latched until an
operator acknowledges); an unrecoverable device error at start → fault.

The same class serves the one-shot ``woundscan scan`` and the long-running ``woundscan daemon``
(commands over Zenoh). Devices are connected concurrently; if several fail, one error names every
one of them, so an engineer at a new station sees the whole picture at once.
"""

from __future__ import annotations

import asyncio
import contextlib
import enum
import gc
import json
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from woundscan.acquisition.transport import schemas
from woundscan.acquisition.station.compute import ComputeWorker
from woundscan.acquisition.transport.bus import (AbortCommand, AckFaultCommand, Bus, BusLogHandler, CommandError,
                                                 RecoverCommand, StartCommand)
from woundscan.acquisition.station.detection import WoundDetector, make_detector
from woundscan.acquisition.station.looplag import LoopLagMonitor
from woundscan.acquisition.recording.recorder import prepare_writer_process
from woundscan.acquisition.station.scan import JOINT_NAMES, Progress, ScanOutcome, ScanRequest, ScanRun, StationContext
from woundscan.acquisition.settings import WoundscanConfig
from woundscan.core import registry
from woundscan.core.device import Device
from woundscan.core.errors import DeviceError, WoundscanError
from woundscan.drivers.kinova.client import ArmClient
from woundscan.drivers.kinova.collision import CollisionModel
from woundscan.drivers.kinova.kinematics import Gen3Kinematics
from woundscan.drivers.kinova.motion import MotionError, MotionProfile, plan_ptp
from woundscan.core.sensors import RgbdCamera, Scanner
from woundscan.core.types import Calibration
from woundscan.safety.estop import EstopConfig, EstopReader
from woundscan.safety.gate import GateContext, TrajectoryGate
from woundscan.safety.limits import SafetyError
from woundscan.safety.supervisor import Supervisor, arm_client_states

log = logging.getLogger(__name__)


class DaemonState(str, enum.Enum):
    UNCONFIGURED = "unconfigured"
    CONNECTING = "connecting"
    READY = "ready"
    SCANNING = "scanning"
    SAFE = "safe"
    FAULT = "fault"
    CLOSED = "closed"


class ConnectError(WoundscanError):
    """One or more devices failed to connect. ``failures`` maps device name → error."""

    def __init__(self, failures: dict[str, BaseException]) -> None:
        self.failures = failures
        super().__init__("could not connect: " + "; ".join(_named(k, v) for k, v in failures.items()))


def _named(device: str, e: BaseException) -> str:
    """``device: why`` — unless the device's own error already starts with its name (DeviceError does)."""
    s = _short(e)
    return s if s.startswith(f"{device}:") else f"{device}: {s}"


def _short(e: BaseException) -> str:
    s = str(e)
    return s if s else type(e).__name__


@dataclass
class DeviceSet:
    """What the daemon drives. ``arm_address`` is the arm server's HOST:PORT."""

    arm_address: str
    scanner: Scanner
    camera: RgbdCamera
    estop: EstopConfig | None
    calibration: Calibration  # nominal (what the station was calibrated to)


class Daemon:
    def __init__(self, cfg: WoundscanConfig, devices: DeviceSet, *, bus: Bus | None = None,
                 detector: WoundDetector | None = None, sim_info: dict[str, Any] | None = None,
                 evaluate: Callable | None = None) -> None:
        self.cfg = cfg
        self.devices = devices
        self.bus = bus
        self.state = DaemonState.UNCONFIGURED
        self.detector = detector or make_detector(cfg.detection)
        self.sim_info = sim_info
        self.evaluate = evaluate
        self.kinematics = Gen3Kinematics(calibration=devices.calibration, config=cfg.kinematics)
        env_model = CollisionModel(self.kinematics)
        self.gate = TrajectoryGate(cfg.safety, self.kinematics, env_model)
        # registration and planning run in a worker process (Open3D holds the GIL); the planner's
        # reachability there uses the same keep-out volumes the gate enforces
        self.compute = ComputeWorker()
        self.arm = ArmClient(devices.arm_address, verifier=self.gate, state_rate_hz=cfg.arm.state_rate_hz,
                             tls=cfg.arm.tls, server_uid=cfg.arm.server_uid)  # the link checks the server
        self.estop: EstopReader | None = (registry.load("estop", devices.estop.backend)(devices.estop)
                                          if devices.estop is not None else None)
        self.supervisor: Supervisor | None = None
        d = cfg.diagnostics
        self._stall_trace = open(d.stall_trace_file, "a", encoding="utf-8") if d.stall_trace_file else None
        self.lag = LoopLagMonitor(stall_trace=self._stall_trace, stall_trace_after_s=d.stall_trace_after_s)
        self.run: ScanRun | None = None
        self._scan_task: asyncio.Task | None = None
        self.last_outcome: ScanOutcome | None = None
        self.last_progress: Progress | None = None
        self._telemetry_task: asyncio.Task | None = None
        self._log_handler: logging.Handler | None = None
        self._root_level = logging.NOTSET
        self._progress_listeners: list[Callable[[Progress], None]] = []
        self.fault = ""

    # ------------------------------------------------------------------ lifecycle
    async def start(self) -> None:
        self.state = DaemonState.CONNECTING
        # Everything imported and built so far lives for the whole run: move it out of the cyclic
        # collector's reach, whose full passes over Open3D/Pinocchio-sized heaps took >150 ms here
        # (the keep-alives and the supervisor share this loop).
        # (before any device with a heartbeat is opened: the collection itself is such a pause)
        gc.collect()
        gc.freeze()
        self.lag.start()
        named: list[tuple[str, Any]] = [
            (self.arm.name, self.arm.connect(self.cfg.arm.connect_timeout_s)),
            (self.devices.scanner.name, self.devices.scanner.connect()),
            (self.devices.camera.name, self.devices.camera.connect()),
        ]
        if self.estop is not None:
            named.append((f"estop@{self.devices.estop.port}", self.estop.open()))
        if self.bus is not None:
            named.append((f"zenoh-bus[{self.bus.station}]", self.bus.start()))
        named.append((self.compute.name, self.compute.start()))
        if self.cfg.recorder.writer_process:  # the first scan's recorder need not wait for its writer
            named.append(("mcap writer", asyncio.to_thread(prepare_writer_process, True)))
        results = await asyncio.gather(*(aw for _, aw in named), return_exceptions=True)
        failures = {name: r for (name, _), r in zip(named, results) if isinstance(r, BaseException)}
        if failures:
            self.state = DaemonState.FAULT
            self.fault = str(ConnectError(failures))
            await self._close_devices()
            raise ConnectError(failures)
        info = self.arm.info
        # The arm's own hard limits, when tighter than the model's, win (DESIGN.md).
        self.kinematics.tighten_limits(info.position_min_rad, info.position_max_rad, info.velocity_max_rad_s)
        await self.arm.wait_state(timeout_s=self.cfg.arm.connect_timeout_s)

        self.supervisor = Supervisor(self.cfg.supervisor, self._stop_arm,
                                     arm_states=arm_client_states(self.arm, timeout_s=0.5),
                                     estop_events=self.estop.subscribe() if self.estop is not None else None,
                                     output_dir=self._out_dir(), latch_path=self._latch_path())
        self.supervisor.add_stop_listener(self.gate.revoke_all)
        self.supervisor.add_stop_listener(self._on_safety_stop)
        await self.supervisor.start()
        await self._wait_supervised_state()
        if self.bus is not None:
            self.bus.serve_commands(self._on_command)
            level = logging.getLevelName(self.cfg.diagnostics.bus_log_level)
            self._log_handler = BusLogHandler(self.bus, level)
            root = logging.getLogger()
            # The remote log tail must not depend on the console's -v: let the root logger pass the
            # bus's level (the console handler keeps its own level, set by the CLI).
            self._root_level = root.level
            if root.getEffectiveLevel() > level:
                root.setLevel(level)
            root.addHandler(self._log_handler)
        # before the telemetry starts: its statuses would say "connecting" meanwhile (a monitor counting
        # them took one of those for the daemon's answer)
        await self.compute.warmed(self.cfg.arm.connect_timeout_s)
        self._telemetry_task = asyncio.get_running_loop().create_task(self._telemetry(), name="daemon-telemetry")
        # a latched SAFE from the previous run (or a crash) holds until an operator acknowledges
        self.state = DaemonState.SAFE if self.supervisor.is_safe_state else DaemonState.READY
        # a status to answer the status queryable with from the moment the daemon says it is ready
        # (the telemetry loop's first one comes 0.5 s later)
        self._publish_status()
        log.info("daemon ready: arm %s (%s), scanner %s, camera %s", self.arm.name, info.backend,
                 self.devices.scanner.name, self.devices.camera.name)

    async def _wait_supervised_state(self) -> None:
        """Ready means the supervisor already watches a live state stream (moves start from it)."""
        deadline = time.monotonic() + self.cfg.arm.connect_timeout_s
        while True:
            try:
                self.supervisor.measured_q()
                return
            except WoundscanError as e:
                if time.monotonic() > deadline:
                    raise ConnectError({self.arm.name: e}) from None
            await asyncio.sleep(0.01)

    def _latch_path(self) -> Path | None:
        st = self.cfg.station
        if st.safety_latch_file is not None:
            return Path(st.safety_latch_file)
        if self.cfg.mode == "hardware":
            return self._out_dir() / f".safety-latch-{st.name}.json"
        return None

    def _out_dir(self) -> Path:
        p = Path(self.cfg.station.out_dir)
        p.mkdir(parents=True, exist_ok=True)
        return p

    async def close(self) -> None:
        if self.state == DaemonState.CLOSED:
            return
        if self._scan_task is not None and not self._scan_task.done():
            self.run.abort("daemon shutting down")
            with contextlib.suppress(Exception):
                await asyncio.wait_for(asyncio.shield(self._scan_task), 30.0)
        if self._telemetry_task is not None:
            self._telemetry_task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._telemetry_task
        if self._log_handler is not None:
            logging.getLogger().removeHandler(self._log_handler)
            logging.getLogger().setLevel(self._root_level)
            self._log_handler = None
        if self.supervisor is not None:
            await self.supervisor.close()
        await self._close_devices()
        await self.lag.stop()
        if self._stall_trace is not None:
            self._stall_trace.close()
        self.state = DaemonState.CLOSED

    async def _close_devices(self) -> None:
        if self.arm.connected:
            with contextlib.suppress(Exception):
                await self.arm.stop(timeout_s=1.0)
        devs: list[Device] = [self.devices.scanner, self.devices.camera, self.arm]
        await asyncio.gather(*(d.close() for d in devs), return_exceptions=True)
        if self.estop is not None:
            with contextlib.suppress(Exception):
                await self.estop.close()
        for what, closer in (("bus", self.bus.close if self.bus is not None else None),
                             ("nbv worker", self.compute.close)):
            if closer is None:
                continue
            try:
                await closer()
            except Exception as e:  # keep closing the rest; say what failed
                log.warning("closing the %s failed: %s", what, e)

    async def _stop_arm(self, reason: str) -> None:
        await self.arm.stop(timeout_s=self.cfg.supervisor.stop_timeout_s)

    def _on_safety_stop(self, rec) -> None:
        self.state = DaemonState.SAFE
        self.fault = f"{rec.source}: {rec.message}"
        if self.run is not None:
            self.run.abort(f"safety stop: {rec.message}")

    # ------------------------------------------------------------------ scans
    def add_progress_listener(self, cb: Callable[[Progress], None]) -> None:
        self._progress_listeners.append(cb)

    def _progress(self, p: Progress) -> None:
        self.last_progress = p
        for cb in self._progress_listeners:
            cb(p)
        self._publish_status()

    def _context(self) -> StationContext:
        return StationContext(cfg=self.cfg, arm=self.arm, scanner=self.devices.scanner, camera=self.devices.camera,
                              detector=self.detector, kinematics=self.kinematics, compute=self.compute,
                              gate=self.gate, supervisor=self.supervisor, calibration=self.devices.calibration,
                              publish=self._publish, sim_info=self.sim_info, evaluate=self.evaluate)

    def start_scan(self, request: ScanRequest | None = None) -> ScanRun:
        """Begin a scan in the background. Refused (CommandError) while one runs or while SAFE."""
        if self.state in (DaemonState.UNCONFIGURED, DaemonState.CONNECTING, DaemonState.CLOSED, DaemonState.FAULT):
            raise CommandError(f"station is {self.state.value}, cannot scan")
        # SAFE first: it is what the operator must act on (a scan still winding down after the
        # stop would otherwise be the reason given)
        if self.supervisor.is_safe_state:
            raise CommandError(f"station is SAFE after '{self.supervisor.reason}'; acknowledge the fault first")
        if self._scan_task is not None and not self._scan_task.done():
            raise CommandError(f"a scan is already running ({self.run.scan_id}, {self.run.stage.value}); "
                               "abort it first")
        ok, why = self.supervisor.motion_permitted()
        if not ok:
            raise CommandError(f"motion not permitted: {why}")
        self.run = ScanRun(self._context(), request, self._progress)
        self.state = DaemonState.SCANNING
        self._scan_task = asyncio.get_running_loop().create_task(self._run_scan(self.run), name="scan")
        return self.run

    async def _run_scan(self, run: ScanRun) -> ScanOutcome:
        self.lag.reset()
        try:
            outcome = await run.run()
        finally:
            self.state = DaemonState.SAFE if self.supervisor.is_safe_state else DaemonState.READY
        outcome.loop_lag = self.lag.stats()
        if self.bus is not None:
            outcome.published = {k: v.get("published", 0) for k, v in self.bus.stats().items()}
        self.last_outcome = outcome
        self._publish_status()
        self._announce_bundle(outcome)
        return outcome

    def _announce_bundle(self, outcome: ScanOutcome) -> None:
        """``bundle/ready`` once the bundle's manifest says complete (docs/keyspace.md, "Handoff"):
        scan id, path, format version, no patient identifiers. An analysis elsewhere picks it up."""
        if self.bus is None:
            return
        try:
            m = json.loads((Path(outcome.bundle_dir) / "manifest.json").read_text())
        except (OSError, ValueError) as e:
            log.warning("bundle %s: not announced (%s)", outcome.scan_id, e)
            return
        if not m.get("complete"):
            return
        self.bus.publish("bundle/ready", schemas.make_bundle_ready(
            station=self.bus.station, scan_id=str(m.get("scan_id", outcome.scan_id)),
            bundle_path=str(Path(outcome.bundle_dir).resolve()), format_version=int(m.get("format_version", 0)),
            timestamp=time.time(), termination_reason=str(m.get("termination_reason") or outcome.reason),
            views=len(m.get("views") or [])))

    async def scan(self, request: ScanRequest | None = None) -> ScanOutcome:
        self.start_scan(request)
        return await self._scan_task

    def abort(self, reason: str = "operator") -> bool:
        if self.run is not None and self._scan_task is not None and not self._scan_task.done():
            self.run.abort(reason)
            return True
        return False

    async def reprobe_sensors(self) -> dict[str, str]:
        """Re-connect every sensor the supervisor counts as lost; the ones that answer again are
        restored (an acknowledgement is still needed). Returns sensor → what happened."""
        out: dict[str, str] = {}
        devices = {"scanner": self.devices.scanner, "camera": self.devices.camera}
        for key in self.supervisor.active_causes:
            if not key.startswith("sensor."):
                continue
            name = key.split(".", 1)[1]
            dev = devices.get(name)
            if dev is None:
                continue
            try:
                await dev.close()
                await dev.connect()
            except Exception as e:  # still lost: the ack is refused naming it
                out[name] = f"still lost: {e}"
                continue
            self.supervisor.sensor_restored(name)
            out[name] = "answers again"
            log.info("%s answers again after a loss", dev.name)
        return out

    async def acknowledge(self, operator: str) -> str:
        """Leave SAFE for ``operator``: lost sensors are re-probed first; refused while a cause persists."""
        if self.supervisor.is_safe_state:
            await self.reprobe_sensors()
            if "arm.fault" in self.supervisor.active_causes:
                # the operator acknowledging is the decision to clear the arm's own fault (Kortex
                # ClearFaults); the supervisor lets go once the state stream shows it cleared
                with contextlib.suppress(WoundscanError):
                    await self.arm.clear_faults(timeout_s=2.0)
                    await self.arm.wait_state(lambda st: not st.faults, timeout_s=2.0)
                    await asyncio.sleep(2 * self.cfg.supervisor.tick_s)
        rec = self.supervisor.acknowledge(operator)
        if not self.supervisor.is_safe_state and self.state == DaemonState.SAFE:
            self.state = DaemonState.READY
            self.fault = ""
        self._publish_status()
        return rec.message if rec is not None else "not in SAFE"

    async def recover_joint_limits(self, operator: str) -> dict[str, Any]:
        """Bring joints the arm left beyond the gate's position margin back inside, at the gate's
        recovery speed, with the enabling device held (``TrajectoryGate.check_recovery``: every other
        rule still applies). Refused while a scan runs or SAFE is latched (acknowledge first)."""
        if self._scan_task is not None and not self._scan_task.done():
            raise CommandError("a scan is running")
        if self.supervisor.is_safe_state:
            raise CommandError(f"SAFE is latched ({self.supervisor.reason}): acknowledge it first")
        q = self.supervisor.measured_q(self.cfg.arm.state_max_age_s)
        lo, hi = self.gate.position_window()
        inward = 0.25 * self.cfg.safety.joints.position_margin_rad  # end clearly inside, not on the edge
        beyond = (q < lo) | (q > hi)
        target = np.where(beyond, np.clip(q, lo + inward, hi - inward), q)
        joints = [int(j) + 1 for j in np.flatnonzero(beyond)]
        if not joints:
            raise CommandError("every joint is inside the position margin: nothing to recover")
        v = 0.8 * self.cfg.safety.gate.recovery_speed_rad_s
        profile = MotionProfile(np.full(7, v), np.full(7, 4.0 * v), np.full(7, 40.0 * v))
        traj = await asyncio.to_thread(plan_ptp, q, target, profile, 0.01)
        try:
            issued = await asyncio.to_thread(self.gate.check_recovery, traj, q,
                                             enabling_held=self.supervisor.enabling_held(),
                                             context=GateContext(label=f"recovery by {operator}"))
            async with self.supervisor.motion(issued):
                await self.arm.execute(issued)
        except (SafetyError, MotionError) as e:
            raise CommandError(str(e)) from e
        log.info("recovery by %s: joints %s back inside the position margin in %.1f s", operator, joints,
                 issued.duration_s)
        return {"joints": joints, "duration_s": round(issued.duration_s, 2),
                "q_rad": [round(float(x), 4) for x in self.supervisor.measured_q(self.cfg.arm.state_max_age_s)]}

    # ------------------------------------------------------------------ bus
    async def _on_command(self, name: str, cmd) -> dict[str, Any]:
        if isinstance(cmd, RecoverCommand):
            return await self.recover_joint_limits(f"zenoh:{cmd.request_id or 'operator'}")
        if isinstance(cmd, StartCommand):
            run = self.start_scan(ScanRequest(cmd.max_views, cmd.time_budget_s, cmd.request_id, source="cmd/start"))
            return {"scan_id": run.scan_id, "state": self.state.value}
        if isinstance(cmd, AbortCommand):
            if not self.abort(cmd.reason):
                raise CommandError("no scan is running")
            return {"aborted": self.run.scan_id}
        if isinstance(cmd, AckFaultCommand):
            if self.supervisor.state.value == "normal":
                raise CommandError("no fault to acknowledge")
            if cmd.fault.strip() not in (self.supervisor.reason, self.fault):
                raise CommandError(f"the latched fault is '{self.supervisor.reason}', not '{cmd.fault}'")
            try:
                msg = await self.acknowledge(f"zenoh:{cmd.request_id or 'operator'}")
            except WoundscanError as e:
                raise CommandError(str(e)) from None
            return {"acknowledged": msg, "state": self.state.value}
        raise CommandError(f"unknown command {name!r}")

    def _publish(self, topic: str, msg: Any) -> None:
        if self.bus is not None:
            self.bus.publish(topic, msg)

    def status(self) -> dict[str, Any]:
        p = self.last_progress
        return {"station": self.cfg.station.name, "state": self.state.value,
                "scan_id": self.run.scan_id if self.run else "", "stage": p.stage.value if p else "",
                "views": p.view if p else 0, "fault": self.fault}

    def _publish_status(self) -> None:
        if self.bus is None:
            return
        p = self.last_progress
        metrics = {"elapsed_s": p.elapsed_s if p else 0.0, "loop_lag_ms": self.lag.current_lag_s * 1000}
        if p is not None and p.coverage_estimate is not None:
            metrics["coverage_estimate"] = p.coverage_estimate
        if self.run is not None:
            # the time the scan measured in each stage so far (ScanRun._timed; what the bundle's report
            # gets at the end), so a monitor shows measured times rather than ones it infers from status
            # changes it happened to see
            metrics.update({f"stage_{k}_s": v for k, v in self.run.timings.items()})
        self.bus.publish("status", schemas.make_status(
            station=self.cfg.station.name, state=self.state.value, timestamp=time.time(),
            scan_id=self.run.scan_id if self.run else "", views_done=p.view if p else 0,
            fault=self.fault, message=(f"{p.stage.value}: {p.message}" if p else ""), metrics=metrics))

    async def _telemetry(self) -> None:
        """Joint states and the status at a modest rate for monitors (the recorder gets them per view)."""
        period = 0.05
        n = failures = 0
        while True:
            await asyncio.sleep(period)
            n += 1
            if self.bus is None:
                continue
            try:
                self._telemetry_tick(n)
            except Exception as e:  # telemetry must outlive any one bad message; say so, rate-limited
                failures += 1
                if failures == 1 or failures % 200 == 0:
                    log.warning("telemetry: %s: %s (%d so far)", type(e).__name__, e, failures)

    def _telemetry_tick(self, n: int) -> None:
        """One telemetry period: joint states (20 Hz), tf (10 Hz), status (2 Hz)."""
        try:
            s = self.arm.state(max_age_s=1.0)
        except DeviceError:
            s = None
        run = self.run if self._scan_task is not None and not self._scan_task.done() else None
        if s is not None:
            js = schemas.make_joint_state(JOINT_NAMES, s.q, velocity_rad_s=s.dq, effort_nm=s.tau,
                                          timestamp=s.capture_time_s)
            self.bus.publish("joint_states", js)
            if run is not None:
                run.record("joint_states", js)
            if n % 2 == 0:
                tf = self._tf_tree(s.q, s.capture_time_s)
                self.bus.publish("tf", tf)
                if run is not None:
                    run.record("tf", tf)
        if n % 10 == 0:
            self._publish_status()

    def _tf_tree(self, q: np.ndarray, stamp: float):
        """base → every link → flange → scanner / colour → depth, from the measured joints."""
        poses = self.kinematics.link_poses(q)
        cal = self.devices.calibration
        items = [("base", name, T) for name, T in poses.items() if name.endswith("_link")]
        items += [("base", "flange", self.kinematics.fk(q)), ("flange", "scanner", cal.T_flange_scanner),
                  ("flange", "color", cal.T_flange_color), ("color", "depth", cal.T_color_depth)]
        return schemas.transforms_to_frame_transforms(items, timestamp=stamp)


def q_str(q: np.ndarray) -> str:
    return "[" + ", ".join(f"{x:+.3f}" for x in q) + "]"
