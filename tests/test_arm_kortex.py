"""The Kortex bridge backend against the kortex_api test double (tests/doubles/kortex_api)."""

from __future__ import annotations

import asyncio
import gc
import math
import sys
import threading
from pathlib import Path

import grpc
import numpy as np
import pytest

from drivers.errors import DeviceDisconnected
from drivers.kinova._pb import arm_pb2 as pb
from drivers.kinova.server import BackendRejected, ArmServerConfig, ArmServiceHost
from drivers.kinova.trajectory import GateBypassError, JointTrajectory

DOUBLES = str(Path(__file__).parent / "doubles")
DEG = math.pi / 180


# module fixtures shared by the arm-service tests (gc freeze, grpc.aio engine hold)
from arm_fixtures import gc_frozen, grpc_aio_engine  # noqa: E402,F401


@pytest.fixture(scope="module", autouse=True)
def kortex_double():
    sys.path.insert(0, DOUBLES)
    import kortex_api._device as dev_mod

    yield dev_mod
    sys.path.remove(DOUBLES)


def quintic(q0, q1, T, dt=0.001):
    t = np.linspace(0.0, T, int(round(T / dt)) + 1)
    s = t / T
    d = np.asarray(q1) - np.asarray(q0)
    return JointTrajectory(t, q0 + np.outer(10 * s**3 - 15 * s**4 + 6 * s**5, d),
                           np.outer((30 * s**2 - 60 * s**3 + 30 * s**4) / T, d),
                           np.outer((60 * s - 180 * s**2 + 120 * s**3) / T**2, d))


class Events:
    def __init__(self):
        self.items = []
        self.done = threading.Event()

    def __call__(self, ev):
        self.items.append(ev)
        if ev.phase in (pb.EXECUTION_PHASE_COMPLETED, pb.EXECUTION_PHASE_ABORTED):
            self.done.set()

    def phases(self):
        return [pb.ExecutionPhase.Name(e.phase) for e in self.items if e.phase != pb.EXECUTION_PHASE_PROGRESS]

    def last(self):
        assert self.done.wait(10.0), f"no terminal event: {self.phases()}"
        terminal = [e for e in self.items if e.phase in (pb.EXECUTION_PHASE_COMPLETED, pb.EXECUTION_PHASE_ABORTED)]
        assert len(terminal) == 1 and self.items[-1] is terminal[0], self.phases()  # exactly one, and last
        return terminal[0]


@pytest.fixture
def device(kortex_double, monkeypatch):
    monkeypatch.setenv("WOUNDSCAN_KORTEX_USERNAME", "operator")
    monkeypatch.setenv("WOUNDSCAN_KORTEX_PASSWORD", "s3cret")
    dev = kortex_double.install("10.0.0.7", username="operator", password="s3cret", playback_speed=10.0)
    yield dev
    kortex_double.uninstall("10.0.0.7")


@pytest.fixture
def backend(device):
    from drivers.kinova.kortex_backend import KortexBackend, KortexConfig

    b = KortexBackend(KortexConfig(ip="10.0.0.7", completion_margin_s=0.3, preprocess_allowance_s=1.0,
                                   password="not-this-one"))
    b.start()
    yield b
    b.close()
    device.wait_idle()


def measured(b):
    return b.read_state().q


def test_connect_sessions_limits_and_feedback(backend, device):
    assert len(device.session_infos) == 2  # TCP for Base, UDP for BaseCyclic
    for s in device.session_infos:
        assert (s.username, s.password) == ("operator", "s3cret")  # environment wins over the file
        assert s.session_inactivity_timeout == 60000 and s.connection_inactivity_timeout == 2000
    kinds = sorted(type(link).__name__ for link in device.links)
    assert kinds == ["TCPTransport", "UDPTransport"]
    info = backend.info()
    assert info.dof == 7 and info.firmware_version == "2.6.0" and info.backend == "kortex"
    # tighter of the arm's hard limits (80 / 70 °/s, 290 / 600 °/s²) and the configured ones
    np.testing.assert_allclose(info.velocity_max_rad_s, np.minimum([1.3963] * 4 + [1.2218] * 3,
                                                                   np.radians([80] * 4 + [70] * 3)))
    np.testing.assert_allclose(info.acceleration_max_rad_s2, [np.radians(290)] * 4 + [9.99] * 3)
    device.angles = [350.0, 15.0, 180.0, 230.0, 10.0, 55.0, 90.0]
    import time
    time.sleep(0.05)
    s = backend.read_state()
    np.testing.assert_allclose(s.q, np.radians([-10, 15, -180, -130, 10, 55, 90]), atol=1e-9)
    assert s.arm_state == pb.ARM_STATE_READY and not s.executing


