"""Supervisor fault injection with fakes: every fault ends SAFE with its reason, the stop callable
invoked, and needs an operator acknowledgement."""

from __future__ import annotations

import asyncio
import math
import time

import numpy as np
import pytest

from woundscan.core.types import ArmFaultReport, ArmState
from woundscan.core.trajectory import JointTrajectory
from woundscan.safety.supervisor import (AcknowledgeRefused, MotionRefused, SafetyState, StaleState,
                               Supervisor, SupervisorConfig)

Q0 = np.array([0.0, 0.26, 3.14, -2.27, 0.0, 0.96, 1.57])
DEG = math.pi / 180


class FakeArm:
    """A controllable arm state stream (100 Hz) and a recording stop callable."""

    def __init__(self, q=Q0, period_s=0.01) -> None:
        self.q = np.array(q, dtype=np.float64)
        self.q_cmd: np.ndarray | None = None
        self.faults: tuple[str, ...] = ()
        self.period_s = period_s
        self.paused = False
        self.end = False
        self.stops: list[tuple[float, str]] = []
        self.stop_error: Exception | None = None
        # capture timestamps (the arm host's time.time()) and a delivery delay: with delay_s > 0 the
        # stream delivers the pose of delay_s ago, stamped with its capture time (a backlog)
        self.stamped = False
        self.delay_s = 0.0
        self._history: list[tuple[float, np.ndarray]] = []
        self._delivered = 0.0

    async def states(self):
        while not self.end:
            now = time.time()
            self._history.append((now, self.q.copy()))
            del self._history[:-500]
            if not self.paused:
                ts, q = now, self.q.copy()
                if self.delay_s > 0.0:  # in order, never older than what was delivered: a backlog
                    ts, q = next(((t, qh) for t, qh in reversed(self._history) if t <= now - self.delay_s),
                                 self._history[0])
                if ts > self._delivered:
                    self._delivered = ts
                    yield ArmState(q=q, q_commanded=None if self.q_cmd is None else self.q_cmd.copy(),
                                   faults=tuple(ArmFaultReport(r, -1, r) for r in self.faults),
                                   capture_time_s=ts if self.stamped else 0.0)
            await asyncio.sleep(self.period_s)

    async def stop(self, reason: str) -> None:
        self.stops.append((asyncio.get_running_loop().time(), reason))
        if self.stop_error is not None:
            err, self.stop_error = self.stop_error, None
            raise err


def _line(q0, q1, duration_s=1.0, n=101) -> JointTrajectory:
    s = np.linspace(0.0, 1.0, n)
    q = np.asarray(q0) + (np.asarray(q1) - np.asarray(q0)) * s[:, None]
    qd = np.gradient(q, s * duration_s, axis=0)
    return JointTrajectory(s * duration_s, q, qd, np.zeros_like(q))


async def _sup(arm: FakeArm, **cfg) -> Supervisor:
    # timing faults that a test does not target are given room, so a loaded CI host cannot trip them
    cfg.setdefault("require_estop_device", False)
    cfg.setdefault("loop_lag_limit_s", 0.5)
    cfg.setdefault("state_max_age_s", 0.5)
    kw = cfg.pop("_kw", {})
    sup = Supervisor(SupervisorConfig(**cfg), arm.stop, arm_states=arm.states(), **kw)
    await sup.start()
    assert await _wait(lambda: _has_state(sup), 2.0)
    return sup


def _has_state(sup: Supervisor) -> bool:
    try:
        sup.measured_q()
        return True
    except StaleState:
        return False


async def _wait(cond, timeout_s=1.0) -> bool:
    t_end = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > t_end:
            return False
        await asyncio.sleep(0.002)
    return True


def _assert_safe(sup: Supervisor, arm: FakeArm, rule: str) -> None:
    assert sup.state == SafetyState.SAFE
    assert arm.stops, "stop callable not invoked"
    assert sup.fault_log[0].rule == rule, [r.rule for r in sup.fault_log]
    assert sup.reason.endswith(sup.fault_log[0].message)
    with pytest.raises(MotionRefused, match="SAFE"):
        sup.require_motion_permitted()


