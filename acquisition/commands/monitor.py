"""``woundscan monitor``: the remote monitor (terminal view, JSON lines, Foxglove live server)."""

from __future__ import annotations

import argparse
import asyncio
import signal
import sys
from pathlib import Path

from woundscan.core.errors import ConfigError


def tls_from_args(args: argparse.Namespace, role: str):
    """``--pki DIR --name NAME`` (site directory of ``woundscan pki``) or ``--ca/--cert/--key``."""
    from woundscan.acquisition.transport.bus import BusTlsConfig
    from woundscan.acquisition.transport.pki import SitePki

    explicit = [args.ca, args.cert, args.key]
    if args.pki is not None:
        if any(explicit):
            raise ConfigError("--pki and --ca/--cert/--key are exclusive")
        if not args.name:
            raise ConfigError(f"--pki needs --name (the {role} certificate is {role}-<name>)")
        p = SitePki(args.pki)
        tls = BusTlsConfig(ca_certificate=str(p.ca_certificate), certificate=str(p.certificate(role, args.name)),
                           private_key=str(p.private_key(role, args.name)))
    elif any(explicit):
        if not all(explicit):
            raise ConfigError("--ca, --cert and --key go together")
        tls = BusTlsConfig(ca_certificate=str(args.ca), certificate=str(args.cert), private_key=str(args.key))
    else:
        return None
    for what in ("ca_certificate", "certificate", "private_key"):
        if not Path(getattr(tls, what)).is_file():
            raise ConfigError(f"{what.replace('_', ' ')} {getattr(tls, what)}: file does not exist")
    return tls


def add_tls_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--pki", type=Path, default=None, help="site certificate directory (woundscan pki init)")
    p.add_argument("--name", default=None, help="this endpoint's name in the site directory")
    p.add_argument("--ca", type=Path, default=None, help="site CA certificate (PEM)")
    p.add_argument("--cert", type=Path, default=None, help="this endpoint's certificate (PEM)")
    p.add_argument("--key", type=Path, default=None, help="this endpoint's private key (PEM)")


def run(args: argparse.Namespace) -> int:
    from woundscan.acquisition.transport.bus import BusConfig
    from woundscan.core.config import validate
    from woundscan.acquisition.transport.monitor import Monitor, run_monitor

    tls = tls_from_args(args, "monitor")
    cfg = validate(BusConfig, {"mode": "client", "connect": list(args.connect),
                               **({"tls": tls.model_dump()} if tls else {})}, "woundscan monitor")

    async def main() -> int:
        bridge = None
        if args.foxglove is not None:
            from woundscan.acquisition.transport.foxglove_bridge import FoxgloveBridge

            bridge = FoxgloveBridge(args.foxglove, host=args.foxglove_host, images=not args.no_images)
            print(f"monitor: Foxglove live server at {bridge.url}", file=sys.stderr, flush=True)
        monitor = Monitor(cfg, stations=args.station or None, images=not args.no_images,
                          sink=bridge.forward if bridge is not None else None,
                          on_station=bridge.add_station if bridge is not None else None)
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        try:
            await monitor.start()
            await run_monitor(monitor, refresh_s=args.refresh, json_lines=args.json, duration_s=args.duration,
                              stop=stop)
        finally:
            await monitor.close()
            if bridge is not None:
                bridge.close()
        return 0

    return asyncio.run(main())


def register(subparsers) -> None:
    p = subparsers.add_parser("monitor", help="watch every station on the bus (terminal view, Foxglove server)")
    p.add_argument("--connect", action="append", required=True,
                   help="router (or daemon) endpoint, e.g. tls/router.example:7447 (repeatable)")
    add_tls_args(p)
    p.add_argument("--station", action="append", default=None,
                   help="watch only this station (repeatable); needed if the site grants a station list")
    p.add_argument("--no-images", action="store_true", help="do not subscribe to colour image, clouds and model")
    p.add_argument("--foxglove", type=int, default=None, metavar="PORT",
                   help="also serve the streams as a Foxglove live WebSocket server on PORT")
    p.add_argument("--foxglove-host", default="127.0.0.1", help="address of the Foxglove server (default loopback)")
    p.add_argument("--json", action="store_true", help="one JSON snapshot per refresh instead of the screen")
    p.add_argument("--refresh", type=float, default=0.5, help="seconds between screen refreshes")
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    p.set_defaults(func=run)
