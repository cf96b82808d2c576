"""The site router as a real process (``woundscan router``) with mutual TLS and the role ACL,
clients with certificates from ``woundscan pki``'s code: what each role may and may not do."""

from __future__ import annotations

import asyncio
import json
import logging
import re
import subprocess
import time

import numpy as np
import pytest
import zenoh

from woundscan.acquisition.transport import schemas
from woundscan.acquisition.transport.bus import (
    Bus, BusClient, BusConfig, BusError, BusTimeout, BusTlsConfig, make_zenoh_config, site_client_config,
)
from woundscan.core.config import validate
from woundscan.acquisition.transport.pki import SitePki
from woundscan.acquisition.transport.router import SiteConfig, load_site, make_router_config, router_zenoh_settings, site_acl
from woundscan.core.errors import ConfigError
from site_fixtures import WOUNDSCAN, env, make_site, start_router, tls


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    d = tmp_path_factory.mktemp("site")
    pki, site_file, endpoint = make_site(
        d, stations=["ward1", "ward2"], operators={"op1": ["ward1"]},
        monitors={"mon": (["*"], False), "img": (["*"], True), "w2only": (["ward2"], True)},
        extra_certs=[("monitor", "stranger")])  # signed by the site CA, absent from the site file
    router = start_router(site_file, d, log_denials=True)
    yield pki, site_file, endpoint, router, d
    router.stop()


def _sub(session: zenoh.Session, key: str, got: list) -> zenoh.Subscriber:
    return session.declare_subscriber(key, lambda s: got.append(str(s.key_expr)))


async def _open(endpoint: str, t: BusTlsConfig | None, **kw) -> zenoh.Session:
    cfg = site_client_config(endpoint, t, **kw) if t is not None else BusConfig(mode="client", connect=[endpoint], **kw)
    return await asyncio.to_thread(zenoh.open, make_zenoh_config(cfg))


async def _until(pred, timeout_s: float, what: str, step=None) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():
        assert time.monotonic() < deadline, what
        if step is not None:
            step()
        await asyncio.sleep(0.05)


def test_site_file_is_validated(tmp_path):
    base = {"router": {"listen": ["tls/localhost:7447"], "tls": {"ca_certificate": "a", "certificate": "b",
                                                                  "private_key": "c"}},
            "stations": [{"name": "ward1"}]}
    validate(SiteConfig, base)
    with pytest.raises(ConfigError, match="tls/ or quic/ only"):
        validate(SiteConfig, {**base, "router": {**base["router"], "listen": ["tcp/0.0.0.0:7447"]}})
    with pytest.raises(ConfigError, match=r"operators desk: unknown stations \['ward9'\]"):
        validate(SiteConfig, {**base, "operators": [{"name": "desk", "stations": ["ward9"]}]})
    with pytest.raises(ConfigError, match="used by two entries"):
        validate(SiteConfig, {**base, "monitors": [{"name": "a", "common_name": "station-ward1"}]})
    with pytest.raises(ConfigError, match="stations.0.name"):
        validate(SiteConfig, {**base, "stations": [{"name": "Bed 12"}]})
    # the router relays frames: it gets the daemons' frame transport settings, validated the same way
    with pytest.raises(ConfigError, match="router.frame_tx_queue_batches"):
        validate(SiteConfig, {**base, "router": {**base["router"], "frame_tx_queue_batches": 17}})
    zs = router_zenoh_settings(validate(SiteConfig, {**base, "router": {**base["router"],
                                                                         "link_send_buffer_bytes": 1 << 20}}))
    assert zs["transport/link/tx/queue/size/data_low"] == 16
    assert zs["transport/link/tls/so_sndbuf"] == 1 << 20
    assert zs["transport/link/tx/queue/congestion_control/drop/max_wait_before_drop_fragments"] == 50_000
    # scouting off in the config the router opens (make_router_config, as Router does; an unset
    # key reads "null" and zenoh then scouts): a scouting or gossiping router would introduce
    # clients to each other, and peers that talk directly bypass its ACL
    zc = make_router_config(validate(SiteConfig, base))
    assert zc.get_json("scouting/multicast/enabled") == "false"
    assert zc.get_json("scouting/gossip/enabled") == "false"
    (tmp_path / "site.toml").write_text('[router]\nlisten=["tls/localhost:1"]\n[router.tls]\nca_certificate="no.pem"\n'
                                        'certificate="x.pem"\nprivate_key="x.key"\n')
    with pytest.raises(ConfigError, match="router.tls.ca_certificate.*does not exist"):
        load_site(tmp_path / "site.toml")


