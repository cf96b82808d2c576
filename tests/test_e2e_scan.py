"""End to end: ``woundscan scan`` on the simulated bench, through real processes (the CLI process, its
arm server over gRPC, the sensor and NBV worker processes) and a second Zenoh session on loopback
watching the scan live."""

from __future__ import annotations

import asyncio
import json
import multiprocessing as mp
import os
import subprocess
import sys
import time
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

from woundscan.acquisition.transport.bus import BusClient, loopback_config
from woundscan.drivers.kinova.launcher import free_port
from woundscan.drivers.priority import lower_priority

REPO = Path(__file__).resolve().parents[1]
WOUNDSCAN = [sys.executable, "-m", "woundscan.acquisition.cli"]
E2E_TIME_SCALE = 3.0


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO)
    return env


def _scan_cmd(tmp_path: Path, config: Path, scene: str, port: int, *extra: str) -> list[str]:
    # three times real time: the arm's moves (a third of a scan at real time) take a third of the wall
    # time. The arm server's watchdog counts sim seconds, so 1.5 s keeps bench.toml's 0.5 s of wall time.
    return [*WOUNDSCAN, "scan", "--sim", "--config", str(config), "--scene", scene, "--seed", "1",
            "--time-scale", str(E2E_TIME_SCALE), "--set", f"sim.arm_server.watchdog_timeout_s={0.5 * E2E_TIME_SCALE}",
            "--out", str(tmp_path / "scans"), "--json", str(tmp_path / "summary.json"), "--quiet",
            "--station", "e2e", "--zenoh-listen", f"tcp/127.0.0.1:{port}", *extra]


async def _watch(port: int, stop: asyncio.Event) -> Counter:
    """A second Zenoh session (client of the daemon's peer) counting what it sees live."""
    seen: Counter = Counter()
    cfg = loopback_config(connect_port=port, mode="client", station="e2e")
    client = BusClient("e2e", cfg)
    deadline = time.monotonic() + 60
    while True:  # the daemon's listener comes up a few seconds after the process starts
        try:
            await client.start(timeout_s=2.0)
            break
        except Exception:
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.5)
    subs = {t: client.subscribe(t, capacity=64, callback=lambda m, t=t: seen.update([t]))
            for t in ("status", "joint_states", "scanner/cloud", "model", "camera/color", "nbv/hypotheses")}
    try:
        await stop.wait()
    finally:
        for s in subs.values():
            s.close()
        await client.close()
    return seen


