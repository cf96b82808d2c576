"""The arm server as a real process on its unix socket (``woundscan arm-server --backend sim --time-scale 4``
via the launcher), driven by ``ArmClient`` — and by a separate client process that the tests kill
(SIGKILL) or freeze (SIGSTOP) mid-move to check that the server, with its default 100 ms watchdog,
brings the arm to rest within 300 ms (sim) of the last keep-alive — for a slow move, and at the peak
speed of a move planned with the product's default (not near-patient) motion limits, where the
sim's controlled stop (command ramped down at the joint acceleration limit) takes longest.

Run as a script (``python tests/test_arm_integration.py child ADDRESS``) this file is that client.
"""

from __future__ import annotations

import asyncio
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:  # when run as the child script
    sys.path.insert(0, str(REPO))

from woundscan.core.errors import DeviceBusy  # noqa: E402
from woundscan.drivers.kinova.pb import arm_pb2 as pb  # noqa: E402
from woundscan.mocks.pb import sim_truth_pb2 as sim_pb  # noqa: E402
from woundscan.drivers.kinova.client import (ArmClient, ArmEstopped, ArmFault, ArmStopped)  # noqa: E402
from woundscan.drivers.kinova.launcher import ArmServerProcess  # noqa: E402
from woundscan.core.trajectory import GateBypassError, JointTrajectory  # noqa: E402

DEG = math.pi / 180
HOME = np.array([0.0, 15 * DEG, math.pi, -130 * DEG, 0.0, 55 * DEG, math.pi / 2])
DELTA = np.array([0.25, -0.15, 0.2, 0.2, -0.25, 0.2, 0.3])
TIME_SCALE = 4.0


class _TestGate:
    """Stands in for woundscan.safety.gate in these tests: issues trajectories and verifies the seal."""

    def __init__(self) -> None:
        self._issued: dict[int, bytes] = {}

    def issue(self, tr: JointTrajectory) -> JointTrajectory:
        self._issued[id(tr)] = tr.fingerprint()
        return tr

    def verify(self, tr: JointTrajectory) -> None:
        if self._issued.get(id(tr)) != tr.fingerprint():
            raise GateBypassError("trajectory was not issued by the gate")


def quintic(q0, q1, T, dt=0.001) -> JointTrajectory:
    n = int(round(T / dt))
    t = np.linspace(0.0, T, n + 1)
    s = t / T
    p = 10 * s**3 - 15 * s**4 + 6 * s**5
    v = (30 * s**2 - 60 * s**3 + 30 * s**4) / T
    a = (60 * s - 180 * s**2 + 120 * s**3) / T**2
    d = np.asarray(q1, float) - np.asarray(q0, float)
    return JointTrajectory(t, np.asarray(q0, float) + np.outer(p, d), np.outer(v, d), np.outer(a, d))


def next_target(q: np.ndarray, scale: float = 1.0) -> np.ndarray:
    """The farther of home and home + delta: the tests never wander toward a limit, and every move
    is long enough to be seen moving whatever the previous test left."""
    return max((HOME, HOME + scale * DELTA), key=lambda t: float(np.max(np.abs(t - q))))


# module fixtures shared by the arm-service tests (gc freeze, grpc.aio engine hold)
from arm_fixtures import gc_frozen, grpc_aio_engine  # noqa: E402,F401
from sim_truth import Truth  # noqa: E402


RT_PRIORITY = 10


def _threads(pid: int) -> list[int]:
    try:
        return [int(t) for t in os.listdir(f"/proc/{pid}/task")]
    except OSError:
        return [pid]


def _boost(pid: int | None = None) -> None:
    """Real-time round-robin scheduling for every thread of a process, where permitted: keep-alives
    and the sim's ticks are then not starved by the rest of a loaded 2-core machine. A station runs
    the arm server at real-time priority for the same reason."""
    for tid in _threads(pid or os.getpid()):
        try:
            os.sched_setscheduler(tid, os.SCHED_RR, os.sched_param(RT_PRIORITY))
        except OSError:  # not permitted here: normal scheduling
            pass


