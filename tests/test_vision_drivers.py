"""Vision-module drivers: RTSP through a real gst-rtsp-server process on loopback and the real GStreamer
decode path; USB RealSense through the SDK's own software device (rs.software_device).

RTSP: depth arrives bit-exact (16-bit through rtpgstpay/rtpgstdepay), colour within an H.264 PSNR
bound, colour and depth of one served instant are paired, a killed server is reported and a
restarted one picked up again, a missing GStreamer element is named. USB: depth is aligned to colour
where the extrinsics put it, units become millimetres, timestamps are the device's, loss is reported.
"""

from __future__ import annotations

import asyncio
import json
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from woundscan.core.errors import ConfigError, DeviceDisconnected, DeviceError
from woundscan.drivers.realsense import RtspCameraConfig, UsbCameraConfig, make_camera, probe
from woundscan.drivers.realsense.calibration import load_calibration_file, resolve_calibration
from woundscan.drivers.realsense.gst import GstUnavailable
from woundscan.drivers.realsense.rtsp import RtspStream, RtspVisionCamera
from woundscan.core.types import VISION_COLOR_1280x720, VISION_DEPTH_480x270, CameraIntrinsics

ROOT = Path(__file__).resolve().parents[1]
FPS = 15  # the served rate: enough frames to pair, little CPU on the shared host


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(port: int, dump: Path | None = None, frames_from: Path | None = None,
                 timeout_s: float = 60.0, extra: list[str] = ()) -> subprocess.Popen:
    """The sim RTSP server in its own process: renders 4 frames (and dumps them), or serves a dump."""
    cmd = [sys.executable, "-m", "woundscan.mocks.rtsp_server", "--port", str(port), "--fps", str(FPS), "--frames", "4"]
    if dump is not None:
        cmd += ["--dump", str(dump)]
    if frames_from is not None:
        cmd += ["--frames-from", str(frames_from)]
    cmd += list(extra)
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + timeout_s
    line = ""
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if line.startswith("READY") or proc.poll() is not None:
            break
    if not line.startswith("READY"):
        proc.kill()
        raise RuntimeError(f"RTSP sim server did not start: {line!r} {proc.stderr.read()[-2000:]}")
    return proc


def stop_server(proc: subprocess.Popen) -> None:
    proc.kill()
    proc.wait(timeout=10)
    proc.stdout.close()
    proc.stderr.close()


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    dump = tmp_path_factory.mktemp("rtsp") / "frames.npz"
    port = free_port()
    proc = start_server(port, dump)
    frames = np.load(dump)
    yield port, frames["color"], frames["depth"], dump
    stop_server(proc)


def cfg_for(port: int, **kw) -> RtspCameraConfig:
    return RtspCameraConfig(host=f"127.0.0.1:{port}", **kw)


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return float(10 * np.log10(255.0 ** 2 / max(mse, 1e-12)))


async def wait_sender_clock(cam: RtspVisionCamera, timeout_s: float = 10.0) -> None:
    """Until both streams carry the sender's capture time (the first RTCP SR has arrived)."""
    deadline = time.monotonic() + timeout_s
    while not all(s.timestamp_source == "sender" for s in cam.status().values()):
        assert time.monotonic() < deadline, f"no RTCP sender clock: {cam.status()}"
        await asyncio.sleep(0.05)


