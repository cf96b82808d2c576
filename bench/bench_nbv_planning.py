"""NBV planning time per iteration against model size (≈ 50k, 150k, 300k model points).

A real reconstruction (``woundscan.nbv.model.ReconstructionModel``) of the Seymour stage-4 phantom is built
from five simulated half-resolution PhoXi scans with the calibration error of the bench; the
volume of interest is grown until the model holds the wanted number of (1 mm) points. Each size is
planned over the real Gen3 view IK in two ways, several times (median of every stage printed):

* ``iter`` — what one iteration of a scan costs: a planner that has already planned on the model
  of the first views (its DPlanes, its memory of unreachable poses) plans on the model after the
  last view was added; fusing and classifying that model is counted too (``classify``);
* ``cold`` — a fresh planner's first plan on the full model (nothing remembered yet; every DPlane
  is new and every stand-in pose goes to the IK), classification counted as well.

Both are measured for the default planner configuration (``surface``: ``nv_mode="surface"``, the
predicted-surface gain over the cap views; ``--planner nv_mode='"gain"'`` times the proxy-target
rule instead) and, as the baseline of the same run, the seed-literal one (``seed``:
``nv_mode="seed"``, first reachable hypothesis, projector at the hypothesis' own roll). Every
planner starts with ``initial_view`` on the wound, as a scan does (the cap views are placed about
that wound centre; in ``cold`` the IK for them, ~300 solves, falls in the timed plan). Printed:
the growth of the time per iteration from the smallest to the largest model (against the growth in
points) and the default/seed ratio per size. ``fuse`` is the fusion of the model the first read of
its points triggers, ``classify`` the fusion plus the point classes (the gain and seed rules);
``planner`` is the planner's own part (``total − classify − fuse``): in the daemon the model is fused
and classified when the view is added (its progress figure) and ``plan`` reuses that;
``woundscan nbv-eval``'s ``plan s`` is ``total`` (there nothing reads the model before the planner).
``add_view`` is the step before: registering and
storing the last view (once per size, not repeated; nothing of the planning is done there). ``cpu``: the
process CPU time of the plan call — on a shared host wall time also counts the other processes' turns.
Target: ≤ 0.5 s per iteration at 300k points on 2 cores. ``ik`` / ``pre``: view-IK calls of the timed
plan and poses the reachability memory answered without one (``woundscan.nbv.reachability``).

Baselines of the same run: the seed-literal configuration (above), and for the classification the
library's pair search alone (``cKDTree.query_pairs`` on the fused points, CPU s): what counting
neighbours by pairs cannot go below; printed as the ratio of the classes' CPU time to it.

Run: ``.venv/bin/python -m bench.bench_nbv_planning [--repeats N] [--sizes 50000,150000,300000]``
"""

from __future__ import annotations

import argparse
import copy
import math
import statistics
import sys
import time


def _build_views(bench, center, normal, n_views: int):
    import numpy as np

    from woundscan.drivers.phoxi.convert import native_to_scanframe
    from woundscan.core.transforms import look_at
    from woundscan.nbv.convert import scan_to_view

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


def _box(center, half_m: float):
    from woundscan.nbv.types import Box

    return Box(center - [half_m, half_m, 0.25], center + [half_m, half_m, 0.25])


def _build(views, box):
    from woundscan.nbv.model import ModelConfig, ReconstructionModel

    m = ReconstructionModel(box, ModelConfig(voi_margin_m=0.0))
    for v in views:
        m.add_view(v)
    return m


def _box_for_points(views, center, target_points: int) -> tuple[float, int]:
    """Half-width of a box about the wound (grown by bisection) whose model holds ≈ target_points."""
    lo, hi = 0.02, 0.60
    best = None
    for _ in range(7):
        mid = (lo + hi) / 2
        n = len(_build(views, _box(center, mid)).points)
        if best is None or abs(n - target_points) < abs(best[1] - target_points):
            best = (mid, n)
        if abs(n - target_points) < 0.05 * target_points:
            break
        lo, hi = (mid, hi) if n < target_points else (lo, mid)
    return best


