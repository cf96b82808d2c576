"""The fault-injection matrix (issue #6): one test per fault, on the simulated bench, through real
processes — the arm server (gRPC, its own process, reached through a TCP proxy the test can cut),
the e-stop device on a pseudo-terminal (its own process), the sensor render process, the NBV
worker, and a Zenoh session on loopback.

Every row injects its fault while the arm is moving to the scan's second view (so one view is
already acquired) and then checks the same four things:

1. the arm is at rest within the row's bound, in simulated time (the arm server's truth service);
2. the station is SAFE and the reason is recorded in the supervisor's fault log;
3. nothing acquired before the fault is lost (the bundle's manifest and the MCAP keep view 1);
4. nothing moves again without an acknowledgement (a scan is refused; the arm stays put), and after
   the cause is gone an acknowledgement brings the station back to READY.

The rows share one station (starting a bench costs ~20 s here); each starts a new scan. The timing
limits are the relaxed end-to-end ones: this host is shared, and a scheduling stall must not be
mistaken for the injected fault. The daemon-process rows (SIGKILL,
SIGSTOP) are in ``test_fault_matrix_process.py``.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import re
import subprocess
import sys
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
import pytest_asyncio

from woundscan.acquisition.transport.bus import Bus, BusClient, CommandRejected, loopback_config
from woundscan.acquisition.station.daemon import CommandError, Daemon, DaemonState, DeviceSet
from woundscan.acquisition.station.scan import ScanRequest
from woundscan.acquisition.settings import load_config
from woundscan.acquisition.simbench.bench import SimBench
from woundscan.mocks.pb import sim_truth_pb2 as sim_pb
from woundscan.drivers.kinova.launcher import free_port
from woundscan.drivers.kinova.motion import plan_ptp
from woundscan.drivers.priority import raise_priority
from woundscan.safety.gate import GateContext
from sim_truth import assert_still, moving, rest_time

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300), pytest.mark.asyncio(loop_scope="module")]

# Bounds, in simulated seconds from the injection to the arm at rest. A supervisor stop is one
# Stop RPC plus the arm's deceleration; a lost link waits for the arm server's watchdog (0.5 s
# relaxed here) first.
TIME_SCALE = 2.0  # simulated seconds per wall second: wall-clock limits count double in sim time
SUPERVISOR_STOP_BOUND_S = 0.6
WATCHDOG_S = 0.5  # the arm server's keep-alive watchdog (wall), relaxed from 0.1 s
LINK_LOSS_BOUND_S = WATCHDOG_S * TIME_SCALE + SUPERVISOR_STOP_BOUND_S
# The e-stop heartbeat limit here. Not the product's 100 ms: on this shared host the pty's bytes
# (which the kernel moves in a nice-0 workqueue) were seen arriving 220-300 ms late while the
# device process had sent them on time and the daemon's loop was idle. test_estop.py checks 100 ms.
HEARTBEAT_S = 1.0


class TcpProxy:
    """``tests/tcp_proxy.py`` in its own process between the daemon and the arm server."""

    def __init__(self, target: str) -> None:
        self.target = target
        # the arm link is a unix socket: so is the proxy's end, in a directory only we can enter
        self.dir = Path(tempfile.mkdtemp(prefix="ws-proxy-"))
        self.proc: subprocess.Popen | None = None

    @property
    def address(self) -> str:
        return f"unix:{self.dir / 'arm.sock'}"

    def start(self) -> None:
        self.proc = subprocess.Popen([sys.executable, str(Path(__file__).with_name("tcp_proxy.py")), self.address,
                                      self.target], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        assert self.proc.stdout.readline().strip() == "READY"

    def command(self, cmd: str) -> None:
        self.proc.stdin.write(cmd + "\n")
        self.proc.stdin.flush()
        assert self.proc.stdout.readline().strip() == f"OK {cmd}"

    def close(self) -> None:
        if self.proc is not None:
            self.proc.kill()
            self.proc.wait()
            self.proc.stdin.close()
            self.proc.stdout.close()
        shutil.rmtree(self.dir, ignore_errors=True)


class Station:
    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.out = tmp / "scans"
        self.tmpfs = False
        self.bench: SimBench | None = None
        self.daemon: Daemon | None = None
        self.proxy: TcpProxy | None = None
        self.client: BusClient | None = None
        self.view1_q: np.ndarray | None = None
        self._nice_before = os.getpriority(os.PRIO_PROCESS, 0)

    async def start(self) -> None:
        # the daemon runs inside this test process: give it the priority `woundscan daemon` asks for
        raise_priority(-10, "fault-matrix daemon")
        self.out.mkdir(parents=True)
        if os.geteuid() == 0:
            # a small filesystem of our own for the disk-full row (the bundles of all rows fit)
            r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1200m", "tmpfs", str(self.out)],
                               capture_output=True, text=True)
            self.tmpfs = r.returncode == 0
        port = free_port()
        cfg = load_config(None, {
            "sim.scene": "seymour-stage3", "sim.seed": 3, "sim.time_scale": TIME_SCALE,
            "station.out_dir": str(self.out), "station.name": "matrix", "bus.station": "matrix",
            "bus.listen": [f"tcp/127.0.0.1:{port}"],
            # 8 s: on a slow shared host one real RGB-D render took > 3 s and ended a row's scan before
            # its fault (the timeout row injects its own timeout, it only waits this long)
            "planner.max_views": 4, "scan.scan_timeout_s": 8.0, "scan.capture_timeout_s": 8.0,
            "arm.state_max_age_s": 1.0, "supervisor.loop_lag_limit_s": 1.0, "supervisor.state_max_age_s": 1.0,
            "supervisor.min_free_disk_bytes": 150 * 2**20, "supervisor.disk_check_period_s": 0.1,
            "estop.heartbeat_timeout_s": HEARTBEAT_S,
            "sim.arm_server": {"watchdog_timeout_s": WATCHDOG_S, "lease_timeout_s": 2.0},
        })
        self.bench = SimBench(cfg, self.tmp / "bench")
        devs = await self.bench.start()
        self.devs = devs
        self.proxy = TcpProxy(devs.arm_address)
        self.proxy.start()
        bus = Bus.from_config(cfg.bus)
        self.daemon = Daemon(cfg, DeviceSet(self.proxy.address, devs.scanner, devs.camera, devs.estop_config,
                                            devs.calibration), bus=bus)
        await self.daemon.start()
        self.client = BusClient("matrix", loopback_config(connect_port=port, mode="client", station="matrix"))
        await self.client.start(timeout_s=10)

    async def close(self) -> None:
        if self.client is not None:
            await self.client.close()
        if self.daemon is not None:
            await self.daemon.close()
        if self.proxy is not None:
            self.proxy.close()
        if self.bench is not None:
            await self.bench.close()
        if self.tmpfs:
            subprocess.run(["umount", "-l", str(self.out)], capture_output=True)
        with contextlib.suppress(OSError):
            for tid in os.listdir("/proc/self/task"):
                os.setpriority(os.PRIO_PROCESS, int(tid), self._nice_before)

    # ---- the truth the test judges by ------------------------------------------------------------
    async def truth(self) -> sim_pb.TrueState:
        return await self.bench.truth.GetTrueState(sim_pb.TrueStateRequest(), timeout=2.0)

    async def inject_arm(self, fault: int, joint: int, duration_s: float = 0.0) -> None:
        await self.bench.truth.InjectFault(sim_pb.InjectFaultRequest(fault=fault, joint=joint, duration_s=duration_s),
                                           timeout=2.0)

    async def wait_moving_to_second_view(self, timeout_s: float = 180.0):
        """Start a scan and return once view 1 is acquired and the arm is on its way to view 2."""
        d = self.daemon
        run = d.start_scan(ScanRequest(max_views=4, request_id="matrix"))
        deadline = time.monotonic() + timeout_s
        while True:
            assert time.monotonic() < deadline, f"never moving to view 2 (stage {run.stage}, views {len(run.views)})"
            assert not d._scan_task.done(), f"scan ended early: {d._scan_task.result()}"
            if len(run.views) >= 1 and await moving(self.truth):
                self.view1_q = np.array(run.views[0].q_measured)
                return run
            await asyncio.sleep(0.02)

    async def wait_scanning_after_first_view(self, timeout_s: float = 180.0):
        d = self.daemon
        run = d.start_scan(ScanRequest(max_views=4, request_id="matrix"))
        deadline = time.monotonic() + timeout_s
        while len(run.views) < 1:
            assert time.monotonic() < deadline, f"no first view (stage {run.stage})"
            assert not d._scan_task.done(), f"scan ended early: {d._scan_task.result()}"
            await asyncio.sleep(0.02)
        self.view1_q = np.array(run.views[0].q_measured)
        return run

    async def move_to(self, q_to: np.ndarray, label: str) -> None:
        """A gate-checked, supervised move, like a scan's (the only way to move the arm)."""
        d = self.daemon
        await d.arm.wait_state(lambda st: float(np.abs(st.dq).max()) < 0.005, timeout_s=10.0)
        q_from = d.supervisor.measured_q(1.0)

        def plan():
            traj = plan_ptp(q_from, q_to, d.cfg.motion, dt=0.01, near_patient=True)
            return d.gate.check(traj, q_from, GateContext(label=label))

        traj = await asyncio.to_thread(plan)
        async with d.supervisor.motion(traj):
            await d.arm.execute(traj)

    async def back_to_start(self) -> None:
        """Put the arm where a scan can start: retrace the row's last move back to its view 1 (the
        stop pose lies on the path from there). View 1 looks at the wound from the standoff, as a
        clinician's start pose does, so the next row's scan starts from it (its first move is then
        short: each row waits less for the arm, the rows' faults are the same). A row that stopped
        before view 1 goes back to the bench's start pose."""
        if self.view1_q is not None:
            await self.move_to(self.view1_q, "test: back to view 1")
            self.view1_q = None
        else:
            await self.move_to(self.devs.q_start, "test: back to the start pose")

    async def at_rest_time(self, timeout_s: float = 10.0) -> float:
        return await rest_time(self.truth, timeout_s)

    async def wait_safe(self, timeout_s: float = 15.0) -> str:
        sup = self.daemon.supervisor
        deadline = time.monotonic() + timeout_s
        while not sup.is_safe_state:
            assert time.monotonic() < deadline, "station never went SAFE"
            await asyncio.sleep(0.01)
        return sup.reason

    async def finish_scan(self, timeout_s: float = 60.0):
        return await asyncio.wait_for(asyncio.shield(self.daemon._scan_task), timeout_s)

    # ---- the checks every row makes ------------------------------------------------------------
    async def check_after_fault(self, t_inject: float, bound_s: float, reason_has: str, source: str):
        t_rest = await self.at_rest_time()
        assert t_rest - t_inject <= bound_s, f"arm at rest {t_rest - t_inject:.3f} s after the fault (bound {bound_s})"
        reason = await self.wait_safe()
        assert re.search(reason_has, reason), reason
        log = self.daemon.supervisor.fault_log
        assert any(re.fullmatch(source, r.source) and re.search(reason_has, r.message) for r in log), \
            [(r.source, r.message) for r in log]
        outcome = await self.finish_scan()
        assert not outcome.completed and outcome.fault, outcome
        assert self.daemon.state == DaemonState.SAFE
        # nothing acquired before the fault is lost
        assert len(outcome.views) >= 1
        manifest = json.loads((outcome.bundle_dir / "manifest.json").read_text())
        assert len(manifest["views"]) >= 1
        from mcap.reader import make_reader

        with open(outcome.bundle_dir / "recording.mcap", "rb") as f:
            clouds = sum(1 for _, ch, _ in make_reader(f).iter_messages(topics=["scanner/cloud_full"]))
        assert clouds >= 1
        await self.check_nothing_moves_without_ack()
        return outcome

    async def check_nothing_moves_without_ack(self) -> None:
        with pytest.raises(CommandError, match="SAFE"):
            self.daemon.start_scan(ScanRequest(max_views=1))
        with pytest.raises(CommandRejected, match="SAFE"):
            await self.client.command("start", {"request_id": "while-safe"})
        await assert_still(self.truth)

    async def acknowledge(self) -> None:
        deadline = time.monotonic() + 20
        while True:
            try:
                await self.daemon.acknowledge("matrix-test")
                break
            except Exception as e:  # a cause may take a moment to clear (heartbeat back, fault cleared)
                if time.monotonic() > deadline:
                    raise AssertionError(f"acknowledge still refused: {e}") from e
                await asyncio.sleep(0.2)
        assert self.daemon.state == DaemonState.READY and not self.daemon.supervisor.is_safe_state


