"""A real station's wiring where no device exists: connect timeouts come from each device's own
config, and `woundscan scan --config <complete hardware station>` builds the real backends and
fails fast with every failing device named and what is wrong with it.

The CLI runs as its own process against a real (simulated-arm) arm server on loopback: the station
reads the vision module's calibration from the arm server before it builds the scanner and camera,
so without one the CLI stops at the arm (the first test shows that case).
"""

from __future__ import annotations

import asyncio
import os
import re
import subprocess
import time
from pathlib import Path

import pytest

from woundscan.acquisition.settings import load_config
from woundscan.core.device import Device
from woundscan.core.errors import DeviceTimeout
from woundscan.drivers.kinova.launcher import ArmServerProcess, free_port
from woundscan.drivers.phoxi.config import PhoxiControlConfig, PhoxiGigeConfig, make_scanner
from woundscan.drivers.phoxi.gige import PhoxiGige
from woundscan.drivers.phoxi.phoxi_control import PhoxiControlScanner
from woundscan.drivers.realsense import make_camera
from woundscan.drivers.realsense.config import RtspCameraConfig
from woundscan.drivers.realsense.rtsp import RtspVisionCamera

REPO = Path(__file__).resolve().parents[1]
WOUNDSCAN = str(REPO / ".venv" / "bin" / "woundscan")
DOUBLES = REPO / "tests" / "doubles"
EXAMPLE = REPO / "station.hardware.example.toml"


# ---------------------------------------------------------------- (a) connect timeouts from config
class SlowDevice(Device):
    def __init__(self, connect_s: float, connect_timeout_s: float | None = None) -> None:
        super().__init__("slow-dev")
        self.connect_s = connect_s
        if connect_timeout_s is not None:
            self.connect_timeout_s = connect_timeout_s

    async def _connect(self) -> None:
        await asyncio.sleep(self.connect_s)

    async def _close(self) -> None:
        pass


async def test_connect_without_argument_uses_the_devices_own_timeout():
    dev = SlowDevice(connect_s=5.0, connect_timeout_s=0.05)
    t0 = time.monotonic()
    with pytest.raises(DeviceTimeout) as ei:
        await dev.connect()
    dt = time.monotonic() - t0
    assert str(ei.value) == "slow-dev: connect: no answer within 0.05 s"
    assert 0.04 <= dt < 1.0, dt  # its own 50 ms, not the base class's 10 s
    assert not dev.connected


async def test_an_explicit_connect_timeout_wins_both_ways():
    # longer than the device's own: a 0.2 s connect succeeds under 2 s although the device allows 0.05 s
    dev = SlowDevice(connect_s=0.2, connect_timeout_s=0.05)
    await dev.connect(timeout_s=2.0)
    assert dev.connected
    await dev.close()
    # shorter than the device's own
    dev = SlowDevice(connect_s=5.0, connect_timeout_s=30.0)
    with pytest.raises(DeviceTimeout, match=r"^slow-dev: connect: no answer within 0\.07 s$"):
        await dev.connect(timeout_s=0.07)


def test_base_default_connect_timeout_is_10_s():
    assert SlowDevice(connect_s=0.0).connect_timeout_s == 10.0


def test_real_backends_carry_their_configured_connect_timeouts():
    assert PhoxiGige(PhoxiGigeConfig(serial="S1", connect_timeout_s=3.5)).connect_timeout_s == 3.5
    assert PhoxiControlScanner(PhoxiControlConfig(device_id="D1", connect_timeout_s=42.0)).connect_timeout_s == 42.0
    # the RTSP camera waits for both streams' first frames, then for the sender clock, plus 2 s
    cam = RtspVisionCamera(RtspCameraConfig(host="127.0.0.1", connect_timeout_s=4.0, sender_clock_wait_s=1.5))
    assert cam.connect_timeout_s == pytest.approx(7.5)
    # the product defaults differ from the base class's 10 s
    assert PhoxiGige(PhoxiGigeConfig(serial="S1")).connect_timeout_s == 20.0
    assert RtspVisionCamera(RtspCameraConfig()).connect_timeout_s == pytest.approx(14.0)


