"""``woundscan scan`` (one full scan) and ``woundscan daemon`` (long-running, commands over Zenoh).

With no hardware config, both run on the simulated bench: the arm server starts as its own
process, the sensor simulators look at a phantom (``--scene``), and the summary reports coverage
and accuracy against the phantom's ground truth.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import math
import signal
import sys
from pathlib import Path
from typing import Any

import numpy as np

from woundscan.core.errors import ConfigError
from woundscan.drivers.priority import raise_priority, set_realtime

log = logging.getLogger(__name__)


def config_overrides(args: argparse.Namespace) -> dict[str, Any]:
    o: dict[str, Any] = {}
    if getattr(args, "sim", False):
        o["mode"] = "sim"
    if args.scene is not None:
        o["sim.scene"] = args.scene
    if args.seed is not None:
        o["sim.seed"] = args.seed
    if args.time_scale is not None:
        o["sim.time_scale"] = args.time_scale
    if args.out is not None:
        o["station.out_dir"] = str(args.out)
    if getattr(args, "full_resolution", False):
        o["sim.half_resolution"] = False
    if getattr(args, "max_views", None) is not None:
        o["planner.max_views"] = args.max_views
    if getattr(args, "zenoh_listen", None):
        o["bus.listen"] = list(args.zenoh_listen)
    if getattr(args, "zenoh_connect", None):
        o["bus.connect"] = list(args.zenoh_connect)
    for item in getattr(args, "set", None) or []:
        key, sep, raw = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"--set {item!r}: expected SECTION.KEY=VALUE, e.g. supervisor.max_loop_lag_s=0.1")
        try:
            value: Any = json.loads(raw)  # numbers, booleans, lists, quoted strings
        except ValueError:
            value = raw  # a bare word is a string
        o[key.strip()] = value
    if getattr(args, "station", None):
        o["station.name"] = args.station
        o["bus.station"] = args.station
    return o


def check_scene_arg(scene: str | None) -> None:
    if scene is None:
        return
    looks_like_path = scene.endswith(".ply") or "/" in scene
    if looks_like_path and not Path(scene).exists():
        raise ConfigError(f"--scene {scene}: scene file does not exist")


class ProgressDisplay:
    """One line per stage change; on a terminal the line is rewritten in place with the elapsed time."""

    def __init__(self, stream=sys.stderr, quiet: bool = False) -> None:
        self.stream = stream
        self.tty = stream.isatty()
        self.quiet = quiet
        self._last = None

    def __call__(self, p) -> None:
        if self.quiet:
            return
        # progress, truth-free: 1 - predicted missing wound area / predicted wound area (woundscan.nbv.progress)
        cov = f"  progress {p.coverage_estimate:.0%}" if p.coverage_estimate is not None else ""
        line = f"[{p.elapsed_s:6.1f} s] view {p.view:2d}  {p.stage.value:<15s} {p.message}{cov}"
        key = (p.stage, p.view, p.message)
        if key == self._last:
            return
        self._last = key
        if self.tty:
            self.stream.write("\r\033[K" + line[:160])
            if p.stage.value in ("done",):
                self.stream.write("\n")
        else:
            self.stream.write(line + "\n")
        self.stream.flush()


def format_summary(outcome, metrics: dict[str, Any], sim: bool) -> str:
    lines = [
        f"scan {outcome.scan_id}: {'COMPLETED' if outcome.completed else 'NOT COMPLETED'} ({outcome.reason})",
        f"  views: {len(outcome.views)} accepted, {outcome.rejected_views} rejected; fused points: "
        f"{outcome.fused_points}; joint travel {outcome.joint_travel_rad:.2f} rad",
        f"  time: {outcome.wall_time_s:.1f} s; planning per iteration: "
        + (f"mean {np.mean(outcome.planning_s):.2f} s, max {np.max(outcome.planning_s):.2f} s"
           if outcome.planning_s else "-"),
        f"  event-loop lag: p99 {outcome.loop_lag.get('p99_ms', math.nan):.1f} ms, "
        f"max {outcome.loop_lag.get('max_ms', math.nan):.1f} ms",
    ]
    hold = getattr(outcome, "patient_hold", None) or {}
    if hold.get("patient_hold_s") is not None:
        stages = ", ".join(f"{k} {v:.1f}" for k, v in hold["stages_s"].items())
        lines.append(f"  patient hold (first to last capture): {hold['patient_hold_s']:.1f} s ({stages} s)")
    if outcome.fault:
        lines.append(f"  fault: {outcome.fault}")
    per_view = [getattr(v, "progress", None) for v in outcome.views]
    known = [x for x in per_view if x is not None]
    est = known[-1] if known else None
    if est is not None:  # "-": no wound label in the model yet after that view
        lines.append(f"  progress: {est:.1%} — estimated share of the wound's surface measured (a measured point "
                     f"within 1 mm), without ground truth; after each view: "
                     + ", ".join("-" if x is None else f"{100 * x:.0f}" for x in per_view) + " %")
    if sim and metrics:
        lines.append(f"  true coverage of the wound surface (simulated bench): {metrics['coverage@0.5mm']:.1%} @0.5 mm, "
                     f"{metrics['coverage@1mm']:.1%} @1 mm, {metrics['coverage@2mm']:.1%} @2 mm"
                     + (f" (progress {est:.1%})" if est is not None else ""))
        lines.append(f"  accuracy: mean {metrics['accuracy_mean_mm']:.3f} mm, RMS {metrics['accuracy_rms_mm']:.3f} mm, "
                     f"p95 {metrics['accuracy_p95_mm']:.3f} mm")
    lines.append(f"  bundle: {outcome.bundle_dir}")
    return "\n".join(lines)


async def with_station(cfg, body, *, workdir: Path | None = None, quiet: bool = False):
    """Bring up the station (sim bench or hardware), run ``body(daemon, bench)``, tear everything down."""
    from woundscan.acquisition.transport.bus import Bus
    from woundscan.acquisition.station.daemon import Daemon, DeviceSet

    bench = None
    if cfg.mode == "sim":
        if not cfg.arm.address:
            from woundscan.acquisition.simbench.timing import check_time_scale

            check_time_scale(cfg)  # before anything starts: one line naming the numbers
        from woundscan.acquisition.simbench.bench import SimBench, default_workdir

        bench = SimBench(cfg, workdir or default_workdir())
        try:
            devs = await bench.start()
        except BaseException:
            await bench.close()
            raise
        deviceset = DeviceSet(devs.arm_address, devs.scanner, devs.camera, devs.estop_config, devs.calibration)
        scene = devs.scene
        sim_info = {"scene": scene.name, "source": scene.source, "seed": cfg.sim.seed,
                    # the phantom's complete truth (bundle format 2), for reporting the analysis' errors
                    "ground_truth": {k: v for k, v in scene.ground_truth.items() if k != "rim_base"},
                    "injected_errors": cfg.sim.errors.model_dump(mode="json"), "time_scale": cfg.sim.time_scale}
    else:
        from woundscan.acquisition.station.hardware import hardware_devices

        deviceset = await hardware_devices(cfg)
        sim_info = None
    bus = Bus.from_config(cfg.bus.model_copy(update={"station": cfg.station.name}))
    daemon = Daemon(cfg, deviceset, bus=bus, sim_info=sim_info)
    truth_ready: asyncio.Future | None = None
    try:
        await daemon.start()
        if bench is not None:
            # the phantom's ground truth is set up in the worker while the scan captures and detects
            # the wound (the worker takes calls in order); only the end-of-scan evaluation waits for it
            truth_ready = asyncio.ensure_future(daemon.compute.setup_evaluator(scene))

            async def evaluate(points, voi):
                await truth_ready
                return await daemon.compute.evaluate(points, voi)

            daemon.evaluate = evaluate
        return await body(daemon, bench)
    finally:
        if truth_ready is not None and not truth_ready.done():
            truth_ready.cancel()
        if truth_ready is not None:
            await asyncio.gather(truth_ready, return_exceptions=True)
        await daemon.close()
        if bench is not None:
            await bench.close()


def run_scan(args: argparse.Namespace) -> int:
    from woundscan.acquisition.settings import load_config

    check_scene_arg(args.scene)
    cfg = load_config(args.config, config_overrides(args))
    raise_priority(cfg.station.nice, "woundscan scan", quiet=cfg.mode == "sim")
    set_realtime(cfg.station.realtime_priority, "woundscan scan")
    display = ProgressDisplay(quiet=args.quiet)

    async def body(daemon, bench):
        daemon.add_progress_listener(display)
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, lambda s=sig: daemon.abort(f"signal {signal.Signals(s).name}"))
        try:
            from woundscan.acquisition.station.scan import ScanRequest

            # --max-views also sets planner.max_views (the config snapshot); this names who set it
            return await daemon.scan(ScanRequest(max_views=args.max_views, source="woundscan scan --max-views"))
        finally:
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.remove_signal_handler(sig)

    outcome = asyncio.run(with_station(cfg, body, quiet=args.quiet))
    print(format_summary(outcome, outcome.metrics, cfg.mode == "sim"))
    if args.json:
        Path(args.json).write_text(json.dumps(outcome_dict(outcome), indent=2))
    return 0 if outcome.completed else 1


def outcome_dict(o) -> dict[str, Any]:
    return {"scan_id": o.scan_id, "bundle_dir": str(o.bundle_dir), "reason": o.reason, "completed": o.completed,
            "fault": o.fault, "views": len(o.views), "rejected_views": o.rejected_views,
            "fused_points": o.fused_points, "wall_time_s": o.wall_time_s, "planning_s": o.planning_s,
            "joint_travel_rad": o.joint_travel_rad, "loop_lag": o.loop_lag, "metrics": o.metrics,
            "timings_s": o.timings_s, "recorded": o.recorded, "published": o.published,
            "patient_hold": getattr(o, "patient_hold", None)}


def run_daemon(args: argparse.Namespace) -> int:
    from woundscan.acquisition.settings import load_config

    check_scene_arg(args.scene)
    cfg = load_config(args.config, config_overrides(args))
    raise_priority(cfg.station.nice, "woundscan daemon", quiet=cfg.mode == "sim")
    set_realtime(cfg.station.realtime_priority, "woundscan daemon")

    async def body(daemon, bench):
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        daemon.add_progress_listener(ProgressDisplay(quiet=args.quiet))
        arm_pid = bench.server.pid if bench is not None and bench.server is not None else ""
        print(f"DAEMON READY station={cfg.station.name} state={daemon.state.value} "
              f"arm_address={daemon.devices.arm_address} arm_server_pid={arm_pid}", flush=True)
        await stop.wait()
        daemon.abort("daemon stopping (signal)")
        return 0

    return asyncio.run(with_station(cfg, body))


def add_common_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path, default=None, help="station TOML (default: the simulated bench)")
    p.add_argument("--sim", action="store_true", help="use the simulated bench (default without --config)")
    p.add_argument("--scene", default=None, help="built-in phantom name or a scene .ply (see `woundscan sim phantoms`)")
    p.add_argument("--seed", type=int, default=None, help="simulated bench RNG seed")
    p.add_argument("--time-scale", type=float, default=None, help="simulated seconds per wall second")
    p.add_argument("--out", type=Path, default=None, help="output directory for scan bundles")
    p.add_argument("--station", default=None, help="station name (Zenoh keys; never a patient identifier)")
    p.add_argument("--zenoh-listen", action="append", help="Zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--zenoh-connect", action="append", help="Zenoh endpoint (router) to connect to")
    p.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE",
                   help="override one config value (JSON value or a bare string); repeatable")
    p.add_argument("-q", "--quiet", action="store_true", help="no live progress display")


def register(subparsers) -> None:
    p = subparsers.add_parser("scan", help="run one full scan and write its bundle (simulated bench by default)")
    add_common_args(p)
    p.add_argument("--max-views", type=int, default=None, help="view budget")
    p.add_argument("--full-resolution", action="store_true", help="simulated PhoXi at 2064×1544")
    p.add_argument("--json", type=Path, default=None, help="also write the summary as JSON")
    p.set_defaults(func=run_scan)
    d = subparsers.add_parser("daemon", help="run the station daemon (commands over Zenoh)")
    add_common_args(d)
    d.set_defaults(func=run_daemon)
