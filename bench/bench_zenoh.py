"""Zenoh publish throughput of full-resolution scanner frames over loopback vs a raw TCP socket.

Payload: one serialised ``foxglove.PointCloud`` of a full PhoXi frame (2064×1544 points, xyz
float32 ≈ 38 MB). The receiver is a separate process in every case:

* raw TCP: length-prefixed frames with ``sendall`` → ``recv_into`` (the baseline);
* zenoh put, ``CongestionControl.BLOCK`` (every frame delivered), shared memory off (a remote
  monitor's path) and on (same-host peer with a pool that fits a frame);
* ``Bus.publish`` on ``scanner/cloud`` as the daemon does it (``DROP``, ring of 2 newest):
  delivered frames/s while offering frames as fast as they can be queued, for the full frame
  and for the stride-4 live-view cloud the daemon actually publishes.

Throughput is measured from before the first send until the receiver reports the N-th frame.
Target: zenoh (BLOCK, no SHM) ≥ 0.5× raw TCP.

    .venv/bin/python -m bench.bench_zenoh [--frames 8] [--rounds 2]
"""

from __future__ import annotations

import argparse
import asyncio
import socket
import subprocess
import sys
import time

import numpy as np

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
    from acquisition import schemas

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

    from acquisition.bus import loopback_config, make_zenoh_config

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


async def _bench_bus(data_msg, duration_s: float) -> tuple[int, int, dict]:
    from acquisition.bus import Bus, loopback_config, topic_key

    port = _free_port()
    bus = Bus("bench", loopback_config(listen_port=port, station="bench"))
    await bus.start()
    p = await asyncio.create_subprocess_exec(
        sys.executable, "-c", _ZENOH_RECEIVER, str(port), topic_key("bench", "scanner/cloud"), "0", "0",
        stdin=asyncio.subprocess.PIPE, stdout=asyncio.subprocess.PIPE)
    try:
        assert (await p.stdout.readline()).strip() == b"ready"
        await asyncio.sleep(0.5)
        p.stdin.write(b"count\n")
        await p.stdin.drain()
        offered = 0
        t_end = time.monotonic() + duration_s
        while time.monotonic() < t_end:
            bus.publish("scanner/cloud", data_msg)
            offered += 1
            await asyncio.sleep(0.005)  # the loop stays free; the ring keeps the 2 newest
        p.stdin.write(b"stop\n")
        await p.stdin.drain()
        got, nbytes = map(int, (await p.stdout.readline()).split())
        return got, offered, bus.stats()["scanner/cloud"]
    finally:
        p.stdin.close()
        await p.wait()
        await bus.close()


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="bench_zenoh", description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--bus-seconds", type=float, default=3.0)
    args = ap.parse_args(argv)
    from acquisition import schemas

    data = _payload()
    mb = len(data) / 1e6
    print(f"payload: foxglove.PointCloud {mb:.1f} MB (2064x1544 xyz float32), {args.frames} frames per run")
    runs: dict[str, list[float]] = {"tcp": [], "zenoh": [], "zenoh_shm": []}
    for _ in range(args.rounds):  # interleaved so machine load affects all alike
        runs["tcp"].append(bench_tcp(data, args.frames))
        runs["zenoh"].append(bench_zenoh_put(data, args.frames, shm=False))
        runs["zenoh_shm"].append(bench_zenoh_put(data, args.frames, shm=True))
    best = {k: min(v) for k, v in runs.items()}
    med = {k: float(np.median(v)) for k, v in runs.items()}
    total = mb * args.frames
    labels = {"tcp": "raw TCP", "zenoh": "zenoh put (no SHM)", "zenoh_shm": "zenoh put (SHM 256 MiB)"}
    for k, label in labels.items():
        print(f"{label:>28}: best {best[k]:.3f} s {total / best[k]:7.1f} MB/s {args.frames / best[k]:5.1f} frames/s "
              f"({best['tcp'] / best[k]:.2f}x TCP; median {med['tcp'] / med[k]:.2f}x)")
    full = schemas.decode("foxglove.PointCloud", data)
    pts = schemas.pointcloud_to_arrays(full)["points"].reshape(1544, 2064, 3)[::4, ::4].reshape(-1, 3)
    live = schemas.points_to_pointcloud(pts, timestamp=1.0, frame_id="scanner")
    for name, msg in (("full frame", full), ("live view, stride 4", live)):
        size = msg.ByteSize() / 1e6
        got, offered, stats = asyncio.run(_bench_bus(msg, args.bus_seconds))
        print(f"Bus.publish {name} ({size:.1f} MB, DROP, ring 2): offered {offered}, put {stats['sent']}, "
              f"dropped in ring {stats['dropped']}, received {got} in {args.bus_seconds:.1f} s = "
              f"{got / args.bus_seconds:.1f} frames/s ({got * size / args.bus_seconds:.0f} MB/s)")
    print(f"ratio zenoh/TCP throughput = {best['tcp'] / best['zenoh']:.2f} best, {med['tcp'] / med['zenoh']:.2f} median "
          f"(target >= 0.5)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
