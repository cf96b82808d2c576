"""The fault-injection matrix, daemon-process rows: ``woundscan daemon`` frozen (SIGSTOP) or killed
(SIGKILL) while the arm moves. Only the arm server can stop the arm then, so it runs as the
station's own service here — started by the test, outliving every daemon — exactly as on a real
station, and the daemon's e-stop device, sensors and workers share the daemon's process group
(the signal freezes or kills the whole host side at once).

Each of those rows checks: the arm is at rest within the watchdog's bound (simulated time, from
the arm server's truth service); the station is SAFE afterwards with the reason recorded; what was
acquired before is still in the bundle; nothing moves again without an acknowledgement — across
a restart too (the safety latch file).

The SIGTERM/SIGINT row is the daemon's own, orderly stop: the arm at rest within its bound by the
daemon's doing (not the watchdog's), the daemon exits 0 with the scan ended "aborted" and its
bundle and MCAP complete, nothing moves after, and nothing is latched (a deliberate stop is not a
fault), so the restarted daemon starts READY.
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import grpc
import numpy as np
import pytest

from woundscan.acquisition.transport.bus import BusClient, CommandRejected, loopback_config
from arm_fixtures import grpc_aio_engine  # noqa: F401  (autouse: grpc.aio's poller thread is the process's, not a test's leak)
from woundscan.mocks.pb import sim_truth_pb2 as sim_pb
from woundscan.mocks.pb import sim_truth_pb2_grpc as sim_pb_grpc
from woundscan.drivers.kinova.launcher import ArmServerProcess, free_port
from sim_truth import assert_still, moving, rest_time

pytestmark = [pytest.mark.slow, pytest.mark.timeout(400)]

REPO = Path(__file__).resolve().parents[1]
SCENE, SEED = "seymour-stage3", 4
WATCHDOG_S = 0.5  # the arm server's keep-alive watchdog (relaxed from 0.1 s for this shared host)
DECEL_BOUND_S = 0.6  # after the watchdog fires: the stop ramp

STATION_TOML = """
[arm]
state_max_age_s = 0.5
[supervisor]
loop_lag_limit_s = 0.5
state_max_age_s = 0.5
[estop]
heartbeat_timeout_s = 1.0
[planner]
max_views = 4
"""


def _start_pose():
    from woundscan.acquisition.settings import load_config
    from woundscan.acquisition.simbench.bench import clinician_start_pose
    from woundscan.drivers.kinova.collision import CollisionModel
    from woundscan.drivers.kinova.kinematics import Gen3Kinematics
    from woundscan.core.types import default_calibration
    from woundscan.mocks.phantoms import resolve_scene
    from woundscan.safety.gate import TrajectoryGate

    cfg = load_config(None)
    kin = Gen3Kinematics(calibration=default_calibration(), config=cfg.kinematics)
    collision = TrajectoryGate(cfg.safety, kin, CollisionModel(kin)).collision
    return clinician_start_pose(kin, resolve_scene(SCENE, SEED), 0.60, cfg.sim.start_offset_deg,
                                np.random.default_rng(SEED), collision)


@pytest.fixture(scope="module")
def arm_server(tmp_path_factory):
    d = tmp_path_factory.mktemp("arm")
    q = _start_pose()
    toml = d / "arm-server.toml"
    toml.write_text("[sim]\ninitial_positions_rad = [" + ", ".join(repr(float(x)) for x in q) + "]\n"
                    f"[server]\nwatchdog_timeout_s = {WATCHDOG_S}\nlease_timeout_s = 2.0\n")
    # real-time, as the bench starts it (sim.device_realtime_priority): the arm server stands in for the
    # arm's own controller, which no load on the host delays. At nice 0 next to a daemon at nice -10 its
    # state stream was seen 500 ms late on a loaded host, and the daemon (rightly) stopped before view 2.
    s = ArmServerProcess(backend="sim", seed=SEED, config=toml, log_path=d / "arm-server.log",
                         realtime_priority=10)
    s.start(60.0)
    try:
        yield s
    finally:
        s.stop(timeout_s=5.0)


class DaemonProc:
    def __init__(self, tmp: Path, arm: ArmServerProcess, name: str) -> None:
        self.tmp, self.arm, self.name = tmp, arm, name
        self.port = free_port()
        self.proc: asyncio.subprocess.Process | None = None
        self.client: BusClient | None = None
        self.views = 0
        self.status = None

    async def start(self) -> None:
        cfg = self.tmp / "station.toml"
        cfg.write_text(STATION_TOML + f'\n[station]\nsafety_latch_file = "{self.tmp / "latch.json"}"\n')
        self.proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "woundscan.acquisition.cli", "daemon", "--sim", "--config", str(cfg), "--scene", SCENE,
            "--seed", str(SEED), "--out", str(self.tmp / "scans"), "--quiet", "--station", "matrix",
            "--zenoh-listen", f"tcp/127.0.0.1:{self.port}", "--set", f'arm.address="{self.arm.address}"',
            env={**os.environ, "PYTHONPATH": str(REPO)}, stdout=asyncio.subprocess.PIPE,
            stderr=open(self.tmp / f"{self.name}.log", "wb"), start_new_session=True)
        deadline = time.monotonic() + 240
        while True:
            line = await asyncio.wait_for(self.proc.stdout.readline(), max(1.0, deadline - time.monotonic()))
            assert line, "daemon exited before READY:\n" + (self.tmp / f"{self.name}.log").read_text()[-3000:]
            if line.startswith(b"DAEMON READY"):
                self.ready_line = line.decode()
                break
        self.client = BusClient("matrix", loopback_config(connect_port=self.port, mode="client", station="matrix"))
        await self.client.start(timeout_s=10)
        self.client.subscribe("status", capacity=64, callback=self._on_status)

    def _on_status(self, m) -> None:
        self.status = m
        self.views = max(self.views, m.views_done)

    async def close(self) -> None:
        if self.client is not None:
            await self.client.close()
        if self.proc is not None and self.proc.returncode is None:
            os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                await asyncio.wait_for(self.proc.wait(), 30)
            except asyncio.TimeoutError:
                os.killpg(self.proc.pid, signal.SIGKILL)
                await self.proc.wait()

    def log_tail(self, n: int = 3000) -> str:
        return (self.tmp / f"{self.name}.log").read_text(errors="replace")[-n:]

    def signal(self, sig: int) -> None:
        os.killpg(self.proc.pid, sig)

    def bundle(self) -> Path:
        bundles = sorted(d for d in (self.tmp / "scans").iterdir() if d.is_dir())
        return bundles[-1]


class Truth:
    def __init__(self, address: str) -> None:
        self.channel = grpc.aio.insecure_channel(address)
        self.stub = sim_pb_grpc.SimTruthStub(self.channel)

    async def get(self) -> sim_pb.TrueState:
        return await self.stub.GetTrueState(sim_pb.TrueStateRequest(), timeout=2.0)

    async def wait_moving(self, daemon: DaemonProc, timeout_s: float = 240.0) -> float:
        deadline = time.monotonic() + timeout_s
        while True:
            st = daemon.status
            where = f"views {daemon.views}, state {st.state if st else None!r}, fault {st.fault if st else None!r}"
            # a scan that ended (SAFE on a load spike, a fault) before view 2 fails now, with its reason
            # and the daemon's log, instead of waiting out the deadline
            assert st is None or st.state not in ("safe", "fault"), \
                f"the scan ended before view 2 ({where}):\n{daemon.log_tail()}"
            assert time.monotonic() < deadline, f"never moving to view 2 ({where}):\n{daemon.log_tail()}"
            assert daemon.proc.returncode is None, daemon.log_tail()
            if daemon.views >= 1 and await moving(self.get):
                return (await self.get()).backend_time_s
            await asyncio.sleep(0.02)

    async def rest_time(self, timeout_s: float = 15.0) -> float:
        return await rest_time(self.get, timeout_s)

    async def assert_still(self, seconds: float = 0.5) -> None:
        await assert_still(self.get, seconds)

    async def close(self) -> None:
        await self.channel.close()


async def _wait_state(d: DaemonProc, state: str, timeout_s: float = 30.0):
    deadline = time.monotonic() + timeout_s
    while True:
        st = await d.client.get_status()
        if st.state == state:
            return st
        assert time.monotonic() < deadline, f"daemon state {st.state!r}, wanted {state!r} (fault {st.fault!r})"
        await asyncio.sleep(0.1)


@pytest.fixture
async def truth(arm_server):
    """The arm server's truth service: where the simulated arm really is, in its own clock."""
    t = Truth(arm_server.address)
    yield t
    await t.close()


