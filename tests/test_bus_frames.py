"""Bus: full-resolution frames get through DROP congestion control; frame buffers are reused."""

from __future__ import annotations

import asyncio
import resource
import threading

import numpy as np

from acquisition import schemas
from acquisition.bus import Bus, BusClient, BusConfig, keep_freed_memory, loopback_config, make_zenoh_config
from tests.test_bus import free_port


def test_frame_drop_deadline_is_configured():
    c = make_zenoh_config(BusConfig(frame_send_timeout_s=0.75))
    assert c.get_json("transport/link/tx/queue/congestion_control/drop/max_wait_before_drop_fragments") == "750000"
    # the daemon's frames are downsampled: zenoh's 50 ms default stays, so a monitor stalled mid-frame
    # holds the frames thread at most that long
    assert BusConfig().frame_send_timeout_s == 0.05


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
