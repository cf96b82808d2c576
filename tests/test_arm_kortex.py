"""The Kortex bridge backend against the kortex_api test double (tests/doubles/kortex_api)."""

from __future__ import annotations

import asyncio
import math
import re
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from woundscan.core.errors import DeviceDisconnected
from woundscan.drivers.kinova.pb import arm_pb2 as pb
from woundscan.drivers.kinova.kortex_backend import MIN_WAYPOINT_DURATION_S, START_WAYPOINT_DURATION_S, resample, wrap_pi
from woundscan.drivers.kinova.server import BackendRejected, ArmServerConfig, ArmServiceHost
from woundscan.core.trajectory import GateBypassError, JointTrajectory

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
    from woundscan.drivers.kinova.kortex_backend import KortexBackend, KortexConfig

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
    np.testing.assert_allclose(s.q, np.radians([-10, 15, 180, -130, 10, 55, 90]), atol=1e-9)  # (−π, π]
    assert s.arm_state == "ARM_STATE_READY" and not s.executing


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
    # waypoint 0 (the start, reached from the measured pose) gets ros_kortex's 0.5 s, the rest 1 s evenly
    assert durations[0] == START_WAYPOINT_DURATION_S and len(durations) == 21
    np.testing.assert_allclose(durations[1:], 0.05)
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
    ("limit", "REASON_JOINT_LIMIT"),
    ("servo", "REASON_WRONG_SERVOING_MODE"),
    ("start", "REASON_CONTROL_WRONG_STARTING_POINT"),
    ("fault", "REASON_ROBOT_IN_FAULT"),
])
def test_rejections_map_kortex_codes(backend, device, kortex_double, script, reason):
    from kortex_api.autogen.messages import Common_pb2, Errors_pb2

    q0 = measured(backend)
    tr = quintic(q0, q0 + 0.1, 1.0)
    if script == "speed":  # 60° on J5 in 1 s: 112 °/s peak > 70 °/s (its acceleration, 346 °/s² < 600, is fine)
        tr = quintic(q0, q0 + 60 * DEG * np.eye(7)[4], 1.0)
    elif script == "accel":  # 20° on J1 in 0.5 s: 462 °/s² peak > 290 °/s² (75 °/s < 80 °/s)
        tr = quintic(q0, q0 + 20 * DEG * np.eye(7)[0], 0.5)
    elif script == "limit":  # J2 from 15° to 135° in 4 s, beyond its ±128.9° (slow enough for speed and acceleration)
        tr = quintic(q0, q0 + 120 * DEG * np.eye(7)[1], 4.0)
    elif script == "servo":
        device.execute_error = (Errors_pb2.ERROR_DEVICE, Errors_pb2.WRONG_SERVOING_MODE)
    elif script == "start":
        tr = quintic(q0 + 2 * DEG, q0 + 0.1, 1.0)
    else:
        device.arm_state = Common_pb2.ARMSTATE_IN_FAULT
    with pytest.raises(BackendRejected) as e:
        backend.begin_trajectory(tr, Events())
    assert pb.ReasonCode.Name(e.value.reason) == reason
    text = e.value.text
    if script == "servo":
        assert "ERROR_DEVICE/WRONG_SERVOING_MODE" in text and not device.subscribers
    # the refusal names the waypoint (and its trajectory time), the joint, the value and the limit
    elif script == "speed":
        assert re.search(r"INVALID_JOINT_SPEED at waypoint \d+ \(t = 0\.\d+ s\), J5: -?\d+\.?\d* °/s, "
                         r"permitted -70 … 70 °/s", text), text
    elif script == "accel":
        assert re.search(r"INVALID_JOINT_ACCELERATION at waypoint \d+ \(t = 0\.\d+ s\), J1: -?\d+\.?\d* °/s², "
                         r"permitted -290 … 290 °/s²", text), text
    elif script == "limit":
        m = re.search(r"INVALID_JOINT_POSITION at waypoint (\d+) \(t = (\d\.\d+) s\), J2: (\d+\.?\d*)°, "
                      r"permitted -128\.9 … 128\.9°", text)
        # the first waypoint past the limit: the quintic reaches 128.9° at 81 % of its 4 s
        assert m and float(m[3]) > 128.9 and 3.0 < float(m[2]) < 3.5, text
        assert float(m[2]) == pytest.approx(int(m[1]) * 0.05)  # waypoint i sits at trajectory time i · 50 ms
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
    backend.begin_trajectory(quintic(q0, q0 + 0.02, 0.3), ev)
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
    assert backend.read_state().arm_state == "ARM_STATE_EMERGENCY_STOPPED"
    with pytest.raises(BackendRejected) as e:
        backend.begin_trajectory(quintic(measured(backend), measured(backend) + 0.1, 1.0), Events())
    assert e.value.reason == pb.REASON_EMERGENCY_STOP
    backend.clear_faults()
    time.sleep(0.03)
    assert backend.read_state().arm_state == "ARM_STATE_READY" and not device.estopped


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
    from woundscan.drivers.kinova.kortex_backend import KortexBackend, KortexConfig

    monkeypatch.setenv("WOUNDSCAN_KORTEX_PASSWORD", "wrong")
    b = KortexBackend(KortexConfig(ip="10.0.0.7"))
    with pytest.raises(DeviceDisconnected, match="kinova-gen3@10.0.0.7: connect: .*INVALID_PASSWORD"):
        b.start()
    assert not device.links
    with pytest.raises(DeviceDisconnected, match="cannot connect"):
        KortexBackend(KortexConfig(ip="10.9.9.9")).start()


