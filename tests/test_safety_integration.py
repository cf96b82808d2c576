"""The safety layer wired to real processes: the simulated Gen3 arm server (its own process, gRPC on
127.0.0.1), ``ArmClient`` sealed by the real ``TrajectoryGate``, the ``Supervisor`` fed by the
client's state stream, and the e-stop device on a pseudo-terminal.

Rows of the fault-injection matrix that need no daemon: e-stop press mid-move, a stalled state
stream, a blocked joint; plus the gate's seal against a real server.
"""

from __future__ import annotations

import asyncio
import math
import time

import numpy as np
import pytest

from woundscan.mocks.pb import sim_truth_pb2 as sim_pb
from woundscan.drivers.kinova.client import ArmAborted, ArmClient
from woundscan.drivers.kinova.collision import CollisionModel, bench_obstacles
from woundscan.drivers.kinova.launcher import ArmServerProcess
from woundscan.drivers.kinova.motion import MotionLimitsConfig, plan_ptp
from woundscan.core.trajectory import GateBypassError
from woundscan.mocks.estop_sim import EstopSim
from woundscan.safety.estop import EstopConfig, EstopReader
from woundscan.safety.gate import TrajectoryGate
from woundscan.safety.limits import SafetyConfig
from woundscan.safety.supervisor import AcknowledgeRefused, SafetyState, Supervisor, SupervisorConfig, arm_client_states

from arm_fixtures import grpc_aio_engine  # noqa: F401  (autouse: hold grpc.aio's engine, as the arm tests do)
from sim_truth import Truth

DEG = math.pi / 180
TIME_SCALE = 4.0
# slow enough for the 250 mm/s patient-zone limit on these moves
LIMITS = MotionLimitsConfig(speed_scale=0.3)
DELTA = np.array([0.15, -0.10, 0.10, 0.15, -0.15, 0.10, 0.20])


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    # the server's keep-alive watchdog is not under test here (tests/test_arm_integration.py covers
    # it): 2 s of backend time, 0.5 s wall at this time scale, so a loaded host does not trip it
    cfg = tmp_path_factory.mktemp("arm") / "arm.toml"
    cfg.write_text("[server]\nwatchdog_timeout_s = 2.0\nlease_timeout_s = 4.0\n")
    proc = ArmServerProcess(backend="sim", time_scale=TIME_SCALE, seed=5, via_cli=False, config=cfg)
    proc.start(timeout_s=60.0)
    yield proc
    proc.stop()
    proc.close()


@pytest.fixture
async def rig(server, kin):
    """Gate + client + e-stop + supervisor, as the daemon will wire them."""
    gate = TrajectoryGate(SafetyConfig(), kin, CollisionModel(kin, bench_obstacles()))
    client = ArmClient(server.address, gate, client_name="safety-test", state_rate_hz=100.0)
    await client.connect(timeout_s=10.0)
    if (await client.wait_state()).arm_state in ("ARM_STATE_IN_FAULT", "ARM_STATE_EMERGENCY_STOPPED"):
        await client.clear_faults()
    sim = EstopSim().start()
    reader = EstopReader(EstopConfig(port=sim.port, heartbeat_timeout_s=0.3))
    await reader.open()

    async def stop_arm(reason: str) -> None:
        await client.stop(timeout_s=1.0)

    # state age limited to 500 ms (not 100 ms): these tests are about the wiring, on a shared host
    sup = Supervisor(SupervisorConfig(state_max_age_s=0.5, loop_lag_limit_s=0.5), stop_arm,
                     arm_states=arm_client_states(client), estop_events=reader.subscribe())
    sup.add_stop_listener(gate.revoke_all)
    await sup.start()
    truth = Truth(server.address)
    t_end = time.monotonic() + 3.0
    while not sup.motion_permitted()[0] and time.monotonic() < t_end:
        await asyncio.sleep(0.01)
    assert sup.motion_permitted() == (True, "")
    try:
        yield gate, client, sim, sup, truth
    finally:
        await sup.close()
        await reader.close()
        sim.close()
        await client.close()
        truth.close()


async def _check(gate: TrajectoryGate, traj, measured):
    # tens of ms of numpy and coal: off the event loop, so the client's keep-alives stay on time
    return await asyncio.to_thread(gate.check, traj, measured)


def _at_rest(truth: Truth) -> bool:
    return float(np.abs(np.asarray(truth.get().velocities_rad_s)).max()) < 0.01


async def _wait(cond, timeout_s: float) -> bool:
    t_end = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > t_end:
            return False
        await asyncio.sleep(0.005)
    return True


def _target(q: np.ndarray) -> np.ndarray:
    home = np.array([0.0, 15 * DEG, math.pi, -130 * DEG, 0.0, 55 * DEG, math.pi / 2])
    return home if np.abs(q - home).max() > 0.05 else home + DELTA


