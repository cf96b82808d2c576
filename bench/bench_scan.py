"""End-to-end scan wall time per phantom, and the daemon's event-loop lag during each scan.

Runs ``woundscan scan --sim`` (the real CLI: arm server process over gRPC, sensor render process,
NBV worker, Zenoh bus, MCAP recorder) once per phantom and reads its JSON summary. Baseline, measured
in the same run: the time the simulated devices alone account for (the arm's planned motion time
scaled by --time-scale, plus one simulated PhoXi acquisition per view), so the ratio says how much
the software adds on top of moving and scanning.

    .venv/bin/python -m bench.bench_scan [--scene seymour-stage3 ...] [--max-views 5] [--time-scale 1]

Loop lag targets (issue #5): p99 ≤ 5 ms. The product's timing limits are relaxed here (as in the
end-to-end tests) so a shared host's scheduling noise ends no scan in SAFE; the lag is still
measured as it is.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
RELAXED = (REPO / "bench.toml").read_text()  # the shared-host timing of `make sim`
ALL = ["seymour-stage3", "seymour-stage4", "seymour-dehisced", "vinnie-venous-large", "vinnie-venous-small",
       "vinnie-neuropathic"]


def run_one(scene: str, max_views: int, time_scale: float, tmp: Path) -> dict:
    cfg = tmp / "relaxed.toml"
    cfg.write_text(RELAXED)
    out = tmp / scene
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "woundscan.acquisition.cli", "scan", "--sim", "--config", str(cfg),
                        "--scene", scene, "--seed", "1", "--time-scale", str(time_scale), "--max-views",
                        str(max_views), "--out", str(out), "--json", str(out / "summary.json"), "--quiet"],
                       capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(REPO)}, cwd=REPO)
    wall = time.perf_counter() - t0
    if not (out / "summary.json").exists():
        return {"scene": scene, "error": (r.stderr or r.stdout)[-500:], "process_s": wall}
    s = json.loads((out / "summary.json").read_text())
    timings = s.get("timings_s", {})
    devices_s = timings.get("move", 0.0) + timings.get("acquire", 0.0)
    return {"scene": scene, "completed": s["completed"], "reason": s["reason"], "views": s["views"],
            "process_s": wall, "scan_s": s["wall_time_s"], "devices_s": devices_s,
            "lag_p50_ms": s["loop_lag"].get("p50_ms"), "lag_p99_ms": s["loop_lag"].get("p99_ms"),
            "lag_max_ms": s["loop_lag"].get("max_ms"),
            "coverage_1mm": s["metrics"].get("coverage@1mm")}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene", action="append", default=None, help="phantom(s); default: all six")
    ap.add_argument("--max-views", type=int, default=5)
    ap.add_argument("--time-scale", type=float, default=1.0)
    args = ap.parse_args(argv)
    scenes = args.scene or ALL
    print(f"{'scene':<22} {'views':>5} {'scan s':>8} {'devices s':>10} {'ratio':>6} {'lag p50':>8} "
          f"{'p99':>7} {'max ms':>8}  stop")
    with tempfile.TemporaryDirectory(prefix="bench-scan-") as d:
        for scene in scenes:
            r = run_one(scene, args.max_views, args.time_scale, Path(d))
            if "error" in r:
                print(f"{scene:<22} failed: {r['error']!r}")
                continue
            ratio = r["scan_s"] / r["devices_s"] if r["devices_s"] else float("nan")
            print(f"{scene:<22} {r['views']:>5} {r['scan_s']:>8.1f} {r['devices_s']:>10.1f} {ratio:>6.2f} "
                  f"{r['lag_p50_ms']:>8.2f} {r['lag_p99_ms']:>7.2f} {r['lag_max_ms']:>8.1f}  {r['reason']}",
                  flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
