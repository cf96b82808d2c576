"""Zenoh bus: real sessions over tcp/127.0.0.1 with scouting off."""

from __future__ import annotations

import asyncio
import json
import logging
import socket
import sys
import time

import numpy as np
import pytest

from woundscan.acquisition.transport import schemas
from woundscan.acquisition.transport.bus import (
    Bus, BusClient, BusLogHandler, BusConfig, BusError, BusTimeout, CommandError, CommandRejected, StartCommand,
    alive_key, command_key, loopback_config, make_zenoh_config, parse_command, topic_key,
)
from woundscan.core.errors import ConfigError


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def _pair(station="st1", **bus_kw):
    port = free_port()
    bus = Bus(station, loopback_config(listen_port=port, station=station), **bus_kw)
    await bus.start()
    client = BusClient(station, loopback_config(connect_port=port, mode="client", station=station))
    await client.start()
    bus.test_port = port
    return bus, client


async def _settle(sub, publish, timeout_s=5.0):
    """Publish until the subscriber's route is up (zenoh declarations propagate asynchronously)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        publish()
        try:
            return await sub.recv(timeout_s=0.1)
        except BusTimeout:
            continue
    raise AssertionError("subscription never received anything")


def test_keys_have_no_free_text_and_station_is_validated():
    assert topic_key("ward-3a", "scanner/cloud") == "woundscan/ward-3a/scanner/cloud"
    assert command_key("ward-3a", "ack_fault") == "woundscan/ward-3a/cmd/ack_fault"
    assert alive_key("ward-3a") == "woundscan/ward-3a/alive"
    for bad in ("Doe John", "bed/12", "st*", "", "a" * 40, "patient#7"):
        with pytest.raises(ConfigError, match="station"):
            topic_key(bad, "status")
    with pytest.raises(BusError, match="unknown topic"):
        topic_key("st", "patient/name")
    with pytest.raises(ConfigError):
        from woundscan.core.config import validate
        validate(BusConfig, {"listen": ["127.0.0.1:7447"]})
    cfg = make_zenoh_config(BusConfig(listen=["tcp/127.0.0.1:7447"]))
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(cfg.get_json("scouting/gossip/enabled")) is False
    assert json.loads(cfg.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(cfg.get_json("transport/shared_memory/enabled")) is False
    shm = make_zenoh_config(BusConfig(shm_pool_size_bytes=64 * 2**20))
    assert json.loads(shm.get_json("transport/shared_memory/transport_optimization/pool_size")) == 64 * 2**20
    assert json.loads(make_zenoh_config(loopback_config(listen_port=1)).get_json("transport/shared_memory/enabled")) \
        is False
    with pytest.raises(ConfigError, match="zenoh_settings"):
        make_zenoh_config(BusConfig(zenoh_settings={"no/such/key": 1}))


def test_parse_command_names_the_bad_field():
    assert parse_command("start", b"").max_views is None
    assert parse_command("start", b'{"max_views": 3}').max_views == 3
    with pytest.raises(Exception, match="max_views = 0: Input should be greater than or equal to 1") as e:
        parse_command("start", b'{"max_views": 0}')
    assert e.value.field == "max_views"
    with pytest.raises(Exception, match="not UTF-8 JSON"):
        parse_command("start", b"{max_views: 3")
    with pytest.raises(Exception, match="must be a JSON object"):
        parse_command("abort", b"[1, 2]")
    with pytest.raises(Exception, match="patient: unknown setting"):
        parse_command("start", b'{"patient": "Jane"}')
    with pytest.raises(Exception, match="fault: required setting is missing"):
        parse_command("ack_fault", b"{}")


def test_command_types_are_strict():
    # "3" and true were coerced before: true started a 1-view scan
    for raw, field in ((b'{"max_views": "3"}', "max_views"), (b'{"max_views": true}', "max_views"),
                       (b'{"max_views": 3.0}', "max_views"), (b'{"time_budget_s": "60"}', "time_budget_s"),
                       (b'{"time_budget_s": false}', "time_budget_s"), (b'{"request_id": 7}', "request_id"),
                       (b'{"reason": 1}', "reason")):
        name = "abort" if b"reason" in raw else "start"
        with pytest.raises(Exception, match=f"{field} = ") as e:
            parse_command(name, raw)
        assert e.value.field == field, raw
    # a JSON integer is still a number
    assert parse_command("start", b'{"time_budget_s": 60}').time_budget_s == 60.0
    assert parse_command("start", b'{"time_budget_s": 1.5, "max_views": 3}').max_views == 3


def test_scene_and_seed_are_refused_with_where_to_set_them():
    for f, v in (("scene", '"seymour-stage4"'), ("seed", "3")):
        with pytest.raises(Exception, match=f"cmd/start: {f}: not a command field.*--scene NAME --seed N") as e:
            parse_command("start", f'{{"{f}": {v}}}'.encode())
        assert e.value.field == f
    assert "scene" not in StartCommand.model_fields and "seed" not in StartCommand.model_fields


def test_oversized_command_is_refused_before_parsing(monkeypatch):
    import woundscan.acquisition.transport.bus as busmod

    def no_json(_text):
        raise AssertionError("an oversized payload was parsed")

    monkeypatch.setattr(busmod.json, "loads", no_json)
    with pytest.raises(Exception, match="payload is 65537 bytes, more than the limit of 65536 bytes"):
        parse_command("start", b" " * 65537)
    with pytest.raises(Exception, match="limit of 1000 bytes"):
        parse_command("start", b"{}" + b" " * 1000, max_bytes=1000)
    assert BusConfig().max_command_bytes == 64 * 1024
    with pytest.raises(ConfigError, match="max_command_bytes"):
        from woundscan.core.config import validate
        validate(BusConfig, {"max_command_bytes": 100})


async def test_telemetry_status_query_and_liveliness():
    bus, client = await _pair()
    try:
        watch = client.watch_alive()
        await watch.wait(True, timeout_s=5.0)
        assert await client.is_alive()

        deadline = time.monotonic() + 5
        while True:  # the status queryable answers with an error until a status was published
            try:
                await client.get_status(timeout_s=0.5)
                raise AssertionError("status before any was published")
            except BusTimeout:
                assert time.monotonic() < deadline
            except BusError as e:
                assert "no status published yet" in str(e)
                break

        sub_status = client.subscribe("status")
        sub_joints = client.subscribe("joint_states")
        sub_cloud = client.subscribe("scanner/cloud")
        sub_log = client.subscribe("log")
        st = schemas.make_status(station="st1", state="scanning", timestamp=1000.5, scan_id="20260101T000000Z-ab12",
                                 views_done=2, metrics={"coverage_ratio": 0.42})
        got = await _settle(sub_status, lambda: bus.publish("status", st))
        assert got.state == "scanning" and got.views_done == 2
        # the queryable has the newest status the moment publish returns (a daemon publishes one
        # before it says it is ready), not once the state thread sent it
        st2 = schemas.make_status(station="st1", state="ready", timestamp=1001.0)
        bus.publish("status", st2)
        assert (await client.get_status()).state == "ready"
        bus.publish("status", st)
        assert got.metrics["coverage_ratio"] == pytest.approx(0.42)

        q = np.linspace(-1, 1, 7)
        bus.publish("joint_states", schemas.make_joint_state([f"joint_{i + 1}" for i in range(7)], q, timestamp=3.0))
        js = await sub_joints.recv(timeout_s=5.0)
        np.testing.assert_allclose(js.position_rad, q)
        assert list(js.name)[-1] == "joint_7"

        pts = np.random.default_rng(0).normal(size=(5000, 3)).astype(np.float32)
        cloud = schemas.points_to_pointcloud(pts, timestamp=4.0, frame_id="scanner")
        got_cloud = await _settle(sub_cloud, lambda: bus.publish("scanner/cloud", cloud))
        np.testing.assert_array_equal(schemas.pointcloud_to_arrays(got_cloud)["points"], pts)

        logger = logging.getLogger("woundscan.test.bus")
        handler = BusLogHandler(bus)
        logger.addHandler(handler)
        try:
            logger.warning("view %d rejected", 3)
        finally:
            logger.removeHandler(handler)
        lg = await sub_log.recv(timeout_s=5.0)
        assert lg.message == "view 3 rejected" and lg.level == schemas.Log.WARNING and lg.name == logger.name

        status = await client.get_status()
        assert status.scan_id == "20260101T000000Z-ab12" and status.station == "st1"

        with pytest.raises(BusError, match="carries foxglove.PointCloud"):
            bus.publish("scanner/cloud", st)
        with pytest.raises(BusError, match="unknown topic"):
            bus.publish("patients", st)
        stats = bus.stats()
        assert stats["status"]["sent"] >= 1 and stats["joint_states"]["sent"] == 1
        assert stats["joint_states"]["published"] == 1 and stats["scanner/cloud"]["published"] >= 1
    finally:
        await bus.close()
    await watch.wait(False, timeout_s=5.0)
    assert not await client.is_alive(timeout_s=0.5)
    await client.close()


async def test_commands_are_validated_answered_and_time_out():
    bus, client = await _pair(command_timeout_s=0.5)
    seen: list[tuple[str, object]] = []

    async def handler(name, cmd):
        seen.append((name, cmd))
        if name == "abort" and cmd.reason == "clinical":
            raise CommandError("nothing to abort: no scan is running")
        if name == "ack_fault" and cmd.fault == "hang":
            await asyncio.sleep(5)
        if name == "ack_fault" and cmd.fault == "bug":
            raise KeyError("oops")
        return {"accepted": True, "state": "detecting"}

    try:
        # queries before the queryables exist get no answer
        with pytest.raises(BusTimeout, match="no answer to cmd/start"):
            await client.command("start", {}, timeout_s=0.3)
        bus.serve_commands(handler)
        deadline = time.monotonic() + 5
        while True:  # queryable declarations propagate asynchronously
            try:
                result = await client.command("start", {"max_views": 4, "request_id": "op-1"}, timeout_s=1.0)
                break
            except BusTimeout:
                assert time.monotonic() < deadline
        assert result == {"accepted": True, "state": "detecting"}
        assert isinstance(seen[-1][1], StartCommand) and seen[-1][1].max_views == 4

        n_seen = len(seen)
        with pytest.raises(CommandRejected) as e:
            await client.command("start", {"max_views": 0})
        assert e.value.kind == "invalid_request" and e.value.field == "max_views"
        assert "greater than or equal to 1" in str(e.value)
        reply = await client.command_raw("start", b"\xff\xfe not json")
        assert reply["ok"] is False and "not UTF-8 JSON" in reply["error"]["message"]
        with pytest.raises(CommandRejected, match="reason = 'bored'"):
            await client.command("abort", {"reason": "bored"})
        assert len(seen) == n_seen, "invalid commands must never reach the handler"

        with pytest.raises(CommandRejected, match="nothing to abort") as e:
            await client.command("abort", {"reason": "clinical", "request_id": "r9"})
        assert e.value.kind == "rejected" and e.value.reply["request_id"] == "r9"
        with pytest.raises(CommandRejected, match="did not finish within 0.5 s") as e:
            await client.command("ack_fault", {"fault": "hang"})
        assert e.value.kind == "timeout"
        with pytest.raises(CommandRejected, match="KeyError") as e:
            await client.command("ack_fault", {"fault": "bug"})
        assert e.value.kind == "internal"
        assert bus.commands_rejected["start"] == 2 and bus.commands_received["ack_fault"] == 2
    finally:
        await client.close()
        await bus.close()


_QUERY_SENDER = r"""
import json, sys, time, zenoh
zenoh.init_log_from_env_or("error")
c = zenoh.Config()
for k, v in (("mode", "client"), ("scouting/multicast/enabled", False), ("scouting/gossip/enabled", False),
             ("connect/endpoints", ["tcp/127.0.0.1:" + sys.argv[1]]), ("transport/shared_memory/enabled", False)):
    c.insert_json5(k, json.dumps(v))