async def test_gate_issued_move_runs_on_the_arm_server_and_a_forged_one_never_does(rig):
    gate, client, sim, sup, truth = rig
    q0 = sup.measured_q()
    forged = plan_ptp(q0, _target(q0), LIMITS)
    with pytest.raises(GateBypassError):
        await client.execute(forged)
    await asyncio.sleep(0.05)
    assert _at_rest(truth) and np.abs(np.asarray(truth.get().positions_rad) - q0).max() < 0.01
    traj = await _check(gate, plan_ptp(q0, _target(q0), LIMITS), q0)
    async with sup.motion(traj):
        await client.execute(traj)
    assert sup.state == SafetyState.NORMAL, sup.reason
    assert np.abs(sup.measured_q() - traj.q[-1]).max() < 0.5 * DEG
    with pytest.raises(GateBypassError, match="already executed"):
        await client.execute(traj)


async def test_estop_press_mid_move_stops_the_arm_latches_and_resumes_from_the_measured_pose(rig):
    gate, client, sim, sup, truth = rig
    q0 = sup.measured_q()
    slow = LIMITS
    traj = await _check(gate, plan_ptp(q0, _target(q0), slow), q0)
    spare = await _check(gate, plan_ptp(q0, _target(q0), slow, dt=0.002), q0)  # issued before the stop
    sup.begin_motion(traj)
    task = asyncio.create_task(client.execute(traj))
    try:
        assert await _wait(lambda: float(np.abs(np.asarray(truth.get().velocities_rad_s)).max()) > 0.05, 5.0)
        sim.press()
        t_press = time.monotonic()
        with pytest.raises(ArmAborted):
            await asyncio.wait_for(task, 5.0)
    finally:
        sup.end_motion()
        if not task.done():
            task.cancel()
    assert sup.state == SafetyState.SAFE and sup.fault_log[0].rule == "pressed"
    assert await _wait(lambda: _at_rest(truth), 2.0)
    assert time.monotonic() - t_press < 2.0
    assert gate.issued_count == 0
    with pytest.raises(GateBypassError):
        gate.verify(spare)  # revoked by the stop: an old plan cannot run after the resume
    with pytest.raises(AcknowledgeRefused, match="pressed"):
        sup.acknowledge("nurse B")
    sim.release()
    assert await _wait(lambda: "estop.pressed" not in sup.active_causes, 2.0)
    sup.acknowledge("nurse B")
    q1 = sup.measured_q()
    assert np.abs(q1 - q0).max() > 0.01  # the arm stopped part-way
    resume = await _check(gate, plan_ptp(q1, q0, slow), q1)  # planned from the measured pose
    async with sup.motion(resume):
        await client.execute(resume)
    assert sup.state == SafetyState.NORMAL


async def test_stalled_state_stream_stops_the_move(rig):
    gate, client, sim, sup, truth = rig
    q0 = sup.measured_q()
    # slow: the move must still be running when the supervisor notices the silence
    traj = await _check(gate, plan_ptp(q0, _target(q0), MotionLimitsConfig(speed_scale=0.12)), q0)
    sup.begin_motion(traj)
    task = asyncio.create_task(client.execute(traj))
    try:
        assert await _wait(lambda: float(np.abs(np.asarray(truth.get().velocities_rad_s)).max()) > 0.02, 5.0)
        truth.inject(sim_pb.INJECTED_FAULT_STALL_STATE, duration_s=4.0)  # backend time: 1 s wall
        with pytest.raises(ArmAborted):
            await asyncio.wait_for(task, 5.0)
    finally:
        sup.end_motion()
        if not task.done():
            task.cancel()
    assert sup.fault_log[0].rule == "state_stale", [r.rule for r in sup.fault_log]
    assert await _wait(lambda: _at_rest(truth), 2.0)
    assert await _wait(lambda: not sup.active_causes, 3.0)  # the stream came back
    sup.acknowledge("op")


async def test_blocked_joint_stops_the_move(rig):
    gate, client, sim, sup, truth = rig
    q0 = sup.measured_q()
    target = q0.copy()
    target[3] += 0.4 if q0[3] < 0 else -0.4  # 23° of J4, toward the middle of its range
    traj = await _check(gate, plan_ptp(q0, target, LIMITS), q0)
    sup.begin_motion(traj)
    task = asyncio.create_task(client.execute(traj))
    try:
        assert await _wait(lambda: float(np.abs(np.asarray(truth.get().velocities_rad_s)).max()) > 0.05, 5.0)
        truth.inject(sim_pb.INJECTED_FAULT_BLOCK_JOINT, joint=3)
        with pytest.raises(ArmAborted):
            await asyncio.wait_for(task, 5.0)
    finally:
        # as the daemon's supervisor.motion() does: an aborted move is not a completed one (its end
        # pose is not where the arm holds; the arm is watched until it comes to rest)
        sup.end_motion(completed=task.done() and not task.cancelled() and task.exception() is None)
        if not task.done():
            task.cancel()
    assert await _wait(lambda: sup.state == SafetyState.SAFE, 2.0)  # the fault arrives on the state stream
    assert sup.fault_log[0].rule in ("tracking_error", "arm_fault"), [r.rule for r in sup.fault_log]
    assert await _wait(lambda: _at_rest(truth), 2.0)
    await client.clear_faults()
    assert await _wait(lambda: "arm.fault" not in sup.active_causes, 3.0)
    sup.acknowledge("op")
