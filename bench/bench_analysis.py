"""Offline analysis time per bundle (issue 17: target ≤ 10 s on 2 cores for a stage-4 bundle).

Figures per bundle: ``woundscan.analysis.run.analyze`` wall time (best and median of ``--repeat``),
split into its stages (read, measure, pictures and report, write), the fused points, and CPU time.
Baseline measured in the same run on the same cloud: seed 001's route — a screened Poisson mesh of
the fused cloud (Open3D, depth 9; seed 001 calls its meshing alone "upwards of one minute") — and
the ratio analysis / baseline.

Bundles: a synthetic stage-4 bundle made straight from the phantom mesh (five ray-cast views fused
at 1 mm, ``woundscan.acquisition.simbench.analysis_eval``), or any bundles given with ``--bundle``.

Run: ``.venv/bin/python -m bench.bench_analysis [--phantom seymour-stage4] [--bundle DIR ...] [--repeat 3]``.
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path


def _analyse(bundle: Path, out: Path) -> tuple[float, float, dict[str, float], int]:
    from woundscan.analysis.run import analyze

    marks: list[tuple[str, float]] = []
    c0, t0 = time.process_time(), time.perf_counter()
    a = analyze(bundle, out, progress=lambda i, stage, d: marks.append((stage, time.perf_counter())))
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    stages: dict[str, float] = {}
    for (s, t), (_, t_next) in zip(marks, marks[1:] + [("end", t0 + wall)]):
        stages[s] = stages.get(s, 0.0) + t_next - t
    return wall, cpu, stages, int(a.document["method"]["wound_points"])


def _poisson(bundle: Path) -> tuple[float, int]:
    import numpy as np
    import open3d as o3d
    from plyfile import PlyData

    v = PlyData.read(str(bundle / "cloud.ply"))["vertex"].data
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.column_stack([v["x"], v["y"], v["z"]]).astype(float)))
    if "nx" in (v.dtype.names or ()):
        pc.normals = o3d.utility.Vector3dVector(np.column_stack([v["nx"], v["ny"], v["nz"]]).astype(float))
    else:
        pc.estimate_normals()
    t0 = time.perf_counter()
    mesh, _ = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pc, depth=9)
    return time.perf_counter() - t0, len(mesh.triangles)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--phantom", default="seymour-stage4", help="synthetic bundle of this phantom (default stage 4)")
    ap.add_argument("--bundle", type=Path, action="append", default=[], help="also time this bundle (repeatable)")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)

    from woundscan.acquisition.simbench import analysis_eval as ev

    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    print(f"cores available: {cores}; load average {os.getloadavg()[0]:.1f} (other jobs share this machine)")
    with tempfile.TemporaryDirectory(prefix="bench-analysis-") as tmp:
        work = Path(tmp)
        bundles = []
        if args.phantom:
            t0 = time.perf_counter()
            P, N, T, truth = ev.phantom_views_cloud(args.phantom)
            b = ev.write_synthetic_bundle(work / args.phantom, args.phantom, P, N, (T >= 1).astype("int32"), T, truth)
            print(f"synthetic {args.phantom} bundle: {len(P)} fused points, made in {time.perf_counter() - t0:.1f} s")
            bundles.append((f"synthetic {args.phantom}", b))
        bundles += [(str(p), p) for p in args.bundle]
        print(f"{'bundle':<34}{'points':>8}{'wound':>7}{'best s':>8}{'median s':>9}{'cpu s':>7}  "
              f"{'read/measure/report/write s':<28}{'Poisson s':>10}{'ratio':>7}")
        worst = 0.0
        for name, b in bundles:
            from plyfile import PlyData

            n = PlyData.read(str(b / "cloud.ply"))["vertex"].count
            runs = []
            for i in range(args.repeat):
                out = work / f"out-{i}"
                runs.append(_analyse(b, out))
                shutil.rmtree(out, ignore_errors=True)
            best = min(runs, key=lambda r: r[0])
            walls = [r[0] for r in runs]
            base = min(_poisson(b)[0] for _ in range(max(1, min(args.repeat, 2))))
            st = best[2]
            split = "/".join(f"{st.get(s, 0.0):.1f}" for s in ("read bundle", "measure", "pictures and report",
                                                                  "write"))
            print(f"{name[:33]:<34}{n:>8}{best[3]:>7}{best[0]:>8.2f}{statistics.median(walls):>9.2f}{best[1]:>7.1f}  "
                  f"{split:<28}{base:>10.2f}{best[0] / base:>7.2f}x")
            if "stage4" in name:
                worst = max(worst, best[0])
        if worst:
            print(f"target ≤ 10 s per stage-4 bundle on 2 cores: {'met' if worst <= 10 else 'NOT met'} "
                  f"(best {worst:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