def _time_plans(before, full, bench, config, repeats: int, mode: str, wound) -> dict[str, float]:
    """Median stage timings of ``repeats`` plans (``mode`` "iter" or "cold", see module doc) on copies
    of the models of all views but the last (``before``) and of all views (``full``)."""
    import copy

    from woundscan.nbv.planner import NbvPlanner

    runs: dict[str, list[float]] = {}
    for _ in range(repeats):
        bench.kin.clear_cache()
        planner = NbvPlanner(config, bench.ik)
        planner.initial_view(*wound)  # as every scan starts: the wound centre and normal, the first pose
        if mode == "iter":
            planner.plan(copy.deepcopy(before), elapsed_s=0.0)
            # the bench's last view stands for the one that plan issued: forget the issued pose
            # (never scanned) and its DPlane bookkeeping, keep what a scan keeps (DPlanes, the
            # memory of unreachable poses)
            planner.issued.clear()
            planner.dplanes.looked_at([])
        model = copy.deepcopy(full)  # nothing fused or classified yet: ``classify`` counts both
        c0 = time.process_time()
        r = planner.plan(model, elapsed_s=0.0)
        runs.setdefault("cpu", []).append(time.process_time() - c0)
        for k, v in r.timings_s.items():
            runs.setdefault(k, []).append(v)
        runs.setdefault("hypotheses", []).append(float(len(r.hypotheses)))
        runs.setdefault("ik", []).append(float(planner.last_stats.ik_calls))
        runs.setdefault("pre", []).append(float(planner.last_stats.prefiltered))
        runs.setdefault("n", []).append(float(len(model.points)))
    return {k: statistics.median(v) for k, v in runs.items()}