def test_execute_success_in_degrees_with_late_preprocess_end(backend, device):
    q0 = measured(backend)
    q1 = q0 + np.array([0.2, -0.1, 0.1, 0.2, -0.2, 0.1, 0.3])
    ev = Events()
    backend.begin_trajectory(quintic(q0, q1, 1.0), ev)
    assert ev.last().phase == pb.EXECUTION_PHASE_COMPLETED
    assert ev.phases() == ["EXECUTION_PHASE_STARTED", "EXECUTION_PHASE_PREPROCESS_END", "EXECUTION_PHASE_COMPLETED"]
    wl = device.executed[-1]
    assert device.servoing_mode == 2  # SINGLE_LEVEL_SERVOING was set
    durations = [w.angular_waypoint.duration for w in wl.waypoints]
    assert durations[0] == 0.0 and sum(durations) == pytest.approx(1.0) and len(durations) == 21
    angles = np.array([list(w.angular_waypoint.angles) for w in wl.waypoints])
    assert angles.min() >= 0.0 and angles.max() < 360.0
    np.testing.assert_allclose(np.radians(angles[-1]), np.mod(q1, 2 * np.pi), atol=1e-9)
    import time
    time.sleep(0.03)  # next feedback sample (200 Hz)
    np.testing.assert_allclose(measured(backend), (q1 + np.pi) % (2 * np.pi) - np.pi, atol=1e-6)
    assert not device.subscribers  # unsubscribed after the end


@pytest.mark.parametrize("script, reason", [
    ("speed", "REASON_INVALID_JOINT_SPEED"),
    ("accel", "REASON_INVALID_JOINT_ACCELERATION"),
    ("servo", "REASON_WRONG_SERVOING_MODE"),
    ("start", "REASON_CONTROL_WRONG_STARTING_POINT"),
    ("fault", "REASON_ROBOT_IN_FAULT"),
])
def test_rejections_map_kortex_codes(backend, device, kortex_double, script, reason):
    from kortex_api.autogen.messages import Base_pb2, Common_pb2, Errors_pb2

    q0 = measured(backend)
    tr = quintic(q0, q0 + 0.1, 1.0)
    if script == "speed":  # 1.2 rad on J1 in 1 s: 129 °/s peak > 80 °/s, the device's own check
        tr = quintic(q0, q0 + 1.2 * np.eye(7)[0], 1.0)
    elif script == "accel":
        device.validation_errors = [(Base_pb2.TRAJECTORY_ERROR_TYPE_INVALID_ACCELERATION, 3, "J2 too fast")]
    elif script == "servo":
        device.execute_error = (Errors_pb2.ERROR_DEVICE, Errors_pb2.WRONG_SERVOING_MODE)
    elif script == "start":
        tr = quintic(q0 + 2 * DEG, q0 + 0.1, 1.0)
    else:
        device.arm_state = Common_pb2.ARMSTATE_IN_FAULT
    with pytest.raises(BackendRejected) as e:
        backend.begin_trajectory(tr, Events())
    assert pb.ReasonCode.Name(e.value.reason) == reason
    if script == "servo":
        assert "ERROR_DEVICE/WRONG_SERVOING_MODE" in e.value.text and not device.subscribers
    assert not backend.is_executing()


def test_abort_notification_carries_the_kortex_reason(backend, device):
    from kortex_api.autogen.messages import Errors_pb2

    device.abort_at = (0.3, Errors_pb2.SAFETY_THRESHOLD_REACHED)
    q0 = measured(backend)
    ev = Events()
    backend.begin_trajectory(quintic(q0, q0 + 0.2, 1.0), ev)
    last = ev.last()
    assert last.phase == pb.EXECUTION_PHASE_ABORTED and last.reason == pb.REASON_SAFETY_THRESHOLD
    assert "SAFETY_THRESHOLD_REACHED" in last.text and not backend.is_executing()


def test_missing_notification_times_out_and_stops(backend, device):
    device.silent = True  # START arrives, then nothing
    q0 = measured(backend)
    ev = Events()
    backend.begin_trajectory(quintic(q0, q0 + 0.05, 0.2), ev)
    last = ev.last()
    assert last.reason == pb.REASON_TIMEOUT and "ACTION_END" in last.text
    assert "Stop" in device.calls and not device.subscribers


