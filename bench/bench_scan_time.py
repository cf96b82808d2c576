"""Scan time on the simulated bench (issue 18): the patient's hold time with today's motion planner
beside the former one (blanket joint-time scaling: speed_scale 0.5 x near_patient_scale 0.4 of the
hardware joint speeds) as the baseline, per phantom, at time scale 1. Never part of the tests.

    .venv/bin/python -m bench.bench_scan_time [--scene seymour-stage3 ...] [--out DIR]

Per phantom and run: patient hold (first to last capture), its stage breakdown, views, joint
travel, coverage@1 mm and RMS; then new / baseline ratios. Targets (issue 18): hold <= 45 s on
seymour-stage3 and every Vinnie phantom, <= 75 s on seymour-stage4, coverage and RMS no worse.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

PHANTOMS = ["seymour-stage3", "seymour-stage4", "seymour-dehisced", "vinnie-venous-large", "vinnie-venous-small",
            "vinnie-neuropathic"]
HARDWARE_V = [1.3963] * 4 + [1.2218] * 3
BASELINE = ["--set", f"motion.velocity_rad_s={json.dumps(HARDWARE_V)}", "--set", "motion.speed_scale=0.5",
            "--set", "motion.near_patient_scale=0.4"]


def _find(d, key):
    if isinstance(d, dict):
        if key in d:
            return d[key]
        for v in d.values():
            r = _find(v, key)
            if r is not None:
                return r
    return None


def run(scene: str, out: Path, extra: list[str], config: Path = Path("bench.toml")) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    cmd = [str(Path(sys.executable).with_name("woundscan")), "scan", "--sim", "--config", str(config), "--scene", scene,
           "--out", str(out), "-q", *extra]
    p = subprocess.run(cmd, capture_output=True, text=True)
    manifests = sorted(out.glob("*/manifest.json"))
    if not manifests:
        return {"error": (p.stdout + p.stderr)[-500:]}
    m = json.loads(manifests[-1].read_text())
    qs = [v["q_measured_rad"] for v in m["views"]]
    travel = sum(sum(abs(b - a) for a, b in zip(x, y)) for x, y in zip(qs, qs[1:]))
    hold = m.get("patient_hold") or {}
    return {"rc": p.returncode, "hold_s": hold.get("patient_hold_s"), "stages_s": hold.get("stages_s", {}),
            "views": len(m["views"]), "joint_travel_rad": travel, "coverage@1mm": _find(m, "coverage@1mm"),
            "rms_mm": _find(m, "accuracy_rms_mm"),
            "progress_estimate": (m["views"][-1].get("coverage") if m["views"] else None)}


def fmt(r: dict) -> str:
    if "error" in r:
        return "error: " + r["error"]
    st = ", ".join(f"{k} {v:.1f}" for k, v in r["stages_s"].items())
    cov = r["coverage@1mm"]
    return (f"hold {r['hold_s']:.1f} s ({st}); views {r['views']}; travel {r['joint_travel_rad']:.1f} rad; "
            f"coverage@1mm {100 * cov:.1f} % (estimate {100 * (r['progress_estimate'] or 0):.1f} %); "
            f"RMS {r['rms_mm']:.3f} mm" if cov is not None else f"hold {r['hold_s']}; {r}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", nargs="*", default=PHANTOMS)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--no-baseline", action="store_true", help="only today's settings (a quick look, no ratios)")
    ap.add_argument("--config", type=Path, default=Path("bench.toml"),
                    help="station config of every run, e.g. bench.toml with a [calibration] from `woundscan "
                         "calibrate --save`: the model's placement is then the calibration's, the same in both runs")
    a = ap.parse_args(argv)
    root = a.out or Path(tempfile.mkdtemp(prefix="bench_scan_time_"))
    for scene in a.scene:
        new = run(scene, root / scene / "new", [], a.config)
        if a.no_baseline:
            print(f"{scene}\n  new      {fmt(new)}")
            sys.stdout.flush()
            continue
        base = run(scene, root / scene / "baseline", BASELINE, a.config)
        print(f"{scene}\n  new      {fmt(new)}\n  baseline {fmt(base)}")
        if new.get("hold_s") and base.get("hold_s"):
            print(f"  ratio new/baseline: hold {new['hold_s'] / base['hold_s']:.2f}, "
                  f"travel {new['joint_travel_rad'] / max(base['joint_travel_rad'], 1e-9):.2f}")
        sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
