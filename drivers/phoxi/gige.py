"""PhoXi M over GigE Vision: harvesters (``harvesters.core.Harvester``) and a GenTL producer.

Feature names follow Photoneo's GigE Vision documentation for firmware ≥ 1.13 (the
photoneo-python-examples "GigE-V" README), which uses the standard SFNC names:

* software trigger: ``TriggerSelector = FrameStart``, ``TriggerMode = On``,
  ``TriggerSource = Software``, then ``TriggerSoftware.execute()`` per frame. (The obsolete
  Photoneo GenTL producer had its own ``PhotoneoTriggerMode`` feature; devices on the GigE Vision
  firmware do not — we use the SFNC features only.)
* components: ``ComponentSelector`` / ``ComponentEnable`` for ``Range``, ``Intensity``, ``Normal``,
  ``Confidence``; ``Scan3dOutputMode = CalibratedABC_Grid`` makes Range the organised XYZ cloud in
  mm (``Coord3D_ABC32f``), zeros where unmeasured.
* multi-part order: harvesters does not expose the parts' component IDs, but the device sends the
  parts in increasing ``ComponentIDValue`` order, so the enabled components sorted by that value
  name the parts.
* formats: Intensity ``Mono10``/``Mono12`` (monochrome texture; ``Mono16`` on colour units),
  Normal ``Coord3D_ABC32f``, Confidence ``Confidence8`` (0 invalid … 255 best — not PhoXi
  Control's confidence units, hence ``confidence_full_scale``).
* intrinsics: ``Scan3dFocalLength``, ``Scan3dAspectRatio``, ``Scan3dPrincipalPointU/V``.

harvesters is an optional dependency (``pip install woundscan[phoxi]``): it is imported when a
backend connects, so woundscan imports without it.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from woundscan.core.errors import BadFrame, DeviceBusy, DeviceDisconnected, DeviceError, DeviceNotFound, DeviceTimeout
from woundscan.drivers.phoxi.backend import PhoxiBackend
from woundscan.drivers.phoxi.config import PhoxiGigeConfig
from woundscan.drivers.phoxi.convert import TEXTURE_FULL_SCALE, PhoxiNativeFrame
from woundscan.core.types import CameraIntrinsics, ScanFrame

COMPONENTS = ("Range", "Intensity", "Normal", "Confidence")
# Accepted pixel formats per component and how to turn each into the PhoXi native float units.
_FORMATS: dict[str, dict[str, tuple[int, float]]] = {
    # name: {pixel format: (values per pixel, scale to native units)}
    "Range": {"Coord3D_ABC32f": (3, 1.0)},
    "Normal": {"Coord3D_ABC32f": (3, 1.0)},
    "Intensity": {"Mono12": (1, 1.0), "Mono10": (1, TEXTURE_FULL_SCALE / 1023.0),
                  "Mono16": (1, TEXTURE_FULL_SCALE / 65535.0)},
    "Confidence": {"Confidence8": (1, 1.0 / 255.0)},  # times confidence_full_scale
}
PRODUCER_ENV = "GENICAM_GENTL64_PATH"
_PRODUCER_SUFFIXES = (".cti",)
_PRODUCER_NAMES = ("libmvGenTLProducer.so",)  # Linux name of the producer Photoneo's examples load


def _harvesters(device: str = "phoxi-gige"):
    try:
        from harvesters.core import Harvester
    except ImportError as e:
        raise DeviceNotFound(device, "connect",
                             "the GigE Vision backend needs harvesters: pip install 'woundscan[phoxi]'") from e
    return Harvester


def find_producer(path: str | os.PathLike | None = None, device: str = "phoxi-gige") -> Path:
    """The GenTL producer to load: ``path`` if given, else the first one in $GENICAM_GENTL64_PATH.

    The GenTL standard lists *directories* in that variable; files are accepted too.
    """
    if path is not None:
        return Path(path)
    env = os.environ.get(PRODUCER_ENV, "")
    for entry in filter(None, env.split(os.pathsep)):
        p = Path(entry)
        if p.is_file():
            return p
        if p.is_dir():
            for f in sorted(p.iterdir()):
                if f.suffix in _PRODUCER_SUFFIXES or f.name in _PRODUCER_NAMES:
                    return f
    raise DeviceNotFound(device, "connect",
                         f"no GenTL producer: set producer_path or {PRODUCER_ENV} (now {env!r})")


def _gentl_errors():
    """(timeout, busy, link-lost) exception classes of the installed genicam package."""
    from genicam import genapi, gentl

    busy = (gentl.ResourceInUseException, gentl.AccessDeniedException, gentl.BusyException)
    # A lost device shows as I/O errors on the stream, closed/invalid handles, or node access that
    # cannot reach the device's registers.
    lost = (gentl.IoException, gentl.ClosedException, gentl.InvalidHandleException, gentl.NotInitializedException,
            genapi.AccessException, genapi.TimeoutException)
    return gentl.TimeoutException, busy, lost


@dataclass
class Part:
    name: str
    data_format: str
    width: int
    height: int
    per_pixel: int
    data: np.ndarray  # copied out of the acquirer's buffer before it is queued again


def _add_producer(h, producer: Path, device: str) -> None:
    try:
        h.add_file(str(producer), check_existence=True, check_validity=True)
    except FileNotFoundError as e:
        raise DeviceNotFound(device, "connect", f"GenTL producer {producer} does not exist") from e
    except OSError as e:
        raise DeviceNotFound(device, "connect", f"GenTL producer {producer} cannot be loaded: {e}") from e


def list_devices(producer_path: str | os.PathLike | None = None) -> list[dict[str, Any]]:
    """Every GigE Vision device the producer sees: ``serial_number``, ``model``, ``vendor``,
    ``user_defined_name``, ``access_status``. Blocking (device discovery takes ~1 s): call it in a
    thread from async code. Raises ``DeviceNotFound`` without harvesters or a producer.
    """
    Harvester = _harvesters()
    h = Harvester()
    try:
        _add_producer(h, find_producer(producer_path), "phoxi-gige")
        h.update()
        out = []
        for info in h.device_info_list:
            d = info.property_dict
            out.append({k: d.get(k) for k in ("serial_number", "model", "vendor", "user_defined_name",
                                              "access_status")})
        return out
    finally:
        h.reset()


async def probe(cfg: PhoxiGigeConfig, timeout_s: float | None = None) -> dict[str, Any]:
    """Connect to the configured scanner, read its identity and intrinsics, close again.

    Returns ``{"device", "serial", "model", "firmware", "intrinsics"}``; raises the typed
    ``DeviceError`` that a real connect would (not found, busy, timeout).
    """
    sc = PhoxiGige(cfg)
    await sc.connect(timeout_s or cfg.connect_timeout_s)
    try:
        return {"device": sc.name, "serial": cfg.serial, **sc.identity, "intrinsics": sc.intrinsics.to_dict()}
    finally:
        await sc.close(cfg.close_timeout_s)


class PhoxiGige(PhoxiBackend):
    """``Scanner`` backend: PhoXi M on GigE Vision through harvesters.

    Frames are stamped with the host's wall clock just before the software trigger: the device
    clock is not synchronised to the host (no PTP on the bench), and the trigger is when the
    projector starts lighting the scene.
    """

    config: PhoxiGigeConfig

    def __init__(self, cfg: PhoxiGigeConfig) -> None:
        super().__init__(cfg)
        self._h = None
        self._ia = None
        self._order: list[str] = []  # enabled components in multi-part order
        self._restart_stream = False
        self.identity: dict[str, Any] = {}

    # ---- error translation -----------------------------------------------------------------------------
    def _translate(self, operation: str, e: Exception) -> DeviceError:
        try:
            timeout, busy, lost = _gentl_errors()
        except ImportError:  # pragma: no cover - harvesters imported genicam already
            return DeviceError(self.name, operation, f"{type(e).__name__}: {e}")
        what = f"{type(e).__name__}: {e}" if str(e) else type(e).__name__
        if isinstance(e, timeout):
            return DeviceTimeout(self.name, operation, what)
        if isinstance(e, busy):
            return DeviceBusy(self.name, operation, f"device held by another client ({what})")
        if isinstance(e, lost):
            return DeviceDisconnected(self.name, operation, f"link lost ({what})")
        if isinstance(e, AttributeError):
            return DeviceError(self.name, operation, f"feature missing on this device ({what})")
        return DeviceError(self.name, operation, what)

    # ---- open / release (vendor thread) ----------------------------------------------------------------
    async def _open(self) -> None:
        await self._call("connect", self._open_blocking)

    def _open_blocking(self) -> None:
        cfg = self.config
        Harvester = _harvesters(self.name)
        producer = find_producer(cfg.producer_path, self.name)
        self._h = h = Harvester()
        _add_producer(h, producer, self.name)
        h.update()
        found = [getattr(i, "serial_number", None) for i in h.device_info_list]
        if cfg.serial not in found:
            raise DeviceNotFound(self.name, "connect",
                                 f"no device with serial {cfg.serial!r} behind {producer.name} (found: {found})")
        try:
            self._ia = ia = h.create({"serial_number": cfg.serial})
        except ValueError as e:  # harvesters: "no device found" / "multiple devices found"
            raise DeviceNotFound(self.name, "connect", str(e)) from e
        nm = ia.remote_device.node_map
        self.identity = {"model": _read(nm, "DeviceModelName"), "firmware": _read(nm, "DeviceFirmwareVersion")}
        # Settings are written with acquisition stopped: the device locks them (TLParamsLocked) while
        # streaming.
        nm.TriggerSelector.value = "FrameStart"
        nm.TriggerMode.value = "On"
        nm.TriggerSource.value = "Software"
        nm.Scan3dOutputMode.value = "CalibratedABC_Grid"
        available = list(nm.ComponentSelector.symbolics)
        missing = [c for c in COMPONENTS if c not in available]
        if missing:
            raise DeviceError(self.name, "connect", f"device has no component(s) {missing} (has {available})")
        ids = {}
        for comp in available:
            nm.ComponentSelector.value = comp
            nm.ComponentEnable.value = comp in COMPONENTS
            ids[comp] = int(nm.ComponentIDValue.value)
        for comp in ("Range", "Normal"):
            nm.ComponentSelector.value = comp
            nm.PixelFormat.value = "Coord3D_ABC32f"
        self._order = sorted(COMPONENTS, key=lambda c: ids[c])
        self._intrinsics = self._read_intrinsics(nm)
        ia.start()
        self._restart_stream = False

    def _read_intrinsics(self, nm) -> CameraIntrinsics:
        nominal = self.config.nominal_intrinsics
        w, h = int(nm.Width.value), int(nm.Height.value)
        if (w, h) != (nominal.width, nominal.height):
            raise DeviceError(self.name, "connect",
                              f"device streams {w}x{h} but mode={self.config.mode!r} expects "
                              f"{nominal.width}x{nominal.height}: change the device resolution or the config")
        try:
            f = float(nm.Scan3dFocalLength.value)
            aspect = float(nm.Scan3dAspectRatio.value)
            cx, cy = float(nm.Scan3dPrincipalPointU.value), float(nm.Scan3dPrincipalPointV.value)
        except AttributeError:  # older firmware: fall back to the nominal PhoXi M matrix
            return nominal
        return CameraIntrinsics(w, h, f, f * aspect, cx, cy)

    async def _release(self) -> None:
        if self._executor is None or (self._ia is None and self._h is None):
            return
        await self._call("close", self._release_blocking)

    def _release_blocking(self) -> None:
        ia, h = self._ia, self._h
        self._ia = self._h = None
        try:
            if ia is not None:
                ia.destroy()  # stops acquisition, revokes the buffers, closes the device
        finally:
            if h is not None:
                h.reset()  # releases interfaces, systems and the producer

    # ---- one scan ----------------------------------------------------------------------------------------
    async def _acquire(self) -> ScanFrame:
        if self._restart_stream:
            # a previous trigger's frame may still arrive; stop/start revokes and re-announces the
            # buffers so this scan cannot receive it
            await self._call("scan", self._restart_blocking)
        t_trigger = self._now()
        await self._call("scan", self._trigger_blocking)
        try:
            parts = await self._call("scan", self._fetch_blocking)
        except DeviceTimeout as e:
            self._restart_stream = True
            raise DeviceTimeout(self.name, "scan", f"no frame within fetch_timeout_s="
                                                   f"{self.config.fetch_timeout_s:.3g} s of the trigger") from e
        except DeviceError:
            self._restart_stream = True
            raise
        native = self._to_native(parts, t_trigger)
        return await self._convert(native, self._intrinsics)

    def _restart_blocking(self) -> None:
        self._ia.stop()
        self._ia.start()
        self._restart_stream = False

    def _trigger_blocking(self) -> None:
        self._ia.remote_device.node_map.TriggerSoftware.execute()

    def _fetch_blocking(self) -> list[Part]:
        with self._ia.fetch(timeout=self.config.fetch_timeout_s) as buffer:
            comps = list(buffer.payload.components)
            if len(comps) != len(self._order):
                raise BadFrame(self.name, "scan", f"expected {len(self._order)} parts {self._order}, "
                                                  f"got {len(comps)}")
            return [Part(name, c.data_format, int(c.width), int(c.height), int(c.num_components_per_pixel),
                          np.array(c.data, copy=True)) for name, c in zip(self._order, comps)]

    def _to_native(self, parts: list[Part], timestamp: float) -> PhoxiNativeFrame:
        return decode_parts(parts, self.config.confidence_full_scale, self._next_frame_id(), timestamp, self.name)


def decode_parts(parts: list[Part], confidence_full_scale: float, frame_index: int, timestamp: float,
                 device: str = "phoxi-gige") -> PhoxiNativeFrame:
    """GigE Vision component buffers (named, in any order) → ``PhoxiNativeFrame`` in PhoXi native units.

    Raises ``BadFrame`` (operation "scan") for an unexpected pixel format or a buffer whose size
    does not match its width × height × values per pixel.
    """
    arrays: dict[str, np.ndarray] = {}
    for p in parts:
        fmts = _FORMATS[p.name]
        if p.data_format not in fmts:
            raise BadFrame(device, "scan", f"{p.name} arrived as {p.data_format}, expected one of {sorted(fmts)}")
        n, scale = fmts[p.data_format]
        if p.per_pixel != n or p.data.size != p.width * p.height * n:
            raise BadFrame(device, "scan", f"{p.name}: {p.data.size} values for {p.width}x{p.height}x{n} "
                                           f"({p.per_pixel} per pixel reported): truncated or wrong layout")
        shape = (p.height, p.width, n) if n > 1 else (p.height, p.width)
        if p.name == "Confidence":
            scale *= confidence_full_scale
        if scale != 1.0:
            a = p.data.reshape(shape).astype(np.float32)  # integer formats: one converting copy, then scale
            a *= np.float32(scale)
        else:
            # float32 parts (or Mono12, already in native units) are reinterpreted, not copied again:
            # the fetch copied them out of the acquirer's buffer already
            a = p.data.reshape(shape).astype(np.float32, copy=False)
        arrays[p.name] = a
    missing = [c for c in COMPONENTS if c not in arrays]
    if missing:
        raise BadFrame(device, "scan", f"frame has no {missing} part(s)")
    return PhoxiNativeFrame(point_cloud_mm=arrays["Range"], normal_map=arrays["Normal"],
                            confidence_map=arrays["Confidence"], texture=arrays["Intensity"],
                            frame_index=frame_index, timestamp=timestamp)


def _read(nm, feature: str) -> Any:
    try:
        return getattr(nm, feature).value
    except AttributeError:
        return None


__all__ = ["Part", "PhoxiGige", "decode_parts", "find_producer", "list_devices", "probe"]
