"""The simulated PhoXi M units behind the double's GenTL producer (not part of the real harvesters).

A ``FakePhoxiGige`` replays frames in PhoXi native form (``PhoxiNativeFrame``, as
``woundscan.mocks.phoxi_sim.PhoxiSim.render`` produces them) encoded the way the device streams them over
GigE Vision: a multi-part buffer with one part per enabled component, in increasing
``ComponentIDValue`` order — Range ``Coord3D_ABC32f`` (mm), Intensity ``Mono12``, Normal
``Coord3D_ABC32f``, Confidence ``Confidence8``. Feature semantics follow Photoneo's GigE Vision
notes: software trigger through TriggerSelector/Mode/Source + TriggerSoftware, components through
ComponentSelector/ComponentEnable, settings locked (TLParamsLocked) while streaming.

Failure injection (``fail_next``): ``timeout`` (the trigger produces no frame), ``late`` (the
frame arrives ``late_s`` after the trigger), ``disconnect`` (the unit drops off the network right
after the trigger), ``pixel_format`` (Range sent as Coord3D_C32f), ``missing_component`` (the
Normal part is missing), ``truncated`` (the Range part is cut short). ``hidden_updates`` hides the
unit from that many discoveries; ``held_by_other`` makes opening it fail with AccessDenied.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import numpy as np

from genicam import genapi, gentl

DEVICES: dict[str, "FakePhoxiGige"] = {}
ELF_MAGIC = b"\x7fELF"

# component: (ComponentIDValue, pixel formats (first = default))
COMPONENTS = {
    "Intensity": (1, ("Mono12",)),
    "Range": (2, ("Coord3D_ABC32f", "Coord3D_C32f")),
    "Confidence": (3, ("Confidence8",)),
    "Normal": (4, ("Coord3D_ABC32f", "Coord3D_AC8")),
    "Event": (5, ("Mono8",)),
    "ColorCamera": (6, ("RGB8",)),
}
LOCKED_WHILE_STREAMING = {"PixelFormat", "ComponentEnable", "Scan3dOutputMode", "TriggerMode", "TriggerSource",
                          "TriggerSelector", "Width", "Height"}


def install(serial: str, frames, intrinsics, **kw) -> "FakePhoxiGige":
    dev = FakePhoxiGige(serial, frames, intrinsics, **kw)
    DEVICES[serial] = dev
    return dev


def uninstall_all() -> None:
    for dev in DEVICES.values():
        dev.release_hold()
    DEVICES.clear()


def write_fake_producer(path) -> str:
    """A file the double's ``add_file(check_validity=True)`` accepts (it looks for the ELF header)."""
    with open(path, "wb") as f:
        f.write(ELF_MAGIC + b"\x02\x01\x01" + bytes(57))
    return str(path)


@dataclass
class Part:
    data_format: str
    width: int
    height: int
    per_pixel: int
    data: np.ndarray


@dataclass
class RawBuffer:
    parts: list[Part]
    ready_at: float
    timestamp_ns: int
    frame_index: int


