"""Helpers for the site tests: a PKI made by ``woundscan pki``'s code, a site file, and the
``woundscan router`` process (real process, real TLS on loopback)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from woundscan.acquisition.transport.bus import BusTlsConfig
from woundscan.acquisition.transport.pki import SitePki
from woundscan.drivers.kinova.launcher import free_port

REPO = Path(__file__).resolve().parents[1]
WOUNDSCAN = [sys.executable, "-m", "woundscan.acquisition.cli"]


def env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(REPO)}


def tls(pki: SitePki, role: str, name: str) -> BusTlsConfig:
    return BusTlsConfig(ca_certificate=str(pki.ca_certificate), certificate=str(pki.certificate(role, name)),
                        private_key=str(pki.private_key(role, name)))


def make_site(d: Path, *, stations: list[str], operators: dict[str, list[str]],
              monitors: dict[str, tuple[list[str], bool]], extra_certs: list[tuple[str, str]] = ()) -> tuple[SitePki, Path, str]:
    """A site directory with certificates for everyone listed (plus ``extra_certs`` that the site
    file does not mention) and ``site.toml``. Returns (pki, site file, router endpoint)."""
    pki = SitePki.init(d / "pki")
    pki.issue("router", "site")
    for s in stations:
        pki.issue("station", s)
    for o in operators:
        pki.issue("operator", o)
    for m in monitors:
        pki.issue("monitor", m)
    for role, name in extra_certs:
        pki.issue(role, name)
    port = free_port()
    endpoint = f"tls/localhost:{port}"
    lines = ["[router]", f'listen = ["{endpoint}"]', "[router.tls]", 'ca_certificate = "pki/ca.pem"',
             'certificate = "pki/router-site.pem"', 'private_key = "pki/router-site.key"']
    for s in stations:
        lines += ["[[stations]]", f'name = "{s}"']
    for o, sts in operators.items():
        lines += ["[[operators]]", f'name = "{o}"', f"stations = {sts!r}".replace("'", '"')]
    for m, (sts, images) in monitors.items():
        lines += ["[[monitors]]", f'name = "{m}"', f"stations = {sts!r}".replace("'", '"'),
                  f"images = {'true' if images else 'false'}"]
    site = d / "site.toml"
    site.write_text("\n".join(lines) + "\n")
    return pki, site, endpoint


def wait_line(path: Path, prefix: str, timeout_s: float, proc: subprocess.Popen | None = None) -> str:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path.exists():
            for line in path.read_text(errors="replace").splitlines():
                if line.startswith(prefix):
                    return line
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"process exited ({proc.returncode}) before printing {prefix!r}")
        time.sleep(0.1)
    raise AssertionError(f"no line {prefix!r} in {path} within {timeout_s} s")


class Proc:
    """A woundscan subprocess in its own process group, output to files."""

    def __init__(self, name: str, args: list[str], workdir: Path) -> None:
        self.name = name
        self.args = args
        self.out = workdir / f"{name}.out"
        self.err = workdir / f"{name}.err"
        self.workdir = workdir
        self.proc: subprocess.Popen | None = None

    def start(self) -> "Proc":
        with open(self.out, "ab") as o, open(self.err, "ab") as e:
            self.proc = subprocess.Popen([*WOUNDSCAN, *self.args], stdout=o, stderr=e, stdin=subprocess.DEVNULL,
                                         env=env(), cwd=self.workdir, start_new_session=True)
        return self

    def wait_ready(self, prefix: str, timeout_s: float) -> str:
        line = wait_line(self.out, prefix, timeout_s, self.proc)
        if "arm_server_pid=" in line:  # a daemon's arm server runs in its own session
            pid = line.split("arm_server_pid=")[1].split()[0]
            self.children = [int(pid)] if pid else []
        return line

    children: list[int] = []

    def stop(self, timeout_s: float = 20.0) -> int | None:
        try:
            if self.proc is None or self.proc.poll() is not None:
                return self.proc.returncode if self.proc else None
            os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                return self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                return self.proc.wait(5)
        finally:
            # a daemon that had to be killed leaves its arm server behind (own session)
            for pid in self.children:
                try:
                    os.kill(pid, signal.SIGTERM)
                except ProcessLookupError:
                    pass
            self.children = []

    def tail(self, n: int = 3000) -> str:
        return "".join(p.read_text(errors="replace")[-n:] if p.exists() else "" for p in (self.out, self.err))


def start_router(site: Path, workdir: Path, name: str = "router", log_denials: bool = False) -> Proc:
    r = Proc(name, ["router", "--config", str(site), *(["--log-denials"] if log_denials else [])], workdir).start()
    r.wait_ready("ROUTER READY", 30)
    return r
