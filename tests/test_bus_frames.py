"""Bus: full-resolution frames get through DROP congestion control; frame buffers are reused."""

from __future__ import annotations

import asyncio
import resource
import threading
import time

import numpy as np
import pytest

from woundscan.acquisition.transport import schemas
from woundscan.acquisition.transport.bus import (
    Bus, BusClient, BusConfig, _Outbox, keep_freed_memory, loopback_config, make_zenoh_config,
)
from tests.test_bus import free_port


def test_frame_drop_deadline_is_configured():
    c = make_zenoh_config(BusConfig(frame_send_timeout_s=0.75))
    assert c.get_json("transport/link/tx/queue/congestion_control/drop/max_wait_before_drop_fragments") == "750000"
    # the daemon's frames are downsampled: zenoh's 50 ms default stays, so a monitor stalled mid-frame
    # holds the frames thread at most that long
    assert BusConfig().frame_send_timeout_s == 0.05


def test_frames_tx_queue_is_configured():
    # frames are the only DATA_LOW traffic; zenoh's default queue of 2 batches hands over every 128 KiB
    assert make_zenoh_config(BusConfig()).get_json("transport/link/tx/queue/size/data_low") == "16"
    assert make_zenoh_config(BusConfig(frame_tx_queue_batches=4)).get_json(
        "transport/link/tx/queue/size/data_low") == "4"
    with pytest.raises(ValueError):
        BusConfig(frame_tx_queue_batches=17)  # zenoh's maximum is 16
    # the raw TCP baseline's send buffer, on plain and TLS links; 0 leaves the OS default
    c = make_zenoh_config(BusConfig())
    assert c.get_json("transport/link/tcp/so_sndbuf") == c.get_json("transport/link/tls/so_sndbuf") == str(4 << 20)
    assert make_zenoh_config(BusConfig(link_send_buffer_bytes=0)).get_json("transport/link/tcp/so_sndbuf") == "null"


def test_frames_are_encoded_while_the_previous_one_is_sent():
    """Two-stage outbox: item k+1 is prepared while send(k) is still running, one prepared item
    waits at most, the ring still decides what drops, and close() drains both stages in order."""
    events: list[tuple[str, int]] = []
    lock = threading.Lock()
    release = threading.Event()

    def prepare(_topic, i):
        with lock:
            events.append(("prep", i))
        if i == 13:
            raise ValueError("does not serialise")
        return i * 10

    def send(_topic, v):
        with lock:
            events.append(("send", v // 10))
        if v == 0:
            release.wait(10)  # a put stuck behind a slow link
        return v

    box = _Outbox("t", {"f": 2}, send, prepare=prepare)
    try:
        box.put("f", 0)
        deadline = time.monotonic() + 5
        while ("send", 0) not in events and time.monotonic() < deadline:
            time.sleep(0.005)
        for i in (1, 2, 3, 4):
            box.put("f", i)
            time.sleep(0.05)
        time.sleep(0.2)
        with lock:
            seen = list(events)
        # 1 was prepared during send(0) and waits in the hand-off; the ring (depth 2) kept the
        # newest two of 2, 3, 4: 2 was evicted unprepared, 3 and 4 wait unprepared
        assert seen == [("prep", 0), ("send", 0), ("prep", 1)], seen
        assert box.dropped["f"] == 1 and box.pending() == 3
        box.put("f", 13)  # evicts 3; fails to encode: counted as failed, the worker goes on
    finally:
        release.set()
        box.close(5.0)
    assert events == [("prep", 0), ("send", 0), ("prep", 1), ("send", 1), ("prep", 4), ("send", 4),
                      ("prep", 13)], events
    assert box.sent["f"] == 3 and box.bytes["f"] == 50 and box.failed["f"] == 1 and box.dropped["f"] == 2
    assert box.pending() == 0


def _faults_of_second_allocation(nbytes: int) -> int:
    """Minor page faults of a thread allocating, filling and freeing ``nbytes`` for the second time."""
    out = []

    def run():
        # bytearray: plain malloc + zero fill, like serialised frames (numpy would ask for huge pages)
        a = bytearray(nbytes)
        del a
        before = resource.getrusage(resource.RUSAGE_THREAD).ru_minflt
        a = bytearray(nbytes)
        out.append(resource.getrusage(resource.RUSAGE_THREAD).ru_minflt - before)
        del a

    t = threading.Thread(target=run)
    t.start()
    t.join()
    return out[0]


def test_freed_frame_buffers_are_reused_by_new_threads():
    assert keep_freed_memory(BusConfig().malloc_keep_bytes)
    nbytes = 40 * 2**20
    # without reuse the second 40 MiB allocation faults in ~10 000 fresh pages again
    assert _faults_of_second_allocation(nbytes) < 0.1 * nbytes / 4096


async def test_full_resolution_frames_are_delivered_on_an_idle_link():
    port = free_port()
    # full-resolution frames need the longer deadline (BusConfig.frame_send_timeout_s); 50 ms drops most
    bus = Bus("st1", loopback_config(listen_port=port, station="st1", frame_send_timeout_s=0.5))
    await bus.start()
    client = BusClient("st1", loopback_config(connect_port=port, mode="client", station="st1"))
    await client.start()
    try:
        got: list[int] = []
        arrived = asyncio.Event()
        loop = asyncio.get_running_loop()

        def on_frame(m):
            got.append(m.timestamp.seconds)
            loop.call_soon_threadsafe(arrived.set)

        sub = client.subscribe("scanner/cloud", callback=on_frame)
        await asyncio.sleep(0.5)
        pts = np.zeros((2064 * 1544, 3), np.float32)  # a PhoXi M frame: 38 MB serialised
        for i in range(3):
            arrived.clear()
            pts[0, 0] = i
            bus.publish("scanner/cloud", schemas.points_to_pointcloud(pts, timestamp=float(i), frame_id="scanner"))
            await asyncio.wait_for(arrived.wait(), 20)  # zenoh's 50 ms fragment deadline dropped most
        assert got == [0, 1, 2]
        st = bus.stats()["scanner/cloud"]
        assert st["sent"] == 3 and st["dropped"] == 0 and st["bytes"] > 3 * 38_000_000
        sub.close()
    finally:
        await client.close()
        await bus.close()
