"""``woundscan devices`` against real processes: an arm server (sim backend) over gRPC, the e-stop
device on a pseudo-terminal, and a vision-module URL where nothing listens."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from woundscan.drivers.kinova.launcher import ArmServerProcess, free_port
from woundscan.mocks.estop_sim import EstopSim

REPO = Path(__file__).resolve().parents[1]


def _devices(config: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "woundscan.acquisition.cli", "devices", "--config", str(config),
                           "--timeout", "5"], capture_output=True, text=True, timeout=120, cwd=REPO,
                          env={**os.environ, "PYTHONPATH": str(REPO)})


@pytest.fixture(scope="module")
def arm_server():
    s = ArmServerProcess(backend="sim")
    s.start(60.0)
    try:
        yield s
    finally:
        s.stop(timeout_s=5.0)


def test_every_configured_device_answers_exit_0_else_1_naming_the_one(tmp_path, arm_server):
    with EstopSim(link=tmp_path / "estop"):
        ok = tmp_path / "ok.toml"
        ok.write_text(f'mode = "hardware"\n[arm]\naddress = "{arm_server.address}"\n'
                      f'[estop]\nport = "{tmp_path / "estop"}"\n')
        r = _devices(ok)
        assert r.returncode == 0, r.stdout + r.stderr
        lines = {ln.split()[1]: ln for ln in r.stdout.splitlines() if ln.strip()}
        assert lines["arm"].startswith("OK") and "sim backend" in lines["arm"]
        assert "vision calibration available" in lines["arm"]
        assert lines["estop"].startswith("OK") and "released" in lines["estop"] and "middle" in lines["estop"]

        port = free_port()
        bad = tmp_path / "bad.toml"
        bad.write_text(ok.read_text() + f'[camera]\nbackend = "rtsp"\nhost = "127.0.0.1"\n'
                                        f'color_url = "rtsp://127.0.0.1:{port}/color"\n'
                                        f'depth_url = "rtsp://127.0.0.1:{port}/depth"\n')
        r = _devices(bad)
        assert r.returncode == 1
        lines = {ln.split()[1]: ln for ln in r.stdout.splitlines() if ln.strip()}
        assert lines["camera"].startswith("FAIL") and f"127.0.0.1:{port}/color" in lines["camera"]
        assert lines["arm"].startswith("OK")  # one dead device does not hide the others' answers
        assert "did not answer: camera" in r.stderr

    # the e-stop device unplugged: its line says which port
    r = _devices(ok)
    assert r.returncode == 1
    assert any(ln.startswith("FAIL") and str(tmp_path / "estop") in ln for ln in r.stdout.splitlines())


def test_an_unreachable_arm_server_is_named(tmp_path):
    cfg = tmp_path / "s.toml"
    cfg.write_text(f'mode = "hardware"\n[arm]\naddress = "unix:{tmp_path}/no-server/arm.sock"\n')
    r = _devices(cfg)
    assert r.returncode == 1
    arm = next(ln for ln in r.stdout.splitlines() if ln.split()[1] == "arm")
    assert arm.startswith("FAIL") and "arm-server" in arm


def test_a_hardware_scan_fails_fast_naming_every_gap(tmp_path):
    cfg = tmp_path / "s.toml"
    cfg.write_text('mode = "hardware"\n')
    r = subprocess.run([sys.executable, "-m", "woundscan.acquisition.cli", "scan", "--config", str(cfg)],
                       capture_output=True, text=True, timeout=120, cwd=REPO,
                       env={**os.environ, "PYTHONPATH": str(REPO)})
    assert r.returncode != 0
    for gap in ("[arm] address", "[scanner]", "[camera]", "[calibration] T_flange_scanner", "[estop] port"):
        assert gap in r.stderr, r.stderr
