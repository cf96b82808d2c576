"""The serial e-stop / enabling device: protocol, and the reader + supervisor over a real pseudo-terminal."""

from __future__ import annotations

import asyncio
import os
import time

import numpy as np
import pytest

from woundscan.core.types import ArmState
from woundscan.core.errors import DeviceDisconnected, DeviceTimeout
from woundscan.core.trajectory import JointTrajectory
from woundscan.mocks.estop_sim import EstopSim
from woundscan.safety.estop import (EnablePosition, EstopConfig, EstopEventKind, EstopFrame, EstopReader, FrameError,
                          FrameParser, crc16, decode_frame, encode_frame)
from woundscan.safety.supervisor import (AcknowledgeRefused, MotionRefused, SafetyState, Supervisor,
                               SupervisorConfig)

Q0 = np.array([0.0, 0.26, 3.14, -2.27, 0.0, 0.96, 1.57])


# ---------------------------------------------------------------- protocol
def test_crc_is_ccitt_false_and_frames_round_trip():
    assert crc16(b"123456789") == 0x29B1
    fr = EstopFrame(65535, True, EnablePosition.PANIC, 0x03)
    raw = encode_frame(fr)
    assert raw.startswith(b"$WSE1,65535,1,2,03*") and raw.endswith(b"\r\n")
    assert decode_frame(raw) == fr
    assert decode_frame(encode_frame(EstopFrame(0, False, EnablePosition.MIDDLE))).enable == EnablePosition.MIDDLE


@pytest.mark.parametrize("mutate,reason", [
    (lambda b: b[:8] + bytes([b[8] ^ 0x04]) + b[9:], "crc"),  # one flipped bit in the body
    (lambda b: b.replace(b"WSE1", b"WSE2"), "crc"),  # body changed, CRC no longer matches
    (lambda b: b"garbage\r\n", "format"),
    (lambda b: b[:-7] + b"zzzz\r\n", "format"),
])
def test_corrupted_frames_are_rejected(mutate, reason):
    raw = encode_frame(EstopFrame(1234, False, EnablePosition.MIDDLE))
    with pytest.raises(FrameError) as e:
        decode_frame(mutate(raw))
    assert e.value.reason == reason


def test_a_frame_with_valid_crc_but_bad_fields_is_rejected():
    body = b"WSE1,5,3,1,00"  # e-stop field 3 does not exist
    with pytest.raises(FrameError) as e:
        decode_frame(b"$%s*%04X" % (body, crc16(body)))
    assert e.value.reason == "range"
    body = b"WSE9,5,0,1,00"
    with pytest.raises(FrameError) as e:
        decode_frame(b"$%s*%04X" % (body, crc16(body)))
    assert e.value.reason == "tag"


def test_parser_handles_split_lines_garbage_and_overlong_input():
    p = FrameParser()
    a = encode_frame(EstopFrame(1, False, EnablePosition.MIDDLE))
    b = encode_frame(EstopFrame(2, True, EnablePosition.MIDDLE))
    assert p.feed(a[:5]) == []
    out = p.feed(a[5:] + b"\x00\xffnoise\n" + b)
    assert [type(x) for x in out] == [EstopFrame, FrameError, EstopFrame]
    assert out[2].pressed
    out = p.feed(b"x" * 200)  # no newline: dropped, reported once, not buffered
    assert len(out) == 1 and out[0].reason == "overlong"
    assert p.feed(b"y" * 200 + b"\n") == []
    assert p.feed(a) == [decode_frame(a)]  # resynchronised


# ---------------------------------------------------------------- helpers over a real pty
class FakeArm:
    """An arm state stream at 100 Hz and a stop callable that records the loop time of each call."""

    def __init__(self, q=Q0) -> None:
        self.q = np.array(q, dtype=np.float64)
        self.stops: list[tuple[float, str]] = []

    async def states(self):
        while True:
            yield ArmState(q=self.q.copy())
            await asyncio.sleep(0.01)

    async def stop(self, reason: str) -> None:
        self.stops.append((asyncio.get_running_loop().time(), reason))


def _traj(q0=Q0, duration_s=1.0) -> JointTrajectory:
    t = np.linspace(0.0, duration_s, 11)
    q = np.tile(q0, (11, 1))
    return JointTrajectory(t, q, np.zeros_like(q), np.zeros_like(q))


