"""The real PhoXi backends (GigE Vision via harvesters, PhoXi Control via phoxi_api) against the
vendor doubles in tests/doubles, which replay frames the PhoXi simulator rendered in device-native form.
"""

from __future__ import annotations

import asyncio
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from woundscan.core.errors import BadFrame, DeviceBusy, DeviceDisconnected, DeviceNotFound, DeviceTimeout
from woundscan.drivers.phoxi.config import PhoxiControlConfig, PhoxiGigeConfig, ReconnectConfig, make_scanner
from woundscan.drivers.phoxi.convert import PHOXI_M_HALF, native_to_scanframe
from woundscan.core.transforms import look_at
from woundscan.mocks.phoxi_sim import PhoxiSim, PhoxiSimConfig
from woundscan.mocks.world import SimErrorConfig, box_part, make_world, plane_part, scene_from_parts

DOUBLES = str(Path(__file__).parent / "doubles")
VENDOR_MODULES = ("harvesters", "genicam", "phoxi_api")
SERIAL = "PHX-M-0421"
DEVICE_ID = "InstalledExamples-basic-example"
FLOOR_Z = -0.30
FAST_RECONNECT = ReconnectConfig(max_attempts=4, initial_delay_s=0.01, max_delay_s=0.04, factor=2.0)


def _vendor(name: str) -> bool:
    return any(name == m or name.startswith(m + ".") for m in VENDOR_MODULES)


@pytest.fixture(scope="module")
def doubles():
    """Put the vendor doubles in sys.modules for this module only, then restore whatever was there."""
    saved = {k: v for k, v in sys.modules.items() if _vendor(k)}
    for k in saved:
        del sys.modules[k]
    sys.path.insert(0, DOUBLES)
    try:
        import harvesters._fake
        import phoxi_api._fake

        yield harvesters._fake, phoxi_api._fake
    finally:
        sys.path.remove(DOUBLES)
        for k in [k for k in sys.modules if _vendor(k)]:
            del sys.modules[k]
        sys.modules.update(saved)


@pytest.fixture(scope="module")
def sim_frames():
    """Three simulator renders (half resolution) of a floor with a box, in PhoXi native form."""
    parts = [plane_part((0.45, 0.0, FLOOR_Z), (0, 0, 1), 1.5),
             box_part((0.40, -0.06, FLOOR_Z - 0.01), (0.50, 0.06, FLOOR_Z + 0.05))]
    w = make_world(scene_from_parts("b", parts), SimErrorConfig.none(), seed=3, fk=lambda q: np.eye(4))
    T = look_at((0.45, 0.0, FLOOR_Z + 0.65), (0.45, 0.0, FLOOR_Z), up_hint=(1.0, 0.0, 0.0))
    w.set_T_base_flange(w.flange_for_scanner_pose(T, nominal=False))
    sim = PhoxiSim(w, PhoxiSimConfig(resolution="half", time_scale=0.0))
    frames = [sim.render(timestamp=1000.0 + k) for k in range(3)]
    assert np.count_nonzero(frames[0].point_cloud_mm[..., 2] > 0) > 100_000
    return sim, frames


@pytest.fixture
def gige(doubles, sim_frames, tmp_path, monkeypatch):
    fake, _ = doubles
    sim, frames = sim_frames
    producer = fake.write_fake_producer(tmp_path / "PhotoneoProducer.cti")
    monkeypatch.setenv("GENICAM_GENTL64_PATH", str(tmp_path))
    dev = fake.install(SERIAL, frames, sim.intrinsics)
    yield dev, producer
    fake.uninstall_all()


@pytest.fixture
def pxc(doubles, sim_frames, tmp_path, monkeypatch):
    _, fake = doubles
    sim, frames = sim_frames
    lib = tmp_path / "PhoXiControl" / "API" / "lib" / "libPhoXi_API.so"
    lib.parent.mkdir(parents=True)
    lib.write_bytes(b"\x7fELF")
    monkeypatch.setenv("PHOXI_CONTROL_PATH", str(tmp_path / "PhoXiControl"))
    unit = fake.APP.install(DEVICE_ID, frames, sim.intrinsics)
    yield unit, fake.APP
    fake.APP.reset()


def gige_cfg(**kw) -> PhoxiGigeConfig:
    base = dict(serial=SERIAL, mode="half", scan_timeout_s=3.0, fetch_timeout_s=0.4, connect_timeout_s=5.0,
                reconnect=FAST_RECONNECT)
    return PhoxiGigeConfig(**{**base, **kw})


