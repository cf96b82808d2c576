"""MCAP recorder (one file per scan) and recovery of unfinished recordings.

An MCAP summary is written only at the end: a recording cut short by a crash, SIGKILL or power
loss is unreadable by the normal reader. Two things keep such data safe:

* the writer closes the current chunk at least every ``flush_interval_s`` (≤ 1 s) and hands it
  to the kernel (and, by default, fsyncs), so everything older than that is complete on disk;
* ``recover(broken, fixed)`` walks the file record by record (mcap's record parsers), keeps
  every complete record whose CRC checks, stops at the truncated tail, and writes a proper file
  with summary and indexes.

The writer is foxglove-sdk's (Rust) MCAP writer with its own ``foxglove.Context``, so only this
recorder's channels reach the file. The pure-Python ``mcap`` writer copies every payload four
times inside its chunk builder and reaches ~0.12× of a raw sequential write for 38 MB scanner
frames; the Rust writer 0.8-1.0× with chunk CRCs on (bench/bench_mcap.py), because writeback of
each written chunk is started at once (``writeback_every_bytes``) so the disk works while the
next chunk is produced. The chunk CRCs are computed by the Rust writer as it writes (no second
pass over the data, no copy of the payload); the data-section CRC comes at no measurable cost.

Writes never happen on the event loop: ``Recorder.write`` puts the message on a bounded queue
(by bytes and count) drained by one writer thread that serialises and writes. Data is lossless
and full resolution (chunks uncompressed by default; lz4/zstd optional; chunk CRCs on by default).
Files are created owner-only (0600, ``O_EXCL``: never overwritten) before the writer opens them.
A full disk (ENOSPC/EDQUOT) becomes ``DiskFullError`` — raised by the next ``write``/``close``
and reported to ``on_error`` — and the file stays salvageable.
"""

from __future__ import annotations

import asyncio
import atexit
import errno
import io
import itertools
import json
import logging
import multiprocessing as mp
import os
import pickle
import struct
import subprocess
import sys
import threading
import time
import secrets
import zlib
from collections import Counter, deque
from dataclasses import dataclass, field
from pathlib import Path
from multiprocessing.shared_memory import SharedMemory
from typing import Any, Callable, Literal

import numpy as np
from google.protobuf.message import Message as PbMessage
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Chunk, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import breakup_chunk
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import build_file_descriptor_set
from pydantic import Field

from woundscan.core import files
from woundscan.core.config import StrictModel
from woundscan.core.errors import DeviceError, WoundscanError
from woundscan.drivers.priority import WORKER_NICE

log = logging.getLogger(__name__)

MCAP_MAGIC = bytes([137, 77, 67, 65, 80, 48, 13, 10])
_COMPRESSION = {"none": CompressionType.NONE, "lz4": CompressionType.LZ4, "zstd": CompressionType.ZSTD}
_FILE_MODE = files.FILE_MODE


class RecorderError(DeviceError):
    """The recorder could not write (device ``recorder``, operation ``open``/``write``/``close``)."""


class DiskFullError(RecorderError):
    """The disk filled up (ENOSPC). Recording stopped; the file can be salvaged with ``recover``."""


class RecoverError(WoundscanError):
    """A recording cannot be salvaged (not an MCAP file, unreadable, output exists)."""


class RecorderConfig(StrictModel):
    """``[recorder]`` section."""

    flush_interval_s: float = Field(0.5, gt=0.0, le=1.0,
                                    description="longest a message waits in an open chunk before it is on disk")
    chunk_size_bytes: int = Field(8 * 2**20, ge=64 * 2**10, le=512 * 2**20,
                                  description="a chunk is closed early once it holds this much")
    compression: Literal["none", "lz4", "zstd"] = Field("none", description="chunk compression (all lossless)")
    queue_max_bytes: int = Field(1 * 2**30, ge=2**20, le=32 * 2**30,
                                 description="queued, not yet written payload bytes before write() refuses")
    queue_max_messages: int = Field(20_000, ge=10, le=10_000_000)
    fsync: bool = Field(True, description="fsync after each timed flush (survives power loss, not only a crash)")
    chunk_crcs: bool = Field(True, description="CRC every chunk so `recover` can tell a corrupt chunk from a good "
                                               "one (~0.1 s of CPU per 250 MB, overlapped with the disk)")
    writeback_every_bytes: int = Field(8 * 2**20, ge=0, le=512 * 2**20,
                                       description="after this many bytes, start writing them to the disk without "
                                                   "waiting (Linux sync_file_range); 0 leaves it to the kernel")
    writer_process: bool = Field(False, description="run the MCAP writer in its own process: foxglove-sdk's "
                                                    "Channel.log holds the GIL while it writes (~70-100 ms per 20 MB "
                                                    "message measured), stalling the daemon's event loop. Off by "
                                                    "default for now: with it, bench_mcap gives 0.37-0.52x raw "
                                                    "throughput (in process 0.83-0.96x), and the first CI-like run "
                                                    "with it on had e-stop heartbeat losses and a 2 s loop stall "
                                                    "not yet explained")


_SYNC_FILE_RANGE_WRITE = 2  # <linux/fs.h>: start writeback of dirty pages, wait for nothing


