"""The arm server host: one process that owns the arm, serves ``arm.proto`` and keeps it safe.

Polymetis style: the real arm (Kortex bridge) and the simulator are interchangeable *backends* of
this one host, and the watchdog lives here, next to the hardware. The host

* hands out one control lease at a time (a second client is refused ``REASON_BUSY``);
* runs a watchdog thread: during motion, no keep-alive from the lease holder for
  ``watchdog_timeout_s`` (backend time) → controlled stop, execution aborted ``REASON_WATCHDOG``
  and the lease revoked; without keep-alives for ``lease_timeout_s`` the lease lapses;
* stops the motion when the client that started it cancels its execute call or disappears;
* checks every trajectory itself (joint positions, joint speeds, workspace box: ``guard``), whoever
  sends it, before the backend sees it;
* listens only on a closed link: an owner-only unix socket, or TCP with mutual TLS (``link``);
* streams the measured state at the rate each subscriber asks for;
* stops the arm before it shuts down (SIGTERM).

Backends are synchronous and thread-safe (Kortex calls block); the host calls them from threads.
The watchdog is a thread of its own so a busy event loop cannot delay it.
"""

from __future__ import annotations

import asyncio
import itertools
import logging
import os
import secrets
import threading
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, Callable

import grpc
import numpy as np
from numpy.typing import NDArray
from pydantic import Field, model_validator

from woundscan.core.types import ArmState
from woundscan.core.config import StrictModel
from woundscan.drivers.kinova import contract
from woundscan.drivers.kinova.contract import VisionCalibration, fault  # noqa: F401  (the backends' API)
from woundscan.drivers.kinova.pb import arm_pb2 as pb
from woundscan.drivers.kinova.pb import arm_pb2_grpc as pb_grpc
from woundscan.drivers.kinova import link
from woundscan.drivers.kinova.guard import ServerGuard, WorkspaceBox
from woundscan.core.trajectory import JointTrajectory

log = logging.getLogger(__name__)

PROTOCOL_VERSION = pb.PROTOCOL_VERSION_CURRENT
TERMINAL_PHASES = (pb.EXECUTION_PHASE_COMPLETED, pb.EXECUTION_PHASE_ABORTED)
MIN_STATE_RATE_HZ = 100.0
MAX_STATE_RATE_HZ = 1000.0


def software_version() -> str:
    try:
        from importlib.metadata import version

        return version("woundscan")
    except Exception:  # running from a source tree that is not installed
        return "0+unknown"


# ---------------------------------------------------------------------------------------------
# What a backend produces and consumes (plain Python: no protobuf inside the backends)


@dataclass(frozen=True)
class BackendInfo:
    model: str
    dof: int
    position_min_rad: NDArray[np.float64]
    position_max_rad: NDArray[np.float64]
    velocity_max_rad_s: NDArray[np.float64]
    acceleration_max_rad_s2: NDArray[np.float64]
    firmware_version: str
    backend: str  # "sim", "kortex"
    device: str  # human name for error messages, e.g. "kinova-gen3@192.168.1.10"
    time_scale: float = 1.0
    start_tolerance_rad: float = 0.0175


@dataclass(frozen=True)
class ExecEvent:
    phase: int  # pb.ExecutionPhase
    progress: float = 0.0
    elapsed_s: float = 0.0
    reason: int = pb.REASON_NONE
    text: str = ""
    max_following_error_rad: float = 0.0
    q: tuple[float, ...] = ()


class BackendRejected(Exception):
    """A backend refused a command (trajectory validation, clear faults while moving, …)."""

    def __init__(self, reason: int, text: str) -> None:
        self.reason = reason
        self.text = text
        super().__init__(f"{pb.ReasonCode.Name(reason)}: {text}")


ExecListener = Callable[[ExecEvent], None]