def test_decision_log_filter_logs_each_decision_once_then_counts():
    from woundscan.acquisition.transport.router import DecisionLogFilter

    now = [0.0]
    f = DecisionLogFilter(summary_interval_s=60.0, clock=lambda: now[0])
    # zenoh 1.10's lines: the first names the certificate, the repeats say "Using cached result"
    pre = "2026-12-25T00:54:56.101288Z TRACE  rx-0 ThreadId(09) zenoh::net::routing::interceptor::access_control: "
    first = (pre + "1453b927 on Interface(lo)+CertCommonName(monitor-mon)+Transport(Tls)+1453b927 is unauthorized to "
             "Put (ingress) on woundscan/ward1/{key}\n")
    cached = pre + "Using cached result: 1453b927 is unauthorized to Put (ingress) on woundscan/ward1/{key}\n"
    assert f.feed(first.format(key="cmd/start")) == [first.format(key="cmd/start")]
    for _ in range(999):
        now[0] += 0.01
        assert f.feed(cached.format(key="cmd/start")) == []
    # another key or message kind is a decision of its own; other lines pass unchanged
    assert f.feed(cached.format(key="status")) == [cached.format(key="status")]
    other = "2026-12-25T00:54:57Z WARN zenoh: something else\n"
    assert f.feed(other) == [other] and f.feed(other) == [other]
    now[0] = 60.5
    out = f.feed(cached.format(key="cmd/start"))
    assert len(out) == 1 and ("CertCommonName(monitor-mon) (session 1453b927) unauthorized to Put (ingress) on "
                              "woundscan/ward1/cmd/start: 1000 more time(s) in the last 60 s") in out[0], out
    assert f.flush() == []  # counted once
    f.feed(cached.format(key="status"))
    assert ["1 more time(s)" in x for x in f.flush()] == [True]


def test_acl_grants_exactly_the_roles(site):
    _, site_file, *_ = site
    acl = site_acl(load_site(site_file))
    assert acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}
    # monitors without the image grant never get a patient-data key, in either direction
    mon_keys = {k for rid, r in rules.items() if rid.startswith("monitor-mon-") for k in r["key_exprs"]}
    assert "woundscan/*/status" in mon_keys and "woundscan/*/tf" in mon_keys
    assert not {k for k in mon_keys if re.search(r"/(camera/color|scanner/cloud|model)$", k)}
    assert "woundscan/*/camera/color" in rules["monitor-img-receive"]["key_exprs"]
    # no monitor rule mentions a command key; the operator's cover only its station
    assert not any("/cmd/" in k for rid, r in rules.items() if rid.startswith("monitor-") for k in r["key_exprs"])
    assert rules["operator-op1-commands"]["key_exprs"] == ["woundscan/ward1/status", "woundscan/ward1/cmd/start",
                                                          "woundscan/ward1/cmd/abort", "woundscan/ward1/cmd/ack_fault",
                                                          "woundscan/ward1/cmd/recover"]
    subjects = {s["id"]: s["cert_common_names"] for s in acl["subjects"]}
    assert subjects["station-ward2"] == ["station-ward2"] and "monitor-stranger" not in str(subjects)
    r = subprocess.run([*WOUNDSCAN, "router", "--config", str(site_file), "--print-acl"], env=env(),
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout) == acl


