"""Kinematics throughput: FK, view IK + collision checks (the planner's reachability), Ruckig planning.

Workload for reachability: the bench geometry (mattress, pedestal, floor; wound at (0.45, 0, −0.15) m
with a skin patch around it), views within 50° of the wound normal at 0.50–0.65 m standoff, as the
NBV planner asks for them: in batches, seeded with the arm's current pose. The baseline is the same
queries cold (no seed, no cache), measured in the same run.

    .venv/bin/python -m bench.bench_ik [--n 400] [--workers 2]
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

WOUND = np.array([0.45, 0.0, -0.15])
HOME = np.radians([0.0, 15.0, 180.0, -130.0, 0.0, 55.0, 90.0])


def _dh_fk(q: np.ndarray) -> np.ndarray:
    """Baseline FK: the user guide's DH chain in numpy."""
    pi = math.pi
    rows = [(pi, 0.0, 0.0), (pi / 2, -0.2848, q[0]), (pi / 2, -0.0118, q[1] + pi), (pi / 2, -0.4208, q[2] + pi),
            (pi / 2, -0.0128, q[3] + pi), (pi / 2, -0.3143, q[4] + pi), (pi / 2, 0.0, q[5] + pi),
            (pi, -0.1674, q[6] + pi)]
    T = np.eye(4)
    for a, d, th in rows:
        ca, sa, ct, st = math.cos(a), math.sin(a), math.cos(th), math.sin(th)
        T = T @ np.array([[ct, -st * ca, st * sa, 0.0], [st, ct * ca, -ct * sa, 0.0], [0.0, sa, ca, d],
                          [0.0, 0.0, 0.0, 1.0]])
    return T


def _targets(n: int, seed: int) -> list[np.ndarray]:
    from woundscan.core.transforms import look_at

    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        th, ph, r = math.radians(rng.uniform(0, 50)), rng.uniform(0, 2 * math.pi), rng.uniform(0.50, 0.65)
        d = np.array([math.sin(th) * math.cos(ph), math.sin(th) * math.sin(ph), math.cos(th)])
        out.append(look_at(WOUND + r * d, WOUND))
    return out


def _skin() -> np.ndarray:
    g = np.arange(-0.12, 0.12 + 1e-9, 0.004)
    X, Y = np.meshgrid(g, g)
    m = X ** 2 + Y ** 2 <= 0.12 ** 2
    return np.column_stack([WOUND[0] + X[m], WOUND[1] + Y[m], np.full(m.sum(), WOUND[2])])


def _view_ik(cache: bool = True):
    from woundscan.drivers.kinova.collision import CollisionModel, ViewIK, bench_obstacles
    from woundscan.drivers.kinova.kinematics import Gen3Kinematics, KinematicsConfig

    k = Gen3Kinematics(config=KinematicsConfig() if cache else KinematicsConfig(ik_cache_size=0))
    return ViewIK(k, CollisionModel(k, bench_obstacles()), skin_points=_skin())


