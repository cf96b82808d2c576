"""Remote monitoring end to end, all real processes on loopback: the site router (mTLS + role ACL),
two daemons on the simulated bench (stations ward1, ward2) connected as clients, and
``woundscan monitor`` processes (one with the image grant and a Foxglove server, one without).

One scan runs in the whole module (ward1, started and aborted by an operator certificate), last:
the router and ward2 are restarted before it, so the scan also shows the reconnected paths work."""

from __future__ import annotations

import asyncio
import json
import struct
import time
from pathlib import Path

import numpy as np
import pytest
import websockets

from woundscan.acquisition.transport import schemas
from woundscan.acquisition.transport.bus import BusClient, BusTimeout, site_client_config
from woundscan.drivers.kinova.launcher import free_port
from conftest import E2E_TIMING
from site_fixtures import Proc, make_site, start_router, tls

pytestmark = [pytest.mark.slow]

def station_config(d: Path, pki, station: str, endpoint: str) -> Path:
    """The e2e timing config (tests/conftest.py, the ``e2e_timing_config`` fixture's text: that
    fixture is per test, these daemons live for the module) with its 0.5 s limits doubled (the e-stop heartbeat already is at its 1 s maximum), plus
    the bus as a client of the site router. Two daemons, a router and two monitors start at once
    on the 2 shared cores, and 0.5 s state-age limits tripped SAFE on scheduling noise alone.
    The arm server's watchdog counts sim seconds: 2.0 (its maximum) at --time-scale 2 is 1.0 s of wall time,
    the doubled loop-lag limit (woundscan refuses a watchdog shorter on the wall than that lag)."""
    timing = (E2E_TIMING.replace("= 0.5\n", "= 1.0\n").replace("watchdog_timeout_s = 1.0", "watchdog_timeout_s = 2.0")
              .replace("lease_timeout_s = 2.0", "lease_timeout_s = 6.0"))
    assert timing.count("= 1.0\n") == 4 and "watchdog_timeout_s = 2.0" in timing  # (the heartbeat is at its max)
    assert "lease_timeout_s = 6.0" in timing
    t = tls(pki, "station", station)
    p = d / f"{station}.toml"
    # (bench.toml's capture timeout already allows for the shared sensor render process)
    p.write_text(timing + f"""
[bus]
mode = "client"
connect = ["{endpoint}"]
[bus.tls]
ca_certificate = "{t.ca_certificate}"
certificate = "{t.certificate}"
private_key = "{t.private_key}"
""")
    return p


def daemon(d: Path, cfg: Path, station: str, name: str | None = None) -> Proc:
    # no -v: the bus log tail carries INFO ([diagnostics] bus_log_level) whatever the console shows
    return Proc(name or f"daemon-{station}", ["daemon", "--sim", "--config", str(cfg), "--station", station, "--scene",
                                       "seymour-stage3", "--seed", "3", "--time-scale", "2", "--out",
                                       str(d / "scans"), "--quiet"], d)


def snapshot(mon: Proc) -> dict:
    """The monitor's newest complete JSON line."""
    lines = mon.out.read_text(errors="replace").splitlines() if mon.out.exists() else []
    for line in reversed(lines):
        try:
            return json.loads(line)
        except json.JSONDecodeError:
            continue  # the line being written
    return {"stations": {}}


async def until(pred, timeout_s: float, what, *procs: Proc):
    deadline = time.monotonic() + timeout_s
    while True:
        v = pred()
        if v:
            return v
        if time.monotonic() > deadline:
            msg = what() if callable(what) else what
            raise AssertionError(f"{msg}\n" + "\n".join(f"--- {p.name}\n{p.tail()}" for p in procs))
        await asyncio.sleep(0.25)


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    d = tmp_path_factory.mktemp("monitor-site")
    pki, site_file, endpoint = make_site(d, stations=["ward1", "ward2"], operators={"op1": ["*"]},
                                         monitors={"img": (["*"], True), "mon": (["*"], False)})
    procs: dict[str, Proc] = {}
    try:
        procs["router"] = start_router(site_file, d)
        for st in ("ward1", "ward2"):
            procs[st] = daemon(d, station_config(d, pki, st, endpoint), st).start()
        fox_port = free_port()
        pk = str(d / "pki")
        procs["img"] = Proc("monitor-img", ["monitor", "--connect", endpoint, "--pki", pk, "--name", "img", "--json",
                                            "--refresh", "0.5", "--foxglove", str(fox_port)], d).start()
        procs["mon"] = Proc("monitor-mon", ["monitor", "--connect", endpoint, "--pki", pk, "--name", "mon", "--json",
                                            "--refresh", "0.5"], d).start()
        for st in ("ward1", "ward2"):
            procs[st].wait_ready("DAEMON READY", 180)
        yield {"dir": d, "pki": pki, "endpoint": endpoint, "procs": procs, "foxglove": f"ws://127.0.0.1:{fox_port}",
               "site_file": site_file}
    finally:
        for name in ("img", "mon", "ward1", "ward2", "router"):
            if name in procs:
                procs[name].stop()