def _reachable_visible(scene_name: str, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """The wound samples and which of them some reachable PhoXi pose can measure (nbv-eval's dense
    reachable-view reference, independent of the scan)."""
    from woundscan.acquisition.simbench.nbv_eval import EvalConfig, SimBench, _wound_geometry, reachable_visible, wound_samples
    from woundscan.mocks.phantoms import resolve_scene

    cfg = EvalConfig(seed=seed)
    scene = resolve_scene(scene_name, seed)
    bench = SimBench(scene, cfg)
    center, normal = _wound_geometry(scene, seed)
    samples = wound_samples(bench.gt, cfg)
    rv, _, _ = reachable_visible(bench, samples, center, normal, cfg)
    return samples, rv


def _coverage_of_reachable_visible(reference: tuple[np.ndarray, np.ndarray], points: np.ndarray) -> dict[str, float]:
    """Coverage at 0.5 / 1 / 2 mm of the wound samples that some reachable PhoXi pose can measure."""
    from woundscan.nbv.metrics import coverage

    samples, rv = reference
    cov = coverage(samples, points, (0.5e-3, 1e-3, 2e-3), mask=rv)
    return dict(zip(("0.5", "1", "2"), (round(float(f), 4) for f in cov.fractions)))


@pytest.mark.slow
@pytest.mark.timeout(900)
@pytest.mark.parametrize("scene", ["seymour-stage3", "vinnie-neuropathic"])
async def test_full_scan_on_the_bench(tmp_path, scene, e2e_timing_config):
    port = free_port()
    proc = await asyncio.create_subprocess_exec(*_scan_cmd(tmp_path, e2e_timing_config, scene, port, "--max-views", "5"),
                                                env=_env(), stdout=asyncio.subprocess.PIPE,
                                                stderr=asyncio.subprocess.PIPE)
    stop = asyncio.Event()
    watcher = asyncio.create_task(_watch(port, stop))
    # The yardstick (16 s of ray casting and IK) is computed while the scan runs, not after it, in a
    # process at nice 19: in this test's own process (nice 0) it starved the bench's renderer (nice
    # 10) on a 2-core CI host, and the scan's first RGB-D capture timed out after 5 s.
    pool = ProcessPoolExecutor(max_workers=1, mp_context=mp.get_context("spawn"), initializer=lower_priority,
                               initargs=(19,))
    reference = asyncio.get_running_loop().run_in_executor(pool, _reachable_visible, scene, 1)
    try:
        out, err = await asyncio.wait_for(proc.communicate(), 800)
    finally:
        stop.set()
        seen = await watcher
        try:
            rv_reference = await reference
        finally:
            pool.shutdown()
    assert proc.returncode == 0, f"scan failed ({proc.returncode}):\n{out.decode()}\n{err.decode()[-4000:]}"
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["completed"], summary
    assert summary["views"] >= 1
    bundle = Path(summary["bundle_dir"])

    # the bundle, read with Open3D and the standard library only
    manifest = json.loads((bundle / "manifest.json").read_text())
    assert manifest["termination_reason"] == summary["reason"]
    assert len(manifest["views"]) == summary["views"] + summary["rejected_views"]
    # the patient's time (issue 18.6): first to last capture, its serial stages and "other" adding up to
    # it, and the view writes (issue 18.4) listed apart as overlapped with the moves
    hold = manifest["patient_hold"]
    assert summary["patient_hold"] == hold  # the --json summary carries it too
    stages = hold["stages_s"]
    assert hold["patient_hold_s"] > 0 and {"move", "acquire", "register", "plan", "other"} <= set(stages), hold
    assert sum(stages.values()) == pytest.approx(hold["patient_hold_s"], abs=0.02), hold
    if len(manifest["views"]) > 1:
        assert [o["stage"] for o in hold["overlapped"]] == ["write"] and hold["overlapped"][0]["inside_s"] > 0, hold
    pcd = o3d.io.read_point_cloud(str(bundle / "cloud.ply"))
    pts = np.asarray(pcd.points)
    # the bundle's cloud is the fused cloud cropped to the detection's volume of interest
    assert 1000 < len(pts) <= summary["fused_points"]
    assert pcd.has_normals() and pcd.has_colors()
    for v in manifest["views"]:
        for f in v["files"].values():
            assert (bundle / f).is_file(), f
        assert (os.stat(bundle / v["files"]["color"]).st_mode & 0o077) == 0  # owner-only
    metrics = summary["metrics"]
    # How the model was placed after each view: the in-scan hand-eye estimate applied, or why not. The
    # bench injects a 1 mm / 0.2° hand-eye error (an uncalibrated station); the estimate needs 4
    # consistent views (nbv/registration.py), so the absolute accuracy hinges on that decision.
    accepted = [v["registration"] for v in manifest["views"] if v["registration"]["accepted"]]
    final = accepted[-1].get("anchor")
    assert final is not None and set(final) >= {"hand_eye_applied", "reason", "inlier_views"}, accepted[-1]
    metrics = {**metrics, "views": summary["views"],
               "anchoring": [(r.get("anchor") or {}).get("reason") or "applied" for r in accepted]}
    # An honest floor on the absolute coverage of the true wound surface (the reachable-visible
    # ceiling is below 100 % for undermined phantoms; nbv-eval reports the share of it).
    assert metrics["coverage@2mm"] >= 0.75, metrics
    # ... and as a share of what the reachable views can see at all (issue #5's yardstick, computed
    # independently of the scan by nbv-eval's dense reachable-view reference)
    rv_cov = _coverage_of_reachable_visible(rv_reference, pts)
    print(f"{scene}: coverage of the reachable-visible wound surface {rv_cov}; anchoring {metrics['anchoring']}")
    if final["hand_eye_applied"]:
        # measured (stage 3, 5 views): 0.15-0.48 mm RMS, 0.80-0.86 of the reachable-visible surface @1 mm
        assert metrics["accuracy_rms_mm"] <= 0.6, metrics
        assert rv_cov["1"] >= 0.78 and rv_cov["2"] >= 0.90, (rv_cov, metrics)  # target 0.95 @1 mm
    else:
        # the model keeps the priors' placement, off by the injected error at the wound (measured
        # 1.3-1.7 mm RMS; neuropathic stops after 3 views), and the bundle says why
        assert final["reason"], final
        assert metrics["accuracy_rms_mm"] <= 2.0, metrics
        assert rv_cov["2"] >= 0.85, (rv_cov, metrics)

    if scene == "seymour-stage3":
        # the live progress figure (issue 18.5) rises with the true coverage and ends within 5 points
        # of it (another shape: tests/test_progress_bench.py)
        from progress_truth import check_progress_tracks_truth

        check_progress_tracks_truth(bundle, scene, tmp_path / "progress.json")

    # the recording: readable with the mcap reader, expected topics and Foxglove schema names,
    # and every message the recorder accepted is in the file
    from mcap.reader import make_reader

    with open(bundle / "recording.mcap", "rb") as f:
        reader = make_reader(f)
        summ = reader.get_summary()
        schemas = {c.topic: summ.schemas[c.schema_id].name for c in summ.channels.values()}
        counts = Counter()
        for _, channel, _ in reader.iter_messages():
            counts[channel.topic] += 1
    assert schemas["scanner/cloud_full"] == "foxglove.PointCloud"
    assert schemas["camera/color_raw"] == "foxglove.RawImage"
    assert schemas["tf"] == "foxglove.FrameTransforms"
    assert schemas["nbv/hypotheses"] == "foxglove.SceneUpdate"
    assert schemas["joint_states"] == "woundscan.JointState"
    assert dict(counts) == summary["recorded"]
    assert counts["scanner/cloud_full"] == len(manifest["views"])
    assert os.stat(bundle / "recording.mcap").st_mode & 0o077 == 0

    # the second Zenoh session saw the scan live
    for topic in ("status", "joint_states", "scanner/cloud", "model", "camera/color"):
        assert seen[topic] > 0, (topic, seen)


@pytest.mark.timeout(120)
def test_bad_inputs_give_one_line_errors(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[planner]\nmax_views = 0\n")
    r = subprocess.run([*WOUNDSCAN, "scan", "--config", str(bad)], env=_env(), capture_output=True, text=True,
                       timeout=100)
    assert r.returncode != 0
    assert "planner.max_views" in r.stderr and len(r.stderr.strip().splitlines()) <= 2, r.stderr
    r = subprocess.run([*WOUNDSCAN, "scan", "--scene", str(tmp_path / "missing.ply")], env=_env(),
                       capture_output=True, text=True, timeout=100)
    assert r.returncode != 0 and "missing.ply" in r.stderr and "does not exist" in r.stderr, r.stderr
    cfg = tmp_path / "hw.toml"
    cfg.write_text('mode = "hardware"\n[arm]\naddress = "127.0.0.1:1"\n')
    r = subprocess.run([*WOUNDSCAN, "scan", "--config", str(cfg)], env=_env(), capture_output=True, text=True,
                       timeout=100)
    assert r.returncode != 0 and "error" in r.stderr, r.stderr