async def test_phoxi_connect_times_out_at_its_configured_value():
    """Through PhoxiBackend._connect: a vendor open that hangs is cut at the config's 0.15 s, and the
    vendor session is released."""
    scanner = PhoxiGige(PhoxiGigeConfig(serial="S1", connect_timeout_s=0.15))

    async def hanging_open():
        await asyncio.sleep(30)

    scanner._open = hanging_open
    t0 = time.monotonic()
    with pytest.raises(DeviceTimeout) as ei:
        await scanner.connect()
    dt = time.monotonic() - t0
    assert str(ei.value) == "phoxi-gige@S1: connect: no answer within 0.15 s"
    assert 0.1 <= dt < 1.5, dt
    assert not scanner.connected and not scanner.link_up and scanner._executor is None


# ---------------------------------------------------------------- (b) a complete hardware station
def _replace(text: str, old: str, new: str) -> str:
    assert text.count(old) == 1, f"station.hardware.example.toml no longer has exactly one {old!r}"
    return text.replace(old, new)


def station_toml(tmp_path: Path, arm_address: str, **extra_scanner) -> dict:
    """The example station with every device pointed at something that is not there: the arm at
    ``arm_address``, the GenTL producer at a missing file, the vision module at a loopback port nobody
    listens on, the e-stop at a missing serial port; the bus local (peer, no endpoints)."""
    producer = tmp_path / "no-such-dir" / "photoneo.cti"
    camera_host = f"127.0.0.1:{free_port()}"
    estop = tmp_path / "no-estop-tty"
    t = EXAMPLE.read_text()
    t = _replace(t, 'address = "unix:/run/woundscan/arm.sock"', f'address = "{arm_address}"')
    t = _replace(t, '"/opt/Photoneo/PhoXiControl/API/lib/photoneo.cti"', f'"{producer}"')
    t = _replace(t, 'host = "192.168.1.10"', f'host = "{camera_host}"')
    t = _replace(t, '"/dev/serial/by-id/usb-woundscan_estop-if00"', f'"{estop}"')
    t = _replace(t, '"/var/lib/woundscan/scans"', f'"{tmp_path / "scans"}"')
    t = _replace(t, "nice = -10", "nice = 0")  # the test must not raise its own priority
    t = t[:t.index("[bus]")]  # no router here: the default bus (peer, listens and connects nowhere)
    for k, v in extra_scanner.items():
        t = _replace(t, 'mode = "full"\n', f'mode = "full"\n{k} = {v!r}\n')
    path = tmp_path / "station.toml"
    path.write_text(t)
    return {"path": path, "producer": producer, "camera_host": camera_host, "estop": estop,
            "serial": "REPLACE-WITH-SCANNER-SERIAL"}


def _run_scan(config: Path, *, doubles: bool) -> tuple[subprocess.CompletedProcess, float]:
    env = dict(os.environ)
    # with the harvesters/genicam doubles importable the GigE backend gets as far as loading the
    # producer (what a station with harvesters installed does); without, it stops at the import
    env["PYTHONPATH"] = os.pathsep.join([str(DOUBLES), str(REPO)] if doubles else [str(REPO)])
    env.pop("GENICAM_GENTL64_PATH", None)
    t0 = time.monotonic()
    r = subprocess.run([WOUNDSCAN, "scan", "--config", str(config), "--quiet"], env=env, capture_output=True,
                       text=True, timeout=120, stdin=subprocess.DEVNULL)
    return r, time.monotonic() - t0


def _error_line(r: subprocess.CompletedProcess) -> str:
    assert r.returncode != 0, (r.stdout, r.stderr)
    assert "Traceback" not in r.stderr and "Traceback" not in r.stdout, r.stderr
    errors = [ln for ln in r.stderr.splitlines() if "error" in ln.lower() and "WARNING" not in ln]
    assert len(errors) == 1, r.stderr
    assert errors[0].startswith("woundscan scan: error: "), r.stderr
    return errors[0]