def _client(site, role: str, name: str, station: str) -> BusClient:
    return BusClient(station, site_client_config(site["endpoint"], tls(site["pki"], role, name), station=station))


@pytest.mark.timeout(300)
async def test_two_stations_side_by_side(site):
    p = site["procs"]

    def both_ready(mon):
        s = snapshot(mon)["stations"]
        # a daemon publishes its status as it becomes ready: wait for the streams, not just the state
        return all(s.get(st, {}).get("alive") and s[st]["state"] == "ready" and s[st]["topics"]["tf"]["received"] > 0
                   and s[st]["topics"]["joint_states"]["received"] > 10 for st in ("ward1", "ward2")) and s

    for mon in (p["img"], p["mon"]):
        s = await until(lambda: both_ready(mon), 60, lambda: snapshot(mon), mon)
        assert set(s) == {"ward1", "ward2"}
        for st in ("ward1", "ward2"):
            assert s[st]["topics"]["status"]["hz"] > 0 and s[st]["topics"]["joint_states"]["received"] > 10


@pytest.mark.timeout(120)
async def test_monitor_certificate_cannot_command(site):
    """A monitor's query or put on a command key is denied at the router; the arm does not move."""
    mon = _client(site, "monitor", "mon", "ward1")
    await mon.start()
    try:
        q: list[np.ndarray] = []
        sub = mon.subscribe("joint_states", callback=lambda m: q.append(np.array(m.position_rad)))
        await until(lambda: len(q) > 3, 20, "no joint states for the monitor")
        with pytest.raises(BusTimeout):
            await mon.command("start", {"max_views": 1}, timeout_s=2.0)
        mon._session.put("woundscan/ward1/cmd/start", b"{}")
        n0 = len(q)
        await asyncio.sleep(2.5)
        assert len(q) > n0 + 10
        motion = np.max(np.abs(np.array(q[n0:]) - q[n0]))
        assert motion < 0.005, f"the arm moved {motion:.4f} rad after a monitor's command"
        st = await mon.get_status()
        assert st.state == "ready" and st.scan_id == "", st
        sub.close()
    finally:
        await mon.close()


@pytest.mark.timeout(300)
async def test_monitor_survives_router_and_daemon_restarts(site):
    p = site["procs"]
    mon = p["img"]

    def status_count(st):
        return snapshot(mon)["stations"][st]["topics"]["status"]["received"]

    # the router and the ward2 daemon go down together: the view keeps both stations, as gone
    changes = snapshot(mon)["stations"]["ward2"]["alive_changes"]
    p["router"].stop()
    p["ward2"].stop()
    await until(lambda: not any(s["alive"] for s in snapshot(mon)["stations"].values()), 30,
                "stations still alive with the router down", mon)
    assert set(snapshot(mon)["stations"]) == {"ward1", "ward2"}
    # the router comes back (same site file and port): ward1 and the monitor reconnect by themselves;
    # ward2 is a new daemon process whose telemetry flows into the same view
    p["router"] = start_router(site["site_file"], site["dir"], name="router2")
    n = {st: status_count(st) for st in ("ward1", "ward2")}
    p["ward2"] = daemon(site["dir"], site["dir"] / "ward2.toml", "ward2", name="daemon-ward2-restarted").start()
    await until(lambda: snapshot(mon)["stations"]["ward1"]["alive"] and status_count("ward1") > n["ward1"] + 2,
                60, lambda: snapshot(mon), mon, p["router"])
    p["ward2"].wait_ready("DAEMON READY", 180)
    s = await until(lambda: (v := snapshot(mon)["stations"]["ward2"])["alive"] and status_count("ward2") > n["ward2"] + 2
                    and v, 60, lambda: snapshot(mon)["stations"]["ward2"], mon, p["ward2"])
    assert s["alive_changes"] >= changes + 2 and s["state"] == "ready"
    assert snapshot(mon)["stations"]["ward1"]["alive"]


async def _foxglove_client(url: str, want: set[str], received: dict[str, list[bytes]], ready: asyncio.Event,
                           info: dict):
    """A Foxglove WebSocket protocol client: serverInfo, advertise, subscribe, binary MessageData.

    It offers both names of the protocol, as the Foxglove app does: foxglove-sdk's server
    (0.30) accepts only the new name ``foxglove.sdk.v1`` (the same protocol as
    ``foxglove.websocket.v1``; a client offering only the old name gets HTTP 400)."""
    async with websockets.connect(url, subprotocols=["foxglove.websocket.v1", "foxglove.sdk.v1"],
                                  max_size=2**26) as ws:
        info["subprotocol"] = ws.subprotocol
        by_sub: dict[int, str] = {}
        next_id = 1
        ready.set()
        async for msg in ws:
            if isinstance(msg, str):
                m = json.loads(msg)
                info.setdefault("ops", []).append(m["op"])
                if m["op"] == "serverInfo":
                    info["serverInfo"] = m
                elif m["op"] == "advertise":
                    subs = []
                    for ch in m["channels"]:
                        info.setdefault("channels", {})[ch["topic"]] = ch
                        if ch["topic"] in want:
                            by_sub[next_id] = ch["topic"]
                            subs.append({"id": next_id, "channelId": ch["id"]})
                            next_id += 1
                    if subs:
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
            else:
                opcode, sub_id, _log_time = struct.unpack_from("<BIQ", msg)
                if opcode == 1 and sub_id in by_sub:
                    received.setdefault(by_sub[sub_id], []).append(bytes(msg[13:]))


