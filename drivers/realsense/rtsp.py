"""Gen3 vision module over RTSP: colour H.264 and 16-bit depth, decoded by GStreamer into appsinks.

Each stream is its own pipeline ``rtspsrc ! depay [! decoder ! videoconvert] ! appsink``: a lost
stream is rebuilt without touching the other. Decoding runs on GStreamer's streaming threads; the
appsink holds at most ``appsink_max_buffers`` decoded frames and drops the oldest (``drop=true``,
``sync=false``: we want the newest frame, not a paced one), and the Python callback copies each frame
into a small ring. The asyncio side only looks at the rings and is woken by
``call_soon_threadsafe`` — it never blocks on GStreamer.

Timestamps: when the sender emits RTCP sender reports (gst-rtsp-server does, and so does the sim in
``mocks/rtsp_server.py``), rtpbin's ``add-reference-timestamp-meta`` gives every frame the sender's
NTP capture time; colour and depth are paired on those (both from one device clock). A sender clock
that disagrees with the host's by more than ``_SENDER_CLOCK_PLAUSIBLE_S`` (an unsynchronised
camera) is not trusted and the host arrival time minus the configured latency is used instead.

Health: a supervisor task polls each pipeline's bus and the age of its newest frame; a stream with an
error, EOS or no frame for ``stale_after_s`` is *lost* — ``capture()`` then fails at once with
DeviceDisconnected naming the stream — and its pipeline is rebuilt every ``reinit_period_s`` until
frames flow again.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from numpy.typing import NDArray

from woundscan.core.errors import DeviceDisconnected, DeviceError, DeviceTimeout
from woundscan.drivers.realsense.calibration import resolve_calibration
from woundscan.drivers.realsense.config import RtspCameraConfig
from woundscan.drivers.realsense.gst import first_available, require_elements, require_gst
from woundscan.core.sensors import RgbdCamera
from woundscan.core.types import Calibration, CameraIntrinsics, RgbdFrame

log = logging.getLogger(__name__)

_NTP_UNIX_OFFSET_S = 2208988800  # 1900-01-01 → 1970-01-01
# A sender capture time this far from the arrival time means the sender's clock is not ours.
_SENDER_CLOCK_PLAUSIBLE_S = (-0.1, 2.0)


@dataclass
class DecodedFrame:
    """One decoded frame: ``t`` capture time (host clock, s), how it was obtained, arrival time."""

    data: NDArray
    t: float
    t_arrival: float
    t_sender: float | None
    seq: int
    source: str = "arrival"  # "sender" (RTCP SR capture time) or "arrival" (host clock at the appsink)
    # Stamped off its stream's frame grid (closer than half a period to the last trusted frame, or off
    # a whole number of periods from it): the sender's clock mapping jumped (an SR computed across a
    # stall, a clock step). A sensor exposes once a period, so this stamp is not trusted for pairing.
    clock_suspect: bool = False


@dataclass
class StreamStatus:
    kind: str
    location: str
    state: str = "idle"  # idle | starting | ok | lost
    reason: str = ""
    frames: int = 0
    reinits: int = 0
    last_frame_monotonic: float = 0.0
    lost_since_monotonic: float = 0.0
    caps: str = ""
    timestamp_source: str = ""  # "sender" (RTCP SR) or "arrival"
    no_sender_time: int = 0  # frames without a sender capture time (no SR yet, or the meta was lost)
    implausible_sender_time: int = 0  # frames whose sender time was too far from the arrival time
    clock_jumps: int = 0  # sender-stamped frames off the stream's frame grid (not paired)


class RtspStream:
    """One RTSP stream (``kind`` "color" or "depth") decoded into a ring of numpy frames."""

    def __init__(self, kind: str, location: str, cfg: RtspCameraConfig, device: str,
                 on_frame=None) -> None:
        if kind not in ("color", "depth"):
            raise ValueError(f"RtspStream: kind must be 'color' or 'depth', got {kind!r}")
        self.kind, self.location, self.cfg, self.device = kind, location, cfg, device
        self.status = StreamStatus(kind, location)
        self.ring: deque[DecodedFrame] = deque(maxlen=cfg.ring_size if kind == "color" else cfg.depth_ring_size)
        self._lock = threading.Lock()
        self._on_frame = on_frame
        self._pipeline = None
        self._seq = 0
        self._generation = 0
        self.Gst, _, self.GstVideo = require_gst(device=device)
        self._ntp_caps = self.Gst.Caps.from_string("timestamp/x-ntp")
        self._frame_period_s = 0.0  # from the caps' framerate; 0 = unknown (no spacing check)
        self._grid_t: float | None = None  # the last trusted sender stamp: the frame grid passes through it
        self._off_grid_t: float | None = None  # the last stamp off that grid (a second in step re-locks it)

    # ---- pipeline -------------------------------------------------------------------------------------
    def elements(self) -> list[str]:
        c = self.cfg
        if self.kind == "color":
            dec = first_available(c.color_decoders, self.device, "H.264 decoder")
            return [c.source, c.color_depayloader, dec, "videoconvert", "appsink"]
        return [c.source, c.depth_depayloader, "appsink"]

    def describe(self) -> str:
        c = self.cfg
        els = self.elements()
        require_elements(els, self.device)
        protocols = {"tcp": "tcp", "udp": "udp", "auto": "tcp+udp"}[c.transport]
        src = (f"{c.source} name=src latency={c.latency_ms} protocols={protocols} "
               f"tcp-timeout={int(c.tcp_timeout_s * 1e6)} drop-on-latency=true")
        sink = f"appsink name=sink max-buffers={c.appsink_max_buffers} drop=true sync=false emit-signals=true"
        if self.kind == "color":
            return f"{src} ! {els[1]} ! {els[2]} ! videoconvert ! video/x-raw,format=RGB ! {sink}"
        # No converter on depth: anything but GRAY16_LE fails negotiation instead of losing precision.
        return f"{src} ! {els[1]} ! video/x-raw,format=GRAY16_LE ! {sink}"

    def start(self) -> None:
        """Build and start the pipeline (returns at once; frames arrive on GStreamer's threads)."""
        Gst = self.Gst
        desc = self.describe()
        try:
            pipeline = Gst.parse_launch(desc)
        except Exception as e:  # GLib.Error: a bad property or element the registry check missed
            raise DeviceError(self.device, "build pipeline", f"{self.kind}: {e} (pipeline: {desc})") from e
        src = pipeline.get_by_name("src")
        src.set_property("location", self.location)
        if self.cfg.use_sender_clock:
            src.connect("new-manager", self._on_new_manager)
        self._generation += 1
        gen = self._generation
        pipeline.get_by_name("sink").connect("new-sample", self._on_sample, gen)
        with self._lock:
            self._pipeline = pipeline
            self._grid_t = self._off_grid_t = None  # a new session maps its clock afresh
            if self.status.state != "lost":  # a rebuilt stream stays lost until its first frame
                self.status.state = "starting"
        if pipeline.set_state(Gst.State.PLAYING) == Gst.StateChangeReturn.FAILURE:
            self.stop()
            raise DeviceDisconnected(self.device, "start stream", f"{self.kind} pipeline for {self.location} "
                                                                 f"refused to start")

    def stop(self) -> None:
        """Tear the pipeline down (blocks up to rtspsrc's teardown; call off the event loop)."""
        with self._lock:
            p, self._pipeline = self._pipeline, None
            self._generation += 1  # late callbacks of the old pipeline are ignored
        if p is not None:
            p.set_state(self.Gst.State.NULL)

    def restart(self) -> None:
        self.stop()
        self.status.reinits += 1
        self.start()

    @staticmethod
    def _on_new_manager(src, manager) -> None:
        if manager.find_property("add-reference-timestamp-meta") is not None:
            manager.set_property("add-reference-timestamp-meta", True)

    # ---- streaming thread ------------------------------------------------------------------------------
    def _on_sample(self, sink, gen: int):
        Gst = self.Gst
        sample = sink.emit("pull-sample")
        t_arrival = time.time()
        if sample is None or gen != self._generation:
            return Gst.FlowReturn.OK
        try:
            frame, caps = self._to_numpy(sample)
        except Exception as e:  # a malformed frame must not kill the streaming thread
            log.warning("%s: %s frame dropped: %s", self.device, self.kind, e)
            return Gst.FlowReturn.OK
        t_sender = None
        if self.cfg.use_sender_clock:
            m = sample.get_buffer().get_reference_timestamp_meta(self._ntp_caps)
            if m is not None:
                t_sender = m.timestamp / 1e9 - _NTP_UNIX_OFFSET_S
        lo, hi = _SENDER_CLOCK_PLAUSIBLE_S
        if t_sender is not None and self.kind == "color":
            t_sender -= self.cfg.color_sender_offset_s
        if t_sender is not None and lo <= t_arrival - t_sender <= hi:
            t, src = t_sender, "sender"
        else:
            if t_sender is None:
                self.status.no_sender_time += 1
            else:
                self.status.implausible_sender_time += 1
            t = t_arrival - (self.cfg.color_latency_s if self.kind == "color" else self.cfg.depth_latency_s)
            src = "arrival"
        with self._lock:
            if gen != self._generation:
                return Gst.FlowReturn.OK
            self._seq += 1
            suspect = src == "sender" and self._off_the_frame_grid(t)
            if suspect:
                self.status.clock_jumps += 1
            decoded = DecodedFrame(frame, t, t_arrival, t_sender, self._seq, src, suspect)
            self.ring.append(decoded)
            st = self.status
            st.frames += 1
            st.last_frame_monotonic = time.monotonic()
            st.timestamp_source = src
            st.caps = caps
            if st.state != "ok":
                if st.state == "lost":
                    log.info("%s: %s stream %s recovered after %d reinit(s)", self.device, self.kind,
                             self.location, st.reinits)
                st.state, st.reason = "ok", ""
        if self._on_frame is not None:
            self._on_frame(self, decoded)
        return Gst.FlowReturn.OK

    def _off_the_frame_grid(self, t: float) -> bool:
        """Whether a sender stamp is off the stream's frame grid (caller holds the lock).

        A sensor exposes once a period, so one stream's trusted stamps lie on a grid through the last
        trusted one: a whole number (>= 1) of periods after it, to within ``clock_phase_tolerance_s``.
        A stamp from a jumped clock mapping is off that grid. The grid, not the previous frame, is the
        reference because frames go missing (the appsink drops under load, a frame may carry no sender
        time): a stamp 0.9 periods early whose predecessor was lost is 1.1 periods after the frame
        before it, and only its phase gives it away. A real clock step (the first sender reports refine
        the mapping by a few ms; a clock is stepped) shows as two consecutive stamps that agree with
        each other and not with the grid: the grid re-locks on the second, so a step costs one frame.
        After a gap of over a second the first stamp re-locks at once: the phase of a rate given only
        nominally in the caps (29.97 vs 30 fps) drifts across it.
        """
        P = self._frame_period_s
        if P <= 0:
            return False
        ref = self._grid_t
        if ref is None or abs(t - ref) > 1.0:
            self._grid_t, self._off_grid_t = t, None
            return False
        tol = min(self.cfg.clock_phase_tolerance_s, 0.25 * P)

        def on_grid(t0: float) -> bool:
            d = t - t0
            return d >= 0.5 * P and abs(d - round(d / P) * P) <= tol

        if on_grid(ref):
            self._grid_t, self._off_grid_t = t, None
            return False
        if self._off_grid_t is not None and on_grid(self._off_grid_t):
            log.info("%s: %s stream %s sender clock stepped by %.1f ms; frame grid re-locked", self.device,
                     self.kind, self.location, ((t - ref) - round((t - ref) / P) * P) * 1e3)
            self._grid_t, self._off_grid_t = t, None
            return False
        self._off_grid_t = t
        return True

    def _to_numpy(self, sample) -> tuple[NDArray, str]:
        Gst, GstVideo = self.Gst, self.GstVideo
        caps = sample.get_caps()
        info = GstVideo.VideoInfo.new_from_caps(caps)
        w, h = info.width, info.height
        if info.fps_n > 0 and info.fps_d > 0:
            self._frame_period_s = info.fps_d / info.fps_n
        stride = info.stride[0]
        buf = sample.get_buffer()
        ok, mi = buf.map(Gst.MapFlags.READ)
        if not ok:
            raise RuntimeError("cannot map buffer")
        try:
            raw = np.frombuffer(mi.data, dtype=np.uint8)
            if self.kind == "color":
                rows = raw[: stride * h].reshape(h, stride)[:, : w * 3]
                arr = rows.reshape(h, w, 3).copy()
            else:
                rows = raw[: stride * h].reshape(h, stride)[:, : w * 2]
                arr = rows.copy().view("<u2").reshape(h, w).astype(np.uint16, copy=False)
        finally:
            buf.unmap(mi)
        s = caps.get_structure(0)
        return arr, f"{s.get_name()},format={s.get_string('format')},width={w},height={h}"

    # ---- health (called from the event loop; never blocks) -------------------------------------------
    def poll(self) -> None:
        """Read bus messages and the frame age; mark the stream lost on error, EOS or silence."""
        Gst = self.Gst
        with self._lock:
            p = self._pipeline
        reason = ""
        if p is not None:
            bus = p.get_bus()
            while True:
                msg = bus.pop_filtered(Gst.MessageType.ERROR | Gst.MessageType.EOS)
                if msg is None:
                    break
                if msg.type == Gst.MessageType.EOS:
                    reason = "end of stream"
                else:
                    err, dbg = msg.parse_error()
                    reason = f"{err.message} ({msg.src.get_name()})"
        now = time.monotonic()
        st = self.status
        if not reason and st.state == "ok" and now - st.last_frame_monotonic > self.cfg.stale_after_s:
            reason = f"no frame for {now - st.last_frame_monotonic:.2f} s"
        if reason:
            with self._lock:
                if st.state != "lost":
                    log.warning("%s: %s stream %s lost: %s", self.device, self.kind, self.location, reason)
                    st.lost_since_monotonic = now
                st.state, st.reason = "lost", reason

    def newest(self) -> list[DecodedFrame]:
        with self._lock:
            return list(self.ring)

    def first_error(self) -> str:
        return self.status.reason


class RtspVisionCamera(RgbdCamera):
    """``RgbdCamera`` of the Gen3 vision module (see the module docstring)."""

    def __init__(self, config: RtspCameraConfig | None = None, calibration=None, name: str | None = None) -> None:
        self.config = config or RtspCameraConfig()
        super().__init__(name or f"vision-module@{self.config.host}")
        self.calibration: Calibration = resolve_calibration(calibration, self.config.calibration_file)
        # connect() waits for both streams' first frames, then for the sender clock: its guard allows both
        self.connect_timeout_s = self.config.connect_timeout_s + self.config.sender_clock_wait_s + 2.0
        self.streams: dict[str, RtspStream] = {}
        self._loop: asyncio.AbstractEventLoop | None = None
        self._wake: asyncio.Event | None = None
        self._supervisor: asyncio.Task | None = None
        self._last_reinit: dict[str, float] = {}
        self._frame_id = 0
        self._intr_cache: dict[tuple[str, int, int], CameraIntrinsics] = {}
        self._listeners: list[Callable[[str, DecodedFrame], None]] = []

    # ---- Device primitives ------------------------------------------------------------------------------
    async def _connect(self) -> None:
        c = self.config
        self._loop = asyncio.get_running_loop()
        self._wake = asyncio.Event()
        self.streams = {"color": RtspStream("color", c.color_location, c, self.name, self._frame_arrived),
                        "depth": RtspStream("depth", c.depth_location, c, self.name, self._frame_arrived)}
        try:
            for s in self.streams.values():
                s.describe()  # missing plugins fail here, before any network traffic
            for s in self.streams.values():
                await asyncio.to_thread(s.start)
            deadline = time.monotonic() + c.connect_timeout_s
            while not all(s.status.frames for s in self.streams.values()):
                for s in self.streams.values():
                    s.poll()
                    if s.status.state == "lost":
                        raise DeviceDisconnected(self.name, "connect", f"{s.kind} stream {s.location}: "
                                                                       f"{s.status.reason}")
                if time.monotonic() > deadline:
                    waiting = [f"{s.kind} ({s.location})" for s in self.streams.values() if not s.status.frames]
                    raise DeviceDisconnected(self.name, "connect", f"no frame within {c.connect_timeout_s:.3g} s "
                                                                   f"from {', '.join(waiting)}")
                self._wake.clear()
                try:
                    await asyncio.wait_for(self._wake.wait(), 0.05)
                except (asyncio.TimeoutError, TimeoutError):
                    pass
            # The first RTCP SR comes a moment after the first frames; until then only arrival stamps exist.
            deadline = time.monotonic() + (c.sender_clock_wait_s if c.use_sender_clock else 0.0)
            while time.monotonic() < deadline and \
                    not all(s.status.timestamp_source == "sender" for s in self.streams.values()):
                await asyncio.sleep(0.02)
        except BaseException:
            await self._stop_streams()
            raise
        if c.use_sender_clock and not all(s.status.timestamp_source == "sender" for s in self.streams.values()):
            log.warning("%s: no RTCP sender clock after %.3g s; pairing on arrival times minus configured latencies",
                        self.name, c.sender_clock_wait_s)
        self._supervisor = asyncio.create_task(self._supervise(), name=f"{self.name}-supervisor")

    async def _close(self) -> None:
        if self._supervisor is not None:
            self._supervisor.cancel()
            try:
                await self._supervisor
            except asyncio.CancelledError:
                pass
            self._supervisor = None
        await self._stop_streams()

    async def _stop_streams(self) -> None:
        for s in self.streams.values():
            await asyncio.to_thread(s.stop)

    def add_listener(self, fn: Callable[[str, DecodedFrame], None]) -> None:
        """Call ``fn(kind, frame)`` for every decoded frame, on GStreamer's thread (keep it short)."""
        self._listeners.append(fn)

    def _frame_arrived(self, stream: RtspStream, frame: DecodedFrame) -> None:
        for fn in self._listeners:
            fn(stream.kind, frame)
        loop, ev = self._loop, self._wake
        if loop is None or ev is None:
            return
        try:
            loop.call_soon_threadsafe(ev.set)
        except RuntimeError:  # loop closed while GStreamer was still delivering
            pass

    async def _supervise(self) -> None:
        c = self.config
        period = min(0.1, c.stale_after_s / 4)
        while True:
            await asyncio.sleep(period)
            now = time.monotonic()
            for kind, s in self.streams.items():
                before = s.status.state
                s.poll()
                if s.status.state == "lost":
                    if before != "lost" and self._wake is not None:
                        self._wake.set()  # a waiting capture() reports the loss now
                    last = max(self._last_reinit.get(kind, 0.0), s.status.lost_since_monotonic)
                    if now - last >= c.reinit_period_s:
                        self._last_reinit[kind] = now
                        log.info("%s: reinitialising %s stream %s", self.name, kind, s.location)
                        try:
                            await asyncio.to_thread(s.restart)
                        except DeviceError as e:
                            s.status.reason = e.detail

    # ---- capture -----------------------------------------------------------------------------------------
    def status(self) -> dict[str, StreamStatus]:
        return {k: s.status for k, s in self.streams.items()}

    async def capture(self, timeout_s: float | None = None, max_age_s: float = 0.5) -> RgbdFrame:
        try:
            return await super().capture(timeout_s, max_age_s)
        except DeviceTimeout as e:
            # "no answer" alone hides the usual cause: frames flow but never pair within the tolerance
            raise DeviceTimeout(self.name, "capture", f"{e.detail}; {self._pair_diagnosis(max_age_s)}; "
                                                      f"{self.pairing_state()}") from e

    def pairing_state(self, frame: RgbdFrame | None = None) -> str:
        """One line: each stream's timestamp source and counters, its newest stamps, and ``frame``'s two
        capture times. What a mis-pair or a failed capture needs to explain itself (logged by callers)."""
        now = time.time()
        parts = []
        if frame is not None:
            parts.append(f"pair colour t={frame.color_timestamp:.4f} depth t={frame.depth_timestamp:.4f} "
                         f"(Δ {(frame.color_timestamp - frame.depth_timestamp) * 1e3:+.1f} ms)")
        for k, s in self.streams.items():
            st = s.status
            newest = s.newest()[-4:]
            stamps = ", ".join(f"#{f.seq} {(f.t - now) * 1e3:+.0f} ms {f.source[0]}{'!' if f.clock_suspect else ''}"
                               for f in newest)
            parts.append(f"{k}: timestamp_source={st.timestamp_source or '-'} clock_jumps={st.clock_jumps} "
                         f"no_sender_time={st.no_sender_time} implausible_sender_time={st.implausible_sender_time} "
                         f"frames={st.frames} newest [{stamps}]")
        return "; ".join(parts)

    def _pair_diagnosis(self, max_age_s: float) -> str:
        now = time.time()
        fresh = {k: [f for f in s.newest() if f.t >= now - max_age_s] for k, s in self.streams.items()}
        parts = [f"{k}: {len(v)} frame(s) younger than {max_age_s:.3g} s "
                 f"({self.streams[k].status.timestamp_source or 'no'} timestamps"
                 + (f", {n} stamped within half a frame period of the previous one and not paired"
                    if (n := sum(f.clock_suspect for f in v)) else "") + ")" for k, v in fresh.items()]
        if fresh.get("color") and fresh.get("depth"):
            dt = min(abs(c.t - d.t) for c in fresh["color"] for d in fresh["depth"])
            hint = " (arrival timestamps: set color_latency_s)" if any(
                s.status.timestamp_source == "arrival" for s in self.streams.values()) else ""
            parts.append(f"closest colour/depth stamps {dt * 1e3:.1f} ms apart, pair_tolerance_s "
                         f"{self.config.pair_tolerance_s * 1e3:.1f} ms{hint}")
        return "; ".join(parts)

    async def _capture(self, max_age_s: float) -> RgbdFrame:
        assert self._wake is not None
        while True:
            self._wake.clear()
            for s in self.streams.values():
                if s.status.state == "lost":
                    raise DeviceDisconnected(
                        self.name, "capture", f"{s.kind} stream {s.location} lost: {s.status.reason}; "
                                              f"reinitialising every {self.config.reinit_period_s:.3g} s "
                                              f"({s.status.reinits} so far)")
            pair = self._newest_pair(time.time() - max_age_s)
            if pair is not None:
                return self._to_rgbd(*pair)
            await self._wake.wait()

    def _newest_pair(self, oldest_t: float) -> tuple[DecodedFrame, DecodedFrame] | None:
        tol = self.config.pair_tolerance_s
        colors = [f for f in self.streams["color"].newest() if f.t >= oldest_t and not f.clock_suspect]
        depths = [f for f in self.streams["depth"].newest() if f.t >= oldest_t and not f.clock_suspect]
        if not colors or not depths:
            return None
        for d in reversed(depths):
            # never pair a sender-clock stamp with an arrival stamp: they differ by the (unequal) latencies
            same = [c for c in colors if c.source == d.source]
            if not same:
                continue
            best = min(same, key=lambda c: abs(c.t - d.t))
            if abs(best.t - d.t) <= tol:
                return best, d
        return None

    def _intrinsics(self, kind: str, w: int, h: int) -> CameraIntrinsics:
        key = (kind, w, h)
        if key not in self._intr_cache:
            nominal = (self.calibration.color_intrinsics if kind == "color" else self.calibration.depth_intrinsics)
            if nominal is None:
                raise DeviceError(self.name, "capture", f"no {kind} intrinsics in the calibration")
            if (nominal.width, nominal.height) != (w, h):
                log.info("%s: %s stream is %dx%d, calibration %dx%d: scaling intrinsics", self.name, kind, w, h,
                         nominal.width, nominal.height)
                nominal = nominal.scaled(w, h)
            self._intr_cache[key] = nominal
        return self._intr_cache[key]

    def _to_rgbd(self, c: DecodedFrame, d: DecodedFrame) -> RgbdFrame:
        self._frame_id += 1
        ch, cw = c.data.shape[:2]
        dh, dw = d.data.shape
        # copies: the ring's arrays may be handed out again by the next capture(); each frame owns its pixels
        return RgbdFrame(color=c.data.copy(), depth=d.data.copy(), color_intrinsics=self._intrinsics("color", cw, ch),
                         depth_intrinsics=self._intrinsics("depth", dw, dh), color_timestamp=c.t,
                         depth_timestamp=d.t, frame_id=self._frame_id, device=self.name)


# ---- probe (for `woundscan devices`) ------------------------------------------------------------------
@dataclass
class ProbeResult:
    kind: str
    location: str
    ok: bool
    width: int = 0
    height: int = 0
    format: str = ""
    latency_s: float | None = None  # sender capture → decoded, when the sender gives its clock
    error: str = ""
    extra: dict = field(default_factory=dict)


_EXPECTED_FORMAT = {"color": "RGB", "depth": "GRAY16_LE"}


async def probe(cfg: RtspCameraConfig, timeout_s: float = 5.0) -> list[ProbeResult]:
    """Does each RTSP URL answer and deliver a decodable frame of the expected format within ``timeout_s``?"""
    name = f"vision-module@{cfg.host}"
    results: list[ProbeResult] = []
    for kind, loc in (("color", cfg.color_location), ("depth", cfg.depth_location)):
        got = threading.Event()
        try:
            s = RtspStream(kind, loc, cfg, name, on_frame=lambda _s, _f: got.set())
            await asyncio.to_thread(s.start)
        except DeviceError as e:
            results.append(ProbeResult(kind, loc, False, error=str(e)))
            continue
        try:
            deadline = time.monotonic() + timeout_s
            while not got.is_set() and time.monotonic() < deadline:
                s.poll()
                if s.status.state == "lost":
                    break
                await asyncio.sleep(0.05)
            frames = s.newest()
            if frames:
                f = frames[-1]
                h, w = f.data.shape[:2]
                fmt = _EXPECTED_FORMAT[kind]
                lat = (f.t_arrival - f.t_sender) if f.t_sender is not None else None
                results.append(ProbeResult(kind, loc, True, w, h, fmt, lat, extra={"caps": s.status.caps}))
            else:
                why = s.status.reason or f"no frame within {timeout_s:.3g} s"
                results.append(ProbeResult(kind, loc, False, error=why))
        finally:
            await asyncio.to_thread(s.stop)
    return results
