"""Start the arm server as a subprocess, wait until it answers, and stop it (Polymetis-style launcher).

The launcher checks that the address is free *before* starting (a stale server there would
otherwise answer the readiness poll and the daemon would talk to the wrong arm), runs the server in
its own process group (so a shell, a wrapper or a child of the server cannot outlive it), polls
readiness with a real GetInfo call, and on ``stop()`` sends SIGTERM (the server stops the arm
first) and SIGKILL to the group if it does not exit in time.

By default the server listens on a unix socket in a fresh directory only this user can enter
(``unix:<tmp>/woundscan-arm-XXXX/arm.sock``); a TCP address needs the site PKI (``tls_dir``).
"""

from __future__ import annotations

import errno
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import grpc

from woundscan.core.errors import ConfigError, DeviceBusy, DeviceError, DeviceTimeout
from woundscan.drivers.kinova import link

REPO_ROOT = Path(__file__).resolve().parent.parent.parent


def port_is_free(host: str, port: int) -> bool:
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM) as s:
        # same option the gRPC server sets: a TIME_WAIT leftover must not count as "in use"
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def socket_is_free(path: Path) -> bool:
    """Nothing answers on the unix socket (missing, or a stale file a killed server left)."""
    try:
        link.unix_peer_uid(path, 0.5)
    except OSError as e:
        return e.errno in (errno.ENOENT, errno.ECONNREFUSED)
    return False


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