def pxc_cfg(**kw) -> PhoxiControlConfig:
    base = dict(device_id=DEVICE_ID, mode="half", scan_timeout_s=3.0, fetch_timeout_s=0.4, connect_timeout_s=5.0,
                reconnect=FAST_RECONNECT)
    return PhoxiControlConfig(**{**base, **kw})


def expected(sim_frames, k: int, name: str):
    """What the simulator's own Scanner returns for render k (PhoxiSim._render_frame)."""
    sim, frames = sim_frames
    return native_to_scanframe(frames[k], sim.intrinsics, device=name)


def assert_same_frame(got, want, conf_atol=1e-7, intensity_atol=1e-7):
    assert got.points.shape == want.points.shape and got.points.dtype == np.float32
    np.testing.assert_array_equal(np.isnan(got.points), np.isnan(want.points))
    np.testing.assert_allclose(got.points, want.points, atol=1e-7, equal_nan=True)
    np.testing.assert_allclose(got.normals, want.normals, atol=1e-6, equal_nan=True)
    np.testing.assert_allclose(got.intensity, want.intensity, atol=intensity_atol)
    np.testing.assert_allclose(got.confidence, want.confidence, atol=conf_atol)
    for a in ("width", "height", "fx", "fy", "cx", "cy"):
        assert getattr(got.intrinsics, a) == pytest.approx(getattr(want.intrinsics, a), rel=1e-9)
    assert got.device == want.device


# ---- frames and the vendor call sequence -------------------------------------------------------------
async def test_gige_frames_equal_simulator_frames_and_device_is_configured_as_documented(gige, sim_frames):
    dev, _ = gige
    sc = make_scanner(gige_cfg())
    await sc.connect()
    try:
        t0 = time.time()
        f1 = await sc.scan()
        f2 = await sc.scan()
        t1 = time.time()
    finally:
        await sc.close()
    # Mono12 texture and Confidence8 quantise; the cloud and normals arrive bit-exact
    assert_same_frame(f1, expected(sim_frames, 0, sc.name), conf_atol=4.0 / 255 / 2 + 1e-6,
                      intensity_atol=0.5 / 4095 + 1e-7)
    assert_same_frame(f2, expected(sim_frames, 1, sc.name), conf_atol=4.0 / 255 / 2 + 1e-6,
                      intensity_atol=0.5 / 4095 + 1e-7)
    assert not np.allclose(np.nan_to_num(f1.points), np.nan_to_num(f2.points))  # two different renders
    assert (f1.frame_id, f2.frame_id) == (1, 2) and t0 <= f1.timestamp <= f2.timestamp <= t1

    # the device was left in the documented software-trigger / multi-component state
    assert dev.trigger == {"selector": "FrameStart", "mode": "On", "source": "Software"}
    assert dev.output_mode == "CalibratedABC_Grid"
    assert {c for c, on in dev.enabled.items() if on} == {"Range", "Intensity", "Normal", "Confidence"}
    assert dev.pixel_format["Range"] == dev.pixel_format["Normal"] == "Coord3D_ABC32f"
    log = dev.log
    start = log.index(("start",))
    assert all(c[0] != "set" or c[1] == "TLParamsLocked" for c in log[start:])  # settings before streaming
    per_scan = [c[0] if c[0] != "execute" else c[1] for c in log[start:] if c[0] in ("execute", "fetch", "queue")]
    assert per_scan[:7] == ["AcquisitionStart", "TriggerSoftware", "fetch", "queue", "TriggerSoftware", "fetch",
                            "queue"]
    assert ("fetch", 0.4) in log
    # close: acquisition stopped, acquirer destroyed, harvester reset, device free again
    assert ("destroy",) in log and ("reset",) in log and log.index(("destroy",)) < log.index(("reset",))
    assert not dev.opened and not dev.acquiring


async def test_phoxi_control_frames_equal_simulator_frames_and_call_sequence(pxc, sim_frames):
    unit, _ = pxc
    sc = make_scanner(pxc_cfg())
    await sc.connect()
    try:
        f1 = await sc.scan()
        f2 = await sc.scan()
    finally:
        await sc.close()
    assert_same_frame(f1, expected(sim_frames, 0, sc.name))
    assert_same_frame(f2, expected(sim_frames, 1, sc.name))
    assert (f1.frame_id, f2.frame_id) == (sim_frames[1][0].frame_index, sim_frames[1][1].frame_index)
    names = [c[0] for c in unit.log if c[0] != "device_list"]
    assert names[:4] == ["connect", "frame_settings", "trigger_mode_set", "acquisition_start"]
    fs = unit.calls("frame_settings")[0][1]
    assert fs == {"PointCloud": True, "NormalMap": True, "DepthMap": True, "ConfidenceMap": True, "Texture": True}
    assert unit.trigger_mode == "Software"
    triggers, gets = unit.calls("trigger"), unit.calls("get_frame")
    assert triggers == [("trigger", False, False)] * 2
    assert [g[1] for g in gets] == [f1.frame_id, f2.frame_id] and all(g[2] == 400 for g in gets)
    assert unit.log[-1] == ("disconnect", False, True) and unit.client is None and not unit.acquiring


