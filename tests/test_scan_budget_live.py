"""A scan on the simulated bench, in this process, started by ``cmd/start`` over Zenoh: a view
the gate refuses is not taken (issue 15: ``max_views 3`` gave 2 views when one move was refused),
the manifest records the command's budget and who set it, and each view's live frames reach a
monitor while the view is still being registered (they came 2-3 s after capture, behind the
registration and the bundle write)."""

from __future__ import annotations

import asyncio
import contextlib
import os
import time

import pytest
import pytest_asyncio

from woundscan.acquisition.station import scan as scanmod
from woundscan.acquisition.recording.bundle import load_manifest
from woundscan.acquisition.transport.bus import Bus, BusClient, BusTimeout, loopback_config
from woundscan.acquisition.station.daemon import Daemon, DeviceSet
from woundscan.acquisition.settings import load_config
from woundscan.acquisition.simbench.bench import SimBench
from woundscan.drivers.kinova.launcher import free_port
from woundscan.drivers.priority import raise_priority
from woundscan.safety.gate import GateRejection
from conftest import E2E_TIMING

pytestmark = [pytest.mark.e2e, pytest.mark.timeout(400), pytest.mark.asyncio(loop_scope="module")]

TIME_SCALE = 3.0


@pytest_asyncio.fixture(scope="module", loop_scope="module")
async def station(tmp_path_factory):
    """Bench, in-process daemon and a monitor's client. Module-scoped like the fault matrix's: the
    process-wide threads the bench starts (grpc's aio poller) then predate each test's thread check."""
    tmp = tmp_path_factory.mktemp("budget")
    (tmp / "e2e.toml").write_text(E2E_TIMING)
    port = free_port()
    cfg = load_config(tmp / "e2e.toml", {
        "sim.scene": "seymour-stage3", "sim.seed": 1, "sim.time_scale": TIME_SCALE,
        # the watchdog counts sim seconds: 1.5 s keeps bench.toml's 0.5 s of wall time
        "sim.arm_server": {"watchdog_timeout_s": 0.5 * TIME_SCALE, "lease_timeout_s": 2.0 * TIME_SCALE},
        "station.out_dir": str(tmp / "scans"), "station.name": "budget", "bus.station": "budget",
        "bus.listen": [f"tcp/127.0.0.1:{port}"],
        # as in the fault matrix: this test is about views and frame order, and on the shared host
        # other suites' arm servers (SCHED_RR) stalled this loop 0.8-3 s, past bench.toml's 0.5 s
        # (1 s is the most the supervisor allows)
        "arm.state_max_age_s": 1.0, "supervisor.loop_lag_limit_s": 1.0, "supervisor.state_max_age_s": 1.0,
        "scan.scan_timeout_s": 20.0})
    # the daemon runs inside this test process: give it the priority `woundscan daemon` asks for
    nice_before = os.getpriority(os.PRIO_PROCESS, 0)
    raise_priority(-10, "budget-test daemon")
    bench = SimBench(cfg, tmp / "bench")
    daemon = client = None
    try:
        devs = await bench.start()
        daemon = Daemon(cfg, DeviceSet(devs.arm_address, devs.scanner, devs.camera, devs.estop_config,
                                       devs.calibration), bus=Bus.from_config(cfg.bus))
        await daemon.start()
        client = BusClient("budget", loopback_config(connect_port=port, mode="client", station="budget"))
        await client.start(timeout_s=10)
        yield cfg, daemon, client
    finally:
        if client is not None:
            await client.close()
        if daemon is not None:
            await daemon.close()
        await bench.close()
        with contextlib.suppress(OSError):
            for tid in os.listdir("/proc/self/task"):
                os.setpriority(os.PRIO_PROCESS, int(tid), nice_before)


async def test_refused_view_leaves_the_budget_and_live_frames_precede_registration(station, monkeypatch):
    cfg, daemon, client = station

    # the gate refuses the move to view 2 (as it refused a standoff of exactly 0.400 m): nothing moves
    moves, gate_refused = [0], [0]
    real_gated = scanmod.gated_trajectory

    def gated(ctx, q_from, q_to, skin_points, label, **kw):
        moves[0] += 1
        if moves[0] == 2:
            raise GateRejection("standoff", 0.0, {"standoff_m": 0.4}, "scanner 0.400 m from the skin (test)")
        try:
            return real_gated(ctx, q_from, q_to, skin_points, label, **kw)
        except GateRejection:  # the real gate may refuse a view too (seen: a keep-out graze): another is planned
            gate_refused[0] += 1
            raise

    monkeypatch.setattr(scanmod, "gated_trajectory", gated)
    # when the worker process registers each view: live frames must arrive inside that window
    registering: list[tuple[float, float]] = []
    real_add_view = daemon.compute.add_view

    async def add_view(*a, **kw):
        t0 = time.monotonic()
        out = await real_add_view(*a, **kw)
        registering.append((t0, time.monotonic()))
        return out

    monkeypatch.setattr(daemon.compute, "add_view", add_view)

    arrived: dict[str, list[float]] = {"scanner/cloud": [], "camera/color": []}
    subs = [client.subscribe(t, capacity=64, callback=lambda _m, t=t: arrived[t].append(time.monotonic()))
            for t in arrived]
    try:
        deadline = time.monotonic() + 10
        while True:  # the queryable's declaration reaches the client asynchronously
            try:
                result = await client.command("start", {"max_views": 3, "request_id": "op-7"}, timeout_s=1.0)
                break
            except BusTimeout:
                assert time.monotonic() < deadline, "cmd/start never answered"
        outcome = await asyncio.wait_for(daemon._scan_task, 300)
    finally:
        for s in subs:
            s.close()
    assert result["scan_id"] == outcome.scan_id

    # three views taken although one move was refused; the refused one is not among them
    assert outcome.reason == "view_budget", (outcome.reason, outcome.fault)
    assert moves[0] == 4 + gate_refused[0], (moves, gate_refused)  # views 1, 2 (refused), 2, 3
    assert len(outcome.views) + outcome.rejected_views == 3
    manifest = load_manifest(outcome.bundle_dir)
    assert len(manifest["views"]) == 3
    assert manifest["budget"] == {
        "max_views": 3, "max_views_set_by": "cmd/start (request_id op-7)",
        "time_budget_s": cfg.planner.time_budget_s, "time_budget_s_set_by": "config planner.time_budget_s",
        "views_taken": 3, "views_refused_by_gate": 1 + gate_refused[0]}

    # each view's live cloud and colour image arrived while that view was still registering
    assert len(registering) == 3
    for topic, times in arrived.items():
        for k, (t0, t1) in enumerate(registering):
            assert any(t0 <= t < t1 for t in times), \
                f"{topic}: no live frame of view {k + 1} during its registration ({t1 - t0:.2f} s); " \
                f"arrivals {[round(t - t0, 2) for t in times]} s after it began"