s = zenoh.open(c)
print("ready", flush=True)
for line in sys.stdin:
    size = int(line)
    # an invalid cmd/start of `size` bytes: one huge string where an integer belongs
    payload = zenoh.ZBytes(b'{"max_views": "' + b"x" * max(size - 17, 0) + b'"}')
    t0 = time.perf_counter()
    replies = list(s.get(sys.argv[2], payload=payload, timeout=20.0))
    dt = time.perf_counter() - t0
    body = [(r.ok or r.err).payload.to_string() for r in replies]
    print(json.dumps({"elapsed_s": dt, "replies": body}), flush=True)
s.close()
"""


async def test_oversized_command_does_not_stall_the_daemon():
    """An independent client sends a 50 MB invalid cmd/start: the loop lag and the joint_states
    gaps a monitor sees stay as with a small invalid command (without the limit, the parse in the
    zenoh callback gave 357-387 ms gaps against a 60 ms baseline)."""
    bus, client = await _pair()
    sender = None

    async def handler(name, cmd):
        raise AssertionError("an invalid command reached the handler")

    arrivals: list[float] = []
    lags: list[float] = []
    js = schemas.make_joint_state([f"joint_{i}" for i in range(1, 8)], np.zeros(7), timestamp=0.0)

    async def telemetry():  # the daemon's joint_states period: 50 ms from the event loop
        while True:
            await asyncio.sleep(0.05)
            bus.publish("joint_states", js)

    async def lag_probe():  # what LoopLagMonitor measures: how late a 5 ms sleep wakes
        while True:
            t0 = time.perf_counter()
            await asyncio.sleep(0.005)
            lags.append(time.perf_counter() - t0 - 0.005)

    tasks = []
    try:
        bus.serve_commands(handler)
        sub = client.subscribe("joint_states", capacity=1024, callback=lambda _m: arrivals.append(time.monotonic()))
        tasks = [asyncio.create_task(telemetry()), asyncio.create_task(lag_probe())]
        sender = await asyncio.create_subprocess_exec(
            sys.executable, "-c", _QUERY_SENDER, str(bus.test_port), command_key("st1", "start"),
            stdin=asyncio.subprocess.PIPE, stdout=asyncio.subprocess.PIPE)
        assert (await asyncio.wait_for(sender.stdout.readline(), 20)).strip() == b"ready"
        deadline = time.monotonic() + 5
        while not arrivals:
            assert time.monotonic() < deadline, "joint_states never arrived"
            await asyncio.sleep(0.05)

        async def phase(size: int) -> tuple[float, float, dict]:
            await asyncio.sleep(0.3)
            t0 = time.monotonic()
            lag0 = len(lags)
            sender.stdin.write(f"{size}\n".encode())
            await sender.stdin.drain()
            answer = json.loads(await asyncio.wait_for(sender.stdout.readline(), 30))
            await asyncio.sleep(0.3)  # a stall after the reply would show here
            t = [x for x in arrivals if x >= t0]
            gap = max(b - a for a, b in zip(t, t[1:]))
            return gap, max(lags[lag0:]), answer

        rounds = []
        for _ in range(3):  # best of 3: the shared 2-core host adds its own stalls
            small = await phase(200)
            big = await phase(50 * 2**20)
            rounds.append((small, big))
            (gap_s, lag_s, _), (gap_b, lag_b, ans_b) = small, big
            if gap_b <= gap_s + 0.03 and lag_b <= lag_s + 0.025:
                break
        figures = [(round(s_[0] * 1e3), round(b[0] * 1e3), round(s_[1] * 1e3), round(b[1] * 1e3),
                    round(b[2]["elapsed_s"], 2)) for s_, b in rounds]
        print("oversized-command figures", figures)
        assert gap_b <= gap_s + 0.03 and lag_b <= lag_s + 0.025, \
            f"(gap small, gap big, lag small, lag big ms, big answer s) per round: {figures}"
        assert ans_b["elapsed_s"] < 5.0, figures
        reply = json.loads(ans_b["replies"][0])
        assert reply["ok"] is False and reply["error"]["kind"] == "invalid_request"
        assert f"payload is {50 * 2**20} bytes, more than the limit of 65536 bytes" in reply["error"]["message"]
        small_reply = json.loads(small[2]["replies"][0])
        assert small_reply["error"]["field"] == "max_views"  # parsed: the small one is within the limit
        assert bus.commands_rejected["start"] == 2 * len(rounds)
        sub.close()
    finally:
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        if sender is not None:
            if sender.returncode is None:
                sender.stdin.close()
                try:
                    await asyncio.wait_for(sender.wait(), 10)
                except asyncio.TimeoutError:
                    sender.kill()
                    await sender.wait()
        await client.close()
        await bus.close()


async def test_slow_subscriber_never_stalls_the_publisher():
    """Two slow consumers: one sleeps in its ring-channel callback, one blocks zenoh's own
    receive thread. The publisher's loop-side cost and put rate must stay as with a fast one."""
    bus, client = await _pair(frame_queue_depth=2)
    raw = None
    try:
        payload_pts = np.zeros((80_000, 3), np.float32)  # ~1 MB per message

        def cloud(seq: int):
            return schemas.points_to_pointcloud(payload_pts, timestamp=float(seq), frame_id="scanner")

        fast_seen: list[float] = []
        fast = client.subscribe("scanner/cloud", callback=lambda m: fast_seen.append(m.timestamp.seconds))
        await asyncio.sleep(0.3)

        async def run(duration_s: float, seq0: int) -> tuple[float, float, int]:
            sent0 = bus.stats()["scanner/cloud"]["sent"]
            worst = 0.0
            t_end = time.monotonic() + duration_s
            seq = seq0
            while time.monotonic() < t_end:
                msg = cloud(seq)
                t0 = time.perf_counter()
                bus.publish("scanner/cloud", msg)
                worst = max(worst, time.perf_counter() - t0)
                seq += 1
                await asyncio.sleep(0.02)  # 50 Hz offered
            await asyncio.sleep(0.2)
            rate = (bus.stats()["scanner/cloud"]["sent"] - sent0) / duration_s
            return rate, worst, seq

        rate_fast, worst_fast, seq = await run(1.0, 0)
        assert len(fast_seen) > 0.8 * seq

        slow_seen: list[float] = []

        def slow_cb(m):
            slow_seen.append(m.timestamp.seconds)
            time.sleep(0.25)

        client.subscribe("scanner/cloud", callback=slow_cb)
        # worst case, in its own process: a subscriber whose callback blocks zenoh's network
        # thread itself (indirect=False), so TCP back-pressure reaches the publisher
        raw = await asyncio.create_subprocess_exec(
            sys.executable, "-c", _BLOCKING_SUBSCRIBER, str(bus.test_port), topic_key("st1", "scanner/cloud"),
            stdin=asyncio.subprocess.PIPE, stdout=asyncio.subprocess.PIPE)
        assert (await asyncio.wait_for(raw.stdout.readline(), 20)).strip() == b"ready"
        await asyncio.sleep(0.3)
        rate_slow, worst_slow, last_seq = await run(1.5, seq)

        raw.stdin.close()
        blocked_count = int((await asyncio.wait_for(raw.stdout.readline(), 20)).strip())
        assert await asyncio.wait_for(raw.wait(), 20) == 0
        raw = None
        assert blocked_count >= 1
        # publish() only enqueues (a synchronous put behind a blocked link would take >= 50 ms)
        assert worst_slow < 0.04 and worst_fast < 0.04, (worst_fast, worst_slow)
        # BLOCK instead of DROP measures ~0.15 here; DROP keeps the rate of the fast phase
        assert rate_slow > 0.6 * rate_fast, (rate_fast, rate_slow)
        # the slow ring subscriber skipped the backlog: few messages, the newest among them recent
        # (a FIFO would still be delivering frames from the phase's first second, ~60 behind)
        assert 2 <= len(slow_seen) <= 12
        assert max(slow_seen) >= last_seq - 30, (max(slow_seen), last_seq)
        fast.close()
    finally:
        if raw is not None:
            raw.kill()
            await raw.wait()
        await client.close()
        await bus.close()