# ---- typed errors naming device and operation ------------------------------------------------------------
@pytest.mark.parametrize("case", ["no_serial", "no_producer", "bad_producer", "no_env", "busy"])
async def test_gige_connect_errors(gige, tmp_path, monkeypatch, case):
    dev, producer = gige
    kw, want, text = {}, DeviceNotFound, None
    if case == "no_serial":
        kw, text = {"serial": "NOPE-1"}, "no device with serial 'NOPE-1'"
    elif case == "no_producer":
        kw, text = {"producer_path": tmp_path / "missing.cti"}, "missing.cti does not exist"
    elif case == "bad_producer":
        bad = tmp_path / "sub" / "bad.cti"
        bad.parent.mkdir()
        bad.write_text("not a library")
        kw, text = {"producer_path": bad}, "invalid ELF header"
    elif case == "no_env":
        monkeypatch.delenv("GENICAM_GENTL64_PATH")
        text = "GENICAM_GENTL64_PATH"
    elif case == "busy":
        dev.held_by_other, want, text = True, DeviceBusy, "another client"
    sc = make_scanner(gige_cfg(**kw))
    with pytest.raises(want) as ei:
        await sc.connect()
    assert ei.value.device == sc.name and ei.value.operation == "connect"
    assert text in str(ei.value)
    assert not sc.connected and not dev.opened


@pytest.mark.parametrize("kind,want,text", [
    ("timeout", DeviceTimeout, "no frame within fetch_timeout_s=0.4 s"),
    ("disconnect", DeviceDisconnected, "link lost"),
    ("pixel_format", BadFrame, "Range arrived as Coord3D_C32f"),
    ("missing_component", BadFrame, "expected 4 parts"),
    ("truncated", BadFrame, "truncated"),
])
async def test_gige_scan_errors(gige, kind, want, text):
    dev, _ = gige
    sc = make_scanner(gige_cfg())
    await sc.connect()
    try:
        dev.fail_next(kind)
        with pytest.raises(want) as ei:
            await sc.scan()
        assert ei.value.device == sc.name and ei.value.operation == "scan" and text in str(ei.value)
        if kind == "disconnect":
            assert not sc.link_up
            dev.plug_in()
        frame = await sc.scan()  # the next scan works (after a reconnect where the link was lost)
        assert np.count_nonzero(frame.valid) > 100_000
    finally:
        await sc.close()


@pytest.mark.parametrize("case", ["no_lib", "not_running", "unknown_id", "occupied"])
async def test_phoxi_control_connect_errors(pxc, monkeypatch, case):
    unit, app = pxc
    kw, want, text = {}, DeviceNotFound, None
    if case == "no_lib":
        monkeypatch.delenv("PHOXI_CONTROL_PATH")
        text = "PHOXI_CONTROL_PATH"
    elif case == "not_running":
        app.running, text = False, "PhoXi Control is not running"
    elif case == "unknown_id":
        kw, text = {"device_id": "XYZ-999"}, "does not list 'XYZ-999'"
    elif case == "occupied":
        unit.occupied, want, text = True, DeviceBusy, "not ready"
    sc = make_scanner(pxc_cfg(**kw))
    with pytest.raises(want) as ei:
        await sc.connect()
    assert ei.value.device == sc.name and ei.value.operation == "connect" and text in str(ei.value)
    assert unit.client is None


@pytest.mark.parametrize("kind,want,text", [
    ("timeout", DeviceTimeout, "not delivered within fetch_timeout_s=0.4 s"),
    ("disconnect", DeviceDisconnected, "Device disconnected"),
    ("unsuccessful", BadFrame, "not successful"),
    ("missing_component", BadFrame, "has no NormalMap"),
    ("truncated", BadFrame, "frame is 1032x386 but the calibration is for 1032x772"),
    ("trigger_refused", DeviceBusy, "trigger refused"),
])
async def test_phoxi_control_scan_errors(pxc, kind, want, text):
    unit, _ = pxc
    sc = make_scanner(pxc_cfg())
    await sc.connect()
    try:
        unit.fail_next(kind)
        with pytest.raises(want) as ei:
            await sc.scan()
        assert ei.value.device == sc.name and ei.value.operation == "scan" and text in str(ei.value)
        if kind == "disconnect":
            unit.plug_in()
        frame = await sc.scan()
        assert np.count_nonzero(frame.valid) > 100_000
    finally:
        await sc.close()