def _classify_floor(full) -> tuple[int, float, float, float]:
    """(points, fuse CPU s, classes CPU s, pair-search CPU s) on a copy of ``full``: the fusion, then
    ``classify_points`` on the fused points, then ``cKDTree.query_pairs`` alone on the same points with
    the same tree settings (the baseline the classes' counting is measured against), one BLAS thread
    as in the planner."""
    from scipy.spatial import cKDTree
    from threadpoolctl import threadpool_limits

    from woundscan.nbv.classify import classify_points

    m = copy.deepcopy(full)
    cfg = m.config.classify
    with threadpool_limits(limits=1, user_api="blas"):
        c0 = time.process_time()
        f = m._fuse()
        c1 = time.process_time()
        classify_points(f["p"], f["edge"], cfg, f["in_voi"])
        c2 = time.process_time()
        cKDTree(f["p"], leafsize=32, balanced_tree=False, compact_nodes=False).query_pairs(
            cfg.radius_m, output_type="ndarray")
        c3 = time.process_time()
    return int(f["in_voi"].sum()), c1 - c0, c2 - c1, c3 - c2


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="bench_nbv_planning", description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--sizes", default="50000,150000,300000")
    ap.add_argument("--phantom", default="seymour-stage4")
    ap.add_argument("--modes", default="iter,cold", help="comma list of iter, cold")
    ap.add_argument("--planner", action="append", default=[], metavar="FIELD=VALUE",
                    help="set a field of the default planner config (repeatable, VALUE is JSON), e.g. "
                         "step_radius_m=0 to time it without the step targets")
    args = ap.parse_args(argv)
    sizes = [int(s) for s in args.sizes.split(",")]
    modes = [m for m in args.modes.split(",") if m]
    if not sizes or any(n < 1000 for n in sizes) or args.repeats < 1 or not set(modes) <= {"iter", "cold"}:
        ap.error("--sizes must be >= 1000 each, --repeats >= 1, --modes from iter,cold")

    from woundscan.acquisition.simbench.nbv_eval import EvalConfig, SimBench, _wound_geometry
    from woundscan.mocks.phantoms import resolve_scene
    from woundscan.nbv.planner import PlannerConfig
    from woundscan.nbv.scoring import ScoringConfig

    t0 = time.perf_counter()
    scene = resolve_scene(args.phantom)
    bench = SimBench(scene, EvalConfig())
    center, normal = _wound_geometry(scene, 0)
    views = _build_views(bench, center, normal, 5)
    print(f"{args.phantom}: {len(views)} half-resolution scans in {time.perf_counter() - t0:.1f} s")
    if len(views) < 2:
        print("fewer than two reachable bench views: nothing to measure")
        return 1

    import json

    overrides = {}
    for item in args.planner:
        key, sep, value = item.partition("=")
        if not sep:
            ap.error(f"--planner expects FIELD=VALUE, got {item!r}")
        overrides[key] = json.loads(value)
    gain_cfg = PlannerConfig(**overrides)
    seed_cfg = PlannerConfig(nv_mode="seed", rescore_top_k=1, scoring=ScoringConfig(projector_roll_samples=0))
    stages = ("fuse", "classify", "frontier", "dplanes", "surface", "cap", "scoring", "reachability", "total")
    print(f"{'points':>8} {'mode':>4} {'config':>6} " + " ".join(f"{s:>12}" for s in stages)
          + f" {'planner':>8} {'cpu':>7} {'add_view':>8} {'hyps':>5} {'ik':>4} {'pre':>4}")
    rows = []
    floors = []
    for target in sizes:
        half, _ = _box_for_points(views, center, target)
        before = _build(views[:-1], _box(center, half))
        full = copy.deepcopy(before)
        full.add_view(views[-1])
        add_view_s = full.timings_s.get("add_view", math.nan)
        floors.append(_classify_floor(full))
        for mode in modes:
            for name, cfg in ((gain_cfg.nv_mode, gain_cfg), ("seed", seed_cfg)):
                t = _time_plans(before, full, bench, cfg, args.repeats, mode, (center, normal))
                n = int(t["n"])
                own = t.get("total", math.nan) - t.get("classify", 0.0) - t.get("fuse", 0.0)
                rows.append((n, mode, name, t, own))
                print(f"{n:>8} {mode:>4} {name:>6} " + " ".join(f"{t.get(s, math.nan):>12.3f}" for s in stages)
                      + f" {own:>8.3f} {t['cpu']:>7.3f} {add_view_s:>8.3f} {int(t.get('hypotheses', 0)):>5} "
                        f"{int(t['ik']):>4} {int(t['pre']):>4}", flush=True)
    for n, fuse_cpu, classes_cpu, pairs_cpu in floors:
        print(f"[classify] {n:>8} points: fuse {fuse_cpu:.3f} + classes {classes_cpu:.3f} CPU s; the library's pair "
              f"search alone {pairs_cpu:.3f} s (classes / pair search x{classes_cpu / pairs_cpu:.2f})")
    for mode in modes:
        sel = [r for r in rows if r[1] == mode]
        g = [r for r in sel if r[2] == gain_cfg.nv_mode]
        if len(g) >= 2:
            (n0, _, _, t_a, o_a), (n1, _, _, t_b, o_b) = g[0], g[-1]
            print(f"[{mode}] growth {n0} -> {n1} points (x{n1 / n0:.1f}): total x{t_b['total'] / t_a['total']:.2f}, "
                  f"planner part (without fuse/classify) x{o_b / o_a:.2f}")
        for a, b in zip(g, [r for r in sel if r[2] == "seed"]):
            print(f"[{mode}] {a[0]:>8} points: {gain_cfg.nv_mode}/seed total time ratio {a[3]['total'] / b[3]['total']:.2f} "
                  f"(planner part {a[4] / b[4]:.2f})")
    for mode in modes:
        big = [r for r in rows if r[1] == mode and r[2] == gain_cfg.nv_mode][-1]
        print(f"[{mode}] largest model {big[0]} points: {big[3]['total']:.3f} s per iteration ({big[3]['cpu']:.3f} CPU s), "
              f"{big[4]:.3f} s without fuse/classify (target <= 0.5 s: {'met' if big[3]['total'] <= 0.5 else 'NOT met'})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