async def _rig(sim: EstopSim, *, require_enabling=False, **estop_kw):
    # heartbeat timeout relaxed unless a test is about it: a loaded CI host may stall a thread 100 ms
    estop_kw.setdefault("heartbeat_timeout_s", 0.5)
    reader = EstopReader(EstopConfig(port=sim.port, **estop_kw))
    await reader.open()
    arm = FakeArm()
    # arm-stream and loop-lag limits relaxed: these tests are about the e-stop, on a possibly loaded host
    sup = Supervisor(SupervisorConfig(require_enabling=require_enabling, state_max_age_s=0.5, loop_lag_limit_s=0.5),
                     arm.stop, arm_states=arm.states(), estop_events=reader.subscribe())
    await sup.start()
    assert await _wait_for(lambda: sup.estop_state is not None and _has_state(sup), 2.0)
    return reader, arm, sup


def _has_state(sup: Supervisor) -> bool:
    try:
        sup.measured_q()
        return True
    except Exception:
        return False


async def _teardown(reader: EstopReader, sup: Supervisor) -> None:
    await sup.close()
    await reader.close()


async def _wait_for(cond, timeout_s=1.0):
    t_end = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > t_end:
            return False
        await asyncio.sleep(0.002)
    return True


# ---------------------------------------------------------------- over the pty
async def test_reader_opens_the_pty_slave_like_a_tty_and_reads_state():
    with EstopSim(enable=EnablePosition.MIDDLE) as sim:
        assert sim.port.startswith("/dev/pts/")
        reader = EstopReader(EstopConfig(port=sim.port))
        await reader.open()
        try:
            st = reader.state
            assert st.link_open and st.alive and not st.pressed and st.enable == EnablePosition.MIDDLE
            await asyncio.sleep(0.1)
            assert 4 <= reader.state.frames_ok - st.frames_ok <= 7  # 50 Hz heartbeat
            assert reader.state.frames_bad == 0
            assert reader.state.permits_motion(require_enabling=True) == (True, "")
        finally:
            await reader.close()


async def test_estop_press_stops_within_bound_and_latches_until_acknowledged():
    with EstopSim() as sim:
        reader, arm, sup = await _rig(sim)
        try:
            assert sup.motion_permitted() == (True, "")
            sim.press()
            assert await _wait_for(lambda: arm.stops)
            latency_s = arm.stops[0][0] - sim.change_monotonic  # both time.monotonic() clocks
            # design bound 50 ms (one frame on the wire + a loop turn; typically ~1 ms, see bench_gate);
            # asserted with room for a loaded CI host
            assert 0.0 <= latency_s < 0.1, f"press → stop took {latency_s * 1000:.1f} ms"
            assert sup.state == SafetyState.SAFE and "e-stop pressed" in sup.reason
            assert sup.fault_log[0].rule == "pressed"
            with pytest.raises(MotionRefused, match="SAFE"):
                sup.require_motion_permitted()
            with pytest.raises(AcknowledgeRefused, match="e-stop pressed"):
                sup.acknowledge("nurse A")
            sim.release()
            assert await _wait_for(lambda: not reader.state.pressed)
            assert sup.state == SafetyState.SAFE  # releasing does not resume
            rec = sup.acknowledge("nurse A")
            assert rec is not None and rec.values["operator"] == "nurse A"
            assert sup.state == SafetyState.NORMAL and sup.motion_permitted() == (True, "")
            assert [r.rule for r in sup.fault_log] == ["pressed", "acknowledged"]
        finally:
            await _teardown(reader, sup)


async def test_heartbeat_loss_for_100ms_stops():
    with EstopSim() as sim:
        reader, arm, sup = await _rig(sim, heartbeat_timeout_s=0.1)
        try:
            assert arm.stops == []
            sim.stop_sending()
            assert await _wait_for(lambda: arm.stops, 1.0)
            silent_s = arm.stops[0][0] - sim.last_frame_monotonic
            assert 0.095 <= silent_s < 0.25, f"stop {silent_s * 1000:.0f} ms after the last frame"
            assert sup.fault_log[0].rule == "heartbeat_lost"
            with pytest.raises(AcknowledgeRefused, match="no valid frame"):
                sup.acknowledge("op")
            sim.resume_sending()
            assert await _wait_for(lambda: reader.state.alive)
            sup.acknowledge("op")
            assert sup.motion_permitted()[0]
        finally:
            await _teardown(reader, sup)


