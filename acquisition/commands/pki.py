"""``woundscan pki init DIR`` / ``woundscan pki issue ROLE NAME``: the site's certificates."""

from __future__ import annotations

import argparse

from woundscan.core.errors import ConfigError


def run_init(args: argparse.Namespace) -> int:
    from woundscan.acquisition.transport.pki import SitePki

    p = SitePki.init(args.dir, site=args.site, days=args.ca_days)
    issued = [p.issue("router", args.site, hosts=args.router_host or None, days=args.days)]
    for role, names in (("station", args.station), ("operator", args.operator), ("monitor", args.monitor),
                        ("arm", args.arm)):
        for n in names or []:
            issued.append(p.issue(role, n, days=args.days))
    print(f"site CA: {p.ca_certificate} (key {p.ca_key}: keep it off the stations)")
    for i in issued:
        print(f"{i.role:<8} {i.common_name:<28} {i.certificate}  {i.private_key}")
    return 0


def run_issue(args: argparse.Namespace) -> int:
    from woundscan.acquisition.transport.pki import HOST_ROLES, SitePki

    if args.host and args.role not in HOST_ROLES:
        raise ConfigError("--host is for router and arm certificates (the names clients dial)")
    i = SitePki(args.dir).issue(args.role, args.name, hosts=args.host or None, days=args.days)
    print(f"{i.role:<8} {i.common_name:<28} {i.certificate}  {i.private_key}")
    return 0


def register(subparsers) -> None:
    from woundscan.acquisition.transport.pki import ROLES

    p = subparsers.add_parser("pki", help="site certificates: a CA and one certificate per endpoint")
    sub = p.add_subparsers(dest="pki_command", metavar="ACTION", required=True)
    i = sub.add_parser("init", help="create the site CA and the router's certificate (and any --station ...)")
    i.add_argument("dir", help="site directory (created 0700)")
    i.add_argument("--site", default="site", help="site name: the router certificate is router-<site>")
    i.add_argument("--router-host", action="append", default=None,
                   help="host name or IP clients dial the router at (repeatable; default localhost, 127.0.0.1, ::1)")
    i.add_argument("--station", action="append", help="also issue station-<NAME> (repeatable)")
    i.add_argument("--operator", action="append", help="also issue operator-<NAME> (repeatable)")
    i.add_argument("--monitor", action="append", help="also issue monitor-<NAME> (repeatable)")
    i.add_argument("--arm", action="append", help="also issue arm-<NAME>, an arm server's TLS certificate (repeatable)")
    i.add_argument("--days", type=int, default=825, help="validity of the endpoint certificates")
    i.add_argument("--ca-days", type=int, default=3650, help="validity of the CA")
    i.set_defaults(func=run_init)
    s = sub.add_parser("issue", help="add one certificate signed by the site CA")
    s.add_argument("role", choices=ROLES)
    s.add_argument("name", help="device or console name (e.g. ward3); the common name is <role>-<name>")
    s.add_argument("--dir", default="pki", help="site directory (default ./pki)")
    s.add_argument("--host", action="append", default=None, help="router / arm only: host name or IP clients dial (repeatable)")
    s.add_argument("--days", type=int, default=825)
    s.set_defaults(func=run_issue)
