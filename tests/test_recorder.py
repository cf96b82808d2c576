"""MCAP recorder: owner-only files, timed chunk flushes, off-loop writes, ENOSPC, SIGKILL + recover."""

from __future__ import annotations

import asyncio
import contextlib
import glob
import os
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from woundscan.acquisition.transport import schemas
from woundscan.acquisition.cli import main as cli_main
from woundscan.acquisition.recording.recorder import (DiskFullError, Recorder, RecorderConfig, RecorderError, RecoverError,
                                  prepare_writer_process, recover)
from woundscan.core.types import default_calibration

REPO = Path(__file__).resolve().parents[1]


def _read_all(path: Path):
    with open(path, "rb") as f:
        r = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = r.get_summary()
        msgs = [(sc.name, ch.topic, m.log_time, dec) for sc, ch, m, dec in r.iter_decoded_messages()]
        attachments = {a.name: a.data for a in r.iter_attachments()}
        metadata = {m.name: dict(m.metadata) for m in r.iter_metadata()}
    return summary, msgs, attachments, metadata


def _cloud(n: int, seq: int) -> schemas.PointCloud:
    pts = np.full((n, 3), seq, np.float32)
    return schemas.points_to_pointcloud(pts, timestamp=1000.0 + seq, frame_id="scanner")


async def test_recording_is_owner_only_lossless_and_foxglove_typed(tmp_path):
    path = tmp_path / "rec.mcap"
    os.umask(0o022)
    rec = Recorder(path).start()
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    rng = np.random.default_rng(0)
    depth = rng.integers(0, 2000, (270, 480), dtype=np.uint16)
    rgb = rng.integers(0, 256, (72, 128, 3), dtype=np.uint8)
    big = _cloud(3_000_000, 1)  # a full-resolution-sized frame (36 MB)
    assert rec.write("/scanner/cloud", big)
    rec.write("/camera/depth", schemas.depth_to_raw_image(depth, timestamp=5.0))
    rec.write("/camera/color", schemas.rgb_to_compressed_image(rgb, timestamp=5.0, fmt="png"))
    rec.write("/tf", schemas.transforms_to_frame_transforms([("base", "flange", np.eye(4))], timestamp=5.0))
    for i in range(10):
        rec.write("/status", schemas.make_status(station="st", state="scanning", timestamp=6.0 + i, views_done=i))
    rec.add_metadata("woundscan", {"scan_id": "20260101T000000Z-0001", "station": "st"})
    rec.add_calibration(default_calibration())
    with pytest.raises(RecorderError, match="carries foxglove.PointCloud"):
        rec.write("/scanner/cloud", schemas.make_status(station="s", state="x", timestamp=0))
    await rec.close()
    assert rec.counts() == {"/scanner/cloud": 1, "/camera/depth": 1, "/camera/color": 1, "/tf": 1, "/status": 10}
    assert rec.finished and not rec.dropped()
    with pytest.raises(RecorderError, match="already exists"):
        Recorder(path).start()

    summary, msgs, att, meta = _read_all(path)
    assert {sc.name for sc in summary.schemas.values()} == {
        "foxglove.PointCloud", "foxglove.RawImage", "foxglove.CompressedImage", "foxglove.FrameTransforms",
        "woundscan.Status"}
    assert summary.statistics.message_count == 14
    by_topic = {t: dec for _, t, _, dec in msgs}
    np.testing.assert_array_equal(schemas.raw_image_to_array(by_topic["/camera/depth"]), depth)
    np.testing.assert_array_equal(schemas.compressed_image_to_array(by_topic["/camera/color"]), rgb)
    assert by_topic["/scanner/cloud"].data == big.data
    assert [d.views_done for _, t, _, d in msgs if t == "/status"] == list(range(10))
    assert meta["woundscan"]["scan_id"] == "20260101T000000Z-0001"
    assert b"T_flange_scanner" in att["calibration.json"]