async def test_burst_of_corrupted_bytes_stops_before_the_heartbeat_times_out():
    with EstopSim() as sim:
        reader, arm, sup = await _rig(sim, bad_frame_limit=3, bad_frame_window_s=1.0)
        try:
            sim.corrupt_next(3)
            assert await _wait_for(lambda: arm.stops, 1.0)
            assert sup.fault_log[0].rule == "bad_frame_burst"
            assert "heartbeat" not in sup.fault_log[0].message
            assert reader.state.frames_bad >= 3
            # the line recovered: a transient cause, acknowledgement is accepted
            await asyncio.sleep(0.05)
            sup.acknowledge("op")
            assert sup.state == SafetyState.NORMAL
        finally:
            await _teardown(reader, sup)


async def test_isolated_line_noise_below_the_burst_limit_does_not_stop():
    with EstopSim() as sim:
        reader, arm, sup = await _rig(sim, bad_frame_limit=3, bad_frame_window_s=0.2)
        try:
            for _ in range(3):
                sim.send_raw(b"\x00\x13noise\n")
                await asyncio.sleep(0.3)
            assert reader.state.frames_bad == 3
            assert arm.stops == [] and sup.state == SafetyState.NORMAL
        finally:
            await _teardown(reader, sup)


async def test_a_stuck_device_repeating_one_sequence_number_stops():
    with EstopSim() as sim:
        reader, arm, sup = await _rig(sim)
        try:
            sim.freeze_sequence(True)
            assert await _wait_for(lambda: arm.stops, 1.0)
            assert sup.fault_log[0].rule in ("bad_frame_burst", "heartbeat_lost")
        finally:
            await _teardown(reader, sup)


async def test_enabling_switch_released_refuses_moves_and_release_during_a_move_stops():
    with EstopSim(enable=EnablePosition.RELEASED) as sim:
        reader, arm, sup = await _rig(sim, require_enabling=True)
        try:
            ok, why = sup.motion_permitted()
            assert not ok and "middle position" in why
            with pytest.raises(MotionRefused, match="enabling switch is released"):
                sup.begin_motion(_traj())
            assert arm.stops == [] and sup.state == SafetyState.NORMAL  # refusing is not a fault
            sim.set_enable(EnablePosition.MIDDLE)
            assert await _wait_for(lambda: reader.state.enable == EnablePosition.MIDDLE)
            sup.begin_motion(_traj())
            sim.set_enable(EnablePosition.RELEASED)
            assert await _wait_for(lambda: arm.stops)
            assert sup.fault_log[0].rule == "enable_released" and sup.state == SafetyState.SAFE
            sim.set_enable(EnablePosition.MIDDLE)
            await _wait_for(lambda: reader.state.enable == EnablePosition.MIDDLE)
            sup.acknowledge("op")
            sim.set_enable(EnablePosition.PANIC)  # a reflex grip stops even when idle
            assert await _wait_for(lambda: len(arm.stops) == 2)
            assert sup.fault_log[-1].rule == "enable_panic"
            with pytest.raises(AcknowledgeRefused, match="panic"):
                sup.acknowledge("op")
        finally:
            await _teardown(reader, sup)


async def test_enabling_switch_not_required_by_config_allows_moves_when_released():
    with EstopSim(enable=EnablePosition.RELEASED) as sim:
        reader, arm, sup = await _rig(sim, require_enabling=False)
        try:
            assert sup.motion_permitted() == (True, "")
        finally:
            await _teardown(reader, sup)


def test_the_enabling_rule_lives_in_one_section_and_a_stray_copy_is_refused_by_name():
    """``[supervisor] require_enabling`` is the rule. The device section once had its own switch that
    validated and was never read: an engineer who set it there got unattended moves. Now it is refused."""
    from pydantic import ValidationError

    with pytest.raises(ValidationError, match="require_enabling"):
        EstopConfig(require_enabling=True)
    assert SupervisorConfig(require_enabling=True).require_enabling is True


async def test_device_fault_flag_stops():
    with EstopSim() as sim:
        reader, arm, sup = await _rig(sim)
        try:
            sim.set_flags(0x01)  # the two contact channels disagree
            assert await _wait_for(lambda: arm.stops)
            assert sup.fault_log[0].rule == "device_fault" and "0x01" in sup.reason
        finally:
            await _teardown(reader, sup)