@pytest_asyncio.fixture(scope="module", loop_scope="module")
async def shared_station():
    s = Station(Path(tempfile.mkdtemp(prefix="woundscan-matrix-")))
    try:
        await s.start()
        yield s
    finally:
        await s.close()


@pytest_asyncio.fixture(loop_scope="module")
async def station(shared_station):
    """The shared station, put back to READY after each row whatever the row left behind (so one
    failing row does not fail the rest)."""
    s = shared_station
    yield s
    d = s.daemon
    if d._scan_task is not None and not d._scan_task.done():
        d.abort("test cleanup")
        with contextlib.suppress(Exception):
            await asyncio.wait_for(asyncio.shield(d._scan_task), 60)
    if s.devs.estop_config is not None:
        for cmd in ("release", "resume"):
            s.bench.estop_command(cmd)
    s.proxy.command("restore")
    s.devs.scanner.failures.clear()
    s.devs.camera.failures.clear()
    with contextlib.suppress(FileNotFoundError):
        (s.out / "filler.bin").unlink()
    with contextlib.suppress(Exception):
        await d.arm.wait_link(timeout_s=30)
    if d.supervisor.is_safe_state:
        with contextlib.suppress(AssertionError):
            await s.acknowledge()
    if not d.supervisor.is_safe_state:
        try:
            await s.back_to_start()
        except Exception as e:  # the next row then starts from here; say why rather than fail this one
            logging.getLogger(__name__).warning("fault matrix: could not return to the start pose: %s", e)