_BLOCKING_SUBSCRIBER = r"""
import json, sys, time, zenoh
zenoh.init_log_from_env_or("error")
c = zenoh.Config()
for k, v in (("mode", "client"), ("scouting/multicast/enabled", False), ("scouting/gossip/enabled", False),
             ("connect/endpoints", ["tcp/127.0.0.1:" + sys.argv[1]]), ("transport/shared_memory/enabled", False)):
    c.insert_json5(k, json.dumps(v))
s = zenoh.open(c)
n = [0]
def cb(_sample):
    n[0] += 1
    time.sleep(0.5)
sub = s.declare_subscriber(sys.argv[2], zenoh.handlers.Callback(cb, indirect=False))
print("ready", flush=True)
sys.stdin.read()
print(n[0], flush=True)
sub.undeclare()
s.close()
"""


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    """A throw-away CA with station, operator and monitor certificates, plus a rogue CA's cert."""
    import shutil
    import subprocess

    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed: cannot make test certificates")
    d = tmp_path_factory.mktemp("pki")
    ext = d / "ext.cnf"
    ext.write_text("subjectAltName=DNS:localhost\nbasicConstraints=CA:FALSE\nkeyUsage=digitalSignature\n"
                   "extendedKeyUsage=serverAuth,clientAuth\n")
    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]

    def run(*args):
        subprocess.run(["openssl", *args], check=True, capture_output=True, cwd=d)

    for ca in ("ca", "rogue-ca"):
        run("req", "-x509", *ec, "-keyout", f"{ca}.key", "-out", f"{ca}.pem", "-days", "2", "-subj", f"/CN={ca}")
    for name, cn, ca in (("station", "station-st1", "ca"), ("operator", "operator-1", "ca"),
                         ("monitor", "monitor-1", "ca"), ("rogue", "operator-1", "rogue-ca")):
        run("req", *ec, "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj", f"/CN={cn}")
        run("x509", "-req", "-in", f"{name}.csr", "-CA", f"{ca}.pem", "-CAkey", f"{ca}.key", "-CAcreateserial",
            "-out", f"{name}.pem", "-days", "2", "-extfile", str(ext))
    return d


