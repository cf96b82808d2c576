"""The two sensor interfaces: a 3D ``Scanner`` (PhoXi) and an ``RgbdCamera`` (vision module, RealSense)."""

from __future__ import annotations

from abc import abstractmethod

from woundscan.core.device import Device
from woundscan.core.types import CameraIntrinsics, RgbdFrame, ScanFrame


class Scanner(Device):
    """A triggered 3D scanner. ``scan()`` triggers one acquisition and returns the frame."""

    default_scan_timeout_s = 10.0

    async def scan(self, timeout_s: float | None = None) -> ScanFrame:
        self._require_connected("scan")
        return await self._guard("scan", self._scan(), timeout_s or self.default_scan_timeout_s)

    @property
    @abstractmethod
    def intrinsics(self) -> CameraIntrinsics: ...

    @abstractmethod
    async def _scan(self) -> ScanFrame: ...


class RgbdCamera(Device):
    """A colour + depth camera. ``capture()`` returns the newest frame pair not older than ``max_age_s``."""

    default_capture_timeout_s = 5.0

    async def capture(self, timeout_s: float | None = None, max_age_s: float = 0.5) -> RgbdFrame:
        self._require_connected("capture")
        return await self._guard("capture", self._capture(max_age_s), timeout_s or self.default_capture_timeout_s)

    @abstractmethod
    async def _capture(self, max_age_s: float) -> RgbdFrame: ...
