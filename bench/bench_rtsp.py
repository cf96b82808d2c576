"""Vision-module RTSP decode: latency (served capture time → decoded frame in our ring) and throughput.

The sim server (``mocks/rtsp_server.py``, its own process) serves the vision-module simulator's
frames — colour 1280×720 H.264 (x264enc zerolatency), depth 480×270 GRAY16_LE (rtpgstpay) — and
``RtspVisionCamera`` decodes them; the latency of each frame is its arrival in the ring minus the
sender's capture time carried by RTCP SR (both on this host's clock). Pairs/s is what a consumer
calling ``capture()`` in a loop gets.

Baseline, same run: the same frames pushed at the same rate through an in-process
``appsrc ! appsink`` pipeline per stream (no RTSP, no codec, no network) — what GStreamer + the
Python callback cost on their own. Ratios are RTSP / baseline.

    .venv/bin/python -m bench.bench_rtsp [--seconds 5] [--fps 30] [--frames-from frames.npz]
"""

from __future__ import annotations

import argparse
import asyncio
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _stats(lat: list[float]) -> str:
    if not lat:
        return "no frames"
    a = np.asarray(lat) * 1e3
    return f"median {np.median(a):6.2f} ms, p95 {np.percentile(a, 95):6.2f} ms"


async def bench_rtsp(port: int, seconds: float) -> dict:
    from woundscan.core.errors import DeviceTimeout
    from woundscan.drivers.realsense.config import RtspCameraConfig
    from woundscan.drivers.realsense.rtsp import RtspVisionCamera

    cam = RtspVisionCamera(RtspCameraConfig(host=f"127.0.0.1:{port}"))
    lat: dict[str, list[float]] = {"color": [], "depth": []}
    counting = threading.Event()

    def listen(kind, f):
        if counting.is_set() and f.t_sender is not None:
            lat[kind].append(f.t_arrival - f.t_sender)

    cam.add_listener(listen)
    await cam.connect(timeout_s=30)
    try:
        src = {k: s.timestamp_source for k, s in cam.status().items()}
        counting.set()
        t0 = time.perf_counter()
        pairs, last_id, misses = 0, None, []
        while time.perf_counter() - t0 < seconds:
            try:
                f = await cam.capture(timeout_s=2.0, max_age_s=0.5)
            except DeviceTimeout as e:  # a loaded host: the encoder falls behind; report, do not abort
                misses.append(e.detail)
                continue
            if f.depth_timestamp != last_id:
                pairs += 1
                last_id = f.depth_timestamp
            await asyncio.sleep(0.002)
        dt = time.perf_counter() - t0
        counting.clear()
    finally:
        await cam.close()
    return {"lat": lat, "fps": {k: len(v) / dt for k, v in lat.items()}, "pairs_per_s": pairs / dt, "source": src,
            "misses": misses}