async def test_write_never_waits_for_a_stalled_disk(tmp_path):
    import threading

    release = threading.Event()

    class StalledDisk(Recorder):
        def _log(self, channel, data, log_time_ns):
            release.wait(10)  # a hung disk / NFS server under the writer thread
            super()._log(channel, data, log_time_ns)

    rec = StalledDisk(tmp_path / "stall.mcap", RecorderConfig(fsync=False))
    t0 = time.perf_counter()
    rec.start()
    release_later = asyncio.get_running_loop().call_later(0.5, release.set)
    worst = 0.0
    for i in range(50):
        msg = schemas.make_status(station="st", state="scanning", timestamp=float(i), views_done=i)
        t = time.perf_counter()
        assert rec.write("/status", msg)
        worst = max(worst, time.perf_counter() - t)
    assert worst < 0.005, f"write() took {worst * 1e3:.1f} ms while the disk was stalled"
    clouds = [_cloud(1_000_000, i) for i in range(3)]  # 12 MB each
    rec.write("/scanner/cloud", clouds[0])  # a topic's first message is sized exactly
    t = time.perf_counter()
    for c in clouds[1:]:
        assert rec.write("/scanner/cloud", c)
    assert time.perf_counter() - t < 0.005, "write() of a big frame must not size or serialise it"
    assert rec.queued_bytes() >= 3 * 12_000_000
    assert rec.counts().get("/status", 0) == 0  # nothing got through yet: the disk really was stalled
    await rec.close()
    release_later.cancel()
    assert time.perf_counter() - t0 >= 0.5 and rec.counts() == {"/status": 50, "/scanner/cloud": 3}
    assert rec.queued_bytes() == 0


async def test_queue_bound_drops_or_waits_without_blocking_the_loop(tmp_path):
    cfg = RecorderConfig(queue_max_bytes=2 * 2**20, fsync=False)
    rec = Recorder(tmp_path / "q.mcap", cfg).start()
    msgs = [_cloud(90_000, i) for i in range(40)]  # ~1 MB each
    accepted = [rec.write("/c", m) for m in msgs]
    assert not all(accepted) and rec.dropped()["/c"] == accepted.count(False)
    t0 = time.perf_counter()
    for i in range(5):
        await rec.write_wait("/c", _cloud(90_000, 100 + i), timeout_s=10)
    assert time.perf_counter() - t0 < 10
    await rec.close()
    assert rec.counts()["/c"] == accepted.count(True) + 5


@contextlib.contextmanager
def _small_disk(path: Path, size: str):
    """A real, tiny file system (tmpfs), so ENOSPC comes from the kernel, not from a mock."""
    path.mkdir()
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root: the ENOSPC test cannot run here")
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size},mode=0700", "tmpfs", str(path)],
                       capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({r.stderr.strip()}): the ENOSPC test cannot run")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=False)


async def test_disk_full_is_a_typed_error_and_the_file_is_salvageable(tmp_path):
    errors: list[Exception] = []
    with _small_disk(tmp_path / "disk", "3m") as disk:
        path = disk / "full.mcap"
        prepare_writer_process(wait=True)  # as the daemon does at start: the writer is up when the recording starts
        rec = Recorder(path, RecorderConfig(flush_interval_s=0.05), on_error=errors.append).start()
        rec.add_calibration(default_calibration())
        with pytest.raises(DiskFullError, match="disk full") as e:
            for i in range(400):
                rec.write("/c", _cloud(20_000, i))  # 240 kB each: the disk is full after ~12
                await asyncio.sleep(0.02)
        assert e.value.device == "recorder" and e.value.operation == "write"
        await asyncio.sleep(0.05)
        assert errors and isinstance(errors[0], DiskFullError)
        flushed = rec.flushed_counts().get("/c", 0)
        assert flushed >= 5
        with pytest.raises(DiskFullError):
            await rec.close()

        report = recover(path, tmp_path / "fixed.mcap")
    # no footer; a truncated tail is usual, but the disk can also fill exactly at a record boundary
    # (seen 1 run in 6), which leaves none — the salvaged messages below are what must hold
    assert not report.complete
    assert report.per_topic["/c"] >= flushed and report.attachments == 1
    _, msgs, att, _ = _read_all(tmp_path / "fixed.mcap")
    seqs = [int(schemas.pointcloud_to_arrays(d)["points"][0, 0]) for _, _, _, d in msgs]
    assert seqs == list(range(len(seqs)))


