"""PhoXi M through Photoneo's PhoXi Control application and its ``phoxi-api`` Python wrapper.

Names are those of the ``phoxi_api`` package (PhoXi Control ≥ 1.17): ``PhoXiControl()`` loads
``libPhoXi_API.so`` (from ``api_lib_path`` or ``$PHOXI_CONTROL_PATH``), ``get_device_list()``
returns dicts with ``id`` and ``ready``, ``connect(device_id, address, timeout_ms)`` returns a
``PhoXiDevice``; ``set_frame_settings({...})`` selects the matrices, ``set_trigger_mode(
PhoXiDevice.TriggerMode.SOFTWARE)`` and ``start_acquisition()`` arm it, ``trigger_frame()`` returns
the frame id and ``get_frame(frame_id, timeout_ms)`` a ``PhoXiFrame`` with ``PointCloud`` /
``NormalMap`` (H×W×3 float32, mm), ``DepthMap`` / ``ConfidenceMap`` / ``Texture`` (H×W×1
float32). Errors: ``PhoXiTimeoutError``, ``PhoXiDisconnectedError``, ``PhoXiFrameError``,
``PhoXiErrorResponse`` … all below ``PhoXiError`` (``phoxi_api.exceptions``).

Asking for a frame by the id ``trigger_frame`` returned (never "the latest") means a frame that
arrives after a timed-out scan cannot be mistaken for the next scan's.

``phoxi-api`` needs the PhoXi Control application (not on PyPI) and is imported on connect only.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from woundscan.core.errors import BadFrame, DeviceBusy, DeviceDisconnected, DeviceError, DeviceNotFound, DeviceTimeout
from woundscan.drivers.phoxi.backend import PhoxiBackend
from woundscan.drivers.phoxi.config import PhoxiControlConfig
from woundscan.drivers.phoxi.convert import PhoxiNativeFrame
from woundscan.core.types import CameraIntrinsics, ScanFrame

FRAME_COMPONENTS = ("PointCloud", "NormalMap", "DepthMap", "ConfidenceMap", "Texture")


def _api(device: str = "phoxi-control"):
    try:
        import phoxi_api
        from phoxi_api import exceptions
    except ImportError as e:
        raise DeviceNotFound(device, "connect", "the PhoXi Control backend needs phoxi-api "
                                                "(pip install phoxi-api) and PhoXi Control >= 1.17") from e
    return phoxi_api, exceptions


def _control(api_lib_path, device: str):
    phoxi_api, exc = _api(device)
    try:
        pc = phoxi_api.PhoXiControl(api_lib_path=None if api_lib_path is None else str(api_lib_path))
    except exc.PhoXiError as e:  # library not found / PHOXI_CONTROL_PATH unset / init error
        raise DeviceNotFound(device, "connect", f"PhoXi API library: {e}") from e
    if not pc.is_phoxicontrol_running():
        raise DeviceNotFound(device, "connect", "PhoXi Control is not running (start the application)")
    return pc


def list_devices(api_lib_path=None, refresh: bool = False) -> list[dict[str, Any]]:
    """The devices PhoXi Control knows: its ``get_device_list`` entries (``id``, ``ready`` and the
    rest as PhoXi Control reports them). ``refresh=True`` re-runs discovery (a few seconds).
    Blocking: call it in a thread from async code.
    """
    return list(_control(api_lib_path, "phoxi-control").get_device_list(refresh=refresh))


async def probe(cfg: PhoxiControlConfig, timeout_s: float | None = None) -> dict[str, Any]:
    """Connect to the configured scanner through PhoXi Control, read its info, close again.

    Returns ``{"device", "device_id", "info", "intrinsics"}``; raises the typed ``DeviceError``
    a real connect would.
    """
    sc = PhoxiControlScanner(cfg)
    await sc.connect(timeout_s or cfg.connect_timeout_s)
    try:
        return {"device": sc.name, "device_id": cfg.device_id, "info": dict(sc.info),
                "intrinsics": sc.intrinsics.to_dict()}
    finally:
        await sc.close(cfg.close_timeout_s)


class PhoxiControlScanner(PhoxiBackend):
    """``Scanner`` backend: PhoXi M through PhoXi Control (``phoxi_api``).

    Frames are stamped with the host's wall clock just before the trigger (PhoXi Control's frame
    times are the device's).
    """

    config: PhoxiControlConfig

    def __init__(self, cfg: PhoxiControlConfig) -> None:
        super().__init__(cfg)
        self._pc = None
        self._dev = None
        self.info: dict[str, Any] = {}

    def _translate(self, operation: str, e: Exception) -> DeviceError:
        try:
            _, exc = _api(self.name)
        except DeviceError:  # pragma: no cover
            return DeviceError(self.name, operation, f"{type(e).__name__}: {e}")
        what = f"{type(e).__name__}: {e}"
        if isinstance(e, exc.PhoXiTimeoutError):
            return DeviceTimeout(self.name, operation, what)
        if isinstance(e, (exc.PhoXiDisconnectedError, exc.PhoXiUninitializedError)):
            return DeviceDisconnected(self.name, operation, f"link lost ({what})")
        if isinstance(e, exc.PhoXiFrameError):
            return BadFrame(self.name, operation, what)
        return DeviceError(self.name, operation, what)

    # ---- open / release --------------------------------------------------------------------------------
    async def _open(self) -> None:
        await self._call("connect", self._open_blocking)

    def _open_blocking(self) -> None:
        cfg = self.config
        phoxi_api, exc = _api(self.name)
        self._pc = pc = _control(cfg.api_lib_path, self.name)
        devices = pc.get_device_list(refresh=False)
        entry = next((d for d in devices if d.get("id") == cfg.device_id), None)
        if entry is None and cfg.address is None:
            raise DeviceNotFound(self.name, "connect", f"PhoXi Control does not list {cfg.device_id!r} "
                                                       f"(it lists {[d.get('id') for d in devices]})")
        if entry is not None and not entry.get("ready", False):
            raise DeviceBusy(self.name, "connect", f"{cfg.device_id} is not ready (occupied by another client "
                                                   "or still booting)")
        # connect() retries refused connects until timeout_ms: keep it inside our own connect timeout
        timeout_ms = int(max(cfg.connect_timeout_s - 1.0, 0.5) * 1000)
        try:
            self._dev = dev = pc.connect(cfg.device_id, address=cfg.address, timeout_ms=timeout_ms)
        except exc.PhoXiTimeoutError as e:
            raise DeviceBusy(self.name, "connect", f"PhoXi Control refused the connection for "
                                                   f"{timeout_ms / 1000:.3g} s ({e})") from e
        dev.logout_on_exit = cfg.logout_on_close
        dev.stop_acquisition_on_exit = True
        self.info = dict(dev.info())
        errors = dev.set_frame_settings({c: True for c in FRAME_COMPONENTS})
        if errors:
            raise DeviceError(self.name, "connect", f"cannot enable frame components: {errors}")
        # the trigger mode is changed with acquisition stopped (as Photoneo's examples do)
        if dev.is_acquiring():
            dev.stop_acquisition()
        dev.set_trigger_mode(phoxi_api.PhoXiDevice.TriggerMode.SOFTWARE)
        dev.start_acquisition()

    async def _release(self) -> None:
        if self._executor is None or self._dev is None:
            self._pc = None
            return
        await self._call("close", self._release_blocking)

    def _release_blocking(self) -> None:
        dev, self._dev, self._pc = self._dev, None, None
        if dev is not None:
            dev.disconnect(logout=self.config.logout_on_close, stop_acquisition=True)

    # ---- one scan ----------------------------------------------------------------------------------------
    async def _acquire(self) -> ScanFrame:
        t_trigger = self._now()
        frame_id = await self._call("scan", self._trigger_blocking)
        try:
            frame = await self._call("scan", self._dev.get_frame, frame_id,
                                     int(self.config.fetch_timeout_s * 1000))
        except DeviceTimeout as e:
            raise DeviceTimeout(self.name, "scan", f"frame {frame_id} not delivered within fetch_timeout_s="
                                                   f"{self.config.fetch_timeout_s:.3g} s") from e
        native = self._to_native(frame, frame_id, t_trigger)
        return await self._convert(native, self._intrinsics_for(frame))

    def _trigger_blocking(self) -> int:
        _, exc = _api(self.name)
        try:
            # wait_accept=False: the wrapper then bounds the call by its command timeout (True waits
            # without limit); a trigger still pending on the device is refused instead of queued
            return self._dev.trigger_frame(wait_accept=False, wait_grabbing_end=False)
        except (exc.PhoXiTimeoutError, exc.PhoXiDisconnectedError):
            raise
        except exc.PhoXiError as e:
            if not self._dev.is_connected():
                raise DeviceDisconnected(self.name, "scan", f"trigger failed and the device is gone ({e})") from e
            raise DeviceBusy(self.name, "scan", f"trigger refused ({e})") from e

    def _intrinsics_for(self, frame) -> CameraIntrinsics:
        """The frame's own camera matrix when PhoXi Control sends one, else the configured mode's."""
        K = (frame.Info or {}).get("CameraMatrix")
        nominal = self.config.nominal_intrinsics
        if K is not None and len(K) == 9 and float(K[0]) > 0:
            self._intrinsics = CameraIntrinsics(nominal.width, nominal.height, float(K[0]), float(K[4]),
                                                float(K[2]), float(K[5]))
        return self._intrinsics

    def _to_native(self, frame, frame_id: int, timestamp: float) -> PhoxiNativeFrame:
        if frame.Successful is False:
            raise BadFrame(self.name, "scan", f"PhoXi Control reports frame {frame_id} as not successful "
                                              f"(messages: {frame.Messages})")
        mats = {}
        for name in FRAME_COMPONENTS:
            m = getattr(frame, name)
            if m is None:
                raise BadFrame(self.name, "scan", f"frame {frame_id} has no {name} (frame settings changed?)")
            m = np.asarray(m)
            if m.ndim == 3 and m.shape[2] == 1:
                m = m[..., 0]
            if m.dtype != np.float32:
                raise BadFrame(self.name, "scan", f"{name} is {m.dtype}, expected float32")
            mats[name] = m
        return PhoxiNativeFrame(point_cloud_mm=mats["PointCloud"], normal_map=mats["NormalMap"],
                                confidence_map=mats["ConfidenceMap"], texture=mats["Texture"],
                                depth_map_mm=mats["DepthMap"], frame_index=frame_id, timestamp=timestamp)


__all__ = ["PhoxiControlScanner", "list_devices", "probe"]