async def test_unplugged_device_stops_and_a_replugged_one_under_the_same_name_allows_ack(tmp_path):
    link = tmp_path / "ttyESTOP"
    sim = EstopSim(link=link).start()
    reader, arm, sup = await _rig(sim, reconnect_initial_s=0.02)
    try:
        sim.unplug()
        assert await _wait_for(lambda: arm.stops, 1.0)
        assert sup.fault_log[0].rule in ("link_lost", "heartbeat_lost")
        with pytest.raises(AcknowledgeRefused):
            sup.acknowledge("op")
        sim2 = EstopSim(link=link).start()  # a new pty, the stable name re-pointed (udev style)
        try:
            assert await _wait_for(lambda: reader.state.alive and reader.state.link_open, 2.0)
            sup.acknowledge("op")
            assert sup.motion_permitted() == (True, "")
        finally:
            await _teardown(reader, sup)
            sim2.close()
    finally:
        sim.close()


async def test_missing_port_gives_a_clear_error_naming_it():
    reader = EstopReader(EstopConfig(port="/dev/ttyUSB_woundscan_missing"))
    with pytest.raises(DeviceDisconnected) as e:
        await reader.open()
    msg = str(e.value)
    assert "/dev/ttyUSB_woundscan_missing" in msg and "does not exist" in msg and e.value.operation == "open"


async def test_a_device_that_sends_no_valid_frames_fails_open_with_the_port_named():
    with EstopSim(sending=False) as sim:
        reader = EstopReader(EstopConfig(port=sim.port, first_frame_timeout_s=0.2))
        # a device speaking something else, once the port is open (opening flushes the input)
        asyncio.get_running_loop().call_later(0.05, sim.send_raw, b"$WSE1,garbage*0000\r\n")
        try:
            with pytest.raises(DeviceTimeout, match=f"estop@{sim.port}: open: no valid WSE1 frame.*1 bad"):
                await reader.open()
            assert not reader.state.link_open
        finally:
            await reader.close()


async def test_url_ports_without_a_descriptor_use_a_reader_thread():
    import serial

    port = serial.serial_for_url("loop://", timeout=0)

    def factory(url, **kw):
        assert url == "loop://"
        return port

    reader = EstopReader(EstopConfig(port="loop://"), serial_factory=factory)
    feeder_stop = False

    async def feed():
        seq = 0
        while not feeder_stop:
            port.write(encode_frame(EstopFrame(seq, seq >= 5, EnablePosition.MIDDLE)))
            seq += 1
            await asyncio.sleep(0.01)

    task = asyncio.create_task(feed())
    try:
        await reader.open()
        sub = reader.subscribe()
        kinds = []
        async for ev in sub:
            kinds.append(ev.kind)
            if ev.kind == EstopEventKind.PRESSED:
                break
        assert kinds[0] == EstopEventKind.SNAPSHOT and reader.state.pressed
    finally:
        feeder_stop = True
        await task
        await reader.close()


def test_estop_sim_runs_standalone_for_process_level_tests(tmp_path):
    import subprocess
    import sys

    proc = subprocess.Popen([sys.executable, "-m", "woundscan.mocks.estop_sim", "--link", str(tmp_path / "tty")],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                            cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    try:
        line = proc.stdout.readline().split()
        assert line[0] == "PORT" and line[1] == str(tmp_path / "tty")
        fd = os.open(line[1], os.O_RDONLY | os.O_NOCTTY)
        try:
            proc.stdin.write("press\n")
            proc.stdin.flush()
            assert proc.stdout.readline().strip() == "OK press"
            deadline = time.monotonic() + 2.0
            p, frames = FrameParser(), []
            while time.monotonic() < deadline and not any(isinstance(f, EstopFrame) and f.pressed for f in frames):
                frames += p.feed(os.read(fd, 256))
            assert any(isinstance(f, EstopFrame) and f.pressed for f in frames)
        finally:
            os.close(fd)
        proc.stdin.write("quit\n")
        proc.stdin.flush()
        assert proc.wait(5) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_the_readme_examples_are_valid_frames():
    from pathlib import Path

    text = (Path(__file__).resolve().parent.parent / "safety" / "README.md").read_text(encoding="utf-8")
    for line, pressed in ((b"$WSE1,1234,0,1,00*4F53", False), (b"$WSE1,1235,1,1,00*4D20", True)):
        assert line.decode() in text
        assert decode_frame(line).pressed is pressed
