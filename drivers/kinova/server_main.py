"""``woundscan arm-server``: run the arm server host with one backend, in its own process.

    woundscan arm-server --backend sim --listen unix:/run/woundscan/arm.sock [--time-scale 4] [--seed 1]
    woundscan arm-server --backend kortex --config arm.toml            # unix:/run/woundscan/arm.sock
    woundscan arm-server --backend kortex --listen 0.0.0.0:50151 --tls-dir pki [--tls-name ward3]

The link is closed (``woundscan.drivers.kinova.link``): a unix socket (0600, in a 0700 directory)
by default, TCP only with mutual TLS from the site PKI; plain TCP is refused at start.

The config file is TOML with optional sections ``[server]`` (``ArmServerConfig``), ``[sim]``
(``woundscan.mocks.arm_sim.ArmSimConfig``) and ``[kortex]`` (``woundscan.drivers.kinova.kortex_backend.KortexConfig``).
Once it listens the server prints one line ``ARM-SERVER READY <address> backend=<name>`` on
stdout; a launcher may wait for it or poll GetInfo. SIGTERM / SIGINT stop the arm, then the server.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import os
import signal
import sys
import tomllib
from pathlib import Path
from typing import Any

from pydantic import Field

from woundscan.core import registry
from woundscan.core.config import StrictModel, validate
from woundscan.core.errors import ConfigError

log = logging.getLogger(__name__)

# Backends are resolved by name at run time (woundscan.core.registry, kind "arm"): the simulator
# lives in ``mocks`` and ``drivers`` never imports it statically. Each factory is
# ``create_backend(section: dict, source: str, time_scale: float, seed: int | None) -> ArmBackend``.
# the link's default (kept here as text: importing link pulls grpc into the CLI's start-up)
DEFAULT_LISTEN = "unix:/run/woundscan/arm.sock"

class ArmServerFile(StrictModel):
    """The whole config file; backend sections are validated by the backend's own model."""

    server: dict[str, Any] = Field(default_factory=dict)
    sim: dict[str, Any] = Field(default_factory=dict)
    kortex: dict[str, Any] = Field(default_factory=dict)


def load_file(path: Path | None) -> tuple[ArmServerFile, str]:
    if path is None:
        return ArmServerFile(), "defaults"
    try:
        data = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file does not exist") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from None
    return validate(ArmServerFile, data, str(path)), str(path)


def parse_listen(listen: str, tls_dir: Path | None = None):
    from woundscan.drivers.kinova.link import parse_address

    a = parse_address(listen, "--listen")
    if a.is_unix and tls_dir is not None:
        raise ConfigError("--tls-dir is for a TCP --listen HOST:PORT (a unix socket is closed by its file mode)")
    if not a.is_unix and tls_dir is None:
        raise ConfigError(f"--listen {listen}: plain TCP is refused (anyone who reaches the port could move the "
                          "arm); use unix:/path/arm.sock, or --tls-dir SITE_DIR for mutual TLS")
    return a


def make_backend(name: str, file: ArmServerFile, source: str, time_scale: float, seed: int | None):
    section = getattr(file, name, None)
    if section is None:  # a site's own backend (entry point) brings no section of this file
        section = {}
    return registry.load("arm", name)(section, source, time_scale, seed)


async def serve(args: argparse.Namespace) -> int:
    from woundscan.drivers.kinova.server import ArmServerConfig, ArmServiceHost

    from woundscan.drivers.kinova.link import ServerTls

    address = parse_listen(args.listen, args.tls_dir)
    listen = address.text
    tls = ServerTls.from_dir(args.tls_dir, args.tls_name) if args.tls_dir is not None else None
    file, source = load_file(args.config)
    config = validate(ArmServerConfig, file.server, f"{source} [server]")
    backend = make_backend(args.backend, file, source, args.time_scale, args.seed)
    host = ArmServiceHost(backend, config)
    try:
        port = await host.start(listen, tls)
    except OSError as e:
        raise ConfigError(f"--listen {listen}: {e}") from None
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    watcher = None
    if getattr(args, "parent_pid", None):
        watcher = loop.create_task(_exit_with_parent(args.parent_pid, stop), name="parent-watch")
    shown = listen if address.is_unix else f"{listen.rpartition(':')[0]}:{port}"
    print(f"ARM-SERVER READY {shown} backend={args.backend}"
          + (f" tls={host.identity}" if tls is not None else ""), flush=True)
    try:
        await stop.wait()
    finally:
        if watcher is not None:
            watcher.cancel()
        log.info("arm server: shutting down")
        await host.stop()
        print("ARM-SERVER STOPPED", flush=True)
    return 0


