"""Server host + ArmClient in one process over real gRPC (an owner-only unix socket): handshake, leases, state stream,
typed rejections, staleness, camera calibration."""

from __future__ import annotations

import asyncio
import math

import grpc
import numpy as np
import pytest

from woundscan.core.errors import DeviceBusy
from woundscan.drivers.kinova.pb import arm_pb2 as pb
from woundscan.drivers.kinova.pb import arm_pb2_grpc as pb_grpc
from woundscan.mocks.pb import sim_truth_pb2 as sim_pb
from woundscan.drivers.kinova.client import ArmClient, ArmProtocolMismatch, ArmRejected, ArmStateStale, error_for_reason
from woundscan.drivers.kinova.server import ArmServerConfig, ArmServiceHost
from woundscan.core.trajectory import GateBypassError, JointTrajectory
from woundscan.core.types import VISION_COLOR_1280x720, VISION_DEPTH_480x270
from woundscan.mocks.arm_sim import ArmSimConfig, SimGen3Backend

DEG = math.pi / 180


# module fixtures shared by the arm-service tests (gc freeze, grpc.aio engine hold)
from arm_fixtures import gc_frozen, grpc_aio_engine  # noqa: E402,F401


class Gate:
    def __init__(self):
        self.issued = {}

    def issue(self, tr):
        self.issued[id(tr)] = tr.fingerprint()
        return tr

    def verify(self, tr):
        if self.issued.get(id(tr)) != tr.fingerprint():
            raise GateBypassError("not issued by the gate")


def quintic(q0, q1, T, dt=0.001):
    t = np.linspace(0.0, T, int(round(T / dt)) + 1)
    s = t / T
    d = np.asarray(q1) - np.asarray(q0)
    return JointTrajectory(t, q0 + np.outer(10 * s**3 - 15 * s**4 + 6 * s**5, d),
                           np.outer((30 * s**2 - 60 * s**3 + 30 * s**4) / T, d),
                           np.outer((60 * s - 180 * s**2 + 120 * s**3) / T**2, d))


@pytest.fixture
async def host(arm_socket):
    sim = SimGen3Backend(ArmSimConfig(preprocess_delay_s=0.1), time_scale=4.0, seed=3)
    # the watchdog itself is tested against a separate server process (test_arm_integration); here
    # client and server share one process and a loaded machine must not trip it
    h = ArmServiceHost(sim, ArmServerConfig(watchdog_timeout_s=0.4, lease_timeout_s=0.5))
    assert await h.start(arm_socket) == 0
    h.address = arm_socket
    yield h
    await h.stop()


@pytest.fixture
async def client(host):
    c = ArmClient(host.address, Gate(), client_name="svc-test")
    await c.connect(5.0)
    yield c
    await c.close()


async def test_state_stream_rate_sequence_and_tool_pose(host):
    async with grpc.aio.insecure_channel(host.address) as ch:
        stub = pb_grpc.ArmStub(ch)
        call = stub.StreamState(pb.StateRequest(rate_hz=100))
        msgs = []
        loop = asyncio.get_running_loop()
        t0 = None
        async for m in call:
            msgs.append(m)
            t0 = t0 or loop.time()
            if loop.time() - t0 >= 0.5:
                break
        call.cancel()
        # 100 messages per second of wall time = one every 40 ms of sim time at time scale 4; sim time
        # slows down with a starved host (see arm_sim), so count on the sim clock
        bt = np.array([m.backend_time_s for m in msgs])
        assert len(msgs) >= 10
        assert np.median(np.diff(bt)) == pytest.approx(0.04, abs=0.0015)
        assert abs(len(msgs) - ((bt[-1] - bt[0]) / 0.04 + 1)) <= 3
        seqs = [m.sequence for m in msgs]
        assert seqs == list(range(1, len(msgs) + 1))
        assert all(b.backend_time_s > a.backend_time_s for a, b in zip(msgs, msgs[1:]))
        m = msgs[-1]
        assert len(m.positions_rad) == 7 and m.arm_state == pb.ARM_STATE_READY
        if len(m.tool_pose.m) == 16:  # the kinematic model is there: T_base_flange of the home pose
            T = np.array(m.tool_pose.m).reshape(4, 4)
            np.testing.assert_allclose(T[3], [0, 0, 0, 1])
            assert 0.3 < np.linalg.norm(T[:3, 3]) < 1.2
        with pytest.raises(grpc.aio.AioRpcError) as e:
            async for _ in stub.StreamState(pb.StateRequest(rate_hz=5000)):
                pass
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "5000" in e.value.details()


