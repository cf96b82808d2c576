"""Loading GStreamer through PyGObject, and errors that say which piece is missing and how to get it.

GStreamer is a system library with plugins in several Debian packages; a missing one otherwise shows
up as ``no element "avdec_h264"`` deep inside a pipeline parse, or as a silent black stream. Every
RTSP pipeline is checked element by element before it is built.
"""

from __future__ import annotations

import threading
from typing import Iterable

from woundscan.core.errors import DeviceError

# Debian bookworm package that ships each element we use (what to tell the user to install).
ELEMENT_PACKAGES = {
    "rtspsrc": "gstreamer1.0-plugins-good",
    "rtph264depay": "gstreamer1.0-plugins-good",
    "rtph264pay": "gstreamer1.0-plugins-good",
    "rtpgstdepay": "gstreamer1.0-plugins-good",
    "rtpgstpay": "gstreamer1.0-plugins-good",
    "rtpjitterbuffer": "gstreamer1.0-plugins-good",
    "avdec_h264": "gstreamer1.0-libav",
    "openh264dec": "gstreamer1.0-plugins-bad",
    "openh264enc": "gstreamer1.0-plugins-bad",
    "h264parse": "gstreamer1.0-plugins-bad",
    "x264enc": "gstreamer1.0-plugins-ugly",
    "appsrc": "gstreamer1.0-plugins-base",
    "appsink": "gstreamer1.0-plugins-base",
    "videoconvert": "gstreamer1.0-plugins-base",
    "queue": "libgstreamer1.0-0",
}


class GstUnavailable(DeviceError):
    """GStreamer, PyGObject, a typelib or a plugin element is not installed."""


_init_lock = threading.Lock()
_modules: dict[bool, tuple] = {}


def require_gst(rtsp_server: bool = False, device: str = "gstreamer"):
    """``(Gst, GLib, GstApp/GstRtspServer)`` initialised once; GstUnavailable naming what to install."""
    with _init_lock:
        if rtsp_server in _modules:
            return _modules[rtsp_server]
        try:
            import gi
        except ImportError as e:
            raise GstUnavailable(device, "load GStreamer",
                                 "PyGObject is not installed (pip install 'PyGObject>=3.42,<3.51'; building it "
                                 "needs libgirepository1.0-dev libcairo2-dev pkg-config gcc)") from e
        third = ("GstRtspServer", "1.0", "gir1.2-gst-rtsp-server-1.0") if rtsp_server else \
            ("GstVideo", "1.0", "gir1.2-gst-plugins-base-1.0")
        for ns, ver, pkg in (("Gst", "1.0", "gir1.2-gstreamer-1.0"), ("GstApp", "1.0", "gir1.2-gst-plugins-base-1.0"),
                             ("GstVideo", "1.0", "gir1.2-gst-plugins-base-1.0"), third[:3]):
            try:
                gi.require_version(ns, ver)
            except ValueError as e:
                raise GstUnavailable(device, "load GStreamer",
                                     f"GObject introspection data for {ns} {ver} is missing (install {pkg})") from e
        from gi.repository import GLib, Gst  # noqa: E402

        if rtsp_server:
            from gi.repository import GstRtspServer as extra
        else:
            from gi.repository import GstVideo as extra
        if not Gst.is_initialized():
            Gst.init(None)
        _modules[rtsp_server] = (Gst, GLib, extra)
        return _modules[rtsp_server]


def missing_elements(names: Iterable[str]) -> list[str]:
    Gst = require_gst()[0]
    return [n for n in names if Gst.ElementFactory.find(n) is None]


def require_elements(names: Iterable[str], device: str, operation: str = "build pipeline") -> None:
    """Raise GstUnavailable listing every element in ``names`` that no installed plugin provides."""
    missing = missing_elements(names)
    if missing:
        hints = ", ".join(f"{n!r} ({ELEMENT_PACKAGES[n]})" if n in ELEMENT_PACKAGES else f"{n!r} (unknown plugin)"
                          for n in missing)
        raise GstUnavailable(device, operation, f"GStreamer element(s) not found: {hints}; "
                                                f"check `gst-inspect-1.0 <element>`")


def first_available(candidates: Iterable[str], device: str, what: str) -> str:
    """The first of ``candidates`` that is installed (e.g. an H.264 decoder), or GstUnavailable naming all."""
    cands = list(candidates)
    missing = missing_elements(cands)
    for c in cands:
        if c not in missing:
            return c
    hints = ", ".join(f"{n!r} ({ELEMENT_PACKAGES.get(n, 'unknown plugin')})" for n in cands)
    raise GstUnavailable(device, "build pipeline", f"no {what} available; tried GStreamer element(s) {hints}")