@pytest.fixture(scope="module", autouse=True)
def boosted():
    _boost()
    yield
    for tid in _threads(os.getpid()):
        try:
            os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
        except OSError:
            pass


def _start_server(cfg_text: str | None, tmp_path_factory, seed: int,
                  time_scale: float = TIME_SCALE) -> ArmServerProcess:
    cfg = None
    if cfg_text is not None:
        cfg = tmp_path_factory.mktemp("arm") / "arm.toml"
        cfg.write_text(cfg_text)
    # the real CLI entry point, as a user would start it
    proc = ArmServerProcess(backend="sim", time_scale=time_scale, seed=seed, via_cli=True, config=cfg,
                            log_path=os.environ.get("WOUNDSCAN_TEST_ARM_LOG"), realtime_priority=RT_PRIORITY)
    proc.start(timeout_s=60.0)
    return proc


def _stop_server(proc: ArmServerProcess) -> None:
    rc = proc.stop()
    log = proc.log_text()
    proc.close()
    assert rc == 0, log
    assert "ARM-SERVER STOPPED" in log


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    """For the tests driven from this (big, busy) pytest process: a 300 ms watchdog, so that a
    scheduling hiccup here (25 ms of wall time at time scale 4) does not abort a move that the test
    is about. The watchdog itself is tested on ``strict_server`` with its defaults."""
    proc = _start_server("[server]\nwatchdog_timeout_s = 0.3\nlease_timeout_s = 2.0\n", tmp_path_factory, 11)
    yield proc
    _stop_server(proc)


@pytest.fixture(scope="module")
def strict_server(tmp_path_factory):
    """Defaults: 100 ms watchdog, 0.5 s lease — in real time, so the watchdog is the 100 ms of wall
    time a station's host must meet. At time scale 4 it would be 25 ms of wall time, a budget no
    Python client is held to, and one scheduling hiccup of the child client then aborts its move
    before the fault is injected (seen in CI)."""
    proc = _start_server(None, tmp_path_factory, 12, time_scale=1.0)
    yield proc
    _stop_server(proc)


@pytest.fixture
def truth(server):
    t = Truth(server.address)
    yield t
    t.close()


@pytest.fixture
def strict_truth(strict_server):
    t = Truth(strict_server.address)
    yield t
    t.close()


@pytest.fixture
async def arm(server):
    gate = _TestGate()
    c = ArmClient(server.address, gate, client_name="pytest", state_rate_hz=100.0)
    await c.connect(timeout_s=10.0)
    c.gate = gate
    try:
        if (await c.wait_state()).arm_state in ("ARM_STATE_IN_FAULT", "ARM_STATE_EMERGENCY_STOPPED"):
            await c.clear_faults()
        yield c
    finally:
        await c.close()


async def _move(arm: ArmClient, T: float = 1.5, scale: float = 1.0):
    q0 = (await arm.wait_state()).q
    q1 = next_target(q0, scale)
    return q1, arm.gate.issue(quintic(q0, q1, T))


async def _wait_moving(arm: ArmClient, task: asyncio.Task, timeout_s: float = 5.0) -> None:
    """Until the arm moves; if the execution ends first, its error is the test's failure."""
    waiter = asyncio.ensure_future(arm.wait_state(lambda s: s.executing and np.max(np.abs(s.dq)) > 0.1,
                                                  timeout_s=timeout_s))
    await asyncio.wait([waiter, task], return_when=asyncio.FIRST_COMPLETED)
    if task.done():
        waiter.cancel()
        await asyncio.gather(waiter, return_exceptions=True)
        task.result()
        pytest.fail("the execution ended before the arm moved")
    waiter.result()