def _tls(pki, name):
    from woundscan.acquisition.transport.bus import BusTlsConfig

    return BusTlsConfig(ca_certificate=str(pki / "ca.pem"), certificate=str(pki / f"{name}.pem"),
                        private_key=str(pki / f"{name}.key"))


async def test_commands_need_an_operator_certificate(pki):
    port = free_port()
    bus = Bus("st1", BusConfig(station="st1", listen=[f"tls/localhost:{port}"], tls=_tls(pki, "station"),
                               operator_common_names=["operator-1"]))
    await bus.start()

    async def handler(name, cmd):
        return {"accepted": name}

    bus.serve_commands(handler)
    clients = []
    try:
        for who in ("operator", "monitor"):
            c = BusClient("st1", BusConfig(station="st1", mode="client", connect=[f"tls/localhost:{port}"],
                                           tls=_tls(pki, who)))
            await c.start()
            clients.append(c)
        operator, monitor = clients
        deadline = time.monotonic() + 5
        while True:
            try:
                assert await operator.command("start", {"max_views": 2}, timeout_s=0.5) == {"accepted": "start"}
                break
            except BusTimeout:
                assert time.monotonic() < deadline
        # the monitor's certificate is valid, but the ACL drops its command: nobody answers
        with pytest.raises(BusTimeout):
            await monitor.command("start", {"max_views": 2}, timeout_s=1.0)
        with pytest.raises(BusTimeout):
            await monitor.command("abort", {}, timeout_s=0.5)
        assert bus.commands_received["start"] == 1 and bus.commands_received["abort"] == 0
        # ...while telemetry, the status queryable and liveliness still reach it
        sub = monitor.subscribe("status")
        st = schemas.make_status(station="st1", state="idle", timestamp=1.0)
        assert (await _settle(sub, lambda: bus.publish("status", st))).state == "idle"
        assert (await monitor.get_status()).state == "idle"
        assert await monitor.is_alive()

        # a certificate from another CA (even with the operator's name) and plain TCP never connect
        for bad in (BusConfig(station="st1", mode="client", connect=[f"tls/localhost:{port}"],
                              tls=_tls(pki, "rogue"), zenoh_settings={"connect/timeout_ms": 1000}),
                    BusConfig(station="st1", mode="client", connect=[f"tcp/127.0.0.1:{port}"],
                              zenoh_settings={"connect/timeout_ms": 1000})):
            rogue = BusClient("st1", bad)
            with pytest.raises(BusError, match="cannot open zenoh session"):
                await rogue.start()
    finally:
        for c in clients:
            await c.close()
        await bus.close()


