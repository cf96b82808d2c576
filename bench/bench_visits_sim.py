"""Issue 20 bench case on the full simulator: a healing seymour-stage4 scanned twice with
`woundscan scan --sim`, the patient moved between the visits (``--yaw-deg`` about the vertical through
the wound, ``--shift-m`` along the base x), then `woundscan compare`. Unlike bench/bench_visits.py
(bundles ray-cast straight from the meshes) each bundle here is what the scanner, the registration
and the fusion made of the phantom. Prints the skin registration's error against the true move, the
measured against the true changes, and the depth-change map's error. Not a speed benchmark. Run:
``.venv/bin/python -m bench.bench_visits_sim [--out DIR] [--time-scale 1]``."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def scan(scene_ply: Path, out: Path, time_scale: float, seed: int) -> Path:
    cmd = [sys.executable, "-m", "woundscan.acquisition.cli", "scan", "--sim", "--config", str(REPO / "bench.toml"),
           "--scene", str(scene_ply), "--seed", str(seed), "--time-scale", str(time_scale), "--out", str(out),
           "--quiet", "--json", str(out / "summary.json")]
    t0 = time.perf_counter()
    p = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    if p.returncode != 0:
        raise SystemExit(f"scan of {scene_ply.name} failed ({p.returncode}):\n{p.stdout}\n{p.stderr[-3000:]}")
    s = json.loads((out / "summary.json").read_text())
    hold = json.loads((Path(s["bundle_dir"]) / "manifest.json").read_text())["patient_hold"]["patient_hold_s"]
    print(f"scan {scene_ply.stem}: {s['views']} views, {s['reason']}, patient hold {hold} s "
          f"({time.perf_counter() - t0:.0f} s wall)")
    return Path(s["bundle_dir"])


def placement_error(data, scene) -> np.ndarray:
    """T_true_measured: the rigid move that puts a bundle's skin points (m) onto its phantom's mesh
    (Open3D point-to-plane ICP from the identity; the points' error is what the station's placement left)."""
    import open3d as o3d

    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(data.points[data.wound_label == 0]))
    mesh = scene.to_o3d("base")
    dst = mesh.sample_points_uniformly(400_000)
    dst.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.003, max_nn=30))
    r = o3d.pipelines.registration.registration_icp(
        src, dst, 0.003, np.eye(4), o3d.pipelines.registration.TransformationEstimationPointToPlane(),
        o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=60))
    return np.asarray(r.transformation)


def _size(T: np.ndarray) -> str:
    ang = np.degrees(np.arccos(np.clip((np.trace(T[:3, :3]) - 1) / 2, -1, 1)))
    return f"{np.linalg.norm(T[:3, 3]) * 1e3:.2f} mm / {ang:.3f}°"


def main(argv: list[str] | None = None) -> int:
    from woundscan.analysis.compare import compare, write_comparison
    from woundscan.mocks import phantoms
    from woundscan.mocks.phantoms.healing import HEALING_VARIANTS, build_healed_phantom
    from woundscan.mocks.phantoms.visits import placed_scene, placement, true_height_map
    from woundscan.mocks.scene import save_scene

    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=None)
    ap.add_argument("--phantom", default="seymour-stage4")
    ap.add_argument("--yaw-deg", type=float, default=15.0)
    ap.add_argument("--shift-m", type=float, default=0.05)
    ap.add_argument("--time-scale", type=float, default=1.0)  # bench.toml sustains at most 1
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--bundles", nargs=2, metavar=("OLD", "NEW"), help="compare these bench bundles (no scans)")
    a = ap.parse_args(argv)
    root = Path(a.out or tempfile.mkdtemp(prefix="woundscan-visits-sim-"))
    root.mkdir(parents=True, exist_ok=True)
    old = phantoms.build_phantom(a.phantom)
    c = np.asarray(old.ground_truth["wound_center_base"], dtype=np.float64)
    moved = placement(a.yaw_deg, [a.shift_m, 0.0, 0.0], c)
    size, depth, _ = HEALING_VARIANTS["smaller"]
    healed = placed_scene(build_healed_phantom(a.phantom, size=size, depth=depth), moved)
    bundles = {}
    for tag, s in (("old", old), ("healed", healed)):
        if a.bundles:
            bundles[tag] = Path(a.bundles[0 if tag == "old" else 1])
            continue
        ply = save_scene(s, root / "scenes" / f"{a.phantom}-{tag}.ply")
        (root / tag).mkdir(parents=True, exist_ok=True)
        bundles[tag] = scan(ply, root / tag, a.time_scale, a.seed)

    t0 = time.perf_counter()
    cmp = compare(bundles["old"], bundles["healed"], wound_id="W-bench")
    write_comparison(cmp, root / "compare")
    d = cmp.document
    # the registration maps the new visit's skin onto the old one: the truth is the inverse move
    Tt = np.linalg.inv(moved)
    sk = cmp.new.data.points[cmp.new.data.wound_label == 0]
    T = cmp.registration.T
    err = np.sqrt(np.mean(np.sum(((sk @ T[:3, :3].T + T[:3, 3]) - (sk @ Tt[:3, :3].T + Tt[:3, 3])) ** 2, 1)))
    # each scan sits where the station believed the scanner was (hand-eye and joint errors): its own
    # placement error, found by fitting its skin to its phantom, is part of the "true" move between them
    E_old = placement_error(cmp.old.data, old)
    E_new = placement_error(cmp.new.data, healed)
    Tt2 = np.linalg.inv(E_old) @ Tt @ E_new  # new bundle → its truth → old truth → old bundle
    err2 = np.sqrt(np.mean(np.sum(((sk @ T[:3, :3].T + T[:3, 3]) - (sk @ Tt2[:3, :3].T + Tt2[:3, 3])) ** 2, 1)))
    print(f"compare ({time.perf_counter() - t0:.0f} s): skin registration error {err * 1e3:.3f} mm RMS against the "
          f"true move, {err2 * 1e3:.3f} mm against the move between the scans as placed (each scan's own "
          f"placement error: {_size(E_old)}, {_size(E_new)}); residual {d['registration']['skin_rms_mm']:.3f} mm RMS")
    for k, v in d["sim_comparison"].items():
        print(f"  {k}: measured {v['measured_change_pct']:+.2f} %, truth {v['truth_change_pct']:+.2f} %, "
              f"error {v['error_points']:+.2f} points")
    g = cmp.grid
    # the map is in the old bundle's frame: the old phantom put there by its scan's placement error, the
    # healed one moved back first
    to_old = np.linalg.inv(E_old)
    ho = true_height_map(old, to_old, g["origin_mm"], g["e1"], g["e2"], g["n"], g["u"], g["v"])
    hn = true_height_map(healed, to_old @ Tt, g["origin_mm"], g["e1"], g["e2"], g["n"], g["u"], g["v"])
    ok = np.isfinite(g["change"]) & np.isfinite(ho) & np.isfinite(hn)
    rms = np.sqrt(np.mean((g["change"][ok] - (hn - ho)[ok]) ** 2))
    print(f"  depth-change map: error RMS {rms:.3f} mm over {ok.sum()} cells "
          f"({d['depth_change']['measured_share_of_wound']:.0%} of the wound)")
    print(f"bundles and outputs in {root}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
