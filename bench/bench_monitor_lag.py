"""Does a remote monitor slow the daemon? Event-loop lag during a scan, with and without one.

Setup (all real processes on loopback): a site made with ``woundscan.acquisition.transport.pki``, ``woundscan router``
(mutual TLS, role ACL), and ``woundscan scan --sim`` as a client of the router (the same daemon
code as ``woundscan daemon``; its outcome carries the loop-lag statistics of the scan:
``LoopLagMonitor``, a 5 ms sleeper on the daemon's loop). Each round runs the scan twice:

* **alone**: nobody subscribes to the station's telemetry;
* **monitored**: ``woundscan monitor`` with the image grant (every topic, clouds and images
  included) *and* its Foxglove server, with a WebSocket client subscribed to every channel —
  the heaviest monitoring a site can attach.

Same scene, seed and view budget in both; the order alternates per round so host drift does not
favour one side. Reported: p50 / p99 / max lag per run and the ratio monitored / alone of the
p99 (target ≈ 1: the bus only enqueues on the loop; serialisation and puts run on worker threads,
frames are put with DROP, and a monitor's ring channels never back-pressure the link).

    .venv/bin/python -m bench.bench_monitor_lag [--rounds 1] [--max-views 3] [--time-scale 2]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
WOUNDSCAN = [sys.executable, "-m", "woundscan.acquisition.cli"]

# the same relaxations as the e2e tests (tests/conftest.py): on a loaded shared host the product's
# 50 ms / 100 ms limits trip on scheduling noise; this bench measures lag, it must not end in SAFE
TIMING = """
[arm]
state_max_age_s = 1.0
[supervisor]
loop_lag_limit_s = 1.0
state_max_age_s = 1.0
[estop]
heartbeat_timeout_s = 1.0
[sim]
[sim.arm_server]
watchdog_timeout_s = 2.0
lease_timeout_s = 4.0
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(REPO)}


def _wait_line(path: Path, prefix: str, timeout_s: float, proc: subprocess.Popen) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path.exists() and any(line.startswith(prefix) for line in path.read_text(errors="replace").splitlines()):
            return
        if proc.poll() is not None:
            raise SystemExit(f"{path.stem} exited ({proc.returncode}) before {prefix!r}")
        time.sleep(0.1)
    raise SystemExit(f"no {prefix!r} from {path.stem} within {timeout_s} s")


def _spawn(args: list[str], out: Path) -> subprocess.Popen:
    with open(out, "wb") as f:
        return subprocess.Popen([*WOUNDSCAN, *args], stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                env=_env(), cwd=out.parent, start_new_session=True)


def _stop(p: subprocess.Popen) -> None:
    if p.poll() is None:
        os.killpg(p.pid, signal.SIGTERM)
        try:
            p.wait(20)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(5)


async def _foxglove_subscribe_all(url: str, stop: asyncio.Event, counts: dict[str, int]) -> None:
    """A Foxglove WebSocket client that subscribes to every advertised channel and counts messages."""
    import websockets

    deadline = time.monotonic() + 30
    while True:
        try:
            ws = await websockets.connect(url, subprotocols=["foxglove.websocket.v1", "foxglove.sdk.v1"],
                                          max_size=2**27)
            break
        except OSError:
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.2)
    async with ws:
        topics: dict[int, str] = {}
        next_id = 1

        async def reader():
            nonlocal next_id
            async for msg in ws:
                if isinstance(msg, str):
                    m = json.loads(msg)
                    if m["op"] == "advertise":
                        subs = []
                        for ch in m["channels"]:
                            topics[next_id] = ch["topic"]
                            subs.append({"id": next_id, "channelId": ch["id"]})
                            next_id += 1
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                elif msg[0] == 1:
                    t = topics.get(struct.unpack_from("<I", msg, 1)[0], "?")
                    counts[t] = counts.get(t, 0) + 1

        task = asyncio.create_task(reader())
        await stop.wait()
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)


def run_scan(d: Path, station_cfg: Path, name: str, args) -> dict:
    out = d / f"{name}.json"
    cmd = ["scan", "--sim", "--config", str(station_cfg), "--station", "ward1", "--scene", args.scene, "--seed",
           str(args.seed), "--max-views", str(args.max_views), "--time-scale", str(args.time_scale), "--out",
           str(d / "scans"), "--quiet", "--json", str(out)]
    log = d / f"{name}.log"
    p = _spawn(cmd, log)
    try:
        p.wait(args.scan_timeout)
    except subprocess.TimeoutExpired:
        _stop(p)
        raise SystemExit(f"scan {name} did not finish within {args.scan_timeout} s:\n{log.read_text()[-2000:]}")
    if not out.exists():
        raise SystemExit(f"scan {name} failed ({p.returncode}):\n{log.read_text()[-2000:]}")
    return json.loads(out.read_text())


