"""The simulated PhoXi Control application and its units (not part of the real phoxi_api).

A ``FakeUnit`` replays PhoXi native frames (``PhoxiNativeFrame`` from the simulator) the way
phoxi-api hands them over: ``PointCloud`` / ``NormalMap`` H×W×3 float32 (mm), ``DepthMap`` /
``ConfidenceMap`` / ``Texture`` H×W×1 float32, ``Info`` with ``FrameIndex`` and ``CameraMatrix``.
Failures (``fail_next``): ``timeout`` (the frame never arrives), ``late`` (it arrives ``late_s``
after the trigger), ``disconnect`` (the unit drops right after the trigger), ``unsuccessful``
(``Successful`` False), ``missing_component`` (no NormalMap), ``truncated`` (PointCloud with half
the rows), ``trigger_refused`` (another trigger pending). ``occupied`` makes the unit not ready
(another client holds it), ``hidden_lists`` hides it from that many device-list calls.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from ._phoxi_frame import PhoXiFrame
from .exceptions import PhoXiDisconnectedError, PhoXiErrorResponse, PhoXiTimeoutError

FAILURES = ("timeout", "late", "disconnect", "unsuccessful", "missing_component", "truncated", "trigger_refused")


class FakeUnit:
    def __init__(self, device_id: str, frames, intrinsics) -> None:
        self.device_id = device_id
        self.frames = list(frames)
        self.intr = intrinsics
        self.lock = threading.RLock()
        self.online = True
        self.occupied = False
        self.hidden_lists = 0
        self.client = None
        self.acquiring = False
        self.trigger_mode = "Freerun"
        self.frame_settings = {k: k in ("PointCloud", "Texture") for k in
                               ("PointCloud", "NormalMap", "DepthMap", "ConfidenceMap", "EventMap", "Texture",
                                "ColorCameraImage")}
        self.log: list[tuple] = []
        self.late_s = 0.5
        self._failures: list[str] = []
        self._next = 0
        self._frame_id = 0
        self.pending: dict[int, tuple[float, PhoXiFrame | None]] = {}
        self.hold_fetch: threading.Event | None = None
        self.fetch_waiting = threading.Event()

    def fail_next(self, kind: str, n: int = 1) -> None:
        assert kind in FAILURES, kind
        self._failures.extend([kind] * n)

    def unplug(self) -> None:
        with self.lock:
            self.online = False
            self.client = None
            self.acquiring = False
            self.pending.clear()

    def plug_in(self) -> None:
        with self.lock:
            self.online = True

    def calls(self, *kinds: str) -> list[tuple]:
        return [c for c in self.log if not kinds or c[0] in kinds]

    def listed(self) -> bool:
        return self.online

    def list_entry(self) -> dict:
        return {"id": self.device_id, "name": f"PhoXi3DScanner-M {self.device_id}", "type": "PhoXi3DScanner",
                "hw_identification": self.device_id, "ready": not self.occupied and self.client is None,
                "status": "Occupied" if (self.occupied or self.client is not None) else "Ready",
                "file_camera": False, "firmware_version": "1.13.0"}

    def attach(self, client) -> None:
        with self.lock:
            if self.occupied or (self.client is not None and self.client is not client):
                raise PhoXiErrorResponse("error", f"Device {self.device_id} is occupied", 2)
            self.client = client
            self.log.append(("connect",))

    def detach(self, client, logout: bool, stop_acquisition: bool) -> None:
        with self.lock:
            self.log.append(("disconnect", logout, stop_acquisition))
            if stop_acquisition:
                self.acquiring = False
            if self.client is client:
                self.client = None

    def command(self, name: str, *args) -> None:
        with self.lock:
            self.log.append((name, *args))
            if name == "acquisition_start":
                self.acquiring = True
            elif name == "acquisition_stop":
                self.acquiring = False
                self.pending.clear()
            elif name == "trigger_mode_set":
                if self.acquiring:
                    raise PhoXiErrorResponse("error", "Cannot change trigger mode while acquiring", 3)
                self.trigger_mode = args[0]

    def set_frame_settings(self, components: dict) -> dict:
        with self.lock:
            self.log.append(("frame_settings", dict(components)))
            errors = {}
            for k, v in components.items():
                if k in self.frame_settings:
                    self.frame_settings[k] = bool(v)
                else:
                    errors[k] = "not available"
            return errors

    def trigger(self, wait_accept: bool, wait_grabbing_end: bool) -> int:
        with self.lock:
            self.log.append(("trigger", wait_accept, wait_grabbing_end))
            if self.trigger_mode != "Software":
                raise PhoXiErrorResponse("error", "Device is not in software trigger mode", 4)
            failure = self._failures.pop(0) if self._failures else None
            if failure == "trigger_refused":
                return -2
            native = self.frames[self._next % len(self.frames)]
            self._next += 1
            frame_id = int(native.frame_index)
            if failure == "disconnect":
                self.unplug()
                return frame_id
            if failure == "timeout":
                self.pending[frame_id] = (float("inf"), None)
                return frame_id
            delay = self.late_s if failure == "late" else 0.0
            self.pending[frame_id] = (time.monotonic() + delay, self._frame(native, failure))
            return frame_id

    def _frame(self, native, failure) -> PhoXiFrame:
        fs = self.frame_settings
        i = self.intr
        mats = {}
        if fs["PointCloud"]:
            pc = np.array(native.point_cloud_mm, dtype=np.float32)
            mats["point_cloud"] = pc[: pc.shape[0] // 2] if failure == "truncated" else pc
        if fs["NormalMap"] and failure != "missing_component":
            mats["normal_map"] = np.array(native.normal_map, dtype=np.float32)
        if fs["DepthMap"]:
            mats["depth_map"] = np.array(native.point_cloud_mm[..., 2:3], dtype=np.float32)
        if fs["ConfidenceMap"]:
            mats["confidence_map"] = np.array(native.confidence_map, dtype=np.float32)[..., None]
        if fs["Texture"]:
            mats["texture"] = np.array(native.texture, dtype=np.float32)[..., None]
        info = {"successful": failure != "unsuccessful",
                "info": {"FrameIndex": int(native.frame_index),
                         "CameraMatrix": [i.fx, 0.0, i.cx, 0.0, i.fy, i.cy, 0.0, 0.0, 1.0]},
                "msgs": [] if failure != "unsuccessful" else [{"code": 0, "severity": 2, "text": "decoding failed"}]}
        return PhoXiFrame(info=info, mats=mats, additional_components={})

    def read_frame(self, frame_id: int, timeout_ms: int) -> PhoXiFrame:
        deadline = time.monotonic() + timeout_ms / 1000.0
        self.log.append(("get_frame", frame_id, timeout_ms))
        self.fetch_waiting.set()
        try:
            if self.hold_fetch is not None:
                self.hold_fetch.wait(max(0.0, deadline - time.monotonic()))
            while True:
                with self.lock:
                    if not self.online:
                        raise PhoXiDisconnectedError("Device disconnected")
                    if frame_id < 0 and self.pending:
                        frame_id = max(self.pending)
                    ready_at, frame = self.pending.get(frame_id, (float("inf"), None))
                    now = time.monotonic()
                    if frame is not None and ready_at <= now:
                        del self.pending[frame_id]
                        return frame
                if now >= deadline:
                    raise PhoXiTimeoutError("Get frame timed out")
                time.sleep(min(0.005, max(0.0, deadline - now)))
        finally:
            self.fetch_waiting.clear()


class FakePhoXiControl:
    def __init__(self) -> None:
        self.running = True
        self.units: dict[str, FakeUnit] = {}

    def install(self, device_id: str, frames, intrinsics) -> FakeUnit:
        unit = FakeUnit(device_id, frames, intrinsics)
        self.units[device_id] = unit
        return unit

    def reset(self) -> None:
        for u in self.units.values():
            if u.hold_fetch is not None:
                u.hold_fetch.set()
        self.units.clear()
        self.running = True

    def device_list(self) -> list[dict]:
        out = []
        for u in self.units.values():
            u.log.append(("device_list",))
            if u.hidden_lists > 0:
                u.hidden_lists -= 1
                continue
            if u.listed():
                out.append(u.list_entry())
        return out

    def unit_for_command(self, device_id: str) -> FakeUnit:
        u = self.units.get(device_id)
        if u is None or not u.online:
            raise PhoXiErrorResponse("error", f"Device {device_id} is not connected", 5)
        return u

    def read_frame(self, device_id: str, frame_id: int, timeout_ms: int) -> PhoXiFrame:
        u = self.units.get(device_id)
        if u is None or not u.online:
            raise PhoXiDisconnectedError("Device disconnected")
        return u.read_frame(frame_id, timeout_ms)


APP = FakePhoXiControl()
