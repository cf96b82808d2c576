"""NBV planning time per iteration against model size (≈ 50k, 150k, 300k model points).

A real reconstruction (``nbv.model.ReconstructionModel``) of the Seymour stage-4 phantom is built
from five simulated half-resolution PhoXi scans with the calibration error of the bench; the
volume of interest is grown until the model holds the wanted number of (1 mm) points. Each size is
planned with a fresh ``NbvPlanner`` over the real Gen3 view IK, several times; the median of every
stage is printed, plus

* the growth of the planning time from the smallest to the largest model (vs the growth in points);
* the ratio against the seed-literal configuration measured in the same run (``nv_mode="seed"``,
  first reachable hypothesis, projector at the hypothesis' own roll) — what the extensions cost.

``classify`` is the model's own point classification (``nbv.model``), which every plan runs first;
the planner's own part is ``total − classify``. Target: ≤ 0.5 s per iteration at 300k points on
2 cores.

Run: ``.venv/bin/python -m bench.bench_nbv_planning [--repeats N] [--sizes 50000,150000,300000]``
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time


def _build_views(bench, center, normal, n_views: int):
    import numpy as np

    from drivers.phoxi.convert import native_to_scanframe
    from drivers.transforms import look_at
    from nbv.convert import scan_to_view

    views = []
    dirs = [normal]
    for az in (0.0, math.pi / 2, math.pi, 1.5 * math.pi):
        e = [math.cos(az), math.sin(az), 0.0]
        d = np.cos(math.radians(25)) * normal + np.sin(math.radians(25)) * np.cross(normal, e)
        dirs.append(d / np.linalg.norm(d))
    q_prev = None
    for i, d in enumerate(dirs[:n_views]):
        q = bench.ik.solve(look_at(center + 0.65 * d, center), q_prev)
        if q is None:
            continue
        q_prev = q
        bench.world.set_joint_positions(q)
        frame = native_to_scanframe(bench.sim.render(), bench.sim.intrinsics, device=bench.sim.name)
        views.append(scan_to_view(frame, i, bench.kin.fk_frame(q, "scanner")))
    return views


def _model_with_points(views, center, target_points: int):
    """A model whose VOI (a box about the wound, grown by bisection) holds ≈ target_points points."""
    import numpy as np

    from nbv.model import ModelConfig, ReconstructionModel
    from nbv.types import Box

    def build(half_m: float):
        box = Box(center - [half_m, half_m, 0.25], center + [half_m, half_m, 0.25])
        m = ReconstructionModel(box, ModelConfig(voi_margin_m=0.0))
        for v in views:
            m.add_view(v)
        return m, len(m.points)

    lo, hi = 0.02, 0.60
    best = None
    for _ in range(7):
        mid = (lo + hi) / 2
        m, n = build(mid)
        if best is None or abs(n - target_points) < abs(best[1] - target_points):
            best = (m, n)
        if abs(n - target_points) < 0.05 * target_points:
            break
        lo, hi = (mid, hi) if n < target_points else (lo, mid)
    return best


def _time_plans(model, bench, config, repeats: int) -> dict[str, float]:
    from nbv.planner import NbvPlanner

    runs: dict[str, list[float]] = {}
    for _ in range(repeats):
        bench.kin.clear_cache()
        planner = NbvPlanner(config, bench.ik)
        r = planner.plan(model, elapsed_s=0.0)
        for k, v in r.timings_s.items():
            runs.setdefault(k, []).append(v)
        runs.setdefault("hypotheses", []).append(float(len(r.hypotheses)))
    return {k: statistics.median(v) for k, v in runs.items()}


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="bench_nbv_planning", description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--sizes", default="50000,150000,300000")
    ap.add_argument("--phantom", default="seymour-stage4")
    args = ap.parse_args(argv)
    sizes = [int(s) for s in args.sizes.split(",")]

    from acquisition.nbv_eval import EvalConfig, SimBench, _wound_geometry
    from mocks.phantoms import resolve_scene
    from nbv.planner import PlannerConfig
    from nbv.scoring import ScoringConfig

    t0 = time.perf_counter()
    scene = resolve_scene(args.phantom)
    bench = SimBench(scene, EvalConfig())
    center, normal = _wound_geometry(scene, 0)
    views = _build_views(bench, center, normal, 5)
    print(f"{args.phantom}: {len(views)} half-resolution scans in {time.perf_counter() - t0:.1f} s")

    gain_cfg = PlannerConfig()
    seed_cfg = PlannerConfig(nv_mode="seed", rescore_top_k=1, scoring=ScoringConfig(projector_roll_samples=0))
    stages = ("classify", "frontier", "dplanes", "scoring", "reachability", "total")
    print(f"{'points':>8} {'config':>6} " + " ".join(f"{s:>12}" for s in stages) + f" {'planner':>8} {'hyps':>5}")
    rows = []
    for target in sizes:
        model, n = _model_with_points(views, center, target)
        for name, cfg in (("gain", gain_cfg), ("seed", seed_cfg)):
            t = _time_plans(model, bench, cfg, args.repeats)
            own = t.get("total", math.nan) - t.get("classify", 0.0)
            rows.append((n, name, t, own))
            print(f"{n:>8} {name:>6} " + " ".join(f"{t.get(s, math.nan):>12.3f}" for s in stages)
                  + f" {own:>8.3f} {int(t.get('hypotheses', 0)):>5}", flush=True)
    gain_rows = [r for r in rows if r[1] == "gain"]
    seed_rows = [r for r in rows if r[1] == "seed"]
    if len(gain_rows) >= 2:
        (n0, _, t_a, o_a), (n1, _, t_b, o_b) = gain_rows[0], gain_rows[-1]
        print(f"growth {n0} -> {n1} points (x{n1 / n0:.1f}): total x{t_b['total'] / t_a['total']:.2f}, "
              f"planner without classify x{o_b / o_a:.2f}")
    for g, s in zip(gain_rows, seed_rows):
        print(f"{g[0]:>8} points: gain/seed total time ratio {g[2]['total'] / s[2]['total']:.2f} "
              f"(planner part {g[3] / s[3]:.2f})")
    largest = gain_rows[-1]
    print(f"largest model {largest[0]} points: {largest[2]['total']:.3f} s per iteration "
          f"(target <= 0.5 s: {'met' if largest[2]['total'] <= 0.5 else 'NOT met'})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