async def test_normal_operation_permits_moves_and_exposes_the_measured_pose():
    arm = FakeArm()
    sup = await _sup(arm)
    try:
        assert sup.motion_permitted() == (True, "")
        np.testing.assert_array_equal(sup.measured_q(), Q0)
        traj = _line(Q0, Q0 + 0.1)
        async with sup.motion(traj):
            for k in range(0, 101, 10):  # the arm follows the plan
                arm.q = traj.q[k].copy()
                await asyncio.sleep(0.012)
        assert sup.state == SafetyState.NORMAL and arm.stops == [] and sup.fault_log == []
        assert sup.acknowledge("op") is None  # nothing to acknowledge
    finally:
        await sup.close()


async def test_stale_state_stream_stops_and_ack_needs_a_fresh_stream():
    arm = FakeArm()
    sup = await _sup(arm, state_max_age_s=0.1)
    try:
        arm.paused = True
        t_pause = asyncio.get_running_loop().time()
        assert await _wait(lambda: arm.stops)
        # ≥ the limit (less the one 10 ms sample period); the upper bound allows a loaded host
        assert 0.09 <= arm.stops[0][0] - t_pause < 0.3
        _assert_safe(sup, arm, "state_stale")
        with pytest.raises(StaleState):
            sup.measured_q()
        with pytest.raises(AcknowledgeRefused, match="stale"):
            sup.acknowledge("op")
        arm.paused = False
        assert await _wait(lambda: not sup.active_causes)
        sup.acknowledge("op")
        assert sup.state == SafetyState.NORMAL
    finally:
        await sup.close()


async def test_ended_state_stream_stops():
    arm = FakeArm()
    sup = await _sup(arm)
    try:
        arm.end = True
        assert await _wait(lambda: arm.stops)
        assert sup.fault_log[0].rule == "state_stream_ended"
    finally:
        await sup.close()


async def test_tracking_error_against_the_commanded_pose_stops():
    arm = FakeArm()
    sup = await _sup(arm)
    try:
        traj = _line(Q0, Q0 + 0.2)
        sup.begin_motion(traj)
        arm.q_cmd = Q0 + 1.5 * DEG
        arm.q = Q0.copy()
        await asyncio.sleep(0.05)
        assert arm.stops == []  # 1.5° is within the 2° limit
        arm.q_cmd = Q0 + np.array([0, 0, 0, 2.5 * DEG, 0, 0, 0])
        assert await _wait(lambda: arm.stops)
        _assert_safe(sup, arm, "tracking_error")
        assert sup.fault_log[0].values["joint"] == 4 and sup.fault_log[0].values["reference"] == "commanded"
        assert not sup.moving
        sup.acknowledge("op")  # a transient cause: acceptable once the operator has seen it
        assert sup.state == SafetyState.NORMAL
    finally:
        await sup.close()


async def test_tracking_error_against_the_planned_path_ignores_lag_but_catches_a_blocked_joint():
    arm = FakeArm()
    sup = await _sup(arm)
    try:
        traj = _line(Q0, Q0 + np.array([0.3, 0.3, 0, 0, 0, 0, 0.3]), duration_s=1.0)
        sup.begin_motion(traj)
        await asyncio.sleep(0.2)  # preprocessing: the arm has not started yet — not an error
        for k in range(0, 40):  # lagging behind the plan, but on it
            arm.q = traj.q[k].copy()
            await asyncio.sleep(0.005)
        assert arm.stops == []
        # joint 2 blocked while the others continue: off the path
        blocked = traj.q[39, 1]
        for k in range(40, 101, 5):
            arm.q = traj.q[k].copy()
            arm.q[1] = blocked
            await asyncio.sleep(0.012)
            if arm.stops:
                break
        _assert_safe(sup, arm, "tracking_error")
        assert sup.fault_log[0].values["reference"] == "planned path"
        # the distance to the path is a lower bound of the deviation (here about half of it): the
        # block is caught before it reaches twice the limit, i.e. before the actuator's 5° fault
        assert abs(arm.q[1] - traj.q[39, 1]) == 0.0
        deviation = abs(sup.measured_q()[0] - traj.q[39, 0])
        assert deviation < 2 * sup.config.tracking_error_limit_rad + 0.02
    finally:
        await sup.close()