async def test_protocol_mismatch_is_refused_with_a_clear_error(arm_socket):
    class OldServer(pb_grpc.ArmServicer):
        async def GetInfo(self, request, context):
            return pb.ArmInfo(protocol_version=99, model="future arm", dof=7)

    server = grpc.aio.server()
    pb_grpc.add_ArmServicer_to_server(OldServer(), server)
    server.add_insecure_port(arm_socket)
    await server.start()
    try:
        c = ArmClient(arm_socket, Gate())
        with pytest.raises(ArmProtocolMismatch, match="v99.*v1"):
            await c.connect(3.0)
        assert not c.connected
    finally:
        await server.stop(0)


async def test_one_controller_lease_lapses_without_keepalive(host, client):
    async with grpc.aio.insecure_channel(host.address) as ch:
        stub = pb_grpc.ArmStub(ch)
        refused = await stub.AcquireControl(pb.AcquireControlRequest(client_name="second"))
        assert not refused.granted and refused.reason == pb.REASON_BUSY and "svc-test" in refused.text
        # a wrong token is no controller
        r = await stub.ClearFaults(pb.LeaseRequest(lease_token="f" * 32))
        assert not r.ok and r.reason == pb.REASON_NOT_CONTROLLER
        ups = [u async for u in stub.ExecuteJointTrajectory(pb.ExecuteRequest(lease_token="nope"))]
        assert len(ups) == 1 and ups[0].reason == pb.REASON_NOT_CONTROLLER
        # our client releases control on close; then the second one gets it, and without keep-alives
        # loses it after lease_timeout_s (0.5 s sim = 0.125 s wall)
        await client.close()
        lease = await stub.AcquireControl(pb.AcquireControlRequest(client_name="second"))
        assert lease.granted and lease.watchdog_timeout_s == pytest.approx(0.4)
        await asyncio.sleep(0.4)
        r = await stub.ClearFaults(pb.LeaseRequest(lease_token=lease.lease_token))
        assert not r.ok and r.reason == pb.REASON_NOT_CONTROLLER


async def test_client_refused_busy_and_watch_only_client(host, client):
    other = ArmClient(host.address, Gate(), client_name="other")
    with pytest.raises(DeviceBusy, match="REASON_BUSY"):
        await other.connect(3.0)
    watcher = ArmClient(host.address, Gate(), take_control=False)
    await watcher.connect(3.0)
    try:
        s = await watcher.wait_state()
        tr = watcher._verifier.issue(quintic(s.q, s.q + 0.05, 1.0))
        with pytest.raises(DeviceBusy, match="REASON_BUSY"):
            await watcher.execute(tr)
    finally:
        await watcher.close()


@pytest.mark.parametrize("case, reason", [("fast", "REASON_INVALID_JOINT_SPEED"),
                                          ("offstart", "REASON_CONTROL_WRONG_STARTING_POINT"),
                                          ("jerky", "REASON_INVALID_JOINT_ACCELERATION")])
async def test_rejections_are_typed_and_leave_the_arm_still(host, client, case, reason):
    q0 = (await client.wait_state()).q
    if case == "fast":
        tr = quintic(q0, q0 + np.eye(7)[4] * 1.0, 0.8)
    elif case == "offstart":
        tr = quintic(q0 + 3 * DEG * np.eye(7)[0], q0 + 0.1, 2.0)
    else:
        tr = quintic(q0, q0 + 0.05 * np.eye(7)[1], 0.15)
    with pytest.raises(ArmRejected) as e:
        await client.execute(client._verifier.issue(tr))
    assert e.value.reason == reason and e.value.operation == "execute"
    _, q, dq, state, _ = host.backend.true_state()
    assert state == pb.ARM_STATE_READY and np.max(np.abs(dq)) < 1e-3


async def test_gate_bypass_and_wrong_dof(client):
    q0 = (await client.wait_state()).q
    with pytest.raises(GateBypassError):
        await client.execute(quintic(q0, q0 + 0.1, 1.0))
    tr = client._verifier.issue(quintic(q0[:6], q0[:6] + 0.1, 1.0))
    with pytest.raises(ArmRejected, match="6 joints"):
        await client.execute(tr)
    with pytest.raises(TypeError):
        ArmClient("unix:/nonexistent/arm.sock", None)


async def test_stalled_state_stream_makes_state_stale_then_recovers(host, client):
    assert client.state(max_age_s=0.2).sequence > 0
    host.backend.inject(sim_pb.INJECTED_FAULT_STALL_STATE, 0, 1.2)  # 1.2 s sim = 0.3 s wall
    await asyncio.sleep(0.15)
    with pytest.raises(ArmStateStale, match="ms old"):
        client.state(max_age_s=0.1)
    s = await client.wait_state(timeout_s=2.0)
    assert s.age_s < 0.05  # fresh data, not a replay of the stall
    assert s.backend_time_s >= 1.2
    assert client.state(max_age_s=0.1).sequence >= s.sequence


