"""The daemon's event-loop lag during a scan: one revision against another, in the same run.

Each revision is exported with ``git archive`` into its own directory (so uncommitted edits in the
working tree, and whatever else changes in it meanwhile, touch neither side) and runs
``woundscan scan --sim --config bench.toml`` from there — the command the loop-lag figures of the
README and the commits are quoted for. The summary JSON of every scan carries ``loop_lag``
(``LoopLagMonitor``: a 5 ms sleeper on the daemon's loop; p50 / p99 / max of how late it woke).
The runs alternate (before, after, after, before, …) so host drift favours neither side; the
1-minute load average is printed with each run, because on a shared host it moves the figures
more than most changes do. Reported: every run, then the median of each statistic per side and
the ratio after / before.

    .venv/bin/python -m bench.bench_loop_lag [--before REV] [--after REV] [--rounds 3] [--max-views 3]
        [--paths FILE ...]

``--paths``: the baseline is the *after* revision with only these files as of ``--before`` — one
change measured alone when others' commits landed in between.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def export(rev: str, dest: Path, paths: list[str] | None = None) -> Path:
    dest.mkdir(parents=True, exist_ok=True)
    archive = subprocess.run(["git", "-C", str(REPO), "archive", "--format=tar", rev, *(paths or [])], check=True,
                             capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(dest)], input=archive, check=True)
    return dest


def run_scan(tree: Path, out: Path, args) -> dict:
    cmd = [sys.executable, "-m", "woundscan.acquisition.cli", "scan", "--sim", "--config", str(tree / "bench.toml"),
           "--scene", args.scene, "--seed", str(args.seed), "--max-views", str(args.max_views),
           "--time-scale", str(args.time_scale), "--out", str(out.parent / "scans"), "--quiet", "--json", str(out),
           # the watchdog counts sim seconds: bench.toml's 0.5 s of wall time at any scale (else refused above 1)
           "--set", f"sim.arm_server.watchdog_timeout_s={min(2.0, 0.5 * args.time_scale)}"]
    if args.stall_traces:
        cmd += ["--set", f"diagnostics.stall_trace_file={out.with_suffix('.stalls.txt')}"]
    # the tree's own code first: the venv's editable install points at the working tree
    env = {**os.environ, "PYTHONPATH": str(tree)}
    log = out.with_suffix(".log")
    with open(log, "wb") as f:
        p = subprocess.run(cmd, cwd=tree, env=env, stdout=f, stderr=subprocess.STDOUT, timeout=args.scan_timeout)
    if not out.exists():
        raise SystemExit(f"scan in {tree.name} failed ({p.returncode}):\n{log.read_text()[-2000:]}")
    return json.loads(out.read_text())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--before", default="HEAD~1", help="git revision of the baseline")
    ap.add_argument("--after", default="HEAD", help="git revision to compare")
    ap.add_argument("--rounds", type=int, default=3, help="each round runs both sides once")
    ap.add_argument("--max-views", type=int, default=3)
    ap.add_argument("--time-scale", type=float, default=2.0)
    ap.add_argument("--scene", default="seymour-stage3")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--scan-timeout", type=float, default=900.0)
    ap.add_argument("--stall-traces", action="store_true", help="write each run's stall traces beside its JSON")
    ap.add_argument("--keep", type=Path, default=None, help="keep trees, logs and traces in this directory")
    ap.add_argument("--paths", nargs="+", default=None, help="baseline = after, with only these files from before")
    args = ap.parse_args(argv)

    tmp = tempfile.TemporaryDirectory(prefix="bench-loop-lag-") if args.keep is None else None
    d = Path(tmp.name) if tmp is not None else args.keep
    try:
        if args.paths:
            trees = {"before": export(args.before, export(args.after, d / "before"), args.paths),
                     "after": export(args.after, d / "after")}
        else:
            trees = {"before": export(args.before, d / "before"), "after": export(args.after, d / "after")}
        for side, rev in (("before", args.before), ("after", args.after)):
            sha = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", rev], check=True,
                                 capture_output=True, text=True).stdout.strip()
            print(f"{side:<6}: {rev} ({sha})", flush=True)
        rows: dict[str, list[dict]] = {"before": [], "after": []}
        for r in range(args.rounds):
            for side in (("before", "after") if r % 2 == 0 else ("after", "before")):
                load0 = os.getloadavg()[0]
                t0 = time.monotonic()
                o = run_scan(trees[side], d / f"r{r}-{side}.json", args)
                lag = o["loop_lag"]
                rows[side].append(lag)
                print(f"round {r} {side:<6}: {o['views']} views, completed={o['completed']}, "
                      f"{time.monotonic() - t0:.0f} s; loop lag p50 {lag['p50_ms']:.2f} ms, p99 {lag['p99_ms']:.2f} ms, "
                      f"max {lag['max_ms']:.1f} ms ({lag['samples']} samples); load average {load0:.2f} -> "
                      f"{os.getloadavg()[0]:.2f}", flush=True)
        for stat in ("p50_ms", "p99_ms", "max_ms"):
            b = statistics.median(x[stat] for x in rows["before"])
            a = statistics.median(x[stat] for x in rows["after"])
            print(f"{stat[:-3]:>4} (median of {args.rounds}): before {b:7.2f} ms, after {a:7.2f} ms, "
                  f"ratio after/before {a / b:5.2f}")
    finally:
        if tmp is not None:
            tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