async def test_move_completes_within_half_degree(arm, truth):
    q1, tr = await _move(arm)
    t0 = time.monotonic()
    res = await arm.execute(tr)
    wall = time.monotonic() - t0
    # 0.5 s preprocessing + 1.5 s motion in sim time at 4× → ~0.5 s of wall time
    assert 0.4 < wall < 2.5
    assert res.elapsed_s == pytest.approx(1.5, abs=0.1)
    assert 0.001 < res.max_following_error_rad < 3 * DEG
    true_q = np.array((await truth.aget()).positions_rad)
    assert np.max(np.abs(true_q - q1)) < 0.5 * DEG
    s = await arm.wait_state()
    assert np.max(np.abs(s.q - q1)) < 0.5 * DEG and s.arm_state == "ARM_STATE_READY"
    assert s.T_base_flange is None or s.T_base_flange.shape == (4, 4)


async def test_ruckig_move_from_the_motion_planner_is_accepted_and_completes(arm, truth):
    from woundscan.drivers.kinova.motion import MotionLimitsConfig, plan_ptp

    q0 = (await arm.wait_state()).q
    q1 = next_target(q0)
    tr = arm.gate.issue(plan_ptp(q0, q1, MotionLimitsConfig(speed_scale=1.0)))
    res = await arm.execute(tr)
    assert res.elapsed_s == pytest.approx(tr.duration_s, abs=0.1)
    assert np.max(np.abs(np.array((await truth.aget()).positions_rad) - q1)) < 0.5 * DEG


async def test_unissued_trajectory_never_reaches_the_server(arm, truth):
    q0 = (await arm.wait_state()).q
    forged = quintic(q0, next_target(q0), 1.5)
    with pytest.raises(GateBypassError):
        await arm.execute(forged)
    await asyncio.sleep(0.3)  # more than the preprocessing delay in wall time
    st = (await truth.aget())
    assert st.arm_state == pb.ARM_STATE_READY and np.max(np.abs(st.velocities_rad_s)) < 1e-3


async def test_stop_stops_a_running_move(arm, truth):
    q1, tr = await _move(arm, T=3.0)
    task = asyncio.create_task(arm.execute(tr))
    await _wait_moving(arm, task)
    await arm.stop()
    with pytest.raises(ArmStopped) as e:
        await task
    assert e.value.reason == "REASON_STOPPED"
    st = (await truth.aget())
    assert np.max(np.abs(st.velocities_rad_s)) < 0.01
    assert np.max(np.abs(np.array(st.positions_rad) - q1)) > 2 * DEG  # stopped short of the target


async def test_emergency_stop_latches_until_clear_faults(arm, truth):
    q1, tr = await _move(arm, T=3.0)
    task = asyncio.create_task(arm.execute(tr))
    await _wait_moving(arm, task)
    await arm.emergency_stop()
    with pytest.raises(ArmEstopped):
        await task
    assert np.max(np.abs((await truth.aget()).velocities_rad_s)) < 0.01
    s = await arm.wait_state(lambda s: s.arm_state == "ARM_STATE_EMERGENCY_STOPPED")
    assert any(f.reason == "REASON_EMERGENCY_STOP" for f in s.faults)
    q1, tr = await _move(arm)
    with pytest.raises(ArmEstopped):  # latched: refused before moving
        await arm.execute(tr)
    await arm.clear_faults()
    s = await arm.wait_state(lambda s: s.arm_state == "ARM_STATE_READY")
    q1, tr = await _move(arm)
    await arm.execute(tr)


