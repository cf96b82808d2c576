"""Issue 20 bench case: a healing seymour-stage4 at two visits, the patient placed differently
(0.15 m, 20° about the vertical), and two one-sided scans merged; figures against the phantoms'
truth. Not a speed benchmark: it prints errors (and wall times). Run:
``.venv/bin/python -m bench.bench_visits [--out DIR]``."""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def main(argv: list[str] | None = None) -> int:
    from woundscan.analysis.bundle_io import load_bundle
    from woundscan.analysis.compare import compare, write_comparison
    from woundscan.analysis.errors import AnalysisError
    from woundscan.analysis.merge import merge
    from woundscan.mocks import phantoms
    from woundscan.mocks.phantoms.healing import HEALING_VARIANTS, build_healed_phantom
    from woundscan.mocks.phantoms.visits import placement, scene_cloud, true_height_map, write_visit_bundle

    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=None)
    ap.add_argument("--phantom", default="seymour-stage4")
    a = ap.parse_args(argv)
    root = Path(a.out or tempfile.mkdtemp(prefix="woundscan-visits-"))
    root.mkdir(parents=True, exist_ok=True)
    name = a.phantom
    s0 = phantoms.build_phantom(name)
    gt = s0.ground_truth
    c, n = np.array(gt["wound_center_base"]), np.array(gt["wound_normal_base"])
    radius = float(np.linalg.norm(np.array(gt["rim_base"]) - c, axis=1).max() * 1e3 + 40.0)
    moved = placement(20.0, [0.15, 0.0, 0.0], c)
    size, depth, _ = HEALING_VARIANTS["smaller"]
    scenes = {"old": (s0, np.eye(4)), "healed": (build_healed_phantom(name, size=size, depth=depth), moved),
              "necrosis": (build_healed_phantom(name, size=1, depth=1, necrosis=HEALING_VARIANTS["necrosis"][2]),
                           moved)}
    paths = {}
    for tag, (s, T) in scenes.items():
        P, N, L, _, C = scene_cloud(s, T, center_base=c, normal_base=n, radius_mm=radius, spacing_mm=0.4)
        paths[tag] = write_visit_bundle(root / tag, f"visit-{tag}", P, N, L, C, s.ground_truth)
    for tag in ("healed", "necrosis"):
        t0 = time.perf_counter()
        cmp = compare(paths["old"], paths[tag], wound_id="W-bench")
        write_comparison(cmp, root / f"compare-{tag}")
        d = cmp.document
        Tt = np.linalg.inv(moved)
        sk = cmp.new.data.points[cmp.new.data.wound_label == 0]
        T = cmp.registration.T
        reg_err = np.sqrt(np.mean(np.sum(((sk @ T[:3, :3].T + T[:3, 3]) - (sk @ Tt[:3, :3].T + Tt[:3, 3])) ** 2, 1)))
        g = cmp.grid
        ho = true_height_map(s0, np.eye(4), g["origin_mm"], g["e1"], g["e2"], g["n"], g["u"], g["v"])
        hn = true_height_map(scenes[tag][0], np.eye(4), g["origin_mm"], g["e1"], g["e2"], g["n"], g["u"], g["v"])
        ok = np.isfinite(g["change"]) & np.isfinite(ho) & np.isfinite(hn)
        rms = np.sqrt(np.mean((g["change"][ok] - (hn - ho)[ok]) ** 2))
        print(f"compare old → {tag} ({time.perf_counter() - t0:.0f} s): skin registration error {reg_err * 1e3:.3f} mm "
              f"(residual {d['registration']['skin_rms_mm']:.3f} mm RMS)")
        for k, v in d["sim_comparison"].items():
            print(f"  {k}: measured {v['measured_change_pct']:+.2f} %, truth {v['truth_change_pct']:+.2f} %, "
                  f"error {v['error_points']:+.2f} points")
        tn0 = s0.ground_truth["tissue_area_fraction"]["necrosis"]
        tn1 = scenes[tag][0].ground_truth["tissue_area_fraction"]["necrosis"]
        print(f"  necrosis share change: measured {d['tissue_change']['necrosis']['change_points']:+.1f} points, "
              f"truth {100 * (tn1 - tn0):+.1f} points")
        print(f"  depth-change map: error RMS {rms:.3f} mm over {ok.sum()} cells "
              f"({d['depth_change']['measured_share_of_wound']:.0%} of the wound; walls > 45° left out)")
    try:
        compare(paths["old"], paths["old"])
    except AnalysisError as e:
        print(f"same bundle twice refused: {e}")
    # merge: two one-sided scans from two placements
    sa = scene_cloud(s0, None, center_base=c, normal_base=n, radius_mm=radius, spacing_mm=0.4, tilt_deg=40,
                     directions=("+e1", "+e2"))
    sb = scene_cloud(s0, moved, center_base=c, normal_base=n, radius_mm=radius, spacing_mm=0.4, tilt_deg=40,
                     directions=("-e1", "-e2"))
    pa = write_visit_bundle(root / "scan-a", "scan-a", sa[0], sa[1], sa[2], sa[4], gt)
    pb = write_visit_bundle(root / "scan-b", "scan-b", sb[0], sb[1], sb[2], sb[4], gt)
    import shutil

    shutil.rmtree(root / "merged", ignore_errors=True)
    t0 = time.perf_counter()
    m = merge([pa, pb], root / "merged")
    T = np.asarray(m["sources"][1]["T_reference_source"])
    Tt = np.linalg.inv(moved)
    b = load_bundle(pb)
    sk = b.points[b.wound_label == 0]
    err = np.sqrt(np.mean(np.sum(((sk @ T[:3, :3].T + T[:3, 3]) - (sk @ Tt[:3, :3].T + Tt[:3, 3])) ** 2, 1))) * 1e3
    import open3d as o3d
    from scipy.spatial import cKDTree

    tri = s0.target_triangle_mask()
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(s0.vertices_base()),
                                     o3d.utility.Vector3iVector(s0.triangles[tri]))
    smp = np.asarray(mesh.sample_points_uniformly(200_000).points) * 1e3

    def cov(p_m):
        return float(np.mean(cKDTree(p_m * 1e3).query(smp)[0] <= 1.0))

    merged = load_bundle(root / "merged")
    print(f"merge ({time.perf_counter() - t0:.0f} s): skin registration error {err:.3f} mm; coverage (1 mm) scan A "
          f"{cov(sa[0]):.1%}, scan B {cov(sb[0] @ Tt[:3, :3].T + Tt[:3, 3]):.1%}, merged {cov(merged.points):.1%}")
    leg = phantoms.build_phantom("vinnie-venous-large")
    g2 = leg.ground_truth
    o = scene_cloud(leg, None, center_base=g2["wound_center_base"], normal_base=g2["wound_normal_base"],
                    radius_mm=70.0, spacing_mm=0.4)
    po = write_visit_bundle(root / "other", "other", o[0], o[1], o[2], o[4], g2)
    try:
        merge([pa, po], root / "wrong")
    except AnalysisError as e:
        print(f"wrong pair refused: {e}")
    print(f"bundles and outputs in {root}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