async def test_bridge_end_to_end_through_the_arm_server(device, arm_socket):
    from woundscan.drivers.kinova.client import ArmClient, ArmStopped
    from woundscan.drivers.kinova.kortex_backend import KortexBackend, KortexConfig, wrap_pi

    host = ArmServiceHost(KortexBackend(KortexConfig(ip="10.0.0.7")),
                          ArmServerConfig(watchdog_timeout_s=0.5, lease_timeout_s=1.0))
    await host.start(arm_socket)
    issued = set()

    class Gate:
        def verify(self, tr):
            if id(tr) not in issued:
                raise GateBypassError("not issued")

    c = ArmClient(arm_socket, Gate())
    try:
        await c.connect(5.0)
        assert c.info.backend == "kortex" and c.info.device == "kinova-gen3@10.0.0.7"
        s = await c.wait_state()
        tr = quintic(s.q, s.q + 0.2, 1.0)
        issued.add(id(tr))
        res = await c.execute(tr)
        assert np.max(np.abs(wrap_pi(res.final_positions_rad - (s.q + 0.2)))) < 0.5 * DEG
        cal = await c.camera_calibration()
        assert cal.depth.width == 480
        from woundscan.drivers.kinova.client import ArmError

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


# --- issue 15: the bridge as Kinova's API requires ------------------------------------------------

def test_wrap_pi_is_minus_pi_exclusive_pi_inclusive():
    a = np.array([np.pi, -np.pi, 3 * np.pi, -3 * np.pi, 0.0, 2 * np.pi, np.pi / 2, -np.pi / 2, -np.pi + 1e-9])
    np.testing.assert_allclose(wrap_pi(a), [np.pi, np.pi, np.pi, np.pi, 0.0, 0.0, np.pi / 2, -np.pi / 2,
                                            -np.pi + 1e-9], atol=1e-12)
    x = np.random.default_rng(3).uniform(-20, 20, 10000)
    w = wrap_pi(x)
    assert np.all(w > -np.pi) and np.all(w <= np.pi)
    np.testing.assert_allclose(np.cos(w), np.cos(x), atol=1e-9)
    np.testing.assert_allclose(np.sin(w), np.sin(x), atol=1e-9)


@pytest.mark.parametrize("T", [0.02, 0.05, 0.0501, 0.26, 1.0, 1.001, 2.999, 7.3])
def test_waypoint_durations_are_positive_and_have_no_short_last_interval(backend, device, T):
    q0 = measured(backend)
    tr = quintic(q0, q0 + min(0.3 * T**2, 0.1), T)  # peak acceleration 1.7 rad/s², within every joint's limit
    t, q = resample(tr, 0.05)
    intervals = np.diff(t)
    assert t[0] == 0.0 and t[-1] == pytest.approx(T)
    np.testing.assert_allclose(intervals, intervals[0], rtol=1e-9)  # equal intervals, the last one too
    assert intervals.max() <= 0.05 + 1e-12 and (T <= 0.05 or intervals.min() > 0.025)
    np.testing.assert_allclose(q[[0, -1]], tr.q[[0, -1]])
    wl, times = backend.waypoint_list(tr)
    d = np.array([w.angular_waypoint.duration for w in wl.waypoints])
    assert d[0] == START_WAYPOINT_DURATION_S and np.all(d >= MIN_WAYPOINT_DURATION_S)
    np.testing.assert_allclose(times, t)
    report = device.validate_waypoint_list(wl)
    assert not report.trajectory_error_report.trajectory_error_elements