async def test_scan_needs_connect_and_refuses_overlap(gige):
    import threading

    dev, _ = gige
    sc = make_scanner(gige_cfg(fetch_timeout_s=2.0))
    with pytest.raises(DeviceDisconnected, match="not connected"):
        await sc.scan()
    await sc.connect()
    try:
        dev.hold_fetch = threading.Event()
        first = asyncio.create_task(sc.scan())
        while not dev.fetch_waiting.is_set():
            await asyncio.sleep(0.005)
        with pytest.raises(DeviceBusy, match="already running") as ei:
            await sc.scan()
        assert ei.value.device == sc.name
        dev.hold_fetch.set()
        assert np.count_nonzero((await first).valid) > 100_000
    finally:
        await sc.close()


# ---- a late frame is never taken for the next scan's -------------------------------------------------------
async def test_gige_flushes_the_stream_after_a_timeout(gige, sim_frames):
    dev, _ = gige
    dev.late_s = 0.8  # frame 0 arrives after the 0.4 s fetch timeout
    sc = make_scanner(gige_cfg())
    await sc.connect()
    try:
        dev.fail_next("late")
        with pytest.raises(DeviceTimeout):
            await sc.scan()
        await asyncio.sleep(0.5)  # frame 0 is now complete in the stream
        f = await sc.scan()
    finally:
        await sc.close()
    assert_same_frame(f, expected(sim_frames, 1, sc.name), conf_atol=0.01, intensity_atol=0.001)
    i = dev.log.index(("fetch", 0.4))
    assert [c[0] for c in dev.log[i:] if c[0] in ("stop", "start", "fetch")][:4] == ["fetch", "stop", "start", "fetch"]


async def test_phoxi_control_asks_for_the_triggered_frame_id(pxc, sim_frames):
    unit, _ = pxc
    unit.late_s = 0.8
    sc = make_scanner(pxc_cfg())
    await sc.connect()
    try:
        unit.fail_next("late")
        with pytest.raises(DeviceTimeout):
            await sc.scan()
        await asyncio.sleep(0.5)
        f = await sc.scan()
    finally:
        await sc.close()
    assert_same_frame(f, expected(sim_frames, 1, sc.name))


# ---- reconnect with back-off -----------------------------------------------------------------------------
@pytest.mark.parametrize("backend", ["gige", "phoxi-control"])
async def test_reconnect_with_backoff_after_disconnect(request, backend, sim_frames):
    if backend == "gige":
        dev, _ = request.getfixturevalue("gige")
        sc = make_scanner(gige_cfg())
    else:
        dev, _ = request.getfixturevalue("pxc")
        sc = make_scanner(pxc_cfg())
    await sc.connect()
    try:
        await sc.scan()
        dev.unplug()
        with pytest.raises(DeviceDisconnected) as ei:
            await sc.scan()
        assert ei.value.device == sc.name
        dev.plug_in()
        if backend == "gige":
            dev.hidden_updates = 2  # the unit is still booting for two discoveries
        else:
            dev.hidden_lists = 2
        t0 = time.monotonic()
        f = await sc.scan()
        assert time.monotonic() - t0 >= 0.01 + 0.02
        assert sc.reconnects == 1 and sc.last_reconnect_delays == [0.01, 0.02]
        assert np.count_nonzero(f.valid) > 100_000
        if backend == "gige":
            # the lost session was released before the new one was opened
            assert dev.log.count(("destroy",)) == 1 and dev.log.count(("open", {"serial_number": SERIAL})) == 2
    finally:
        await sc.close()


async def test_reconnect_is_bounded(gige):
    dev, _ = gige
    sc = make_scanner(gige_cfg())
    await sc.connect()
    try:
        dev.unplug()
        with pytest.raises(DeviceDisconnected):
            await sc.scan()
        dev.plug_in()
        dev.hidden_updates = 10
        with pytest.raises(DeviceDisconnected) as ei:
            await sc.scan()
        assert ei.value.operation == "reconnect" and "gave up after 4 attempts" in str(ei.value)
        assert f"no device with serial {SERIAL!r}" in str(ei.value)
        assert sc.last_reconnect_delays == [0.01, 0.02, 0.04]
        dev.hidden_updates = 0
        assert np.count_nonzero((await sc.scan()).valid) > 100_000  # and recovers once the unit is back
    finally:
        await sc.close()


