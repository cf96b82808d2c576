"""State-stream latency and jitter of the arm server over gRPC on loopback, at 100 Hz and 1 kHz.

The arm server (sim backend, real time) runs in its own process, as on a station. For every state
message the bench takes ``time.time()`` on receipt minus the message's ``capture_time_s`` (same host,
same clock). Baseline, measured in the same run: a raw TCP socket echo of the same message size and
rate through another process (one-way latency = round trip / 2).

    python -m bench.bench_arm_stream [--seconds 3] [--rates 100,1000] [--realtime 10]

``--realtime P`` runs the server, the echo process and the bench at SCHED_RR priority P (as a station
runs the arm server), so a loaded machine measures the stream rather than the scheduler.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import socket
import struct
import subprocess
import sys
import time

import numpy as np


def _echo_server(port: int) -> None:
    srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    srv.bind(("127.0.0.1", port))
    srv.listen(1)
    print("READY", flush=True)
    conn, _ = srv.accept()
    conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    while True:
        data = conn.recv(65536)
        if not data:
            break
        conn.sendall(data)


def _stats(lat_s: np.ndarray, arrivals_s: np.ndarray, rate_hz: float, seconds: float) -> dict:
    gaps = np.diff(arrivals_s)
    return {"n": int(lat_s.size), "rate_hz": lat_s.size / seconds,
            "p50_ms": float(np.percentile(lat_s, 50) * 1e3), "p99_ms": float(np.percentile(lat_s, 99) * 1e3),
            "max_ms": float(lat_s.max() * 1e3),
            "jitter_ms": float(np.std(gaps - 1.0 / rate_hz) * 1e3) if gaps.size else float("nan"),
            "worst_gap_ms": float(gaps.max() * 1e3) if gaps.size else float("nan")}


def tcp_echo(size: int, rate_hz: float, seconds: float) -> dict:
    from woundscan.drivers.kinova.launcher import free_port

    port = free_port()
    proc = subprocess.Popen([sys.executable, __file__, "--echo-server", str(port)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "READY"
        s = socket.create_connection(("127.0.0.1", port))
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        payload = bytearray(size)
        lat, arr = [], []
        period = 1.0 / rate_hz
        t_end = time.monotonic() + seconds
        next_t = time.monotonic()
        while time.monotonic() < t_end:
            struct.pack_into("d", payload, 0, time.time())
            s.sendall(payload)
            got = 0
            buf = bytearray()
            while got < size:
                chunk = s.recv(size - got)
                buf += chunk
                got += len(chunk)
            now = time.time()
            lat.append((now - struct.unpack_from("d", buf, 0)[0]) / 2.0)
            arr.append(now)
            next_t += period
            time.sleep(max(0.0, next_t - time.monotonic()))
        s.close()
    finally:
        proc.kill()
        proc.wait()
    return _stats(np.array(lat), np.array(arr), rate_hz, seconds)


async def grpc_stream(address: str, rate_hz: float, seconds: float) -> tuple[dict, int]:
    import grpc

    from woundscan.drivers.kinova.pb import arm_pb2 as pb
    from woundscan.drivers.kinova.pb import arm_pb2_grpc as pb_grpc

    async with grpc.aio.insecure_channel(address) as ch:
        call = pb_grpc.ArmStub(ch).StreamState(pb.StateRequest(rate_hz=rate_hz))
        lat, arr, size = [], [], 0
        t_end = None
        async for m in call:
            now = time.time()
            if t_end is None:  # first message: the stream is up, start the clock
                t_end = time.monotonic() + seconds
                size = m.ByteSize()
                continue
            lat.append(now - m.capture_time_s)
            arr.append(now)
            if time.monotonic() >= t_end:
                break
        call.cancel()
    return _stats(np.array(lat), np.array(arr), rate_hz, seconds), size


def _row(name: str, st: dict) -> str:
    return (f"  {name:<22} {st['n']:>6} msgs {st['rate_hz']:>7.1f} Hz  latency p50 {st['p50_ms']:6.3f} ms  "
            f"p99 {st['p99_ms']:6.3f} ms  max {st['max_ms']:7.3f} ms  jitter σ {st['jitter_ms']:6.3f} ms  "
            f"worst gap {st['worst_gap_ms']:6.2f} ms")


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.bench_arm_stream")
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--rates", default="100,1000")
    ap.add_argument("--realtime", type=int, default=None, help="SCHED_RR priority for all processes")
    ap.add_argument("--echo-server", type=int, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.realtime is not None:
        try:  # this process; the children inherit it
            os.sched_setscheduler(0, os.SCHED_RR, os.sched_param(args.realtime))
        except OSError as e:
            print(f"--realtime: not permitted here ({e}); normal scheduling")
    if args.echo_server is not None:
        _echo_server(args.echo_server)
        return 0
    from woundscan.drivers.kinova.launcher import ArmServerProcess

    rates = [float(r) for r in args.rates.split(",")]
    print(f"arm state stream on loopback, {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}, "
          f"{args.seconds:g} s per rate, {'SCHED_RR ' + str(args.realtime) if args.realtime else 'normal scheduling'}")
    server = ArmServerProcess(backend="sim", time_scale=1.0, seed=0, via_cli=False, realtime_priority=args.realtime)
    server.start(timeout_s=60.0)
    try:
        for rate in rates:
            st, size = asyncio.run(grpc_stream(server.address, rate, args.seconds))
            base = tcp_echo(size, rate, args.seconds)
            print(f"{rate:g} Hz, JointState {size} B")
            print(_row("gRPC StreamState", st))
            print(_row("raw TCP echo (1-way)", base))
            print(f"  ratio gRPC / raw TCP: p50 {st['p50_ms'] / base['p50_ms']:.1f}x, "
                  f"p99 {st['p99_ms'] / base['p99_ms']:.1f}x")
    finally:
        server.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
