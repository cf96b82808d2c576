"""PhoXi M: time to turn one full-resolution (2064×1544) device-native frame into a ``ScanFrame``.

Two paths, as the real backends run them after the vendor call returned:

* GigE Vision: the four component buffers as the device streams them (Range and Normal
  ``Coord3D_ABC32f``, Intensity ``Mono12``, Confidence ``Confidence8``) → ``decode_parts`` →
  ``native_to_scanframe``;
* PhoXi Control: phoxi-api's float32 matrices → ``native_to_scanframe``.

Baseline measured in the same run: a plain numpy copy of the same bytes (what any consumer pays to
own the data). The ratio convert / copy is the cost of unit conversion, invalid-pixel masking and
normal renormalisation on top. The frame is a simulator render, so the valid-pixel share is real.

    .venv/bin/python -m bench.bench_phoxi_convert [--scene NAME_OR_PATH] [--repeats N]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import numpy as np


def _render_full_frame(scene_name: str):
    from woundscan.mocks.phoxi_sim import PhoxiSim, PhoxiSimConfig
    from woundscan.mocks.world import SimErrorConfig, SimWorld, make_world

    try:
        from woundscan.mocks.phantoms import resolve_scene

        scene = resolve_scene(scene_name, 0)
    except ImportError:
        from woundscan.mocks.world import plane_part, scene_from_parts

        scene = scene_from_parts("plane", [plane_part((0.45, 0.0, -0.15), (0, 0, 1), 1.5)], (0.45, 0.0, -0.15))
    world = make_world(scene, SimErrorConfig(), seed=0, fk=lambda q: np.eye(4))
    normal = scene.ground_truth.get("wound_normal_base")
    world.set_T_base_flange(world.flange_for_scanner_pose(
        SimWorld.scanner_pose_looking_at(scene.start_look_at, 0.65, normal)))
    sim = PhoxiSim(world, PhoxiSimConfig(resolution="full", time_scale=0.0))
    return scene.name, sim.intrinsics, sim.render(timestamp=time.time())


def _median_s(fn, repeats: int) -> float:
    fn()  # warm-up
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="bench_phoxi_convert", description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene", default="seymour-stage4", help="built-in phantom or scene .ply (default %(default)s)")
    ap.add_argument("--repeats", type=int, default=7, help="timed runs after one warm-up (default %(default)s)")
    args = ap.parse_args(argv)
    repeats = max(args.repeats, 1)

    from woundscan.drivers.phoxi.convert import native_to_scanframe
    from woundscan.drivers.phoxi.gige import Part, decode_parts

    name, intr, native = _render_full_frame(args.scene)
    H, W = native.point_cloud_mm.shape[:2]
    assert (W, H) == (2064, 1544), (W, H)

    # the device's wire formats (GigE Vision) and phoxi-api's matrices (PhoXi Control)
    range_buf = np.ascontiguousarray(native.point_cloud_mm, dtype=np.float32).ravel()
    normal_buf = np.ascontiguousarray(native.normal_map, dtype=np.float32).ravel()
    mono12 = np.clip(np.rint(native.texture), 0, 4095).astype(np.uint16).ravel()
    conf8 = np.clip(np.rint(native.confidence_map / 4.0 * 255.0), 0, 255).astype(np.uint8).ravel()
    gige_buffers = [("Range", "Coord3D_ABC32f", 3, range_buf), ("Intensity", "Mono12", 1, mono12),
                    ("Normal", "Coord3D_ABC32f", 3, normal_buf), ("Confidence", "Confidence8", 1, conf8)]
    wire_bytes = sum(b.nbytes for *_, b in gige_buffers)
    pxc_mats = [native.point_cloud_mm, native.normal_map, native.confidence_map[..., None], native.texture[..., None],
                native.point_cloud_mm[..., 2:3]]
    pxc_bytes = sum(m.nbytes for m in pxc_mats)

    def copy_gige():
        return [b.copy() for *_, b in gige_buffers]

    def copy_pxc():
        return [m.copy() for m in pxc_mats]

    def convert_gige():
        # the backend copies each part out of the acquirer's buffer, then decodes and converts
        parts = [Part(n, f, W, H, k, b.copy()) for n, f, k, b in gige_buffers]
        return native_to_scanframe(decode_parts(parts, 4.0, 1, 0.0), intr)

    def convert_pxc():
        return native_to_scanframe(type(native)(point_cloud_mm=native.point_cloud_mm, normal_map=native.normal_map,
                                                confidence_map=native.confidence_map, texture=native.texture,
                                                depth_map_mm=native.depth_map_mm), intr)

    frame = convert_gige()
    valid = int(np.count_nonzero(frame.valid))
    c_g, c_p = _median_s(copy_gige, repeats), _median_s(copy_pxc, repeats)
    t_g, t_p = _median_s(convert_gige, repeats), _median_s(convert_pxc, repeats)
    print(f"scene {name}: {W}x{H} frame, {valid} valid pixels ({valid / (W * H):.1%}); median of {repeats} runs")
    print(f"GigE wire buffers       : {wire_bytes / 2 ** 20:7.1f} MiB")
    print(f"  numpy copy (baseline) : {c_g * 1000:8.1f} ms")
    print(f"  copy + decode + convert: {t_g * 1000:7.1f} ms")
    print(f"  ratio convert / copy  : {t_g / c_g:8.2f}x")
    print(f"PhoXi Control matrices  : {pxc_bytes / 2 ** 20:7.1f} MiB")
    print(f"  numpy copy (baseline) : {c_p * 1000:8.1f} ms")
    print(f"  native_to_scanframe   : {t_p * 1000:8.1f} ms")
    print(f"  ratio convert / copy  : {t_p / c_p:8.2f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