_CHILD = r"""
import sys, time
import numpy as np
from woundscan.acquisition.transport import schemas
from woundscan.acquisition.recording.recorder import Recorder
from woundscan.core.types import default_calibration
rec = Recorder(sys.argv[1]).start()
rec.add_metadata("woundscan", {"scan_id": "kill-test"})
rec.add_calibration(default_calibration())
pts = np.zeros((20000, 3), np.float32)
seq = 0
while True:
    t = time.time_ns()
    rec.write("/status", schemas.make_status(station="st", state="scanning", timestamp=t / 1e9, views_done=seq),
              log_time_ns=t)
    if seq % 10 == 0:
        pts[:] = seq
        rec.write("/scanner/cloud", schemas.points_to_pointcloud(pts, timestamp=t / 1e9, frame_id="scanner"),
                  log_time_ns=t)
    print(seq, t, flush=True)
    seq += 1
    time.sleep(0.01)
"""


def test_sigkill_mid_recording_then_recover(tmp_path):
    broken = tmp_path / "broken.mcap"
    child = subprocess.Popen([sys.executable, "-c", _CHILD, str(broken)], cwd=REPO, stdout=subprocess.PIPE,
                             text=True)
    try:
        first = child.stdout.readline()
        assert first.startswith("0 "), first
        time.sleep(2.5)
        kill_ns = time.time_ns()
        os.kill(child.pid, signal.SIGKILL)
        child.wait(10)
        written = [tuple(map(int, line.split())) for line in [first] + child.stdout.read().splitlines()
                   if len(line.split()) == 2]
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
        child.stdout.close()
    assert child.returncode == -signal.SIGKILL
    assert stat.S_IMODE(broken.stat().st_mode) == 0o600
    with pytest.raises(Exception):  # the normal reader cannot read an unfinished file
        with open(broken, "rb") as f:
            list(make_reader(f).iter_messages())

    fixed = tmp_path / "fixed.mcap"
    assert cli_main(["recover", str(broken), str(fixed)]) == 0
    assert stat.S_IMODE(fixed.stat().st_mode) == 0o600
    summary, msgs, att, meta = _read_all(fixed)
    status = [(d.views_done, lt) for sc, t, lt, d in msgs if t == "/status"]
    seqs = [s for s, _ in status]
    assert seqs == list(range(len(seqs))), "recovered messages must be a gap-free prefix"
    must_have = [s for s, t in written if t < kill_ns - 1_000_000_000]
    assert len(must_have) > 50
    assert set(must_have) <= set(seqs), f"lost {sorted(set(must_have) - set(seqs))[:5]}..."
    clouds = [d for sc, t, _, d in msgs if t == "/scanner/cloud"]
    assert all(sc == "foxglove.PointCloud" for sc, t, _, _ in msgs if t == "/scanner/cloud")
    assert len(clouds) >= len(must_have) // 10
    assert int(schemas.pointcloud_to_arrays(clouds[-1])["points"][0, 0]) == 10 * (len(clouds) - 1)
    assert meta["woundscan"]["scan_id"] == "kill-test" and "calibration.json" in att
    assert summary.statistics.message_count == len(msgs)