class ArmBackend(ABC):
    """What moves (or simulates) the arm. Every method may block; every method is thread-safe.

    ``begin_trajectory`` validates and starts a motion and returns at once; from then on the backend
    reports PREPROCESS_END / STARTED / PROGRESS and exactly one terminal event (COMPLETED or
    ABORTED) to ``listener``, from any thread. ``stop`` ends a running execution ABORTED with the
    given reason after a controlled (within-limits) deceleration.
    """

    @abstractmethod
    def start(self) -> None: ...

    @abstractmethod
    def close(self) -> None: ...

    @abstractmethod
    def info(self) -> BackendInfo: ...

    @abstractmethod
    def clock(self) -> float:
        """Backend time in seconds (sim time for the simulator, monotonic wall time for the arm)."""

    @abstractmethod
    def read_state(self) -> ArmState | None:
        """The newest measured state, or None if the arm has produced nothing new (stalled link)."""

    @abstractmethod
    def begin_trajectory(self, trajectory: JointTrajectory, listener: ExecListener) -> None:
        """Raise ``BackendRejected`` if the trajectory is refused; else start it and return."""

    @abstractmethod
    def stop(self, reason: int = pb.REASON_STOPPED, text: str = "stop requested") -> None: ...

    @abstractmethod
    def emergency_stop(self) -> None: ...

    @abstractmethod
    def clear_faults(self) -> None:
        """Raise ``BackendRejected`` if the faults cannot be cleared now."""

    @abstractmethod
    def camera_calibration(self) -> VisionCalibration: ...

    def read_states_since(self, backend_time_s: float) -> list[ArmState]:
        """Every buffered sample newer than ``backend_time_s``, oldest first (backends with a 1 kHz
        feedback history override this so a stream can deliver 1 kHz without 1 ms wake-ups)."""
        s = self.read_state()
        return [s] if s is not None and s.backend_time_s > backend_time_s else []

    def is_executing(self) -> bool:
        s = self.read_state()
        return bool(s is not None and s.executing)

    def register_services(self, server: grpc.aio.Server, host: "ArmServiceHost") -> None:
        """Add backend-specific services (the simulator's SimTruth). Default: none."""


# ---------------------------------------------------------------------------------------------


class ArmServerConfig(StrictModel):
    """``[server]`` section of the arm server's config file."""

    watchdog_timeout_s: float = Field(
        0.1, ge=0.01, le=2.0,
        description="backend time without keep-alive during motion before the controlled stop")
    lease_timeout_s: float = Field(
        0.5, ge=0.02, le=60.0, description="backend time without keep-alive after which control lapses")
    default_state_rate_hz: float = Field(250.0, ge=MIN_STATE_RATE_HZ, le=MAX_STATE_RATE_HZ,
                                         description="state stream rate when a client asks for 0")
    progress_period_s: float = Field(0.05, ge=0.005, le=1.0,
                                     description="backend time between execution progress updates")
    shutdown_stop_timeout_s: float = Field(3.0, ge=0.1, le=30.0,
                                           description="wall time to wait for the arm to stop on shutdown")
    workspace: WorkspaceBox | None = Field(
        None, description="[server.workspace]: the box the flange must stay in (base frame, m); every "
                          "trajectory leaving it is refused REASON_WORKSPACE. A station sets it (the bench "
                          "passes the gate's workspace); without it only the joint rules are checked")
    joint_speed_max_rad_s: list[float] | None = Field(
        None, min_length=1, description="per-joint speed limit of the server's check, tighter than the "
                                        "arm's own (rad/s); default: the backend's limits")

    @model_validator(mode="after")
    def _lease_covers_watchdog(self) -> "ArmServerConfig":
        if self.lease_timeout_s < self.watchdog_timeout_s:
            raise ValueError("lease_timeout_s must be >= watchdog_timeout_s")
        return self


@dataclass
class _Lease:
    token: str
    client_name: str
    last_keepalive_s: float  # backend time


class _ToolPose:
    """Lazy FK: the kinematic model is optional for the server (it only adds the tool pose)."""

    def __init__(self) -> None:
        self._fk: Callable[[Any], NDArray[np.float64]] | None = None
        self._tried = False

    def load(self) -> None:
        """Build the model now (hundreds of ms: in a thread at start, never on a streaming loop)."""
        if not self._tried:
            self._tried = True
            try:
                from woundscan.drivers.kinova.kinematics import Gen3Kinematics

                self._fk = Gen3Kinematics().fk
            except Exception as e:  # pinocchio missing in a bridge env, model not built
                log.warning("arm server: no kinematic model, state stream carries no tool pose (%s)", e)

    def __call__(self, q: NDArray[np.float64]) -> NDArray[np.float64] | None:
        if self._fk is None or len(q) != 7:
            return None
        try:
            return self._fk(q)
        except Exception:
            return None