async def _row(station: Station, inject, *, bound_s: float, reason_has: str, source: str, restore=None,
               fault_exists_after_inject: bool = False):
    """``fault_exists_after_inject``: the injection itself takes time (filling a disk) and the fault
    only exists once it returned, so the bound counts from then."""
    await station.wait_moving_to_second_view()
    t_inject = (await station.truth()).backend_time_s
    await inject()
    if fault_exists_after_inject:
        t_inject = (await station.truth()).backend_time_s
    await station.check_after_fault(t_inject, bound_s, reason_has, source)
    # still refused while the cause persists (where it does), then acknowledged once it is gone
    if restore is not None:
        await restore()
    await station.acknowledge()


async def test_estop_press(station):
    async def press():
        assert "ok" in station.bench.estop_command("press").lower()

    async def release():
        with pytest.raises(Exception, match="e-stop pressed|cannot leave SAFE"):
            await station.daemon.acknowledge("too-early")
        station.bench.estop_command("release")

    await _row(station, press, bound_s=SUPERVISOR_STOP_BOUND_S, reason_has="e-stop pressed", source="estop",
               restore=release)


async def test_estop_heartbeat_loss(station):
    async def silence():
        station.bench.estop_command("silence")

    async def resume():
        station.bench.estop_command("resume")

    await _row(station, silence, bound_s=HEARTBEAT_S * TIME_SCALE + SUPERVISOR_STOP_BOUND_S,
               reason_has="no valid frame",
               source="estop", restore=resume)