class FakePhoxiGige:
    model = "PhoXi3DScanner-M"
    vendor = "Photoneo"
    firmware = "1.13.0"

    def __init__(self, serial: str, frames, intrinsics, frame_delay_s: float = 0.0,
                 confidence_full_scale: float = 4.0) -> None:
        self.serial = serial
        self.frames = list(frames)
        self.intr = intrinsics
        self.frame_delay_s = frame_delay_s
        self.confidence_full_scale = confidence_full_scale
        self.lock = threading.RLock()
        self.online = True
        self.opened = False
        self.held_by_other = False
        self.hidden_updates = 0
        self.acquiring = False
        self.log: list[tuple] = []
        self._failures: list[str] = []
        self.late_s = 0.5
        self._next = 0
        self.ready: list[RawBuffer] = []
        self.hold_fetch: threading.Event | None = None  # a fetch waits for this (loop-responsiveness tests)
        self.fetch_waiting = threading.Event()
        # feature state as the device might have been left by another user
        self.selector = "Intensity"
        self.enabled = {c: c in ("Intensity", "Range") for c in COMPONENTS}
        self.pixel_format = {c: f[0] for c, (_, f) in COMPONENTS.items()}
        self.trigger = {"selector": "FrameStart", "mode": "Off", "source": "Line1"}
        self.output_mode = "ProjectedC"
        self.params_locked = 0

    # ---- scripting ---------------------------------------------------------------------------------
    def fail_next(self, kind: str, n: int = 1) -> None:
        assert kind in ("timeout", "late", "disconnect", "pixel_format", "missing_component", "truncated"), kind
        self._failures.extend([kind] * n)

    def unplug(self) -> None:
        with self.lock:
            self.online = False
            self.ready.clear()

    def plug_in(self) -> None:
        with self.lock:
            self.online = True
            self.opened = False  # the unit rebooted: no session survives
            self.acquiring = False
            self.params_locked = 0

    def release_hold(self) -> None:
        if self.hold_fetch is not None:
            self.hold_fetch.set()

    def calls(self, *kinds: str) -> list[tuple]:
        return [c for c in self.log if not kinds or c[0] in kinds]

    # ---- node map ----------------------------------------------------------------------------------
    _NODES = {"TriggerSelector", "TriggerMode", "TriggerSource", "TriggerSoftware", "ComponentSelector",
              "ComponentEnable", "ComponentIDValue", "PixelFormat", "Scan3dOutputMode", "Width", "Height",
              "Scan3dFocalLength", "Scan3dAspectRatio", "Scan3dPrincipalPointU", "Scan3dPrincipalPointV",
              "DeviceModelName", "DeviceFirmwareVersion", "DeviceSerialNumber", "DeviceVendorName",
              "AcquisitionMode", "AcquisitionStart", "AcquisitionStop", "TLParamsLocked", "PayloadSize"}

    def has_node(self, name: str) -> bool:
        return name in self._NODES

    def _reachable(self, name: str) -> None:
        if not self.online:
            raise genapi.TimeoutException(f"GenICam timeout accessing {name}: device does not answer")

    def node_symbolics(self, name: str):
        self._reachable(name)
        return {"ComponentSelector": tuple(COMPONENTS), "TriggerSelector": ("FrameStart",),
                "TriggerMode": ("Off", "On"), "TriggerSource": ("Software", "Line1"),
                "Scan3dOutputMode": ("CalibratedABC_Grid", "ProjectedC"),
                "PixelFormat": COMPONENTS[self.selector][1], "AcquisitionMode": ("Continuous",)}[name]

    def node_get(self, name: str):
        with self.lock:
            self._reachable(name)
            i = self.intr
            return {
                "TriggerSelector": self.trigger["selector"], "TriggerMode": self.trigger["mode"],
                "TriggerSource": self.trigger["source"], "ComponentSelector": self.selector,
                "ComponentEnable": self.enabled[self.selector], "ComponentIDValue": COMPONENTS[self.selector][0],
                "PixelFormat": self.pixel_format[self.selector], "Scan3dOutputMode": self.output_mode,
                "Width": i.width, "Height": i.height, "Scan3dFocalLength": i.fx, "Scan3dAspectRatio": i.fy / i.fx,
                "Scan3dPrincipalPointU": i.cx, "Scan3dPrincipalPointV": i.cy, "DeviceModelName": self.model,
                "DeviceFirmwareVersion": self.firmware, "DeviceSerialNumber": self.serial,
                "DeviceVendorName": self.vendor, "AcquisitionMode": "Continuous",
                "TLParamsLocked": self.params_locked, "PayloadSize": self._payload_size(),
            }[name]

    def node_set(self, name: str, value) -> None:
        with self.lock:
            self._reachable(name)
            if name in LOCKED_WHILE_STREAMING and self.params_locked:
                raise genapi.AccessException(f"Node is not writable: {name} (TLParamsLocked while streaming)")
            if name in ("TriggerSelector", "TriggerMode", "TriggerSource", "ComponentSelector", "PixelFormat",
                        "Scan3dOutputMode", "AcquisitionMode") and value not in self.node_symbolics(name):
                raise genapi.InvalidArgumentException(f"{name}: no enum entry {value!r}")
            self.log.append(("set", name, self.selector if name in ("ComponentEnable", "PixelFormat") else None,
                             value))
            if name == "TriggerSelector":
                self.trigger["selector"] = value
            elif name == "TriggerMode":
                self.trigger["mode"] = value
            elif name == "TriggerSource":
                self.trigger["source"] = value
            elif name == "ComponentSelector":
                self.selector = value
            elif name == "ComponentEnable":
                self.enabled[self.selector] = bool(value)
            elif name == "PixelFormat":
                self.pixel_format[self.selector] = value
            elif name == "Scan3dOutputMode":
                self.output_mode = value
            elif name == "TLParamsLocked":
                self.params_locked = int(value)
            else:
                raise genapi.AccessException(f"Node is not writable: {name}")

    def node_execute(self, name: str) -> None:
        with self.lock:
            self._reachable(name)
            self.log.append(("execute", name))
            if name == "AcquisitionStart":
                self.acquiring = True
            elif name == "AcquisitionStop":
                self.acquiring = False
            elif name == "TriggerSoftware":
                if self.trigger["mode"] != "On" or self.trigger["source"] != "Software":
                    raise genapi.AccessException("Node is not writable: TriggerSoftware (trigger mode is not "
                                                 "On/Software)")
                if self.acquiring:
                    self._on_trigger()
            else:
                raise genapi.AccessException(f"{name} is not a command")

    def _payload_size(self) -> int:
        return self.intr.width * self.intr.height * (12 + 2 + 12 + 1)

    # ---- streaming ---------------------------------------------------------------------------------
    def _on_trigger(self) -> None:
        failure = self._failures.pop(0) if self._failures else None
        if failure == "timeout":
            self._next += 1
            return
        if failure == "disconnect":
            self.unplug()
            return
        native = self.frames[self._next % len(self.frames)]
        self._next += 1
        parts = []
        for comp in sorted(COMPONENTS, key=lambda c: COMPONENTS[c][0]):
            if not self.enabled[comp]:
                continue
            if comp == "Normal" and failure == "missing_component":
                continue
            parts.append(self._encode(comp, native, failure))
        delay = self.frame_delay_s + (self.late_s if failure == "late" else 0.0)
        self.ready.append(RawBuffer(parts, time.monotonic() + delay, int(native.timestamp * 1e9),
                                    native.frame_index))

    def _encode(self, comp: str, native, failure) -> Part:
        h, w = native.point_cloud_mm.shape[:2]
        fmt = self.pixel_format[comp]
        if comp == "Range":
            if self.output_mode != "CalibratedABC_Grid":
                fmt = "Coord3D_C32f"  # ProjectedC: depth only
            if failure == "pixel_format":
                fmt = "Coord3D_C32f"
            if fmt == "Coord3D_C32f":
                return Part(fmt, w, h, 1, np.array(native.point_cloud_mm[..., 2], dtype=np.float32).ravel())
            data = np.array(native.point_cloud_mm, dtype=np.float32).ravel()  # own memory
            if failure == "truncated":
                data = data[: data.size // 2]
            return Part(fmt, w, h, 3, data)
        if comp == "Normal":
            return Part(fmt, w, h, 3, np.array(native.normal_map, dtype=np.float32).ravel())
        if comp == "Intensity":
            tex = np.clip(np.rint(native.texture), 0, 4095).astype(np.uint16)
            return Part(fmt, w, h, 1, tex.ravel())
        if comp == "Confidence":
            c = np.clip(np.rint(native.confidence_map / self.confidence_full_scale * 255.0), 0, 255)
            return Part(fmt, w, h, 1, c.astype(np.uint8).ravel())
        return Part(fmt, w, h, 1, np.zeros(w * h, np.uint8))

    def wait_buffer(self, timeout_s: float) -> RawBuffer | None:
        """Block until a buffer is complete (or ``timeout_s``); ``None`` on timeout."""
        deadline = time.monotonic() + timeout_s
        self.fetch_waiting.set()
        try:
            if self.hold_fetch is not None:
                self.hold_fetch.wait(max(0.0, deadline - time.monotonic()))
            while True:
                with self.lock:
                    if not self.online:
                        raise gentl.IoException("GenTL: device lost during acquisition (GC_ERR_IO)")
                    now = time.monotonic()
                    if self.ready and self.ready[0].ready_at <= now:
                        return self.ready.pop(0)
                if now >= deadline:
                    return None
                time.sleep(min(0.005, max(0.0, deadline - now)))
        finally:
            self.fetch_waiting.clear()

    def flush(self) -> None:
        with self.lock:
            self.ready.clear()