@pytest.mark.timeout(300)
async def test_scan_is_seen_live_and_an_operator_starts_and_aborts_it(site):
    p = site["procs"]
    want = {"/ward1/scanner/cloud", "/ward1/camera/color", "/ward1/model", "/ward1/tf", "/ward1/log",
            "/ward1/nbv/hypotheses"}
    received: dict[str, list[bytes]] = {}
    info: dict = {}
    connected = asyncio.Event()
    fox = asyncio.create_task(_foxglove_client(site["foxglove"], want, received, connected, info))
    operator = _client(site, "operator", "op1", "ward1")
    await operator.start()
    try:
        await asyncio.wait_for(connected.wait(), 20)
        assert info["subprotocol"] == "foxglove.sdk.v1"
        started = await operator.command("start", {"max_views": 4, "request_id": "mon-test"}, timeout_s=15)
        scan_id = started["scan_id"]

        def seen_scan():
            s = snapshot(p["img"])["stations"].get("ward1", {})
            return (s.get("scan_id") == scan_id and s["views_done"] >= 1 and s["cloud_points"] > 1000
                    and s["model_points"] > 100 and s["image"].startswith("jpeg")) and s

        s = await until(seen_scan, 150, lambda: snapshot(p["img"])["stations"].get("ward1"), p["img"], p["ward1"])
        assert s["state"] == "scanning" and s["coverage_estimate"] is not None
        assert s["topics"]["scanner/cloud"]["received"] >= 1 and s["topics"]["model"]["received"] >= 1
        assert any(k in s["stage_observed_s"] for k in ("acquire", "register", "plan", "move"))
        assert any(e["level"] == "INFO" for e in s["log"]), f"no INFO line in the daemon's log tail: {s['log']}"
        aborted = await operator.command("abort", {"reason": "operator"}, timeout_s=15)
        assert aborted == {"aborted": scan_id}

        # the Foxglove client got the advertised channels with their protobuf schemas, and messages
        await until(lambda: {"/ward1/scanner/cloud", "/ward1/model", "/ward1/camera/color", "/ward1/tf", "/ward1/log"}
                    <= set(received), 30, lambda: (sorted(received), sorted(info.get("channels", {}))), p["img"])
        assert info["serverInfo"]["name"] == "woundscan monitor"
        ch = info["channels"]["/ward1/scanner/cloud"]
        assert ch["encoding"] == "protobuf" and ch["schemaName"] == "foxglove.PointCloud"
        cloud = schemas.decode("foxglove.PointCloud", received["/ward1/scanner/cloud"][-1])
        assert cloud.frame_id == "scanner" and len(schemas.pointcloud_to_arrays(cloud)["points"]) > 1000
        tf = schemas.decode("foxglove.FrameTransforms", received["/ward1/tf"][-1])
        assert {t.child_frame_id for t in tf.transforms} >= {"flange", "scanner"}
        img = schemas.decode("foxglove.CompressedImage", received["/ward1/camera/color"][-1])
        assert img.format == "jpeg" and schemas.compressed_image_to_array(img).ndim == 3
        logs = [schemas.decode("foxglove.Log", b) for b in received["/ward1/log"]]
        assert any(m.message.startswith("wound at ") for m in logs), [m.message for m in logs]  # the detection

        # the scan ends as aborted. An abort during a move can latch SAFE on this bench (the
        # supervisor sees the arm still coasting after the move was cancelled: "arm moved ... with
        # no move running"); the operator then acknowledges that fault, as at the bedside.
        def ended():
            s = snapshot(p["img"])["stations"]["ward1"]
            return s["state"] in ("ready", "safe") and s["message"] == "done: aborted" and s

        s = await until(ended, 60, lambda: snapshot(p["img"])["stations"]["ward1"], p["ward1"])
        if s["state"] == "safe":
            assert s["faults"] and s["faults"][-1]["fault"] == s["fault"]  # the monitor shows the reason
            await operator.command("ack_fault", {"fault": s["fault"]}, timeout_s=15)
        await until(lambda: snapshot(p["img"])["stations"]["ward1"]["state"] == "ready", 30,
                    lambda: snapshot(p["img"])["stations"]["ward1"], p["ward1"])

        # the monitor without the image grant saw the scan's state, never an image, cloud or model
        s = snapshot(p["mon"])["stations"]["ward1"]
        assert s["topics"]["status"]["received"] > 0 and s["topics"]["tf"]["received"] > 0
        assert s["views_done"] >= 1 and s["scan_id"] == scan_id
        for t in ("camera/color", "scanner/cloud", "model"):
            assert s["topics"][t]["received"] == 0, (t, s["topics"][t])
        assert s["cloud_points"] == 0 and s["model_points"] == 0 and s["image"] == ""
    finally:
        fox.cancel()
        await asyncio.gather(fox, return_exceptions=True)
        await operator.close()