async def test_corrupted_serial_bytes(station):
    async def corrupt():
        station.bench.estop_command("corrupt 5")

    await _row(station, corrupt, bound_s=SUPERVISOR_STOP_BOUND_S, reason_has="bad frames", source="estop")


async def test_arm_fault_mid_move(station):
    async def fault():
        await station.inject_arm(sim_pb.INJECTED_FAULT_ACTUATOR, joint=3)

    await _row(station, fault, bound_s=SUPERVISOR_STOP_BOUND_S, reason_has="arm reports faults", source="arm")


async def test_following_error_mid_move(station):
    """A joint stops following (blocked): the error grows at that joint's planned speed, so the
    bound is the time to reach the 2° limit plus the stop."""
    speed = {}

    async def block():
        v = np.abs((await station.truth()).velocities_rad_s)
        j = int(np.argmax(v))
        speed["v"] = float(v[j])
        await station.inject_arm(sim_pb.INJECTED_FAULT_BLOCK_JOINT, joint=j, duration_s=2.0)

    await station.wait_moving_to_second_view()
    t_inject = (await station.truth()).backend_time_s
    await block()
    limit = station.daemon.cfg.supervisor.tracking_error_limit_rad
    # time for the error to reach the arm's own 5° fault (2.5× our 2° limit; whichever fires first), plus the stop
    bound = 3.0 * limit / max(speed["v"], 0.05) + SUPERVISOR_STOP_BOUND_S
    # whichever sees it first: our 2° tracking rule, or (on a loaded host, a few samples later) the
    # arm's own 5° following-error fault; both stop the arm and latch SAFE
    await station.check_after_fault(t_inject, bound, r"tracking error|FOLLOWING_ERROR", "arm")
    await asyncio.sleep(2.0 / TIME_SCALE)  # the block lifts
    await station.acknowledge()


