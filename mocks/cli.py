"""``woundscan sim …``: tools for the simulated bench.

``woundscan sim phantoms`` lists the built-in phantoms with their ground truth.
``woundscan sim snapshot`` renders one PhoXi scan and one vision-module RGB-D frame of any scene
(built-in name or scene file) and writes standard files a user can open without woundscan:
``scan.ply`` (valid points, base frame, metres, normals + intensity), ``color.png``,
``depth.png`` (uint16 mm) and ``meta.json`` (true and nominal poses, intrinsics, timing).

The snapshot goes through the same async ``Scanner`` / ``RgbdCamera`` API the daemon uses, with
the simulated scan duration switched off (``time_scale = 0``): a snapshot is for looking, not timing.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from woundscan.core.errors import ConfigError
from woundscan.core.transforms import apply, pose_error, rotate

DEFAULT_STANDOFF_M = 0.65


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("sim", help="simulated bench: list phantoms, render snapshots",
                              description=__doc__.split("\n\n")[0])
    sp = p.add_subparsers(dest="sim_command", metavar="SIM_COMMAND")
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])

    ph = sp.add_parser("phantoms", help="list the built-in phantoms and their ground truth")
    ph.add_argument("--json", action="store_true", help="machine-readable output")
    ph.set_defaults(func=cmd_phantoms)

    sn = sp.add_parser("snapshot", help="render one PhoXi scan + one RGB-D frame of a scene to files")
    sn.add_argument("--scene", required=True, metavar="NAME_OR_PATH",
                    help="built-in phantom name (see 'woundscan sim phantoms') or a scene .ply file")
    sn.add_argument("--out", required=True, type=Path, metavar="DIR", help="output directory (created)")
    pose = sn.add_mutually_exclusive_group()
    pose.add_argument("--look-at", nargs=3, type=float, metavar=("X", "Y", "Z"),
                      help="target point, base frame, m (default: the scene's start_look_at)")
    pose.add_argument("--joints", nargs=7, type=float, metavar="Q",
                      help="place the arm at these 7 joint positions (rad) instead of a look-at pose")
    sn.add_argument("--standoff", type=float, default=None, metavar="M",
                    help=f"scanner-to-target distance for a look-at pose (default {DEFAULT_STANDOFF_M} m)")
    sn.add_argument("--view-normal", nargs=3, type=float, metavar=("NX", "NY", "NZ"),
                    help="direction from the target to the scanner (default: the scene's wound normal, "
                         "else straight down)")
    sn.add_argument("--seed", type=int, default=0, help="seed of phantom texture, calibration error and noise")
    sn.add_argument("--half", action="store_true", help="PhoXi 1032x772 instead of 2064x1544")
    sn.add_argument("--perfect-calibration", action="store_true",
                    help="no injected hand-eye / colour-depth / kinematic error (true == nominal)")
    sn.set_defaults(func=cmd_snapshot)


def _phantoms_module():
    try:
        import woundscan.mocks.phantoms as phantoms
    except ModuleNotFoundError as e:
        if e.name and e.name.startswith("woundscan.mocks.phantoms"):
            raise ConfigError("the built-in phantoms (woundscan.mocks.phantoms) are not part of this build") from e
        raise
    return phantoms


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    return x


def cmd_phantoms(args: argparse.Namespace) -> int:
    phantoms = _phantoms_module()

    def f(v: Any, nd: int) -> str:
        return "-" if v is None else f"{float(v):.{nd}f}"

    if not args.json:
        print(f"{'name':<22} {'perimeter mm':>12} {'area mm²':>10} {'volume mm³':>11} {'depth mm':>9} "
              f"{'seed views':>10}  description", flush=True)
    rows = []
    for info in phantoms.list_phantoms():
        # each phantom is built (and its ground truth measured) on first use: print as we go
        gt = phantoms.build_phantom(info.name).ground_truth
        row = {"name": info.name, "description": info.description, "body_part": info.body_part,
               "ground_truth": {k: gt.get(k) for k in ("perimeter_mm", "area_mm2", "volume_mm3", "max_depth_mm")},
               "reference": info.reference, "reference_source": info.reference_source,
               "seed_view_count": info.seed_view_count}
        rows.append(row)
        if not args.json:
            g = row["ground_truth"]
            print(f"{info.name:<22} {f(g['perimeter_mm'], 1):>12} {f(g['area_mm2'], 1):>10} "
                  f"{f(g['volume_mm3'], 0):>11} {f(g['max_depth_mm'], 1):>9} {info.seed_view_count:>10}  "
                  f"{info.description}", flush=True)
    if args.json:
        print(json.dumps(_jsonable(rows), indent=2))
    else:
        print("ground truth is measured on each phantom's mesh; 'woundscan sim phantoms --json' adds the "
              "published reference values")
    return 0


def cmd_snapshot(args: argparse.Namespace) -> int:
    from woundscan.mocks.phoxi_sim import PhoxiSim, PhoxiSimConfig
    from woundscan.mocks.vision_sim import VisionModuleSim, VisionSimConfig
    from woundscan.mocks.world import SimErrorConfig, SimWorld, make_world

    if args.joints is not None and (args.standoff is not None or args.view_normal is not None):
        raise ConfigError("--standoff/--view-normal describe a look-at pose; they cannot be combined with --joints")
    standoff = DEFAULT_STANDOFF_M if args.standoff is None else float(args.standoff)
    if not 0.05 <= standoff <= 3.0:
        raise ConfigError(f"--standoff = {standoff}: must be between 0.05 and 3.0 m")
    scene = _phantoms_module().resolve_scene(args.scene, args.seed)
    errors = SimErrorConfig.none() if args.perfect_calibration else SimErrorConfig()

    fk_nominal = None
    if args.joints is not None:
        try:
            from woundscan.drivers.kinova.kinematics import Gen3Kinematics
        except ImportError as e:
            raise ConfigError(f"--joints needs the Gen3 kinematic model (woundscan.drivers.kinova.kinematics): {e}") from e
        fk_nominal = Gen3Kinematics().fk
    world = make_world(scene, errors, args.seed, fk=fk_nominal)

    if args.joints is not None:
        q = np.asarray(args.joints, dtype=np.float64)
        world.set_joint_positions(q)
        T_bf_nominal = fk_nominal(q)
        pose_desc: dict[str, Any] = {"mode": "joints", "q_rad": q.tolist()}
    else:
        target = np.asarray(args.look_at if args.look_at is not None else scene.start_look_at, dtype=np.float64)
        normal = args.view_normal if args.view_normal is not None else scene.ground_truth.get("wound_normal_base")
        T_bs = SimWorld.scanner_pose_looking_at(target, standoff, normal)
        T_bf_nominal = world.flange_for_scanner_pose(T_bs, nominal=True)
        world.set_T_base_flange(T_bf_nominal)  # commanded = reached; the calibration error is in the sensors
        pose_desc = {"mode": "look_at", "look_at": target.tolist(), "standoff_m": standoff,
                     "view_normal": None if normal is None else np.asarray(normal, dtype=float).tolist()}

    phoxi = PhoxiSim(world, PhoxiSimConfig(resolution="half" if args.half else "full", time_scale=0.0))
    camera = VisionModuleSim(world, VisionSimConfig(time_scale=0.0))
    t0 = time.perf_counter()
    scan, rgbd = asyncio.run(_acquire(phoxi, camera))
    wall_s = time.perf_counter() - t0

    nominal = world.nominal_poses(T_bf_nominal)
    truth = world.snapshot()
    out: Path = args.out
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ConfigError(f"--out {out}: cannot create the output directory: {e.strerror}") from None
    n_points = _write_scan_ply(out / "scan.ply", scan, nominal["T_base_scanner"])
    _write_images(out, rgbd)

    def pose_pair(key: str, true_T: np.ndarray) -> dict[str, Any]:
        dt, dr = pose_error(nominal[key], true_T)
        return {"true": true_T.tolist(), "nominal": nominal[key].tolist(),
                "error_translation_m": dt, "error_rotation_rad": dr}

    meta = {
        "format": "woundscan-sim-snapshot/1",
        "scene": {"name": scene.name, "source": scene.source, "start_look_at": list(map(float, scene.start_look_at)),
                  "ground_truth": _jsonable({k: v for k, v in scene.ground_truth.items() if k != "rim_base"})},
        "seed": args.seed,
        "pose": pose_desc,
        "calibration_errors": errors.model_dump(),
        "T_base_flange": pose_pair("T_base_flange", truth.T_base_flange),
        "T_base_scanner": pose_pair("T_base_scanner", truth.T_base_scanner),
        "T_base_color": pose_pair("T_base_color", truth.T_base_color),
        "T_base_depth": pose_pair("T_base_depth", truth.T_base_depth),
        "calibration_nominal": world.calib_nominal.to_dict(),
        "calibration_true": world.calib_true.to_dict(),
        "scanner": {"intrinsics": scan.intrinsics.to_dict(), "valid_points": n_points,
                    "timestamp": scan.timestamp, "frame_id": scan.frame_id,
                    "render_timing_s": {k: v for k, v in phoxi.last_timing.items() if k.endswith("_s")}},
        "camera": {"color_intrinsics": rgbd.color_intrinsics.to_dict(),
                   "depth_intrinsics": rgbd.depth_intrinsics.to_dict(),
                   "color_timestamp": rgbd.color_timestamp, "depth_timestamp": rgbd.depth_timestamp,
                   "light": camera.last_light, "render_timing_s": camera.last_timing},
        "files": {"scan.ply": "valid PhoXi points in the base frame (m) through the NOMINAL T_base_scanner "
                              "(what the station computes), with normals and intensity 0..1",
                  "color.png": "vision-module colour, RGB 8-bit", "depth.png": "vision-module depth, uint16 mm, 0 = none",
                  "meta.json": "this file"},
        "wall_time_s": wall_s,
    }
    (out / "meta.json").write_text(json.dumps(_jsonable(meta), indent=2), encoding="utf-8")
    if n_points == 0:
        print("warning: the scanner measured nothing from this pose (nothing in its 0.458-1.118 m range?)",
              file=sys.stderr)
    print(f"snapshot of {scene.name}: {n_points} scan points, colour {rgbd.color.shape[1]}x{rgbd.color.shape[0]}, "
          f"depth {rgbd.depth.shape[1]}x{rgbd.depth.shape[0]} ({int(np.count_nonzero(rgbd.depth))} px) "
          f"in {wall_s:.2f} s -> {out}")
    return 0


async def _acquire(phoxi, camera):
    await phoxi.connect()
    await camera.connect()
    try:
        # render both sensors at once, like the station does (the PhoXi in its own thread)
        return await asyncio.gather(phoxi.scan(timeout_s=60.0), camera.capture(timeout_s=30.0, max_age_s=1.0))
    finally:
        await camera.close()
        await phoxi.close()


def _write_scan_ply(path: Path, scan, T_base_scanner: np.ndarray) -> int:
    """Binary PLY: x y z (m, base frame), nx ny nz, red green blue (grey = intensity), intensity (0..1).

    Written with plyfile (Open3D refuses to write an empty cloud, and a scan can be empty); Open3D,
    trimesh, MeshLab and CloudCompare all read it.
    """
    from plyfile import PlyData, PlyElement

    pts, nrm, inten = scan.valid_points()
    p_base = apply(T_base_scanner, pts)
    n_base = rotate(T_base_scanner, np.nan_to_num(nrm, nan=0.0))
    grey = np.clip(np.rint(inten * 255.0), 0, 255).astype(np.uint8)
    v = np.empty(len(p_base), dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("nx", "f4"), ("ny", "f4"),
                                     ("nz", "f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1"),
                                     ("intensity", "f4")])
    for i, k in enumerate(("x", "y", "z")):
        v[k] = p_base[:, i]
    for i, k in enumerate(("nx", "ny", "nz")):
        v[k] = n_base[:, i]
    v["red"] = v["green"] = v["blue"] = grey
    v["intensity"] = inten
    try:
        PlyData([PlyElement.describe(v, "vertex")], text=False).write(str(path))
    except OSError as e:
        raise ConfigError(f"{path}: cannot write the point cloud: {e.strerror}") from None
    return int(len(p_base))


def _write_images(out: Path, rgbd) -> None:
    import cv2

    if not cv2.imwrite(str(out / "color.png"), cv2.cvtColor(rgbd.color, cv2.COLOR_RGB2BGR)):
        raise ConfigError(f"{out / 'color.png'}: cannot write the colour image")
    if not cv2.imwrite(str(out / "depth.png"), rgbd.depth):
        raise ConfigError(f"{out / 'depth.png'}: cannot write the depth image")