def test_security_settings_are_validated(pki, tmp_path):
    from woundscan.acquisition.transport.bus import BusTlsConfig, command_acl
    from woundscan.core.config import validate

    with pytest.raises(ConfigError, match="operator_common_names needs tls"):
        validate(BusConfig, {"operator_common_names": ["operator-1"]})
    with pytest.raises(ConfigError, match="every endpoint must be tls/"):
        validate(BusConfig, {"listen": ["tcp/0.0.0.0:7447"], "tls": _tls(pki, "station").model_dump()})
    missing = BusTlsConfig(ca_certificate=str(tmp_path / "nope.pem"), certificate="x", private_key="y")
    with pytest.raises(ConfigError, match="bus.tls.ca_certificate"):
        make_zenoh_config(BusConfig(tls=missing))
    with pytest.raises(ConfigError, match="differs from bus.station"):
        Bus("other", BusConfig(station="st1"))
    acl = command_acl("st1", ["operator-1"])
    cmd_rule = next(r for r in acl["rules"] if r["id"] == "commands")
    assert cmd_rule["key_exprs"] == ["woundscan/st1/cmd/start", "woundscan/st1/cmd/abort", "woundscan/st1/cmd/ack_fault",
                                    "woundscan/st1/cmd/recover"]
    assert {"rules": ["commands"], "subjects": ["operators"]} in acl["policies"]
    assert acl["default_permission"] == "deny"
