"""The NBV worker's array transport: big arrays travel in a shared-memory block, not the pipe, and
the block is gone after every way a call can end (answer, exception, timeout, worker death, the
daemon's task cancelled, the daemon killed)."""

import asyncio
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from woundscan.acquisition.station.compute import SHM_PREFIX, ComputeError, ComputeWorker, pack, unpack

REPO = Path(__file__).resolve().parents[1]
SHM = Path("/dev/shm")

pytestmark = pytest.mark.skipif(not SHM.is_dir(), reason="needs /dev/shm (Linux)")


def _blocks(pid: int | None = None) -> set[str]:
    return {p.name for p in SHM.glob(f"{SHM_PREFIX}_{pid or os.getpid()}_*")}


# worker-side helpers (module level: the spawned worker imports this module to find them)
def summarise(frame: dict, scale: float) -> dict:
    return {"pid": os.getpid(), "sum": float(frame["points"].sum(dtype=np.float64)) * scale,
            "shape": frame["points"].shape, "dtype": str(frame["points"].dtype),
            "small": frame["small"].tolist(), "writeable": bool(frame["points"].flags.writeable),
            "corner": frame["points"][-1].tolist()}


def fail(frame: dict) -> None:
    raise ValueError(f"bad frame of {frame['points'].nbytes} bytes")


def die(frame: dict) -> None:
    os._exit(3)


def sleep_then(frame: dict, seconds: float) -> int:
    time.sleep(seconds)
    return int(frame["points"].size)


def _frame(mb: float = 8.0) -> dict:
    n = int(mb * 2**20 / 12)
    rng = np.random.default_rng(0)
    return {"points": rng.random((n, 3), dtype=np.float32), "small": np.arange(5)}


def test_pack_puts_big_buffers_in_a_block_and_unpack_returns_equal_private_arrays():
    f = _frame(8.0)
    t_ = np.asfortranarray(np.arange(600_000, dtype=np.float64).reshape(1000, 600))  # not C-contiguous
    p, shm = pack((f, t_))
    try:
        assert p.block is not None and p.block in _blocks()
        assert len(p.data) < 4096  # the pickle carries no array bytes, only the small in-band one
        assert len(p.layout) == 2 and p.layout[0][1] == f["points"].nbytes
        got, t2 = unpack(p)
    finally:
        shm.unlink()
    assert p.block not in _blocks()
    np.testing.assert_array_equal(got["points"], f["points"])
    np.testing.assert_array_equal(t2, t_)
    np.testing.assert_array_equal(got["small"], [0, 1, 2, 3, 4])
    assert got["points"].flags.writeable and got["points"].dtype == np.float32
    got["points"][0, 0] = -1.0  # a private copy: the sender's array is untouched
    assert f["points"][0, 0] >= 0.0


def test_small_arguments_need_no_block():
    p, shm = pack((np.zeros(10), "x", 3))
    assert shm is None and p.block is None
    a, s, n = unpack(p)
    assert a.shape == (10,) and s == "x" and n == 3


def test_packing_a_frame_does_not_hold_the_gil():
    """What the shared memory is for: a thread packing a 24 MB frame lets another thread run
    (pickling the same frame into the pipe held the GIL for its whole copy)."""
    import pickle

    f = {"points": np.random.default_rng(1).random((2_000_000, 3), dtype=np.float32)}
    f["normals"] = f["points"].copy()

    def worst_sleep_overshoot_ms(work) -> float:
        done = threading.Event()
        th = threading.Thread(target=lambda: (work(), work(), work(), done.set()))
        worst = 0.0
        th.start()
        while not done.is_set():
            t = time.perf_counter()
            time.sleep(0.001)
            worst = max(worst, time.perf_counter() - t - 0.001)
        th.join()
        return worst * 1e3

    def pack_and_drop():
        _, shm = pack((f,))
        shm.unlink()

    pickled = worst_sleep_overshoot_ms(lambda: pickle.dumps(f, protocol=pickle.HIGHEST_PROTOCOL))
    packed = worst_sleep_overshoot_ms(pack_and_drop)
    # measured here: ~60-160 ms pickled, ~2-7 ms packed (2 shared cores); the pickling figure is
    # the baseline the same host gives, so the assertion is relative
    assert packed < 0.5 * pickled, (packed, pickled)


@pytest.fixture
async def worker():
    w = ComputeWorker(call_timeout_s=60.0)
    await w.start(timeout_s=120.0)
    yield w
    await w.close()


async def test_a_call_gets_the_arrays_and_leaves_no_block(worker):
    f = _frame(8.0)
    before = _blocks()
    r = await worker.call("summarise", summarise, f, 2.0)
    assert r["pid"] == worker.pid != os.getpid()
    assert r["shape"] == f["points"].shape and r["dtype"] == "float32" and r["small"] == [0, 1, 2, 3, 4]
    assert r["sum"] == pytest.approx(2.0 * float(f["points"].sum(dtype=np.float64)))
    assert r["corner"] == f["points"][-1].tolist() and r["writeable"]
    assert _blocks() == before


async def test_no_block_left_after_an_exception_a_timeout_or_a_cancelled_call(worker):
    f = _frame(4.0)
    with pytest.raises(ComputeError, match="ValueError: bad frame of"):
        await worker.call("fail", fail, f)
    assert not _blocks()

    with pytest.raises(ComputeError, match="no answer within"):
        await worker.call("slow", sleep_then, f, 1.5, timeout_s=0.3)
    assert not _blocks()

    task = asyncio.ensure_future(worker.call("slow", sleep_then, f, 1.5))
    await asyncio.sleep(0.3)  # the block exists while the worker is busy with it ...
    task.cancel()  # ... then the daemon aborts the scan
    with pytest.raises(asyncio.CancelledError):
        await task
    assert not _blocks()
    # the worker is still usable once the slow call has run out
    assert await worker.call("summarise", summarise, f, 1.0, timeout_s=30.0)


async def test_no_block_left_when_the_worker_dies():
    w = ComputeWorker(call_timeout_s=60.0)
    await w.start(timeout_s=120.0)
    try:
        with pytest.raises(ComputeError, match="worker process died"):
            await w.call("die", die, _frame(4.0))
        assert not _blocks()
    finally:
        await w.close()


def test_no_block_left_when_the_daemon_is_killed(tmp_path):
    """SIGKILL gives the daemon no chance to unlink: multiprocessing's resource tracker does."""
    script = textwrap.dedent(f"""
        import asyncio, sys
        sys.path.insert(0, {str(REPO)!r}); sys.path.insert(0, {str(Path(__file__).parent)!r})
        from woundscan.acquisition.station.compute import ComputeWorker
        import test_compute_shm as t

        async def main():
            w = ComputeWorker()
            await w.start(timeout_s=120.0)
            call = asyncio.ensure_future(w.call("slow", t.sleep_then, t._frame(4.0), 30.0))
            await asyncio.sleep(1.0)
            print("CALLING", flush=True)
            await call

        asyncio.run(main())
    """)
    p = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = p.stdout.readline()
        assert line.strip() == "CALLING", p.stderr.read() if p.poll() is not None else line
        assert len(_blocks(p.pid)) == 1  # the frame is in its block while the worker works on it
        os.kill(p.pid, signal.SIGKILL)
        p.wait(10)
        # the tracker unlinks once every holder of its pipe is gone (the worker too, once its
        # parent has vanished); poll rather than sleep a fixed time
        deadline = time.monotonic() + 60.0
        while _blocks(p.pid) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not _blocks(p.pid)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