# ---- RTSP ----------------------------------------------------------------------------------------------
async def test_rtsp_depth_is_bit_exact_colour_close_and_pairs_match(served):
    port, colors, depths, _ = served
    assert colors.shape[1:] == (720, 1280, 3) and depths.shape[1:] == (270, 480)
    cam = make_camera(cfg_for(port))
    assert isinstance(cam, RtspVisionCamera)
    await cam.connect(timeout_s=15)
    try:
        await wait_sender_clock(cam)
        seen = set()
        for _ in range(6):
            # generous age: on the loaded CI host the server's encoder alone can take a few hundred ms
            f = await cam.capture(timeout_s=10, max_age_s=1.0)
            assert 0.0 <= time.time() - f.color_timestamp < 1.1  # max_age_s held when capture() returned
            assert f.depth.dtype == np.uint16 and f.depth.shape == (270, 480)
            idx = [k for k in range(len(depths)) if np.array_equal(f.depth, depths[k])]
            assert len(idx) == 1, "decoded depth is not bit-identical to any served frame"
            k = idx[0]
            seen.add(k)
            scores = [psnr(f.color, c) for c in colors]
            # lossy but close, and the colour frame is the one served with this depth frame; a mis-pair
            # says how both streams were stamped (source, clock jumps, missing sender times, the stamps)
            assert scores[k] > 28.0, (scores, cam.pairing_state(f))
            assert int(np.argmax(scores)) == k, (f"colour of served frame {np.argmax(scores)} paired with depth {k}: "
                                                 f"{cam.pairing_state(f)}")
            assert abs(f.color_timestamp - f.depth_timestamp) <= cam.config.pair_tolerance_s
            assert f.color_intrinsics == VISION_COLOR_1280x720 and f.depth_intrinsics == VISION_DEPTH_480x270
            await asyncio.sleep(1.3 / FPS)
        assert len(seen) >= 2, "always the same frame: the stream is not advancing"
        st = cam.status()
        assert st["depth"].caps == "video/x-raw,format=GRAY16_LE,width=480,height=270"
        assert st["color"].state == st["depth"].state == "ok"
    finally:
        await cam.close()


async def test_rtsp_sender_clock_jump_is_not_paired(served):
    """Every 3rd depth frame dated 0.9 periods early lands 0.1 period after the previous colour frame.
    Depth decodes far sooner than colour, so a naive newest-pair would pair it with the previous
    colour frame; the driver must notice that the stamp is off the stream's frame grid and leave that
    frame unpaired."""
    _, colors, depths, dump = served
    port = free_port()
    proc = start_server(port, frames_from=dump, extra=["--clock-fault-every", "3"])
    cam = make_camera(cfg_for(port, pair_tolerance_s=0.3 / FPS))
    try:
        await cam.connect(timeout_s=15)
        await wait_sender_clock(cam)
        # the first sender reports refine the clock mapping by a few ms (measured 8 ms on colour): the
        # grid check sees a step there and re-locks; from then on colour must never be flagged
        await asyncio.sleep(0.5)
        color_jumps_settled = cam.status()["color"].clock_jumps
        for _ in range(8):
            f = await cam.capture(timeout_s=10, max_age_s=1.0)
            k = [k for k in range(len(depths)) if np.array_equal(f.depth, depths[k])][0]
            scores = [psnr(f.color, c) for c in colors]
            assert int(np.argmax(scores)) == k, (f"colour of served frame {np.argmax(scores)} paired with depth {k}; "
                                                 f"{cam.status()['depth']}")
            await asyncio.sleep(0.7 / FPS)
        assert cam.status()["depth"].clock_jumps >= 2
        assert cam.status()["color"].clock_jumps == color_jumps_settled, cam.status()["color"]
    finally:
        await cam.close()
        stop_server(proc)


def test_rtsp_frame_grid_flags_a_jumped_stamp_whose_predecessor_was_lost():
    """The CI flake of the clock-jump test: the frame before a jumped stamp was dropped, so the jumped
    stamp sat 1.1 periods after the last frame the driver saw and was trusted. Only its phase tells."""
    s = RtspStream("depth", "rtsp://127.0.0.1:1/depth", RtspCameraConfig(host="127.0.0.1:1"), "vision")
    P = s._frame_period_s = 1 / 15
    t0 = 1000.0
    on_grid = [s._off_the_frame_grid(t0 + k * P + 2e-5 * (-1) ** k) for k in range(5)]  # µs jitter: trusted
    assert on_grid == [False] * 5
    assert s._off_the_frame_grid(t0 + 6 * P - 0.9 * P)  # frame 5 lost, frame 6 dated 0.9 periods early
    assert not s._off_the_frame_grid(t0 + 7 * P)  # the grid still holds
    assert s._off_the_frame_grid(t0 + 7.2 * P)  # same slot as the previous one: a second exposure is impossible
    # a real clock step of 20 ms costs one frame: the second stamp in step re-locks the grid
    step = [s._off_the_frame_grid(t0 + k * P + 0.02) for k in range(8, 12)]
    assert step == [True, False, False, False], step
    # after the step, a jumped stamp is still caught (the grid moved with the step)
    assert s._off_the_frame_grid(t0 + 13 * P + 0.02 - 0.9 * P) and not s._off_the_frame_grid(t0 + 14 * P + 0.02)
    # the first stamp after a second's gap is trusted (a nominal frame rate's phase drifts across it)
    assert not s._off_the_frame_grid(t0 + 40 * P + 0.031)