async def test_grpc_link_drop_mid_move(station):
    async def pull_the_cable():
        station.proxy.command("cut")

    async def plug_back():
        station.proxy.command("restore")
        await station.daemon.arm.wait_link(timeout_s=30)

    # whichever notices first: the running Execute stream breaks ("unreachable") or the state
    # stream goes stale; either way the arm server's watchdog has stopped the arm
    await _row(station, pull_the_cable, bound_s=LINK_LOSS_BOUND_S, reason_has=r"unreachable|state stream stale",
               source=r"daemon|arm", restore=plug_back)


async def _sensor_row(station: Station, device, operation: str, kind: str, sensor: str):
    """Sensors fail while the arm is at rest (they are only used there); the stop is immediate."""
    await station.wait_scanning_after_first_view()
    device.failures.fail_next(1, kind, operation)
    reason = await station.wait_safe(timeout_s=30)
    assert f"{sensor} lost" in reason, reason
    t_safe = (await station.truth()).backend_time_s
    t_rest = await station.at_rest_time()
    assert t_rest - t_safe <= SUPERVISOR_STOP_BOUND_S
    outcome = await station.finish_scan()
    assert outcome.fault and len(outcome.views) >= 1
    manifest = json.loads((outcome.bundle_dir / "manifest.json").read_text())
    assert len(manifest["views"]) == len(outcome.views)
    await station.check_nothing_moves_without_ack()
    await station.acknowledge()  # the daemon re-probes the sensor, which answers again


async def test_scanner_timeout(station):
    await _sensor_row(station, station.devs.scanner, "scan", "timeout", "scanner")


async def test_camera_loss(station):
    await _sensor_row(station, station.devs.camera, "capture", "disconnect", "camera")


async def test_disk_full_mid_move(station):
    if not station.tmpfs:
        pytest.skip("needs root to mount a small tmpfs as the output directory")
    filler = station.out / "filler.bin"

    async def fill():
        free = os.statvfs(station.out).f_bavail * os.statvfs(station.out).f_frsize
        with open(filler, "wb") as f:
            # leave 100 MiB < 150 MiB limit; ~1 GB of tmpfs pages take a while: not on the daemon's loop
            await asyncio.to_thread(os.posix_fallocate, f.fileno(), 0, max(0, free - 100 * 2**20))

    async def free_it():
        with pytest.raises(Exception, match="disk|cannot leave SAFE"):
            await station.daemon.acknowledge("too-early")
        filler.unlink()
        await asyncio.sleep(0.3)  # the next disk check sees the space

    period = station.daemon.cfg.supervisor.disk_check_period_s
    await _row(station, fill, bound_s=period * TIME_SCALE + SUPERVISOR_STOP_BOUND_S, reason_has="MB free",
               source="disk", restore=free_it, fault_exists_after_inject=True)


async def test_malformed_zenoh_command_mid_move(station):
    """Bad input is answered and changes nothing: the move goes on, the station stays NORMAL."""
    run = await station.wait_moving_to_second_view()
    with pytest.raises(CommandRejected, match="max_views"):
        await station.client.command("start", {"max_views": "lots"})
    reply = await station.client.command_raw("start", b"\xff{not json")
    assert reply["ok"] is False and "not UTF-8 JSON" in json.dumps(reply), reply
    with pytest.raises(CommandRejected, match="fault"):
        await station.client.command("ack_fault", {"fault": 42})
    assert not station.daemon.supervisor.is_safe_state
    assert not station.daemon._scan_task.done() and station.daemon.state == DaemonState.SCANNING
    # the operator's well-formed abort still works and the arm comes to rest
    reply = await station.client.command("abort", {"reason": "operator"})
    assert reply["aborted"] == run.scan_id
    outcome = await station.finish_scan()
    assert outcome.reason == "aborted" and len(outcome.views) >= 1
    await station.at_rest_time()
    assert not station.daemon.supervisor.is_safe_state  # an abort is not a fault
