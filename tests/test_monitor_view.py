"""The monitor's terminal view (``woundscan.acquisition.transport.monitor.render``), which the process tests never
run (they all read ``--json``), on state built from synthetic telemetry fed through the functions
the monitor's zenoh subscribers hand their samples to (``Monitor._set_alive``, ``Monitor._handle``),
with a real monitor session on loopback; and the daemon's status carrying the per-stage times its
scan measured, which the view shows instead of the ones it infers from status changes."""

from __future__ import annotations

import itertools
import logging
import re
import time
from types import SimpleNamespace

import numpy as np
import pytest

from woundscan.acquisition.transport import schemas
from woundscan.acquisition.transport.bus import loopback_config
from woundscan.acquisition.transport.monitor import _STAGE_ORDER, Monitor, StationView, render
from woundscan.drivers.kinova.launcher import free_port

LONG_FAULT = ("supervisor: arm moved 2.02° at joint_7 with no move running; the arm was stopped and the "
              "station latched SAFE; acknowledge after checking the patient and the arm's surroundings")


def status(station: str, state: str, t: float, **kw) -> bytes:
    return schemas.make_status(station=station, state=state, timestamp=t, **kw).SerializeToString()


def lines_of(text: str, station: str) -> list[str]:
    """The block of ``station`` in a rendered view."""
    block = text.split(f"[{station}]", 1)[1]
    return block.split("\n\n", 1)[0].splitlines()


@pytest.fixture
async def monitor():
    m = Monitor(loopback_config(listen_port=free_port()))
    await m.start()
    try:
        yield m
    finally:
        await m.close()


def feed_two_stations(m: Monitor, now: float, wall: float) -> dict[str, int]:
    """ward1 scanning (view 3 of its scan, measured stage times, frames, a log), ward2 that moved
    on its own, latched SAFE with a long reason, and then went away. Returns the bytes per ward1
    topic. Every ward1 sample is less than 1 s before ``now``: its rate window is then exactly 1 s."""
    m._set_alive("ward1", True)
    m._set_alive("ward2", True)
    sizes: dict[str, int] = {}

    def put(station, topic, data, t):
        m._handle(station, topic, data, t)
        if station == "ward1":
            sizes[topic] = sizes.get(topic, 0) + len(data)

    measured = {"stage_detect_s": 0.42, "stage_move_s": 6.31, "stage_acquire_s": 4.07, "stage_register_s": 1.27,
                "stage_plan_s": 2.5}
    for k, (msg, views) in enumerate([("move: moving to view 3 (frontier)", 2),
                                      ("acquire: view 3: RGB + PhoXi scan", 2),
                                      ("acquire: view 3: RGB + PhoXi scan", 2)]):
        put("ward1", "status", status("ward1", "scanning", wall - 0.5 + 0.1 * k, scan_id="20261218T120000Z-abc123",
                                      views_done=views, message=msg,
                                      metrics={"coverage_estimate": 0.42, "loop_lag_ms": 1.34, "elapsed_s": 14.6,
                                               **measured}), now - 0.5 + 0.1 * k)
    for k in range(10):
        js = schemas.make_joint_state([f"joint_{i + 1}" for i in range(7)], np.zeros(7), timestamp=wall)
        put("ward1", "joint_states", js.SerializeToString(), now - 0.5 + 0.05 * k)
    cloud = schemas.points_to_pointcloud(np.zeros((1234, 3)), timestamp=wall, frame_id="scanner")
    put("ward1", "scanner/cloud", cloud.SerializeToString(), now - 0.3)
    put("ward1", "scanner/cloud", cloud.SerializeToString(), now - 0.2)
    put("ward1", "model", schemas.points_to_pointcloud(np.zeros((5678, 3)), timestamp=wall,
                                                       frame_id="base").SerializeToString(), now - 0.2)
    put("ward1", "camera/color", schemas.rgb_to_compressed_image(np.zeros((48, 64, 3), np.uint8), timestamp=wall,
                                                                 fmt="jpeg").SerializeToString(), now - 0.2)
    hyps = [SimpleNamespace(T_base_scanner=np.eye(4), target=[0.0, 0.0, 0.3 + 0.01 * i], kind="frontier", score=i,
                            size=10, visible=5, q=None) for i in range(3)]
    put("ward1", "nbv/hypotheses", schemas.hypotheses_to_scene_update(hyps, timestamp=wall).SerializeToString(),
        now - 0.1)
    for k in range(7):
        put("ward1", "log", schemas.make_log(logging.INFO, f"log line {k}: view {k} registered", name="woundscan.acquisition.station.scan",
                                             timestamp=wall - 0.5 + 0.05 * k).SerializeToString(), now - 0.5 + 0.05 * k)
    put("ward1", "log", schemas.make_log(logging.WARNING, "view 3 rejected: registration fitness 0.21 < 0.3",
                                         name="woundscan.acquisition.station.scan", timestamp=wall - 0.1).SerializeToString(), now - 0.1)

    # ward2: no stage metrics (an older daemon), so the view falls back to what it observed
    put("ward2", "status", status("ward2", "scanning", wall - 3.0, message="detect: wound detection"), now - 3.0)
    put("ward2", "status", status("ward2", "scanning", wall - 2.0, views_done=0, message="move: moving to view 1"),
        now - 2.0)
    put("ward2", "status", status("ward2", "safe", wall - 0.5, fault=LONG_FAULT), now - 0.5)
    m._set_alive("ward2", False)
    return sizes


