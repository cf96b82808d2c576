"""Recorder: early writeback (sync_file_range) of written chunks; files still verify."""

from __future__ import annotations

import os

import numpy as np
import pytest
from mcap.reader import make_reader

from woundscan.acquisition.recording import recorder as recorder_mod
from woundscan.acquisition.transport import schemas
from woundscan.acquisition.recording.recorder import Recorder, RecorderConfig


def test_writeback_starter_on_a_file_and_on_a_pipe(tmp_path):
    start = recorder_mod._writeback_starter()
    # the station and the bench run Debian (glibc): early writeback must be available there
    assert start is not None, "glibc sync_file_range not found: the recorder would fall back to the kernel"
    fd = os.open(tmp_path / "f.bin", os.O_WRONLY | os.O_CREAT, 0o600)
    try:
        os.write(fd, b"x" * (1 << 20))
        assert start(fd) is True
    finally:
        os.close(fd)
    r, w = os.pipe()
    try:
        assert start(w) is False  # ESPIPE: the recorder then stops trying
    finally:
        os.close(r)
        os.close(w)


@pytest.mark.parametrize("every", [256 * 2**10, 0])
def test_recorder_starts_writeback_and_the_file_verifies(tmp_path, monkeypatch, every):
    calls: list[int] = []
    real = recorder_mod._writeback_starter
    assert real() is not None  # Debian/glibc, as the station runs

    def counting():
        start = real()

        def wrapped(fd: int) -> bool:
            calls.append(os.fstat(fd).st_size)
            return start(fd)
        return wrapped

    monkeypatch.setattr(recorder_mod, "_writeback_starter", counting)
    path = tmp_path / "wb.mcap"
    rec = Recorder(path, RecorderConfig(fsync=True, writeback_every_bytes=every)).start()
    pts = np.zeros((30_000, 3), np.float32)  # 360 kB per message
    for i in range(10):
        pts[:] = i
        assert rec.write("/c", schemas.points_to_pointcloud(pts, timestamp=float(i), frame_id="scanner"))
    rec.close_sync()
    if every:
        assert len(calls) == 10  # every message passed the 256 kB threshold
        assert calls == sorted(calls) and calls[-1] >= 10 * 360_000 * 0.9
    else:
        assert calls == []
    with open(path, "rb") as f:  # chunk and data-section CRCs checked
        msgs = list(make_reader(f, validate_crcs=True).iter_messages())
    assert len(msgs) == 10
