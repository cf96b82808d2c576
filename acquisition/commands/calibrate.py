"""``woundscan calibrate``: measure the PhoXi's hand-eye calibration at the station (``woundscan.acquisition.station.calibrate``).

On the simulated bench the scene is a phantom and the summary also says how far the nominal and the
new calibration are from the bench's true (injected) one. ``--save FILE`` writes a ``[calibration]``
TOML section; add it to the station config (or pass it with ``--config``) and scans use it.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
from pathlib import Path

from woundscan.core.errors import ConfigError
from woundscan.drivers.priority import raise_priority, set_realtime


def run_calibrate(args: argparse.Namespace) -> int:
    import numpy as np

    from woundscan.acquisition.station.calibrate import CalibrationError, HandEyeCalibration, HandEyeConfig, calibration_toml
    from woundscan.acquisition.commands.scan import check_scene_arg, config_overrides, with_station
    from woundscan.acquisition.settings import load_config
    from woundscan.core.transforms import pose_error

    check_scene_arg(args.scene)
    if args.save is not None and args.save.exists() and not args.force:
        raise ConfigError(f"--save {args.save}: file exists (use --force to replace it)")
    if not 4 <= args.poses <= 60:
        raise ConfigError(f"--poses {args.poses}: between 4 and 60 views (the first scan's pose included)")
    cfg = load_config(args.config, config_overrides(args))
    if cfg.mode == "hardware" and not args.no_patient:
        # the views circle the scene at 0.6 m with tilts and rolls no scan would use: never with a patient
        raise ConfigError("calibrate moves the arm round whatever is in front of the scanner; confirm with "
                          "--no-patient that nobody is on the bed (use a rigid calibration object)")
    try:
        hc = HandEyeConfig(poses=args.poses, method=args.method, max_residual_mm=args.max_residual_mm)
    except ValueError as e:
        raise ConfigError(f"--max-residual-mm {args.max_residual_mm}: {e.errors()[0]['msg']}") from None
    raise_priority(cfg.station.nice, "woundscan calibrate", quiet=cfg.mode == "sim")
    set_realtime(cfg.station.realtime_priority, "woundscan calibrate")
    say = (lambda s: None) if args.quiet else (lambda s: print(f"  {s}", flush=True))

    async def body(daemon, bench):
        try:
            result = await HandEyeCalibration(daemon._context(), hc, say).run()
        except asyncio.CancelledError:
            raise
        if bench is not None:
            true_X = bench.devices.world.calib_true.T_flange_scanner
            b_t, b_r = pose_error(result.T_flange_scanner_before, true_X)
            a_t, a_r = pose_error(result.T_flange_scanner, true_X)
            result.sim_truth = {"error_before_mm": b_t * 1e3, "error_before_deg": math.degrees(b_r),
                                "error_after_mm": a_t * 1e3, "error_after_deg": math.degrees(a_r)}
            kc = result.kinematic
            off = getattr(bench.devices.world, "joint_offsets_rad", None)
            if kc is not None and kc.ok and off is not None:
                off = np.asarray(off, dtype=np.float64)
                # the last joint's zero is absorbed by the hand-eye as a roll about that joint's axis,
                # the same at every q: compare the hand-eye with the true one so rolled
                q0 = result.views[0].q
                no7 = off.copy()
                no7[6] = 0.0
                from woundscan.drivers.kinova.kinematics import Gen3Kinematics

                nom = Gen3Kinematics(bench.devices.world.calib_nominal)
                X_seen = np.linalg.inv(nom.fk(q0 + no7)) @ nom.fk(q0 + off) @ true_X
                s_t, s_r = pose_error(result.T_flange_scanner, X_seen)
                obs = [i for i in range(7) if f"joint_{i + 1}_zero" in kc.observable]
                err = kc.joint_offsets_rad[obs] - off[obs]
                result.sim_truth.update({
                    "error_after_with_last_joint_mm": s_t * 1e3, "error_after_with_last_joint_deg": math.degrees(s_r),
                    "joint_offsets_true_deg": np.degrees(off).tolist(),
                    "joint_offsets_rms_deg": float(np.degrees(np.sqrt(np.mean(off[obs] ** 2)))) if obs else 0.0,
                    "joint_offsets_error_rms_deg": float(np.degrees(np.sqrt(np.mean(err ** 2)))) if obs else 0.0})
        return result

    try:
        result = asyncio.run(with_station(cfg, body, quiet=args.quiet))
    except CalibrationError as e:
        print(f"woundscan calibrate: failed: {e}")
        return 1
    used = sum(v.used for v in result.views)
    print(f"hand-eye calibration ({result.method}): {'OK' if result.ok else 'NOT ACCEPTED'}"
          + (f" ({result.reason})" if result.reason else ""))
    print(f"  views: {used} used of {len(result.views)} scanned; rotation spread {result.rotation_spread_deg:.1f}°; "
          f"{result.time_s:.1f} s")
    print(f"  change from the configured calibration: {result.change_mm:.3f} mm / {result.change_deg:.3f}°")
    print(f"  median view residual: {result.median_residual_mm:.3f} mm / {result.median_residual_deg:.4f}°; "
          f"cross-check (other solver): {result.cross_check_mm:.3f} mm / {result.cross_check_deg:.4f}°")
    kc = result.kinematic
    if kc is not None:
        print(f"  joint zeros {'fitted' if kc.ok else 'NOT fitted'} with the hand-eye"
              + (f" ({kc.reason})" if kc.reason else "") + f": observable {', '.join(kc.observable)}; "
              f"not observable from these poses (held): {', '.join(kc.not_observable) or 'none'}")
        print("  joint offsets (deg): " + " ".join(f"{math.degrees(x):+.4f}" for x in kc.joint_offsets_rad)
              + (" (before: " + " ".join(f"{math.degrees(x):+.4f}" for x in result.joint_offsets_before_rad) + ")"
                 if result.joint_offsets_before_rad is not None and np.any(result.joint_offsets_before_rad) else ""))
        print(f"  singular values (parameter units 0.01°/0.1 mm): {kc.singular_values[0]:.3g} .. "
              f"{kc.singular_values[-1]:.3g}")
        print("  residual per view, mm (hand-eye only -> with joint zeros): " + "  ".join(
            f"{b[0]:.3f}->{a[0]:.3f}" for b, a in zip(kc.residual_before, kc.residual_after)))
    if result.sim_truth:
        t = result.sim_truth
        print(f"  sim: error to the bench's true calibration {t['error_before_mm']:.3f} mm / "
              f"{t['error_before_deg']:.3f}° before, {t['error_after_mm']:.3f} mm / {t['error_after_deg']:.3f}° after")
        if "joint_offsets_error_rms_deg" in t:
            print(f"  sim: hand-eye with the last joint's zero {t['error_after_with_last_joint_mm']:.3f} mm / "
                  f"{t['error_after_with_last_joint_deg']:.4f}°; observable joint zeros: RMS error "
                  f"{t['joint_offsets_error_rms_deg']:.4f}° of RMS {t['joint_offsets_rms_deg']:.4f}° injected")
    if args.json:
        Path(args.json).write_text(json.dumps(result.as_dict(), indent=2))
    if result.ok and args.save is not None:
        args.save.write_text(calibration_toml(result.T_flange_scanner,
                                              kc.joint_offsets_rad if kc is not None and kc.ok else None))
        args.save.chmod(0o644)
        print(f"  written: {args.save} (add it to the station config's [calibration])")
    return 0 if result.ok else 1


def register(subparsers) -> None:
    from woundscan.acquisition.commands.scan import add_common_args

    p = subparsers.add_parser("calibrate", help="measure the PhoXi hand-eye calibration (simulated bench by default)")
    add_common_args(p)
    p.add_argument("--poses", type=int, default=10, help="views to visit (4–60)")
    p.add_argument("--method", default="park", choices=["park", "tsai", "horaud", "andreff", "daniilidis"],
                   help="OpenCV hand-eye solver")
    p.add_argument("--max-residual-mm", type=float, default=0.5, metavar="MM",
                   help="refuse the result when the median view residual exceeds this (default 0.5); an arm "
                        "whose joint zeros are off leaves residuals a hand-eye cannot explain (the bench "
                        "injects 0.02° per joint: median residuals of 0.4-0.51 mm)")
    p.add_argument("--save", type=Path, default=None, metavar="FILE", help="write the result as a [calibration] TOML section")
    p.add_argument("--force", action="store_true", help="replace --save FILE if it exists")
    p.add_argument("--no-patient", action="store_true",
                   help="hardware station: confirm that nobody is on the bed (required there)")
    p.add_argument("--json", type=Path, default=None, help="also write the result and every view as JSON")
    p.set_defaults(func=run_calibrate)
