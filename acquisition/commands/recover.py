"""``woundscan recover BROKEN.mcap FIXED.mcap``: salvage an unfinished recording."""

from __future__ import annotations

import argparse

from woundscan.acquisition.recording.recorder import RecoverError, recover


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "recover", help="salvage an unfinished MCAP recording (crash, power loss, full disk)",
        description="Copies every complete, CRC-valid message, attachment and metadata record of BROKEN "
                    "into a new, properly finished MCAP file FIXED (created owner-only; never overwritten).")
    p.add_argument("broken", help="the unfinished .mcap file")
    p.add_argument("fixed", help="where to write the recovered file (must not exist)")
    p.add_argument("--compression", choices=("none", "lz4", "zstd"), default=None,
                   help="chunk compression of the output (default: as the input)")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    report = recover(args.broken, args.fixed, compression=args.compression)
    print(report.summary())
    if report.messages == 0 and report.attachments == 0 and report.metadata == 0:
        raise RecoverError(f"{args.broken}: nothing was salvageable (an empty file was written to {args.fixed})")
    return 0
