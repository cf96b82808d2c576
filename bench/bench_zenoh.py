"""Zenoh publish throughput of full-resolution scanner frames over loopback vs a raw TCP socket.

Payload: one ``foxglove.PointCloud`` of a full PhoXi frame (2064×1544 points, xyz float32
≈ 38 MB). The receiver is a separate process in every case, a plain zenoh client with zenoh's
default settings and shared memory off (a remote monitor's path):

* raw TCP: the serialised bytes, length-prefixed, ``sendall`` → ``recv_into`` (the baseline);
* ``Bus.publish("scanner/cloud", msg)`` exactly as the daemon publishes: the protobuf message
  goes through the frames ring (depth 2), is serialised on the bus's frames thread while the
  previous frame is still being put by the frames-put thread, and put with
  ``CongestionControl.DROP`` at ``DATA_LOW`` on a session built by ``make_zenoh_config`` from
  ``BusConfig`` with ``frame_send_timeout_s`` = 0.5 s (what a station publishing full frames
  configures; the default 50 ms drops most 38 MB frames) and the defaults for the frames' tx
  queue (16 batches) and the links' send buffer (4 MiB, as the raw TCP sender's). A new frame is
  offered whenever the ring has room (so none is evicted unsent); zenoh may still drop a frame,
  so only frames the receiver got count;
* for reference: ``Publisher.put`` of the already serialised bytes with ``BLOCK`` on the same
  session config, without and with shared memory (same-host peer only).

Throughput is measured from before the first send until the receiver reports the N-th frame.
Target: ``Bus.publish`` (the daemon's path) ≥ 0.5× raw TCP. On a 2-core host shared with other
jobs (load 8-9, nice 19), two interleaved runs each: 0.40 / 0.48x best, 0.27 / 0.39x median with
one frames thread, zenoh's 2-batch queue and the OS send buffer; 0.77 / 0.68x best, 0.60 / 0.47x
median with the frames pipeline, 16 batches and 4 MiB. Where the rest goes (measured): the put
of one frame takes 40-180 ms of wall time (the link and the receiver: about as long as a raw TCP
frame when the host is quiet), serialising it ~20 ms of CPU (upb copies twice) and the
``ZBytes`` copy ~10 ms, now overlapped with the previous put.

    .venv/bin/python -m bench.bench_zenoh [--frames 8] [--rounds 3]
"""

from __future__ import annotations

import argparse
import asyncio
import socket
import subprocess
import sys
import time

import numpy as np

FULL_FRAME_SEND_TIMEOUT_S = 0.5

_TCP_RECEIVER = r"""
import socket, struct, sys
n = int(sys.argv[1])
srv = socket.socket(); srv.bind(("127.0.0.1", 0)); srv.listen(1)
print("ready", srv.getsockname()[1], flush=True)
conn, _ = srv.accept()
conn.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
buf = bytearray(64 << 20)
view = memoryview(buf)
def recv_exact(k):
    got = 0
    while got < k:
        r = conn.recv_into(view[got:k])
        if r == 0:
            raise SystemExit("peer closed")
        got += r
for i in range(n):
    recv_exact(8)
    (size,) = struct.unpack("<Q", view[:8])
    recv_exact(size)
print("done", flush=True)
conn.close()
"""