@pytest.mark.parametrize("fault, joint, reason", [
    (sim_pb.INJECTED_FAULT_BLOCK_JOINT, 3, "REASON_FOLLOWING_ERROR"),
    (sim_pb.INJECTED_FAULT_ACTUATOR, 5, "REASON_ACTUATOR_FAULT"),
])
async def test_injected_faults_surface_as_typed_errors(arm, truth, fault, joint, reason):
    q1, tr = await _move(arm, T=2.0)
    task = asyncio.create_task(arm.execute(tr))
    await _wait_moving(arm, task)
    await truth.ainject(fault, joint)
    with pytest.raises(ArmFault) as e:
        await task
    assert e.value.reason == reason and f"J{joint + 1}" in e.value.text
    assert e.value.device == arm.name and e.value.operation == "execute"
    s = await arm.wait_state(lambda s: s.arm_state == "ARM_STATE_IN_FAULT")
    assert s.faults and s.faults[0].joint == joint
    await arm.clear_faults()
    await arm.wait_state(lambda s: s.arm_state == "ARM_STATE_READY")


async def test_second_controller_is_refused_busy(arm, server):
    other = ArmClient(server.address, _TestGate(), client_name="intruder")
    with pytest.raises(DeviceBusy, match="REASON_BUSY"):
        await other.connect(timeout_s=5.0)
    watcher = ArmClient(server.address, _TestGate(), client_name="watcher", take_control=False)
    await watcher.connect(timeout_s=5.0)
    try:
        assert (await watcher.wait_state()).sequence > 0
    finally:
        await watcher.close()


# --- a client process that dies or freezes mid-move ------------------------------------------


def _start_child(address: str, move: str) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, __file__, "child", address, move], stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, text=True, cwd=str(REPO))
    _boost(p.pid)
    seen = []
    deadline = time.monotonic() + 30.0
    while time.monotonic() < deadline:
        line = p.stdout.readline()
        if not line:
            break
        if line.startswith("MOVING"):
            return p
        seen.append(line)
    p.kill()
    p.wait()
    pytest.fail("child client never started moving:\n" + "".join(seen) + p.stdout.read())


def _rest_after_last_keepalive(truth: Truth, threshold_rad_s: float = 0.01) -> tuple[float, float]:
    """Poll the true state until every joint is at rest for 50 ms (sim); return (t_rest, t_keepalive)."""
    rest_since = None
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline:
        st = truth.get()
        if np.max(np.abs(st.velocities_rad_s)) < threshold_rad_s:
            if rest_since is None:
                rest_since = st
            elif st.backend_time_s - rest_since.backend_time_s > 0.05:
                return rest_since.backend_time_s, rest_since.last_keepalive_backend_s
        else:
            rest_since = None
        time.sleep(0.002)  # 8 ms of sim time; a tighter poll would starve the server on a 2-core box
    pytest.fail("the simulated arm did not come to rest")


def _default_cruise_speed_rad_s() -> float:
    """J1's speed limit in the product's default motion limits: the fastest joint speed any station move
    reaches (issue 18.2: the planner runs every move at most at these limits, then slows it for the
    patient-zone speed; ``MotionLimitsConfig`` refuses limits whose watchdog stop breaks the bound)."""
    from woundscan.drivers.kinova.motion import MotionLimitsConfig

    return float(MotionLimitsConfig().profile(near_patient=True).velocity_rad_s[0])