class _Ring:
    """A stream's ring as _newest_pair sees it (no pipeline)."""

    def __init__(self, frames):
        self.frames = frames
        self.status = type("S", (), {"timestamp_source": "sender", "clock_jumps": 0, "no_sender_time": 0,
                                     "implausible_sender_time": 0, "frames": len(frames)})()

    def newest(self):
        return list(self.frames)


def _frame(t, seq, source="sender", suspect=False, kind="color"):
    from woundscan.drivers.realsense.rtsp import DecodedFrame

    data = np.zeros((2, 2, 3) if kind == "color" else (2, 2), np.uint8 if kind == "color" else np.uint16)
    return DecodedFrame(data, t, t + 0.02, t if source == "sender" else None, seq, source, suspect)


def test_rtsp_pairing_straddling_the_tolerance():
    """The pairing rule alone, on stamps either side of pair_tolerance_s (12 ms; a period is 66.7 ms at
    15 fps): a depth frame pairs with the closest colour frame of the same timestamp source only
    within the tolerance, newest depth first; otherwise the older depth frame's pair, or none."""
    cam = RtspVisionCamera(cfg_for(1))
    tol, P, t0 = cam.config.pair_tolerance_s, 1 / 15, 1000.0

    def pair(colors, depths):
        cam.streams = {"color": _Ring(colors), "depth": _Ring(depths)}
        got = cam._newest_pair(0.0)
        return None if got is None else (got[0].seq, got[1].seq)

    d_old, d_new = _frame(t0, 1, kind="depth"), _frame(t0 + P, 2, kind="depth")
    # newest depth: colour 11.9 ms off pairs, the next frame's colour (one period minus that) does not
    assert pair([_frame(t0 + P - (tol - 1e-4), 11), _frame(t0 + 2 * P - (tol - 1e-4), 12)], [d_old, d_new]) == (11, 2)
    # colour 12.1 ms off the newest depth: refused there; the older depth has no colour within 12 ms either
    assert pair([_frame(t0 + P + tol + 1e-4, 12)], [d_old, d_new]) is None
    # ... and with a colour frame matching the older depth, that older pair is taken (never a 12.1 ms one)
    assert pair([_frame(t0 + 0.003, 10), _frame(t0 + P + tol + 1e-4, 12)], [d_old, d_new]) == (10, 1)
    # half a period off (33 ms at 15 fps) is far outside: no pair at all
    assert pair([_frame(t0 + P / 2, 13)], [d_old]) is None
    # a sender stamp never pairs with an arrival stamp, however close; a clock-suspect stamp never pairs
    assert pair([_frame(t0 + P, 14, source="arrival")], [d_new]) is None
    assert pair([_frame(t0 + P, 15, suspect=True)], [d_new]) is None
    assert pair([_frame(t0 + P, 16)], [_frame(t0 + P, 3, suspect=True, kind="depth")]) is None
    # a mis-pair explains itself: both streams' counters and stamps, and the pair's two capture times
    cam.streams = {"color": _Ring([_frame(t0 + P, 16)]), "depth": _Ring([d_new])}
    from types import SimpleNamespace

    line = cam.pairing_state(SimpleNamespace(color_timestamp=t0 + P + 0.005, depth_timestamp=t0 + P))
    assert "Δ +5.0 ms" in line and "color: timestamp_source=sender clock_jumps=0 no_sender_time=0" in line
    assert "depth: timestamp_source=sender" in line and "#16" in line and "#2" in line


