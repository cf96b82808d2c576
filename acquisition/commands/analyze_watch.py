"""``woundscan analyze --watch DIR``: the handoff service (issue 17.6, docs/keyspace.md "Handoff").

Analyses every complete bundle under ``DIR`` once and publishes each result summary on
``woundscan/<station>/analysis/result`` (``woundscan.AnalysisResult``). It wakes on a station's
``woundscan/*/bundle/ready`` announcement (``woundscan.BundleReady``, sent by the daemon when a
bundle is complete) and also rescans ``DIR`` every ``--interval`` seconds, so a bundle copied in by
hand or announced while the service was down is analysed too. Idempotent: a bundle whose
``analysis/measurements.json`` is a finished analysis of that scan is not analysed again (its
summary is published once at start, so a monitor that joins late still sees it), and a bundle whose
analysis failed is not retried by the same process (the error is published instead).

The measurement is ``woundscan.analysis`` (which knows nothing of Zenoh); this module, in the
acquisition layer, only adds the bus: it extends the ``analyze`` command that
``woundscan.analysis.cmd_analyze`` registers.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from woundscan.acquisition.transport import schemas
from woundscan.acquisition.transport.bus import (
    KEY_ROOT, TOPICS, BusConfig, payload_encoding, init_zenoh_logging, check_station, make_zenoh_config, topic_key,
)
from woundscan.core.errors import ConfigError, WoundscanError

log = logging.getLogger(__name__)


@dataclass
class Handled:
    scan_id: str
    bundle: Path
    station: str
    fresh: bool  # analysed now (False: an existing analysis republished)
    error: str = ""
    summary: dict[str, Any] | None = None


class AnalysisWatcher:
    """Watch ``root`` for complete bundles; analyse each once; publish each result summary.

    ``station`` is the key for a bundle no announcement named (copied in by hand); a bundle
    announced by a station is published under that station.
    """

    def __init__(self, root: str | Path, bus_config: BusConfig | zenoh.Config, *, station: str = "bench",
                 analyze: Callable[[Path], dict[str, Any]] | None = None) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise ConfigError(f"--watch {self.root}: not a directory")
        self.default_station = check_station(station)
        self._zcfg = make_zenoh_config(bus_config) if isinstance(bus_config, BusConfig) else bus_config
        self._analyze = analyze or _analyze_bundle
        self._session: zenoh.Session | None = None
        self._sub: Any = None
        self._publishers: dict[str, Any] = {}
        self._station_of: dict[str, str] = {}  # scan id → station that announced it
        self._done: dict[str, Handled] = {}  # scan id → what was done (this process)
        self._lock = threading.Lock()
        self.wake = threading.Event()
        self.announcements = 0

    # --- session --------------------------------------------------------------------------------
    def start(self) -> "AnalysisWatcher":
        init_zenoh_logging()
        self._session = zenoh.open(self._zcfg)
        self._sub = self._session.declare_subscriber(f"{KEY_ROOT}/*/bundle/ready", self._on_ready)
        return self

    def close(self) -> None:
        for pub in self._publishers.values():
            pub.undeclare()
        self._publishers.clear()
        if self._sub is not None:
            self._sub.undeclare()
            self._sub = None
        if self._session is not None:
            self._session.close()
            self._session = None

    def __enter__(self) -> "AnalysisWatcher":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    def _on_ready(self, sample: zenoh.Sample) -> None:  # zenoh thread: record and wake, nothing else
        try:
            msg = schemas.decode(TOPICS["bundle/ready"].schema, sample.payload.to_bytes())
            station = check_station(msg.station or str(sample.key_expr).split("/")[1])
        except (schemas.PayloadError, WoundscanError, IndexError) as e:
            log.warning("analysis watcher: bad announcement on %s: %s", sample.key_expr, e)
            return
        with self._lock:
            self._station_of[msg.scan_id] = station
            self.announcements += 1
        log.info("analysis watcher: %s announced %s (%s)", station, msg.scan_id, msg.bundle_path)
        self.wake.set()

    def _publisher(self, station: str):
        pub = self._publishers.get(station)
        if pub is None:
            assert self._session is not None, "start() first"
            spec = TOPICS["analysis/result"]
            pub = self._session.declare_publisher(topic_key(station, "analysis/result"), encoding=payload_encoding(spec.schema),
                                                  congestion_control=zenoh.CongestionControl.BLOCK, express=True)
            self._publishers[station] = pub
        return pub

    # --- work -----------------------------------------------------------------------------------
    def run_pending(self) -> list[Handled]:
        """One pass: every complete bundle not handled by this process yet. Returns what was done."""
        from woundscan.analysis.run import complete_bundles, existing_analysis, result_summary

        out = []
        for bundle in complete_bundles(self.root):
            scan_id = _scan_id(bundle)
            if scan_id is None or scan_id in self._done:
                continue
            with self._lock:
                station = self._station_of.get(scan_id, self.default_station)
            doc = existing_analysis(bundle)
            h = Handled(scan_id, bundle, station, fresh=doc is None)
            if doc is None:
                log.info("analysis watcher: analysing %s", bundle)
                try:
                    doc = self._analyze(bundle)
                except WoundscanError as e:
                    h.error = str(e)
                    log.warning("analysis watcher: %s: %s", bundle, e)
            if doc is not None:
                h.summary = result_summary(doc)
            self._publish(h)
            self._done[scan_id] = h
            out.append(h)
        return out

    def _publish(self, h: Handled) -> None:
        s = h.summary or {}
        msg = schemas.make_analysis_result(
            station=h.station, scan_id=h.scan_id, analysis_path=str((h.bundle / "analysis").resolve()),
            timestamp=time.time(), format_version=int(s.get("format_version") or 0), values=s.get("values"),
            uncertainty=s.get("uncertainty"), flags=s.get("flags") or (), error=h.error)
        self._publisher(h.station).put(msg.SerializeToString())

    def serve(self, stop: threading.Event, *, interval_s: float = 10.0,
              on_handled: Callable[[Handled], None] | None = None) -> None:
        while not stop.is_set():
            self.wake.clear()
            for h in self.run_pending():
                if on_handled is not None:
                    on_handled(h)
            # an announcement or the interval, whichever first; stop ends the wait too
            deadline = time.monotonic() + interval_s
            while not stop.is_set() and not self.wake.is_set() and time.monotonic() < deadline:
                self.wake.wait(0.2)


def _scan_id(bundle: Path) -> str | None:
    import json

    try:
        sid = json.loads((bundle / "manifest.json").read_text()).get("scan_id")
    except (OSError, ValueError):
        return None
    return str(sid) if sid else None


def _analyze_bundle(bundle: Path) -> dict[str, Any]:
    from woundscan.analysis.run import analyze

    return analyze(bundle).document


# --- the command ------------------------------------------------------------------------------

def register(sub) -> None:
    """Add ``--watch`` and its bus options to the ``analyze`` command (registered before this)."""
    from woundscan.acquisition.commands.monitor import add_tls_args

    p: argparse.ArgumentParser | None = sub.choices.get("analyze")
    if p is None:
        return
    g = p.add_argument_group("handoff service (--watch)")
    g.add_argument("--watch", type=Path, default=None, metavar="DIR",
                   help="analyse every complete bundle under DIR once, wake on woundscan/*/bundle/ready, publish "
                        "each result on woundscan/<station>/analysis/result; runs until interrupted")
    g.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="zenoh router or daemon to connect to (e.g. tcp/127.0.0.1:7447, tls/router:7447); repeatable")
    g.add_argument("--station", default="bench",
                   help="station key for bundles no announcement named (default bench)")
    g.add_argument("--interval", type=float, default=10.0, help="seconds between rescans of DIR (default 10)")
    g.add_argument("--once", action="store_true", help="one pass over DIR, then exit")
    add_tls_args(g)  # type: ignore[arg-type]
    single = p.get_default("func")

    def dispatch(args: argparse.Namespace) -> int:
        if args.watch is None:
            return single(args)
        if args.bundle is not None:
            raise ConfigError("give a bundle or --watch DIR, not both")
        return _run_watch(args)

    p.set_defaults(func=dispatch)


def _run_watch(args: argparse.Namespace) -> int:
    from woundscan.acquisition.commands.monitor import tls_from_args
    from woundscan.core.config import validate

    tls = tls_from_args(args, "monitor")
    cfg = validate(BusConfig, {"mode": "client" if args.connect else "peer", "connect": list(args.connect),
                               **({"tls": tls.model_dump()} if tls else {})}, "woundscan analyze --watch")
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())

    def say(h: Handled) -> None:
        what = "error: " + h.error if h.error else ("analysed" if h.fresh else "already analysed, republished")
        v = (h.summary or {}).get("values", {})
        fig = (f"; area {v['area_mm2']:.0f} mm², volume {v['volume_mm3']:.0f} mm³" if "area_mm2" in v
               and "volume_mm3" in v else "")
        print(f"{h.scan_id} [{h.station}]: {what}{fig}", flush=True)

    with AnalysisWatcher(args.watch, cfg, station=args.station) as w:
        if args.once:
            for h in w.run_pending():
                say(h)
            time.sleep(0.5)  # let the puts leave
        else:
            print(f"analyze --watch {args.watch}: waiting for complete bundles", file=sys.stderr, flush=True)
            w.serve(stop, interval_s=args.interval, on_handled=say)
    return 0
