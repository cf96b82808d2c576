"""``woundscan nbv-eval``: run the NBV planner and the baselines on the simulated bench, print one table."""

from __future__ import annotations

import argparse
import json
import sys

from woundscan.core.errors import ConfigError


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "nbv-eval", help="evaluate the next-best-view planner on the simulated phantoms",
        description="Runs the NBV loop against the PhoXi simulator on every built-in phantom (or the given "
                    "scenes) with calibration error injected, plus the 21-view hemisphere and random "
                    "baselines, and prints views, coverage, accuracy, joint travel, planning time and stop "
                    "reason per method.")
    p.add_argument("--scene", action="append", metavar="NAME_OR_PATH",
                   help="built-in phantom name or scene .ply (repeatable; default: every built-in phantom)")
    p.add_argument("--json", metavar="OUT", help="also write every figure (and the config) to this JSON file")
    p.add_argument("--seed", type=int, default=0, help="seed of phantoms, bench errors, noise, baselines")
    res = p.add_mutually_exclusive_group()
    res.add_argument("--half", dest="resolution", action="store_const", const="half",
                     help="scan at 1032x772 (default)")
    res.add_argument("--full", dest="resolution", action="store_const", const="full", help="scan at 2064x1544")
    p.set_defaults(resolution="half")
    p.add_argument("--no-baselines", action="store_true", help="only run the NBV planner")
    p.add_argument("--max-views", type=int, default=None, help="NBV view budget (default: planner config)")
    p.add_argument("--nv-mode", choices=("gain", "seed", "surface"), default=None,
                   help="what Nv counts: 'surface' (default: the predicted missing surface a view would measure), "
                        "'gain' (frontier points, open DPlane cells and grazing points a view would add) or "
                        "'seed' (seed 001's literal frontier + edge points)")
    p.add_argument("--planner", action="append", default=[], metavar="FIELD=VALUE",
                   help="set a planner config field (repeatable; VALUE is JSON, e.g. step_radius_m=0 turns the "
                        "step targets off, reachability='{\"max_ik_calls\": 200}')")
    p.add_argument("--eval", action="append", default=[], metavar="FIELD=VALUE",
                   help="set an evaluation field (repeatable; VALUE is JSON), e.g. the injected errors one at a "
                        "time: hand_eye_translation_m=0 hand_eye_rotation_deg=0, or joint_offset_sigma_deg=0")
    p.add_argument("--reference-directions", type=int, default=None,
                   help="directions of the dense reachable-visible view set (default 150)")
    p.add_argument("--quiet", action="store_true", help="no progress lines, only the table")
    p.set_defaults(func=run)


def _field_values(items: list[str], flag: str) -> dict:
    """``FIELD=JSON`` strings → a dict; the config's own validation then names a wrong field or value."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"{flag} expects FIELD=VALUE, got {item!r}")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError as e:
            raise ConfigError(f"{flag} {key}: VALUE must be JSON ({e})") from e
    return out


def run(args: argparse.Namespace) -> int:
    from woundscan.acquisition.simbench.nbv_eval import EvalConfig, format_table, run_eval, write_json
    from woundscan.nbv.planner import PlannerConfig

    if args.seed < 0:
        raise ConfigError(f"--seed must be >= 0, got {args.seed}")
    planner_kw = {}
    if args.max_views is not None:
        planner_kw["max_views"] = args.max_views
    if args.nv_mode is not None:
        planner_kw["nv_mode"] = args.nv_mode
    planner_kw.update(_field_values(args.planner, "--planner"))
    kw = {"resolution": args.resolution, "seed": args.seed, "baselines": not args.no_baselines}
    extra = _field_values(args.eval, "--eval")
    if "planner" in extra:
        raise ConfigError("--eval planner=...: set planner fields with --planner FIELD=VALUE")
    kw.update(extra)
    if args.reference_directions is not None:
        kw["reference_directions"] = args.reference_directions
    from woundscan.core.config import validate

    cfg = validate(EvalConfig, {**kw, "planner": validate(PlannerConfig, planner_kw, "nbv-eval").model_dump()},
                   "nbv-eval")

    def log(msg: str) -> None:
        if not args.quiet:
            print(msg, file=sys.stderr, flush=True)

    reports = run_eval(args.scene, cfg, log)
    print(format_table(reports))
    if args.json:
        write_json(args.json, reports, cfg)
        log(f"wrote {args.json}")
    return 0