def test_recover_skips_a_corrupt_chunk_and_reports(tmp_path, capsys):
    path = tmp_path / "ok.mcap"
    rec = Recorder(path, RecorderConfig(chunk_size_bytes=64 * 2**10, fsync=False)).start()
    for i in range(20):
        rec.write("/c", _cloud(10_000, i))  # 120 kB: one chunk per message
    rec.close_sync()
    data = bytearray(path.read_bytes())
    hit = data.find(np.full(3, 7, np.float32).tobytes() * 100)  # inside message 7's chunk
    assert hit > 0
    data[hit + 50] ^= 0xFF
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    report = recover(bad, tmp_path / "out.mcap")
    assert report.complete and report.chunks == 20 and report.chunks_corrupt == 1
    assert report.messages == 19 and "corrupt" in " ".join(report.notes)
    _, msgs, _, _ = _read_all(tmp_path / "out.mcap")
    assert [int(schemas.pointcloud_to_arrays(d)["points"][0, 0]) for *_, d in msgs] == \
        [i for i in range(20) if i != 7]

    (tmp_path / "junk.mcap").write_bytes(b"hello world")
    assert cli_main(["recover", str(tmp_path / "junk.mcap"), str(tmp_path / "j2.mcap")]) == 1
    assert "not an MCAP file" in capsys.readouterr().err
    with pytest.raises(RecoverError, match="already exists"):
        recover(bad, tmp_path / "out.mcap")


def test_recover_from_truncation_at_any_offset_yields_a_gap_free_prefix(tmp_path):
    path = tmp_path / "full.mcap"
    rec = Recorder(path, RecorderConfig(chunk_size_bytes=64 * 2**10, fsync=False)).start()
    for i in range(24):
        rec.write("/c", _cloud(2_000 + 500 * (i % 3), i))  # 24-42 kB: several messages per chunk
        if i == 11:
            rec.add_metadata("mid", {"i": str(i)})
    rec.close_sync()
    data = path.read_bytes()
    rng = np.random.default_rng(5)
    offsets = sorted({0, 8, 20, len(data) - 1, len(data) - 30, *rng.integers(9, len(data), 40).tolist()})
    previous = -1
    for k, off in enumerate(offsets):
        cut = tmp_path / f"cut{k}.mcap"
        cut.write_bytes(data[:off])
        out = tmp_path / f"out{k}.mcap"
        if off < 8:
            with pytest.raises(RecoverError, match="not an MCAP file"):
                recover(cut, out)
            continue
        report = recover(cut, out)
        _, msgs, _, _ = _read_all(out)
        seqs = [int(schemas.pointcloud_to_arrays(d)["points"][0, 0]) for *_, d in msgs]
        assert seqs == list(range(len(seqs))), f"offset {off}: not a prefix: {seqs}"
        assert len(seqs) == report.messages >= previous, f"offset {off}: fewer messages than a shorter cut"
        previous = len(seqs)
    assert previous == 24  # cutting only the last bytes (footer/magic) loses no message