async def test_over_time_execution_stops():
    arm = FakeArm()
    sup = await _sup(arm, execution_time_factor=1.1, execution_time_margin_s=0.1)
    try:
        traj = _line(Q0, Q0, duration_s=0.2)
        t0 = asyncio.get_running_loop().time()
        sup.begin_motion(traj)  # and the arm never reports completion
        assert await _wait(lambda: arm.stops, 2.0)
        elapsed = arm.stops[0][0] - t0
        assert 1.1 * 0.2 + 0.1 <= elapsed < 1.1 * 0.2 + 0.1 + 0.25
        _assert_safe(sup, arm, "execution_overtime")
    finally:
        await sup.close()


async def test_blocked_event_loop_stops():
    arm = FakeArm()
    sup = await _sup(arm, loop_lag_limit_s=0.05)
    try:
        time.sleep(0.12)  # a CPU-bound call on the loop thread: every timer in the daemon is late
        assert await _wait(lambda: arm.stops)
        _assert_safe(sup, arm, "loop_lag")
        assert sup.fault_log[0].values["lag_s"] >= 0.06
        sup.acknowledge("op")
    finally:
        await sup.close()


async def test_low_disk_space_stops_and_ack_waits_for_space(tmp_path):
    free = {"bytes": 10 * 1024 ** 3}
    arm = FakeArm()
    sup = await _sup(arm, min_free_disk_bytes=1024 ** 3, disk_check_period_s=0.05,
                     _kw={"output_dir": tmp_path, "disk_free_bytes": lambda p: free["bytes"]})
    try:
        await asyncio.sleep(0.1)
        assert arm.stops == []
        free["bytes"] = 500 * 1024 ** 2
        assert await _wait(lambda: arm.stops)
        _assert_safe(sup, arm, "disk_low")
        assert sup.fault_log[0].values["free_bytes"] == 500 * 1024 ** 2
        with pytest.raises(AcknowledgeRefused, match="MB free"):
            sup.acknowledge("op")
        free["bytes"] = 5 * 1024 ** 3
        assert await _wait(lambda: not sup.active_causes)
        sup.acknowledge("op")
    finally:
        await sup.close()


async def test_real_disk_usage_of_the_output_dir_is_checked(tmp_path):
    arm = FakeArm()
    sup = await _sup(arm, min_free_disk_bytes=2 ** 62, disk_check_period_s=0.05, _kw={"output_dir": tmp_path})
    try:
        assert await _wait(lambda: arm.stops)
        _assert_safe(sup, arm, "disk_low")
    finally:
        await sup.close()


async def test_sensor_loss_stops_until_restored_and_acknowledged():
    arm = FakeArm()
    sup = await _sup(arm)
    try:
        sup.sensor_lost("phoxi", "no frame within 10 s")
        assert await _wait(lambda: arm.stops)
        _assert_safe(sup, arm, "sensor_lost")
        assert "phoxi lost: no frame within 10 s" in sup.reason
        sup.sensor_lost("phoxi", "again")  # repeated report while lost: logged once
        assert len(sup.fault_log) == 1
        with pytest.raises(AcknowledgeRefused, match="phoxi"):
            sup.acknowledge("op")
        sup.sensor_restored("phoxi")
        sup.acknowledge("op")
        assert sup.state == SafetyState.NORMAL
    finally:
        await sup.close()