# "slow": a 3 s quintic, peak ~0.26 rad/s. "default_limits": J1 swings 2 rad at the product's default
# limits, the fastest a station move can be (J1 at 0.728 rad/s, the watchdog stop bound's cap on the
# large actuators; J5-J7 cruise at 1.22 rad/s but decelerate at 10 rad/s²: shorter stops), and the
# child is killed or frozen while J1 cruises. The sim's controlled stop ramps the command down at the
# joint's acceleration limit (5.19 rad/s² on J1): ~0.14 s ramp + servo lag after the 100 ms watchdog,
# ~0.27 s of the 0.3 s budget. At 1.39 rad/s (the hardware limit) it was 0.39 s: MotionLimitsConfig
# now refuses such limits (tests/test_motion.py).
@pytest.mark.parametrize("move", ["slow", "default_limits"])
@pytest.mark.parametrize("how", ["SIGKILL", "SIGSTOP"])
def test_dead_or_frozen_client_leaves_the_arm_at_rest(strict_server, strict_truth, how, move):
    server, truth = strict_server, strict_truth
    assert "watchdog_timeout_s" not in (server.config or "")  # the 100 ms default
    child = _start_child(server.address, move)
    try:
        before = truth.get()
        speed = float(np.max(np.abs(before.velocities_rad_s)))
        assert speed > 0.05  # it really is moving
        if move == "default_limits":  # killed at the move's peak speed, not on its way up or down
            assert speed > 0.98 * _default_cruise_speed_rad_s(), f"{speed:.3f} rad/s when the child was killed"
        os.kill(child.pid, getattr(signal, how))
        t_rest, t_ka = _rest_after_last_keepalive(truth)
        # the keep-alive stamp is the last one the server heard from the child
        assert t_ka > before.backend_time_s - 0.1
        print(f"{how} {move}: {speed:.3f} rad/s at the kill, at rest {1000 * (t_rest - t_ka):.0f} ms (sim) "
              "after the last keep-alive")
        assert t_rest - t_ka < 0.300, f"at rest {1000 * (t_rest - t_ka):.0f} ms (sim) after the last keep-alive"
        if how == "SIGSTOP":  # the connection is still open: only the watchdog can have stopped it
            deadline = time.monotonic() + 2.0
            while "watchdog: no keep-alive from 'child'" not in server.log_text() and time.monotonic() < deadline:
                time.sleep(0.02)
            assert "watchdog: no keep-alive from 'child'" in server.log_text()
        after = truth.get()
        assert after.arm_state == pb.ARM_STATE_READY
        assert np.max(np.abs(np.array(after.positions_rad) - np.array(after.commanded_positions_rad))) < 1 * DEG
    finally:
        child.kill()
        if how == "SIGSTOP":
            os.kill(child.pid, signal.SIGCONT)
        child.wait(10)
        child.stdout.close()


async def test_sigterm_stops_the_arm_then_the_client_reconnects_to_a_new_server(tmp_path, arm_socket):
    cfg = tmp_path / "arm.toml"
    cfg.write_text("[server]\nwatchdog_timeout_s = 0.3\n")  # see the server fixture
    first = ArmServerProcess(backend="sim", listen=arm_socket, time_scale=TIME_SCALE, seed=1, via_cli=False,
                             realtime_priority=RT_PRIORITY, config=cfg)
    first.start(timeout_s=60.0)
    gate = _TestGate()
    c = ArmClient(first.address, gate, client_name="reconnect", backoff_initial_s=0.02, backoff_max_s=0.2)
    second = None
    try:
        await c.connect(timeout_s=10.0)
        assert c.has_control
        s = await c.wait_state()
        task = asyncio.create_task(c.execute(gate.issue(quintic(s.q, next_target(s.q), 3.0))))
        await _wait_moving(c, task)
        rc = await asyncio.to_thread(first.stop)  # SIGTERM: the server stops the arm before it exits
        with pytest.raises(ArmStopped) as e:
            await task
        assert e.value.reason == "REASON_SHUTDOWN" and rc == 0
        assert "ARM-SERVER STOPPED" in first.log_text()
        await asyncio.sleep(0.3)
        assert not c.link_up
        with pytest.raises(Exception, match="old|no state"):
            c.state(max_age_s=0.1)
        second = ArmServerProcess(backend="sim", listen=arm_socket, time_scale=TIME_SCALE, seed=2, via_cli=False,
                                  realtime_priority=RT_PRIORITY, config=cfg)
        await asyncio.to_thread(second.start, 60.0)
        await c.wait_link(timeout_s=10.0)
        s = await c.wait_state(timeout_s=5.0)
        assert s.age_s < 0.5 and c.reconnects >= 1 and c.has_control
        q0 = s.q
        q1 = next_target(q0)
        await c.execute(gate.issue(quintic(q0, q1, 1.0)))
        assert np.max(np.abs((await c.wait_state()).q - q1)) < 0.5 * DEG
    finally:
        await c.close()
        first.close()
        if second is not None:
            second.close()


