"""The e-stop and three-position enabling device on a serial line: wire protocol and asyncio reader.

Protocol "WSE1" (documented with examples in safety/README.md). The device sends one ASCII line
per frame, every ``period`` (50 Hz nominal) *and* immediately on any change::

    $WSE1,<seq>,<estop>,<enable>,<flags>*<crc>\\r\\n

``seq`` decimal 0..65535, +1 per frame, wrapping; ``estop`` 0 released / 1 pressed; ``enable``
0 released / 1 middle (enabled) / 2 fully pressed (panic); ``flags`` two hex digits (bit 0 the two
e-stop contact channels disagree, bit 1 the device's self-test failed); ``crc`` four hex digits,
CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF; ``binascii.crc_hqx(body, 0xFFFF)``) over the bytes
between ``$`` and ``*``. Every frame carries the whole state, so a lost frame loses nothing but
time, and a receiver needs no history to know where the buttons are.

The reader turns bytes into :class:`EstopEvent` s. It never decides to stop the arm itself: the
supervisor (safety/supervisor.py) consumes the events, stops and latches. What counts as a stop
condition is in :attr:`EstopEvent.requires_stop`:

* e-stop pressed, enabling switch fully pressed (panic), a device fault flag;
* heartbeat lost: no *valid, in-sequence* frame for ``heartbeat_timeout_s`` (a device stuck
  repeating one frame is not alive, so repeated sequence numbers do not feed the heartbeat);
* a burst of bad frames: ``bad_frame_limit`` CRC/format/sequence errors within
  ``bad_frame_window_s`` (a failing cable is flagged before it goes completely silent);
* the serial link itself failing (adapter unplugged, EIO).

Reading uses non-blocking pyserial reads driven by the event loop's ``add_reader`` on the port's
file descriptor (no thread). Ports without a file descriptor (``rfc2217://`` and other pyserial
URL handlers) fall back to a small reader thread. The heartbeat timer is a loop timer re-armed on
every valid frame, so loss is detected at the timeout, not at the next poll.
"""

from __future__ import annotations

import asyncio
import binascii
import collections
import contextlib
import dataclasses
import enum
import logging
import struct
import threading
from dataclasses import dataclass
from typing import Callable, Literal

import serial
from pydantic import Field

from woundscan.core.config import StrictModel
from woundscan.core.errors import DeviceDisconnected, DeviceError, DeviceTimeout

log = logging.getLogger(__name__)

PROTOCOL_TAG = b"WSE1"
MAX_LINE_BYTES = 64  # a valid frame is <= 30 bytes; longer lines are garbage, never buffered without bound
SEQ_MODULO = 65536

FLAG_CHANNEL_MISMATCH = 0x01
FLAG_SELF_TEST_FAILED = 0x02


class EnablePosition(enum.IntEnum):
    """Three-position enabling switch (IEC 60204-1 / ISO 10218): only the middle position enables."""

    RELEASED = 0
    MIDDLE = 1
    PANIC = 2  # squeezed through the middle position: a reflex grip means "stop"


@dataclass(frozen=True)
class EstopFrame:
    seq: int
    pressed: bool
    enable: EnablePosition
    flags: int = 0


