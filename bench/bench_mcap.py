"""MCAP recorder write throughput vs a raw sequential write of the same bytes to the same disk.

Payload: full-resolution PhoXi frames as ``foxglove.PointCloud`` (2064×1544 points, xyz float32
≈ 38 MB each) plus one 1280×720 RGB image and one depth image per frame, like a scan's views.
Baseline: the same serialised payloads written with ``os.write`` to a file in the same directory,
fsynced once at the end. Recorder: ``Recorder.write_serialized`` for every message (the same
bytes), timed from ``start`` until ``close`` returned (summary written, fsynced). Also shown:
``Recorder.write`` with protobuf objects (it serialises on its writer thread), the pure-Python
``mcap`` writer on the same bytes, and, for reference, the raw write with the same early
writeback the recorder starts (``sync_file_range`` after every message): the recorder's ratio to
that one is its cost with the disk's idle time taken out of the baseline. Last, ``Recorder.write``
once more after ``woundscan.acquisition.transport.bus.keep_freed_memory`` (process-wide; the daemon's ``Bus`` applies it
before the recorder's thread starts), i.e. the daemon's own recording path. Target ≥ 0.8.

    .venv/bin/python -m bench.bench_mcap [--frames 6] [--dir /tmp] [--rounds 2] [--compression none]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def _payloads(n_frames: int):
    from woundscan.acquisition.transport import schemas
    rng = np.random.default_rng(0)
    h, w = 1544, 2064
    msgs = []
    for i in range(n_frames):
        pts = rng.normal(0.0, 0.1, (h * w, 3)).astype(np.float32)
        pts[:, 2] += 0.65
        msgs.append(("/scanner/cloud", schemas.points_to_pointcloud(pts, timestamp=1000.0 + i, frame_id="scanner")))
        rgb = rng.integers(0, 256, (720, 1280, 3), dtype=np.uint8)
        msgs.append(("/camera/color", schemas.rgb_to_raw_image(rgb, timestamp=1000.0 + i)))
        depth = rng.integers(0, 1500, (270, 480), dtype=np.uint16)
        msgs.append(("/camera/depth", schemas.depth_to_raw_image(depth, timestamp=1000.0 + i)))
    return msgs


def _raw(dirpath: Path, blobs: list[bytes], writeback: bool = False) -> float:
    """Sequential os.write of ``blobs`` and one fsync; ``writeback``: start writeback after each blob
    as the recorder does (``sync_file_range``), so the disk's idle time is out of the baseline."""
    from woundscan.acquisition.recording.recorder import _writeback_starter

    start = _writeback_starter() if writeback else None
    path = dirpath / "raw.bin"
    t0 = time.perf_counter()
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        for b in blobs:
            view = memoryview(b)
            while view:
                view = view[os.write(fd, view):]
            if start is not None:
                start(fd)
        os.fsync(fd)
    finally:
        os.close(fd)
    dt = time.perf_counter() - t0
    path.unlink()
    return dt


def _mcap(dirpath: Path, msgs, blobs, compression: str, fsync: bool, serialized: bool, crcs: bool = True,
          writer_process: bool = True) -> tuple[float, int]:
    from woundscan.acquisition.recording.recorder import Recorder, RecorderConfig

    path = dirpath / "rec.mcap"
    rec = Recorder(path, RecorderConfig(compression=compression, fsync=fsync, queue_max_bytes=8 * 2**30,
                                        chunk_crcs=crcs, writer_process=writer_process))
    t0 = time.perf_counter()
    rec.start()
    for (topic, m), b in zip(msgs, blobs):
        ok = rec.write_serialized(topic, type(m), b) if serialized else rec.write(topic, m)
        if not ok:
            raise RuntimeError("recorder queue overflowed during the benchmark")
    rec.close_sync()
    dt = time.perf_counter() - t0
    size = path.stat().st_size
    path.unlink()
    return dt, size