def _writeback_starter() -> Callable[[int], bool] | None:
    """``start(fd)``: queue the file's dirty pages for writing to the disk and return at once.

    Without it the kernel starts writeback only past ``dirty_background_ratio`` (GBs on a large
    machine) or after ``dirty_expire_centisecs``, so the disk sits idle while we write and the
    next fsync then waits for everything; started early, the disk writes while we produce the
    next chunk and an fsync waits only for what is still in flight. Returns False where the file
    cannot do it (not Linux, a pipe); raises OSError for a real I/O error (EIO, ENOSPC)."""
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.sync_file_range
    except (OSError, AttributeError):
        return None
    fn.argtypes = (ctypes.c_int, ctypes.c_int64, ctypes.c_int64, ctypes.c_uint)
    fn.restype = ctypes.c_int

    def start(fd: int) -> bool:
        # offset 0, length 0: the whole file; the kernel only visits pages tagged dirty
        if fn(fd, 0, 0, _SYNC_FILE_RANGE_WRITE) == 0:
            return True
        err = ctypes.get_errno()
        if err in (errno.EINVAL, errno.ESPIPE, errno.ENOSYS, errno.EOPNOTSUPP):
            return False
        raise OSError(err, os.strerror(err))

    return start


def _create_owner_only(path: Path) -> int:
    try:
        # O_EXCL: a recording is never overwritten; mode 0600 applies at creation, umask can only narrow it
        return os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), _FILE_MODE)
    except FileExistsError:
        raise RecorderError("recorder", "open", f"{path}: already exists (recordings are never overwritten)") \
            from None
    except OSError as e:
        raise RecorderError("recorder", "open", f"{path}: {e.strerror}") from e


class _FdStream:
    """The writer's output: every ``write`` is complete (os.write may write short), ``tell`` is
    tracked so the MCAP writer's offsets stay right, and nothing is buffered in Python — what the
    writer has written is in the kernel. Deliberately not an ``io.RawIOBase``: mcap's Writer wraps
    those in a BufferedWriter that it never flushes at ``finish``."""

    def __init__(self, fd: int) -> None:
        self.fd = fd
        self.pos = 0
        self.closed = False

    def write(self, data) -> int:
        view = memoryview(data).cast("B")
        n = len(view)
        done = 0
        while done < n:
            done += self._write_some(view[done:])
        self.pos += n
        return n

    def _write_some(self, view: memoryview) -> int:
        return os.write(self.fd, view)

    def tell(self) -> int:
        return self.pos

    def flush(self) -> None:
        pass

    def fsync(self) -> None:
        os.fsync(self.fd)

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            os.close(self.fd)


# --- the MCAP writer, in this process or in its own ---------------------------------------------
#
# foxglove-sdk's Python binding does not release the GIL in ``Channel.log`` (nor in the writer's
# flush/close): the Rust writer copies the payload into the chunk, CRCs it and writes the file with
# the GIL held. For a full-resolution scanner frame that is ~0.1 s in which the daemon's event loop
# cannot run (measured: a 2 ms sleeper overshot 64-100 ms per 20 MB message; os.write of the same
# bytes, which releases the GIL, ~3-10 ms). So by default the writer lives in a child process and
# the writer thread hands it the serialised bytes over a pipe (os.write: GIL released). Everything
# else — queueing, flush timing, fsync, writeback, error diagnosis, statistics — stays in the writer
# thread, which drives the child with the same calls it makes on an in-process writer.


class _LocalWriter:
    """foxglove's writer in this process (``writer_process = false``)."""

    def __init__(self, path: Path, options: dict[str, Any]) -> None:
        import foxglove
        from foxglove.mcap import MCAPWriteOptions

        self._foxglove = foxglove
        self._ctx = foxglove.Context()
        self._w = foxglove.open_mcap(path, allow_overwrite=True, context=self._ctx,
                                     writer_options=MCAPWriteOptions(**_foxglove_options(options)))

    def channel(self, topic: str, schema_name: str, schema_data: bytes) -> Any:
        fg = self._foxglove
        return fg.Channel(topic, schema=fg.Schema(name=schema_name, encoding=SchemaEncoding.Protobuf, data=schema_data),
                          message_encoding=MessageEncoding.Protobuf, context=self._ctx)

    def log_built(self, channel: Any, built: _Built, log_time: int) -> int:
        data = built.build().SerializeToString()
        channel.log(data, log_time=log_time)
        return len(data)

    def flush(self) -> None:
        self._w.flush()

    def sync(self) -> None:
        pass  # in process, every log call has written its bytes when it returns

    def write_metadata(self, name: str, data: dict[str, str]) -> None:
        self._w.write_metadata(name, data)

    def attach(self, **kw: Any) -> None:
        self._w.attach(**kw)

    def close(self) -> None:
        self._w.close()

    def stop(self) -> None:
        pass


def _foxglove_options(options: dict[str, Any]) -> dict[str, Any]:
    from foxglove.mcap import MCAPCompression

    comp = {"none": None, "lz4": MCAPCompression.Lz4, "zstd": MCAPCompression.Zstd}[options["compression"]]
    return {**options, "compression": comp}


class _ChildChannel:
    def __init__(self, writer: "_ProcessWriter", cid: int) -> None:
        self._writer, self._cid = writer, cid

    def log(self, data: bytes, *, log_time: int) -> None:
        self._writer.log(self._cid, data, log_time)

    def close(self) -> None:
        pass  # the child closes its channels with the writer


