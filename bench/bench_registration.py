"""Registration and model benchmarks (never part of the tests).

1. Registration on the PhoXi M simulator over a built-in phantom, with the sim's hand-eye error
   (1 mm / 0.2°) plus per-view pose noise: our pipeline (prior check, RANSAC only when needed,
   10/5/2 mm ICP with the final stage on the fine scan, pose graph, prior anchoring with
   hand-eye self-calibration) against the seed's plain pipeline measured in the same run
   (RANSAC on every view, ICP 10 → 5 mm, pose graph, model fixed by the first view). Prints per-view
   time and pose error at the wound, the fused cloud's accuracy and coverage, and the ratios.
2. Point classification and fusion time against model size (50k / 150k / 300k points), against
   the per-point radius search a straightforward implementation would do (Open3D
   ``search_radius_vector_3d`` in a loop, measured on a subset and scaled).

    .venv/bin/python -m bench.bench_registration [--phantom NAME] [--views N] [--sizes 50000,150000,300000]
"""

from __future__ import annotations

import argparse
import math
import sys
import time

import numpy as np


def _views_around(center, normal, n_views: int, tilt_deg: float = 25.0):
    from woundscan.core.transforms import look_at

    n = np.asarray(normal, float) / np.linalg.norm(normal)
    a = np.cross(n, [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    dirs = [n]
    for t in np.linspace(0, 2 * math.pi, n_views - 1, endpoint=False):
        dirs.append(math.cos(math.radians(tilt_deg)) * n + math.sin(math.radians(tilt_deg))
                    * (math.cos(t) * a + math.sin(t) * b))
    return [look_at(np.asarray(center) + 0.65 * d, center, up_hint=(1.0, 0.0, 0.0)) for d in dirs[:n_views]]


def bench_registration(phantom: str, n_views: int, seed: int) -> None:
    from woundscan.drivers.phoxi.convert import native_to_scanframe
    from woundscan.core.transforms import apply, inv, perturb
    from woundscan.mocks.phantoms import build_phantom, phantom_geometry
    from woundscan.mocks.phoxi_sim import PhoxiSim, PhoxiSimConfig
    from woundscan.mocks.world import SimErrorConfig, make_world
    from woundscan.nbv.convert import scan_to_view
    from woundscan.nbv.metrics import GroundTruth, accuracy, coverage, visible_surface_mask
    from woundscan.nbv.model import ModelConfig, ReconstructionModel
    from woundscan.nbv.registration import RegistrationConfig
    from woundscan.nbv.types import Box

    scene = build_phantom(phantom, seed)
    geo = phantom_geometry(phantom, seed)
    c = geo.wound_center_base
    world = make_world(scene, SimErrorConfig(joint_offset_sigma_deg=0.0), seed=seed, fk=lambda q: np.eye(4))
    sim = PhoxiSim(world, PhoxiSimConfig(resolution="half", time_scale=0.0))
    lo = np.minimum(geo.rim_base.min(axis=0) - 0.005, c - 0.03)
    hi = np.maximum(geo.rim_base.max(axis=0) + 0.005, c + 0.005)
    rng = np.random.default_rng(seed)
    shots = []
    for T_cmd in _views_around(c, geo.wound_normal_base, n_views):
        world.set_T_base_flange(world.flange_for_scanner_pose(T_cmd, nominal=True))
        frame = native_to_scanframe(sim.render(), sim.intrinsics)
        # measured-joint noise on top of the hand-eye error: 0.2 mm / 0.02° per view
        shots.append((frame, perturb(T_cmd, 0.0002, math.radians(0.02), rng), world.T_base_scanner_true.copy()))
    truth = GroundTruth.from_scene(scene)
    samples = truth.wound_samples(0.0005, seed)

    seed_cfg = RegistrationConfig(prior_min_fitness=1.0, icp_distances_m=(0.010,), final_distance_m=0.005,
                                  max_inlier_rmse_m=0.005, anchor="first_view")
    configs = {"seed pipeline": seed_cfg, "woundscan": RegistrationConfig()}
    summary = {}
    for label, rc in configs.items():
        model = ReconstructionModel(Box(lo, hi), ModelConfig(registration=rc))
        times, errs = [], []
        for k, (frame, T_prior, T_true) in enumerate(shots):
            view = scan_to_view(frame, k, T_prior)
            t0 = time.perf_counter()
            r = model.add_view(view)
            times.append(time.perf_counter() - t0)
            if not r.accepted:
                print(f"  [{label}] view {k} rejected: {r.reason}")
        for v, (_, _, T_true) in zip(model.views, [s for s, r in zip(shots, model.results) if r.accepted]):
            errs.append(float(np.linalg.norm(apply(v.T_base_scanner, apply(inv(T_true), c)) - c)))
        cloud = model.fused_cloud(0.001)
        acc = accuracy(cloud.points, truth, model.voi)
        seen = visible_surface_mask(samples, truth, [s[2] for s in shots], sim.intrinsics, max_incidence_deg=70.0)
        cov = coverage(samples, cloud.points, mask=seen)
        summary[label] = (np.mean(times), np.max(errs), acc.rms_m, cov.at(0.001))
        print(f"  [{label}] add_view mean {np.mean(times):.2f} s (max {np.max(times):.2f} s) | wound error per view "
              f"max {np.max(errs) * 1e3:.3f} mm | accuracy RMS {acc.rms_m * 1e3:.3f} mm p95 {acc.p95_m * 1e3:.3f} mm "
              f"| coverage@1mm of visible {cov.at(0.001):.3f} (@0.5 {cov.at(0.0005):.3f}, @2 {cov.at(0.002):.3f})")
        if model.registration.last_anchor is not None and label == "woundscan":
            a = model.registration.last_anchor
            print(f"  [{label}] hand-eye estimated: {a.hand_eye_estimated}, inlier views {a.inliers}")
    s, o = summary["seed pipeline"], summary["woundscan"]
    print(f"ratio woundscan/seed: time {o[0] / s[0]:.2f}x, wound error {o[1] / max(s[1], 1e-12):.3f}x, "
          f"accuracy RMS {o[2] / s[2]:.3f}x, coverage@1mm {o[3] / max(s[3], 1e-12):.3f}x")


def _surface(n_points: int, seed: int) -> np.ndarray:
    """A wavy surface sampled one point per 1 mm voxel, ``n_points`` of them."""
    side = int(math.ceil(math.sqrt(n_points)))
    g = (np.arange(side) + 0.5) * 0.001
    X, Y = np.meshgrid(g, g)
    rng = np.random.default_rng(seed)
    P = np.column_stack([X.ravel(), Y.ravel(), 0.004 * np.sin(X.ravel() * 60) * np.cos(Y.ravel() * 45)])
    P[:, :2] += rng.uniform(-0.0005, 0.0005, (len(P), 2))
    hole = np.hypot(P[:, 0] - g.mean(), P[:, 1] - g.mean()) < 0.01  # something to find a frontier on
    return P[~hole][:n_points]


def bench_classify(sizes: list[int], seed: int) -> None:
    import open3d as o3d

    from woundscan.nbv.classify import ClassifyConfig, classify_points

    cfg = ClassifyConfig()
    for n in sizes:
        P = _surface(n, seed)
        t0 = time.perf_counter()
        classes, counts = classify_points(P, None, cfg)
        dt = time.perf_counter() - t0
        # the per-point alternative: one Open3D radius search per point (on a subset, scaled)
        tree = o3d.geometry.KDTreeFlann(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P)))
        sub = P[:: max(1, len(P) // 5000)]
        t1 = time.perf_counter()
        for p in sub:
            tree.search_radius_vector_3d(p, cfg.radius_m)
        loop = (time.perf_counter() - t1) / len(sub) * len(P) * 3  # density + core + outlier counts
        print(f"  classify {len(P):>7d} points: {dt:.3f} s ({dt / len(P) * 1e6:.2f} µs/point); per-point "
              f"radius-search loop ≈ {loop:.2f} s → ratio {loop / dt:.1f}x; "
              f"frontier {int(np.sum(classes == 1))}, mean neighbours {counts.mean():.1f}")


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="bench_registration", description=__doc__.split("\n\n")[0])
    ap.add_argument("--phantom", default="seymour-stage3")
    ap.add_argument("--views", type=int, default=5)
    ap.add_argument("--sizes", default="50000,150000,300000")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--skip-registration", action="store_true")
    args = ap.parse_args(argv)
    import open3d as o3d

    print(f"Open3D {o3d.__version__}, {o3d.utility.get_max_threads()} threads")
    if not args.skip_registration:
        print(f"registration on {args.phantom}, {args.views} views (PhoXi sim, half resolution):")
        bench_registration(args.phantom, args.views, args.seed)
    print("point classes vs model size:")
    bench_classify([int(s) for s in args.sizes.split(",")], args.seed)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