async def test_terminal_view_shows_every_station(monitor):
    now, wall = time.monotonic(), time.time()
    sizes = feed_two_stations(monitor, now, wall)
    # the snapshot at a fixed instant (Monitor.snapshot() takes "now" from the clock; rates depend on it)
    snap = {"time": wall, "stations": {n: v.snapshot(now) for n, v in sorted(monitor.stations.items())}}
    assert set(monitor.snapshot()["stations"]) == {"ward1", "ward2"}
    text = render(snap, width=110)
    assert text.splitlines()[0].endswith("stations: 2")

    w1 = lines_of(text, "ward1")
    assert re.match(r" ALIVE  state scanning\s+view 2\s+progress 42%\s+loop lag 1\.3 ms\s+scan 20261218T120000Z-abc123",
                    w1[0]), w1[0]
    assert w1[1] == "  stage: acquire: view 3: RGB + PhoXi scan"
    # measured times, in scan order whatever order the status map arrived in
    assert w1[2] == "  timings (measured): detect 0.4s  move 6.3s  acquire 4.1s  register 1.3s  plan 2.5s"
    data = " ".join(line.strip() for line in w1 if line.startswith("  data: ") or line.startswith("        "))
    # every ward1 sample is within the last second: rate = count, bytes/s = bytes
    for topic, n in [("status", 3), ("joint_states", 10), ("scanner/cloud", 2), ("model", 1), ("camera/color", 1),
                     ("nbv/hypotheses", 1), ("log", 8)]:
        b = sizes[topic]
        rate = f"{b / 1e6:.1f} MB/s" if b >= 1e6 else f"{b / 1e3:.1f} kB/s" if b >= 1e3 else f"{b:.0f} B/s"
        assert f"{topic} {n:.1f}/s {rate}" in data, (topic, data)
    assert "tf " not in data  # nothing received on tf: not listed
    assert "  last cloud 1234 pts, model 5678 pts, image jpeg " in "\n".join(w1) and "hypotheses 3" in "\n".join(w1)
    log_tail = [m.groups() for line in w1 if (m := re.fullmatch(r"  \d\d:\d\d:\d\d (INFO|WARN)\s+(.*)", line))]
    assert log_tail == [  # the last 5 of 8, with their levels
        *(("INFO", f"log line {k}: view {k} registered") for k in (3, 4, 5, 6)),
        ("WARN", "view 3 rejected: registration fitness 0.21 < 0.3")]
    assert "FAULT" not in "\n".join(w1)

    w2 = lines_of(text, "ward2")
    assert w2[0].startswith(" GONE   state safe ") and "progress -" in w2[0] and "scan -" in w2[0]
    # no measured times from this daemon: the observed ones, labelled so (safe: from its status to "now")
    assert w2[1] == "  timings (observed): detect 1.0s  move 1.5s  safe 0.5s"
    fault = [i for i, line in enumerate(w2) if line.startswith("  FAULT ")]
    assert len(fault) == 1
    assert w2[fault[0]].startswith(f"  FAULT {time.strftime('%H:%M:%S', time.localtime(wall - 0.5))} supervisor:")
    assert w2[-1] == "  data: status 1.0/s " + f"{snap['stations']['ward2']['topics']['status']['bytes_per_s']:.0f} B/s"


