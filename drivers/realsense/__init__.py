"""Gen3 vision module (RTSP colour + 16-bit depth) and USB RealSense (pyrealsense2).

``make_camera(cfg, calibration)`` builds the backend a ``CameraConfig`` names; ``list_devices()``
and ``probe(cfg)`` are what a ``woundscan devices`` command shows. Backends are imported lazily: a
station with only a USB camera does not need GStreamer, and one with the vision module does not
need a RealSense SDK that can see USB.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from woundscan.core import registry
from woundscan.drivers.realsense.config import CameraConfig, RtspCameraConfig, UsbCameraConfig

if TYPE_CHECKING:
    from woundscan.drivers.realsense.rtsp import ProbeResult
    from woundscan.drivers.realsense.usb import RealSenseInfo
    from woundscan.core.sensors import RgbdCamera

__all__ = ["CameraConfig", "RtspCameraConfig", "UsbCameraConfig", "make_camera", "list_devices", "probe"]


def make_camera(cfg: RtspCameraConfig | UsbCameraConfig, calibration: Any = None, name: str | None = None,
                **backend_kw) -> "RgbdCamera":
    """The ``RgbdCamera`` for ``cfg``. ``calibration``: a ``Calibration``, the arm service's
    ``VisionCalibration`` (``ArmClient.camera_calibration()``), or None (config file, else defaults)."""
    backend = getattr(cfg, "backend", None)
    if not isinstance(backend, str):
        raise TypeError(f"make_camera: {type(cfg).__name__} names no camera backend")
    return registry.load("camera", backend)(cfg, calibration, name=name, **backend_kw)


def list_devices(context=None) -> "list[RealSenseInfo]":
    """RealSense cameras on USB (serial, name, firmware, USB type) via a pyrealsense2 context."""
    from woundscan.drivers.realsense.usb import list_devices as _list

    return _list(context)


async def probe(cfg: RtspCameraConfig, timeout_s: float = 5.0) -> "list[ProbeResult]":
    """Whether the vision module's RTSP URLs answer with decodable RGB / GRAY16_LE frames in ``timeout_s``."""
    from woundscan.drivers.realsense.rtsp import probe as _probe

    return await _probe(cfg, timeout_s)