def _python_mcap(dirpath: Path, topics_blobs) -> float:
    """Reference: the pure-Python mcap writer on the same serialised bytes (why the recorder uses
    foxglove-sdk's Rust writer)."""
    from mcap.writer import CompressionType, Writer
    from mcap_protobuf.schema import build_file_descriptor_set

    from woundscan.acquisition.recording.recorder import _FdStream

    path = dirpath / "py.mcap"
    t0 = time.perf_counter()
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    out = _FdStream(fd)
    w = Writer(out, chunk_size=8 * 2**20, compression=CompressionType.NONE)
    w.start()
    channels: dict[str, int] = {}
    for topic, cls, blob in topics_blobs:
        if topic not in channels:
            sid = w.register_schema(cls.DESCRIPTOR.full_name, "protobuf",
                                    build_file_descriptor_set(cls).SerializeToString())
            channels[topic] = w.register_channel(topic, "protobuf", sid)
        w.add_message(channels[topic], time.time_ns(), blob, time.time_ns())
    w.finish()
    os.fsync(fd)
    out.close()
    dt = time.perf_counter() - t0
    path.unlink()
    return dt


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="bench_mcap", description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=6)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--dir", default=None, help="directory on the disk to test (default: the system temp dir)")
    ap.add_argument("--compression", choices=("none", "lz4", "zstd"), default="none")
    args = ap.parse_args(argv)

    msgs = _payloads(args.frames)
    blobs = [m.SerializeToString() for _, m in msgs]
    total = sum(len(b) for b in blobs)
    print(f"payload: {len(msgs)} messages, {total / 1e6:.1f} MB ({args.frames} full-resolution frames)")
    with tempfile.TemporaryDirectory(dir=args.dir) as d:
        dirpath = Path(d)
        best = {k: float("inf") for k in ("raw", "mcap", "mcap_nofsync", "mcap_nocrc", "mcap_objects", "python_mcap",
                                          "raw_wb", "mcap_inproc")}
        tb = [(t, type(m), b) for (t, m), b in zip(msgs, blobs)]
        size = 0
        for r in range(args.rounds):  # alternate so page-cache / writeback state affects both alike
            best["raw"] = min(best["raw"], _raw(dirpath, blobs))
            dt, size = _mcap(dirpath, msgs, blobs, args.compression, fsync=True, serialized=True)
            best["mcap"] = min(best["mcap"], dt)
            dt, _ = _mcap(dirpath, msgs, blobs, args.compression, fsync=False, serialized=True)
            best["mcap_nofsync"] = min(best["mcap_nofsync"], dt)
            dt, _ = _mcap(dirpath, msgs, blobs, args.compression, fsync=True, serialized=True, writer_process=False)
            best["mcap_inproc"] = min(best["mcap_inproc"], dt)
            dt, _ = _mcap(dirpath, msgs, blobs, args.compression, fsync=True, serialized=True, crcs=False)
            best["mcap_nocrc"] = min(best["mcap_nocrc"], dt)
            dt, _ = _mcap(dirpath, msgs, blobs, args.compression, fsync=True, serialized=False)
            best["mcap_objects"] = min(best["mcap_objects"], dt)
            best["python_mcap"] = min(best["python_mcap"], _python_mcap(dirpath, tb))
            best["raw_wb"] = min(best["raw_wb"], _raw(dirpath, blobs, writeback=True))
        # last: process-wide and irreversible. The daemon's Bus does this before the recorder's
        # writer thread exists, so this is the daemon's write() path
        from woundscan.acquisition.transport.bus import BusConfig, keep_freed_memory

        keep_freed_memory(BusConfig().malloc_keep_bytes)
        best["mcap_objects_tuned"] = float("inf")
        for r in range(args.rounds):
            dt, _ = _mcap(dirpath, msgs, blobs, args.compression, fsync=True, serialized=False)
            best["mcap_objects_tuned"] = min(best["mcap_objects_tuned"], dt)
    raw_mb_s = total / best["raw"] / 1e6
    names = {"raw": "raw os.write", "mcap": "Recorder (bytes)", "mcap_nofsync": "Recorder (bytes, no fsync)",
             "mcap_inproc": "Recorder (bytes, writer in-process)",
             "mcap_nocrc": "Recorder (bytes, no CRCs)", "mcap_objects": "Recorder (objects)", "python_mcap": "python mcap (bytes)",
             "raw_wb": "raw os.write + writeback", "mcap_objects_tuned": "Recorder (objects, daemon)"}
    for k in names:
        print(f"{names[k]:>35}: {best[k]:.3f} s  {total / best[k] / 1e6:8.1f} MB/s  "
              f"({best['raw'] / best[k]:.2f}x raw)")
    ratio = best["raw"] / best["mcap"]
    print(f"mcap file size {size / 1e6:.1f} MB (overhead {100 * (size / total - 1):.2f} %, compression "
          f"{args.compression})")
    print(f"ratio Recorder(write_serialized)/raw throughput = {ratio:.2f} (target >= 0.8; raw {raw_mb_s:.0f} MB/s; "
          f"chunk CRCs on; write() with protobuf objects also serialises on the writer thread: "
          f"{best['raw'] / best['mcap_objects']:.2f}x)")
    print(f"ratio Recorder(write_serialized)/raw with the same early writeback = {best['raw_wb'] / best['mcap']:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