async def test_rtsp_probe_reports_expected_caps_and_dead_urls(served):
    port = served[0]
    res = await probe(cfg_for(port), timeout_s=10)
    by = {r.kind: r for r in res}
    assert by["color"].ok and (by["color"].width, by["color"].height, by["color"].format) == (1280, 720, "RGB")
    assert by["depth"].ok and (by["depth"].width, by["depth"].height, by["depth"].format) == (480, 270, "GRAY16_LE")
    dead = await probe(cfg_for(free_port()), timeout_s=3)
    assert [r.ok for r in dead] == [False, False]
    assert all(r.error for r in dead)


@pytest.mark.parametrize("field,value", [("color_decoders", ("nosuchdec_h264",)),
                                         ("depth_depayloader", "rtpnosuchdepay"),
                                         ("source", "rtspnosuchsrc")])
async def test_rtsp_missing_element_is_named(field, value):
    cam = RtspVisionCamera(cfg_for(free_port(), **{field: value}))
    t0 = time.monotonic()
    with pytest.raises(GstUnavailable) as e:
        await cam.connect(timeout_s=5)
    assert (value[0] if isinstance(value, tuple) else value) in str(e.value)
    assert "not found" in str(e.value) or "no H.264 decoder" in str(e.value)
    assert time.monotonic() - t0 < 2.0  # refused before any network wait
    assert not cam.connected


async def test_rtsp_connect_to_nothing_names_the_url():
    port = free_port()
    cam = RtspVisionCamera(cfg_for(port, connect_timeout_s=4))
    with pytest.raises(DeviceDisconnected) as e:
        await cam.connect(timeout_s=8)
    assert f"127.0.0.1:{port}" in str(e.value)


async def test_rtsp_stream_loss_is_reported_and_recovers_on_the_same_port(served):
    dump, depths = served[3], served[2]
    port = free_port()
    proc = await asyncio.to_thread(start_server, port, None, dump)
    # stale_after_s: on the loaded CI host the server's encoder alone has stalled colour for > 0.5 s
    cam = RtspVisionCamera(cfg_for(port, stale_after_s=1.5, reinit_period_s=0.5))
    try:
        await cam.connect(timeout_s=15)
        await cam.capture()
        stop_server(proc)
        t_kill = time.monotonic()
        while True:  # the next captures fail fast with the stream named, not after the capture timeout
            try:
                await cam.capture(timeout_s=3)
            except DeviceDisconnected as e:
                assert "stream rtsp://127.0.0.1" in str(e) and "lost" in str(e)
                break
            assert time.monotonic() - t_kill < 3.0, "loss not reported"
            await asyncio.sleep(0.02)
        t_lost = time.monotonic() - t_kill
        assert t_lost < 3.0
        with pytest.raises(DeviceDisconnected):
            await cam.capture(timeout_s=3)
        await asyncio.sleep(1.2)  # reinit attempts against a closed port
        assert cam.status()["color"].reinits >= 1 and cam.status()["color"].state == "lost"

        proc = await asyncio.to_thread(start_server, port, None, dump)
        t_back = time.monotonic()
        while True:
            try:
                f = await cam.capture(timeout_s=3)
                break
            except DeviceDisconnected:
                assert time.monotonic() - t_back < 20.0, f"no recovery: {cam.status()}"
                await asyncio.sleep(0.1)
        assert any(np.array_equal(f.depth, d) for d in depths)
        assert all(s.state == "ok" for s in cam.status().values())
    finally:
        await cam.close()
        if proc.poll() is None:
            stop_server(proc)