class _ProcessWriter:
    """foxglove's writer in a child process. ``log`` streams without waiting (a failed write is
    sticky in the child and reported by the next call that waits: flush, metadata, attachment,
    close); every other call waits for the child's answer. A foxglove error comes back as
    ``RuntimeError`` (as the in-process writer raises it); a dead child is a ``RuntimeError`` too."""

    def __init__(self, path: Path, options: dict[str, Any]) -> None:
        self._proc, self._conn = _take_writer_process()
        self._channels = 0
        # Large payloads go through shared-memory blocks, not the socket: the socket moves ~400 MB/s
        # here (chunked reads and a re-assembly copy in the child), as fast as the disk itself, so
        # it halved the recorder's throughput. Fresh blocks are slow too (the kernel zero-fills
        # each new page: ~550 MB/s), so blocks are reused: the child says "freed" as soon as it
        # has copied a payload out, and the block goes back to the pool. All are unlinked in
        # ``stop``; the resource tracker unlinks what a killed daemon leaves.
        self._free: list[SharedMemory] = []
        self._busy: dict[str, SharedMemory] = {}
        self._call("open", str(path), options)

    def _call(self, op: str, *args: Any) -> None:
        try:
            self._conn.send((op, *args))
            answer = self._recv()
        except (EOFError, OSError):
            raise RuntimeError(f"the MCAP writer process died (exit code {self._exitcode()})") from None
        if answer is not None:
            raise RuntimeError(answer)

    def _recv(self) -> Any:
        """The child's next answer; "freed" notes on the way return their blocks to the pool."""
        while True:
            m = self._conn.recv()
            if isinstance(m, tuple) and m and m[0] == "freed":
                self._free.append(self._busy.pop(m[1]))
                continue
            return m

    def _block(self, n: int) -> SharedMemory:
        """A block of at least ``n`` bytes that the child no longer reads."""
        while self._conn.poll(0):  # no call is waiting for an answer: only "freed" notes come now
            self._recv_freed()
        while self._busy and sum(b.size for b in self._busy.values()) + n > SHM_MAX_PENDING_BYTES:
            self._recv_freed()  # the child is behind: wait, so blocks never pile up in RAM
        fits = [b for b in self._free if b.size >= n]
        if fits:
            shm = min(fits, key=lambda b: b.size)
            self._free.remove(shm)
        else:
            while self._free and sum(b.size for b in self._free) + n > SHM_POOL_BYTES:
                _unlink_blocks([self._free.pop(0)])  # too small for what comes now: make room
            size = -(-n // SHM_ROUND_BYTES) * SHM_ROUND_BYTES  # room for the next, slightly larger one
            shm = SharedMemory(name=f"{SHM_PREFIX}_{os.getpid()}_{_shm_token}_{next(_shm_names)}",
                               create=True, size=size)
        self._busy[shm.name] = shm
        return shm

    def _recv_freed(self) -> None:
        m = self._conn.recv()
        if not (isinstance(m, tuple) and m and m[0] == "freed"):
            raise RuntimeError(f"the MCAP writer process answered out of turn: {m!r}")
        self._free.append(self._busy.pop(m[1]))

    def _exitcode(self) -> int | None:
        try:
            return self._proc.wait(1.0)
        except subprocess.TimeoutExpired:
            return None

    def channel(self, topic: str, schema_name: str, schema_data: bytes) -> _ChildChannel:
        self._channels += 1
        self._call("channel", self._channels, topic, schema_name, schema_data)
        return _ChildChannel(self, self._channels)

    def log(self, cid: int, data: bytes, log_time: int) -> None:
        try:
            if len(data) >= SHM_MIN_BYTES:
                shm = self._block(len(data))
                # numpy copies with the GIL released (a memoryview slice assignment would hold it)
                np.copyto(np.ndarray((len(data),), np.uint8, shm.buf), np.frombuffer(data, np.uint8))
                self._conn.send(("logshm", cid, log_time, shm.name, len(data)))
            else:
                self._conn.send(("log", cid, log_time))
                self._conn.send_bytes(data)  # os.write, GIL released
        except (EOFError, OSError):
            raise RuntimeError(f"the MCAP writer process died (exit code {self._exitcode()})") from None

    def log_built(self, channel: _ChildChannel, built: _Built, log_time: int) -> int:
        try:
            self._conn.send(("build", channel._cid, log_time, len(built.buffers)))
            self._conn.send_bytes(built.data)
            for b in built.buffers:
                self._conn.send_bytes(b.raw())  # straight from the caller's arrays: os.write, GIL released
        except OSError:
            raise RuntimeError(f"the MCAP writer process died (exit code {self._exitcode()})") from None
        return len(built.data) + sum(b.raw().nbytes for b in built.buffers)

    def flush(self) -> None:
        self._call("flush")

    def sync(self) -> None:
        """Return once the child has handed every logged message to its writer (not flushed)."""
        self._call("ping")

    def write_metadata(self, name: str, data: dict[str, str]) -> None:
        self._call("metadata", name, data)

    def attach(self, **kw: Any) -> None:
        self._call("attach", kw)

    def close(self) -> None:
        self._call("close")

    def stop(self) -> None:
        """End the child whatever state it is in (after ``close``, or after a failure)."""
        self._conn.close()  # EOF: a child still running leaves the file as it is, like a crash would
        try:
            self._proc.wait(5.0)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait(5.0)
        blocks, self._free, self._busy = [*self._free, *self._busy.values()], [], {}
        _unlink_blocks(blocks)


SHM_PREFIX = "wsmcap"  # /dev/shm/wsmcap_<daemon pid>_<token>_<n>: a recorder's blocks, at a glance
SHM_MIN_BYTES = 256 * 2**10  # smaller payloads: the socket's few syscalls are cheaper than a block
SHM_MAX_PENDING_BYTES = 256 * 2**20  # payloads the child has not copied out yet: then wait for it
SHM_POOL_BYTES = 256 * 2**20  # free blocks kept for reuse
SHM_ROUND_BYTES = 4 * 2**20  # block sizes: payloads vary a little from frame to frame
WRITER_MALLOC_KEEP_BYTES = 256 * 2**20  # the writer process's malloc reuse (as the bus's default)
_shm_names = itertools.count()
_shm_token = secrets.token_hex(3)  # a recycled pid never meets a leftover block of the same name


def _unlink_blocks(blocks: list[SharedMemory]) -> None:
    for shm in blocks:
        try:
            shm.close()
        except BufferError:  # a view of it still exported (an interrupted copy): the unlink matters
            pass
        try:
            shm.unlink()
        except FileNotFoundError:
            pass


# The child is a plain interpreter running acquisition/recording/mcap_writer_process.py (``python -m``), not
# a multiprocessing child: that one would import this module (pydantic, mcap, protobuf: ~0.9 s to
# start here), the writer needs foxglove only (~0.25 s). One is kept started ahead
# (``prepare_writer_process``) so a recording's writer is ready the moment the recording starts:
# messages older than flush_interval_s are on disk from the first one, as with the writer in the
# daemon's process.

_spare_lock = threading.Lock()
_spare: tuple[subprocess.Popen, Any] | None = None


def _launch_writer_process() -> tuple[subprocess.Popen, Any]:
    ours, theirs = mp.Pipe(duplex=True)
    try:
        proc = subprocess.Popen([sys.executable, "-m", "woundscan.acquisition.recording.mcap_writer_process", str(theirs.fileno()),
                                 str(WORKER_NICE), str(WRITER_MALLOC_KEEP_BYTES)],
                                pass_fds=(theirs.fileno(),), stdin=subprocess.DEVNULL)
    finally:
        theirs.close()
    return proc, ours


def prepare_writer_process(wait: bool = False) -> None:
    """Start the next recording's MCAP writer process now (a daemon at start-up), so that recording
    does not wait ~0.25 s for it; ``wait``: return once it is ready. Idempotent; each recording
    prepares the next one's as it ends."""
    global _spare
    with _spare_lock:
        if _spare is None or _spare[0].poll() is not None:
            _spare = _launch_writer_process()
        if wait:
            try:
                _spare[1].send(("ping",))
                _spare[1].recv()
            except (EOFError, OSError) as e:
                raise RecorderError("recorder", "open", f"the MCAP writer process did not start: {e}") from e


def _take_writer_process() -> tuple[subprocess.Popen, Any]:
    global _spare
    with _spare_lock:
        got, _spare = _spare, None
        if got is None or got[0].poll() is not None:
            got = _launch_writer_process()
    return got


@atexit.register
def _drop_spare() -> None:
    global _spare
    with _spare_lock:
        got, _spare = _spare, None
    if got is not None:
        got[1].close()  # EOF: it exits
        try:
            got[0].wait(2.0)
        except subprocess.TimeoutExpired:
            got[0].kill()


@dataclass
class _Built:
    """``write_built``'s message: the pickled (build, args, kwargs) and its out-of-band buffers."""

    data: bytes
    buffers: list[pickle.PickleBuffer]

    def build(self) -> PbMessage:
        fn, args, kwargs = pickle.loads(self.data, buffers=self.buffers)
        return fn(*args, **kwargs)


@dataclass
class _Item:
    kind: Literal["msg", "meta", "attach", "close"]
    topic: str = ""
    payload: Any = None
    log_time_ns: int = 0
    size: int = 0


class Recorder:
    """``Recorder(path)``; ``start()``; ``write(topic, msg)`` from the loop; ``await close()``.

    Topics are MCAP channel names (e.g. ``/scanner/cloud``); each topic is bound to the protobuf
    type of its first message, whose schema is registered under its full name
    (``foxglove.PointCloud`` …) so Foxglove renders it. Do not modify a message after ``write``:
    it is serialised later on the writer thread. ``write`` is thread-safe and O(1) (queue
    accounting uses a per-topic size estimate; only a topic's first message is sized exactly).
    For full-resolution frames, build and serialise them in a worker thread and pass the bytes to
    ``write_serialized``: building a 3.2 Mpoint PointCloud alone takes 0.2–0.4 s.
    """

    def __init__(self, path: str | Path, config: RecorderConfig | None = None, *, profile: str = "",
                 on_error: Callable[[RecorderError], None] | None = None) -> None:
        self.path = Path(path)
        self.config = config or RecorderConfig()
        self.profile = profile
        self._on_error = on_error
        self._loop: asyncio.AbstractEventLoop | None = None
        self._cv = threading.Condition()
        self._queue: deque[_Item] = deque()
        self._queued_bytes = 0
        self._topic_types: dict[str, str] = {}
        self._size_estimate: dict[str, int] = {}
        self._error: RecorderError | None = None
        self._closing = False
        self._thread: threading.Thread | None = None
        self._fd: int | None = None
        self._space_waiters: list[tuple[asyncio.AbstractEventLoop, asyncio.Future]] = []
        # statistics (written by the writer thread; plain reads are fine for monitoring)
        self._counts: Counter[str] = Counter()
        self._flushed_counts: Counter[str] = Counter()
        self._dropped: Counter[str] = Counter()
        self.chunks_flushed = 0
        self.finished = False

    # lifecycle ----------------------------------------------------------------------------
    def start(self) -> "Recorder":
        """Create the file (0600, never overwriting) and start the writer thread."""
        if self._thread is not None:
            raise RecorderError("recorder", "open", f"{self.path}: already started")
        try:
            self._loop = asyncio.get_running_loop()
        except RuntimeError:
            self._loop = None
        # our fd fixes owner-only mode at creation (the writer then reopens the same, still empty,
        # file); it stays open for fsync and for diagnosing write errors
        self._fd = _create_owner_only(self.path)
        # the writer (and its header write) lives on the writer thread: a stalled disk can't block the loop
        self._thread = threading.Thread(target=self._run, name="woundscan-recorder", daemon=True)
        self._thread.start()
        return self

    def close_sync(self, timeout_s: float = 60.0) -> None:
        """Write everything queued, the summary and footer; then close. Raises the writer's error, if any."""
        if self._thread is None:
            return
        with self._cv:
            if not self._closing:
                self._closing = True
                self._queue.append(_Item("close"))
                self._cv.notify_all()
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            raise RecorderError("recorder", "close", f"{self.path}: writer did not finish within {timeout_s:.3g} s")
        if self._error is not None:
            raise self._error

    async def close(self, timeout_s: float = 60.0) -> None:
        await asyncio.to_thread(self.close_sync, timeout_s)

    async def __aenter__(self) -> "Recorder":
        return self.start()

    async def __aexit__(self, *exc) -> None:
        await self.close()

    # enqueueing (any thread; never blocks on disk) ----------------------------------------
    def _check_open(self) -> None:
        if self._error is not None:
            raise self._error
        if self._thread is None:
            raise RecorderError("recorder", "write", f"{self.path}: not started")
        if self._closing:
            raise RecorderError("recorder", "write", f"{self.path}: already closed")

    def _enqueue(self, item: _Item) -> bool:
        with self._cv:
            self._check_open()
            if (self._queued_bytes + item.size > self.config.queue_max_bytes
                    or len(self._queue) >= self.config.queue_max_messages) and self._queue:
                return False
            self._queue.append(item)
            self._queued_bytes += item.size
            self._cv.notify_all()
        return True

    def write(self, topic: str, msg: PbMessage, *, log_time_ns: int | None = None) -> bool:
        """Queue one protobuf message. Returns False (and counts a drop) when the queue is full.

        ``log_time_ns`` (the MCAP log and publish time) defaults to now; the capture time is the
        message's own ``timestamp`` field.
        """
        ok = self._offer(topic, msg, log_time_ns)
        if not ok:
            self._dropped[topic] += 1
        return ok

    def _offer(self, topic: str, msg: PbMessage, log_time_ns: int | None) -> bool:
        if not isinstance(msg, PbMessage):
            raise TypeError(f"Recorder.write: {topic}: expected a protobuf message, got {type(msg).__name__}")
        name = msg.DESCRIPTOR.full_name
        bound = self._topic_types.setdefault(topic, name)
        if bound != name:
            raise RecorderError("recorder", "write", f"topic {topic!r} carries {bound}, cannot write a {name}")
        now = time.time_ns() if log_time_ns is None else int(log_time_ns)
        # queue accounting uses a per-topic size estimate (exact for the first message, then kept
        # current by the writer thread from what it serialised): with upb, ByteSize() on every
        # message would cost ~1.3 ms per MB here, on the caller's (event loop's) thread
        est = self._size_estimate.get(topic)
        if est is None:
            est = self._size_estimate[topic] = msg.ByteSize()
        return self._enqueue(_Item("msg", topic, msg, now, est))

    def write_serialized(self, topic: str, message_type: type[PbMessage], data: bytes, *,
                         log_time_ns: int | None = None) -> bool:
        """Queue an already serialised message of ``message_type`` (e.g. ``PointCloud``).

        For full-resolution frames: serialise in the worker thread that built the message and
        pass the bytes here, which saves the two 38 MB copies ``write`` costs (``ByteSize`` now,
        ``SerializeToString`` on the writer thread).
        """
        if not (isinstance(message_type, type) and issubclass(message_type, PbMessage)):
            raise TypeError(f"Recorder.write_serialized: {topic}: message_type must be a protobuf message class")
        if not isinstance(data, (bytes, bytearray, memoryview)):
            raise TypeError(f"Recorder.write_serialized: {topic}: data must be bytes, got {type(data).__name__}")
        data = bytes(data) if not isinstance(data, bytes) else data
        name = message_type.DESCRIPTOR.full_name
        bound = self._topic_types.setdefault(topic, name)
        if bound != name:
            raise RecorderError("recorder", "write", f"topic {topic!r} carries {bound}, cannot write a {name}")
        now = time.time_ns() if log_time_ns is None else int(log_time_ns)
        ok = self._enqueue(_Item("msg", topic, (message_type, data), now, len(data)))
        if not ok:
            self._dropped[topic] += 1
        return ok

    def write_built(self, topic: str, message_type: type[PbMessage], build: Callable[..., PbMessage], *args: Any,
                    log_time_ns: int | None = None, **kwargs: Any) -> bool:
        """Queue the message ``build(*args, **kwargs)`` returns, built and serialised by the writer
        (in its own process by default), not by the caller.

        For full-resolution frames: building a 3 Mpoint ``PointCloud`` and serialising it copies
        tens of MB with the GIL held, whichever thread does it. Here the arguments are pickled with
        their arrays' buffers out of band (not copied) and those buffers go to the writer process by
        ``os.write``, which releases the GIL. ``build`` must be importable (module level) and
        deterministic; as with ``write``, do not modify the arrays afterwards.
        """
        if not (isinstance(message_type, type) and issubclass(message_type, PbMessage)):
            raise TypeError(f"Recorder.write_built: {topic}: message_type must be a protobuf message class")
        name = message_type.DESCRIPTOR.full_name
        bound = self._topic_types.setdefault(topic, name)
        if bound != name:
            raise RecorderError("recorder", "write", f"topic {topic!r} carries {bound}, cannot write a {name}")
        bufs: list[pickle.PickleBuffer] = []
        data = pickle.dumps((build, args, kwargs), protocol=5, buffer_callback=bufs.append)
        size = len(data) + sum(b.raw().nbytes for b in bufs)
        now = time.time_ns() if log_time_ns is None else int(log_time_ns)
        ok = self._enqueue(_Item("msg", topic, (message_type, _Built(data, bufs)), now, size))
        if not ok:
            self._dropped[topic] += 1
        return ok

    async def write_wait(self, topic: str, msg: PbMessage, *, timeout_s: float = 10.0,
                         log_time_ns: int | None = None) -> None:
        """Like ``write`` but waits (without blocking the loop) for queue space, for data that must not drop."""
        deadline = time.monotonic() + timeout_s
        loop = asyncio.get_running_loop()
        while True:
            fut = loop.create_future()
            with self._cv:
                self._space_waiters.append((loop, fut))
            if self._offer(topic, msg, log_time_ns):
                return
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                self._dropped[topic] += 1
                raise RecorderError("recorder", "write", f"{topic}: queue still full after {timeout_s:.3g} s "
                                                         "(disk too slow?)")
            try:
                await asyncio.wait_for(fut, remaining)
            except (asyncio.TimeoutError, TimeoutError):
                pass

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """A named string map in the file (``mcap`` metadata record)."""
        clean = {str(k): str(v) for k, v in data.items()}
        size = sum(len(k) + len(v) for k, v in clean.items())
        if not self._enqueue(_Item("meta", name, clean, size=size)):
            raise RecorderError("recorder", "write", f"metadata {name!r}: queue full")

    def add_attachment(self, name: str, media_type: str, data: bytes, *, log_time_ns: int | None = None) -> None:
        """A file attached to the recording (e.g. ``calibration.json``)."""
        t = time.time_ns() if log_time_ns is None else int(log_time_ns)
        if not self._enqueue(_Item("attach", name, (media_type, bytes(data)), t, len(data))):
            raise RecorderError("recorder", "write", f"attachment {name!r}: queue full")

    def add_calibration(self, calibration: Any, name: str = "calibration.json") -> None:
        """Attach a ``woundscan.core.types.Calibration`` as JSON (metres, 4×4 ``T_a_b``, pinhole intrinsics)."""
        self.add_attachment(name, "application/json", json.dumps(calibration.to_dict(), indent=1).encode())

    # statistics ---------------------------------------------------------------------------
    def counts(self) -> dict[str, int]:
        """Messages written to the file per topic (in the file or its open chunk)."""
        return dict(self._counts)

    def flushed_counts(self) -> dict[str, int]:
        """Messages known to be in closed, flushed chunks (what a crash right now would keep)."""
        return dict(self._flushed_counts)

    def dropped(self) -> dict[str, int]:
        return {k: v for k, v in self._dropped.items() if v}

    @property
    def error(self) -> RecorderError | None:
        return self._error

    def queued_bytes(self) -> int:
        return self._queued_bytes

    @property
    def bytes_written(self) -> int:
        """Bytes of the file on disk so far."""
        try:
            return os.fstat(self._fd).st_size if self._fd is not None else self.path.stat().st_size
        except OSError:
            return 0

    # the writer thread --------------------------------------------------------------------
    def _translate(self, e: OSError, operation: str) -> RecorderError:
        if e.errno in (errno.ENOSPC, errno.EDQUOT):
            return DiskFullError("recorder", operation, f"{self.path}: disk full ({e.strerror}) after "
                                                        f"{self.bytes_written} bytes; salvage it with "
                                                        "`woundscan recover`")
        return RecorderError("recorder", operation, f"{self.path}: {e.strerror or e}")

    def _diagnose(self, e: Exception, operation: str) -> RecorderError:
        """The Rust writer reports I/O failures without their errno; ask the file system why:
        reserving 1 MiB past the end fails with ENOSPC/EDQUOT exactly when the disk is full."""
        assert self._fd is not None
        try:
            size = os.fstat(self._fd).st_size
            os.posix_fallocate(self._fd, size, 1 << 20)
        except OSError as probe:
            if probe.errno in (errno.ENOSPC, errno.EDQUOT):
                return self._translate(probe, operation)
        else:
            os.ftruncate(self._fd, size)
        return RecorderError("recorder", operation, f"{self.path}: {e}")

    def _log(self, channel: Any, data: bytes, log_time_ns: int) -> None:
        channel.log(data, log_time=log_time_ns)

    def _run(self) -> None:
        assert self._fd is not None
        fd = self._fd
        channels: dict[str, Any] = {}
        pending: Counter[str] = Counter()  # in the open chunk
        first_unflushed: float | None = None
        writer = process = None
        operation = "open"
        start_writeback = _writeback_starter() if self.config.writeback_every_bytes else None
        not_started = 0  # bytes handed to the writer since writeback was last started

        def wrote(n: int) -> None:
            nonlocal not_started, start_writeback
            not_started += n
            if start_writeback is not None and not_started >= self.config.writeback_every_bytes:
                not_started = 0
                writer.sync()  # a writer process writes behind us: the bytes must be in the file first
                if not start_writeback(fd):
                    start_writeback = None

        def flush() -> None:
            nonlocal first_unflushed
            writer.flush()  # closes the open chunk and writes it out
            if self.config.fsync:
                os.fsync(fd)
            self.chunks_flushed += 1
            self._flushed_counts.update(pending)
            pending.clear()
            first_unflushed = None

        try:
            options = dict(compression=self.config.compression, chunk_size=self.config.chunk_size_bytes,
                           profile=self.profile or None, calculate_chunk_crcs=self.config.chunk_crcs,
                           compression_threads=0)
            backend = _ProcessWriter if self.config.writer_process else _LocalWriter
            writer = process = backend(self.path, options)
            writer.flush()  # header on disk now: even an instant crash leaves a valid MCAP start
            operation = "write"
            while True:
                with self._cv:
                    while not self._queue:
                        timeout = None if first_unflushed is None else \
                            first_unflushed + self.config.flush_interval_s - time.monotonic()
                        if timeout is not None and timeout <= 0:
                            break
                        self._cv.wait(timeout)
                    item = self._queue.popleft() if self._queue else None
                    if item is not None:
                        self._queued_bytes -= item.size
                    waiters, self._space_waiters = self._space_waiters, []
                for loop, fut in waiters:
                    try:
                        loop.call_soon_threadsafe(lambda f=fut: f.done() or f.set_result(None))
                    except RuntimeError:
                        pass
                if item is None:  # flush deadline reached while idle
                    flush()
                    continue
                if item.kind == "close":
                    operation = "close"
                    for ch in channels.values():
                        ch.close()
                    w, writer = writer, None
                    w.close()  # summary, indexes, footer
                    if self.config.fsync:
                        os.fsync(fd)
                    self._flushed_counts.update(pending)
                    pending.clear()
                    self.finished = True
                    return
                if item.kind == "msg":
                    if isinstance(item.payload, tuple):  # write_serialized, write_built
                        cls, data = item.payload
                    else:
                        cls, data = type(item.payload), None
                    ch = channels.get(item.topic)
                    if ch is None:
                        ch = writer.channel(item.topic, cls.DESCRIPTOR.full_name,
                                            build_file_descriptor_set(cls).SerializeToString())
                        channels[item.topic] = ch
                    if isinstance(data, _Built):
                        wrote(writer.log_built(ch, data, item.log_time_ns))
                        data = None
                    else:
                        if data is None:
                            data = item.payload.SerializeToString()
                            prev = self._size_estimate.get(item.topic, len(data))
                            # track size changes quickly upwards (memory safety), slowly downwards
                            self._size_estimate[item.topic] = max(len(data), int(0.8 * prev + 0.2 * len(data)))
                        self._log(ch, data, item.log_time_ns)
                        wrote(len(data))
                    self._counts[item.topic] += 1
                    pending[item.topic] += 1
                    if first_unflushed is None:
                        first_unflushed = time.monotonic()
                elif item.kind == "meta":
                    writer.write_metadata(item.topic, item.payload)
                elif item.kind == "attach":
                    media_type, data = item.payload
                    writer.attach(log_time=item.log_time_ns, create_time=item.log_time_ns, name=item.topic,
                                  media_type=media_type, data=data)
                    wrote(len(data))
                if first_unflushed is not None and \
                        time.monotonic() - first_unflushed >= self.config.flush_interval_s:
                    flush()
        except OSError as e:  # our own fsync
            self._fail(self._translate(e, operation))
        except RuntimeError as e:  # FoxgloveError: the writer could not write
            self._fail(self._diagnose(e, operation))
        except Exception as e:  # a bug must still stop the recording visibly, not silently
            log.exception("recorder: writer thread failed")
            self._fail(RecorderError("recorder", operation, f"{self.path}: {type(e).__name__}: {e}"))
        finally:
            if writer is not None:
                try:
                    writer.close()
                except Exception:  # already failed; the file is left for `recover`
                    pass
            for ch in channels.values():
                try:
                    ch.close()
                except Exception:
                    pass
            if process is not None:
                process.stop()
                # the next recording's writer: started now, not while this recording's scan ran
                prepare_writer_process()
            try:
                os.close(fd)
            except OSError:
                pass
            self._fd = None

    def _fail(self, err: RecorderError) -> None:
        with self._cv:
            self._error = err
            dropped = [i for i in self._queue if i.kind == "msg"]
            for i in dropped:
                self._dropped[i.topic] += 1
            self._queue.clear()
            self._queued_bytes = 0
            waiters, self._space_waiters = self._space_waiters, []
        log.error("recorder: %s", err)
        for loop, fut in waiters:
            try:
                loop.call_soon_threadsafe(lambda f=fut: f.done() or f.set_result(None))
            except RuntimeError:
                pass
        if self._on_error is not None:
            if self._loop is not None:
                try:
                    self._loop.call_soon_threadsafe(self._on_error, err)
                    return
                except RuntimeError:
                    pass
            self._on_error(err)


# --- recovery -------------------------------------------------------------------------------

@dataclass
class RecoverReport:
    source: str
    output: str
    complete: bool  # the source had its footer: it was finished properly
    messages: int = 0
    per_topic: dict[str, int] = field(default_factory=dict)
    chunks: int = 0
    chunks_corrupt: int = 0
    attachments: int = 0
    metadata: int = 0
    orphan_messages: int = 0  # messages whose channel record was lost with a corrupt chunk
    bytes_read: int = 0
    truncated_tail_bytes: int = 0  # bytes after the last complete record
    message_start_time_ns: int = 0
    message_end_time_ns: int = 0
    notes: list[str] = field(default_factory=list)

    def summary(self) -> str:
        span = (self.message_end_time_ns - self.message_start_time_ns) / 1e9 if self.messages else 0.0
        lines = [f"recovered {self.messages} messages on {len(self.per_topic)} topics "
                 f"({span:.3f} s of data), {self.attachments} attachments, {self.metadata} metadata records",
                 f"source {self.source}: {'finished properly' if self.complete else 'unfinished'}, "
                 f"{self.chunks} chunks read, {self.chunks_corrupt} corrupt, "
                 f"{self.truncated_tail_bytes} bytes of truncated tail dropped",
                 f"wrote {self.output}"]
        lines += [f"  {t}: {n}" for t, n in sorted(self.per_topic.items())]
        lines += [f"note: {n}" for n in self.notes]
        return "\n".join(lines)


_OPCODE_MAX = 0x7F  # records above this are reserved/user; a larger opcode in the data section is garbage


def _iter_complete_records(f, size: int, report: RecoverReport):
    """Yield (opcode, body) for every complete record; stop at the first incomplete/garbled one."""
    pos = len(MCAP_MAGIC)
    while True:
        head = f.read(9)
        if len(head) < 9:
            report.truncated_tail_bytes = size - pos
            return
        opcode, length = struct.unpack("<BQ", head)
        if opcode == 0 or opcode > _OPCODE_MAX or length > size - pos - 9:
            report.truncated_tail_bytes = size - pos
            if length <= size - pos - 9:
                report.notes.append(f"unknown record opcode {opcode:#x} at byte {pos}: stopped there")
            return
        body = f.read(length)
        if len(body) < length:
            report.truncated_tail_bytes = size - pos
            return
        pos += 9 + length
        report.bytes_read = pos
        yield opcode, body
        if opcode == Opcode.FOOTER:
            return


def recover(broken: str | Path, fixed: str | Path, *, compression: Literal["none", "lz4", "zstd"] | None = None
            ) -> RecoverReport:
    """Salvage every complete message, attachment and metadata record of ``broken`` into a new,
    properly finished MCAP ``fixed`` (created 0600; never overwritten). Works on finished files too."""
    src, dst = Path(broken), Path(fixed)
    if src.resolve() == dst.resolve():
        raise RecoverError(f"{dst}: output must differ from the input")
    try:
        size = src.stat().st_size
        f = open(src, "rb")
    except OSError as e:
        raise RecoverError(f"{src}: cannot read: {e.strerror}") from e
    report = RecoverReport(source=str(src), output=str(dst), complete=False)
    with f:
        if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            raise RecoverError(f"{src}: not an MCAP file (bad magic)")
        try:
            fd = os.open(dst, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), _FILE_MODE)
        except FileExistsError:
            raise RecoverError(f"{dst}: already exists") from None
        except OSError as e:
            raise RecoverError(f"{dst}: cannot create: {e.strerror}") from e
        out = _FdStream(fd)
        try:
            _recover_into(f, size, out, report, compression)
        except OSError as e:
            out.close()
            raise RecoverError(f"{dst}: write failed: {e.strerror}") from e
        except BaseException:
            out.close()
            raise
        out.close()
    if report.messages == 0 and report.attachments == 0 and report.metadata == 0:
        report.notes.append("nothing was salvageable")
    return report


