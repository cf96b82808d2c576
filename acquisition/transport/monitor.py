"""Remote monitor (``woundscan monitor --connect ENDPOINT``): every station it can see, live.

One zenoh session watches ``woundscan/*/alive`` (or the stations named with ``--station``, for a
monitor whose grant lists stations), and for every station that appears subscribes to its
telemetry on exact keys. The view per station: daemon state, view n, the scan's progress figure,
per-stage timings, faults and their reasons, data rate per topic, a log tail.

Progress (``woundscan.nbv.progress``, the status metric ``coverage_estimate``) is an estimate made
without any ground truth: the share of the wound's predicted surface that has a measured point
within 1 mm. On the simulated bench the truth is known, and the view puts it beside the figure so
its honesty can be seen: the status metric ``true_coverage`` while a scan runs if the daemon
publishes one, and the finished bundle's ``metrics["coverage@1mm"]`` (the fused cloud against the
phantom) when its manifest is readable from this machine.

Never slowing the daemon: every subscription is a ``zenoh.handlers.RingChannel``. Zenoh's receive
threads only push into the ring (newest kept, oldest dropped); nothing of ours runs on them, so a
stalled monitor cannot back-pressure the link. The rings are drained by one asyncio task here.
Together with the daemon's side (frames put with ``CongestionControl.DROP`` from worker threads,
``acquisition/transport/bus.py``) a monitor costs the daemon a serialisation it does anyway and a put.

Restarts: subscriptions are on exact keys and stay declared when a station goes away, so a
restarted daemon's telemetry flows into the same view (its liveliness token comes back too).
If the router restarts, the zenoh client reconnects on its own and re-declares everything.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import shutil
import sys
import textwrap
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import zenoh

from woundscan.acquisition.transport import schemas
from woundscan.acquisition.transport.bus import (
    KEY_ROOT, PATIENT_DATA_TOPICS, TOPICS, BusConfig, init_zenoh_logging, alive_key,
    check_station, make_zenoh_config, topic_key,
)
from woundscan.core.errors import WoundscanError

log = logging.getLogger(__name__)

# sink(station, topic, schema, payload, log_time_ns): e.g. the Foxglove bridge. Called on the
# monitor's event loop; it must not block (the bridge only hands the bytes to its Rust server).
Sink = Callable[[str, str, str, bytes, int], None]

_LEVELS = {1: "DEBUG", 2: "INFO", 3: "WARN", 4: "ERROR", 5: "FATAL"}
_RATE_WINDOW_S = 5.0
# woundscan.acquisition.station.scan.Stage's values in scan order (not imported: the scan pulls in the planner, which a
# monitor at a desk does not need); timings are shown in this order so a redrawn line does not reshuffle
_STAGE_ORDER = ("initial_capture", "detect", "locate", "initial_pose", "move", "acquire", "register", "plan",
                "finalize", "done")


def _stage_key(name: str) -> tuple[int, str]:
    return (_STAGE_ORDER.index(name) if name in _STAGE_ORDER else len(_STAGE_ORDER), name)


@dataclass
class TopicStats:
    received: int = 0
    bytes: int = 0
    last_time: float = 0.0
    window: deque = field(default_factory=deque)  # (monotonic time, bytes) of the last _RATE_WINDOW_S

    def add(self, now: float, n: int) -> None:
        self.received += 1
        self.bytes += n
        self.last_time = now
        self.window.append((now, n))
        self._trim(now)

    def _trim(self, now: float) -> None:
        while self.window and self.window[0][0] < now - _RATE_WINDOW_S:
            self.window.popleft()

    def rates(self, now: float) -> tuple[float, float]:
        """(messages/s, bytes/s) over the last few seconds."""
        self._trim(now)
        if not self.window:
            return 0.0, 0.0
        span = max(now - self.window[0][0], 1.0)
        return len(self.window) / span, sum(n for _, n in self.window) / span


@dataclass
class StationView:
    name: str
    alive: bool = False
    alive_changes: int = 0
    status: schemas.Status | None = None
    stage: str = ""
    stage_since: float = 0.0
    stage_observed_s: dict[str, float] = field(default_factory=dict)  # wall time seen per stage
    faults: deque = field(default_factory=lambda: deque(maxlen=20))  # (wall time, fault text)
    log: deque = field(default_factory=lambda: deque(maxlen=20))  # (wall time, level, logger, message)
    topics: dict[str, TopicStats] = field(default_factory=lambda: {t: TopicStats() for t in TOPICS})
    cloud_points: int = 0
    model_points: int = 0
    image: str = ""
    hypotheses: int = 0
    decode_errors: int = 0
    bundle: dict[str, Any] | None = None  # the latest bundle/ready
    measurement: dict[str, Any] | None = None  # the latest analysis/result

    def on_status(self, st: schemas.Status, now: float) -> None:
        self.status = st
        stage = st.message.split(":", 1)[0] if st.state == "scanning" and st.message else st.state
        if stage != self.stage:
            if self.stage and self.stage_since:
                self.stage_observed_s[self.stage] = self.stage_observed_s.get(self.stage, 0.0) + now - self.stage_since
            self.stage, self.stage_since = stage, now
        if st.fault and (not self.faults or self.faults[-1][1] != st.fault):
            self.faults.append((st.timestamp.seconds + st.timestamp.nanos * 1e-9, st.fault))

    def snapshot(self, now: float) -> dict[str, Any]:
        st = self.status
        metrics = dict(st.metrics) if st is not None else {}
        rates = {}
        for t, s in self.topics.items():
            hz, bps = s.rates(now)
            rates[t] = {"received": s.received, "hz": round(hz, 2), "bytes_per_s": round(bps, 1)}
        observed = dict(self.stage_observed_s)
        if self.stage and self.stage_since:
            observed[self.stage] = observed.get(self.stage, 0.0) + now - self.stage_since
        return {
            "station": self.name, "alive": self.alive, "alive_changes": self.alive_changes,
            "state": st.state if st else "", "scan_id": st.scan_id if st else "",
            "views_done": st.views_done if st else 0, "message": st.message if st else "",
            "fault": st.fault if st else "",
            "coverage_estimate": metrics.get("coverage_estimate"),  # the progress figure (truth-free)
            "true_coverage": metrics.get("true_coverage"),  # simulated bench only, when published
            "loop_lag_ms": metrics.get("loop_lag_ms"),
            # the time the daemon's scan measured per stage (status metrics stage_<name>_s: completed
            # stretches of each stage, summed), in scan order; the stage running now is not in it yet
            "stage_timings_s": dict(sorted(((k[len("stage_"):-len("_s")], v) for k, v in metrics.items()
                                            if k.startswith("stage_") and k.endswith("_s")),
                                           key=lambda kv: _stage_key(kv[0]))),
            # what this monitor saw: time between the status changes it received (from when it
            # connected, per poll of its rings, with the link's delays); shown only without measured ones
            "stage_observed_s": {k: round(v, 2) for k, v in sorted(observed.items(), key=lambda kv: _stage_key(kv[0]))},
            "faults": [{"time": t, "fault": f} for t, f in self.faults],
            "log": [{"time": t, "level": lv, "name": n, "message": m} for t, lv, n, m in self.log],
            "topics": rates, "cloud_points": self.cloud_points, "model_points": self.model_points,
            "image": self.image, "hypotheses": self.hypotheses, "decode_errors": self.decode_errors,
            "bundle": self.bundle, "measurement": self.measurement,
        }


class MonitorError(WoundscanError):
    pass


class Monitor:
    """The monitor's data side; ``woundscan monitor`` renders its ``snapshot()``.

    ``stations``: watch exactly these (needed when the site grants this monitor a station list,
    since a wildcard liveliness subscription is then denied); None = discover every station.
    ``images`` False: never subscribe to the patient-data topics at all.
    """

    def __init__(self, bus_config: BusConfig | zenoh.Config, *, stations: list[str] | None = None,
                 images: bool = True, sink: Sink | None = None, on_station: Callable[[str], None] | None = None,
                 poll_interval_s: float = 0.05,
                 frame_capacity: int = 2, state_capacity: int = 256) -> None:
        if isinstance(bus_config, BusConfig):
            # keep retrying the router instead of failing at start: the monitor may come up first
            settings = {"connect/exit_on_failure": False, **bus_config.zenoh_settings}
            self._zconfig = make_zenoh_config(bus_config.model_copy(update={"zenoh_settings": settings}))
        else:
            self._zconfig = bus_config
        self.fixed_stations = [check_station(s) for s in stations] if stations else None
        self.images = images
        self.sink = sink
        self.on_station = on_station  # called once per newly seen station (the bridge advertises it)
        self.poll_interval_s = poll_interval_s
        self.frame_capacity = frame_capacity
        self.state_capacity = state_capacity
        self.stations: dict[str, StationView] = {}
        self._subs: dict[str, list[tuple[str, Any]]] = {}
        self._alive_subs: list[Any] = []
        self._session: zenoh.Session | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._poll_task: asyncio.Task | None = None
        self._status_tasks: set[asyncio.Task] = set()
        self.started_at = 0.0

    # lifecycle -------------------------------------------------------------------------------
    async def start(self, timeout_s: float = 15.0) -> None:
        init_zenoh_logging()
        self._loop = asyncio.get_running_loop()
        try:
            self._session = await asyncio.wait_for(asyncio.to_thread(zenoh.open, self._zconfig), timeout_s)
        except (asyncio.TimeoutError, TimeoutError) as e:
            raise MonitorError(f"monitor: zenoh session did not open within {timeout_s:.3g} s") from e
        except Exception as e:
            raise MonitorError(f"monitor: cannot open zenoh session: {e}") from e
        self.started_at = time.monotonic()
        keys = [alive_key(s) for s in self.fixed_stations] if self.fixed_stations else [f"{KEY_ROOT}/*/alive"]
        for s in self.fixed_stations or []:
            self._ensure_station(s)
        for k in keys:
            self._alive_subs.append(self._session.liveliness().declare_subscriber(k, self._on_alive, history=True))
        self._poll_task = self._loop.create_task(self._poll(), name="monitor-poll")

    async def close(self) -> None:
        if self._poll_task is not None:
            self._poll_task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._poll_task
            self._poll_task = None
        for t in list(self._status_tasks):
            t.cancel()
        if self._status_tasks:
            await asyncio.gather(*self._status_tasks, return_exceptions=True)
        if self._session is None:
            return
        session, self._session = self._session, None
        subs = [s for lst in self._subs.values() for _, s in lst] + self._alive_subs
        self._subs.clear()
        self._alive_subs.clear()

        def _shutdown() -> None:
            for s in subs:
                with contextlib.suppress(Exception):
                    s.undeclare()
            session.close()

        await asyncio.to_thread(_shutdown)

    async def __aenter__(self) -> "Monitor":
        await self.start()
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    # discovery -------------------------------------------------------------------------------
    def _on_alive(self, sample: zenoh.Sample) -> None:  # zenoh thread: hand over, nothing else
        parts = str(sample.key_expr).split("/")
        if len(parts) != 3 or parts[0] != KEY_ROOT or parts[2] != "alive":
            return
        alive = sample.kind == zenoh.SampleKind.PUT
        with contextlib.suppress(RuntimeError):  # loop closed
            self._loop.call_soon_threadsafe(self._set_alive, parts[1], alive)

    def _set_alive(self, station: str, alive: bool) -> None:
        try:
            check_station(station)
        except WoundscanError:
            log.warning("monitor: ignoring liveliness of a key that is not a station name: %r", station)
            return
        view = self._ensure_station(station)
        if view.alive != alive:
            view.alive = alive
            view.alive_changes += 1
        if alive and self._session is not None:
            t = self._loop.create_task(self._query_status(station), name=f"monitor-status-{station}")
            self._status_tasks.add(t)
            t.add_done_callback(self._status_tasks.discard)

    def _ensure_station(self, station: str) -> StationView:
        view = self.stations.get(station)
        if view is not None:
            return view
        view = self.stations[station] = StationView(station)
        subs = []
        for topic, spec in TOPICS.items():
            if topic in PATIENT_DATA_TOPICS and not self.images:
                continue
            cap = self.frame_capacity if spec.kind == "frame" else self.state_capacity
            subs.append((topic, self._session.declare_subscriber(topic_key(station, topic),
                                                                 zenoh.handlers.RingChannel(cap))))
        self._subs[station] = subs
        if self.on_station is not None:
            try:
                self.on_station(station)
            except Exception:
                log.exception("monitor: on_station hook failed for %s", station)
        return view

    async def _query_status(self, station: str) -> None:
        """Fill the view at once from the status queryable (telemetry may be seconds apart)."""
        session = self._session
        if session is None:
            return

        def _get() -> bytes | None:
            for r in session.get(topic_key(station, "status"), timeout=2.0):
                if r.ok is not None:
                    return r.ok.payload.to_bytes()
            return None

        try:
            data = await asyncio.to_thread(_get)
        except Exception as e:  # the session closing under us, a denied query: only a head start lost
            log.debug("monitor: status query of %s failed: %s", station, e)
            return
        if data is not None and station in self.stations and self.stations[station].status is None:
            self._handle(station, "status", data, time.monotonic())

    # reading ----------------------------------------------------------------------------------
    async def _poll(self) -> None:
        while True:
            await asyncio.sleep(self.poll_interval_s)
            now = time.monotonic()
            for station, subs in list(self._subs.items()):
                for topic, sub in subs:
                    for _ in range(self.state_capacity):  # bounded: one burst never starves the others
                        sample = sub.handler.try_recv()
                        if sample is None:
                            break
                        self._handle(station, topic, sample.payload.to_bytes(), now,
                                     sample.timestamp)

    def _handle(self, station: str, topic: str, data: bytes, now: float, ts=None) -> None:
        view = self.stations[station]
        spec = TOPICS[topic]
        view.topics[topic].add(now, len(data))
        try:
            if topic == "status":
                view.on_status(schemas.decode(spec.schema, data), now)
            elif topic == "log":
                m = schemas.decode(spec.schema, data)
                view.log.append((m.timestamp.seconds + m.timestamp.nanos * 1e-9, _LEVELS.get(m.level, str(m.level)),
                                 m.name, m.message))
            elif topic in ("scanner/cloud", "model"):
                m = schemas.decode(spec.schema, data)
                n = len(m.data) // m.point_stride if m.point_stride else 0
                if topic == "model":
                    view.model_points = n
                else:
                    view.cloud_points = n
            elif topic == "camera/color":
                m = schemas.decode(spec.schema, data)
                view.image = f"{m.format} {len(m.data)} B"
            elif topic == "nbv/hypotheses":
                m = schemas.decode(spec.schema, data)
                view.hypotheses = sum(1 for e in m.entities if e.cubes)
            elif topic == "bundle/ready":
                m = schemas.decode(spec.schema, data)
                view.bundle = {"time": schemas.from_timestamp(m.timestamp), "scan_id": m.scan_id,
                               "bundle_path": m.bundle_path, "format_version": m.format_version,
                               "termination_reason": m.termination_reason, "views": m.views,
                               **bundle_progress(m.bundle_path)}
            elif topic == "analysis/result":
                m = schemas.decode(spec.schema, data)
                view.measurement = {"time": schemas.from_timestamp(m.timestamp), "scan_id": m.scan_id,
                                    "values": dict(m.values), "uncertainty": dict(m.uncertainty),
                                    "flags": list(m.flags), "error": m.error, "analysis_path": m.analysis_path}
        except schemas.PayloadError as e:
            view.decode_errors += 1
            log.warning("monitor: %s/%s: %s", station, topic, e)
            return
        if self.sink is not None:
            log_time = int(time.time() * 1e9)
            if ts is not None:
                with contextlib.suppress(Exception):
                    log_time = int(ts.get_time().timestamp() * 1e9)
            try:
                self.sink(station, topic, spec.schema, data, log_time)
            except Exception:  # a broken sink must not stop the view
                log.exception("monitor: sink failed for %s/%s", station, topic)

    def snapshot(self) -> dict[str, Any]:
        now = time.monotonic()
        return {"time": time.time(), "stations": {n: v.snapshot(now) for n, v in sorted(self.stations.items())}}


# --- terminal view ---------------------------------------------------------------------------

def _fmt_rate(bps: float) -> str:
    for unit, div in (("MB/s", 1e6), ("kB/s", 1e3)):
        if bps >= div:
            return f"{bps / div:.1f} {unit}"
    return f"{bps:.0f} B/s"


def _clock(t: float) -> str:
    return time.strftime('%H:%M:%S', time.localtime(t))


def _wrap(text: str, width: int, *, max_lines: int | None = None) -> list[str]:
    """``text`` (indented by the caller) as lines of at most ``width`` characters, continuations
    indented under it: a fault's reason is read in full, not cut at the terminal's edge. Newlines
    in the text (a multi-line fault message) become spaces so they cannot break the layout."""
    indent = " " * (len(text) - len(text.lstrip()) + 2)
    return textwrap.wrap(text, max(width, len(indent) + 8), subsequent_indent=indent, break_on_hyphens=False,
                         max_lines=max_lines, placeholder=" …") or [""]


def _pack(prefix: str, items: list[str], width: int, sep: str = "  ") -> list[str]:
    """``prefix`` then ``items`` joined by ``sep``, starting an indented line before an item that
    would cross ``width``: one topic's rate or one stage's time is never split over two lines."""
    lines, cur, indent = [], prefix, " " * len(prefix)
    for i, it in enumerate(items):
        if i == 0:
            cur = prefix + it
        elif len(cur) + len(sep) + len(it) > width:
            lines.append(cur.rstrip() if sep.strip() == "" else cur + sep.rstrip())
            cur = indent + it
        else:
            cur += sep + it
    lines.append(cur)
    return lines


PROGRESS_LEGEND = ("progress: estimated share of the wound's surface measured (a measured point within 1 mm), "
                   "computed without ground truth; true: the simulated bench's coverage@1mm against the phantom")


def bundle_progress(bundle_path: str) -> dict[str, Any]:
    """The finished scan's last progress figure and, from the simulated bench, its true coverage@1 mm —
    read from the bundle's manifest when this machine can read it (a monitor elsewhere gets nothing)."""
    from pathlib import Path

    try:
        m = json.loads((Path(bundle_path) / "manifest.json").read_text())
    except (OSError, ValueError, TypeError):
        return {}
    views = m.get("views") or []
    prog = views[-1].get("coverage") if views else None
    out: dict[str, Any] = {"progress": prog if isinstance(prog, (int, float)) else None}
    true = (m.get("metrics") or {}).get("coverage@1mm") if "sim" in m else None
    out["true_coverage"] = true if isinstance(true, (int, float)) else None
    return out