async def test_rtsp_other_stream_modes_scale_intrinsics_and_keep_all_16_bits(tmp_path):
    # 424x240 depth (the module's other depth mode) with values over the whole uint16 range, 640x360 colour
    rng = np.random.default_rng(5)
    depth = rng.integers(0, 65536, size=(2, 240, 424), dtype=np.uint16)
    depth[0, 0, :4] = (0, 1, 32768, 65535)
    yy, xx = np.mgrid[0:360, 0:640]
    color = np.stack([np.stack([(xx + 40 * k) % 256, yy % 256, (xx + yy) % 256], -1) for k in range(2)]).astype(np.uint8)
    npz = tmp_path / "modes.npz"
    np.savez(npz, color=color, depth=depth)
    port = free_port()
    proc = await asyncio.to_thread(start_server, port, None, npz)
    cam = RtspVisionCamera(cfg_for(port))
    try:
        await cam.connect(timeout_s=15)
        f = await cam.capture()
        assert any(np.array_equal(f.depth, d) for d in depth)
        assert f.depth_intrinsics == VISION_DEPTH_480x270.scaled(424, 240)
        assert f.color_intrinsics == VISION_COLOR_1280x720.scaled(640, 360)
        assert f.color.shape == (360, 640, 3)
        await cam.close()
        # a colour sender offset moves colour stamps: 30 ms is beyond the 12 ms pairing tolerance
        cam = RtspVisionCamera(cfg_for(port, color_sender_offset_s=0.030))
        await cam.connect(timeout_s=15)
        await wait_sender_clock(cam)
        await asyncio.sleep(0.6)  # the colour ring (4 frames at 15 fps) now holds sender-stamped frames only
        with pytest.raises(DeviceError, match="no answer within"):
            await cam.capture(timeout_s=1.0)
        assert all(s.timestamp_source == "sender" for s in cam.status().values())
        dts = [d.t - c.t for d in cam.streams["depth"].newest() for c in cam.streams["color"].newest()]
        assert min(abs(dt - 0.030) for dt in dts) < 0.002  # colour of one instant is stamped exactly 30 ms early
    finally:
        await cam.close()
        stop_server(proc)


def test_rtsp_config_is_validated_and_names_the_field():
    with pytest.raises(ValidationError, match="color_url"):
        RtspCameraConfig(color_url="http://x/color")
    with pytest.raises(ValidationError, match="pair_tolerance_s"):
        RtspCameraConfig(pair_tolerance_s=-1)
    with pytest.raises(ValidationError, match="depth_depayloader"):
        RtspCameraConfig(depth_depayloader="rtpgstdepay ! filesink location=/etc/x")
    c = RtspCameraConfig(host="10.1.2.3")
    assert (c.color_location, c.depth_location) == ("rtsp://10.1.2.3/color", "rtsp://10.1.2.3/depth")


def test_calibration_sources(tmp_path):
    from woundscan.drivers.kinova.contract import VisionCalibration

    intr = CameraIntrinsics(424, 240, 300.0, 301.0, 211.0, 119.0)
    T = np.eye(4)
    T[0, 3] = -0.03
    cal = resolve_calibration(VisionCalibration(VISION_COLOR_1280x720, intr, T))
    assert cal.depth_intrinsics == intr and cal.T_color_depth[0, 3] == -0.03
    p = tmp_path / "cal.json"
    p.write_text(json.dumps({"depth_intrinsics": intr.to_dict(), "T_color_depth": T.tolist()}))
    cam = make_camera(RtspCameraConfig(calibration_file=p))
    assert cam.calibration.depth_intrinsics == intr and cam.calibration.color_intrinsics == VISION_COLOR_1280x720
    t = tmp_path / "cal.toml"
    t.write_text("T_color_depth = [[1,0,0,-0.03],[0,1,0,0],[0,0,1,0],[0,0,0,1]]\n")
    assert load_calibration_file(t).T_color_depth[0, 3] == -0.03
    with pytest.raises(ConfigError, match="unknown calibration key"):
        p.write_text(json.dumps({"T_color_depth": T.tolist(), "fx": 3}))
        load_calibration_file(p)
    with pytest.raises(ConfigError, match="does not exist"):
        load_calibration_file(tmp_path / "nope.json")
    bad = T.copy()
    bad[0, 0] = 2.0
    with pytest.raises(ConfigError, match="T_color_depth"):
        p.write_text(json.dumps({"T_color_depth": bad.tolist()}))
        load_calibration_file(p)


# ---- USB (pyrealsense2 software device) ----------------------------------------------------------------
rs = pytest.importorskip("pyrealsense2")