class ArmServiceHost(pb_grpc.ArmServicer):
    """Serves one backend. ``await start(listen)``, then ``await stop()`` (stops the arm first)."""

    def __init__(self, backend: ArmBackend, config: ArmServerConfig | None = None) -> None:
        self.backend = backend
        self.config = config or ArmServerConfig()
        self._info: BackendInfo | None = None  # known once the backend is connected (start)
        self._lock = threading.Lock()
        self._lease: _Lease | None = None
        self._last_keepalive_s = -1.0
        self._exec_id = itertools.count(1)
        self._active_exec: int | None = None
        self._server: grpc.aio.Server | None = None
        self._watchdog: threading.Thread | None = None
        self._halt = threading.Event()
        self._tool_pose = _ToolPose()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._guard: ServerGuard | None = None
        self._socket_path = None
        self._tls: link.ServerTls | None = None
        self.identity = ""
        self.port: int | None = None

    # --- lifecycle ---------------------------------------------------------------------------

    async def start(self, listen: str, tls: link.ServerTls | None = None) -> int:
        """Listen on ``unix:/path`` (owner-only) or ``HOST:PORT`` with mutual TLS; plain TCP is refused
        (anyone on the PC could take the lease). Returns the TCP port (0 for a unix socket)."""
        address = link.parse_address(listen, "listen address")
        if not address.is_unix and tls is None:
            raise link.ListenRefused(f"{listen}: plain TCP is refused (anyone who reaches it could move the arm); "
                                     "listen on unix:/path/arm.sock or give the site PKI (--tls-dir) for mutual TLS")
        if address.is_unix:
            link.prepare_unix_socket(address.socket_path)
            self.identity = f"uid:{os.geteuid()}"
        else:
            self.identity = tls.common_name()
        self._loop = asyncio.get_running_loop()
        await asyncio.to_thread(self.backend.start)
        await asyncio.to_thread(self._tool_pose.load)
        self._info = i = self.backend.info()
        vmax = i.velocity_max_rad_s
        if self.config.joint_speed_max_rad_s is not None:
            if len(self.config.joint_speed_max_rad_s) != i.dof:
                await asyncio.to_thread(self.backend.close)
                raise link.ListenRefused(f"[server] joint_speed_max_rad_s has {len(self.config.joint_speed_max_rad_s)} "
                                         f"values, the arm {i.dof} joints")
            vmax = np.minimum(vmax, self.config.joint_speed_max_rad_s)
        self._guard = ServerGuard(i.position_min_rad, i.position_max_rad, vmax, self.config.workspace)
        if self.config.workspace is None:
            log.warning("arm server: no [server.workspace] box configured: the server's own check covers the "
                        "joint limits only")
        server = grpc.aio.server(options=[("grpc.so_reuseport", 0)])
        pb_grpc.add_ArmServicer_to_server(self, server)
        self.backend.register_services(server, self)
        try:
            port = (server.add_insecure_port(address.text) if tls is None
                    else server.add_secure_port(address.text, tls.credentials()))
        except RuntimeError:
            port = 0
        if port == 0:
            await asyncio.to_thread(self.backend.close)
            raise OSError(f"arm server: cannot listen on {listen}")
        await server.start()
        if address.is_unix:
            try:
                link.secure_unix_socket(address.socket_path)
            except BaseException:
                await server.stop(None)
                await asyncio.to_thread(self.backend.close)
                raise
            self._socket_path = address.socket_path
            port = 0
        self._tls = tls
        self._server = server
        self.port = port
        self._watchdog = threading.Thread(target=self._watchdog_loop, name="arm-watchdog", daemon=True)
        self._watchdog.start()
        log.info("arm server: %s backend on %s (identity %s)", self._info.backend,
                 address.text if address.is_unix else f"port {port}", self.identity)
        return port

    async def stop(self, grace_s: float = 0.5) -> None:
        """Stop the arm, then the server, then release the backend."""
        if self._server is None:
            return
        try:
            await asyncio.to_thread(self._stop_arm_for_shutdown)
        finally:
            self._halt.set()
            await self._server.stop(grace_s)
            if self._watchdog is not None:
                await asyncio.to_thread(self._watchdog.join, 2.0)
            await asyncio.to_thread(self.backend.close)
            self._server = None
            if self._socket_path is not None:
                try:
                    self._socket_path.unlink()
                except OSError:
                    pass

    def _stop_arm_for_shutdown(self) -> None:
        try:
            if self.backend.is_executing():
                self.backend.stop(pb.REASON_SHUTDOWN, "arm server shutting down")
                deadline = time.monotonic() + self.config.shutdown_stop_timeout_s
                while self.backend.is_executing() and time.monotonic() < deadline:
                    time.sleep(0.005)
        except Exception:
            log.exception("arm server: stopping the arm on shutdown failed")

    # --- lease and watchdog ------------------------------------------------------------------

    def last_keepalive_backend_s(self) -> float:
        return self._last_keepalive_s

    def _lease_error(self, token: str) -> tuple[int, str] | None:
        with self._lock:
            lease = self._lease
            if lease is None:
                return pb.REASON_NOT_CONTROLLER, "no client holds control (AcquireControl first)"
            if not token or not secrets.compare_digest(token, lease.token):
                return pb.REASON_NOT_CONTROLLER, f"control is held by {lease.client_name!r}, not by this lease"
        return None

    def _watchdog_loop(self) -> None:
        scale = max(self._info.time_scale, 1e-6)
        period_s = max(0.0005, min(0.005, self.config.watchdog_timeout_s / scale / 10.0))
        while not self._halt.wait(period_s):
            try:
                self._watchdog_check()
            except Exception:
                log.exception("arm server: watchdog check failed")

    def _watchdog_check(self) -> None:
        now = self.backend.clock()
        trip = False
        with self._lock:
            lease = self._lease
            if lease is None:
                return
            silent_s = now - lease.last_keepalive_s
            if self._active_exec is not None and silent_s > self.config.watchdog_timeout_s:
                trip = True
                self._lease = None  # the lease expires with the watchdog
            elif silent_s > self.config.lease_timeout_s:
                log.warning("arm server: lease of %r lapsed (%.3f s without keep-alive)", lease.client_name, silent_s)
                self._lease = None
        if trip:
            log.error("arm server: watchdog: no keep-alive from %r for %.3f s during motion, stopping",
                      lease.client_name, silent_s)
            self.backend.stop(pb.REASON_WATCHDOG,
                              f"no keep-alive from {lease.client_name!r} for {silent_s * 1000:.0f} ms "
                              f"(watchdog {self.config.watchdog_timeout_s * 1000:.0f} ms)")

    # --- RPCs --------------------------------------------------------------------------------

    async def GetInfo(self, request, context):
        i = self._info
        return pb.ArmInfo(
            protocol_version=PROTOCOL_VERSION, model=i.model, dof=i.dof,
            limits=pb.JointLimits(position_min_rad=i.position_min_rad.tolist(),
                                  position_max_rad=i.position_max_rad.tolist(),
                                  velocity_max_rad_s=i.velocity_max_rad_s.tolist(),
                                  acceleration_max_rad_s2=i.acceleration_max_rad_s2.tolist()),
            firmware_version=i.firmware_version, bridge_version=software_version(), time_scale=i.time_scale,
            backend=i.backend, device=i.device, watchdog_timeout_s=self.config.watchdog_timeout_s,
            lease_timeout_s=self.config.lease_timeout_s, start_tolerance_rad=i.start_tolerance_rad,
            min_state_rate_hz=MIN_STATE_RATE_HZ, max_state_rate_hz=MAX_STATE_RATE_HZ,
            default_state_rate_hz=self.config.default_state_rate_hz, server_identity=self.identity)

    def _state_msg(self, s: ArmState, seq: int) -> pb.JointState:
        return contract.state_to_msg(s, seq, s.T_base_flange if s.T_base_flange is not None else self._tool_pose(s.q))

    async def StreamState(self, request, context):
        rate = request.rate_hz or self.config.default_state_rate_hz
        if not (MIN_STATE_RATE_HZ <= rate <= MAX_STATE_RATE_HZ):
            await context.abort(grpc.StatusCode.INVALID_ARGUMENT,
                                f"rate_hz {rate} outside {MIN_STATE_RATE_HZ:g} … {MAX_STATE_RATE_HZ:g}")
        # Select samples by backend time (rate × time scale apart) from the backend's history: the
        # event loop cannot wake every millisecond, but it can send the samples it missed.
        step = self._info.time_scale / rate
        wake_s = min(1.0 / rate, 0.002)
        seq = 0
        newest = self.backend.read_states_since(-float("inf"))[-1:]  # start from now, not the history
        last_t = newest[0].backend_time_s - 1e-9 if newest else -float("inf")
        due_t = -float("inf")
        while True:
            batch = self.backend.read_states_since(last_t)
            if batch:
                # after a stall send what is current, not a replay of what the subscriber missed
                oldest_useful = batch[-1].backend_time_s - max(5 * step, 0.02 * self._info.time_scale)
                batch = [s for s in batch if s.backend_time_s >= oldest_useful]
            for s in batch:
                last_t = s.backend_time_s
                if s.backend_time_s + 1e-9 >= due_t:
                    # behind by more than a sample (a stalled loop): restart the grid, don't burst
                    due_t = s.backend_time_s + step if s.backend_time_s - due_t > step else due_t + step
                    seq += 1
                    yield self._state_msg(s, seq)
            await asyncio.sleep(wake_s)

    async def AcquireControl(self, request, context):
        now = self.backend.clock()
        name = request.client_name or context.peer()
        if self._tls is not None:
            # any site certificate may watch and stop the arm; only a station's may move it
            cn = link.client_common_name(context) or ""
            if cn.split("-", 1)[0] not in link.CONTROL_ROLES:
                log.warning("arm server: control refused to certificate %r (not a %s)", cn,
                            " / ".join(link.CONTROL_ROLES))
                return pb.Lease(granted=False, reason=pb.REASON_NOT_CONTROLLER,
                                text=f"certificate {cn!r} may not take control (needs a station certificate)")
            name = f"{name} ({cn})"
        with self._lock:
            lease = self._lease
            if lease is not None and now - lease.last_keepalive_s > self.config.lease_timeout_s:
                lease = self._lease = None
            if lease is not None and not (request.lease_token
                                          and secrets.compare_digest(request.lease_token, lease.token)):
                return pb.Lease(granted=False, reason=pb.REASON_BUSY,
                                text=f"control is held by {lease.client_name!r}")
            if lease is None:
                lease = self._lease = _Lease(secrets.token_hex(16), name, now)
                log.info("arm server: control granted to %r", name)
            lease.last_keepalive_s = now
            self._last_keepalive_s = now
        return pb.Lease(granted=True, lease_token=lease.token, lease_timeout_s=self.config.lease_timeout_s,
                        watchdog_timeout_s=self.config.watchdog_timeout_s)

    async def ReleaseControl(self, request, context):
        err = self._lease_error(request.lease_token)
        if err:
            return pb.CommandReply(ok=False, reason=err[0], text=err[1])
        with self._lock:
            executing = self._active_exec is not None
            self._lease = None
        if executing:  # nobody is left to keep the motion alive
            await asyncio.to_thread(self.backend.stop, pb.REASON_STOPPED, "control released during motion")
        return pb.CommandReply(ok=True)

    async def KeepAlive(self, request_iterator, context):
        token = None
        try:
            async for hb in request_iterator:
                now = self.backend.clock()
                reason = pb.REASON_NONE
                with self._lock:
                    lease = self._lease
                    valid = lease is not None and bool(hb.lease_token) and secrets.compare_digest(hb.lease_token,
                                                                                                lease.token)
                    if valid:
                        lease.last_keepalive_s = now
                        self._last_keepalive_s = now
                        token = lease.token
                    else:
                        reason = pb.REASON_NOT_CONTROLLER
                yield pb.KeepAliveReply(sequence=hb.sequence, lease_valid=valid, reason=reason, backend_time_s=now)
        finally:
            # The holder's keep-alive stream is gone (client exited, crashed or lost the link): its
            # control ends now rather than when the lease times out, and so does its motion.
            if token is not None:
                with self._lock:
                    mine = self._lease is not None and self._lease.token == token
                    if mine:
                        log.warning("arm server: %r dropped its keep-alive stream; control released",
                                    self._lease.client_name)
                        self._lease = None
                    executing = mine and self._active_exec is not None
                if executing:
                    asyncio.get_running_loop().run_in_executor(
                        None, self.backend.stop, pb.REASON_WATCHDOG, "the controlling client's keep-alive stream ended")

    def _update(self, exec_id: int, ev: ExecEvent) -> pb.ExecutionUpdate:
        return pb.ExecutionUpdate(phase=ev.phase, progress=ev.progress, elapsed_s=ev.elapsed_s, reason=ev.reason,
                                  text=ev.text, max_following_error_rad=ev.max_following_error_rad,
                                  positions_rad=list(ev.q), execution_id=exec_id)

    async def ExecuteJointTrajectory(self, request, context):
        def refused(reason: int, text: str) -> pb.ExecutionUpdate:
            log.warning("arm server: execute refused: %s: %s", pb.ReasonCode.Name(reason), text)
            return pb.ExecutionUpdate(phase=pb.EXECUTION_PHASE_ABORTED, reason=reason, text=text)

        err = self._lease_error(request.lease_token)
        if err:
            yield refused(*err)
            return
        def decode_and_check():
            tr = contract.trajectory_from_msg(request.trajectory)
            if tr.dof != self._info.dof:
                raise ValueError(f"trajectory has {tr.dof} joints, the arm {self._info.dof}")
            # the server's own check, whoever sent it (the daemon's gate is not the only way in); the
            # measured pose lets an arm braked beyond a joint limit move back inside
            now = self.backend.read_state()
            return tr, self._guard.check(tr, None if now is None else now.q, self._info.start_tolerance_rad)

        try:  # decoding a long trajectory must not delay the keep-alive handlers on this loop
            traj, refusal = await asyncio.to_thread(decode_and_check)
        except ValueError as e:
            yield refused(pb.REASON_INVALID_TRAJECTORY, str(e))
            return
        if refusal is not None:
            yield refused(refusal.reason, refusal.text)
            return
        exec_id = next(self._exec_id)
        with self._lock:
            if self._active_exec is not None:
                busy = True
            else:
                busy = False
                self._active_exec = exec_id
        if busy:
            yield refused(pb.REASON_BUSY, "another trajectory is executing")
            return
        loop = asyncio.get_running_loop()
        queue: asyncio.Queue[ExecEvent] = asyncio.Queue()

        def listener(ev: ExecEvent) -> None:
            loop.call_soon_threadsafe(queue.put_nowait, ev)

        finished = False
        try:
            try:
                await asyncio.to_thread(self.backend.begin_trajectory, traj, listener)
            except BackendRejected as e:
                finished = True
                yield refused(e.reason, e.text)
                return
            except Exception as e:  # the backend failed (link lost, vendor error): nothing was started
                finished = True
                log.exception("arm server: execution %d: backend failed to start it", exec_id)
                yield refused(pb.REASON_BACKEND_ERROR, f"{type(e).__name__}: {e}")
                return
            log.info("arm server: execution %d accepted (%d samples, %.3f s, fingerprint %s)", exec_id,
                     len(traj.t_s), traj.duration_s, request.fingerprint.hex()[:12])
            yield pb.ExecutionUpdate(phase=pb.EXECUTION_PHASE_ACCEPTED, execution_id=exec_id)
            while True:
                ev = await queue.get()
                if ev.phase in TERMINAL_PHASES:
                    finished = True
                    if ev.phase == pb.EXECUTION_PHASE_ABORTED:
                        log.warning("arm server: execution %d aborted: %s: %s", exec_id,
                                    pb.ReasonCode.Name(ev.reason), ev.text)
                yield self._update(exec_id, ev)
                if finished:
                    return
        finally:
            with self._lock:
                if self._active_exec == exec_id:
                    self._active_exec = None
            if not finished:
                # The caller went away mid-motion (cancelled, crashed, link lost): nobody is watching
                # this motion any more, so it must not go on. Fire and forget: we may be cancelled.
                log.warning("arm server: execution %d: client cancelled the call, stopping the arm", exec_id)
                loop.run_in_executor(None, self.backend.stop, pb.REASON_STOPPED,
                                     "the client cancelled the execute call")

    async def Stop(self, request, context):
        # Any client may stop the arm; the lease is not required for the safe direction.
        try:
            await asyncio.to_thread(self.backend.stop, pb.REASON_STOPPED, "Stop requested")
        except BackendRejected as e:
            return pb.CommandReply(ok=False, reason=e.reason, text=e.text)
        return pb.CommandReply(ok=True)

    async def EmergencyStop(self, request, context):
        log.error("arm server: EMERGENCY STOP requested by %r", request.client_name or context.peer())
        try:
            await asyncio.to_thread(self.backend.emergency_stop)
        except BackendRejected as e:
            return pb.CommandReply(ok=False, reason=e.reason, text=e.text)
        return pb.CommandReply(ok=True)

    async def ClearFaults(self, request, context):
        err = self._lease_error(request.lease_token)
        if err:
            return pb.CommandReply(ok=False, reason=err[0], text=err[1])
        try:
            await asyncio.to_thread(self.backend.clear_faults)
        except BackendRejected as e:
            return pb.CommandReply(ok=False, reason=e.reason, text=e.text)
        return pb.CommandReply(ok=True)

    async def GetCameraCalibration(self, request, context):
        try:
            cal = await asyncio.to_thread(self.backend.camera_calibration)
        except BackendRejected as e:
            await context.abort(grpc.StatusCode.FAILED_PRECONDITION, f"{pb.ReasonCode.Name(e.reason)}: {e.text}")
        return pb.CameraCalibrationReply(color=contract.intrinsics_msg(cal.color), depth=contract.intrinsics_msg(cal.depth),
                                         T_color_depth=contract.transform_msg(cal.T_color_depth))