def test_trajectory_shorter_than_the_kortex_minimum_is_refused_before_the_arm(backend, device):
    q0 = measured(backend)
    with pytest.raises(BackendRejected, match="5.0 ms trajectory.*under 10 ms") as e:
        backend.begin_trajectory(quintic(q0, q0 + 1e-4, 0.005, dt=0.0005), Events())
    assert e.value.reason == pb.REASON_INVALID_TRAJECTORY and "ValidateWaypointList" not in device.calls


@pytest.mark.parametrize("names, reason", [
    (("INVALID_JOINT_SPEED", "INVALID_SPEED"), "REASON_INVALID_JOINT_SPEED"),
    (("LARGE_SPEED",), "REASON_INVALID_JOINT_SPEED"),
    (("INVALID_JOINT_ACCELERATION", "INVALID_ACCELERATION"), "REASON_INVALID_JOINT_ACCELERATION"),
    (("INVALID_JOINT_POSITION", "JOINT_POSITION_LIMIT"), "REASON_JOINT_LIMIT"),
    (("TRAJECTORY_ALREADY_RUNNING", "ALREADY_RUNNING"), "REASON_BUSY"),
    (("WRONG_MODE",), "REASON_WRONG_SERVOING_MODE"),
    (("WRONG_STARTING_POINT",), "REASON_CONTROL_WRONG_STARTING_POINT"),
    (("WRONG_STARTING_SPEED",), "REASON_WRONG_STARTING_SPEED"),
    (("INVALID_DURATION",), "REASON_INVALID_TRAJECTORY"),
    (("INVALID_TRAJECTORY_SIZE", "LARGE_SIZE"), "REASON_INVALID_TRAJECTORY"),
    (("JOINT_NO_MOTION", "ZERO_DISTANCE"), "REASON_INVALID_TRAJECTORY"),
    (("ACTUATOR_COUNT_MISMATCH",), "REASON_INVALID_TRAJECTORY"),
])
def test_trajectory_errors_map_by_number_whichever_alias_name_returns(kortex_double, monkeypatch, names, reason):
    from types import SimpleNamespace

    from kortex_api.autogen.messages import Base_pb2

    from woundscan.drivers.kinova.kortex_backend import trajectory_error

    k = SimpleNamespace(Base_pb2=Base_pb2)
    numbers = {Base_pb2.TrajectoryErrorType.Value("TRAJECTORY_ERROR_TYPE_" + n) for n in names}
    assert len(numbers) == 1  # current and deprecated name share the number
    number = numbers.pop()
    e = Base_pb2.TrajectoryErrorElement(error_type=number, index=4, waypoint_index=3, error_value=91.25,
                                        min_value=-70.0, max_value=70.0, message="from the arm")
    for name in names:  # Name() returning either alias (it depends on the protobuf build) changes nothing
        monkeypatch.setattr(Base_pb2.TrajectoryErrorType, "Name", lambda v, n=name: "TRAJECTORY_ERROR_TYPE_" + n)
        got, text = trajectory_error(k, e, np.array([0.0, 0.05, 0.1, 0.15]))
        assert pb.ReasonCode.Name(got) == reason
        assert text.startswith(f"{name} at waypoint 3 (t = 0.150 s)") and "91.25" in text and "from the arm" in text
    monkeypatch.undo()
    got, text = trajectory_error(k, Base_pb2.TrajectoryErrorElement(error_type=99), None)
    assert got == pb.REASON_INVALID_TRAJECTORY and text.startswith("TrajectoryErrorType 99 at waypoint 0")


def test_preprocess_abort_fetches_and_reports_the_trajectory_error_report(backend, device):
    from kortex_api.autogen.messages import Base_pb2

    # ValidateWaypointList passes, then the arm refuses the list while preprocessing it
    device.preprocess_errors = [(Base_pb2.TRAJECTORY_ERROR_TYPE_INVALID_JOINT_SPEED, 4, 4, "from the arm",
                                 91.25, -70.0, 70.0)]
    q0 = measured(backend)
    ev = Events()
    backend.begin_trajectory(quintic(q0, q0 + 0.1, 1.0), ev)
    last = ev.last()
    assert last.phase == pb.EXECUTION_PHASE_ABORTED and last.reason == pb.REASON_INVALID_JOINT_SPEED
    assert last.text == ("Kortex ACTION_PREPROCESS_ABORT: INVALID_JOINT_SPEED at waypoint 4 (t = 0.200 s), J5: "
                         "91.25 °/s, permitted -70 … 70 °/s (from the arm)")
    assert device.calls.count("GetTrajectoryErrorReport") == 1 and not device.executed
    assert ev.phases() == ["EXECUTION_PHASE_ABORTED"] and not backend.is_executing()
    device.wait_idle()
    import time
    deadline = time.monotonic() + 2.0
    while device.subscribers and time.monotonic() < deadline:
        time.sleep(0.01)
    assert not device.subscribers