# ---- close, event loop ---------------------------------------------------------------------------------------
async def test_close_releases_everything(gige, pxc):
    dev, _ = gige
    unit, _ = pxc
    g, p = make_scanner(gige_cfg()), make_scanner(pxc_cfg())
    await g.connect()
    await p.connect()
    await g.scan()
    await p.scan()
    await g.close()
    await p.close()
    assert not g.connected and not p.connected
    assert not dev.opened and not dev.acquiring and dev.log[-1] == ("reset",)
    assert unit.client is None and not unit.acquiring
    # both can be opened again by someone else
    g2 = make_scanner(gige_cfg())
    await g2.connect()
    await g2.close()
    with pytest.raises(DeviceDisconnected):
        await g.scan()


@pytest.mark.parametrize("backend", ["gige", "phoxi-control"])
async def test_event_loop_stays_responsive_during_a_slow_fetch(request, backend):
    import threading

    if backend == "gige":
        dev, _ = request.getfixturevalue("gige")
        sc = make_scanner(gige_cfg(fetch_timeout_s=2.0))
    else:
        dev, _ = request.getfixturevalue("pxc")
        sc = make_scanner(pxc_cfg(fetch_timeout_s=2.0))
    await sc.connect()
    try:
        dev.hold_fetch = threading.Event()
        scan = asyncio.create_task(sc.scan())
        deadline = time.monotonic() + 2.0
        while not dev.fetch_waiting.is_set():  # the fetch is now blocked in the vendor thread
            assert time.monotonic() < deadline
            await asyncio.sleep(0.005)
        ticks = 0
        for _ in range(20):  # the loop keeps running other work meanwhile
            await asyncio.sleep(0.005)
            ticks += 1
        assert ticks == 20 and not scan.done() and dev.fetch_waiting.is_set()
        dev.hold_fetch.set()
        assert np.count_nonzero((await scan).valid) > 100_000
    finally:
        await sc.close()


# ---- config, discovery, probe, optional import ---------------------------------------------------------------
def test_config_validation():
    with pytest.raises(ValidationError, match="fetch_timeout_s"):
        PhoxiGigeConfig(serial="A", scan_timeout_s=2.0, fetch_timeout_s=2.0)
    with pytest.raises(ValidationError, match="serial"):
        PhoxiGigeConfig(serial="")
    with pytest.raises(ValidationError, match="max_delay_s"):
        ReconnectConfig(initial_delay_s=2.0, max_delay_s=1.0)
    with pytest.raises(ValidationError, match="extra"):
        PhoxiControlConfig(device_id="x", device="typo")
    assert ReconnectConfig(max_attempts=5, initial_delay_s=0.5, max_delay_s=1.5).delays() == [0.5, 1.0, 1.5, 1.5]
    assert make_scanner(PhoxiGigeConfig(serial="S1")).name == "phoxi-gige@S1"
    assert make_scanner(PhoxiControlConfig(device_id="D1", name="left")).name == "left"
    assert make_scanner(PhoxiGigeConfig(serial="S1")).intrinsics.width == 2064
    with pytest.raises(TypeError):
        make_scanner(PhoxiSimConfig())


async def test_list_devices_and_probe(gige, pxc):
    from woundscan.drivers.phoxi import gige as g
    from woundscan.drivers.phoxi import phoxi_control as p

    found = await asyncio.to_thread(g.list_devices)
    assert [d["serial_number"] for d in found] == [SERIAL] and found[0]["vendor"] == "Photoneo"
    ids = await asyncio.to_thread(p.list_devices)
    assert [d["id"] for d in ids] == [DEVICE_ID] and ids[0]["ready"] is True
    info = await g.probe(gige_cfg())
    assert info["serial"] == SERIAL and info["model"] == "PhoXi3DScanner-M"
    assert info["intrinsics"]["width"] == PHOXI_M_HALF.width
    info = await p.probe(pxc_cfg())
    assert info["device_id"] == DEVICE_ID and info["info"]["id"] == DEVICE_ID
    with pytest.raises(DeviceNotFound):
        await g.probe(gige_cfg(serial="OTHER"))


def test_backends_import_without_vendor_packages():
    code = ("import sys; import woundscan.drivers.phoxi.gige, woundscan.drivers.phoxi.phoxi_control, woundscan.drivers.phoxi.config; "
            "bad = [m for m in sys.modules if m.split('.')[0] in ('harvesters', 'genicam', 'phoxi_api')]; "
            "assert not bad, bad")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                       cwd=str(Path(__file__).parent.parent))
    assert r.returncode == 0, r.stderr