@pytest.mark.timeout(150)
async def test_roles_through_the_router(site):
    pki, _, endpoint, router, _ = site
    bus = Bus("ward1", site_client_config(endpoint, tls(pki, "station", "ward1"), station="ward1"))
    seen: list[str] = []

    async def handler(name, cmd):
        seen.append(name)
        return {"accepted": name}

    await bus.start()
    bus.serve_commands(handler)
    sessions: dict[str, zenoh.Session] = {}
    subs = []
    clients: list[BusClient] = []
    try:
        for who in ("mon", "img", "w2only", "stranger"):
            sessions[who] = await _open(endpoint, tls(pki, "monitor", who))
        # the operator watches its stations' state topics, and nothing else
        sessions["op1"] = await _open(endpoint, tls(pki, "operator", "op1"))
        got: dict[str, list[str]] = {who: [] for who in sessions}
        for who, s in sessions.items():
            for topic in ("status", "camera/color", "model", "cmd/start"):
                subs.append(_sub(s, f"woundscan/ward1/{topic}", got[who]))
        subs.append(_sub(sessions["op1"], "woundscan/ward1/log", got["op1"]))
        subs.append(_sub(sessions["op1"], "woundscan/ward2/status", got["op1"]))
        # a subscription wider than any grant is refused as a whole (own session: a session hands
        # every sample it receives to all its matching subscribers)
        wide: list[str] = []
        sessions["wide"] = await _open(endpoint, tls(pki, "monitor", "img"))
        subs.append(_sub(sessions["wide"], "woundscan/ward1/**", wide))

        img = np.zeros((16, 16, 3), np.uint8)
        pts = np.zeros((10, 3), np.float32)

        def publish():
            bus.publish("status", schemas.make_status(station="ward1", state="ready", timestamp=time.time()))
            bus.publish("camera/color", schemas.rgb_to_compressed_image(img, timestamp=1.0, frame_id="color",
                                                                        fmt="jpeg"))
            bus.publish("model", schemas.points_to_pointcloud(pts, timestamp=1.0, frame_id="base"))
            bus.publish("log", schemas.make_log(logging.INFO, "view 1 registered", name="woundscan.acquisition.station.scan", timestamp=1.0))

        await _until(lambda: {"woundscan/ward1/status", "woundscan/ward1/camera/color", "woundscan/ward1/model"}
                     <= set(got["img"]) and "woundscan/ward1/status" in got["mon"]
                     and {"woundscan/ward1/status", "woundscan/ward1/log"} <= set(got["op1"]), 10,
                     "telemetry never arrived", publish)
        for _ in range(10):
            publish()
            await asyncio.sleep(0.02)
        await asyncio.sleep(0.5)
        # the image grant decides; a monitor of ward2 only and a certificate without a role get nothing
        assert set(got["mon"]) == {"woundscan/ward1/status"}, got["mon"]
        assert got["w2only"] == [] and got["stranger"] == [] and wide == []
        # the operator: status and log of its station (state topics), no image, model or command key
        assert set(got["op1"]) == {"woundscan/ward1/status", "woundscan/ward1/log"}, got["op1"]

        # monitors may not command: a query on cmd/* gets no answer, a put is not delivered
        # (not even to a subscriber of that key), a spoofed status never reaches anyone
        operator = BusClient("ward1", site_client_config(endpoint, tls(pki, "operator", "op1"), station="ward1"))
        monitor = BusClient("ward1", site_client_config(endpoint, tls(pki, "monitor", "mon"), station="ward1"))
        stranger = BusClient("ward1", site_client_config(endpoint, tls(pki, "monitor", "stranger"), station="ward1"))
        for c in (operator, monitor, stranger):
            await c.start()
            clients.append(c)
        assert await operator.command("start", {"max_views": 2}, timeout_s=10) == {"accepted": "start"}
        assert await operator.command("abort", {}, timeout_s=5) == {"accepted": "abort"}
        with pytest.raises(BusTimeout):
            await monitor.command("start", {}, timeout_s=1.5)
        n_status = got["img"].count("woundscan/ward1/status")
        # many denied puts of one kind: zenoh decides (and logs at trace) per message
        for _ in range(200):
            sessions["mon"].put("woundscan/ward1/cmd/start", b"{}")
        sessions["mon"].put("woundscan/ward1/status", b"spoofed")
        sessions["stranger"].put("woundscan/ward1/status", b"spoofed")
        await asyncio.sleep(0.8)
        assert seen == ["start", "abort"], seen
        # (the putting session's own subscribers see its puts locally; the others must not)
        assert "woundscan/ward1/cmd/start" not in got["img"] + got["w2only"] + got["op1"]
        assert got["img"].count("woundscan/ward1/status") == n_status  # the spoofed samples never arrived
        assert set(got["op1"]) == {"woundscan/ward1/status", "woundscan/ward1/log"}
        # ...while the monitor reads status and liveliness
        assert (await monitor.get_status(timeout_s=5)).state == "ready"
        assert await monitor.is_alive(timeout_s=5)
        # ...and so does the operator of the station
        assert (await operator.get_status(timeout_s=5)).state == "ready"
        assert await operator.is_alive(timeout_s=5)
        # the operator of ward1 cannot command ward2; the stranger is refused everything
        other = BusClient("ward2", site_client_config(endpoint, tls(pki, "operator", "op1"), station="ward2"))
        await other.start()
        clients.append(other)
        with pytest.raises(BusTimeout):
            await other.command("start", {}, timeout_s=1.0)
        with pytest.raises(BusTimeout):
            await stranger.get_status(timeout_s=1.5)
        assert not await stranger.is_alive(timeout_s=1.0)
        with pytest.raises(BusTimeout):
            await stranger.command("start", {}, timeout_s=1.0)
        assert seen == ["start", "abort"]

        # a station's certificate speaks only for its own station: ward1's cannot publish on
        # ward2's keys, answer ward2's status queries or hold ward2's liveliness token
        sessions["st1"] = st1 = await _open(endpoint, tls(pki, "station", "ward1"))
        w2: dict[str, list[bytes]] = {"img": [], "w2only": []}
        for who in w2:
            for topic in ("status", "camera/color"):
                subs.append(sessions[who].declare_subscriber(
                    f"woundscan/ward2/{topic}", lambda s, who=who: w2[who].append(s.payload.to_bytes())))
        subs.append(st1.declare_queryable("woundscan/ward2/status", lambda q: q.reply(q.key_expr, b"spoofed")))
        subs.append(st1.liveliness().declare_token("woundscan/ward2/alive"))
        w2_img = BusClient("ward2", site_client_config(endpoint, tls(pki, "monitor", "img"), station="ward2"))
        await w2_img.start()
        clients.append(w2_img)
        for _ in range(5):
            st1.put("woundscan/ward2/status", b"spoofed")
            st1.put("woundscan/ward2/camera/color", b"spoofed")
            await asyncio.sleep(0.05)
        with pytest.raises(BusTimeout):
            await w2_img.get_status(timeout_s=1.5)
        assert not await w2_img.is_alive(timeout_s=1.0)
        assert w2 == {"img": [], "w2only": []}
        # ...while ward2's own certificate can (the same subscribers, query and liveliness)
        bus2 = Bus("ward2", site_client_config(endpoint, tls(pki, "station", "ward2"), station="ward2"))
        await bus2.start()
        try:
            await _until(lambda: w2["img"] and w2["w2only"], 10, "ward2's own status never arrived",
                         lambda: bus2.publish("status", schemas.make_status(station="ward2", state="ready",
                                                                            timestamp=time.time())))
            assert "woundscan/ward2/status" not in got["op1"]  # not the operator's station
            assert (await w2_img.get_status(timeout_s=5)).station == "ward2"
            assert await w2_img.is_alive(timeout_s=5)
            replies = await asyncio.to_thread(lambda: [r.ok.payload.to_bytes() for r in
                                                       sessions["img"].get("woundscan/ward2/status", timeout=2.0)
                                                       if r.ok is not None])
            assert len(replies) == 1 and schemas.decode("woundscan.Status", replies[0]).station == "ward2"
            assert all(b != b"spoofed" for b in w2["img"] + w2["w2only"])
            assert all(schemas.decode("woundscan.Status", b).station == "ward2" for b in w2["img"] + w2["w2only"])
        finally:
            await bus2.close()

        # without a certificate, with one from another CA, or over plain TCP: no session at all
        rogue = SitePki.init(site[4] / "rogue")
        rogue.issue("operator", "op1")  # the right common name, the wrong CA
        bad_cfgs = [
            BusConfig(mode="client", connect=[endpoint], zenoh_settings={
                "transport/link/tls/root_ca_certificate": str(pki.ca_certificate), "connect/timeout_ms": 1500}),
            site_client_config(endpoint, tls(rogue, "operator", "op1"), zenoh_settings={"connect/timeout_ms": 1500}),
            BusConfig(mode="client", connect=[endpoint.replace("tls/localhost", "tcp/127.0.0.1")],
                      zenoh_settings={"connect/timeout_ms": 1500}),
        ]
        for cfg in bad_cfgs:
            c = BusClient("ward1", cfg)
            with pytest.raises(BusError, match="cannot open zenoh session"):
                await c.start()

        # the router's audit log names the denials and the certificate without a role
        await asyncio.sleep(0.3)
        log = router.out.read_text(errors="replace")  # zenoh logs to stdout
        log = re.sub(r"\x1b\[[0-9;]*m", "", log)
        assert re.search(r"CertCommonName\(monitor-mon\).* is unauthorized to Query \(ingress\) on "
                         r"woundscan/ward1/cmd/start", log), log[-3000:]
        assert re.search(r"CertCommonName\(monitor-mon\).* is unauthorized to Put \(ingress\) on "
                         r"woundscan/ward1/cmd/start", log)
        # zenoh logs a decision per message ("Using cached result: …", ~200 lines for the 200 puts
        # here, 41k in 6 minutes at a site): the first per session passes, the repeats are counted
        put_denials = re.findall(r"is unauthorized to Put \(ingress\) on woundscan/ward1/cmd/start", log)
        assert 1 <= len(put_denials) <= 8, len(put_denials)
        assert "did not match any configured ACL subject" in log
        assert re.search(r"CertCommonName\(station-ward1\).* is unauthorized to Put \(ingress\) on "
                         r"woundscan/ward2/status", log)
        assert not re.search(r"monitor-stranger\).* is authorized", log)
    finally:
        for c in clients:
            await c.close()

        def _close():
            for s in subs:
                s.undeclare()
            for s in sessions.values():
                s.close()

        await asyncio.to_thread(_close)
        await bus.close()