def _pct(x: Any) -> str:
    return f"{x:.0%}" if isinstance(x, (int, float)) else "-"


def measurement_line(m: dict[str, Any]) -> str:
    """``measured 20261225T…: area 2302 mm² ± 25, volume …`` (the latest analysis/result)."""
    from woundscan.analysis.report import fmt_number

    head = f"measured {m['scan_id']} {_clock(m['time'])}: "
    if m.get("error"):
        return head + f"analysis failed: {m['error']}"
    v, u = m.get("values") or {}, m.get("uncertainty") or {}
    parts = [f"{name} {fmt_number(v[k], unit, uncertainty=u.get(k))}" for k, name, unit in (
        ("area_mm2", "area", "mm²"), ("perimeter_mm", "perimeter", "mm"), ("volume_mm3", "volume", "mm³"),
        ("max_depth_mm", "max depth", "mm")) if k in v]
    flags = m.get("flags") or []
    return head + ", ".join(parts) + (f"  FLAGS: {', '.join(flags)}" if flags else "")


def render(snapshot: dict[str, Any], *, width: int = 110) -> str:
    """The terminal view: stations side by side is too wide for a terminal, so one block each.
    Every line fits ``width``: long ones wrap (faults, rates, timings) or end in "…" (the stage
    message, log lines)."""
    lines = [f"woundscan monitor  {_clock(snapshot['time'])}  stations: {len(snapshot['stations'])}"]
    if not snapshot["stations"]:
        lines.append("  (no station seen yet: waiting for woundscan/*/alive)")
    for name, s in snapshot["stations"].items():
        cov = _pct(s["coverage_estimate"])
        if s.get("true_coverage") is not None:  # simulated bench: the truth beside the estimate
            cov += f" (true {_pct(s['true_coverage'])})"
        lag = f"{s['loop_lag_ms']:.1f} ms" if s["loop_lag_ms"] is not None else "-"
        lines.append("")
        lines += _wrap(f"[{name}] {'ALIVE' if s['alive'] else 'GONE '}  state {s['state'] or '?':<9} "
                       f"view {s['views_done']:<3} progress {cov:<5} loop lag {lag}  scan {s['scan_id'] or '-'}", width)
        if s["message"]:
            lines += _wrap(f"  stage: {s['message']}", width, max_lines=1)
        if s["stage_timings_s"]:
            lines += _pack("  timings (measured): ", [f"{k} {v:.1f}s" for k, v in s["stage_timings_s"].items()], width)
        elif s["stage_observed_s"]:
            lines += _pack("  timings (observed): ", [f"{k} {v:.1f}s" for k, v in s["stage_observed_s"].items()], width)
        for f in list(s["faults"])[-3:]:
            lines += _wrap(f"  FAULT {_clock(f['time'])} {f['fault']}", width, max_lines=6)
        rates = [f"{t} {r['hz']:.1f}/s {_fmt_rate(r['bytes_per_s'])}" for t, r in s["topics"].items() if r["received"]]
        lines += _pack("  data: ", rates or ["nothing received"], width, sep=", ")
        if s["cloud_points"] or s["model_points"] or s["image"]:
            lines += _wrap(f"  last cloud {s['cloud_points']} pts, model {s['model_points']} pts, image "
                           f"{s['image'] or '-'}, hypotheses {s['hypotheses']}", width)
        if s.get("bundle"):
            b = s["bundle"]
            figs = ""
            if b.get("progress") is not None:
                figs = f"; progress {_pct(b['progress'])}" + (
                    f", true coverage@1mm {_pct(b['true_coverage'])} (simulated bench)"
                    if b.get("true_coverage") is not None else "")
            lines += _wrap(f"  bundle {b['scan_id']} complete {_clock(b['time'])} ({b['views']} views, "
                           f"{b['termination_reason'] or '-'}){figs}", width, max_lines=2)
        if s.get("measurement"):
            lines += _wrap("  " + measurement_line(s["measurement"]), width, max_lines=3)
        for e in s["log"][-5:]:
            lines += _wrap(f"  {_clock(e['time'])} {e['level']:<5} {e['message']}", width, max_lines=1)
    if any(s["coverage_estimate"] is not None or (s.get("bundle") or {}).get("progress") is not None
           for s in snapshot["stations"].values()):
        lines += ["", *_wrap(PROGRESS_LEGEND, width)]
    # the guarantee, whatever a width too narrow for an indent did above
    return "\n".join(line[:width] for line in lines)


async def run_monitor(monitor: Monitor, *, refresh_s: float = 0.5, json_lines: bool = False,
                      duration_s: float | None = None, out=sys.stdout, stop: asyncio.Event | None = None) -> None:
    """Render until ``stop`` is set (or ``duration_s`` passes): a redrawn screen on a terminal,
    otherwise one JSON snapshot per line (``json_lines``) or plain text blocks."""
    stop = stop or asyncio.Event()
    deadline = None if duration_s is None else time.monotonic() + duration_s
    tty = out.isatty() and not json_lines
    while not stop.is_set():
        snap = monitor.snapshot()
        if json_lines:
            out.write(json.dumps(snap) + "\n")
        elif tty:
            # the terminal's own width, read each redraw (a resized window reflows at once)
            out.write("\033[H\033[2J" + render(snap, width=shutil.get_terminal_size().columns) + "\n")
        else:
            out.write(render(snap) + "\n\n")
        out.flush()
        if deadline is not None and time.monotonic() >= deadline:
            return
        with contextlib.suppress(asyncio.TimeoutError, TimeoutError):
            await asyncio.wait_for(stop.wait(), refresh_s)


__all__ = ["Monitor", "MonitorError", "StationView", "render", "run_monitor"]