def _recover_into(f, size: int, out: _FdStream, report: RecoverReport, compression: str | None) -> None:
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    new_schema: dict[int, int] = {}
    new_channel: dict[int, int] = {}
    per_topic: Counter[str] = Counter()
    writer: Writer | None = None
    header_profile = ""

    def get_writer(chunk_compression: str = "") -> Writer:
        nonlocal writer
        if writer is None:
            comp = compression or {"lz4": "lz4", "zstd": "zstd"}.get(chunk_compression, "none")
            writer = Writer(out, compression=_COMPRESSION[comp])
            writer.start(profile=header_profile, library="woundscan-recover")
        return writer

    def on_message(m: Message) -> None:
        ch = channels.get(m.channel_id)
        if ch is None:
            report.orphan_messages += 1
            return
        w = get_writer()
        if m.channel_id not in new_channel:
            sid = 0
            if ch.schema_id:
                sc = schemas.get(ch.schema_id)
                if sc is None:
                    report.orphan_messages += 1
                    return
                if ch.schema_id not in new_schema:
                    new_schema[ch.schema_id] = w.register_schema(sc.name, sc.encoding, sc.data)
                sid = new_schema[ch.schema_id]
            new_channel[m.channel_id] = w.register_channel(ch.topic, ch.message_encoding, sid, dict(ch.metadata))
        w.add_message(new_channel[m.channel_id], m.log_time, m.data, m.publish_time, m.sequence)
        if report.messages == 0:
            report.message_start_time_ns = report.message_end_time_ns = m.log_time
        report.message_start_time_ns = min(report.message_start_time_ns, m.log_time)
        report.message_end_time_ns = max(report.message_end_time_ns, m.log_time)
        report.messages += 1
        per_topic[ch.topic] += 1

    def on_record(rec) -> None:
        if isinstance(rec, Schema):
            schemas[rec.id] = rec
        elif isinstance(rec, Channel):
            channels[rec.id] = rec
        elif isinstance(rec, Message):
            on_message(rec)

    for opcode, body in _iter_complete_records(f, size, report):
        stream = ReadDataStream(io.BytesIO(body))
        try:
            if opcode == Opcode.HEADER:
                header_profile = Header.read(stream).profile
            elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
                on_record(Schema.read(stream) if opcode == Opcode.SCHEMA else Channel.read(stream))
            elif opcode == Opcode.MESSAGE:
                on_record(Message.read(stream, len(body)))
            elif opcode == Opcode.CHUNK:
                report.chunks += 1
                chunk = Chunk.read(stream)
                if chunk.compression == "" and len(chunk.data) != chunk.uncompressed_size:
                    raise McapError("chunk size mismatch")
                records = breakup_chunk(chunk, validate_crc=True)
                get_writer(chunk.compression)
                for rec in records:
                    on_record(rec)
            elif opcode == Opcode.ATTACHMENT:
                crc = struct.unpack("<I", body[-4:])[0]
                if crc and zlib.crc32(body[:-4]) != crc:
                    report.notes.append("an attachment failed its CRC and was dropped")
                    continue
                a = Attachment.read(stream)
                get_writer().add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
                report.attachments += 1
            elif opcode == Opcode.METADATA:
                md = Metadata.read(stream)
                get_writer().add_metadata(md.name, dict(md.metadata))
                report.metadata += 1
            elif opcode == Opcode.FOOTER:
                Footer.read(stream)
                report.complete = True
            # indexes, statistics, summary offsets, data end: rebuilt by the writer
        except OSError:
            raise  # writing the output failed: not a property of the input
        except Exception as e:  # corrupt input raises whatever its parser/decompressor raises
            if opcode == Opcode.CHUNK:
                report.chunks_corrupt += 1
                report.notes.append(f"chunk {report.chunks} is corrupt ({type(e).__name__}: {e}); skipped")
            else:
                report.notes.append(f"record with opcode {opcode:#x} is corrupt ({type(e).__name__}); skipped")
    if report.orphan_messages:
        report.notes.append(f"{report.orphan_messages} messages lost their channel or schema record")
    get_writer().finish()
    report.per_topic = dict(per_topic)