class FrameError(ValueError):
    """A line that is not a valid WSE1 frame. ``reason`` is one of: format, crc, tag, range, overlong."""

    def __init__(self, reason: str, message: str) -> None:
        self.reason = reason
        super().__init__(f"{reason}: {message}")


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE (check value 0x29B1 for b"123456789")."""
    return binascii.crc_hqx(data, 0xFFFF)


def encode_frame(frame: EstopFrame) -> bytes:
    if not 0 <= frame.seq < SEQ_MODULO:
        raise ValueError(f"seq {frame.seq} out of range 0..{SEQ_MODULO - 1}")
    if not 0 <= frame.flags <= 0xFF:
        raise ValueError(f"flags {frame.flags} out of range 0..255")
    body = b"%s,%d,%d,%d,%02X" % (PROTOCOL_TAG, frame.seq, int(frame.pressed), int(frame.enable), frame.flags)
    return b"$%s*%04X\r\n" % (body, crc16(body))


def decode_frame(line: bytes) -> EstopFrame:
    """Parse one line (with or without the trailing CR/LF). Raises :class:`FrameError`."""
    line = line.rstrip(b"\r\n")
    if len(line) > MAX_LINE_BYTES:
        raise FrameError("overlong", f"{len(line)} bytes")
    if not line.startswith(b"$") or line.count(b"*") != 1:
        raise FrameError("format", f"not a frame: {line[:40]!r}")
    body, _, crc_txt = line[1:].partition(b"*")
    if len(crc_txt) != 4:
        raise FrameError("format", f"CRC field must be 4 hex digits, got {crc_txt!r}")
    try:
        crc_rx = int(crc_txt, 16)
    except ValueError:
        raise FrameError("format", f"CRC field is not hex: {crc_txt!r}") from None
    if crc_rx != crc16(body):
        raise FrameError("crc", f"CRC {crc_rx:04X} != computed {crc16(body):04X}")
    parts = body.split(b",")
    if len(parts) != 5:
        raise FrameError("format", f"expected 5 fields, got {len(parts)}")
    if parts[0] != PROTOCOL_TAG:
        raise FrameError("tag", f"protocol {parts[0]!r}, expected {PROTOCOL_TAG!r}")
    try:
        seq, estop, enable = int(parts[1]), int(parts[2]), int(parts[3])
        flags = int(parts[4], 16)
    except ValueError:
        raise FrameError("format", f"non-numeric field in {body!r}") from None
    if not (0 <= seq < SEQ_MODULO and estop in (0, 1) and enable in (0, 1, 2) and 0 <= flags <= 0xFF):
        raise FrameError("range", f"field out of range in {body!r}")
    return EstopFrame(seq, bool(estop), EnablePosition(enable), flags)


class FrameParser:
    """Splits a byte stream into frames; resynchronises on the next newline after garbage."""

    def __init__(self) -> None:
        self._buf = bytearray()
        self._discarding = False  # inside an overlong line: drop bytes until its newline

    def feed(self, data: bytes) -> list[EstopFrame | FrameError]:
        out: list[EstopFrame | FrameError] = []
        self._buf.extend(data)
        while True:
            nl = self._buf.find(b"\n")
            if nl < 0:
                if len(self._buf) > MAX_LINE_BYTES:
                    if not self._discarding:
                        out.append(FrameError("overlong", f"more than {MAX_LINE_BYTES} bytes without a newline"))
                    self._discarding = True
                    self._buf.clear()
                return out
            line = bytes(self._buf[:nl])
            del self._buf[: nl + 1]
            if self._discarding:
                self._discarding = False
                continue
            if not line.strip(b"\r"):
                continue
            try:
                out.append(decode_frame(line))
            except FrameError as e:
                out.append(e)


class EstopEventKind(str, enum.Enum):
    SNAPSHOT = "snapshot"  # first item of every subscription: the state at that moment
    CONNECTED = "connected"  # first valid frame after open / reconnect
    PRESSED = "pressed"
    RELEASED = "released"
    ENABLE_CHANGED = "enable_changed"
    DEVICE_FAULT = "device_fault"
    DEVICE_OK = "device_ok"
    HEARTBEAT_LOST = "heartbeat_lost"
    HEARTBEAT_RESTORED = "heartbeat_restored"
    BAD_FRAME_BURST = "bad_frame_burst"
    LINK_LOST = "link_lost"


@dataclass(frozen=True)
class EstopState:
    """What the host knows about the device. ``alive``: valid in-sequence frames within the timeout."""

    link_open: bool = False
    alive: bool = False
    pressed: bool = True  # unknown counts as pressed: nothing moves before the device has spoken
    enable: EnablePosition = EnablePosition.RELEASED
    flags: int = 0
    last_seq: int | None = None
    frames_ok: int = 0
    frames_bad: int = 0
    frames_lost: int = 0  # sequence gaps

    def permits_motion(self, require_enabling: bool) -> tuple[bool, str]:
        """(ok, why not). The single definition of "the device allows a move" used by the supervisor."""
        if not self.link_open:
            return False, "e-stop device: serial link is not open"
        if not self.alive:
            return False, "e-stop device: no heartbeat"
        if self.flags:
            return False, f"e-stop device reports fault flags 0x{self.flags:02X}"
        if self.pressed:
            return False, "e-stop is pressed"
        if self.enable == EnablePosition.PANIC:
            return False, "enabling switch fully pressed (panic)"
        if require_enabling and self.enable != EnablePosition.MIDDLE:
            return False, f"enabling switch is {self.enable.name.lower()}, must be held in the middle position"
        return True, ""


@dataclass(frozen=True)
class EstopEvent:
    kind: EstopEventKind
    time_s: float  # event-loop clock (loop.time())
    state: EstopState
    detail: str = ""

    @property
    def requires_stop(self) -> bool:
        if self.kind in (EstopEventKind.PRESSED, EstopEventKind.HEARTBEAT_LOST, EstopEventKind.BAD_FRAME_BURST,
                         EstopEventKind.LINK_LOST, EstopEventKind.DEVICE_FAULT):
            return True
        return self.kind == EstopEventKind.ENABLE_CHANGED and self.state.enable == EnablePosition.PANIC


class EstopConfig(StrictModel):
    """The serial e-stop / enabling device. See safety/README.md for the wire protocol."""

    backend: Literal["serial"] = Field("serial", description="the reader (woundscan.core.registry kind estop)")
    port: str = Field("/dev/ttyUSB0", min_length=1,
                      description="Serial device path (prefer a stable /dev/serial/by-id/... link) or pyserial URL.")
    baud_rate: Literal[9600, 19200, 38400, 57600, 115200, 230400] = Field(
        115200, description="Line speed; 115200 keeps a frame's transmission time under 3 ms.")
    heartbeat_timeout_s: float = Field(0.100, ge=0.02, le=1.0,
                                       description="No valid in-sequence frame for this long → protective stop.")
    bad_frame_limit: int = Field(3, ge=1, le=100, description="This many bad frames ...")
    bad_frame_window_s: float = Field(1.0, ge=0.05, le=10.0, description="... within this window → protective stop.")
    first_frame_timeout_s: float = Field(1.0, ge=0.05, le=10.0,
                                         description="open() fails if no valid frame arrives within this time.")
    reconnect_initial_s: float = Field(0.1, ge=0.01, le=5.0, description="First re-open delay after a link loss.")
    reconnect_max_s: float = Field(2.0, ge=0.05, le=30.0, description="Re-open back-off doubles up to this delay.")
    # Whether moves need the enabling switch is the supervisor's rule ([supervisor] require_enabling),
    # not the device's: a second switch here was accepted and silently ignored, so there is none.


Listener = Callable[[EstopEvent], None]


class EstopSubscription:
    """An async iterator of events for one consumer. Starts with a SNAPSHOT of the current state."""

    def __init__(self, reader: "EstopReader", first: EstopEvent) -> None:
        self._reader = reader
        self._queue: asyncio.Queue[EstopEvent | None] = asyncio.Queue()
        self._queue.put_nowait(first)

    def _push(self, ev: EstopEvent | None) -> None:
        self._queue.put_nowait(ev)

    def __aiter__(self) -> "EstopSubscription":
        return self

    async def __anext__(self) -> EstopEvent:
        ev = await self._queue.get()
        if ev is None:
            raise StopAsyncIteration
        return ev

    def close(self) -> None:
        self._reader._unsubscribe(self)
        self._queue.put_nowait(None)


class EstopReader:
    """Asyncio reader of one WSE1 device. ``open()`` → events via ``subscribe()`` / ``add_listener`` → ``close()``."""

    def __init__(self, config: EstopConfig, *, serial_factory: Callable[..., serial.SerialBase] | None = None) -> None:
        self.config = config
        self.name = f"estop@{config.port}"
        self._serial_factory = serial_factory or serial.serial_for_url
        self._ser: serial.SerialBase | None = None
        self._fd: int | None = None
        self._thread: threading.Thread | None = None
        self._thread_stop = threading.Event()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._parser = FrameParser()
        self._state = EstopState()
        self._hb_handle: asyncio.TimerHandle | None = None
        self._bad_times: collections.deque[float] = collections.deque()
        self._subs: list[EstopSubscription] = []
        self._listeners: list[Listener] = []
        self._first_frame: asyncio.Event | None = None
        self._reconnect_task: asyncio.Task | None = None
        self._closed = False

    # ---- public API -------------------------------------------------------------------------
    @property
    def state(self) -> EstopState:
        return self._state

    def add_listener(self, cb: Listener) -> None:
        """``cb(event)`` is called synchronously in the loop thread for every event (no queueing delay)."""
        self._listeners.append(cb)

    def subscribe(self) -> EstopSubscription:
        loop = asyncio.get_running_loop()
        sub = EstopSubscription(self, EstopEvent(EstopEventKind.SNAPSHOT, loop.time(), self._state))
        self._subs.append(sub)
        return sub

    async def open(self) -> None:
        """Open the port and wait for the first valid frame. Errors name the port."""
        self._loop = asyncio.get_running_loop()
        self._closed = False
        self._first_frame = asyncio.Event()
        self._open_port()
        try:
            await asyncio.wait_for(self._first_frame.wait(), self.config.first_frame_timeout_s)
        except (asyncio.TimeoutError, TimeoutError):
            st = self._state
            await self.close()
            raise DeviceTimeout(
                self.name, "open",
                f"no valid WSE1 frame within {self.config.first_frame_timeout_s:.3g} s "
                f"({st.frames_bad} bad frames; wrong port, baud rate {self.config.baud_rate} or device off?)") from None

    async def close(self) -> None:
        self._closed = True
        if self._reconnect_task is not None:
            self._reconnect_task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._reconnect_task
            self._reconnect_task = None
        self._close_port()
        if self._hb_handle is not None:
            self._hb_handle.cancel()
            self._hb_handle = None
        for sub in list(self._subs):
            sub.close()

    async def __aenter__(self) -> "EstopReader":
        await self.open()
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    # ---- port handling ----------------------------------------------------------------------
    def _open_port(self) -> None:
        port = self.config.port
        try:
            ser = self._serial_factory(port, baudrate=self.config.baud_rate, timeout=0, exclusive=True)
        except serial.SerialException as e:
            errno_ = getattr(e, "errno", None)
            text = str(e)
            if errno_ == 2 or "No such file" in text:
                why = (f"serial port {port} does not exist (is the e-stop device plugged in? "
                       f"check estop.port in the config)")
            elif errno_ == 13 or "Permission denied" in text:
                why = f"no permission to open serial port {port} (add the service user to the 'dialout' group)"
            elif errno_ == 11 or "Resource temporarily unavailable" in text or "lock" in text.lower():
                why = f"serial port {port} is in use by another process"
            else:
                why = f"cannot open serial port {port}: {text}"
            raise DeviceDisconnected(self.name, "open", why) from e
        except (OSError, ValueError) as e:
            raise DeviceDisconnected(self.name, "open", f"cannot open serial port {port}: {e}") from e
        self._ser = ser
        self._parser = FrameParser()
        self._state = dataclasses.replace(self._state, link_open=True, alive=False, last_seq=None)
        fd = None
        with contextlib.suppress(Exception):
            fd = ser.fileno()
        loop = self._loop
        assert loop is not None
        if isinstance(fd, int) and fd >= 0:
            self._fd = fd
            loop.add_reader(fd, self._on_readable)
        else:  # URL handlers without a descriptor: blocking reads in a thread, parsed in the loop
            self._thread_stop.clear()
            ser.timeout = 0.01
            self._thread = threading.Thread(target=self._thread_main, name=f"estop-reader-{port}", daemon=True)
            self._thread.start()

    def _close_port(self) -> None:
        if self._fd is not None and self._loop is not None:
            with contextlib.suppress(Exception):
                self._loop.remove_reader(self._fd)
        self._fd = None
        if self._thread is not None:
            self._thread_stop.set()
            self._thread.join(timeout=1.0)
            self._thread = None
        if self._ser is not None:
            with contextlib.suppress(Exception):
                self._ser.close()
            self._ser = None
        self._state = dataclasses.replace(self._state, link_open=False, alive=False)

    def _on_readable(self) -> None:
        ser = self._ser
        if ser is None:
            return
        try:
            data = ser.read(4096)
        except (serial.SerialException, OSError) as e:
            self._link_lost(str(e))
            return
        if data:
            self._on_bytes(data)

    def _thread_main(self) -> None:
        ser, loop = self._ser, self._loop
        assert ser is not None and loop is not None
        while not self._thread_stop.is_set():
            try:
                data = ser.read(256)
            except Exception as e:  # noqa: BLE001 - any failure of the link is a link loss
                if not self._thread_stop.is_set():
                    loop.call_soon_threadsafe(self._link_lost, str(e))
                return
            if data:
                loop.call_soon_threadsafe(self._on_bytes, data)

    def _link_lost(self, why: str) -> None:
        if self._ser is None:
            return
        self._close_port()
        if self._hb_handle is not None:
            self._hb_handle.cancel()
            self._hb_handle = None
        self._emit(EstopEventKind.LINK_LOST, f"{self.name}: serial link failed: {why}")
        if not self._closed and self._reconnect_task is None:
            self._reconnect_task = asyncio.get_running_loop().create_task(self._reconnect())

    async def _reconnect(self) -> None:
        """Re-open with doubling back-off; the supervisor stays latched, so reconnecting only allows an ack."""
        delay = self.config.reconnect_initial_s
        try:
            while not self._closed:
                await asyncio.sleep(delay)
                try:
                    self._open_port()
                    log.info("%s: serial link re-opened", self.name)
                    return
                except DeviceError as e:
                    log.debug("%s: re-open failed: %s", self.name, e)
                    delay = min(delay * 2.0, self.config.reconnect_max_s)
        finally:
            self._reconnect_task = None

    # ---- protocol state machine --------------------------------------------------------------
    def _on_bytes(self, data: bytes) -> None:
        for item in self._parser.feed(data):
            if isinstance(item, FrameError):
                self._bad_frame(item)
            else:
                self._good_frame(item)

    def _bad_frame(self, err: FrameError) -> None:
        loop = self._loop
        assert loop is not None
        now = loop.time()
        self._state = dataclasses.replace(self._state, frames_bad=self._state.frames_bad + 1)
        self._bad_times.append(now)
        while self._bad_times and now - self._bad_times[0] > self.config.bad_frame_window_s:
            self._bad_times.popleft()
        if len(self._bad_times) >= self.config.bad_frame_limit:
            self._bad_times.clear()
            self._emit(EstopEventKind.BAD_FRAME_BURST,
                       f"{self.config.bad_frame_limit} bad frames within {self.config.bad_frame_window_s:g} s "
                       f"(last: {err})")

    def _good_frame(self, fr: EstopFrame) -> None:
        st = self._state
        was_alive = st.alive
        lost = 0
        if not was_alive and st.last_seq is not None and fr.seq == st.last_seq:
            # the frame we last saw before the loss, again: a stuck sender coming back is not a recovery
            self._bad_frame(FrameError("sequence", f"seq {fr.seq} repeated after heartbeat loss"))
            return
        if was_alive and st.last_seq is not None:
            step = (fr.seq - st.last_seq) % SEQ_MODULO
            if step == 0 or step > SEQ_MODULO // 2:
                # repeated or backwards: a stuck or replaying sender; does not feed the heartbeat
                self._bad_frame(FrameError("sequence", f"seq {fr.seq} after {st.last_seq}"))
                return
            lost = step - 1
        old_pressed, old_enable, old_flags = st.pressed, st.enable, st.flags
        first_ever = st.frames_ok == 0 or not was_alive
        self._state = dataclasses.replace(st, alive=True, pressed=fr.pressed, enable=fr.enable, flags=fr.flags,
                                          last_seq=fr.seq, frames_ok=st.frames_ok + 1,
                                          frames_lost=st.frames_lost + lost)
        loop = self._loop
        assert loop is not None
        if self._hb_handle is not None:
            self._hb_handle.cancel()
        self._hb_handle = loop.call_at(loop.time() + self.config.heartbeat_timeout_s, self._heartbeat_timeout)
        if first_ever:
            if self._first_frame is not None and not self._first_frame.is_set():
                self._first_frame.set()
                self._emit(EstopEventKind.CONNECTED, f"{self.name}: first frame seq {fr.seq}")
            else:
                self._emit(EstopEventKind.HEARTBEAT_RESTORED, f"{self.name}: frames again from seq {fr.seq}")
            # after (re)connection report the absolute state, not just changes
            if fr.pressed:
                self._emit(EstopEventKind.PRESSED, "e-stop pressed")
            if fr.flags:
                self._emit(EstopEventKind.DEVICE_FAULT, f"device fault flags 0x{fr.flags:02X}")
            self._emit(EstopEventKind.ENABLE_CHANGED, f"enabling switch {fr.enable.name.lower()}")
            return
        if fr.pressed != old_pressed:
            self._emit(EstopEventKind.PRESSED if fr.pressed else EstopEventKind.RELEASED,
                       "e-stop pressed" if fr.pressed else "e-stop released")
        if fr.flags != old_flags:
            if fr.flags:
                self._emit(EstopEventKind.DEVICE_FAULT, f"device fault flags 0x{fr.flags:02X}")
            else:
                self._emit(EstopEventKind.DEVICE_OK, "device fault flags cleared")
        if fr.enable != old_enable:
            self._emit(EstopEventKind.ENABLE_CHANGED, f"enabling switch {fr.enable.name.lower()}")

    def _heartbeat_timeout(self) -> None:
        self._hb_handle = None
        if not self._state.alive:
            return
        self._state = dataclasses.replace(self._state, alive=False)
        self._emit(EstopEventKind.HEARTBEAT_LOST,
                   f"{self.name}: no valid frame for {self.config.heartbeat_timeout_s * 1000:.0f} ms "
                   f"(last seq {self._state.last_seq}{self._pending_note()})")

    def _pending_note(self) -> str:
        """Bytes already waiting on the port when the heartbeat timed out tell a late host (they
        arrived but were not read in time) from a late device or line (nothing arrived)."""
        if self._fd is None:
            return ""
        try:
            import fcntl
            import termios

            n = struct.unpack("i", fcntl.ioctl(self._fd, termios.FIONREAD, b"\0\0\0\0"))[0]
        except (OSError, ImportError):
            return ""
        return f"; {n} bytes waiting unread" if n else "; nothing received since"

    def _emit(self, kind: EstopEventKind, detail: str) -> None:
        loop = self._loop
        assert loop is not None
        ev = EstopEvent(kind, loop.time(), self._state, detail)
        if ev.requires_stop:
            log.warning("%s: %s: %s", self.name, kind.value, detail)
        for cb in list(self._listeners):
            try:
                cb(ev)
            except Exception:  # a broken listener must not silence the others
                log.exception("%s: listener failed on %s", self.name, kind.value)
        for sub in list(self._subs):
            sub._push(ev)

    def _unsubscribe(self, sub: EstopSubscription) -> None:
        with contextlib.suppress(ValueError):
            self._subs.remove(sub)