@pytest.fixture
async def daemon(tmp_path, arm_server):
    d = DaemonProc(tmp_path, arm_server, "daemon")
    yield d
    await d.close()


@pytest.fixture
async def restarted(tmp_path, arm_server):
    """The same station's daemon started again (same output dir and latch file)."""
    d = DaemonProc(tmp_path, arm_server, "daemon-restarted")
    yield d
    await d.close()


async def test_daemon_frozen_mid_move(truth, daemon):
    d = daemon
    await d.start()
    await d.client.command("start", {"request_id": "sigstop"})
    t_fault = await truth.wait_moving(d)
    d.signal(signal.SIGSTOP)  # the host side freezes; only the arm server is left running
    t_rest = await truth.rest_time()
    assert t_rest - t_fault <= WATCHDOG_S + DECEL_BOUND_S, f"at rest {t_rest - t_fault:.3f} s after the freeze"
    await asyncio.sleep(1.0)
    d.signal(signal.SIGCONT)
    st = await _wait_state(d, "safe")
    assert st.fault, "the reason must be recorded"
    with pytest.raises(CommandRejected, match="SAFE"):
        await d.client.command("start", {"request_id": "while-safe"})
    await truth.assert_still()
    manifest = json.loads((d.bundle() / "manifest.json").read_text())
    assert len(manifest["views"]) >= 1  # view 1, acquired before the freeze
    # the operator's CLI: status shows the fault, ack leaves SAFE
    def ctl(action: str, *extra: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "woundscan.acquisition.cli", "ctl", action, "--station", "matrix",
                               "--connect", f"tcp/127.0.0.1:{d.port}", *extra], capture_output=True,
                              text=True, timeout=60, env={**os.environ, "PYTHONPATH": str(REPO)})

    r = await asyncio.to_thread(ctl, "status")
    assert r.returncode == 0 and json.loads(r.stdout)["state"] == "safe", r.stdout + r.stderr
    r = await asyncio.to_thread(ctl, "ack", "--operator", "nurse-1", "--yes")
    assert r.returncode == 0, r.stdout + r.stderr
    assert json.loads(r.stdout[r.stdout.index("{"):])["state"] == "ready"