def test_launcher_refuses_a_socket_in_use(server):
    other = ArmServerProcess(backend="sim", listen=server.address)
    with pytest.raises(DeviceBusy, match="already in use"):
        other.start()
    other.close()


# --- child -------------------------------------------------------------------------------------


async def _child(address: str, move: str) -> None:
    # imported before the lease is taken: an import holds the GIL for long enough (a CI run saw a
    # 104 ms late keep-alive and the lease revoked) to starve the keep-alives of a client that holds it
    from woundscan.drivers.kinova.motion import MotionLimitsConfig, plan_ptp  # noqa: F401

    gate = _TestGate()
    c = ArmClient(address, gate, client_name="child", state_rate_hz=100.0)
    await c.connect(timeout_s=10.0)
    if (await c.wait_state()).arm_state != "ARM_STATE_READY":
        await c.clear_faults()
    q0 = (await c.wait_state()).q
    if move == "default_limits":
        # J1 (continuous) 2 rad back toward 0, the others home: long enough to cruise at the limit;
        # planned as the daemon plans (10 ms samples), but with the default, not near-patient, profile
        q1 = HOME.copy()
        q1[0] = q0[0] - 2.0 if q0[0] > 0 else q0[0] + 2.0
        tr = plan_ptp(q0, q1, MotionLimitsConfig(), dt=0.01, near_patient=False)
        fast = 0.95 * float(np.max(np.abs(tr.qd)))
        # 0.95 of the peak is reached ~0.15 s before the cruise (jerk-limited blend) and the cruise
        # lasts ~0.9 s: 0.5 s (real time = sim time on this server) later J1 is well into it
        into_cruise_s = 0.5
    else:
        tr = quintic(q0, next_target(q0, scale=1.4), 3.0)
        fast, into_cruise_s = 0.08, 0.0
    task = asyncio.create_task(c.execute(gate.issue(tr)))
    await c.wait_state(lambda s: s.executing and np.max(np.abs(s.dq)) > fast, timeout_s=15.0)
    await asyncio.sleep(into_cruise_s)
    print("MOVING", flush=True)
    await task


if __name__ == "__main__" and len(sys.argv) >= 4 and sys.argv[1] == "child":
    asyncio.run(_child(sys.argv[2], sys.argv[3]))


def test_a_bench_launched_server_exits_when_its_parent_is_killed(tmp_path):
    """A bench SIGKILLed mid-run must not leave its arm server (own session, on purpose) behind."""
    import contextlib
    import textwrap

    code = textwrap.dedent("""
        import sys, time
        from woundscan.drivers.kinova.launcher import ArmServerProcess
        s = ArmServerProcess(backend="sim", exit_with_parent=True)
        s.start(60.0)
        print(s.pid, flush=True)
        time.sleep(600)
    """)
    parent = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, cwd=REPO,
                              env={**os.environ, "PYTHONPATH": str(REPO)})
    try:
        server_pid = int(parent.stdout.readline())
        os.kill(server_pid, 0)  # running
        parent.kill()
        parent.wait()
        deadline = time.monotonic() + 15.0
        while time.monotonic() < deadline:
            try:
                os.kill(server_pid, 0)
            except ProcessLookupError:
                break
            # reap it if it was re-parented to us (a subreaper); otherwise init does
            with contextlib.suppress(ChildProcessError):
                os.waitpid(server_pid, os.WNOHANG)
            time.sleep(0.1)
        else:
            os.kill(server_pid, signal.SIGKILL)
            raise AssertionError("the arm server outlived its killed parent by 15 s")
    finally:
        if parent.poll() is None:
            parent.kill()
        parent.stdout.close()
