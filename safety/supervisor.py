"""The safety supervisor: an independent asyncio task that stops the arm on any fault and latches SAFE.

It watches, on its own loop-clock timers (``loop.time()``):

* the arm state stream — active faults; tracking error between commanded and measured joints
  (> 2° by default). The commanded pose comes with the sample when the daemon knows it (e.g.
  ``reference_at(trajectory, elapsed_s)`` from the arm's execution progress); otherwise the
  supervisor uses the distance to the planned path, which is immune to the arm's preprocessing
  delay and servo lag but is only a lower bound of the deviation (up to 2× smaller when one
  joint is blocked while others move) — the arm's own following-error fault (5°) backs it up;
  unexpected motion while no move is running; execution time > 1.1 × planned + 0.5 s; the stream
  going stale (> 100 ms since the last sample) or ending;
* the event loop itself — a tick that comes back late by more than 50 ms means every other
  timer in the daemon was late too;
* free disk space in the output directory (data already acquired must not be lost);
* sensors — hooks the daemon calls (``sensor_lost`` / ``sensor_restored``);
* the e-stop / enabling device — events from ``woundscan.safety.estop.EstopReader``.

Any stop condition → ``stop_arm(reason)`` (an injected async callable, retried until it succeeds
or the retries run out), every stop listener is called (the gate revokes what it issued), and the
state latches SAFE with the reason; every fault goes to a time-ordered log. Leaving SAFE needs
``acknowledge(operator)``, which is refused while a cause persists (e-stop still pressed, stream
still stale, disk still full, ...). With a ``latch_path`` SAFE also survives a restart, and a run
that ended without ``close()`` (a crash, SIGKILL) makes the next one start SAFE. After an
acknowledgement the next move must start from the *measured* pose:
``measured_q()`` is what the gate checks against, and ``begin_motion`` re-checks it.

The arm keeps moving if this process freezes; the arm server's own keep-alive watchdog covers
that (DESIGN.md "Safety"). This supervisor covers everything the host can see.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import dataclasses
import enum
import logging
import math
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, AsyncIterable, Awaitable, Callable

import numpy as np
from numpy.typing import NDArray
from pydantic import Field

from woundscan.core.types import ArmState
from woundscan.core.config import StrictModel
from woundscan.core.trajectory import JointTrajectory
from woundscan.safety.estop import EnablePosition, EstopEvent, EstopEventKind, EstopState
from woundscan.safety.limits import SafetyError

log = logging.getLogger(__name__)


class SupervisorConfig(StrictModel):
    """Thresholds and timers of the safety supervisor (all on the event-loop clock)."""

    tick_s: float = Field(0.010, ge=0.001, le=0.05, description="Watchdog period.")
    state_max_age_s: float = Field(0.100, ge=0.005, le=1.0, description="Arm state older than this → stop.")
    first_state_timeout_s: float = Field(2.0, ge=0.01, le=30.0,
                                         description="Grace for the first arm state after start().")
    tracking_error_limit_rad: float = Field(
        math.radians(2.0), gt=0.0, le=math.radians(5.0),
        description="Commanded vs measured joint difference → stop (the actuators fault at 5°).")
    execution_time_factor: float = Field(1.1, ge=1.0, le=5.0, description="A move may take factor × planned ...")
    execution_time_margin_s: float = Field(0.5, ge=0.0, le=30.0, description="... + this margin, else stop.")
    loop_lag_limit_s: float = Field(0.050, ge=0.005, le=1.0, description="Event-loop lag above this → stop.")
    min_free_disk_bytes: int = Field(2 * 1024 ** 3, ge=0, description="Free space in the output dir below → stop.")
    disk_check_period_s: float = Field(1.0, ge=0.05, le=60.0, description="How often free space is checked.")
    stop_timeout_s: float = Field(1.0, gt=0.0, le=10.0, description="Timeout of one stop_arm() call.")
    stop_attempts: int = Field(3, ge=1, le=20, description="stop_arm() attempts before giving up (logged).")
    rest_speed_rad_s: float = Field(0.01, gt=0.0, le=0.5, description="An interrupted move counts as stopped "
                                                                    "once every joint is slower than this.")
    stop_settle_timeout_s: float = Field(3.0, gt=0.0, le=30.0, description="An interrupted move must come to "
                                                                          "rest within this, else stop.")
    start_tolerance_rad: float = Field(math.radians(0.5), gt=0.0, le=math.radians(5.0),
                                       description="begin_motion: trajectory start vs measured pose.")
    require_estop_device: bool = Field(True, description="Refuse moves unless an e-stop device is attached "
                                                         "and healthy.")
    require_enabling: bool = Field(False, description="Refuse moves (and stop them) unless the enabling "
                                                      "switch is held in its middle position.")


class SafetyState(str, enum.Enum):
    NORMAL = "normal"
    SAFE = "safe"


@dataclass(frozen=True)
class FaultRecord:
    """One entry of the fault log. ``time_s`` is the loop clock, ``wall_time`` UTC seconds."""

    time_s: float
    wall_time: float
    source: str  # "arm", "loop", "disk", "sensor", "estop", "daemon", "operator"
    rule: str  # e.g. "tracking_error", "state_stale", "pressed", "acknowledged"
    message: str
    values: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def reference_at(trajectory: JointTrajectory, t_s: float) -> NDArray[np.float64]:
    """The planned joint positions ``t_s`` into a trajectory (linear between samples, clamped)."""
    t = trajectory.t_s
    return np.array([np.interp(t_s, t, trajectory.q[:, j]) for j in range(trajectory.dof)])


async def arm_client_states(client: Any, timeout_s: float = 1.0):
    """The supervisor's arm input from an ``woundscan.drivers.kinova.client.ArmClient`` (duck-typed: anything
    with ``wait_state(predicate, timeout_s)`` returning ``ArmState`` samples with a ``sequence``). It never ends on its own: while the client has no new state it keeps
    waiting (the supervisor's staleness rule is what reacts), so the supervisor gets the arm back
    when the link recovers."""
    from woundscan.core.errors import DeviceError

    last = None
    while True:
        try:
            s = await client.wait_state(lambda st: st.sequence != last, timeout_s=timeout_s)
        except DeviceError:
            await asyncio.sleep(min(timeout_s, 0.1))  # link down or not connected yet: retry
            continue
        last = s.sequence
        yield s


class MotionRefused(SafetyError):
    """A move was asked for while the supervisor does not permit one. The message says why."""


class AcknowledgeRefused(SafetyError):
    """SAFE cannot be left yet: a cause of the stop persists."""


class StaleState(SafetyError):
    """No sufficiently fresh measured arm state to start a move from."""


StopArm = Callable[[str], Awaitable[Any]]
StopListener = Callable[[FaultRecord], None]


@dataclass
class _Motion:
    trajectory: JointTrajectory
    t_begin: float
    deadline: float
    path_index: int = 0


class Supervisor:
    """See the module docstring. Lifecycle: ``await start()`` … ``await close()``."""

    def __init__(self, config: SupervisorConfig, stop_arm: StopArm, *,
                 arm_states: AsyncIterable[ArmState] | None = None,
                 estop_events: AsyncIterable[EstopEvent] | None = None,
                 output_dir: str | Path | None = None,
                 disk_free_bytes: Callable[[Path], int] | None = None,
                 latch_path: str | Path | None = None) -> None:
        self.config = config
        self._stop_arm = stop_arm
        self._arm_states = arm_states
        self._estop_events = estop_events
        self._output_dir = Path(output_dir) if output_dir is not None else None
        self._disk_free = disk_free_bytes or (lambda p: shutil.disk_usage(p).free)
        self._state = SafetyState.NORMAL
        self._reason = ""
        self._log: list[FaultRecord] = []
        self._active: dict[str, str] = {}  # persistent causes: key → message; ack refused while any
        self._seen: set[str] = set()  # transient conditions already logged since the last ack
        self._listeners: list[StopListener] = []
        self._tasks: list[asyncio.Task] = []
        self._stop_tasks: set[asyncio.Task] = set()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._last_sample: ArmState | None = None
        self._last_rx: float | None = None
        self._started_at = 0.0
        self._hold_q: NDArray[np.float64] | None = None
        # after an interrupted move (abort, error): when the wind-down began, and the last sample
        # (time, q) for the speed estimate; the hold pose is the pose the arm actually stops at
        self._winding_down_since: float | None = None
        self._rest_window: collections.deque[tuple[float, NDArray[np.float64]]] = collections.deque()
        self._motion: _Motion | None = None
        # Samples can reach us late (a blocked loop, a backlog in the state stream) while the end of
        # a move arrives on its own stream: a sample captured while the arm still moved must not be
        # judged against the hold pose. The arm host's clock is mapped to ours by the smallest
        # (receive - capture) of recent samples (clock offset + the fastest delivery seen), so a
        # sample captured after the move ended is never mistaken for an earlier one.
        self._move_ended_wall: float | None = None
        self._clock_offsets: collections.deque[float] = collections.deque(maxlen=256)
        self._estop: EstopState | None = None
        self._next_disk_check = 0.0
        self._closing = False
        self.stop_calls = 0  # completed stop_arm() calls (for tests and the status topic)
        # SAFE survives a restart: the latch file says "running" while we run and "safe" once
        # latched; a new supervisor finding either starts SAFE (a crash mid-move must not resume)
        self._latch_path = Path(latch_path) if latch_path is not None else None

    # ------------------------------------------------------------------ lifecycle
    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        self._loop = loop
        self._started_at = loop.time()
        self._next_disk_check = self._started_at
        self._restore_latch()
        self._tasks.append(loop.create_task(self._watchdog(), name="supervisor-watchdog"))
        if self._arm_states is not None:
            self._tasks.append(loop.create_task(self._consume_arm(), name="supervisor-arm-states"))
        if self._estop_events is not None:
            self._tasks.append(loop.create_task(self._consume_estop(), name="supervisor-estop"))

    async def close(self) -> None:
        self._closing = True
        # cancel until done: asyncio.wait_for (3.11) can swallow a cancellation that races with
        # its inner future completing, and an input stream may sit in such a call
        for t in self._tasks:
            for _ in range(50):
                if t.done():
                    break
                t.cancel()
                await asyncio.wait([t], timeout=0.1)
            if t.done() and not t.cancelled() and t.exception() is not None:
                log.debug("supervisor task ended with %r", t.exception())
        self._tasks.clear()
        # a stop in flight is allowed to finish: it is the one call that must not be cut short
        if self._stop_tasks:
            await asyncio.wait(list(self._stop_tasks), timeout=self.config.stop_timeout_s * self.config.stop_attempts)
        for t in list(self._stop_tasks):
            for _ in range(50):
                if t.done():
                    break
                t.cancel()
                await asyncio.wait([t], timeout=0.1)
        if self._latch_path is not None and self._state == SafetyState.NORMAL:
            self._latch_path.unlink(missing_ok=True)  # a clean shutdown leaves nothing latched

    # ------------------------------------------------------------------ the latch file
    def _write_latch(self, state: str) -> None:
        if self._latch_path is None:
            return
        import json
        import os

        data = {"state": state, "reason": self._reason, "wall_time": time.time(), "pid": os.getpid()}
        tmp = self._latch_path.with_name(self._latch_path.name + ".tmp")
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
            with os.fdopen(fd, "w", encoding="utf-8") as f:
                json.dump(data, f)
            os.replace(tmp, self._latch_path)
        except OSError as e:  # the latch is a second line of defence; a write failure is logged
            self._log.append(FaultRecord(self._now(), time.time(), "supervisor", "latch_write_failed",
                                         f"cannot write {self._latch_path}: {e}"))

    def _restore_latch(self) -> None:
        if self._latch_path is None:
            return
        import json

        try:
            data = json.loads(self._latch_path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            data = None
        except (OSError, ValueError) as e:
            data = {"state": "unreadable", "reason": str(e)}
        if data is None:
            self._write_latch("running")
        elif data.get("state") == "safe":
            self.trip("supervisor", "latched_from_previous_run",
                      f"the previous run ended SAFE and was not acknowledged ({data.get('reason', '')})")
        elif data.get("state") == "running":
            self.trip("supervisor", "unclean_shutdown",
                      f"the previous run (pid {data.get('pid')}) ended without shutting down: it may have "
                      f"crashed mid-move")
        else:
            self.trip("supervisor", "latch_unreadable", f"latch file {self._latch_path}: {data.get('reason')}")

    async def __aenter__(self) -> "Supervisor":
        await self.start()
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    # ------------------------------------------------------------------ status
    @property
    def state(self) -> SafetyState:
        return self._state

    @property
    def is_safe_state(self) -> bool:
        """True while latched SAFE (the name avoids suggesting NORMAL is unsafe)."""
        return self._state == SafetyState.SAFE

    @property
    def reason(self) -> str:
        """Why SAFE was entered (the first fault), "" in NORMAL."""
        return self._reason

    @property
    def fault_log(self) -> list[FaultRecord]:
        return list(self._log)

    @property
    def active_causes(self) -> dict[str, str]:
        return dict(self._active)

    @property
    def estop_state(self) -> EstopState | None:
        return self._estop

    @property
    def moving(self) -> bool:
        return self._motion is not None

    def add_stop_listener(self, cb: StopListener) -> None:
        """``cb(record)`` runs synchronously on every stop (e.g. ``gate.revoke_all``)."""
        self._listeners.append(cb)

    def _now(self) -> float:
        loop = self._loop or asyncio.get_running_loop()
        return loop.time()

    # ------------------------------------------------------------------ faults
    def trip(self, source: str, rule: str, message: str, values: dict[str, Any] | None = None, *,
             persistent_key: str | None = None) -> FaultRecord:
        """Record a fault, stop the arm and latch SAFE. ``persistent_key`` marks a cause that must
        clear (``clear_cause``) before an acknowledgement is accepted."""
        rec = FaultRecord(self._now(), time.time(), source, rule, message, dict(values or {}))
        self._log.append(rec)
        if persistent_key is not None:
            self._active[persistent_key] = message
        if self._state == SafetyState.NORMAL:
            self._state = SafetyState.SAFE
            self._reason = f"{source}: {message}"
            log.error("SAFE: %s", self._reason)
            self._write_latch("safe")
        else:
            log.warning("fault while SAFE: %s: %s", source, message)
        self._motion = None
        for cb in list(self._listeners):
            try:
                cb(rec)
            except Exception:  # one broken listener must not prevent the stop
                log.exception("stop listener failed")
        if not self._closing:
            t = (self._loop or asyncio.get_running_loop()).create_task(self._do_stop(rec.message))
            self._stop_tasks.add(t)
            t.add_done_callback(self._stop_tasks.discard)
        return rec

    def _trip_once(self, key: str, source: str, rule: str, message: str, values: dict[str, Any] | None = None,
                   persistent: bool = True) -> None:
        """Trip for a condition that is re-detected every tick or sample: log it once.

        A persistent cause stays in ``active_causes`` until ``clear_cause`` (and blocks the
        acknowledgement); a transient one (an event such as a tracking error) is only suppressed
        from repeating until the next acknowledgement."""
        if key in self._active or key in self._seen:
            return
        if persistent:
            self.trip(source, rule, message, values, persistent_key=key)
        else:
            self._seen.add(key)
            self.trip(source, rule, message, values)

    def clear_cause(self, key: str) -> None:
        """A persistent cause is gone (the supervisor stays SAFE until acknowledged)."""
        self._active.pop(key, None)

    async def _do_stop(self, why: str) -> None:
        for attempt in range(1, self.config.stop_attempts + 1):
            try:
                await asyncio.wait_for(self._stop_arm(why), self.config.stop_timeout_s)
                self.stop_calls += 1
                return
            except asyncio.CancelledError:
                raise
            except Exception as e:  # the stop failing is itself a fault worth a log line
                msg = f"stop_arm attempt {attempt}/{self.config.stop_attempts} failed: {type(e).__name__}: {e}"
                self._log.append(FaultRecord(self._now(), time.time(), "supervisor", "stop_failed", msg))
                log.error(msg)
                await asyncio.sleep(min(0.05 * attempt, 0.2))

    # ------------------------------------------------------------------ hooks the daemon calls
    def sensor_lost(self, sensor: str, detail: str = "") -> None:
        self._trip_once(f"sensor.{sensor}", "sensor", "sensor_lost",
                        f"{sensor} lost" + (f": {detail}" if detail else ""), {"sensor": sensor})

    def sensor_restored(self, sensor: str) -> None:
        self.clear_cause(f"sensor.{sensor}")

    def motion_permitted(self) -> tuple[bool, str]:
        """(ok, why not) for starting a move now."""
        if self._state == SafetyState.SAFE:
            return False, f"supervisor is SAFE ({self._reason}); an operator must acknowledge"
        if self._motion is not None:
            return False, "a move is already running"
        if self._arm_states is None:
            return False, "no arm state stream attached"
        try:
            self.measured_q()
        except StaleState as e:
            return False, str(e)
        if self._estop is None:
            if self.config.require_estop_device:
                return False, "no e-stop device attached (required by supervisor.require_estop_device)"
        else:
            ok, why = self._estop.permits_motion(self.config.require_enabling)
            if not ok:
                return False, why
        if self._active:
            return False, "active causes: " + "; ".join(self._active.values())
        return True, ""

    def enabling_held(self) -> bool:
        """The enabling device's switch is in its middle position now (False without a device)."""
        return self._estop is not None and self._estop.enable == EnablePosition.MIDDLE

    def require_motion_permitted(self) -> None:
        ok, why = self.motion_permitted()
        if not ok:
            raise MotionRefused(f"move refused: {why}")

    def measured_q(self, max_age_s: float | None = None) -> NDArray[np.float64]:
        """The latest measured joint positions (the gate's ``measured_q``); raises if too old."""
        max_age = self.config.state_max_age_s if max_age_s is None else max_age_s
        if self._last_sample is None or self._last_rx is None:
            raise StaleState("no measured arm state received yet")
        age = self._now() - self._last_rx
        if age > max_age:
            raise StaleState(f"measured arm state is {age * 1000:.0f} ms old (limit {max_age * 1000:.0f} ms)")
        return self._last_sample.q.copy()

    def begin_motion(self, trajectory: JointTrajectory) -> None:
        """Call right before ``ArmClient.execute``: checks permission and the start against the measured pose."""
        self.require_motion_permitted()
        q = self.measured_q()
        dev = np.abs(trajectory.q[0] - q)
        if q.shape != trajectory.q[0].shape or float(dev.max()) > self.config.start_tolerance_rad:
            j = int(np.argmax(dev)) if q.shape == trajectory.q[0].shape else -1
            raise MotionRefused(f"move refused: trajectory starts {math.degrees(float(dev.max())):.2f}° from the "
                                f"measured pose at joint_{j + 1} (limit "
                                f"{math.degrees(self.config.start_tolerance_rad):.2f}°)")
        now = self._now()
        self._move_ended_wall = None
        deadline = now + self.config.execution_time_factor * trajectory.duration_s + self.config.execution_time_margin_s
        self._motion = _Motion(trajectory, now, deadline)

    def end_motion(self, completed: bool = True) -> None:
        """Call when the move finished: the trajectory's end pose becomes the hold pose. A move that
        did not complete (aborted, failed, cancelled) stops somewhere on the way: the arm is then
        watched until it comes to rest, and where it rests becomes the hold pose."""
        m = self._motion
        self._motion = None
        if m is None:
            return
        self._move_ended_wall = time.time()
        if completed:
            self._hold_q = np.array(m.trajectory.q[-1])
        else:
            self._hold_q = None
            self._winding_down_since = self._now()
            self._rest_window.clear()

    @contextlib.asynccontextmanager
    async def motion(self, trajectory: JointTrajectory):
        """``async with supervisor.motion(traj): await client.execute(traj)``."""
        self.begin_motion(trajectory)
        try:
            yield
        except BaseException:
            self.end_motion(completed=False)
            raise
        self.end_motion()

    def acknowledge(self, operator: str) -> FaultRecord | None:
        """Leave SAFE. Refused (AcknowledgeRefused) while a cause persists. None if not SAFE."""
        operator = (operator or "").strip()
        if not operator:
            raise AcknowledgeRefused("acknowledge needs the operator's name")
        if self._state != SafetyState.SAFE:
            return None
        if self._active:
            raise AcknowledgeRefused("cannot leave SAFE while: " + "; ".join(self._active.values()))
        if self._arm_states is not None:
            try:
                q = self.measured_q()
            except StaleState as e:
                raise AcknowledgeRefused(f"cannot leave SAFE: {e}") from None
            self._hold_q = q
        self._winding_down_since = None  # the arm is where it stopped: that is the hold pose now
        rec = FaultRecord(self._now(), time.time(), "operator", "acknowledged",
                          f"SAFE acknowledged by {operator} (was: {self._reason})", {"operator": operator})
        self._log.append(rec)
        self._seen.clear()
        self._state = SafetyState.NORMAL
        self._reason = ""
        self._write_latch("running")
        log.warning("%s", rec.message)
        return rec

    # ------------------------------------------------------------------ watchers
    async def _watchdog(self) -> None:
        loop = asyncio.get_running_loop()
        tick = self.config.tick_s
        expected = loop.time() + tick
        while True:
            await asyncio.sleep(max(0.0, expected - loop.time()))
            now = loop.time()
            lag = now - expected
            expected = now + tick
            if lag > self.config.loop_lag_limit_s:
                self._trip_once("loop.lag", "loop", "loop_lag",
                                f"event loop lagged {lag * 1000:.0f} ms (limit {self.config.loop_lag_limit_s * 1000:.0f} ms)",
                                {"lag_s": lag}, persistent=False)
            self._check_state_age(now)
            self._check_overtime(now)
            if self._output_dir is not None and now >= self._next_disk_check:
                self._next_disk_check = now + self.config.disk_check_period_s
                self._check_disk()

    def _check_state_age(self, now: float) -> None:
        if self._arm_states is None:
            return
        if self._last_rx is None:
            if now - self._started_at > self.config.first_state_timeout_s:
                self._trip_once("arm.stale", "arm", "state_stale",
                                f"no arm state within {self.config.first_state_timeout_s:g} s of start",
                                {"age_s": now - self._started_at})
            return
        age = now - self._last_rx
        if age > self.config.state_max_age_s:
            self._trip_once("arm.stale", "arm", "state_stale",
                            f"arm state stream stale: last sample {age * 1000:.0f} ms ago "
                            f"(limit {self.config.state_max_age_s * 1000:.0f} ms)", {"age_s": age})

    def _check_overtime(self, now: float) -> None:
        m = self._motion
        if m is None or now <= m.deadline:
            return
        planned = m.trajectory.duration_s
        self._trip_once("motion.overtime", "arm", "execution_overtime",
                        f"move still running after {now - m.t_begin:.2f} s (planned {planned:.2f} s, limit "
                        f"{m.deadline - m.t_begin:.2f} s)",
                        {"elapsed_s": now - m.t_begin, "planned_s": planned}, persistent=False)

    def _check_disk(self) -> None:
        assert self._output_dir is not None
        try:
            free = int(self._disk_free(self._output_dir))
        except OSError as e:
            self._trip_once("disk", "disk", "disk_unavailable",
                            f"cannot read free space of {self._output_dir}: {e}", {"path": str(self._output_dir)})
            return
        if free < self.config.min_free_disk_bytes:
            self._trip_once("disk", "disk", "disk_low",
                            f"only {free / 1e6:.0f} MB free in {self._output_dir} "
                            f"(minimum {self.config.min_free_disk_bytes / 1e6:.0f} MB)",
                            {"free_bytes": free, "min_free_bytes": self.config.min_free_disk_bytes})
        else:
            self.clear_cause("disk")

    async def _consume_arm(self) -> None:
        assert self._arm_states is not None
        try:
            async for s in self._arm_states:
                if self._closing:
                    return
                self._on_arm_sample(s)
        except asyncio.CancelledError:
            raise
        except Exception as e:  # the stream failing is a fault, not a crash of the supervisor
            self.trip("arm", "state_stream_failed", f"arm state stream failed: {type(e).__name__}: {e}")
            return
        if not self._closing:
            self.trip("arm", "state_stream_ended", "arm state stream ended")

    def _on_arm_sample(self, s: ArmState) -> None:
        q = np.asarray(s.q, dtype=np.float64)
        if q.ndim != 1 or not np.all(np.isfinite(q)):
            self._trip_once("arm.bad_state", "arm", "bad_state", f"non-finite measured joints {q.tolist()}",
                            persistent=False)
            return
        now = self._now()
        self._last_sample = dataclasses.replace(s, q=q)
        self._last_rx = now
        captured_during_move = False
        # capture time at the arm (0 = unknown): ages use the receive time; the capture time only
        # tells a sample delivered late from one taken after a move ended
        if s.capture_time_s > 0.0:
            rx_wall = time.time()
            self._clock_offsets.append(rx_wall - s.capture_time_s)
            if self._move_ended_wall is not None:
                captured_during_move = s.capture_time_s + min(self._clock_offsets) < self._move_ended_wall
                if not captured_during_move:
                    self._move_ended_wall = None
        self.clear_cause("arm.stale")
        active_faults = [f.reason for f in s.faults]
        if active_faults:
            self._trip_once("arm.fault", "arm", "arm_fault", "arm reports faults: " + ", ".join(active_faults),
                            {"faults": active_faults})
        else:
            self.clear_cause("arm.fault")
        if self._state == SafetyState.SAFE:
            return
        limit = self.config.tracking_error_limit_rad
        m = self._motion
        if m is not None:
            if s.q_commanded is not None:
                err_vec = np.abs(np.asarray(s.q_commanded, dtype=np.float64) - q)
                err, what = float(err_vec.max()), "commanded"
            else:
                err_vec, err = self._path_error(m, q)
                what = "planned path"
            if err > limit:
                j = int(np.argmax(err_vec))
                self._trip_once("arm.tracking", "arm", "tracking_error",
                                f"tracking error {math.degrees(err):.2f}° at joint_{j + 1} vs {what} "
                                f"(limit {math.degrees(limit):.2f}°)",
                                {"error_rad": err, "joint": j + 1, "reference": what}, persistent=False)
            return
        if captured_during_move:
            return  # taken before the move ended, delivered after: the hold pose does not apply yet
        if self._winding_down_since is not None:
            speed = self._speed(s, q, now)
            if speed is not None and speed < self.config.rest_speed_rad_s:
                self._winding_down_since = None
                self._hold_q = q.copy()
            elif now - self._winding_down_since > self.config.stop_settle_timeout_s:
                self._winding_down_since = None
                self._trip_once("arm.not_stopping", "arm", "not_stopping",
                                f"arm still moving {self.config.stop_settle_timeout_s:g} s after an interrupted move",
                                persistent=False)
            return
        if self._hold_q is None:
            self._hold_q = q.copy()
            return
        dev = np.abs(q - self._hold_q)
        if float(dev.max()) > limit:
            j = int(np.argmax(dev))
            self._trip_once("arm.unexpected_motion", "arm", "unexpected_motion",
                            f"arm moved {math.degrees(float(dev.max())):.2f}° at joint_{j + 1} with no move running",
                            {"error_rad": float(dev.max()), "joint": j + 1}, persistent=False)

    _REST_WINDOW_S = 0.05

    def _speed(self, s: ArmState, q: NDArray[np.float64], now: float) -> float | None:
        """Fastest joint speed (rad/s) while winding down: the largest of the measured one (if the
        sample has it) and the displacement over the last 50 ms (samples can repeat a pose between
        two measurements, so one step is not enough). None until the window is full."""
        win = self._rest_window
        win.append((now, q))
        while len(win) > 2 and now - win[1][0] >= self._REST_WINDOW_S:
            win.popleft()
        t0, q0 = win[0]
        if now - t0 < self._REST_WINDOW_S:
            return None
        speed = float(np.abs(q - q0).max() / (now - t0))
        if s.dq is not None:
            speed = max(speed, float(np.abs(np.asarray(s.dq, dtype=np.float64)).max()))
        return speed

    @staticmethod
    def _path_error(m: _Motion, q: NDArray[np.float64]) -> tuple[NDArray[np.float64], float]:
        """Distance (max over joints) from ``q`` to the nearest planned sample at or after the last match.

        Progress along the path is monotone, so the search starts where the previous one matched."""
        path = m.trajectory.q
        seg = path[m.path_index:]
        d = np.abs(seg - q).max(axis=1)
        k = int(np.argmin(d))
        m.path_index += k
        return np.abs(path[m.path_index] - q), float(d[k])

    async def _consume_estop(self) -> None:
        assert self._estop_events is not None
        try:
            async for ev in self._estop_events:
                if self._closing:
                    return
                self._on_estop(ev)
        except asyncio.CancelledError:
            raise
        except Exception as e:
            self._estop = None
            self.trip("estop", "stream_failed", f"e-stop event stream failed: {type(e).__name__}: {e}",
                      persistent_key="estop.stream")
            return
        if not self._closing:
            self._estop = None
            self.trip("estop", "stream_ended", "e-stop event stream ended (reader closed)",
                      persistent_key="estop.stream")

    def _on_estop(self, ev: EstopEvent) -> None:
        self._estop = ev.state
        st = ev.state
        k = ev.kind
        if k == EstopEventKind.PRESSED:
            self._trip_once("estop.pressed", "estop", "pressed", "e-stop pressed")
        elif k == EstopEventKind.HEARTBEAT_LOST:
            self._trip_once("estop.heartbeat", "estop", "heartbeat_lost", ev.detail or "e-stop heartbeat lost")
        elif k == EstopEventKind.LINK_LOST:
            self._trip_once("estop.link", "estop", "link_lost", ev.detail or "e-stop serial link lost")
        elif k == EstopEventKind.BAD_FRAME_BURST:
            self._trip_once("estop.bad_frames", "estop", "bad_frame_burst", ev.detail, persistent=False)
        elif k == EstopEventKind.DEVICE_FAULT:
            self._trip_once("estop.device", "estop", "device_fault", ev.detail)
        elif k == EstopEventKind.ENABLE_CHANGED:
            if st.enable == EnablePosition.PANIC:
                self._trip_once("estop.panic", "estop", "enable_panic", "enabling switch fully pressed (panic)")
            elif self._motion is not None and self.config.require_enabling and st.enable != EnablePosition.MIDDLE:
                self.trip("estop", "enable_released", "enabling switch released during a move")
        # clear what the state shows is over (SAFE stays latched until acknowledged)
        if not st.pressed:
            self.clear_cause("estop.pressed")
        if st.alive:
            self.clear_cause("estop.heartbeat")
        if st.link_open and st.alive:
            self.clear_cause("estop.link")
        if not st.flags:
            self.clear_cause("estop.device")
        if st.enable != EnablePosition.PANIC:
            self.clear_cause("estop.panic")
        if k == EstopEventKind.SNAPSHOT and st.link_open and st.pressed and st.alive:
            self._trip_once("estop.pressed", "estop", "pressed", "e-stop pressed")
