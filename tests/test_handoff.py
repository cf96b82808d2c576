"""Handoff (issue 17.6) over real Zenoh sessions on 127.0.0.1 (scouting off): the daemon announces a
complete bundle on woundscan/<station>/bundle/ready, ``woundscan analyze --watch`` analyses it once
and publishes the summary on woundscan/<station>/analysis/result, and the monitor shows it."""

from __future__ import annotations

import asyncio
import json
import re
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import pytest

from analysis_shapes import spherical_cap_dent, write_bundle
from woundscan.acquisition.commands.analyze_watch import AnalysisWatcher
from woundscan.acquisition.station.daemon import Daemon
from woundscan.acquisition.transport import schemas
from woundscan.acquisition.transport.bus import TOPICS, Bus, loopback_config, topic_key
from woundscan.acquisition.transport.monitor import Monitor, render
from woundscan.analysis.run import analyze

from test_bus import free_port

KEYSPACE = Path(__file__).resolve().parent.parent / "docs" / "keyspace.md"


def _bundle(root: Path, scan_id: str, *, complete: bool = True) -> Path:
    shape = spherical_cap_dent()
    b = write_bundle(root / scan_id, shape)
    m = json.loads((b / "manifest.json").read_text())
    m.update(scan_id=scan_id, complete=complete, termination_reason="no_hypotheses")
    (b / "manifest.json").write_text(json.dumps(m))
    return b


def test_handoff_keys_are_documented_and_carry_no_free_text():
    doc = KEYSPACE.read_text()
    for topic in ("bundle/ready", "analysis/result"):
        assert topic in TOPICS and f"`{topic}`" in doc, topic
        assert re.fullmatch(r"woundscan/st1/[a-z/]+", topic_key("st1", topic))
    fields = {f.name for f in schemas.MESSAGE_TYPES["woundscan.BundleReady"].DESCRIPTOR.fields}
    assert fields == {"timestamp", "station", "scan_id", "bundle_path", "format_version", "termination_reason",
                      "views"}  # no patient, bed or room: nothing typed at the bedside


async def test_a_complete_bundle_is_announced_analysed_once_and_shown_by_the_monitor(tmp_path):
    root = tmp_path / "scans"
    root.mkdir()
    ready = _bundle(root, "20261225T010000Z-aaaaaa")
    _bundle(root, "20261225T010100Z-bbbbbb", complete=False)  # still being written: never touched
    calls: list[Path] = []

    def counted(bundle: Path):
        calls.append(bundle)
        return analyze(bundle).document

    port = free_port()
    bus = Bus("st1", loopback_config(listen_port=port, station="st1"))
    await bus.start()
    monitor = Monitor(loopback_config(connect_port=port, mode="client"), stations=["st1"])
    await monitor.start()
    watcher = AnalysisWatcher(root, loopback_config(connect_port=port, mode="client"), station="elsewhere",
                              analyze=counted).start()
    stop = threading.Event()
    handled = []
    th = threading.Thread(target=watcher.serve, args=(stop,), kwargs={"interval_s": 600.0,
                                                                       "on_handled": handled.append}, daemon=True)
    try:
        # the daemon's announcement, as _run_scan makes it once a scan ended (routes settle: repeat;
        # a repeat only wakes the watcher, it does not analyse again)
        daemon = SimpleNamespace(bus=bus)
        outcome = SimpleNamespace(bundle_dir=ready, scan_id="20261225T010000Z-aaaaaa", reason="no_hypotheses")
        deadline = time.monotonic() + 10
        def monitor_saw_it() -> bool:
            return bool((monitor.snapshot()["stations"].get("st1") or {}).get("bundle"))

        # until both subscribers heard it: either may still be joining the router when the first goes out
        while (watcher.announcements == 0 or not monitor_saw_it()) and time.monotonic() < deadline:
            Daemon._announce_bundle(daemon, outcome)  # type: ignore[arg-type]
            await asyncio.sleep(0.2)
        assert watcher.announcements > 0, "the watcher never heard bundle/ready"
        assert watcher._station_of == {"20261225T010000Z-aaaaaa": "st1"}
        th.start()  # the first pass runs with the announcement's station known
        deadline = time.monotonic() + 120
        view = None
        while time.monotonic() < deadline:
            view = monitor.snapshot()["stations"].get("st1")
            if view and view["measurement"]:
                break
            await asyncio.sleep(0.2)
        assert view and view["measurement"], "the monitor never showed a measurement"
        meas = view["measurement"]
        assert meas["scan_id"] == "20261225T010000Z-aaaaaa" and not meas["error"]
        truth = spherical_cap_dent().truth
        assert meas["values"]["area_mm2"] == pytest.approx(truth["area_mm2"], rel=0.01)
        assert meas["uncertainty"]["area_mm2"] > 0
        assert view["bundle"]["scan_id"] == "20261225T010000Z-aaaaaa" and view["bundle"]["format_version"] == 2
        text = render(monitor.snapshot())
        assert "measured 20261225T010000Z-aaaaaa" in text and "area " in text and "mm²" in text
        assert [h.scan_id for h in handled] == ["20261225T010000Z-aaaaaa"] and handled[0].fresh
        assert handled[0].station == "st1"
        assert calls == [ready]
        assert (ready / "analysis" / "measurements.json").is_file()
        # idempotent: another announcement or pass does nothing new in this process
        Daemon._announce_bundle(daemon, outcome)  # type: ignore[arg-type]
        await asyncio.sleep(1.0)
        assert watcher.run_pending() == [] and calls == [ready]
    finally:
        stop.set()
        if th.is_alive():
            th.join(10)
        watcher.close()
        await monitor.close()
        await bus.close()
    # ... and across a restart: the existing analysis is the marker, republished, not recomputed
    again = AnalysisWatcher(root, loopback_config(listen_port=free_port()), station="st2", analyze=counted)
    with again:
        hs = again.run_pending()
    assert [(h.scan_id, h.fresh, h.station) for h in hs] == [("20261225T010000Z-aaaaaa", False, "st2")]
    assert calls == [ready] and hs[0].summary["values"]["area_mm2"] == pytest.approx(meas["values"]["area_mm2"])


def test_a_failed_analysis_is_published_as_an_error_once(tmp_path):
    root = tmp_path / "scans"
    b = _bundle(root, "20261225T020000Z-cccccc")
    (b / "cloud.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\n")  # truncated
    with AnalysisWatcher(root, loopback_config(listen_port=free_port()), station="st1") as w:
        hs = w.run_pending()
        assert len(hs) == 1 and "cloud.ply" in hs[0].error and hs[0].summary is None
        assert w.run_pending() == []
    assert not (b / "analysis").exists()
