"""PhoXi M simulator: time and peak memory of a full-resolution render.

Baseline measured in the same run: Open3D ``cast_rays`` alone for the same 2064×1544 rays from the
same pose — the part of the render no simulator can avoid. The ratio render / cast is the cost of
the physics on top (projector shadow rays, dropout, noise, normals, texture).

    .venv/bin/python -m bench.bench_phoxi_render [--scene NAME_OR_PATH] [--repeats N] [--half]

Target (DESIGN / brief): full-resolution render < 1 s and < 1.5 GB peak on 2 cores.
"""

from __future__ import annotations

import argparse
import gc
import resource
import statistics
import sys
import time
import tracemalloc

import numpy as np


def _rss_mb() -> float:
    import psutil

    return psutil.Process().memory_info().rss / 2 ** 20


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="bench_phoxi_render", description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene", default="seymour-stage4", help="built-in phantom or scene .ply (default %(default)s)")
    ap.add_argument("--repeats", type=int, default=3, help="timed renders after one warm-up (default %(default)s)")
    ap.add_argument("--half", action="store_true", help="1032x772 instead of full resolution")
    ap.add_argument("--threads", type=int, default=2, help="PhoxiSimConfig.render_threads (default %(default)s)")
    args = ap.parse_args(argv)

    from woundscan.drivers.phoxi.convert import native_to_scanframe
    from woundscan.mocks.phoxi_sim import PhoxiSim, PhoxiSimConfig
    from woundscan.mocks.world import SimErrorConfig, SimWorld, make_world

    t0 = time.perf_counter()
    try:
        from woundscan.mocks.phantoms import resolve_scene

        scene = resolve_scene(args.scene, 0)
    except ImportError:
        from woundscan.mocks.world import plane_part, scene_from_parts

        scene = scene_from_parts("plane", [plane_part((0.45, 0.0, -0.15), (0, 0, 1), 1.5)], (0.45, 0.0, -0.15))
    t_scene = time.perf_counter() - t0
    world = make_world(scene, SimErrorConfig(), seed=0, fk=lambda q: np.eye(4))
    normal = scene.ground_truth.get("wound_normal_base")
    world.set_T_base_flange(world.flange_for_scanner_pose(
        SimWorld.scanner_pose_looking_at(scene.start_look_at, 0.65, normal)))
    sim = PhoxiSim(world, PhoxiSimConfig(resolution="half" if args.half else "full", time_scale=0.0,
                                         render_threads=args.threads))
    intr = sim.intrinsics
    pose = world.snapshot()
    print(f"scene {scene.name}: {len(world.triangles)} triangles (built in {t_scene:.2f} s); "
          f"render {intr.width}x{intr.height} = {intr.width * intr.height} rays")

    # baseline: the bare ray cast of the same rays from the same pose
    R = pose.T_base_scanner[:3, :3].astype(np.float32)
    rays = np.empty((intr.width * intr.height, 6), np.float32)
    rays[:, :3] = pose.T_base_scanner[:3, 3]
    rays[:, 3:] = (R @ sim._rays_cam_T).T
    world.cast(rays)  # warm-up
    cast_s = []
    for _ in range(max(args.repeats, 1)):
        t = time.perf_counter()
        world.cast(rays)
        cast_s.append(time.perf_counter() - t)
    del rays
    gc.collect()

    sim.render(pose)  # warm-up (first touch of the buffers)
    gc.collect()
    rss_before = _rss_mb()
    tracemalloc.start()
    render_s, convert_s, parts = [], [], []
    for _ in range(max(args.repeats, 1)):
        t = time.perf_counter()
        native = sim.render(pose)
        render_s.append(time.perf_counter() - t)
        parts.append(dict(sim.last_timing))
        t = time.perf_counter()
        frame = native_to_scanframe(native, intr)
        convert_s.append(time.perf_counter() - t)
        del native, frame
    _, traced_peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    rss_after = _rss_mb()

    med = statistics.median
    r, c = med(render_s), med(cast_s)
    print(f"cast_rays baseline      : {c * 1000:8.1f} ms (median of {len(cast_s)})")
    print(f"full render             : {r * 1000:8.1f} ms (median of {len(render_s)}; "
          f"min {min(render_s) * 1000:.1f}, max {max(render_s) * 1000:.1f})")
    for k in ("cast_s", "shade_s", "band0_projector_s", "band0_shadow_s", "band0_texture_s", "band0_decode_s",
              "band0_scatter_s", "normals_s", "pack_s"):
        label = k[:-2].replace("band0_", "  band 0: ")
        print(f"  of which {label:<20}: {med(p[k] for p in parts) * 1000:8.1f} ms")
    print(f"native_to_scanframe     : {med(convert_s) * 1000:8.1f} ms")
    print(f"valid pixels            : {int(parts[-1]['valid'])} of {int(parts[-1]['rays'])} "
          f"({parts[-1]['valid'] / parts[-1]['rays']:.1%})")
    print(f"peak traced (numpy) mem : {traced_peak / 2 ** 20:8.1f} MiB during render + convert")
    print(f"RSS                     : {rss_before:8.1f} MiB before, {rss_after:8.1f} MiB after; "
          f"process peak {_peak_rss_mb():.1f} MiB")
    print(f"ratio render / cast_rays: {r / c:8.2f}x")
    target_ok = r < 1.0 and _peak_rss_mb() < 1536
    print(f"target (< 1 s, < 1.5 GB peak): {'met' if target_ok else 'NOT met'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
