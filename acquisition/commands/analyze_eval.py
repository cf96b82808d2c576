"""``woundscan analyze-eval``: the offline analysis against the built-in phantoms' ground truth
(``woundscan.acquisition.simbench.analysis_eval``): a synthetic tier from the meshes and an
end-to-end tier through the simulated bench, one table beside seed 000's published errors."""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser("analyze-eval", help="errors of the wound analysis on the built-in phantoms (sim)",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("--phantom", action="append", default=None,
                   help="phantom name (repeatable; default: all six, `woundscan sim phantoms`)")
    p.add_argument("--seeds", default="0,1,2", help="end-to-end seeds, comma-separated (default 0,1,2)")
    p.add_argument("--tier", choices=("all", "synthetic", "end-to-end"), default="all")
    p.add_argument("--e2e-phantom", action="append", default=None,
                   help="phantoms for the end-to-end tier only (default: the --phantom list)")
    p.add_argument("--inflate-mm", type=float, default=1.5, help="synthetic: wound label grown by (default 1.5)")
    p.add_argument("--noise-mm", type=float, default=0.3, help="synthetic: point noise along the normal (0.3)")
    p.add_argument("--flip", type=float, default=0.05, help="synthetic: label flip rate near the boundary (0.05)")
    p.add_argument("--workdir", type=Path, default=None, help="where bundles go (default: a temporary directory)")
    p.add_argument("--json", type=Path, default=None, help="also write the runs and the summary as JSON")
    p.add_argument("--config", type=Path, default=None,
                   help="end-to-end: the station config the scans run with (e.g. bench.toml, whose timing limits "
                        "a shared host sustains; default: the product's)")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from woundscan.acquisition.simbench import analysis_eval as ev

    phantom_names = ev.phantom_names
    names = args.phantom or phantom_names()
    unknown = [n for n in names + (args.e2e_phantom or []) if n not in phantom_names()]
    if unknown:
        from woundscan.core.errors import ConfigError

        raise ConfigError(f"unknown phantom(s) {', '.join(unknown)} (known: {', '.join(phantom_names())})")
    if args.config is not None and not args.config.is_file():
        from woundscan.core.errors import ConfigError

        raise ConfigError(f"--config {args.config}: no such file")
    seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    tmp = None
    if args.workdir is None:
        tmp = tempfile.TemporaryDirectory(prefix="woundscan-analyze-eval-")
        work = Path(tmp.name)
    else:
        work = args.workdir
        work.mkdir(parents=True, exist_ok=True)

    def log(s: str) -> None:
        print(s, file=sys.stderr, flush=True)

    try:
        rows = []
        if args.tier in ("all", "synthetic"):
            rows += ev.synthetic_tier(names, work, inflate_mm=args.inflate_mm, noise_mm=args.noise_mm,
                                      flip=args.flip, log=log)
        if args.tier in ("all", "end-to-end"):
            extra = ["--config", str(args.config)] if args.config is not None else []
            rows += ev.end_to_end_tier(args.e2e_phantom or names, seeds, work, extra_args=extra, log=log)
        summary = ev.summarise(rows)
        print(ev.format_table(summary))
        if args.json:
            params = {"phantoms": names, "seeds": seeds, "tier": args.tier, "inflate_mm": args.inflate_mm,
                      "noise_mm": args.noise_mm, "flip": args.flip, "e2e_phantoms": args.e2e_phantom or names}
            args.json.write_text(json.dumps(ev.to_json(rows, summary, params), indent=1))
    finally:
        if tmp is not None:
            tmp.cleanup()
    return 0