def _views_on_disk(d: DaemonProc) -> int:
    try:
        return len(json.loads((d.bundle() / "manifest.json").read_text()).get("views", []))
    except (OSError, ValueError, IndexError):  # not created yet, or being replaced
        return 0


async def test_daemon_killed_mid_move_and_restarted(truth, daemon, restarted):
    d, d2 = daemon, restarted
    await d.start()
    await d.client.command("start", {"request_id": "sigkill"})
    await truth.wait_moving(d)
    # view 1 is written behind the move to view 2 (issue 18.4): wait for its bundle entry, then past
    # the recorder's 1 s flush; the arm must still be moving when the daemon dies
    deadline = time.monotonic() + 10.0
    while not _views_on_disk(d):
        assert time.monotonic() < deadline, "view 1 never reached the bundle"
        await asyncio.sleep(0.05)
    await asyncio.sleep(1.1)
    assert await moving(truth.get), "the move to view 2 ended before the kill: the row would test nothing"
    t_fault = (await truth.get()).backend_time_s
    d.signal(signal.SIGKILL)
    t_rest = await truth.rest_time()
    assert t_rest - t_fault <= WATCHDOG_S + DECEL_BOUND_S, f"at rest {t_rest - t_fault:.3f} s after the kill"
    await d.proc.wait()
    await d.client.close()
    d.client = None
    manifest = json.loads((d.bundle() / "manifest.json").read_text())
    assert len(manifest["views"]) >= 1

    # the restarted daemon finds the latch ("running" when it died) and starts SAFE
    await d2.start()
    st = await _wait_state(d2, "safe")
    assert "ended without shutting down" in st.fault, st.fault
    with pytest.raises(CommandRejected, match="SAFE"):
        await d2.client.command("start", {"request_id": "after-restart"})
    await truth.assert_still()
    reply = await d2.client.command("ack_fault", {"fault": st.fault, "request_id": "op"})
    assert reply["state"] == "ready"



# The daemon's own stop (SIGTERM from a service manager, SIGINT as Ctrl-C on its terminal, each to
# its whole process group): unlike SIGKILL and
# SIGSTOP, the daemon is alive to act, so the stop must come from it — the scan aborts, the execute
# call is cancelled (the arm server stops the arm), the bundle is finished — not from the watchdog.
# Bound (sim time, signal to rest): the signal's handling on this shared host (event-loop stalls of
# ~0.2 s are logged here) plus the stop ramp; below the watchdog path's WATCHDOG_S + DECEL_BOUND_S.
SIGNAL_STOP_BOUND_S = 0.3 + DECEL_BOUND_S
# The signal goes when the arm is well into the move (this move peaks at ~0.23 rad/s on this seed),
# not at the first creep of its ramp, where any stop is instant.
SIGNAL_AT_SPEED_RAD_S = 0.15