class ArmServerProcess:
    """One arm server subprocess. ``start()`` returns the address once GetInfo answers."""

    def __init__(self, backend: str = "sim", listen: str | None = None,
                 time_scale: float = 1.0, seed: int | None = None, config: str | Path | None = None,
                 via_cli: bool = True, log_path: str | Path | None = None, verbose: bool = False,
                 python: str = sys.executable, nice: int | None = None,
                 realtime_priority: int | None = None, exit_with_parent: bool = False,
                 tls_dir: str | Path | None = None, tls_name: str | None = None,
                 client_tls: link.ArmTlsConfig | None = None) -> None:
        """``listen``: ``unix:/path`` or ``HOST:PORT`` (port 0: a free one; needs ``tls_dir``);
        default a socket in a new owner-only directory. ``client_tls`` lets the readiness poll make
        a GetInfo call over TLS (without it the READY line is trusted)."""
        self.backend = backend
        self._own_dir: Path | None = None
        if listen is None:
            self._own_dir = Path(tempfile.mkdtemp(prefix="woundscan-arm-"))  # 0700
            listen = f"unix:{self._own_dir / 'arm.sock'}"
        a = link.parse_address(listen, "arm server listen address")
        if not a.is_unix:
            if tls_dir is None:
                raise ConfigError(f"{listen}: an arm server on TCP needs the site PKI (tls_dir) for mutual TLS")
            if a.port == 0:
                a = link.parse_address(f"{listen.rpartition(':')[0]}:{free_port(a.host)}")
        self.link_address = a
        self.tls_dir = tls_dir
        self.tls_name = tls_name
        self.client_tls = client_tls
        self.time_scale = time_scale
        self.seed = seed
        self.config = config
        self.via_cli = via_cli
        self.verbose = verbose
        self.python = python
        self.nice = nice
        self.realtime_priority = realtime_priority
        self.exit_with_parent = exit_with_parent
        self._own_log = log_path is None
        self.log_path = Path(log_path) if log_path else Path(tempfile.mkstemp(prefix="arm-server-", suffix=".log")[1])
        self.proc: subprocess.Popen | None = None
        self.name = f"arm-server[{backend}]@{self.address}"

    @property
    def address(self) -> str:
        return self.link_address.text

    @property
    def socket_path(self) -> Path | None:
        return self.link_address.socket_path

    @property
    def port(self) -> int | None:
        return self.link_address.port

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc else None

    def command(self) -> list[str]:
        entry = ["-m", "woundscan.acquisition.cli"] if self.via_cli else ["-m", "woundscan.drivers.kinova.server_main"]
        cmd = [self.python, *entry]
        if self.verbose:
            cmd.append("-v")
        cmd += ["arm-server", "--backend", self.backend, "--listen", self.address,
                "--time-scale", repr(float(self.time_scale))]
        if self.seed is not None:
            cmd += ["--seed", str(self.seed)]
        if self.config is not None:
            cmd += ["--config", str(self.config)]
        if self.exit_with_parent:
            cmd += ["--parent-pid", str(os.getpid())]
        if self.tls_dir is not None:
            cmd += ["--tls-dir", str(self.tls_dir)]
        if self.tls_name is not None:
            cmd += ["--tls-name", self.tls_name]
        return cmd

    def log_text(self) -> str:
        try:
            return self.log_path.read_text(encoding="utf-8", errors="replace")
        except OSError:
            return ""

    def start(self, timeout_s: float = 30.0) -> str:
        if self.proc is not None and self.proc.poll() is None:
            return self.address
        a = self.link_address
        if a.is_unix and not socket_is_free(a.socket_path):
            raise DeviceBusy(self.name, "start", f"{a.socket_path} is already in use (another arm server running?)")
        if not a.is_unix and not port_is_free(a.host, a.port):
            raise DeviceBusy(self.name, "start", f"port {a.port} on {a.host} is already in use "
                                                 "(another arm server running?)")
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO_ROOT), env.get("PYTHONPATH")]))
        env.setdefault("PYTHONUNBUFFERED", "1")
        log = open(self.log_path, "ab")
        try:
            self.proc = subprocess.Popen(self.command(), stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                                         env=env, start_new_session=True)
        finally:
            log.close()
        # Set at once, before the interpreter starts its threads, which inherit both. The watchdog's
        # promise (stop within 100 ms of the last keep-alive) is only as good as the server's
        # scheduling latency; a station gives the arm server a real-time priority.
        if self.realtime_priority is not None:
            try:
                os.sched_setscheduler(self.proc.pid, os.SCHED_RR, os.sched_param(self.realtime_priority))
            except (OSError, AttributeError):
                pass  # not permitted: normal scheduling
        if self.nice is not None:
            try:
                os.setpriority(os.PRIO_PROCESS, self.proc.pid, self.nice)
            except OSError:
                pass
        try:
            self._wait_ready(timeout_s)
        except BaseException:
            self.stop(timeout_s=2.0)
            raise
        return self.address

    def _wait_ready(self, timeout_s: float) -> None:
        from woundscan.drivers.kinova.pb import arm_pb2 as pb
        from woundscan.drivers.kinova.pb import arm_pb2_grpc as pb_grpc

        deadline = time.monotonic() + timeout_s
        while True:
            rc = self.proc.poll()
            if rc is not None:
                tail = "\n".join(self.log_text().strip().splitlines()[-8:])
                raise DeviceError(self.name, "start", f"server exited with code {rc} before it was ready:\n{tail}")
            if "ARM-SERVER READY" in self.log_text():
                if not self.link_address.is_unix and self.client_tls is None:
                    return  # TLS without a client certificate here: the server's word must do
                with link.open_channel(self.link_address, self.client_tls, aio=False) as ch:
                    try:
                        pb_grpc.ArmStub(ch).GetInfo(pb.InfoRequest(), timeout=max(0.2, deadline - time.monotonic()))
                        return
                    except grpc.RpcError:
                        pass
            if time.monotonic() > deadline:
                raise DeviceTimeout(self.name, "start", f"server not ready within {timeout_s:g} s "
                                                        f"(log: {self.log_path})")
            time.sleep(0.05)

    def send_signal(self, sig: int) -> None:
        if self.proc is not None and self.proc.poll() is None:
            os.killpg(self.proc.pid, sig)

    def stop(self, timeout_s: float = 5.0) -> int | None:
        """SIGTERM the group (the server stops the arm first), SIGKILL if it overstays. Returns the exit code."""
        if self.proc is None:
            return None
        try:
            if self.proc.poll() is None:
                os.killpg(self.proc.pid, signal.SIGTERM)
                try:
                    self.proc.wait(timeout_s)
                except subprocess.TimeoutExpired:
                    os.killpg(self.proc.pid, signal.SIGKILL)
                    self.proc.wait(5.0)
            else:
                try:  # the leader is gone; make sure nothing of its group is left
                    os.killpg(self.proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
        except ProcessLookupError:
            pass
        rc = self.proc.returncode
        self.proc = None
        return rc

    def close(self) -> None:
        self.stop()
        if self._own_dir is not None:
            shutil.rmtree(self._own_dir, ignore_errors=True)
        if self._own_log:
            try:
                self.log_path.unlink()
            except OSError:
                pass

    def __enter__(self) -> "ArmServerProcess":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()
