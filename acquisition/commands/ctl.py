"""``woundscan ctl``: the operator's commands to a running station over Zenoh.

    woundscan ctl status --station ward3 --connect tcp/127.0.0.1:7447
    woundscan ctl start  --station ward3 --connect … [--max-views N]
    woundscan ctl abort  --station ward3 --connect … [--reason operator]
    woundscan ctl ack    --station ward3 --connect … --operator NAME [--yes]
    woundscan ctl recover --station ward3 --connect … --operator NAME [--yes]

On a site network add ``--pki DIR --name NAME`` (an *operator* certificate; the router refuses
commands from any other role). ``ack`` leaves SAFE: it shows the latched fault and asks for a
confirmation unless ``--yes`` is given; the station refuses while the cause persists. ``recover``
brings joints left beyond the gate's position margin back inside, slowly, while the enabling device
is held (after a joint-limit fault has been acknowledged).
Exit status: 0 done, 1 refused by the station (the reason is printed), 2 bad arguments or no
answer.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys

from woundscan.acquisition.commands.monitor import add_tls_args, tls_from_args


async def _run(args: argparse.Namespace) -> int:
    from woundscan.acquisition.transport.bus import BusClient, BusConfig, CommandRejected
    from woundscan.core.config import validate

    tls = tls_from_args(args, "operator")
    cfg = validate(BusConfig, {"mode": "client", "connect": list(args.connect), "station": args.station,
                               **({"tls": tls.model_dump()} if tls else {})}, "woundscan ctl")
    client = BusClient(args.station, cfg)
    await client.start(timeout_s=args.timeout)
    try:
        if args.action == "status":
            st = await client.get_status(timeout_s=args.timeout)
            print(json.dumps({"station": st.station, "state": st.state, "scan_id": st.scan_id,
                              "views_done": st.views_done, "fault": st.fault, "message": st.message,
                              "metrics": dict(st.metrics)}, indent=2))
            return 0
        payload: dict = {"request_id": args.operator or "ctl"}
        if args.action == "start":
            if args.max_views is not None:
                payload["max_views"] = args.max_views
        elif args.action == "abort":
            payload["reason"] = args.reason
        elif args.action == "ack":
            if not args.operator:
                print("woundscan ctl ack: --operator NAME is required (it is recorded)", file=sys.stderr)
                return 2
            st = await client.get_status(timeout_s=args.timeout)
            if st.state != "safe":
                print(f"station {args.station} is {st.state}: nothing to acknowledge", file=sys.stderr)
                return 1
            print(f"station {args.station} is SAFE: {st.fault}")
            if not args.yes:
                answer = input("Is the cause resolved and the patient clear of the arm? Acknowledge [y/N] ")
                if answer.strip().lower() not in ("y", "yes"):
                    print("not acknowledged", file=sys.stderr)
                    return 1
            payload["fault"] = st.fault
        elif args.action == "recover":
            if not args.operator:
                print("woundscan ctl recover: --operator NAME is required (it is recorded)", file=sys.stderr)
                return 2
            print(f"station {args.station}: joints beyond the position margin will move back inside at the "
                  "recovery speed while the enabling device is held in its middle position")
            if not args.yes:
                answer = input("Is the patient clear of the arm and the enabling device held? Move [y/N] ")
                if answer.strip().lower() not in ("y", "yes"):
                    print("not moved", file=sys.stderr)
                    return 1
        try:
            result = await client.command("ack_fault" if args.action == "ack" else args.action, payload,
                                          timeout_s=args.timeout)
        except CommandRejected as e:
            print(f"refused: {e}", file=sys.stderr)
            return 1
        print(json.dumps(result, indent=2))
        return 0
    finally:
        await client.close()


def run(args: argparse.Namespace) -> int:
    return asyncio.run(_run(args))


def register(subparsers) -> None:
    p = subparsers.add_parser("ctl", help="operator commands to a running station (status, start, abort, ack, "
                                          "recover)",
                              description=__doc__.split("\n\n")[0])
    p.add_argument("action", choices=["status", "start", "abort", "ack", "recover"])
    p.add_argument("--station", required=True, help="station name (as in its [station] name)")
    p.add_argument("--connect", action="append", required=True, help="Zenoh endpoint of the station or router")
    p.add_argument("--operator", default=None, help="who is acting (recorded with the command)")
    p.add_argument("--max-views", type=int, default=None, help="start: view budget")
    p.add_argument("--reason", default="operator", help="abort: operator, patient_moved, clinical, equipment, other")
    p.add_argument("--yes", action="store_true", help="ack, recover: do not ask for confirmation")
    p.add_argument("--timeout", type=float, default=15.0, help="seconds to wait for the station")
    add_tls_args(p)
    p.set_defaults(func=run)