def _per_device(line: str, names: list[str]) -> dict[str, str]:
    """'could not connect: A: …; B: …' → {A: '…', B: '…'} (split at the device names, which are known)."""
    body = line.split("could not connect: ", 1)[1]
    pat = "|".join(re.escape(n) for n in names)
    found = list(re.finditer(rf"(?:^|; )({pat}): ", body))
    out = {}
    for m, nxt in zip(found, [*found[1:], None]):
        out[m.group(1)] = body[m.end():nxt.start() if nxt is not None else len(body)]
    return out


def test_station_config_is_complete_and_builds_the_real_backends(tmp_path):
    """Python level: the config passes hardware validation and the factories give the real backends,
    with the configured connect timeouts."""
    from woundscan.acquisition.station.hardware import missing_for_hardware

    st = station_toml(tmp_path, f"unix:{tmp_path}/arm/arm.sock", connect_timeout_s=6.5)
    cfg = load_config(st["path"])
    assert cfg.mode == "hardware" and missing_for_hardware(cfg) == []
    scanner = make_scanner(cfg.scanner)
    camera = make_camera(cfg.camera)
    assert type(scanner) is PhoxiGige and scanner.name == f"phoxi-gige@{st['serial']}"
    assert scanner.config.producer_path == st["producer"] and scanner.connect_timeout_s == 6.5
    assert type(camera) is RtspVisionCamera and camera.name == f"vision-module@{st['camera_host']}"
    assert camera.config.color_location == f"rtsp://{st['camera_host']}/color"
    assert camera.connect_timeout_s == pytest.approx(10.0 + 2.0 + 2.0)


def test_scan_with_unreachable_arm_server_names_the_arm_address(tmp_path):
    arm = f"unix:{tmp_path}/arm/arm.sock"  # nobody listens there
    st = station_toml(tmp_path, arm)
    r, dt = _run_scan(st["path"], doubles=False)
    line = _error_line(r)
    sock = arm.removeprefix("unix:")
    assert line == (f"woundscan scan: error: [arm] address {arm}: cannot read the vision module's calibration: "
                    f"kinova-arm@{arm}: get_info: no arm server listening on {sock} (No such file or directory): "
                    "is `woundscan arm-server` running?"), line
    assert dt < 30.0, dt  # no wait: a missing socket answers at once


@pytest.fixture(scope="module")
def arm_server():
    """A real arm server (simulated arm) on a loopback port: what the station's arm service answers."""
    with ArmServerProcess("sim", seed=1) as srv:
        yield srv.address


@pytest.mark.parametrize("doubles", [True, False], ids=["harvesters-double", "this-venv"])
def test_scan_on_a_station_without_devices_names_every_failing_device(tmp_path, arm_server, doubles):
    st = station_toml(tmp_path, arm_server)
    r, dt = _run_scan(st["path"], doubles=doubles)
    line = _error_line(r)
    scanner, camera, estop = f"phoxi-gige@{st['serial']}", f"vision-module@{st['camera_host']}", f"estop@{st['estop']}"
    assert line.startswith("woundscan scan: error: could not connect: "), line
    failures = _per_device(line, [scanner, camera, estop, f"kinova-arm@{arm_server}"])
    # the arm server answered: the arm is not among the failures, the three devices are
    assert sorted(failures) == sorted([scanner, camera, estop]), line
    if doubles:
        assert f"connect: GenTL producer {st['producer']} does not exist" in failures[scanner], line
    else:
        assert ("connect: the GigE Vision backend needs harvesters" in failures[scanner]
                or f"GenTL producer {st['producer']} does not exist" in failures[scanner]), line
    assert f"connect: color stream rtsp://{st['camera_host']}/color" in failures[camera], line
    assert f"open: serial port {st['estop']} does not exist" in failures[estop], line
    # each device failed at once on a refused or missing resource; none waited out its connect
    # timeout (scanner 20 s, camera 14 s), which would read "no answer within"
    assert "no answer within" not in line, line
    assert dt < 30.0, dt  # 5.6-12 s seen (start-up and the arm's connect), loaded 2-core host
