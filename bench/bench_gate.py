"""Safety benchmarks: the trajectory gate on 1 kHz moves, and e-stop latencies over a pty.

Figures:
* gate ``check`` time for Ruckig moves sampled at 1 kHz (no skin / with a scanned cloud), split into
  the every-sample vectorised rules and the subsampled collision checks;
* baseline measured in the same run: the naive gate — forward kinematics and a coal collision
  check on every sample, in a Python loop — and the ratio;
* ``verify`` (fingerprint) time;
* e-stop press → supervisor stop latency, and heartbeat loss → stop, over a real pseudo-terminal.

Run: ``.venv/bin/python -m bench.bench_gate [--repeat N] [--presses N]``.
"""

from __future__ import annotations

import argparse
import asyncio
import statistics
import sys
import time

import numpy as np


def _gate_figures(repeat: int) -> None:
    from woundscan.drivers.kinova.collision import CollisionModel, bench_obstacles
    from woundscan.drivers.kinova.kinematics import Gen3Kinematics
    from woundscan.drivers.kinova.motion import MotionLimitsConfig, plan_ptp
    from woundscan.safety.gate import GateContext, TrajectoryGate
    from woundscan.safety.limits import SafetyConfig

    kin = Gen3Kinematics()
    gate = TrajectoryGate(SafetyConfig(), kin, CollisionModel(kin, bench_obstacles()))
    home = np.radians([0, 15, 180, -130, 0, 55, 90])
    view = kin.solve_view((np.array([0.45, 0.0, 0.45]), np.array([0.0, 0.0, -1.0])), home).q
    rng = np.random.default_rng(0)
    u, v = rng.uniform(-0.15, 0.15, (2, 50_000))
    skin = np.column_stack([0.45 + u, v, -0.15 - 0.3 * u ** 2])
    moves = {"home→view (slow)": plan_ptp(home, view, MotionLimitsConfig(speed_scale=0.3)),
             "home→view": plan_ptp(home, view, MotionLimitsConfig())}
    gate.evaluate(moves["home→view"], home, GateContext(skin))  # build the skin KD-tree / octree once
    print(f"{'move':<22}{'samples':>8}{'ctx':>7}{'check ms':>10}{'geom ms':>9}{'coll ms':>9}{'checks':>8}"
          f"{'result':>16}")
    for name, tr in moves.items():
        for label, ctx in (("none", GateContext()), ("cloud", GateContext(skin))):
            times, rep = [], None
            for _ in range(repeat):
                t0 = time.perf_counter()
                rep = gate.evaluate(tr, home, ctx)
                times.append(time.perf_counter() - t0)
            res = "ok" if rep.ok else rep.violations[0].rule
            print(f"{name:<22}{len(tr.t_s):>8}{label:>7}{1e3 * min(times):>10.1f}"
                  f"{1e3 * rep.times_s.get('geometry', 0):>9.1f}{1e3 * rep.times_s.get('collision', 0):>9.1f}"
                  f"{rep.collision_checks:>8}{res:>16}")

    # baseline: what the gate replaces — FK and a coal check on every sample, in a Python loop
    tr = moves["home→view (slow)"]
    naive_model = CollisionModel(kin, gate.collision.obstacles)
    t0 = time.perf_counter()
    for q in tr.q:
        kin.link_poses(q)
    naive_fk = time.perf_counter() - t0
    t0 = time.perf_counter()
    for q in tr.q:
        naive_model.in_collision(q)
    naive_coll = time.perf_counter() - t0
    best = None
    for _ in range(repeat):
        t0 = time.perf_counter()
        rep = gate.evaluate(tr, home)
        dt = time.perf_counter() - t0
        if best is None or dt < best[0]:
            best = (dt, rep)
    gate_s, rep = best
    print(f"\nbaseline on {len(tr.t_s)} samples: per-sample FK {naive_fk * 1e3:.1f} ms + per-sample coal "
          f"{naive_coll * 1e3:.1f} ms = {(naive_fk + naive_coll) * 1e3:.1f} ms")
    print(f"gate: every rule {gate_s * 1e3:.1f} ms (collision part {rep.times_s['collision'] * 1e3:.1f} ms, "
          f"{rep.collision_checks} checks); ratio baseline/gate = {(naive_fk + naive_coll) / gate_s:.1f}x, "
          f"collision part {naive_coll / rep.times_s['collision']:.0f}x")
    t0 = time.perf_counter()
    for _ in range(repeat):
        gate.check(tr, home)
        gate.verify(tr)
    cv = (time.perf_counter() - t0) / repeat
    t0 = time.perf_counter()
    for _ in range(repeat):
        tr.fingerprint()
    fp = (time.perf_counter() - t0) / repeat
    print(f"check+verify {cv * 1e3:.1f} ms; fingerprint alone {fp * 1e3:.2f} ms "
          f"({tr.q.nbytes * 3 / 1e6:.1f} MB of samples)")


async def _estop_figures(presses: int) -> None:
    from woundscan.mocks.estop_sim import EstopSim
    from woundscan.safety.estop import EstopConfig, EstopReader
    from woundscan.core.types import ArmState
    from woundscan.safety.supervisor import Supervisor, SupervisorConfig

    q0 = np.zeros(7)
    stops: list[float] = []

    async def states():
        while True:
            yield ArmState(q=q0)
            await asyncio.sleep(0.01)

    async def stop_arm(reason: str) -> None:
        stops.append(time.monotonic())

    press_lat, hb_lat = [], []
    with EstopSim() as sim:
        reader = EstopReader(EstopConfig(port=sim.port))
        await reader.open()
        sup = Supervisor(SupervisorConfig(), stop_arm, arm_states=states(), estop_events=reader.subscribe())
        await sup.start()
        try:
            await asyncio.sleep(0.1)
            for k in range(presses):
                n = len(stops)
                sim.press()
                while len(stops) == n:
                    await asyncio.sleep(0.0005)
                press_lat.append(stops[-1] - sim.change_monotonic)
                sim.release()
                while reader.state.pressed:
                    await asyncio.sleep(0.001)
                await asyncio.sleep(0.02)
                sup.acknowledge("bench")
                if k % 10 == 9:  # every tenth round: heartbeat loss instead
                    n = len(stops)
                    sim.stop_sending()
                    while len(stops) == n:
                        await asyncio.sleep(0.001)
                    hb_lat.append(stops[-1] - sim.last_frame_monotonic)
                    sim.resume_sending()
                    while not reader.state.alive:
                        await asyncio.sleep(0.001)
                    await asyncio.sleep(0.02)
                    sup.acknowledge("bench")
        finally:
            await sup.close()
            await reader.close()

    def stats(x):
        x = sorted(x)
        return (f"median {1e3 * statistics.median(x):.2f} ms, p95 {1e3 * x[int(0.95 * (len(x) - 1))]:.2f} ms, "
                f"max {1e3 * x[-1]:.2f} ms (n={len(x)})")

    print(f"\ne-stop press → stop_arm():      {stats(press_lat)}   (bound 50 ms)")
    if hb_lat:
        print(f"last heartbeat → stop_arm():    {stats(hb_lat)}   (timeout 100 ms)")


def main(argv: list[str]) -> int:
    import logging

    logging.getLogger("safety").setLevel(logging.CRITICAL)  # every press would log a SAFE line
    ap = argparse.ArgumentParser(prog="bench_gate", description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--presses", type=int, default=40)
    args = ap.parse_args(argv)
    _gate_figures(max(1, args.repeat))
    asyncio.run(_estop_figures(max(1, args.presses)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
