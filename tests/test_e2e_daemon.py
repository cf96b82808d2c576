"""``woundscan daemon`` on the simulated bench, driven over Zenoh by a second process's session:
start, a refused second start, SIGKILL mid-scan, and salvage of the recording with ``woundscan recover``."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import pytest

from woundscan.acquisition.transport.bus import BusClient, CommandRejected, loopback_config
from woundscan.drivers.kinova.launcher import free_port

REPO = Path(__file__).resolve().parents[1]
WOUNDSCAN = [sys.executable, "-m", "woundscan.acquisition.cli"]


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(REPO)}


async def _readline_until(stream, prefix: str, timeout_s: float) -> str:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        line = await asyncio.wait_for(stream.readline(), max(0.1, deadline - time.monotonic()))
        if not line:
            break
        text = line.decode(errors="replace").strip()
        if text.startswith(prefix):
            return text
    raise AssertionError(f"no line starting with {prefix!r} within {timeout_s} s")


@pytest.mark.slow
@pytest.mark.timeout(600)
async def test_daemon_commands_kill_and_recover(tmp_path, e2e_timing_config):
    port = free_port()
    out = tmp_path / "scans"
    proc = await asyncio.create_subprocess_exec(
        *WOUNDSCAN, "daemon", "--sim", "--config", str(e2e_timing_config), "--scene", "seymour-stage3", "--seed", "2", "--time-scale", "2",
        # the arm server's watchdog counts sim seconds: 1.0 at twice real time keeps 0.5 s of wall time
        "--set", "sim.arm_server.watchdog_timeout_s=1.0",
        "--out", str(out), "--quiet", "--station", "ward3", "--zenoh-listen", f"tcp/127.0.0.1:{port}",
        env=_env(), stdout=asyncio.subprocess.PIPE, stderr=open(tmp_path / "daemon.log", "wb"),
        start_new_session=True)
    arm_pid = None
    client = BusClient("ward3", loopback_config(connect_port=port, mode="client", station="ward3"))
    try:
        ready = await _readline_until(proc.stdout, "DAEMON READY", 240)
        arm_pid = int(ready.split("arm_server_pid=")[1])
        await client.start(timeout_s=10)
        views_seen: list[tuple[float, int]] = []
        status_sub = client.subscribe("status", capacity=256,
                                      callback=lambda m: views_seen.append((time.monotonic(), m.views_done)))

        started = await client.command("start", {"request_id": "t1"})
        assert started["scan_id"]
        with pytest.raises(CommandRejected, match="already running"):
            await client.command("start", {"request_id": "t2"})
        with pytest.raises(CommandRejected, match="max_views"):
            await client.command("start", {"max_views": 0})  # malformed: refused, names the field

        # wait for the first view to be processed, then kill the daemon without warning
        deadline = time.monotonic() + 300
        while not any(v >= 1 for _, v in views_seen):
            assert time.monotonic() < deadline, (f"no view: {views_seen[-3:]}\n"
                                                 + (tmp_path / "daemon.log").read_text()[-3000:])
            assert proc.returncode is None
            await asyncio.sleep(0.2)
        time.sleep(1.2)  # > the recorder's flush interval: what happened by now must be on disk
        t_kill = time.monotonic()
        os.killpg(proc.pid, signal.SIGKILL)
        await proc.wait()
        status_sub.close()
        done_before = max(v for t, v in views_seen if t <= t_kill - 1.0)
    finally:
        await client.close()
        if proc.returncode is None:
            os.killpg(proc.pid, signal.SIGKILL)
            await proc.wait()
        if arm_pid:
            try:
                os.kill(arm_pid, signal.SIGTERM)
            except ProcessLookupError:
                pass

    bundles = [d for d in out.iterdir() if d.is_dir()]
    assert len(bundles) == 1
    bundle = bundles[0]
    manifest = json.loads((bundle / "manifest.json").read_text())
    assert len(manifest["views"]) >= done_before  # every view written before the kill is still there
    broken = bundle / "recording.mcap"
    fixed = tmp_path / "fixed.mcap"
    r = subprocess.run([*WOUNDSCAN, "recover", str(broken), str(fixed)], env=_env(), capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr

    from mcap.reader import make_reader

    counts: Counter = Counter()
    with open(fixed, "rb") as f:
        for _, channel, _ in make_reader(f).iter_messages():
            counts[channel.topic] += 1
    assert counts["scanner/cloud_full"] >= done_before >= 1, counts
    assert counts["joint_states"] > 10