async def test_arm_fault_stops_and_blocks_ack_until_cleared():
    arm = FakeArm()
    sup = await _sup(arm)
    try:
        arm.faults = ("FOLLOWING_ERROR",)
        assert await _wait(lambda: arm.stops)
        _assert_safe(sup, arm, "arm_fault")
        with pytest.raises(AcknowledgeRefused, match="FOLLOWING_ERROR"):
            sup.acknowledge("op")
        arm.faults = ()
        assert await _wait(lambda: not sup.active_causes)
        sup.acknowledge("op")
    finally:
        await sup.close()


async def test_unexpected_motion_while_idle_stops():
    arm = FakeArm()
    sup = await _sup(arm)
    try:
        arm.q = Q0 + np.array([0, 0, 3 * DEG, 0, 0, 0, 0])
        assert await _wait(lambda: arm.stops)
        _assert_safe(sup, arm, "unexpected_motion")
    finally:
        await sup.close()


async def test_after_acknowledge_the_next_move_must_start_from_the_measured_pose():
    arm = FakeArm()
    stopped = []
    sup = await _sup(arm)
    sup.add_stop_listener(stopped.append)
    try:
        traj = _line(Q0, Q0 + 0.2)
        sup.begin_motion(traj)
        arm.q = traj.q[30].copy()
        sup.trip("daemon", "manual", "operator pressed stop in the UI")
        assert await _wait(lambda: arm.stops)
        assert len(stopped) == 1 and stopped[0].rule == "manual"  # the gate revokes on this
        await asyncio.sleep(0.03)
        sup.acknowledge("op")
        with pytest.raises(MotionRefused, match="from the measured pose"):
            sup.begin_motion(traj)  # the old plan starts where the arm no longer is
        sup.begin_motion(_line(sup.measured_q(), Q0))
        assert sup.moving
    finally:
        await sup.close()


async def test_stop_failure_is_retried_and_logged():
    arm = FakeArm()
    arm.stop_error = RuntimeError("arm server unreachable")
    sup = await _sup(arm)
    try:
        sup.trip("daemon", "manual", "test")
        assert await _wait(lambda: len(arm.stops) == 2)
        await asyncio.sleep(0.01)
        rules = [r.rule for r in sup.fault_log]
        assert rules == ["manual", "stop_failed"] and sup.stop_calls == 1
        assert "arm server unreachable" in sup.fault_log[1].message
    finally:
        await sup.close()


async def test_fault_log_is_time_ordered_and_keeps_the_first_reason():
    arm = FakeArm()
    sup = await _sup(arm)
    try:
        sup.sensor_lost("camera")
        await asyncio.sleep(0.01)
        arm.faults = ("ACTUATOR_FAULT",)
        assert await _wait(lambda: len(sup.fault_log) >= 2 and len(arm.stops) >= 2, 3.0)
        log_ = sup.fault_log
        assert [r.rule for r in log_] == ["sensor_lost", "arm_fault"]
        assert log_[0].time_s <= log_[1].time_s
        assert "camera lost" in sup.reason
        assert len(arm.stops) >= 2  # every new fault re-sends the stop
    finally:
        await sup.close()


async def test_no_arm_stream_or_estop_refuses_moves():
    sup = Supervisor(SupervisorConfig(), FakeArm().stop)
    await sup.start()
    try:
        ok, why = sup.motion_permitted()
        assert not ok and "no arm state stream" in why
    finally:
        await sup.close()
    arm = FakeArm()
    sup = await _sup(arm, require_estop_device=True)
    try:
        ok, why = sup.motion_permitted()
        assert not ok and "no e-stop device" in why
    finally:
        await sup.close()


def test_supervisor_config_validates_ranges():
    from woundscan.core.config import validate
    from woundscan.core.errors import ConfigError

    with pytest.raises(ConfigError, match=r"loop_lag_limit_s = 5.0: Input should be less than or equal to 1"):
        validate(SupervisorConfig, {"loop_lag_limit_s": 5.0}, "safety.toml")
    with pytest.raises(ConfigError, match="tick_ms: unknown setting"):
        validate(SupervisorConfig, {"tick_ms": 10}, "safety.toml")


