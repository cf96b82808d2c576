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
    from woundscan.acquisition.station.calibrate import CalibrationError, HandEyeCalibration, HandEyeConfig, calibration_toml
    from woundscan.acquisition.commands.scan import _check_scene_arg, _overrides, _with_station
    from woundscan.acquisition.settings import load_config
    from woundscan.core.transforms import pose_error

    _check_scene_arg(args.scene)
    if args.save is not None and args.save.exists() and not args.force:
        raise ConfigError(f"--save {args.save}: file exists (use --force to replace it)")
    if not 4 <= args.poses <= 60:
        raise ConfigError(f"--poses {args.poses}: between 4 and 60 views (the first scan's pose included)")
    cfg = load_config(args.config, _overrides(args))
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
        return result

    try:
        result = asyncio.run(_with_station(cfg, body, quiet=args.quiet))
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
    if result.sim_truth:
        t = result.sim_truth
        print(f"  sim: error to the bench's true calibration {t['error_before_mm']:.3f} mm / "
              f"{t['error_before_deg']:.3f}° before, {t['error_after_mm']:.3f} mm / {t['error_after_deg']:.3f}° after")
    if args.json:
        Path(args.json).write_text(json.dumps(result.as_dict(), indent=2))
    if result.ok and args.save is not None:
        args.save.write_text(calibration_toml(result.T_flange_scanner))
        args.save.chmod(0o644)
        print(f"  written: {args.save} (add it to the station config's [calibration])")
    return 0 if result.ok else 1


def register(subparsers) -> None:
    from woundscan.acquisition.commands.scan import _common

    p = subparsers.add_parser("calibrate", help="measure the PhoXi hand-eye calibration (simulated bench by default)")
    _common(p)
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