async def _exit_with_parent(pid: int, stop: asyncio.Event, period_s: float = 0.5) -> None:
    """A server a bench started runs in its own session (so a Ctrl-C at the terminal reaches the
    bench, which stops the arm first); if that bench dies without cleaning up (SIGKILL), nothing
    else would ever stop this server. Once the parent is gone, shut down as on SIGTERM."""
    while True:
        await asyncio.sleep(period_s)
        if os.getppid() != pid:
            log.warning("arm server: parent process %d is gone; shutting down", pid)
            stop.set()
            return


def run(args: argparse.Namespace) -> int:
    if not (0.01 <= args.time_scale <= 100.0):
        raise ConfigError(f"--time-scale {args.time_scale}: must be within 0.01 … 100")
    if args.backend != "sim" and args.time_scale != 1.0:
        raise ConfigError("--time-scale applies to the sim backend only (the real arm runs in real time)")
    return asyncio.run(serve(args))


def register(subparsers) -> None:
    p = subparsers.add_parser("arm-server", help="run the Kinova Gen3 arm server (sim or Kortex bridge)",
                              description="Run the Kinova Gen3 arm server (gRPC arm.proto) with one backend. "
                                          "Prints 'ARM-SERVER READY ADDRESS backend=NAME' once it listens; "
                                          "SIGTERM stops the arm, then the server. Listens on an owner-only "
                                          "unix socket, or on TCP with mutual TLS (--tls-dir); never plain TCP.")
    p.add_argument("--backend", choices=registry.available("arm"), default="sim", help="what moves: sim or kortex")
    p.add_argument("--listen", default=DEFAULT_LISTEN,
                   help=f"unix:/path/arm.sock (default {DEFAULT_LISTEN}; its directory is made 0700) or "
                        "HOST:PORT with --tls-dir (port 0 = any free)")
    p.add_argument("--tls-dir", type=Path, default=None, metavar="SITE_DIR",
                   help="site PKI directory (woundscan pki): ca.pem and arm-<name>.pem/.key; clients need a "
                        "certificate from the same CA, and only station-* certificates may take control")
    p.add_argument("--tls-name", default=None, metavar="NAME",
                   help="which arm-<NAME> certificate of --tls-dir to serve (default: the only one)")
    p.add_argument("--config", type=Path, default=None, help="TOML file with [server] / [sim] / [kortex]")
    p.add_argument("--time-scale", type=float, default=1.0, help="sim seconds per wall second (sim only)")
    p.add_argument("--seed", type=int, default=None, help="seed of the simulator's noise")
    p.add_argument("--parent-pid", type=int, default=None, metavar="PID",
                   help="shut down when this parent process exits (bench launches; not for a station's service)")
    p.set_defaults(func=run)


def main(argv: list[str] | None = None) -> int:
    from woundscan.core.errors import WoundscanError

    ap = argparse.ArgumentParser(prog="python -m woundscan.drivers.kinova.server_main")
    ap.add_argument("-v", "--verbose", action="count", default=0)
    sub = ap.add_subparsers(dest="command", required=True)
    register(sub)
    args = ap.parse_args(argv)
    logging.basicConfig(level=[logging.WARNING, logging.INFO, logging.DEBUG][min(args.verbose, 2)],
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return args.func(args)
    except WoundscanError as e:
        print(f"arm-server: error: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