_ZENOH_RECEIVER = r"""
import json, sys, threading, time, zenoh
zenoh.init_log_from_env_or("error")
port, key, n, shm = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4] == "1"
c = zenoh.Config()
settings = {"mode": "client", "scouting/multicast/enabled": False, "scouting/gossip/enabled": False,
            "connect/endpoints": ["tcp/127.0.0.1:" + port], "transport/shared_memory/enabled": shm}
for k, v in settings.items():
    c.insert_json5(k, json.dumps(v))
s = zenoh.open(c)
count = [0]
nbytes = [0]
done = threading.Event()
def cb(sample):
    count[0] += 1
    nbytes[0] += len(sample.payload)
    if count[0] == n:
        done.set()
sub = s.declare_subscriber(key, zenoh.handlers.Callback(cb, indirect=False))
print("ready", flush=True)
mode = sys.stdin.readline().strip()
if mode == "count":       # count for as long as the parent says, then report
    sys.stdin.readline()
    print(count[0], nbytes[0], flush=True)
else:
    done.wait(600)
    print("done", count[0], flush=True)
sub.undeclare()
s.close()
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _payload() -> bytes:
    from woundscan.acquisition.transport import schemas
    h, w = 1544, 2064
    pts = np.random.default_rng(0).normal(0.0, 0.1, (h * w, 3)).astype(np.float32)
    return schemas.points_to_pointcloud(pts, timestamp=1.0, frame_id="scanner").SerializeToString()


def bench_tcp(data: bytes, n: int) -> float:
    import struct

    p = subprocess.Popen([sys.executable, "-c", _TCP_RECEIVER, str(n)], stdout=subprocess.PIPE, text=True)
    try:
        port = int(p.stdout.readline().split()[1])
        s = socket.create_connection(("127.0.0.1", port))
        s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 << 20)
        head = struct.pack("<Q", len(data))
        t0 = time.perf_counter()
        for _ in range(n):
            s.sendall(head)
            s.sendall(data)
        line = p.stdout.readline()
        dt = time.perf_counter() - t0
        s.close()
        if not line.startswith("done"):
            raise RuntimeError(f"tcp receiver failed: {line!r}")
        return dt
    finally:
        p.wait(30)


def _zenoh_session(port: int, shm: bool):
    import zenoh

    from woundscan.acquisition.transport.bus import loopback_config, make_zenoh_config

    cfg = loopback_config(listen_port=port, shm_pool_size_bytes=(256 << 20) if shm else 0)
    return zenoh.open(make_zenoh_config(cfg))


def bench_zenoh_put(data: bytes, n: int, shm: bool) -> float:
    import zenoh

    port = _free_port()
    session = _zenoh_session(port, shm)
    key = "woundscan/bench/scanner/cloud"
    p = subprocess.Popen([sys.executable, "-c", _ZENOH_RECEIVER, str(port), key, str(n), "1" if shm else "0"],
                         stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == "ready"
        pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK,
                                        priority=zenoh.Priority.DATA_LOW)
        time.sleep(0.5)  # subscriber declaration reaches the publisher
        p.stdin.write("wait\n")
        p.stdin.flush()
        t0 = time.perf_counter()
        for _ in range(n):
            pub.put(data)
        line = p.stdout.readline()
        dt = time.perf_counter() - t0
        if not line.startswith("done"):
            raise RuntimeError(f"zenoh receiver failed: {line!r}")
        pub.undeclare()
        return dt
    finally:
        p.stdin.close()
        p.wait(30)
        session.close()


async def _bench_bus(msg, n: int, timeout_s: float = 60.0) -> tuple[float, int, dict]:
    """``Bus.publish`` of ``msg`` until the receiver has ``n`` frames: (seconds, offered, bus stats)."""
    from woundscan.acquisition.transport.bus import Bus, BusConfig, loopback_config, topic_key

    port = _free_port()
    # full-resolution frames need the longer fragment deadline (BusConfig.frame_send_timeout_s says why);
    # the daemon's own frames are downsampled and keep zenoh's 50 ms
    cfg = loopback_config(listen_port=port, station="bench", frame_send_timeout_s=FULL_FRAME_SEND_TIMEOUT_S)
    bus = Bus("bench", cfg)
    await bus.start()
    p = await asyncio.create_subprocess_exec(
        sys.executable, "-c", _ZENOH_RECEIVER, str(port), topic_key("bench", "scanner/cloud"), str(n), "0",
        stdin=asyncio.subprocess.PIPE, stdout=asyncio.subprocess.PIPE)
    try:
        assert (await p.stdout.readline()).strip() == b"ready"
        await asyncio.sleep(0.5)  # subscriber declaration reaches the publisher
        p.stdin.write(b"wait\n")
        await p.stdin.drain()
        done = asyncio.ensure_future(p.stdout.readline())
        depth = BusConfig().frame_queue_depth
        offered = 0
        t0 = time.perf_counter()
        while not done.done():
            if time.perf_counter() - t0 > timeout_s:
                raise RuntimeError(f"Bus.publish: the receiver got fewer than {n} frames in {timeout_s:.0f} s "
                                   f"(offered {offered}, stats {bus.stats()['scanner/cloud']})")
            if bus.pending() < depth:  # room in the ring: nothing offered is evicted unsent
                bus.publish("scanner/cloud", msg)
                offered += 1
            await asyncio.wait({done}, timeout=0.001)  # the loop stays free
        dt = time.perf_counter() - t0
        line = done.result().decode()
        if not line.startswith("done"):
            raise RuntimeError(f"zenoh receiver failed: {line!r}")
        return dt, offered, bus.stats()["scanner/cloud"]
    finally:
        p.stdin.close()
        await p.wait()
        await bus.close()


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="bench_zenoh", description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args(argv)
    from woundscan.acquisition.transport import schemas
    from woundscan.acquisition.transport.bus import BusConfig, keep_freed_memory

    # what Bus() does in the daemon, before any of the measured threads exist, so every variant
    # runs with the same allocator settings
    keep_freed_memory(BusConfig().malloc_keep_bytes)
    data = _payload()
    mb = len(data) / 1e6
    full = schemas.decode("foxglove.PointCloud", data)
    print(f"payload: foxglove.PointCloud {mb:.1f} MB (2064x1544 xyz float32), {args.frames} frames per run")
    runs: dict[str, list[float]] = {"tcp": [], "bus": [], "zenoh": [], "zenoh_shm": []}
    bus_info = []
    for _ in range(args.rounds):  # interleaved so machine load affects all alike
        runs["tcp"].append(bench_tcp(data, args.frames))
        dt, offered, stats = asyncio.run(_bench_bus(full, args.frames))
        runs["bus"].append(dt)
        bus_info.append((offered, stats))
        runs["zenoh"].append(bench_zenoh_put(data, args.frames, shm=False))
        runs["zenoh_shm"].append(bench_zenoh_put(data, args.frames, shm=True))
    best = {k: min(v) for k, v in runs.items()}
    med = {k: float(np.median(v)) for k, v in runs.items()}
    total = mb * args.frames
    labels = {"tcp": "raw TCP", "bus": "Bus.publish (daemon, DROP)", "zenoh": "zenoh put bytes (BLOCK)",
              "zenoh_shm": "zenoh put (BLOCK, SHM)"}
    for k, label in labels.items():
        print(f"{label:>28}: best {best[k]:.3f} s {total / best[k]:7.1f} MB/s {args.frames / best[k]:5.1f} frames/s "
              f"({best['tcp'] / best[k]:.2f}x TCP; median {med['tcp'] / med[k]:.2f}x)  runs "
              + " ".join(f"{x:.3f}" for x in runs[k]))
    for offered, st in bus_info:
        print(f"  Bus.publish run: offered {offered}, put {st['sent']}, evicted from the ring {st['dropped']}, "
              f"failed {st['failed']} (frames put but not received were dropped by zenoh)")
    pts = schemas.pointcloud_to_arrays(full)["points"].reshape(1544, 2064, 3)[::4, ::4].reshape(-1, 3)
    live = schemas.points_to_pointcloud(pts, timestamp=1.0, frame_id="scanner")
    n_live = 8 * args.frames
    dt, offered, st = asyncio.run(_bench_bus(live, n_live))
    size = live.ByteSize() / 1e6
    print(f"Bus.publish live view, stride 4 ({size:.1f} MB, the daemon's default): {n_live} frames in {dt:.3f} s = "
          f"{n_live / dt:.1f} frames/s ({n_live * size / dt:.0f} MB/s), offered {offered}, put {st['sent']}")
    print(f"ratio Bus.publish/TCP throughput = {best['tcp'] / best['bus']:.2f} best, {med['tcp'] / med['bus']:.2f} "
          f"median (target >= 0.5); zenoh put of bytes: {best['tcp'] / best['zenoh']:.2f} best, "
          f"{med['tcp'] / med['zenoh']:.2f} median")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