async def test_execute_completes_in_process(host, client):
    s = await client.wait_state()
    q1 = s.q + np.array([0.1, -0.1, 0.1, 0.1, -0.1, 0.1, 0.1])
    res = await client.execute(client._verifier.issue(quintic(s.q, q1, 1.0)))
    assert np.max(np.abs(res.final_positions_rad - q1)) < 0.5 * DEG
    assert res.elapsed_s == pytest.approx(1.0, abs=0.1)


async def test_camera_calibration_as_vision_config_reports_it(client):
    cal = await client.camera_calibration()
    assert cal.color == VISION_COLOR_1280x720 and cal.depth == VISION_DEPTH_480x270
    np.testing.assert_allclose(cal.T_color_depth[:3, 3], (-0.0275, 0, 0))


def test_reason_codes_map_to_error_types():
    from woundscan.drivers.kinova import client as cl

    cases = {pb.REASON_EMERGENCY_STOP: cl.ArmEstopped, pb.REASON_WATCHDOG: cl.ArmWatchdog,
             pb.REASON_STOPPED: cl.ArmStopped, pb.REASON_FOLLOWING_ERROR: cl.ArmFault,
             pb.REASON_INVALID_JOINT_SPEED: cl.ArmRejected, pb.REASON_BUSY: cl.ArmBusy,
             pb.REASON_TIMEOUT: cl.ArmTimeout, pb.REASON_BACKEND_ERROR: cl.ArmAborted}
    for code, cls in cases.items():
        e = error_for_reason("arm", "execute", code, "why")
        assert type(e) is cls and e.reason == pb.ReasonCode.Name(code) and str(e) == \
            f"arm: execute: {pb.ReasonCode.Name(code)}: why"
    assert type(error_for_reason("arm", "execute", pb.REASON_JOINT_LIMIT, "", started=False)) is cl.ArmRejected
    assert type(error_for_reason("arm", "execute", pb.REASON_JOINT_LIMIT, "", started=True)) is cl.ArmFault


def test_arm_server_cli_rejects_bad_options(tmp_path, capsys):
    from woundscan.drivers.kinova import server_main

    assert server_main.main(["arm-server", "--backend", "kortex", "--time-scale", "4"]) == 1
    assert "--time-scale applies to the sim backend only" in capsys.readouterr().err
    assert server_main.main(["arm-server", "--listen", "localhost"]) == 1
    assert "expected unix:/path/arm.sock or HOST:PORT" in capsys.readouterr().err
    cfg = tmp_path / "arm.toml"
    cfg.write_text("[sim]\ntracking_lag_s = 0.5\n[server]\nwatchdog_timeout_s = 0.1\n")
    assert server_main.main(["arm-server", "--config", str(cfg)]) == 1
    err = capsys.readouterr().err
    assert f"{cfg} [sim]: tracking_lag_s = 0.5: Input should be less than or equal to 0.1" in err
    cfg.write_text("[server]\nwatchdog_timout_s = 0.2\n")
    assert server_main.main(["arm-server", "--config", str(cfg)]) == 1
    assert "watchdog_timout_s: unknown setting" in capsys.readouterr().err


async def test_connect_to_nothing_names_device_and_operation(arm_socket):
    from woundscan.core.errors import DeviceError

    c = ArmClient(arm_socket, Gate(), call_timeout_s=0.3)
    with pytest.raises(DeviceError) as e:
        await c.connect(timeout_s=2.0)
    assert e.value.operation == "connect" and e.value.device.startswith("kinova-arm@unix:")
    assert not c.connected


async def test_connect_times_out_cleanly_when_no_state_arrives(host):
    host.backend.inject(sim_pb.INJECTED_FAULT_STALL_STATE, 0, 4.0)  # 1 s of wall time without state
    c = ArmClient(host.address, Gate())
    from woundscan.core.errors import DeviceTimeout

    with pytest.raises(DeviceTimeout, match="connect"):
        await c.connect(timeout_s=0.3)
    # nothing left running (the leak fixture checks tasks); control was handed back
    c2 = ArmClient(host.address, Gate())
    host.backend.inject(sim_pb.INJECTED_FAULT_NONE, 0, 0.0)
    await c2.connect(timeout_s=3.0)
    assert c2.has_control
    await c2.close()