async def run_monitored(d: Path, station_cfg: Path, name: str, endpoint: str, args) -> tuple[dict, dict, dict]:
    fox_port = _free_port()
    mon = _spawn(["monitor", "--connect", endpoint, "--pki", str(d / "pki"), "--name", "img", "--json",
                  "--refresh", "0.5", "--foxglove", str(fox_port)], d / f"{name}-monitor.out")
    stop = asyncio.Event()
    counts: dict[str, int] = {}
    fox = asyncio.create_task(_foxglove_subscribe_all(f"ws://127.0.0.1:{fox_port}", stop, counts))
    try:
        await asyncio.sleep(2.0)  # monitor session and Foxglove client up before the scan starts
        outcome = await asyncio.to_thread(run_scan, d, station_cfg, name, args)
    finally:
        stop.set()
        await asyncio.gather(fox, return_exceptions=True)
        _stop(mon)
    snap: dict = {}
    for line in reversed((d / f"{name}-monitor.out").read_text(errors="replace").splitlines()):
        try:
            snap = json.loads(line)
            break
        except json.JSONDecodeError:
            continue
    seen = {t: v["received"] for t, v in snap.get("stations", {}).get("ward1", {}).get("topics", {}).items()}
    return outcome, seen, counts


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--max-views", type=int, default=3)
    ap.add_argument("--time-scale", type=float, default=2.0)
    ap.add_argument("--scene", default="seymour-stage3")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--scan-timeout", type=float, default=600.0)
    args = ap.parse_args(argv)

    sys.path.insert(0, str(REPO))
    from woundscan.acquisition.transport.pki import SitePki

    with tempfile.TemporaryDirectory(prefix="bench-monitor-lag-") as tmp:
        d = Path(tmp)
        pki = SitePki.init(d / "pki")
        for role, name in (("router", "site"), ("station", "ward1"), ("monitor", "img")):
            pki.issue(role, name)
        endpoint = f"tls/localhost:{_free_port()}"
        (d / "site.toml").write_text(f"""
[router]
listen = ["{endpoint}"]
[router.tls]
ca_certificate = "pki/ca.pem"
certificate = "pki/router-site.pem"
private_key = "pki/router-site.key"
[[stations]]
name = "ward1"
[[monitors]]
name = "img"
images = true
""")
        station_cfg = d / "ward1.toml"
        station_cfg.write_text(TIMING + f"""
[bus]
mode = "client"
connect = ["{endpoint}"]
[bus.tls]
ca_certificate = "{pki.ca_certificate}"
certificate = "{pki.certificate('station', 'ward1')}"
private_key = "{pki.private_key('station', 'ward1')}"
""")
        router = _spawn(["router", "--config", str(d / "site.toml")], d / "router.out")
        rows: list[tuple[str, dict]] = []
        try:
            _wait_line(d / "router.out", "ROUTER READY", 30, router)
            for r in range(args.rounds):
                order = ("alone", "monitored") if r % 2 == 0 else ("monitored", "alone")
                for kind in order:
                    name = f"r{r}-{kind}"
                    t0 = time.monotonic()
                    if kind == "alone":
                        o = run_scan(d, station_cfg, name, args)
                        extra = ""
                    else:
                        o, seen, fox = asyncio.run(run_monitored(d, station_cfg, name, endpoint, args))
                        extra = (f"  monitor received {sum(seen.values())} msgs "
                                 f"(clouds {seen.get('scanner/cloud', 0)}, images {seen.get('camera/color', 0)}, "
                                 f"model {seen.get('model', 0)}); Foxglove client {sum(fox.values())} msgs")
                    lag = o["loop_lag"]
                    rows.append((kind, lag))
                    print(f"round {r} {kind:<9}: {o['views']} views in {o['wall_time_s']:.1f} s "
                          f"({time.monotonic() - t0:.0f} s with startup), completed={o['completed']}; loop lag "
                          f"p50 {lag['p50_ms']:.2f} ms, p99 {lag['p99_ms']:.2f} ms, max {lag['max_ms']:.1f} ms "
                          f"({lag['samples']} samples){extra}", flush=True)
        finally:
            _stop(router)
    alone = [lag for k, lag in rows if k == "alone"]
    mon = [lag for k, lag in rows if k == "monitored"]
    for stat in ("p50_ms", "p99_ms", "max_ms"):
        a = sum(x[stat] for x in alone) / len(alone)
        m = sum(x[stat] for x in mon) / len(mon)
        print(f"{stat[:-3]:>4}: alone {a:7.2f} ms, monitored {m:7.2f} ms, ratio monitored/alone {m / a:5.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
