"""``cmd/recover`` (issue 15.7): an arm left beyond the gate's joint margin is brought back inside by
the operator, over the bus, only with the enabling device held.

Real parts: the simulated bench (arm server process over gRPC, the e-stop device on a pty), the
daemon in this process, an operator's Zenoh client on loopback (scouting off).
"""

from __future__ import annotations

import math
import tempfile
from pathlib import Path

import numpy as np
import pytest
import pytest_asyncio

from woundscan.acquisition.settings import load_config
from woundscan.acquisition.simbench.bench import SimBench
from woundscan.acquisition.station.daemon import Daemon, DaemonState, DeviceSet
from woundscan.acquisition.transport.bus import Bus, BusClient, CommandRejected, loopback_config
from woundscan.drivers.kinova.launcher import free_port
from woundscan.mocks.arm_sim import GEN3_HOME_RAD, GEN3_POSITION_LIMIT_RAD

pytestmark = [pytest.mark.e2e, pytest.mark.asyncio(loop_scope="module")]

DEG = math.pi / 180.0
J6 = 5


@pytest_asyncio.fixture(loop_scope="module", scope="module")
async def station():
    tmp = Path(tempfile.mkdtemp(prefix="woundscan-recover-"))
    port = free_port()
    settings = {
        "sim.scene": "seymour-stage3", "sim.seed": 2, "sim.time_scale": 1.0,
        "station.out_dir": str(tmp / "scans"), "station.name": "recover", "bus.station": "recover",
        "bus.listen": [f"tcp/127.0.0.1:{port}"], "supervisor.require_enabling": True,
        "arm.state_max_age_s": 1.0, "supervisor.loop_lag_limit_s": 1.0, "supervisor.state_max_age_s": 1.0,
    }
    margin = load_config(None, settings).safety.joints.position_margin_rad
    q_start = np.array(GEN3_HOME_RAD, dtype=float)
    q_start[J6] = GEN3_POSITION_LIMIT_RAD[J6] - 0.4 * margin  # beyond the gate's margin, inside the arm's limit
    cfg = load_config(None, {**settings, "sim.arm": {"initial_positions_rad": [float(x) for x in q_start]}})
    bench = SimBench(cfg, tmp / "bench")
    devs = await bench.start()
    daemon = Daemon(cfg, DeviceSet(devs.arm_address, devs.scanner, devs.camera, devs.estop_config, devs.calibration),
                    bus=Bus.from_config(cfg.bus))
    client = BusClient("recover", loopback_config(connect_port=port, mode="client", station="recover"))
    try:
        await daemon.start()
        await client.start(timeout_s=10)
        yield bench, daemon, client, q_start
    finally:
        await client.close()
        await daemon.close()
        await bench.close()


async def test_recover_needs_the_enabling_device_then_brings_the_joint_inside(station):
    bench, daemon, client, q_start = station
    lo, hi = daemon.gate.position_window()
    q = daemon.supervisor.measured_q(1.0)
    assert q[J6] > hi[J6] and daemon.state == DaemonState.READY

    # enabling device released: refused by the gate's recovery rule, nothing moves
    assert bench.estop_command("enable released").startswith("OK")
    with pytest.raises(CommandRejected, match="enabling"):
        await client.command("recover", {"request_id": "op-1"}, timeout_s=20)
    np.testing.assert_allclose(daemon.supervisor.measured_q(1.0), q, atol=2e-3)

    # held in the middle: the joint comes back inside the margin, the others stay where they were
    assert bench.estop_command("enable middle").startswith("OK")
    reply = await client.command("recover", {"request_id": "op-2"}, timeout_s=60)
    assert reply["joints"] == [J6 + 1] and reply["duration_s"] > 0
    q_after = daemon.supervisor.measured_q(1.0)
    assert lo[J6] < q_after[J6] < hi[J6]
    others = np.delete(np.arange(7), J6)
    np.testing.assert_allclose(q_after[others], q[others], atol=2e-3)

    # nothing left to recover: refused, and an ordinary scan start is possible again
    with pytest.raises(CommandRejected, match="nothing to recover"):
        await client.command("recover", {"request_id": "op-3"}, timeout_s=20)
    assert daemon.state == DaemonState.READY
