"""A RealSense D4xx on USB through pyrealsense2, depth aligned to colour with ``rs.align``.

The SDK's sensor API is used directly (open each sensor with its profiles, start them into one
``rs.syncer``) rather than ``rs.pipeline``: it is the same matcher and syncer the pipeline uses, but
it also runs against an ``rs.software_device`` — the SDK's own in-memory device, which is how the
tests drive this backend without hardware (the pip wheel's ``software_device.add_to(context)`` does
not make the device visible to ``rs.pipeline``, checked with pyrealsense2 2.59).

A reader thread waits on the syncer, aligns, converts depth to millimetres and keeps the newest
pair; ``capture()`` only looks at it (woken through ``call_soon_threadsafe``), so the event loop
never blocks in the SDK. The device's own factory calibration gives the intrinsics and the
depth→colour extrinsics; with ``align_to_color`` the depth image is in the colour frame, so the
camera's ``calibration.T_color_depth`` is the identity and both images share the colour intrinsics.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from woundscan.core.errors import BadFrame, DeviceDisconnected, DeviceError
from woundscan.drivers.realsense.calibration import resolve_calibration
from woundscan.drivers.realsense.config import UsbCameraConfig
from woundscan.core.sensors import RgbdCamera
from woundscan.core.types import Calibration, CameraIntrinsics, RgbdFrame

log = logging.getLogger(__name__)


def _rs(device: str = "realsense", operation: str = "load pyrealsense2"):
    try:
        import pyrealsense2 as rs
    except ImportError as e:
        raise DeviceError(device, operation, "pyrealsense2 is not installed (pip install 'pyrealsense2>=2.55,<3'; "
                                             "a USB camera also needs the udev rules of librealsense)") from e
    return rs


@dataclass(frozen=True)
class RealSenseInfo:
    serial: str
    name: str
    firmware: str = ""
    usb_type: str = ""
    product_line: str = ""


def _info(dev, field) -> str:
    return dev.get_info(field) if dev.supports(field) else ""


def list_devices(context=None) -> list[RealSenseInfo]:
    """Every RealSense the SDK sees on USB (serial, name, firmware, USB type, product line)."""
    rs = _rs("realsense", "list devices")
    ctx = context if context is not None else rs.context()
    ci = rs.camera_info
    return [RealSenseInfo(_info(d, ci.serial_number), _info(d, ci.name), _info(d, ci.firmware_version),
                          _info(d, ci.usb_type_descriptor), _info(d, ci.product_line))
            for d in ctx.query_devices()]


def _intrinsics(rs, profile) -> CameraIntrinsics:
    i = profile.as_video_stream_profile().get_intrinsics()
    # D4xx colour reports inverse/modified Brown-Conrady; OpenCV's order (k1 k2 p1 p2 k3) is the same
    return CameraIntrinsics(i.width, i.height, i.fx, i.fy, i.ppx, i.ppy, tuple(float(c) for c in i.coeffs))


def _T(extr) -> NDArray[np.float64]:
    T = np.eye(4)
    T[:3, :3] = np.asarray(extr.rotation, dtype=np.float64).reshape(3, 3).T  # librealsense stores column-major
    T[:3, 3] = extr.translation
    return T


class RealSenseUsbCamera(RgbdCamera):
    """``RgbdCamera`` backend for a USB RealSense (see the module docstring).

    ``device``: an ``rs.device`` to use instead of looking ``config.serial`` up (e.g. an
    ``rs.software_device``); ``context``: the ``rs.context`` to look it up in.
    """

    def __init__(self, config: UsbCameraConfig | None = None, calibration=None, name: str | None = None,
                 device=None, context=None) -> None:
        self.config = config or UsbCameraConfig()
        super().__init__(name or f"realsense-usb{'@' + self.config.serial if self.config.serial else ''}")
        self._given_calibration = calibration
        self.calibration: Calibration = resolve_calibration(calibration)
        self._device, self._context = device, context
        self._sensors: list = []
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._latest: tuple | None = None
        self._last_frame_monotonic = 0.0
        self._error = ""
        self._frame_id = 0
        self._loop: asyncio.AbstractEventLoop | None = None
        self._wake: asyncio.Event | None = None
        self.depth_scale_m = 0.001
        self.raw_depth_intrinsics: CameraIntrinsics | None = None
        self.T_color_depth_device = np.eye(4)

    # ---- connect -------------------------------------------------------------------------------------
    def _find_device(self, rs):
        if self._device is not None:
            return self._device
        ctx = self._context if self._context is not None else rs.context()
        devs = list(ctx.query_devices())
        serials = [_info(d, rs.camera_info.serial_number) for d in devs]
        want = self.config.serial
        if want is None:
            if len(devs) == 1:
                return devs[0]
            raise DeviceDisconnected(self.name, "connect", "no RealSense connected" if not devs else
                                     f"{len(devs)} RealSense devices connected ({', '.join(serials)}): set serial")
        for d, s in zip(devs, serials):
            if s == want:
                return d
        raise DeviceDisconnected(self.name, "connect", f"no RealSense with serial {want!r} "
                                                       f"(connected: {', '.join(serials) or 'none'})")

    def _pick(self, rs, dev, stream, fmt, w, h, fps):
        seen = []
        for s in dev.query_sensors():
            for p in s.get_stream_profiles():
                if p.stream_type() != stream or not p.is_video_stream_profile():
                    continue
                v = p.as_video_stream_profile()
                seen.append(f"{v.width()}x{v.height()}@{p.fps()} {p.format()}".replace("format.", ""))
                if (v.width(), v.height(), p.fps(), p.format()) == (w, h, fps, fmt):
                    return s, p
        raise DeviceError(self.name, "connect", f"{stream} {w}x{h}@{fps} {fmt} is not offered; the device offers "
                                                f"{', '.join(sorted(set(seen))) or 'no such stream'}".replace(
                                                    "stream.", "").replace("format.", ""))

    def _open(self) -> None:
        rs = _rs(self.name, "connect")
        c = self.config
        try:
            dev = self._find_device(rs)
            ds, dp = self._pick(rs, dev, rs.stream.depth, rs.format.z16, c.depth_width, c.depth_height, c.depth_fps)
            cs, cp = self._pick(rs, dev, rs.stream.color, rs.format.rgb8, c.color_width, c.color_height, c.color_fps)
            if ds.is_depth_sensor():
                self.depth_scale_m = float(ds.as_depth_sensor().get_depth_scale())
            elif ds.supports(rs.option.depth_units):
                self.depth_scale_m = float(ds.get_option(rs.option.depth_units))
            self.raw_depth_intrinsics = _intrinsics(rs, dp)
            color_intr = _intrinsics(rs, cp)
            self.T_color_depth_device = _T(dp.get_extrinsics_to(cp))
            self._syncer = rs.syncer(c.ring_size)
            self._align = rs.align(rs.stream.color) if c.align_to_color else None
            groups: dict[int, tuple] = {}
            for s, p in ((ds, dp), (cs, cp)):  # a D405 has colour on the depth module: one open for both
                groups.setdefault(id(s), (s, []))[1].append(p)
            for s, profiles in groups.values():
                s.open(profiles if len(profiles) > 1 else profiles[0])
                self._sensors.append(s)
            for s in self._sensors:
                s.start(self._syncer)
        except RuntimeError as e:  # the SDK raises RuntimeError for everything
            self._shutdown_sensors()
            raise DeviceDisconnected(self.name, "connect", f"librealsense: {e}") from e
        cal = self.calibration.copy()
        cal.color_intrinsics = color_intr
        if c.align_to_color:
            cal.depth_intrinsics, cal.T_color_depth = color_intr, np.eye(4)
        else:
            cal.depth_intrinsics, cal.T_color_depth = self.raw_depth_intrinsics, self.T_color_depth_device
        cal.__post_init__()
        self.calibration = cal

    async def _connect(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._wake = asyncio.Event()
        self._stop.clear()
        self._latest, self._error = None, ""
        await asyncio.to_thread(self._open)
        self._last_frame_monotonic = time.monotonic()
        self._thread = threading.Thread(target=self._read, name=f"{self.name}-reader", daemon=True)
        self._thread.start()

    def _shutdown_sensors(self) -> None:
        for s in self._sensors:
            for op in (s.stop, s.close):
                try:
                    op()
                except RuntimeError:
                    pass  # not started / already closed
        self._sensors = []

    async def _close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            await asyncio.to_thread(self._thread.join, 5.0)
            self._thread = None
        await asyncio.to_thread(self._shutdown_sensors)

    # ---- reader thread ---------------------------------------------------------------------------------
    def _read(self) -> None:
        rs = _rs()
        while not self._stop.is_set():
            ok, fs = self._syncer.try_wait_for_frames(100)
            if not ok:
                continue
            t_arrival = time.time()
            try:
                pair = self._convert(rs, fs, t_arrival)
            except Exception as e:  # a bad frameset must not end the reader
                log.warning("%s: frameset dropped: %s", self.name, e)
                continue
            if pair is None:
                continue  # the syncer hands out single frames until both streams have one
            with self._lock:
                self._latest = pair
                self._last_frame_monotonic = time.monotonic()
            loop, ev = self._loop, self._wake
            if loop is not None and ev is not None:
                try:
                    loop.call_soon_threadsafe(ev.set)
                except RuntimeError:
                    pass

    def _stamp(self, rs, f, t_arrival: float) -> float:
        dom = f.get_frame_timestamp_domain()
        if dom in (rs.timestamp_domain.global_time, rs.timestamp_domain.system_time):
            return f.get_timestamp() / 1000.0  # host-clock milliseconds
        return t_arrival  # hardware clock: device time, not comparable with ours

    def _convert(self, rs, fs, t_arrival: float):
        fs = fs.as_frameset()
        if not fs.get_depth_frame() or not fs.get_color_frame():
            return None
        if self._align is not None:
            fs = self._align.process(fs)
        d, c = fs.get_depth_frame(), fs.get_color_frame()
        raw = np.asanyarray(d.get_data())
        color = np.asanyarray(c.get_data()).copy()
        if abs(self.depth_scale_m - 0.001) < 1e-9:
            depth = raw.astype(np.uint16, copy=True)
        else:  # e.g. a D405 at 0.1 mm units: RgbdFrame depth is millimetres
            depth = np.clip(np.rint(raw.astype(np.float64) * (self.depth_scale_m * 1000.0)), 0, 65535).astype(np.uint16)
        return color, depth, self._stamp(rs, c, t_arrival), self._stamp(rs, d, t_arrival), d.get_frame_number()

    # ---- capture -------------------------------------------------------------------------------------
    async def _capture(self, max_age_s: float) -> RgbdFrame:
        assert self._wake is not None
        while True:
            self._wake.clear()
            with self._lock:
                latest, last = self._latest, self._last_frame_monotonic
            silent = time.monotonic() - last
            if silent > self.config.frame_timeout_s:
                raise DeviceDisconnected(self.name, "capture", f"no frameset for {silent:.2f} s "
                                                               f"(limit {self.config.frame_timeout_s:.3g} s)")
            if latest is not None and min(latest[2], latest[3]) >= time.time() - max_age_s:
                return self._to_rgbd(*latest)
            try:
                await asyncio.wait_for(self._wake.wait(), self.config.frame_timeout_s / 4)
            except (asyncio.TimeoutError, TimeoutError):
                pass

    def _to_rgbd(self, color, depth, t_color, t_depth, number) -> RgbdFrame:
        cal = self.calibration
        try:
            self._frame_id += 1
            return RgbdFrame(color=color, depth=depth, color_intrinsics=cal.color_intrinsics,
                             depth_intrinsics=cal.depth_intrinsics, color_timestamp=t_color,
                             depth_timestamp=t_depth, frame_id=self._frame_id, device=self.name)
        except ValueError as e:
            raise BadFrame(self.name, "capture", str(e)) from e