async def test_commanded_reference_from_execution_progress():
    from woundscan.safety.supervisor import reference_at

    traj = _line(Q0, Q0 + 0.2, duration_s=1.0)
    np.testing.assert_allclose(reference_at(traj, 0.5), Q0 + 0.1, atol=1e-12)
    np.testing.assert_allclose(reference_at(traj, 7.0), Q0 + 0.2, atol=1e-12)
    arm = FakeArm()
    sup = await _sup(arm)
    try:
        sup.begin_motion(traj)
        arm.q_cmd = reference_at(traj, 0.5)
        arm.q = arm.q_cmd - 1.0 * DEG
        await asyncio.sleep(0.05)
        assert arm.stops == []
        arm.q = arm.q_cmd - np.array([0, 0, 0, 0, 0, 2.2 * DEG, 0])  # joint 6 lags 2.2°
        assert await _wait(lambda: arm.stops)
        assert sup.fault_log[0].values["joint"] == 6
    finally:
        await sup.close()


async def test_safe_survives_a_restart_and_a_crash_starts_safe(tmp_path):
    import json
    import os
    import stat

    latch = tmp_path / "safety.latch"
    arm = FakeArm()
    sup = await _sup(arm, _kw={"latch_path": latch})
    assert json.loads(latch.read_text())["state"] == "running"
    assert stat.S_IMODE(os.stat(latch).st_mode) == 0o600
    sup.trip("daemon", "manual", "stopped from the UI")
    await sup.close()
    assert json.loads(latch.read_text())["state"] == "safe"
    # the daemon restarts: still SAFE, the arm is stopped again, an operator must acknowledge
    arm2 = FakeArm()
    sup2 = await _sup(arm2, _kw={"latch_path": latch})
    try:
        assert sup2.state == SafetyState.SAFE and sup2.fault_log[0].rule == "latched_from_previous_run"
        assert "stopped from the UI" in sup2.reason
        assert await _wait(lambda: arm2.stops)
        sup2.acknowledge("op")
        assert json.loads(latch.read_text())["state"] == "running"
        crashed = latch.read_text()  # what a SIGKILL would leave behind
    finally:
        await sup2.close()
    assert not latch.exists()  # clean shutdown in NORMAL
    latch.write_text(crashed)
    sup3 = await _sup(FakeArm(), _kw={"latch_path": latch})
    try:
        assert sup3.state == SafetyState.SAFE and sup3.fault_log[0].rule == "unclean_shutdown"
    finally:
        await sup3.close()


async def test_an_interrupted_move_holds_where_the_arm_stops_not_at_the_planned_end():
    """Abort mid-move: the arm decelerates and rests part-way. That is not 'unexpected motion' (the
    hold pose is where it rests), but drifting away after it rested is."""
    arm = FakeArm()
    sup = await _sup(arm)
    try:
        traj = _line(Q0, Q0 + 0.5)
        with pytest.raises(asyncio.CancelledError):
            async with sup.motion(traj):
                for k in range(10):  # part of the way, then the abort
                    arm.q = Q0 + 0.01 * k
                    await asyncio.sleep(0.01)
                raise asyncio.CancelledError()
        base = arm.q.copy()
        for k in range(1, 11):  # the stop ramp after the move ended: still moving, slowing
            arm.q = base + 0.01 * k - 0.0005 * k ** 2
            await asyncio.sleep(0.01)
        await asyncio.sleep(0.15)  # at rest, far from the planned end (0.5 rad away)
        assert sup.state == SafetyState.NORMAL, sup.reason
        arm.q = arm.q + 3 * DEG  # now it drifts away from where it rested
        assert await _wait(lambda: sup.state == SafetyState.SAFE and arm.stops)
        _assert_safe(sup, arm, "unexpected_motion")
    finally:
        await sup.close()


