"""Config of the two real PhoXi backends, validated at the edge (pydantic), and the factory.

TOML sections look like::

    [scanner]
    backend = "gige"            # or "phoxi-control"
    serial = "ABC-123"          # gige: the GenICam DeviceSerialNumber
    producer_path = "/opt/mvIMPACT_Acquire/lib/x86_64/libmvGenTLProducer.so"  # else $GENICAM_GENTL64_PATH
    mode = "full"

    [scanner.reconnect]
    max_attempts = 5
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Literal, Union

from pydantic import Field, model_validator

from woundscan.core import registry
from woundscan.core.config import StrictModel
from woundscan.drivers.phoxi.convert import PHOXI_M_FULL, PHOXI_M_HALF
from woundscan.core.types import CameraIntrinsics

if TYPE_CHECKING:
    from woundscan.core.sensors import Scanner


class ReconnectConfig(StrictModel):
    """Bounded, doubling back-off used when the link to the scanner was lost (pymodbus style)."""

    max_attempts: int = Field(5, ge=1, le=100, description="reconnect attempts before a scan gives up")
    initial_delay_s: float = Field(0.5, ge=0.0, le=60.0, description="wait before the second attempt")
    max_delay_s: float = Field(5.0, ge=0.0, le=300.0, description="the doubling wait never exceeds this")
    factor: float = Field(2.0, ge=1.0, le=10.0, description="each wait is the previous one times this")

    @model_validator(mode="after")
    def _check(self) -> "ReconnectConfig":
        if self.max_delay_s < self.initial_delay_s:
            raise ValueError(f"max_delay_s ({self.max_delay_s}) must be >= initial_delay_s ({self.initial_delay_s})")
        return self

    def delays(self) -> list[float]:
        """The waits before attempts 2..max_attempts."""
        out, d = [], self.initial_delay_s
        for _ in range(self.max_attempts - 1):
            out.append(min(d, self.max_delay_s))
            d *= self.factor
        return out


class _PhoxiCommon(StrictModel):
    name: str | None = Field(None, description="device name in errors and logs (default: backend@id)")
    mode: Literal["full", "half"] = Field("full", description="2064×1544 (full) or 1032×772 (half): what the "
                                                              "device is set to; a frame of another size is refused")
    connect_timeout_s: float = Field(20.0, gt=0.0, le=300.0, description="connect(): the whole open + configure")
    scan_timeout_s: float = Field(10.0, gt=0.0, le=120.0, description="scan(): trigger to converted frame")
    fetch_timeout_s: float = Field(8.0, gt=0.0, le=120.0,
                                   description="how long one vendor fetch call may block waiting for the frame; "
                                               "shorter than scan_timeout_s so the vendor thread is free again")
    close_timeout_s: float = Field(5.0, gt=0.0, le=60.0)
    reconnect: ReconnectConfig = ReconnectConfig()

    @model_validator(mode="after")
    def _check_timeouts(self) -> "_PhoxiCommon":
        if self.fetch_timeout_s >= self.scan_timeout_s:
            raise ValueError(f"fetch_timeout_s ({self.fetch_timeout_s}) must be below scan_timeout_s "
                             f"({self.scan_timeout_s}): a fetch must end before the scan gives up on it")
        return self

    @property
    def nominal_intrinsics(self) -> CameraIntrinsics:
        return PHOXI_M_FULL if self.mode == "full" else PHOXI_M_HALF


class PhoxiGigeConfig(_PhoxiCommon):
    """PhoXi M over GigE Vision (harvesters + a GenTL producer)."""

    backend: Literal["gige"] = "gige"
    serial: str = Field(..., min_length=1, description="GenICam DeviceSerialNumber, e.g. as printed on the unit")
    producer_path: Path | None = Field(None, description="GenTL producer (.cti / .so); default: the first "
                                                         "producer found in $GENICAM_GENTL64_PATH")
    confidence_full_scale: float = Field(4.0, gt=0.0, le=1000.0,
                                         description="ScanFrame confidence of a Confidence8 value of 255 (the "
                                                     "GigE confidence is 0 invalid … 255 best, not PhoXi Control's "
                                                     "units; 4.0 matches the simulator's range)")

    @property
    def device_name(self) -> str:
        return self.name or f"phoxi-gige@{self.serial}"


class PhoxiControlConfig(_PhoxiCommon):
    """PhoXi M through Photoneo's PhoXi Control application and its ``phoxi-api`` Python wrapper."""

    backend: Literal["phoxi-control"] = "phoxi-control"
    device_id: str = Field(..., min_length=1, description="PhoXi Control device ID (hardware identification)")
    address: str | None = Field(None, description="IP or host name for a direct connection when the device "
                                                  "is not discovered")
    api_lib_path: Path | None = Field(None, description="libPhoXi_API.so; default: from $PHOXI_CONTROL_PATH")
    logout_on_close: bool = Field(False, description="also log the device out of PhoXi Control on close")

    @property
    def device_name(self) -> str:
        return self.name or f"phoxi-control@{self.device_id}"


PhoxiConfig = Annotated[Union[PhoxiGigeConfig, PhoxiControlConfig], Field(discriminator="backend")]


def make_scanner(cfg: PhoxiGigeConfig | PhoxiControlConfig) -> "Scanner":
    """The ``Scanner`` the config's ``backend`` names in the registry (not yet connected). Vendor
    packages load on connect."""
    backend = getattr(cfg, "backend", None)
    if not isinstance(backend, str):
        raise TypeError(f"make_scanner: {type(cfg).__name__} names no scanner backend")
    return registry.load("scanner", backend)(cfg)


__all__ = ["PhoxiConfig", "PhoxiControlConfig", "PhoxiGigeConfig", "ReconnectConfig", "make_scanner"]