D_INTR = dict(width=640, height=480, fx=380.0, fy=380.0, ppx=320.0, ppy=240.0)
C_INTR = dict(width=1280, height=720, fx=900.0, fy=900.0, ppx=640.0, ppy=360.0)
T_DC = (-0.015, 0.002, 0.001)  # depth → colour translation (m), as a D435's extrinsics


def _intr(d):
    i = rs.intrinsics()
    i.width, i.height, i.fx, i.fy, i.ppx, i.ppy = d["width"], d["height"], d["fx"], d["fy"], d["ppx"], d["ppy"]
    i.model, i.coeffs = rs.distortion.none, [0.0] * 5
    return i


class SoftwareD4xx:
    """An rs.software_device shaped like a D4xx (depth module + RGB module, extrinsics, matcher) and a
    thread that pushes frames at 30 Hz with host-clock (global time) timestamps."""

    def __init__(self, depth_units: float = 0.001, depth_mm: np.ndarray | None = None) -> None:
        self.dev = rs.software_device()
        self.dev.register_info(rs.camera_info.serial_number, "SW0001")
        self.dev.register_info(rs.camera_info.name, "software D4xx")
        self.ds = self.dev.add_sensor("Stereo Module")
        self.cs = self.dev.add_sensor("RGB Camera")
        vs = rs.video_stream()
        vs.type, vs.index, vs.uid, vs.width, vs.height, vs.fps, vs.bpp, vs.fmt = \
            rs.stream.depth, 0, 0, 640, 480, 30, 2, rs.format.z16
        vs.intrinsics = _intr(D_INTR)
        self.dp = self.ds.add_video_stream(vs)
        self.ds.add_read_only_option(rs.option.depth_units, depth_units)
        cv = rs.video_stream()
        cv.type, cv.index, cv.uid, cv.width, cv.height, cv.fps, cv.bpp, cv.fmt = \
            rs.stream.color, 0, 1, 1280, 720, 30, 3, rs.format.rgb8
        cv.intrinsics = _intr(C_INTR)
        self.cp = self.cs.add_video_stream(cv)
        ex = rs.extrinsics()
        ex.rotation, ex.translation = [1, 0, 0, 0, 1, 0, 0, 0, 1], list(T_DC)
        self.dp.register_extrinsics_to(self.cp, ex)
        self.dev.create_matcher(rs.matchers.dlr_c)
        self.depth_units = depth_units
        self.depth = depth_mm if depth_mm is not None else np.full((480, 640), 800, np.uint16)
        self.color = np.zeros((720, 1280, 3), np.uint8)
        self.color[..., 0] = (np.arange(1280) % 256).astype(np.uint8)[None, :]
        self.color[..., 1] = (np.arange(720) % 256).astype(np.uint8)[:, None]
        self.stamps: list[float] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._feed, name="sw-d4xx-feed", daemon=True)

    def start(self):
        self._thread.start()
        return self

    def stop(self):
        self._stop.set()
        self._thread.join(5)

    def _feed(self):
        raw = np.rint(self.depth.astype(np.float64) / (self.depth_units * 1000.0)).astype(np.uint16)
        i = 0
        while not self._stop.is_set():
            t_ms = time.time() * 1000.0
            for sensor, prof, pix, bpp, w in ((self.ds, self.dp, raw, 2, 640), (self.cs, self.cp, self.color, 3, 1280)):
                f = rs.software_video_frame()
                f.pixels, f.bpp, f.stride = pix, bpp, w * bpp
                f.timestamp, f.domain, f.frame_number = t_ms, rs.timestamp_domain.global_time, i
                f.profile = prof.as_video_stream_profile()
                if sensor is self.ds:
                    f.depth_units = self.depth_units
                sensor.on_video_frame(f)
            self.stamps.append(t_ms / 1000.0)
            i += 1
            self._stop.wait(1 / 30)


def expected_colour_pixel(u, v, z):
    P = np.array([(u - D_INTR["ppx"]) / D_INTR["fx"] * z, (v - D_INTR["ppy"]) / D_INTR["fy"] * z, z]) + T_DC
    return C_INTR["fx"] * P[0] / P[2] + C_INTR["ppx"], C_INTR["fy"] * P[1] / P[2] + C_INTR["ppy"]