async def test_the_writer_process_keeps_big_writes_off_the_daemons_gil(tmp_path):
    """foxglove's Channel.log holds the GIL while it copies, CRCs and writes a message: in the
    daemon's process a 20 MB frame kept its event loop from running for ~0.1 s. With the writer in
    its own process the loop keeps ticking; the recording is the same."""
    from woundscan.acquisition.recording import recorder as recorder_mod
    from woundscan.drivers.priority import WORKER_NICE

    recorder_mod.prepare_writer_process(wait=True)
    # the writer is throughput work: it drops to the workers' priority whatever the daemon runs at
    pid = recorder_mod._spare[0].pid
    deadline = time.monotonic() + 10.0
    while os.getpriority(os.PRIO_PROCESS, pid) < WORKER_NICE and time.monotonic() < deadline:
        await asyncio.sleep(0.05)
    assert os.getpriority(os.PRIO_PROCESS, pid) >= WORKER_NICE
    payload = _cloud(1_750_000, 7).SerializeToString()  # 21 MB

    async def worst_tick_ms(writer_process: bool, trial: int) -> float:
        path = tmp_path / f"gil-{writer_process}-{trial}.mcap"
        rec = Recorder(path, RecorderConfig(fsync=False, writer_process=writer_process)).start()
        await asyncio.sleep(0.5)  # the writer is up (the spare process started above)
        for i in range(4):
            assert rec.write_serialized("/scanner/cloud_full", schemas.PointCloud, payload, log_time_ns=i + 1)
        worst = 0.0
        while rec.counts().get("/scanner/cloud_full", 0) < 4 or rec.queued_bytes():
            t = time.perf_counter()
            await asyncio.sleep(0.002)
            worst = max(worst, time.perf_counter() - t - 0.002)
        await rec.close()
        summary, msgs, _, _ = _read_all(path)
        assert summary.statistics.message_count == 4 and [lt for _, _, lt, _ in msgs] == [1, 2, 3, 4]
        assert all(m.data == payload for m in _raw_messages(path))
        return worst * 1e3

    # The worst tick of one run is also where a loaded host's scheduler deschedules us (CI: one
    # 109 ms hiccup with the writer process against 57 ms in process), so each mode's figure is its
    # best of three alternated runs: a hiccup does not come back every run, the GIL held for whole
    # messages does.
    in_process, child = [], []
    for trial in range(3):
        in_process.append(await worst_tick_ms(False, trial))
        child.append(await worst_tick_ms(True, trial))
    assert _our_blocks() == []  # the payloads went through shared memory, and every block is gone
    # measured here (scripted, load ~9 on 2 cores): 37 / 97 ms in process, 11 / 7 ms with the writer process;
    # relative, so a slow host does not fail it, but the GIL held for whole messages does
    assert min(child) < 0.5 * min(in_process), (child, in_process)


def _our_blocks() -> list[str]:
    from woundscan.acquisition.recording.recorder import SHM_PREFIX

    return glob.glob(f"/dev/shm/{SHM_PREFIX}_{os.getpid()}_*")


def test_the_writer_process_reuses_its_blocks_and_they_go_when_the_child_dies(tmp_path):
    from mcap_protobuf.schema import build_file_descriptor_set

    from woundscan.acquisition.recording.recorder import SHM_MIN_BYTES, _ProcessWriter

    options = dict(compression="none", chunk_size=8 * 2**20, profile=None, calculate_chunk_crcs=True,
                   compression_threads=0)
    w = _ProcessWriter(tmp_path / "a.mcap", options)
    ch = w.channel("/c", schemas.PointCloud.DESCRIPTOR.full_name,
                   build_file_descriptor_set(schemas.PointCloud).SerializeToString())
    payload = os.urandom(SHM_MIN_BYTES)
    ch.log(payload[:1000], log_time=1)  # small: through the socket, no block
    w.flush()
    assert _our_blocks() == []
    for i in range(3):
        ch.log(payload, log_time=2 + i)
        w.flush()  # the child has copied it out and said so: the next payload reuses the block
        assert len(_our_blocks()) == 1
    ch.log(payload, log_time=5)
    w._proc.kill()
    w._proc.wait(5.0)
    with pytest.raises(RuntimeError, match="writer process died"):
        for i in range(100):  # the socket may take a few sends to report the dead peer
            ch.log(payload, log_time=4 + i)
        w.flush()
    w.stop()
    assert _our_blocks() == []


def _raw_messages(path: Path):
    with open(path, "rb") as f:
        return [m for _, _, m in make_reader(f).iter_messages()]


def _scanframe(h: int, w: int, seed: int):
    from woundscan.core.types import CameraIntrinsics, ScanFrame

    rng = np.random.default_rng(seed)
    pts = rng.random((h, w, 3), dtype=np.float32)
    pts[rng.random((h, w)) < 0.3] = np.nan  # pixels the scanner did not measure
    nrm = rng.random((h, w, 3), dtype=np.float32)
    k = CameraIntrinsics(width=w, height=h, fx=1000.0, fy=1000.0, cx=w / 2, cy=h / 2)
    return ScanFrame(points=pts, normals=nrm, intensity=rng.random((h, w), dtype=np.float32),
                     confidence=np.ones((h, w), np.float32), timestamp=12.5, frame_id=seed, intrinsics=k)


