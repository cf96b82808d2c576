"""Config of the two RGB-D camera backends (validated at the edge, lerobot style: the model beside the driver).

``[camera]`` in a station TOML picks the backend with ``backend = "rtsp"`` (Gen3 vision module) or
``backend = "usb"`` (a RealSense on USB); ``CameraConfig`` is the discriminated union of both.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal, Union

from pydantic import Field, model_validator

from woundscan.core.config import StrictModel

ElementName = Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_-]+$")]


class RtspCameraConfig(StrictModel):
    """Gen3 vision module: colour H.264 and depth GRAY16_LE over RTSP, decoded by GStreamer."""

    backend: Literal["rtsp"] = "rtsp"
    host: str = Field("192.168.1.10", min_length=1, description="vision module address (the arm's IP)")
    color_url: str | None = Field(None, description="default rtsp://{host}/color")
    depth_url: str | None = Field(None, description="default rtsp://{host}/depth")
    transport: Literal["tcp", "udp", "auto"] = Field(
        "tcp", description="RTP transport; tcp because one lost packet makes a whole raw depth frame unusable")
    latency_ms: int = Field(0, ge=0, le=2000, description="rtspsrc jitter buffer (0 = hand frames on at once)")
    appsink_max_buffers: int = Field(1, ge=1, le=16,
                                     description="decoded frames GStreamer holds before dropping the oldest")
    ring_size: int = Field(4, ge=2, le=64, description="decoded colour frames kept for pairing")
    depth_ring_size: int = Field(
        32, ge=2, le=256, description="decoded depth frames kept for pairing: depth arrives 20-250 ms before its "
                                      "colour (H.264 encode + decode), the ring must span that lag (~8 MB at 32)")
    pair_tolerance_s: float = Field(0.012, ge=0.0, le=1.0,
                                    description="max |t_color - t_depth| of a pair (a frame period is 33 ms)")
    use_sender_clock: bool = Field(
        True, description="timestamp frames with the sender's capture time from RTCP SRs when it sends them")
    clock_phase_tolerance_s: float = Field(
        0.004, gt=0.0, le=0.1, description="a sender-stamped frame more than this off its stream's frame grid (the "
                                           "last trusted stamp + whole periods) is a clock jump and is not paired")
    sender_clock_wait_s: float = Field(2.0, ge=0.0, le=30.0,
                                       description="connect waits this long for the first RTCP sender report")
    color_sender_offset_s: float = Field(
        0.0, ge=-1.0, le=1.0, description="subtracted from colour sender times: a sender whose SRs map RTP time to "
                                          "send time (GStreamer's default) dates colour late by its encoder delay")
    color_latency_s: float = Field(0.0, ge=0.0, le=5.0,
                                   description="subtracted from the arrival time when the sender gives no clock")
    depth_latency_s: float = Field(0.0, ge=0.0, le=5.0,
                                   description="subtracted from the arrival time when the sender gives no clock")
    connect_timeout_s: float = Field(10.0, gt=0.0, le=120.0, description="first frame of both streams")
    stale_after_s: float = Field(1.0, gt=0.0, le=60.0, description="no frame for this long = stream lost")
    reinit_period_s: float = Field(2.0, gt=0.0, le=600.0, description="rebuild a lost stream's pipeline this often")
    tcp_timeout_s: float = Field(2.0, gt=0.0, le=60.0, description="rtspsrc RTSP/TCP connection timeout")
    source: ElementName = "rtspsrc"
    color_depayloader: ElementName = "rtph264depay"
    color_decoders: tuple[ElementName, ...] = Field(("avdec_h264", "openh264dec"), min_length=1,
                                                    description="H.264 decoders, first installed one wins")
    depth_depayloader: ElementName = "rtpgstdepay"
    calibration_file: Path | None = Field(None, description="JSON or TOML with intrinsics and T_color_depth")

    @property
    def color_location(self) -> str:
        return self.color_url or f"rtsp://{self.host}/color"

    @property
    def depth_location(self) -> str:
        return self.depth_url or f"rtsp://{self.host}/depth"

    @model_validator(mode="after")
    def _check(self) -> "RtspCameraConfig":
        for name in ("color_url", "depth_url"):
            v = getattr(self, name)
            if v is not None and not v.startswith(("rtsp://", "rtsps://", "rtspt://")):
                raise ValueError(f"{name} must be an rtsp:// URL, got {v!r}")
        if self.reinit_period_s < 0.1:
            raise ValueError("reinit_period_s below 0.1 s would hammer the device")
        return self


class UsbCameraConfig(StrictModel):
    """A RealSense D4xx on USB through pyrealsense2; depth is aligned to colour (``rs.align``)."""

    backend: Literal["usb"] = "usb"
    serial: str | None = Field(None, description="device serial number; None = the only connected one")
    color_width: int = Field(1280, ge=160, le=3840)
    color_height: int = Field(720, ge=120, le=2160)
    color_fps: int = Field(30, ge=1, le=90)
    depth_width: int = Field(848, ge=160, le=1920)
    depth_height: int = Field(480, ge=120, le=1080)
    depth_fps: int = Field(30, ge=1, le=300)
    align_to_color: bool = Field(True, description="resample depth into the colour image (rs.align)")
    frame_timeout_s: float = Field(1.0, gt=0.0, le=30.0, description="no frameset for this long = stream lost")
    ring_size: int = Field(4, ge=1, le=64, description="framesets kept between the SDK and the reader")


CameraConfig = Annotated[Union[RtspCameraConfig, UsbCameraConfig], Field(discriminator="backend")]