async def _stop_by_signal_mid_move(d: DaemonProc, truth: Truth, arm: ArmServerProcess, sig: int) -> dict:
    """Start a scan, send ``sig`` while the arm moves to a view, check the daemon's own stop.
    Returns the figures seen (for the failure messages and the log)."""
    name = signal.Signals(sig).name
    await d.client.command("start", {"request_id": name.lower()})
    await truth.wait_moving(d)
    # not vacuous: signal when the arm is well into the move (past the start of its ramp), so a stop
    # that took the rest of the trajectory would fail the bound
    deadline, peak = time.monotonic() + 5.0, 0.0
    while True:
        before = await truth.get()
        speed = max(abs(v) for v in before.velocities_rad_s)
        peak = max(peak, speed)
        if speed >= SIGNAL_AT_SPEED_RAD_S:
            break
        assert time.monotonic() < deadline and not (peak > 0.05 and speed < 0.5 * peak), \
            f"the move never reached {SIGNAL_AT_SPEED_RAD_S} rad/s (peak {peak:.3f}, now {speed:.3f})"
        await asyncio.sleep(0.005)
    arm_log_mark = arm.log_path.stat().st_size
    views_before = d.views  # acquired before the signal: all of them must survive it
    # To the whole process group: Ctrl-C on the daemon's terminal (SIGINT), a service manager's stop
    # of every process of the service (SIGTERM, systemd's default KillMode). The group holds the
    # bench's e-stop device, the NBV worker, the renderer and the MCAP writer too; they leave the
    # signal to the daemon (woundscan.drivers.priority.leave_stop_signals_to_the_daemon). Before they did, the
    # station went SAFE on the e-stop link lost and the bundle had no termination reason. (The
    # daemon alone, `kill <pid>`, is the easier case: nothing else is signalled.)
    os.killpg(d.proc.pid, sig)  # started with start_new_session: its group is its own
    wall_sig = time.monotonic()
    t_sig = before.backend_time_s
    t_rest = await truth.rest_time()
    q_rest = np.array((await truth.get()).positions_rad)
    assert t_rest - t_sig <= SIGNAL_STOP_BOUND_S, f"at rest {t_rest - t_sig:.3f} s after {name}"
    try:
        rc = await asyncio.wait_for(d.proc.wait(), 60)
    except asyncio.TimeoutError:
        raise AssertionError(f"daemon still running 60 s after {name}:\n{d.log_tail()}") from None
    exit_s = time.monotonic() - wall_sig
    # the daemon was still alive and holding the arm when the arm came to rest (its keep-alives went
    # on after it, in sim time): the stop is its own, not the arm server's reaction to a dead client
    # (a closing socket cancels the execute call too) nor the watchdog's
    last_keepalive = (await truth.get()).last_keepalive_backend_s
    assert last_keepalive > t_rest, f"last keep-alive at {last_keepalive:.3f} s, at rest at {t_rest:.3f} s"
    assert rc == 0, f"daemon exit code {rc} after {name}:\n{d.log_tail()}"
    await d.client.close()
    d.client = None
    # nothing moved after the stop, up to the daemon's exit and beyond
    q_exit = np.array((await truth.get()).positions_rad)
    assert np.abs(q_exit - q_rest).max() < 1e-4, f"arm moved {np.abs(q_exit - q_rest).max():.2e} rad after the stop"
    await truth.assert_still()

    # the stop came from the daemon: its scan ended on the signal, the arm server saw the execute call
    # cancelled mid-trajectory (short of its target), and its watchdog never had to fire
    log = d.log_tail(20000)
    assert "aborted: daemon stopping (signal)" in log, log[-3000:]
    with open(arm.log_path, "rb") as f:
        f.seek(arm_log_mark)
        arm_log = f.read().decode(errors="replace")
    assert "client cancelled the call, stopping the arm" in arm_log, arm_log
    assert "watchdog" not in arm_log, arm_log

    # the scan ended with its reason; nothing acquired before the signal is lost
    manifest = json.loads((d.bundle() / "manifest.json").read_text())
    assert manifest["termination_reason"] == "aborted", manifest.get("termination_reason")
    assert len(manifest["views"]) >= max(1, views_before), (len(manifest["views"]), views_before)
    from mcap.reader import make_reader

    with open(d.bundle() / "recording.mcap", "rb") as f:  # readable: the recorder was closed, not cut off
        clouds = sum(1 for _ in make_reader(f).iter_messages(topics=["scanner/cloud_full"]))
    assert clouds >= max(1, views_before), (clouds, views_before)
    # a clean shutdown leaves nothing latched: the next daemon starts READY, not SAFE
    assert not (d.tmp / "latch.json").exists(), (d.tmp / "latch.json").read_text()
    return {"signal": name, "speed_rad_s": speed, "stop_s": t_rest - t_sig, "exit_after_s": exit_s,
            "keepalive_after_rest_s": last_keepalive - t_rest, "views_before": views_before,
            "views": len(manifest["views"]), "clouds": clouds}


async def test_daemon_sigterm_and_sigint_mid_move(arm_server, truth, daemon, restarted):
    d, d2 = daemon, restarted
    await d.start()
    seen = [await _stop_by_signal_mid_move(d, truth, arm_server, signal.SIGTERM)]
    # the same station, restarted (one test: a daemon start is the costly part of these rows)
    await d2.start()
    st = await _wait_state(d2, "ready")
    assert not st.fault, st.fault
    seen.append(await _stop_by_signal_mid_move(d2, truth, arm_server, signal.SIGINT))
    print(seen)  # the figures, for a -s run