async def test_usb_depth_is_aligned_to_colour_where_the_extrinsics_put_it():
    depth = np.full((480, 640), 800, np.uint16)
    depth[200:280, 280:360] = 500  # a near square; its centre (319.5, 239.5) at 0.5 m
    sw = SoftwareD4xx(depth_mm=depth).start()
    cam = make_camera(UsbCameraConfig(depth_width=640, depth_height=480), device=sw.dev)
    try:
        await cam.connect()
        f = await cam.capture(max_age_s=0.5)
        assert f.depth.shape == (720, 1280) and f.color.shape == (720, 1280, 3)
        assert np.array_equal(f.color, sw.color)
        assert f.depth_intrinsics == f.color_intrinsics == CameraIntrinsics(1280, 720, 900.0, 900.0, 640.0, 360.0)
        assert np.allclose(cam.calibration.T_color_depth, np.eye(4))  # aligned: depth is in the colour frame
        assert np.allclose(cam.T_color_depth_device[:3, 3], T_DC)
        near = np.argwhere(f.depth == 500)
        v, u = near.mean(axis=0)
        eu, ev = expected_colour_pixel(319.5, 239.5, 0.5)
        assert abs(u - eu) < 1.5 and abs(v - ev) < 1.5, (u, v, eu, ev)
        # the square's width scales with the focal length ratio and 1/z
        assert (near[:, 1].max() - near[:, 1].min() + 1) == pytest.approx(80 * 900 / 380, abs=3)
        far = f.depth[(f.depth > 0) & (f.depth != 500)]
        assert np.all(far == 800)
        # timestamps are the device's (global time = host clock), not the arrival time
        assert min(abs(f.depth_timestamp - s) for s in sw.stamps) < 1e-6
        assert abs(f.color_timestamp - f.depth_timestamp) < 1e-6
    finally:
        await cam.close()
        sw.stop()


async def test_usb_unaligned_depth_in_millimetres_from_other_units():
    sw = SoftwareD4xx(depth_units=0.0001, depth_mm=np.full((480, 640), 612, np.uint16)).start()
    cam = make_camera(UsbCameraConfig(depth_width=640, depth_height=480, align_to_color=False), device=sw.dev)
    try:
        await cam.connect()
        assert cam.depth_scale_m == pytest.approx(0.0001)
        f = await cam.capture()
        assert f.depth.shape == (480, 640) and np.all(f.depth == 612)
        assert f.depth_intrinsics == CameraIntrinsics(640, 480, 380.0, 380.0, 320.0, 240.0)
        assert np.allclose(cam.calibration.T_color_depth[:3, 3], T_DC)
    finally:
        await cam.close()
        sw.stop()


async def test_usb_loss_is_reported_and_bad_modes_and_serials_are_named():
    sw = SoftwareD4xx().start()
    cam = make_camera(UsbCameraConfig(depth_width=640, depth_height=480, frame_timeout_s=0.5), device=sw.dev)
    try:
        await cam.connect()
        await cam.capture()
        sw.stop()
        t0 = time.monotonic()
        with pytest.raises(DeviceDisconnected, match="no frameset"):
            while time.monotonic() - t0 < 3.0:  # the last frames stay valid for max_age_s, then loss
                await cam.capture(timeout_s=5, max_age_s=2.0)
                await asyncio.sleep(0.02)
        assert time.monotonic() - t0 < 2.0
    finally:
        await cam.close()
    sw2 = SoftwareD4xx()
    bad = make_camera(UsbCameraConfig(color_width=1920, color_height=1080, depth_width=640, depth_height=480),
                      device=sw2.dev)
    with pytest.raises(DeviceError, match=r"1920x1080@30 rgb8 is not offered.*1280x720@30 rgb8"):
        await bad.connect()
    from woundscan.drivers.realsense import list_devices

    serials = [d.serial for d in list_devices()]  # the SDK's view of USB on this host
    missing = make_camera(UsbCameraConfig(serial="no-such-serial"))
    with pytest.raises(DeviceDisconnected, match="no RealSense with serial 'no-such-serial'"):
        await missing.connect()
    assert "no-such-serial" not in serials
