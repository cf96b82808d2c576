"""Motion planning and checking cost: Ruckig calculate, plan_ptp at 1 kHz, per-sample trajectory checks.

The baseline for the checks is the limits-only check of the same trajectory (vectorised numpy),
measured in the same run; collision checks per sample are the expensive part the safety gate pays.

    .venv/bin/python -m bench.bench_motion [--n 30]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

HOME = np.radians([0.0, 15.0, 180.0, -130.0, 0.0, 55.0, 90.0])
MID = np.array([0.0, 0.3, np.pi, -1.4, 0.0, 0.9, np.pi / 2])


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="bench_motion", description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=30, help="trajectories per measurement")
    a = ap.parse_args(argv)

    import ruckig

    from woundscan.drivers.kinova.collision import CollisionModel, bench_obstacles
    from woundscan.drivers.kinova.kinematics import Gen3Kinematics
    from woundscan.drivers.kinova.motion import MotionLimitsConfig, check_trajectory, plan_ptp

    print(f"(machine load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores)")
    rng = np.random.default_rng(0)
    q0s = MID + rng.uniform(-0.6, 0.6, (a.n, 7))
    q1s = MID + rng.uniform(-0.6, 0.6, (a.n, 7))
    cfg = MotionLimitsConfig()
    prof = cfg.profile()

    otg, inp, tr = ruckig.Ruckig(7), ruckig.InputParameter(7), ruckig.Trajectory(7)
    inp.max_velocity, inp.max_acceleration = prof.velocity_rad_s.tolist(), prof.acceleration_rad_s2.tolist()
    inp.max_jerk = prof.jerk_rad_s3.tolist()
    reps = 20
    t0 = time.perf_counter()
    for _ in range(reps):
        for q0, q1 in zip(q0s, q1s):
            inp.current_position, inp.target_position = q0.tolist(), q1.tolist()
            otg.calculate(inp, tr)
    t_calc = (time.perf_counter() - t0) / (reps * a.n)

    t0 = time.perf_counter()
    trajs = [plan_ptp(q0, q1, cfg, dt=0.001) for q0, q1 in zip(q0s, q1s)]
    t_plan = (time.perf_counter() - t0) / a.n
    n_samples = np.mean([len(t.t_s) for t in trajs])
    print(f"Ruckig calculate: {t_calc * 1e6:.1f} us/trajectory; plan_ptp (extrema check + 1 kHz sampling): "
          f"{t_plan * 1e3:.2f} ms/trajectory, {n_samples:.0f} samples on average "
          f"({t_plan / n_samples * 1e6:.2f} us/sample)")

    kin = Gen3Kinematics()
    cm = CollisionModel(kin, bench_obstacles())
    g = np.arange(-0.12, 0.12 + 1e-9, 0.004)
    X, Y = np.meshgrid(g, g)
    cm.set_cloud(np.column_stack([0.45 + X.ravel(), Y.ravel(), np.full(X.size, -0.15)]), 0.01)
    cm.set_skin_points(np.column_stack([0.45 + X.ravel(), Y.ravel(), np.full(X.size, -0.15)]))

    def timed(**kw) -> float:
        t0 = time.perf_counter()
        for t in trajs:
            check_trajectory(t, **kw)
        return (time.perf_counter() - t0) / a.n

    t_lim = timed(joint_limits=kin.limits, profile=prof)
    t_col = timed(joint_limits=kin.limits, profile=prof, collision=cm)
    t_col10 = timed(joint_limits=kin.limits, profile=prof, collision=cm, collision_stride=10)
    t_all10 = timed(joint_limits=kin.limits, profile=prof, collision=cm, collision_stride=10, min_standoff_m=0.40,
                    kinematics=kin, max_tcp_speed_m_s=0.25)
    print(f"check_trajectory limits only (baseline): {t_lim * 1e3:.2f} ms/trajectory")
    print(f"  + collision every sample (bench + scanned-cloud octree): {t_col * 1e3:.1f} ms "
          f"({t_col / n_samples * 1e6:.1f} us/sample; {t_col / t_lim:.0f}x baseline)")
    print(f"  + collision every 10th sample: {t_col10 * 1e3:.1f} ms ({t_col10 / t_lim:.0f}x baseline)")
    print(f"  + every-10th collision + standoff + TCP speed (every sample): {t_all10 * 1e3:.1f} ms "
          f"({t_all10 / t_lim:.0f}x baseline)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