async def test_long_lines_fit_the_width_and_faults_keep_their_reason(monitor):
    now, wall = time.monotonic(), time.time()
    feed_two_stations(monitor, now, wall)
    long_msg = "register: " + "colour, masks and registration of a view with a very long explanation " * 3
    monitor._handle("ward1", "status", status("ward1", "scanning", wall, views_done=2, message=long_msg,
                                              scan_id="20261218T120000Z-abc123",
                                              metrics={"coverage_estimate": 0.42, "stage_move_s": 6.31}), now)
    snap = {"time": wall, "stations": {n: v.snapshot(now) for n, v in sorted(monitor.stations.items())}}
    for width in (60, 80):
        text = render(snap, width=width)
        lines = text.splitlines()
        assert max(len(line) for line in lines) <= width, [line for line in lines if len(line) > width]
        # the fault's reason wraps onto indented lines and is all there
        w2 = lines_of(text, "ward2")
        i = next(i for i, line in enumerate(w2) if line.startswith("  FAULT "))
        cont = [w2[i], *itertools.takewhile(lambda line: line.startswith("    "), w2[i + 1:])]
        assert len(cont) > 1  # it did not fit on one line at these widths
        assert " ".join(line.strip() for line in cont).split(" ", 2)[2] == LONG_FAULT
        # one-line items end in "…" instead of running over
        w1 = lines_of(text, "ward1")
        stage = [line for line in w1 if line.startswith("  stage: ")]
        assert len(stage) == 1 and stage[0].startswith("  stage: register: colour") and stage[0].endswith(" …")
        # every topic's rate on one line: no entry split at a wrap
        data = [line for line in w1 if line.startswith("  data: ") or line.startswith("        ")]
        assert len(data) > 1 and all(re.fullmatch(r"\s+(data: )?([a-z_/]+ \d+\.\d/s \d+(\.\d)? [kM]?B/s(, |,$|$))+",
                                                  line) for line in data), data
    # at the default width nothing of the station header is lost
    assert "scan 20261218T120000Z-abc123" in lines_of(render(snap), "ward1")[0]


def test_stage_order_is_the_scans():
    from woundscan.acquisition.station.scan import Stage

    assert _STAGE_ORDER == tuple(s.value for s in Stage)


async def test_daemon_status_carries_the_scans_measured_stage_times():
    """The status the daemon publishes (Daemon._publish_status, run on a stand-in with the fields it
    reads) has one ``stage_<name>_s`` metric per stage the scan timed, with the scan's own
    figures, and the monitor's view shows those, not times inferred from status changes."""
    from woundscan.acquisition.station.daemon import Daemon, DaemonState
    from woundscan.acquisition.station.scan import Progress, ScanRun, Stage

    run = ScanRun(SimpleNamespace(cfg=None))
    for key, dt in [("detect", 0.25), ("move", 3.5), ("acquire", 1.75), ("move", 2.0), ("register", 0.5)]:
        run._timed(key, dt)  # what the scan's stages call with their perf_counter intervals
    published = []
    fake = SimpleNamespace(bus=SimpleNamespace(publish=lambda topic, msg: published.append((topic, msg))),
                           last_progress=Progress(Stage.REGISTER, 2, 12.5, 0.61, "view 3: colour, masks and registration"),
                           lag=SimpleNamespace(current_lag_s=0.0021), cfg=SimpleNamespace(station=SimpleNamespace(name="ward1")),
                           state=DaemonState.SCANNING, run=run, fault="")
    Daemon._publish_status(fake)
    ((topic, st),) = published
    assert topic == "status"
    assert dict(st.metrics) == pytest.approx({"elapsed_s": 12.5, "loop_lag_ms": 2.1, "coverage_estimate": 0.61,
                                              "stage_detect_s": 0.25, "stage_move_s": 5.5, "stage_acquire_s": 1.75,
                                              "stage_register_s": 0.5})
    # before any scan: no stage metrics at all
    published.clear()
    Daemon._publish_status(SimpleNamespace(**{**vars(fake), "run": None, "last_progress": None,
                                              "state": DaemonState.READY}))
    assert not [k for k in published[0][1].metrics if k.startswith("stage_")]

    view = StationView("ward1", alive=True)
    now = time.monotonic()
    view.on_status(schemas.decode("woundscan.Status", st.SerializeToString()), now - 2.0)
    snap = view.snapshot(now)
    assert snap["stage_timings_s"] == pytest.approx({"detect": 0.25, "move": 5.5, "acquire": 1.75, "register": 0.5})
    assert list(snap["stage_timings_s"]) == ["detect", "move", "acquire", "register"]
    assert snap["stage_observed_s"] == {"register": 2.0}  # what the monitor alone could tell
    text = render({"time": time.time(), "stations": {"ward1": snap}})
    assert "  timings (measured): detect 0.2s  move 5.5s  acquire 1.8s  register 0.5s" in text.splitlines()
    assert "observed" not in text