@pytest.mark.parametrize("writer_process", [True, False])
async def test_write_built_records_what_building_here_would(tmp_path, writer_process):
    prepare_writer_process(wait=True)
    frames = [_scanframe(120, 160, s) for s in (1, 2)]
    path = tmp_path / "built.mcap"
    rec = Recorder(path, RecorderConfig(fsync=False, writer_process=writer_process)).start()
    for i, f in enumerate(frames):
        assert rec.write_built("/scanner/cloud_full", schemas.PointCloud, schemas.scanframe_to_pointcloud, f,
                               stride=1, timestamp=f.timestamp + i, log_time_ns=10 + i)
    with pytest.raises(RecorderError, match="carries foxglove.PointCloud"):
        rec.write_built("/scanner/cloud_full", schemas.Status, schemas.make_status, station="s", state="x", timestamp=0)
    await rec.close()
    assert rec.counts() == {"/scanner/cloud_full": 2} and rec.finished
    summary, msgs, _, _ = _read_all(path)
    assert [(sc, t, lt) for sc, t, lt, _ in msgs] == [("foxglove.PointCloud", "/scanner/cloud_full", 10),
                                                      ("foxglove.PointCloud", "/scanner/cloud_full", 11)]
    raw = _raw_messages(path)
    for i, f in enumerate(frames):
        here = schemas.scanframe_to_pointcloud(f, stride=1, timestamp=f.timestamp + i).SerializeToString()
        assert raw[i].data == here  # the same bytes as building and serialising in this process
    got = schemas.pointcloud_to_arrays(msgs[1][3])["points"]
    np.testing.assert_array_equal(got, frames[1].points[np.isfinite(frames[1].points[..., 2])])


async def test_write_built_keeps_a_full_frame_off_the_daemons_gil(tmp_path):
    """Building and serialising a full-resolution cloud in the daemon (any thread) held its GIL for
    tens of ms per view; handed to the writer process, the loop keeps ticking."""
    prepare_writer_process(wait=True)
    frame = _scanframe(1544, 2064, 5)  # a PhoXi M frame at full resolution

    async def worst_tick_ms(work) -> float:
        task = asyncio.ensure_future(asyncio.to_thread(work))
        worst = 0.0
        while not task.done():
            t = time.perf_counter()
            await asyncio.sleep(0.002)
            worst = max(worst, time.perf_counter() - t - 0.002)
        await task
        return worst * 1e3

    rec = Recorder(tmp_path / "full.mcap", RecorderConfig(fsync=False, writer_process=True)).start()

    def written(n: int) -> None:
        while sum(rec.counts().values()) < n or rec.queued_bytes():
            time.sleep(0.01)  # until the writer thread has handed it over

    built_here, handed_over = [], []
    for i in range(3):  # alternating: host noise hits both sides; best of three (a hiccup does not recur)
        built_here.append(await worst_tick_ms(
            lambda: (rec.write("/a", schemas.scanframe_to_pointcloud(frame, stride=1)), written(2 * i + 1))))
        handed_over.append(await worst_tick_ms(
            lambda: (rec.write_built("/b", schemas.PointCloud, schemas.scanframe_to_pointcloud, frame, stride=1),
                     written(2 * i + 2))))
    await rec.close()
    raw = _raw_messages(tmp_path / "full.mcap")
    assert len(raw) == 6 and all(m.data == raw[0].data for m in raw)
    # measured here (scripted, 3 alternations, load ~9 on 2 cores): 288-328 ms built in the daemon, 17-19 ms handed over;
    # relative, so a slow host does not fail it: building here holds the GIL for its copies
    assert min(handed_over) < 0.5 * min(built_here), (handed_over, built_here)
