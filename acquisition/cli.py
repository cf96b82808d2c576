"""``woundscan`` command line. Each subcommand lives beside the code it drives; this module only
collects them, so ``woundscan --help`` shows everything and a newcomer can follow a command to
its module (the ``register(subparsers)`` function there).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from woundscan.core.errors import WoundscanError

# module → it defines ``register(subparsers)`` adding one or more subcommands whose handler is
# ``args.func(args) -> int`` (the exit code). Order is the order in ``--help``.
COMMAND_MODULES = [
    "woundscan.acquisition.commands.scan",  # scan, daemon
    "woundscan.acquisition.commands.monitor",  # monitor
    "woundscan.acquisition.commands.ctl",  # ctl status|start|abort|ack
    "woundscan.acquisition.commands.router",  # router
    "woundscan.acquisition.commands.pki",  # pki init, pki issue
    "woundscan.acquisition.commands.recover",  # recover
    "woundscan.mocks.cli",  # sim phantoms, sim snapshot
    "woundscan.drivers.kinova.server_main",  # arm-server
    "woundscan.acquisition.commands.nbv_eval",  # nbv-eval
    "woundscan.acquisition.commands.devices",  # devices
    "woundscan.acquisition.commands.calibrate",  # calibrate (PhoXi hand-eye)
    "woundscan.analysis.cmd_analyze",  # analyze (offline wound measurement of a bundle)
    "woundscan.acquisition.commands.analyze_watch",  # analyze --watch (handoff service over Zenoh)
    "woundscan.acquisition.commands.analyze_eval",  # analyze-eval (analysis errors on the phantoms)
    "woundscan.analysis.cmd_compare",  # compare (two visits of one wound)
    "woundscan.analysis.cmd_series",  # series (a wound over its visits: HTML + FHIR Bundle)
    "woundscan.analysis.cmd_merge",  # merge (scans of one wound from several placements)
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="woundscan", description=__doc__.split("\n\n")[0])
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        try:
            mod = importlib.import_module(name)
        except ModuleNotFoundError as e:
            if e.name == name:  # that command is not part of this build
                continue
            raise
        mod.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    console_level = [logging.WARNING, logging.INFO, logging.DEBUG][min(args.verbose, 2)]
    logging.basicConfig(level=console_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    # The console handler filters on its own, so a component may lower the root level for another
    # handler (the daemon's bus log tail) without flooding the terminal.
    for h in logging.getLogger().handlers:
        h.setLevel(console_level)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except WoundscanError as e:
        # one line naming the problem; the traceback is for -vv
        if args.verbose >= 2:
            logging.exception("failed")
        print(f"woundscan {args.command}: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"woundscan {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