def bench_baseline(colors, depths, fps: float, seconds: float) -> dict:
    """The same frames at the same rate through appsrc ! appsink (one pipeline per stream)."""
    from woundscan.drivers.realsense.gst import require_gst

    Gst = require_gst()[0]
    h, w, _ = colors[0].shape
    dh, dw = depths[0].shape
    specs = {"color": (f"video/x-raw,format=RGB,width={w},height={h},framerate={round(fps)}/1", colors, 3),
             "depth": (f"video/x-raw,format=GRAY16_LE,width={dw},height={dh},framerate={round(fps)}/1", depths, 2)}
    lat: dict[str, list[float]] = {"color": [], "depth": []}
    pushed_at: dict[str, dict[int, float]] = {"color": {}, "depth": {}}
    pipes, srcs = {}, {}
    for kind, (caps, frames, bpp) in specs.items():
        p = Gst.parse_launch(f"appsrc name=src is-live=true format=time caps={caps} ! "
                             f"appsink name=sink max-buffers=1 drop=true sync=false emit-signals=true")

        def on_sample(sink, kind=kind, bpp=bpp, frames=frames):
            s = sink.emit("pull-sample")
            b = s.get_buffer()
            ok, mi = b.map(Gst.MapFlags.READ)
            np.frombuffer(mi.data, dtype=np.uint8).copy()  # the same copy the driver makes (timed, not kept)
            b.unmap(mi)
            t = pushed_at[kind].pop(b.offset, None)
            if t is not None:
                lat[kind].append(time.time() - t)
            return Gst.FlowReturn.OK

        p.get_by_name("sink").connect("new-sample", on_sample)
        p.set_state(Gst.State.PLAYING)
        pipes[kind], srcs[kind] = p, p.get_by_name("src")
    period = 1.0 / fps
    t0 = time.perf_counter()
    k = 0
    while time.perf_counter() - t0 < seconds:
        for kind, (caps, frames, bpp) in specs.items():
            buf = Gst.Buffer.new_wrapped(frames[k % len(frames)].tobytes())
            buf.offset = k
            buf.pts = int(k * period * 1e9)
            pushed_at[kind][k] = time.time()
            srcs[kind].emit("push-buffer", buf)
        k += 1
        time.sleep(max(0.0, t0 + k * period - time.perf_counter()))
    dt = time.perf_counter() - t0
    time.sleep(0.1)
    for p in pipes.values():
        p.set_state(Gst.State.NULL)
    return {"lat": lat, "fps": {kk: len(v) / dt for kk, v in lat.items()}}


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="bench_rtsp", description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--frames-from", default=None, help=".npz from `python -m woundscan.mocks.rtsp_server --dump`")
    args = ap.parse_args(argv)
    try:
        from woundscan.drivers.realsense.gst import require_gst

        require_gst(rtsp_server=True)
    except Exception as e:  # a bench host without GStreamer: say so, do not fail `make bench`
        print(f"bench_rtsp: skipped: {e}")
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        dump = Path(args.frames_from) if args.frames_from else Path(tmp) / "frames.npz"
        port = _free_port()
        cmd = [sys.executable, "-m", "woundscan.mocks.rtsp_server", "--port", str(port), "--fps", str(args.fps)]
        cmd += ["--frames-from", str(dump)] if args.frames_from else ["--dump", str(dump)]
        srv = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, text=True)
        try:
            line = srv.stdout.readline()
            if not line.startswith("READY"):
                print(f"bench_rtsp: server did not start: {line!r}")
                return 1
            with np.load(dump) as z:
                colors, depths = list(z["color"]), list(z["depth"])
            print(f"served: colour {colors[0].shape[1]}x{colors[0].shape[0]} H.264, depth "
                  f"{depths[0].shape[1]}x{depths[0].shape[0]} GRAY16_LE, {args.fps:g} fps, {args.seconds:g} s each")
            r = asyncio.run(bench_rtsp(port, args.seconds))
        finally:
            srv.kill()
            srv.wait(10)
            srv.stdout.close()
    b = bench_baseline(colors, depths, args.fps, args.seconds)
    print(f"timestamps: {r['source']}")
    for kind in ("color", "depth"):
        rl, bl = r["lat"][kind], b["lat"][kind]
        ratio = (np.median(rl) / np.median(bl)) if rl and bl else float("nan")
        print(f"{kind:>6} RTSP:     {_stats(rl)}, {r['fps'][kind]:5.1f} fps")
        print(f"{kind:>6} baseline: {_stats(bl)}, {b['fps'][kind]:5.1f} fps   (appsrc ! appsink, same frames)")
        print(f"{kind:>6} ratio RTSP/baseline: latency {ratio:.1f}x, throughput "
              f"{r['fps'][kind] / max(b['fps'][kind], 1e-9):.2f}x")
    print(f"capture() pairs: {r['pairs_per_s']:.1f} /s (served {args.fps:g} /s), {len(r['misses'])} capture "
          f"timeout(s) of 2 s" + (f"; first: {r['misses'][0]}" if r["misses"] else ""))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