def test_limits_include_the_arms_angular_trajectory_soft_limits(device):
    from woundscan.drivers.kinova.kortex_backend import KortexBackend, KortexConfig

    device.soft_speed_limits_deg_s = [40.0] * 7
    device.soft_accel_limits_deg_s2 = [100.0] * 4 + [900.0] * 3  # above the hard 600 on J5-J7: the hard wins
    b = KortexBackend(KortexConfig(ip="10.0.0.7"))
    b.start()
    try:
        info = b.info()
        np.testing.assert_allclose(info.velocity_max_rad_s, np.radians([40.0] * 7))
        np.testing.assert_allclose(info.acceleration_max_rad_s2, [np.radians(100)] * 4 + [9.99] * 3)
    finally:
        b.close()


async def test_move_through_the_arm_server_cli_on_the_double(tmp_path, arm_socket):
    """`arm-server --backend kortex` (server_main, as `woundscan arm-server` runs it) in its own process, with
    the double installed there: a move completes, a too-fast one comes back REASON_INVALID_JOINT_SPEED
    (from the server's own check, which stands in front of the bridge too)."""
    import os
    import signal

    from woundscan.drivers.kinova.client import ArmClient, ArmRejected

    cfg = tmp_path / "arm.toml"
    cfg.write_text('[kortex]\nip = "127.0.0.1"\ncompletion_margin_s = 2.0\n')
    child = ("import sys; sys.path.insert(0, sys.argv[1]); import kortex_api._device as d; "
             "d.install('127.0.0.1', playback_speed=2.0); from woundscan.drivers.kinova import server_main; "
             "sys.exit(server_main.main(sys.argv[2:]))")
    env = dict(os.environ, WOUNDSCAN_KORTEX_USERNAME="admin", WOUNDSCAN_KORTEX_PASSWORD="admin")
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-c", child, DOUBLES, "arm-server", "--backend", "kortex", "--listen", arm_socket,
        "--config", str(cfg), stdout=asyncio.subprocess.PIPE, env=env, cwd=str(Path(__file__).parents[1]))
    c = None
    try:
        line = (await asyncio.wait_for(proc.stdout.readline(), 30.0)).decode()
        assert line.startswith(f"ARM-SERVER READY {arm_socket} backend=kortex"), line
        issued = set()

        class Gate:
            def verify(self, tr):
                if id(tr) not in issued:
                    raise GateBypassError("not issued")

        c = ArmClient(arm_socket, Gate())
        await c.connect(10.0)
        s = await c.wait_state()
        tr = quintic(s.q, s.q + 0.2, 1.0)
        issued.add(id(tr))
        res = await c.execute(tr)
        assert np.max(np.abs(wrap_pi(res.final_positions_rad - (s.q + 0.2)))) < 0.5 * DEG
        s = await c.wait_state()
        tr = quintic(s.q, s.q + 60 * DEG * np.eye(7)[4], 1.0)  # J5 at 112 °/s peak, over its 70 °/s
        issued.add(id(tr))
        with pytest.raises(ArmRejected) as e:
            await c.execute(tr)
        # the arm server's own check (in front of every backend) refuses it before the bridge sees it;
        # the bridge's mapping of the arm's refusal is tested in process above
        assert e.value.reason == "REASON_INVALID_JOINT_SPEED"
        assert re.search(r"arm server check joint_speed: .*J5 velocity -?\d+\.\d°/s, permitted ±70\.0°/s",
                         str(e.value)), str(e.value)
    finally:
        if c is not None:
            await c.close()
        if proc.returncode is None:
            proc.send_signal(signal.SIGTERM)
        out = (await asyncio.wait_for(proc.stdout.read(), 15.0)).decode()
        rc = await asyncio.wait_for(proc.wait(), 15.0)
    assert rc == 0 and "ARM-SERVER STOPPED" in out
