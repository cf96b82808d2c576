"""``woundscan router --config site.toml``: the site's Zenoh router (mutual TLS, default-deny ACL)."""

from __future__ import annotations

import argparse
import asyncio
import json


def run(args: argparse.Namespace) -> int:
    from woundscan.acquisition.transport.router import init_router_logging, load_site, serve, site_acl

    site = load_site(args.config)
    if args.print_acl:
        print(json.dumps(site_acl(site), indent=2))
        return 0
    log_filter = init_router_logging(site.router.log_denials or args.log_denials,
                                     site.router.denial_summary_interval_s)

    def ready(r) -> None:
        print(f"ROUTER READY zid={r.zid} listen={','.join(site.router.listen)} stations="
              f"{','.join(s.name for s in site.stations)}", flush=True)

    try:
        asyncio.run(serve(site, ready))
    finally:
        if log_filter is not None:
            log_filter.close()  # the repeats counted since the last summary
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("router", help="run the site's Zenoh router (mTLS, access control by role)")
    p.add_argument("--config", required=True, help="site TOML (see site.example.toml)")
    p.add_argument("--print-acl", action="store_true", help="print the generated access_control block and exit")
    p.add_argument("--log-denials", action="store_true", help="log the ACL's decisions (verbose audit trail)")
    p.set_defaults(func=run)
