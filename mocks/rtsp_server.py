"""A real RTSP server that serves the vision-module simulator's frames like a Gen3 vision module does.

``rtsp://HOST:PORT/color`` carries H.264 (x264enc, zero-latency tune) and ``rtsp://HOST:PORT/depth``
raw ``GRAY16_LE`` millimetres in the RTP-GStreamer payload (``rtpgstpay``), which is what the real
module sends and what keeps 16-bit depth exact (an H.264 or 8-bit path would not).

Frames are rendered once at start (``VisionModuleSim.render`` costs ~0.3 s a frame on the bench host,
far too slow for 30 fps) from a few camera poses and then served in a loop; colour frame *k* and depth
frame *k* are pushed at the same instant with the same capture time (an instant of a fixed 1/fps
sensor-clock grid, see ``_feed``), so a client that pairs by
timestamp gets matching indices. The capture time reaches the client through RTCP sender reports:
the server's pipelines run on the realtime system clock and each buffer's PTS is its capture time
minus the pipeline's base time, so the RTP-timestamp → NTP mapping of the SR is the wall-clock capture
time (RFC 3550 §6.4.1), which ``rtpbin add-reference-timestamp-meta`` hands to the receiver.

Run it as a tool::

    python -m woundscan.mocks.rtsp_server --port 8554 --fps 30 --dump frames.npz
    python -m woundscan.mocks.rtsp_server --port 8554 --frames-from frames.npz   # no rendering: starts in ~1 s

It prints ``READY rtsp://127.0.0.1:8554`` once it accepts connections, and serves until killed.
``--dump`` writes the served frames (``color`` K×H×W×3 uint8, ``depth`` K×h×w uint16) for tests.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from woundscan.drivers.realsense.gst import require_elements, require_gst


@dataclass
class _Sink:
    kind: str  # "color" or "depth"
    appsrc: object
    pipeline: object
    pushed: int = 0


def render_sim_frames(n: int = 4, scene: str | None = None, seed: int = 3) -> tuple[list, list]:
    """``n`` colour/depth pairs of the vision-module simulator from slightly different poses."""
    from woundscan.core.transforms import inv, look_at
    from woundscan.mocks.vision_sim import VisionModuleSim, VisionSimConfig
    from woundscan.mocks.world import SimErrorConfig, box_part, make_world, plane_part, scene_from_parts

    if scene is None:
        # A floor with two coloured blocks: strong colour edges (so frames are told apart after H.264)
        # and depth steps (so a depth row mix-up shows).
        parts = [plane_part((0.45, 0.0, -0.30), (0, 0, 1), 1.5, color=(190, 160, 140)),
                 box_part((0.35, -0.10, -0.30), (0.45, 0.00, -0.22), color=(200, 40, 40)),
                 box_part((0.50, 0.05, -0.30), (0.58, 0.15, -0.25), color=(40, 180, 60))]
        sc = scene_from_parts("rtsp-bench", parts)
        target = np.array([0.45, 0.0, -0.30])
    else:
        from woundscan.mocks.phantoms import resolve_scene

        sc = resolve_scene(scene, seed)
        target = np.asarray(sc.start_look_at, dtype=np.float64)
    world = make_world(sc, SimErrorConfig(), seed=seed, fk=lambda q: np.eye(4))
    cam = VisionModuleSim(world, VisionSimConfig(time_scale=0.0), seed=seed)
    colors, depths = [], []
    for k in range(n):
        eye = target + np.array([0.04 * k, 0.03 * k, 0.60])
        T_base_color = look_at(eye, target, up_hint=(1.0, 0.0, 0.0))
        world.set_T_base_flange(T_base_color @ inv(world.calib_true.T_flange_color))
        f = cam.render()
        colors.append(f.color)
        depths.append(f.depth)
    return colors, depths


# A camera drops frames its encoder cannot keep up with; an unbounded appsrc queue would instead
# serve ever older frames (seconds behind on a loaded host).
_APPSRC_QUEUE = "max-buffers=2 max-bytes=0 leaky-type=downstream"


class SimRtspServer:
    """gst-rtsp-server with ``/color`` and ``/depth`` mounts fed from a list of frames at ``fps``."""

    def __init__(self, colors: list[NDArray[np.uint8]], depths: list[NDArray[np.uint16]], port: int,
                 host: str = "127.0.0.1", fps: float = 30.0, encoder: str = "x264enc",
                 bitrate_kbps: int = 20000, clock_fault_every: int = 0) -> None:
        if not colors or len(colors) != len(depths):
            raise ValueError("SimRtspServer: need as many colour as depth frames, at least one")
        self.colors, self.depths = colors, depths
        self.host, self.port, self.fps = host, port, fps
        self.encoder, self.bitrate_kbps = encoder, bitrate_kbps
        self._sinks: list[_Sink] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self.frame_index = 0
        # Fault hook: every Nth depth frame is dated 0.9 frame periods early, as when the sender's
        # RTP→clock mapping jumps (an SR computed across a stall, a clock step). 0 = off.
        self.clock_fault_every = clock_fault_every

    def _launch(self, kind: str) -> str:
        if kind == "color":
            h, w, _ = self.colors[0].shape
            key = max(1, round(self.fps))  # an IDR every second: a reconnecting client sees a picture soon
            if self.encoder == "x264enc":
                enc = (f"x264enc tune=zerolatency speed-preset=ultrafast bitrate={self.bitrate_kbps} "
                       f"key-int-max={key} threads=1")
            else:
                enc = f"{self.encoder}"
            return (f"( appsrc name=src is-live=true format=time do-timestamp=false {_APPSRC_QUEUE} "
                    f"caps=video/x-raw,format=RGB,width={w},height={h},framerate={round(self.fps)}/1 "
                    f"! videoconvert ! video/x-raw,format=I420 ! {enc} ! video/x-h264,profile=baseline "
                    f"! rtph264pay name=pay0 pt=96 config-interval=-1 )")
        h, w = self.depths[0].shape
        return (f"( appsrc name=src is-live=true format=time do-timestamp=false {_APPSRC_QUEUE} "
                f"caps=video/x-raw,format=GRAY16_LE,width={w},height={h},framerate={round(self.fps)}/1 "
                f"! rtpgstpay name=pay0 pt=96 config-interval=1 )")

    def start(self) -> None:
        Gst, GLib, GstRtspServer = require_gst(rtsp_server=True)
        require_elements(["appsrc", "videoconvert", self.encoder, "rtph264pay", "rtpgstpay"], "rtsp-sim")
        # Realtime system clock: running time + base time = wall clock, so RTCP SRs carry capture times.
        Gst.SystemClock.obtain().set_property("clock-type", Gst.ClockType.REALTIME)
        self._ctx = GLib.MainContext.new()
        self._loop = GLib.MainLoop.new(self._ctx, False)
        self._server = GstRtspServer.RTSPServer.new()
        self._server.set_address(self.host)
        self._server.set_service(str(self.port))
        mounts = self._server.get_mount_points()
        for kind in ("color", "depth"):
            f = GstRtspServer.RTSPMediaFactory.new()
            f.set_launch(self._launch(kind))
            f.set_shared(True)
            f.connect("media-configure", self._on_media_configure, kind)
            mounts.add_factory(f"/{kind}", f)
        if self._server.attach(self._ctx) == 0:
            raise OSError(f"rtsp-sim: cannot listen on {self.host}:{self.port}")
        self._threads = [threading.Thread(target=self._loop.run, name="rtsp-sim-glib", daemon=True),
                         threading.Thread(target=self._feed, name="rtsp-sim-feed", daemon=True)]
        for t in self._threads:
            t.start()

    def _on_media_configure(self, factory, media, kind: str) -> None:
        pipeline = media.get_element()
        appsrc = pipeline.get_child_by_name("src")
        sink = _Sink(kind, appsrc, pipeline)
        media.connect("prepared", self._on_prepared)
        media.connect("unprepared", self._on_unprepared, sink)
        with self._lock:
            self._sinks.append(sink)

    @staticmethod
    def _on_prepared(media) -> None:
        Gst = require_gst()[0]
        # RTCP SRs must map RTP time to the *capture* time: rtpbin's default maps it to the send time,
        # which would date colour frames late by the encoder's delay and pair them with later depth.
        pipeline = media.get_element().get_parent()
        it = pipeline.iterate_recurse() if pipeline is not None else None
        while it is not None:
            res, el = it.next()
            if res != Gst.IteratorResult.OK:
                break
            if el.find_property("rtcp-sync-send-time") is not None:
                el.set_property("rtcp-sync-send-time", False)
        for i in range(media.n_streams()):
            sess = media.get_stream(i).get_rtpsession()
            # RTCP soon after a client joins instead of the RFC's 5 s minimum: clients pair on the SR
            if sess is not None and sess.find_property("rtcp-min-interval") is not None:
                sess.set_property("rtcp-min-interval", 200_000_000)
            if sess is not None and sess.find_property("rtcp-sync-send-time") is not None:
                sess.set_property("rtcp-sync-send-time", False)

    def _on_unprepared(self, media, sink: _Sink) -> None:
        with self._lock:
            if sink in self._sinks:
                self._sinks.remove(sink)

    def _feed(self) -> None:
        """Push frames like a sensor with its own clock: capture instants on a fixed grid.

        A real camera exposes every 1/fps whatever its host does, so capture stamps of one stream are
        never closer than a frame period. When this process is stalled (loaded host, SIGSTOP in tests)
        the frames due meanwhile are lost, as the device's would be, and the next one carries the
        grid instant it was due at; stamping the push time instead would emit a burst of frames a few
        ms apart after a stall, which no device does.
        """
        Gst = require_gst()[0]
        period_ns = int(round(1e9 / self.fps))
        t0_ns = time.time_ns()
        k = 0
        while not self._stop.is_set():
            due_ns = t0_ns + k * period_ns
            delay = (due_ns - time.time_ns()) / 1e9
            if delay > 0:
                self._stop.wait(delay)
                continue
            missed = (time.time_ns() - due_ns) // period_ns
            if missed >= 1:  # stalled past the next grid instant: those exposures are gone
                k += int(missed)
                continue
            i = k % len(self.colors)
            t_capture_ns = due_ns
            with self._lock:
                sinks = list(self._sinks)
            for s in sinks:
                base = s.pipeline.get_base_time()
                if s.pipeline.get_clock() is None or base == Gst.CLOCK_TIME_NONE:
                    continue  # not playing yet
                data = (self.colors[i] if s.kind == "color" else self.depths[i]).tobytes()
                buf = Gst.Buffer.new_wrapped(data)
                t_ns = t_capture_ns
                if s.kind == "depth" and self.clock_fault_every and k % self.clock_fault_every == 0:
                    t_ns -= int(0.9 * period_ns)
                buf.pts = max(0, t_ns - base)
                buf.duration = period_ns
                buf.offset = k  # the served index, for debugging with GST_DEBUG
                s.appsrc.emit("push-buffer", buf)
                s.pushed += 1
            self.frame_index = k
            k += 1

    def stop(self) -> None:
        self._stop.set()
        if getattr(self, "_loop", None) is not None:
            self._loop.quit()
        for t in self._threads:
            t.join(timeout=2.0)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m woundscan.mocks.rtsp_server", description=__doc__.split("\n\n")[0])
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=8554)
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--frames", type=int, default=4, help="distinct frames rendered and served in a loop")
    ap.add_argument("--scene", default=None, help="built-in phantom or scene .ply (default: a block scene)")
    ap.add_argument("--encoder", default="x264enc")
    ap.add_argument("--bitrate-kbps", type=int, default=20000)
    ap.add_argument("--dump", default=None, help="write the served frames to this .npz")
    ap.add_argument("--frames-from", default=None,
                    help="serve the frames of an .npz written by --dump instead of rendering (fast restart)")
    ap.add_argument("--clock-fault-every", type=int, default=0, metavar="N",
                    help="fault hook: date every Nth depth frame 0.9 frame periods early (a sender clock jump)")
    a = ap.parse_args(argv)
    if a.frames_from:
        with np.load(a.frames_from) as z:
            colors, depths = list(z["color"]), list(z["depth"])
    else:
        colors, depths = render_sim_frames(a.frames, a.scene)
    if a.dump:
        np.savez(a.dump, color=np.stack(colors), depth=np.stack(depths))
    srv = SimRtspServer(colors, depths, a.port, a.host, a.fps, a.encoder, a.bitrate_kbps, a.clock_fault_every)
    srv.start()
    print(f"READY rtsp://{a.host}:{a.port}", flush=True)
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    signal.signal(signal.SIGINT, lambda *_: done.set())
    done.wait()
    srv.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