def _run_batch(args: tuple[int, int, bool]) -> tuple[int, int, float, float]:
    """(reachable, queries, wall s, CPU s) for one process: NBV-style batches of 20 seeded by the current pose."""
    n, seed, seeded = args
    vik = _view_ik(cache=seeded)
    Ts = _targets(n, seed)
    c0 = time.process_time()
    t0 = time.perf_counter()
    ok = 0
    iters = 0
    q_cur = HOME.copy()
    for i in range(0, n, 20):
        last = None
        for T in Ts[i:i + 20]:
            if seeded:  # what ViewIK.solve_many does, keeping the iteration count
                sol = vik.solve_detailed(T, q_cur, () if last is None else (last,))
            else:
                sol = vik.solve_detailed(T)
            iters += sol.ik.iterations if sol.ik is not None else 0
            if sol.q is not None:
                ok += 1
                last = sol.q
        if seeded and last is not None:
            q_cur = last  # the arm moves to a chosen view; the next batch starts from there
    return ok, n, time.perf_counter() - t0, time.process_time() - c0, iters / n


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="bench_ik", description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=400, help="reachability queries per measurement")
    ap.add_argument("--workers", type=int, default=2, help="processes for the parallel measurement")
    a = ap.parse_args(argv)

    from woundscan.drivers.kinova.kinematics import Gen3Kinematics
    from woundscan.drivers.kinova.motion import MotionLimitsConfig, plan_ptp

    kin = Gen3Kinematics()
    rng = np.random.default_rng(0)
    qs = rng.uniform(-1.5, 1.5, (2000, 7))
    t0 = time.perf_counter()
    for q in qs:
        kin.fk(q)
    t_pin = (time.perf_counter() - t0) / len(qs)
    t0 = time.perf_counter()
    for q in qs:
        _dh_fk(q)
    t_dh = (time.perf_counter() - t0) / len(qs)
    print(f"FK (Pinocchio, T_base_flange): {1 / t_pin:,.0f}/s ({t_pin * 1e6:.2f} us); "
          f"numpy DH baseline {1 / t_dh:,.0f}/s; ratio {t_dh / t_pin:.1f}x")

    print(f"(machine load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores; rates per CPU-second "
          f"are less sensitive to other processes than wall-clock ones)")
    ok_c, n_c, s_c, c_c, it_c = _run_batch((a.n, 1, False))
    print(f"view IK + collision + standoff, cold (baseline): {n_c / s_c:,.0f} queries/s wall, {n_c / c_c:,.0f}/CPU-s, "
          f"reachable {ok_c / n_c:.1%}, {it_c:.1f} DLS iterations/query")
    ok_s, n_s, s_s, c_s, it_s = _run_batch((a.n, 1, True))
    print(f"view IK + collision + standoff, seeded (NBV batches, 1 process): {n_s / s_s:,.0f} queries/s wall, "
          f"{n_s / c_s:,.0f}/CPU-s, reachable {ok_s / n_s:.1%}, {it_s:.1f} DLS iterations/query; "
          f"ratio vs cold (CPU) {c_c / n_c / (c_s / n_s):.2f}x")
    if a.workers > 1:
        per = a.n // a.workers
        with ProcessPoolExecutor(a.workers) as ex:
            t0 = time.perf_counter()
            parts = list(ex.map(_run_batch, [(per, 100 + w, True) for w in range(a.workers)]))
            wall = time.perf_counter() - t0
        total = sum(p[1] for p in parts)
        # wall includes process start-up and model build; the per-process rates exclude it
        rate = sum(p[1] / p[2] for p in parts)
        print(f"view IK + collision + standoff, seeded, {a.workers} processes: {rate:,.0f} queries/s wall "
              f"(sum of per-process rates; {total / wall:,.0f}/s including start-up), "
              f"{sum(p[1] / p[3] for p in parts):,.0f}/CPU-s summed, reachable {sum(p[0] for p in parts) / total:.1%}")

    cfg = MotionLimitsConfig()
    import ruckig

    q0s = HOME + rng.uniform(-0.5, 0.5, (200, 7))
    q1s = HOME + rng.uniform(-0.5, 0.5, (200, 7))
    q0s[:, 3] = np.clip(q0s[:, 3], -2.5, 2.5)
    q1s[:, 3] = np.clip(q1s[:, 3], -2.5, 2.5)
    otg, inp, tr = ruckig.Ruckig(7), ruckig.InputParameter(7), ruckig.Trajectory(7)
    prof = cfg.profile()
    inp.max_velocity, inp.max_acceleration = prof.velocity_rad_s.tolist(), prof.acceleration_rad_s2.tolist()
    inp.max_jerk = prof.jerk_rad_s3.tolist()
    t0 = time.perf_counter()
    for q0, q1 in zip(q0s, q1s):
        inp.current_position, inp.target_position = q0.tolist(), q1.tolist()
        otg.calculate(inp, tr)
    t_calc = (time.perf_counter() - t0) / len(q0s)
    t0 = time.perf_counter()
    durs = [plan_ptp(q0, q1, cfg, dt=0.001).duration_s for q0, q1 in zip(q0s[:50], q1s[:50])]
    t_plan = (time.perf_counter() - t0) / 50
    print(f"Ruckig calculate (7 DoF): {t_calc * 1e6:.1f} us per trajectory; plan_ptp incl. extrema check and "
          f"1 kHz sampling: {t_plan * 1e3:.2f} ms for a {np.mean(durs):.2f} s move "
          f"(sampling/calculate ratio {t_plan / t_calc:.0f}x)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