@pytest.mark.parametrize("stamped", [True, False])
async def test_samples_captured_during_a_move_and_delivered_after_it_are_not_unexpected_motion(stamped):
    """CI, session 7: the loop stalled, the move's completion arrived on time and the state stream's
    backlog after it: the supervisor compared a pose from before the end with the hold pose and
    latched SAFE ("arm moved 2.02° with no move running"). With capture timestamps the late samples
    are recognised; a real drift after the backlog drains still trips. Without timestamps the
    supervisor cannot tell (the False case shows the fault the timestamps fix)."""
    arm = FakeArm()
    arm.stamped = stamped
    sup = await _sup(arm)
    try:
        await asyncio.sleep(0.1)  # prompt deliveries first: the clock mapping learns the fast path
        traj = _line(Q0, Q0 + 0.2, duration_s=0.4)
        async with sup.motion(traj):
            for k in range(1, 41):
                if k == 20:
                    arm.delay_s = 0.25  # the stream falls behind for the rest of the move
                arm.q = traj.q[min(k * 100 // 40, 100)].copy()
                await asyncio.sleep(0.01)
        await asyncio.sleep(0.1)  # delivered now: poses from the ramp, up to ~7° from the end pose
        if not stamped:
            assert await _wait(lambda: sup.state == SafetyState.SAFE)
            _assert_safe(sup, arm, "unexpected_motion")
            return
        assert sup.state == SafetyState.NORMAL, sup.reason
        arm.delay_s = 0.0  # the backlog drains
        await asyncio.sleep(0.1)
        assert sup.state == SafetyState.NORMAL, sup.reason
        arm.q = arm.q + 3 * DEG  # a genuine drift after the end is still caught
        assert await _wait(lambda: sup.state == SafetyState.SAFE and arm.stops)
        _assert_safe(sup, arm, "unexpected_motion")
    finally:
        await sup.close()


async def test_arm_client_states_passes_the_clients_arm_states_through():
    """The supervisor reads ArmClient's own ArmState samples (one arm-state type), one per new sequence."""
    from woundscan.safety.supervisor import arm_client_states

    class Client:
        def __init__(self):
            self.n = 0

        async def wait_state(self, pred, timeout_s):
            self.n += 1
            s = ArmState(q=Q0, dq=np.full(7, 0.25), capture_time_s=1234.5, sequence=self.n,
                         faults=(ArmFaultReport("REASON_ACTUATOR_FAULT", 3, "J4"),))
            assert pred(s)
            return s

    gen = arm_client_states(Client())
    s1 = await gen.__anext__()
    s2 = await gen.__anext__()
    await gen.aclose()
    assert (s1.sequence, s2.sequence) == (1, 2) and s1.capture_time_s == 1234.5
    assert [f.reason for f in s1.faults] == ["REASON_ACTUATOR_FAULT"]
    np.testing.assert_array_equal(s1.dq, np.full(7, 0.25))
    np.testing.assert_array_equal(s1.q, Q0)


async def test_an_interrupted_move_that_never_stops_trips():
    arm = FakeArm()
    sup = await _sup(arm, stop_settle_timeout_s=0.2)
    try:
        with pytest.raises(RuntimeError):
            async with sup.motion(_line(Q0, Q0 + 0.5)):
                raise RuntimeError("link lost")
        for k in range(40):  # keeps going at 1 rad/s
            arm.q = Q0 + 0.01 * k
            await asyncio.sleep(0.01)
        assert await _wait(lambda: arm.stops)
        _assert_safe(sup, arm, "not_stopping")
    finally:
        await sup.close()


async def test_acknowledging_after_a_stop_mid_move_does_not_inherit_the_wind_down_timer():
    arm = FakeArm()
    sup = await _sup(arm, stop_settle_timeout_s=0.2)
    try:
        with pytest.raises(RuntimeError):
            async with sup.motion(_line(Q0, Q0 + 0.5)):
                sup.trip("test", "injected", "fault mid-move")  # SAFE while moving
                raise RuntimeError("stopped")
        await asyncio.sleep(0.4)  # longer than the wind-down limit, while SAFE
        sup.acknowledge("op")
        await asyncio.sleep(0.2)
        assert sup.state == SafetyState.NORMAL, sup.reason
    finally:
        await sup.close()