def test_stop_and_watchdog_reason_and_emergency_stop_latch(backend, device):
    q0 = measured(backend)
    ev = Events()
    backend.begin_trajectory(quintic(q0, q0 + 0.3, 3.0), ev)
    import time
    time.sleep(0.05)
    backend.stop(pb.REASON_WATCHDOG, "no keep-alive for 120 ms")
    last = ev.last()
    assert last.reason == pb.REASON_WATCHDOG and "keep-alive" in last.text
    device.wait_idle()
    ev = Events()
    backend.begin_trajectory(quintic(measured(backend), measured(backend) + 0.3, 3.0), ev)
    time.sleep(0.05)
    backend.emergency_stop()
    assert ev.last().reason == pb.REASON_EMERGENCY_STOP
    device.wait_idle()
    time.sleep(0.03)
    assert backend.read_state().arm_state == pb.ARM_STATE_EMERGENCY_STOPPED
    with pytest.raises(BackendRejected) as e:
        backend.begin_trajectory(quintic(measured(backend), measured(backend) + 0.1, 1.0), Events())
    assert e.value.reason == pb.REASON_EMERGENCY_STOP
    backend.clear_faults()
    time.sleep(0.03)
    assert backend.read_state().arm_state == pb.ARM_STATE_READY and not device.estopped


def test_camera_calibration_from_vision_config(backend, device):
    cal = backend.camera_calibration()
    assert (cal.color.width, cal.color.height, cal.color.fx) == (1280, 720, pytest.approx(1297.67))
    assert cal.color.distortion[0] == pytest.approx(0.08)
    assert (cal.depth.width, cal.depth.height) == (480, 270)
    np.testing.assert_allclose(cal.T_color_depth[:3, 3], (-0.0275, 0, 0))
    device.vision_present = False
    with pytest.raises(BackendRejected, match="0 vision modules"):
        backend.camera_calibration()


def test_wrong_credentials_name_the_kortex_error(device, monkeypatch):
    from drivers.kinova.kortex_backend import KortexBackend, KortexConfig

    monkeypatch.setenv("WOUNDSCAN_KORTEX_PASSWORD", "wrong")
    b = KortexBackend(KortexConfig(ip="10.0.0.7"))
    with pytest.raises(DeviceDisconnected, match="kinova-gen3@10.0.0.7: connect: .*INVALID_PASSWORD"):
        b.start()
    assert not device.links
    with pytest.raises(DeviceDisconnected, match="cannot connect"):
        KortexBackend(KortexConfig(ip="10.9.9.9")).start()


async def test_bridge_end_to_end_through_the_arm_server(device):
    from drivers.kinova.client import ArmClient, ArmStopped
    from drivers.kinova.kortex_backend import KortexBackend, KortexConfig

    host = ArmServiceHost(KortexBackend(KortexConfig(ip="10.0.0.7")),
                          ArmServerConfig(watchdog_timeout_s=0.5, lease_timeout_s=1.0))
    port = await host.start("127.0.0.1:0")
    issued = set()

    class Gate:
        def verify(self, tr):
            if id(tr) not in issued:
                raise GateBypassError("not issued")

    c = ArmClient(f"127.0.0.1:{port}", Gate())
    try:
        await c.connect(5.0)
        assert c.info.backend == "kortex" and c.info.device == "kinova-gen3@10.0.0.7"
        s = await c.wait_state()
        tr = quintic(s.q, s.q + 0.2, 1.0)
        issued.add(id(tr))
        res = await c.execute(tr)
        assert np.max(np.abs(res.final_positions_rad - (s.q + 0.2))) < 0.5 * DEG
        cal = await c.camera_calibration()
        assert cal.depth.width == 480
        from drivers.kinova.client import ArmError

        device.vision_present = False
        with pytest.raises(ArmError, match="0 vision modules") as e:
            await c.camera_calibration()
        assert not isinstance(e.value, DeviceDisconnected) and e.value.operation == "camera_calibration"
        device.vision_present = True
        import asyncio
        s = await c.wait_state()
        tr = quintic(s.q, s.q + 0.3, 3.0)
        issued.add(id(tr))
        task = asyncio.create_task(c.execute(tr))
        await asyncio.sleep(0.1)
        await c.stop()
        with pytest.raises(ArmStopped):
            await task
    finally:
        await c.close()
        await host.stop()
        device.wait_idle()
