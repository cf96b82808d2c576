"""Phantom builds and colour detection: build time and size per phantom (cold vs cached), and the
colour detector's latency with its lookup table versus direct per-pixel nearest-prototype search.

    .venv/bin/python -m bench.bench_phantoms [--phantoms NAME ...] [--repeat N]
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np


def _best(fn, repeat: int) -> float:
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main(argv: list[str]) -> int:
    from woundscan.acquisition.station.detection import ColorWoundDetector, rgb_to_lab
    from woundscan.core.types import VISION_COLOR_1280x720
    import woundscan.mocks.phantoms as phantoms
    from woundscan.mocks.phantoms import build_phantom, phantom_names
    from woundscan.mocks.phantoms.preview import PreviewCamera, view_pose

    ap = argparse.ArgumentParser(prog="bench_phantoms", description=__doc__.split("\n\n")[0])
    ap.add_argument("--phantoms", nargs="*", default=phantom_names())
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)

    print("phantom                  cold s (wall / cpu)   cached s   ratio   triangles   vertices    P mm     A mm2     V mm3")
    for name in args.phantoms:
        phantoms._cache.pop((name, 0), None)
        c0 = time.process_time()
        cold = _best(lambda: build_phantom(name), 1)  # builds and fills the cache
        cpu = time.process_time() - c0
        cached = _best(lambda: build_phantom(name), args.repeat)
        s = build_phantom(name)
        gt = s.ground_truth
        print(f"{name:24s} {cold:9.2f} / {cpu:5.2f} {cached:14.4f} {cold / cached:7.0f} {len(s.triangles):11d} "
              f"{len(s.vertices):10d} {gt['perimeter_mm']:7.1f} {gt['area_mm2']:9.1f} {gt['volume_mm3']:9.1f}")

    det = ColorWoundDetector()
    scene = build_phantom("seymour-stage4")
    cam = PreviewCamera(scene)
    frame = cam.render(view_pose(scene, 0.40, np.radians(15), 0.0), VISION_COLOR_1280x720)
    c0 = time.process_time()
    lut_s = _best(lambda: det.detect(frame.rgb), args.repeat)
    lut_cpu = (time.process_time() - c0) / args.repeat

    def direct() -> None:
        # baseline: the same classification without the lookup table, every pixel vs every prototype
        img = det._prepare(frame.rgb)
        lab = rgb_to_lab(img).reshape(-1, 3)
        det._nearest(lab)

    direct_s = _best(direct, args.repeat)
    print(f"colour detector, 1280x720 (process width {det.config.process_width}): detect() with LUT "
          f"{lut_s * 1e3:.1f} ms (cpu {lut_cpu * 1e3:.1f} ms); classification alone without LUT {direct_s * 1e3:.1f} ms; "
          f"ratio {direct_s / lut_s:.1f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
