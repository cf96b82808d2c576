"""``ArmClient``: the daemon's asyncio view of the arm server (``arm.proto`` over ``grpc.aio``).

* ``connect()`` checks it reaches the arm server it expects (``open_arm_link``: the unix socket's
  listener runs as the station user, or the TLS certificate names the expected arm), handshakes
  with GetInfo and refuses another protocol version, takes control (one
  lease per server) and starts a supervisor task that keeps the link: the state stream feeds a
  latest-state cache, a keep-alive stream runs while we hold control, and if the server goes away
  the client reconnects with doubling back-off (and takes control again).
* ``state(max_age_s)`` returns the newest measured state or raises ``ArmStateStale``.
* ``execute(trajectory)`` runs only trajectories the safety gate issued (the verifier is a required
  constructor argument; anything else raises ``GateBypassError`` before a byte leaves the process),
  and ends with an ``ExecutionResult`` or a typed ``ArmError`` carrying the server's reason.
  Cancelling ``execute`` cancels the call, and the server stops the arm.

Every call has a timeout and every error names the device and the operation.
"""

from __future__ import annotations

import asyncio
import logging
import time
from dataclasses import dataclass

import grpc
import numpy as np
from numpy.typing import NDArray

from woundscan.core.types import ArmState
from woundscan.core.device import Device
from woundscan.core.errors import DeviceBusy, DeviceDisconnected, DeviceError, DeviceTimeout
from woundscan.drivers.kinova import contract
from woundscan.drivers.kinova.contract import ArmInfo, VisionCalibration  # noqa: F401  (the client's API)
from woundscan.drivers.kinova.pb import arm_pb2 as pb
from woundscan.drivers.kinova.pb import arm_pb2_grpc as pb_grpc
from woundscan.drivers.kinova import link
from woundscan.drivers.kinova.link import ArmTlsConfig
from woundscan.core.trajectory import JointTrajectory, TrajectoryVerifier

log = logging.getLogger(__name__)

PROTOCOL_VERSION = pb.PROTOCOL_VERSION_CURRENT


class ArmError(DeviceError):
    """The arm (or its server) refused or failed a request."""


class ArmProtocolMismatch(ArmError):
    """The server speaks another arm.proto version."""


class ArmIdentityMismatch(ArmError):
    """The server on the link is not the one this client expects (another user's socket, another arm)."""


class ArmStateStale(ArmError):
    """No measured state recent enough (state stream stalled or link down)."""


class ArmAborted(ArmError):
    """An execution ended ABORTED (or was refused). ``reason`` is the ReasonCode name."""

    def __init__(self, device: str, operation: str, reason_code: int, text: str) -> None:
        self.reason_code = int(reason_code)
        self.reason = pb.ReasonCode.Name(reason_code) if reason_code in pb.ReasonCode.values() else str(reason_code)
        self.text = text
        super().__init__(device, operation, f"{self.reason}: {text}")


class ArmRejected(ArmAborted):
    """The arm refused the trajectory before moving (limits, starting point, shape)."""


class ArmFault(ArmAborted):
    """The arm faulted (following error, actuator, joint limit); it stays IN_FAULT until clear_faults()."""


class ArmEstopped(ArmAborted):
    """An emergency stop ended the motion; latched until clear_faults()."""


class ArmStopped(ArmAborted):
    """Stop (or server shutdown) ended the motion."""


class ArmWatchdog(ArmAborted):
    """The server's watchdog stopped the motion: it heard no keep-alive in time."""


class ArmBusy(ArmAborted, DeviceBusy):
    """Another client holds control, or a motion is already running."""


class ArmTimeout(ArmAborted, DeviceTimeout):
    """The arm did not report completion in time."""


_FAULT_REASONS = {pb.REASON_ROBOT_IN_FAULT, pb.REASON_FOLLOWING_ERROR, pb.REASON_ACTUATOR_FAULT,
                  pb.REASON_SAFETY_THRESHOLD}
_REJECT_REASONS = {pb.REASON_INVALID_JOINT_SPEED, pb.REASON_INVALID_JOINT_ACCELERATION,
                   pb.REASON_CONTROL_WRONG_STARTING_POINT, pb.REASON_WRONG_SERVOING_MODE,
                   pb.REASON_WRONG_STARTING_SPEED, pb.REASON_INVALID_TRAJECTORY, pb.REASON_WORKSPACE}


def error_for_reason(device: str, operation: str, reason: int, text: str, started: bool = False) -> ArmAborted:
    """The typed error for a server reason code (JOINT_LIMIT is a rejection before START, a fault after)."""
    if reason == pb.REASON_EMERGENCY_STOP:
        cls: type[ArmAborted] = ArmEstopped
    elif reason in (pb.REASON_STOPPED, pb.REASON_SHUTDOWN):
        cls = ArmStopped
    elif reason == pb.REASON_WATCHDOG:
        cls = ArmWatchdog
    elif reason in (pb.REASON_BUSY, pb.REASON_NOT_CONTROLLER):
        cls = ArmBusy
    elif reason == pb.REASON_TIMEOUT:
        cls = ArmTimeout
    elif reason in _FAULT_REASONS or (reason == pb.REASON_JOINT_LIMIT and started):
        cls = ArmFault
    elif reason in _REJECT_REASONS or reason == pb.REASON_JOINT_LIMIT:
        cls = ArmRejected
    else:
        cls = ArmAborted
    return cls(device, operation, reason, text)


@dataclass(frozen=True)
class ExecutionResult:
    execution_id: int
    elapsed_s: float  # backend time from START to END
    max_following_error_rad: float
    final_positions_rad: NDArray[np.float64]


async def _check_socket_peer(address: link.ArmAddress, server_uid: int | None, name: str, operation: str,
                             timeout_s: float) -> None:
    """Unix socket: the listener must run as the expected user. Waits up to ``timeout_s`` for a
    server that is not listening yet (as gRPC's wait_for_ready would)."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            why = await asyncio.to_thread(link.verify_transport_peer, address, server_uid, max(0.1, timeout_s))
            break
        except PermissionError:
            raise ArmError(name, operation, f"permission denied on {address.socket_path}: this user may not open "
                                            "the arm link (it belongs to the station user)") from None
        except OSError as e:
            if time.monotonic() >= deadline:
                raise DeviceDisconnected(name, operation, f"no arm server listening on {address.socket_path} "
                                                          f"({e.strerror or e}): is `woundscan arm-server` "
                                                          "running?") from None
            await asyncio.sleep(0.05)
    if why is not None:
        raise ArmIdentityMismatch(name, operation, why)


async def open_arm_link(address: str, *, tls: ArmTlsConfig | None = None, server_uid: int | None = None,
                        name: str | None = None, operation: str = "connect",
                        timeout_s: float = 3.0) -> tuple[grpc.aio.Channel, pb_grpc.ArmStub, ArmInfo]:
    """The one handshake with an arm server: closed transport (unix socket of the expected user, or
    mutual TLS naming the expected arm), GetInfo, protocol version, server identity. The caller
    owns the returned channel. Raises a DeviceError naming ``operation`` (grpc errors pass through
    for the caller to translate)."""
    a = link.parse_address(address)
    name = name or f"kinova-arm@{address}"
    await _check_socket_peer(a, server_uid, name, operation, timeout_s)
    channel = link.open_channel(a, tls)
    stub = pb_grpc.ArmStub(channel)
    try:
        m = await stub.GetInfo(pb.InfoRequest(), timeout=timeout_s, wait_for_ready=True)
        if m.protocol_version != PROTOCOL_VERSION:
            raise ArmProtocolMismatch(
                name, operation, f"server speaks arm protocol v{m.protocol_version}, this client "
                                 f"v{PROTOCOL_VERSION}: update the arm server or woundscan so both match")
        want = link.expected_identity(a, tls, server_uid)
        if m.server_identity != want:
            raise ArmIdentityMismatch(name, operation, f"the server says it is {m.server_identity or 'nobody'!r}, "
                                                       f"expected {want!r}")
    except BaseException:
        await channel.close(None)
        raise
    return channel, stub, contract.info_from_msg(m)


# share of the server's watchdog (backend time, at the server's time scale) between two keep-alives
KEEPALIVE_FRACTION = 0.2


class ArmClient(Device):
    """Asyncio client of one arm server. ``verifier`` is required: it is the safety gate's seal."""

    def __init__(self, address: str, verifier: TrajectoryVerifier, *, name: str | None = None,
                 client_name: str = "woundscan", state_rate_hz: float = 250.0, take_control: bool = True,
                 call_timeout_s: float = 3.0, backoff_initial_s: float = 0.05, backoff_max_s: float = 2.0,
                 keepalive_fraction: float = KEEPALIVE_FRACTION, tls: ArmTlsConfig | None = None,
                 server_uid: int | None = None) -> None:
        if verifier is None or not callable(getattr(verifier, "verify", None)):
            raise TypeError("ArmClient needs the safety gate's TrajectoryVerifier")
        link.require_closed(link.parse_address(address), tls)  # plain TCP: refused before anything runs
        super().__init__(name or f"kinova-arm@{address}")
        self.address = address
        self._tls = tls
        self._server_uid = server_uid
        self._verifier = verifier
        self._client_name = client_name
        self._state_rate_hz = float(state_rate_hz)
        self._take_control = take_control
        self._call_timeout_s = call_timeout_s
        self._backoff_initial_s = backoff_initial_s
        self._backoff_max_s = backoff_max_s
        self._keepalive_fraction = keepalive_fraction
        self._channel: grpc.aio.Channel | None = None
        self._stub: pb_grpc.ArmStub | None = None
        self._info: ArmInfo | None = None
        self._lease: pb.Lease | None = None
        self._latest: ArmState | None = None
        self._state_event = asyncio.Event()
        self._samplers: list[list[ArmState]] = []
        self._link_up = asyncio.Event()
        self._lease_set = asyncio.Event()
        self._supervisor: asyncio.Task | None = None
        self._closing = False
        self.reconnects = 0

    # --- properties ---------------------------------------------------------------------------

    @property
    def info(self) -> ArmInfo:
        if self._info is None:
            raise DeviceDisconnected(self.name, "info", "not connected (call connect() first)")
        return self._info

    @property
    def link_up(self) -> bool:
        return self._link_up.is_set()

    @property
    def has_control(self) -> bool:
        return self._lease is not None

    # --- connection ---------------------------------------------------------------------------

    async def _connect(self) -> None:
        self._closing = False
        try:
            await self._open_link()
        except grpc.aio.AioRpcError as e:
            raise self._rpc_error("connect", e) from e
        self._supervisor = asyncio.create_task(self._supervise(), name=f"{self.name} link")
        try:
            await self._wait_first_state()
        except BaseException:  # timed out or cancelled: leave nothing running behind
            await self._close()
            raise

    async def _wait_first_state(self) -> None:
        while self._latest is None:
            self._state_event.clear()
            await self._state_event.wait()

    async def _open_link(self) -> None:
        """Channel + GetInfo handshake + control. Raises on failure (the caller decides to retry)."""
        channel, stub, info = await open_arm_link(self.address, tls=self._tls, server_uid=self._server_uid,
                                                  name=self.name, timeout_s=self._call_timeout_s)
        try:
            lease = None
            if self._take_control:
                lease = await stub.AcquireControl(pb.AcquireControlRequest(client_name=self._client_name),
                                                  timeout=self._call_timeout_s)
                if not lease.granted:
                    raise error_for_reason(self.name, "connect", lease.reason, lease.text)
        except BaseException:
            await channel.close(None)
            raise
        self._channel, self._stub, self._info = channel, stub, info
        self._set_lease(lease)
        self._link_up.set()
        log.info("%s: connected (%s backend, %s, time scale %g)", self.name, info.backend, info.model, info.time_scale)

    async def _close_link(self) -> None:
        self._link_up.clear()
        ch, self._channel, self._stub = self._channel, None, None
        if ch is not None:
            await ch.close(None)

    async def _supervise(self) -> None:
        backoff = self._backoff_initial_s
        while not self._closing:
            if self._stub is None:
                try:
                    await self._open_link()
                    self.reconnects += 1
                    backoff = self._backoff_initial_s
                except (ArmProtocolMismatch, ArmIdentityMismatch) as e:
                    log.error("%s", e)
                    await asyncio.sleep(self._backoff_max_s)
                    continue
                except (grpc.aio.AioRpcError, ArmError, OSError) as e:
                    log.debug("%s: reconnect failed (%s), retrying in %.2f s", self.name, e, backoff)
                    await asyncio.sleep(backoff)
                    backoff = min(backoff * 2.0, self._backoff_max_s)
                    continue
            tasks = [asyncio.create_task(self._state_loop(), name=f"{self.name} state"),
                     asyncio.create_task(self._keepalive_loop(), name=f"{self.name} keep-alive")]
            try:
                done, _ = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
                for t in done:
                    if t.exception() is not None and not isinstance(t.exception(),
                                                                    (grpc.aio.AioRpcError, ConnectionError)):
                        log.error("%s: link task failed: %r", self.name, t.exception())
            finally:
                for t in tasks:
                    t.cancel()
                await asyncio.gather(*tasks, return_exceptions=True)
            if self._closing:
                break
            log.warning("%s: link to the arm server lost, reconnecting", self.name)
            self._set_lease(None)
            await self._close_link()
            await asyncio.sleep(backoff)
            backoff = min(backoff * 2.0, self._backoff_max_s)

    async def _state_loop(self) -> None:
        stub = self._stub
        call = stub.StreamState(pb.StateRequest(rate_hz=self._state_rate_hz))
        try:
            async for m in call:
                self._latest = contract.state_from_msg(m, receive_time_s=time.time())
                for samples in self._samplers:
                    samples.append(self._latest)
                self._state_event.set()
        finally:
            call.cancel()

    def _set_lease(self, lease: pb.Lease | None) -> None:
        self._lease = lease
        if lease is None:
            self._lease_set.clear()
        else:
            self._lease_set.set()

    async def _keepalive_loop(self) -> None:
        """Heartbeats for whichever lease we hold; idle while we hold none."""
        stub = self._stub
        while True:
            await self._lease_set.wait()
            lease, info = self._lease, self._info
            if lease is None:
                continue
            # the watchdog counts backend time; at time scale X it expires X times sooner on the wall
            period = max(0.001, info.watchdog_timeout_s * self._keepalive_fraction / max(info.time_scale, 1e-6))
            call = stub.KeepAlive()
            reader = asyncio.create_task(self._keepalive_replies(call, lease), name=f"{self.name} keep-alive replies")
            seq = 0
            budget_s = info.watchdog_timeout_s / max(info.time_scale, 1e-6)
            last = time.monotonic()
            try:
                while not reader.done() and self._lease is lease:
                    seq += 1
                    await call.write(pb.KeepAliveRequest(lease_token=lease.lease_token, sequence=seq,
                                                         client_time_s=time.time()))
                    now = time.monotonic()
                    if now - last > 0.5 * budget_s:
                        # the watchdog only sees the gap; say here who caused it (a blocked event loop)
                        log.warning("%s: keep-alive %.0f ms late (watchdog %.0f ms of wall time): is the event "
                                    "loop blocked?", self.name, (now - last - period) * 1000, budget_s * 1000)
                    last = now
                    await asyncio.sleep(period)
                if reader.done():
                    reader.result()  # a broken stream is a broken link: let the supervisor reconnect
            finally:
                reader.cancel()
                await asyncio.gather(reader, return_exceptions=True)
                call.cancel()

    async def _keepalive_replies(self, call, lease: pb.Lease) -> None:
        async for r in call:
            if not r.lease_valid:
                log.warning("%s: the server revoked our control lease (%s)", self.name, pb.ReasonCode.Name(r.reason))
                if self._lease is lease:
                    self._set_lease(None)
                return
        raise ConnectionError("keep-alive stream ended by the server")

    async def _close(self) -> None:
        self._closing = True
        if self._supervisor is not None:
            self._supervisor.cancel()
            await asyncio.gather(self._supervisor, return_exceptions=True)
            self._supervisor = None
        if self._stub is not None and self._lease is not None:
            try:
                await self._stub.ReleaseControl(pb.LeaseRequest(lease_token=self._lease.lease_token),
                                                timeout=self._call_timeout_s)
            except grpc.aio.AioRpcError:
                pass
        self._set_lease(None)
        await self._close_link()
        self._latest = None

    # --- state --------------------------------------------------------------------------------

    def state(self, max_age_s: float = 0.1) -> ArmState:
        """The newest measured state; ``ArmStateStale`` if it is older than ``max_age_s`` (wall time)."""
        self._require_connected("state")
        s = self._latest
        if s is None:
            raise ArmStateStale(self.name, "state", "no state received yet")
        age = s.age_s
        if age > max_age_s:
            raise ArmStateStale(self.name, "state", f"newest state is {age * 1000:.0f} ms old "
                                                    f"(max {max_age_s * 1000:.0f} ms); link {'up' if self.link_up else 'down'}")
        return s

    async def wait_state(self, predicate=None, timeout_s: float = 2.0) -> ArmState:
        """Wait for a new state sample (satisfying ``predicate`` if given)."""
        self._require_connected("wait_state")

        async def _wait() -> ArmState:
            while True:
                self._state_event.clear()
                await self._state_event.wait()
                s = self._latest
                if s is not None and (predicate is None or predicate(s)):
                    return s

        return await self._guard("wait_state", _wait(), timeout_s)

    async def held_q(self, awaitable, max_age_s: float = 0.1):
        """Await ``awaitable`` (a capture) while the arm holds still; return its result, the mean of
        every joint sample streamed meanwhile, the largest joint's peak-to-peak spread (rad) and the
        number of samples.
        One sample carries the encoder noise (σ 1e-4 rad on the bench: 0.06 mm at the scanner per
        joint); a one-second scan's ~250 samples cut it ~16-fold. The caller judges the spread."""
        samples: list[ArmState] = [self.state(max_age_s)]
        self._samplers.append(samples)
        try:
            result = await awaitable
        finally:
            self._samplers.remove(samples)
        qs = np.array([s.q for s in samples])
        return result, qs.mean(axis=0), float((qs.max(axis=0) - qs.min(axis=0)).max()), len(samples)

    async def wait_link(self, timeout_s: float = 10.0) -> None:
        """Wait until the link is up again (after a server restart)."""
        await self._guard("wait_link", self._link_up.wait(), timeout_s)

    # --- commands -----------------------------------------------------------------------------

    def _stub_or_raise(self, operation: str) -> pb_grpc.ArmStub:
        self._require_connected(operation)
        if self._stub is None:
            raise DeviceDisconnected(self.name, operation, "link to the arm server is down (reconnecting)")
        return self._stub

    async def _rpc(self, operation: str, coro_fn, timeout_s: float | None):
        t = timeout_s or self._call_timeout_s
        try:
            return await self._guard(operation, coro_fn(t), t)
        except DeviceError as e:
            cause = e.__cause__
            if isinstance(cause, grpc.aio.AioRpcError):
                raise self._rpc_error(operation, cause) from cause
            raise

    def _rpc_error(self, operation: str, e: grpc.aio.AioRpcError) -> DeviceError:
        code = e.code()
        if code == grpc.StatusCode.DEADLINE_EXCEEDED:
            return DeviceTimeout(self.name, operation, f"no answer from the arm server ({e.details()})")
        if code in (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.CANCELLED):
            return DeviceDisconnected(self.name, operation, f"arm server unreachable ({e.details()})")
        return ArmError(self.name, operation, f"{code.name}: {e.details()}")

    async def _ensure_control(self, operation: str) -> str:
        if self._lease is not None:
            return self._lease.lease_token
        stub = self._stub_or_raise(operation)
        lease = await self._rpc(operation, lambda t: stub.AcquireControl(
            pb.AcquireControlRequest(client_name=self._client_name), timeout=t), None)
        if not lease.granted:
            raise error_for_reason(self.name, operation, lease.reason, lease.text)
        self._set_lease(lease)
        return lease.lease_token

    def default_timeout_s(self, trajectory: JointTrajectory) -> float:
        scale = self.info.time_scale
        return (trajectory.duration_s + 5.0) / scale + 3.0

    async def execute(self, trajectory: JointTrajectory, timeout_s: float | None = None) -> ExecutionResult:
        """Run a gate-issued trajectory to completion; raise a typed ``ArmError`` if it does not complete."""
        self._verifier.verify(trajectory)  # GateBypassError: never reaches the server
        stub = self._stub_or_raise("execute")
        if trajectory.dof != self.info.dof:
            raise ArmRejected(self.name, "execute", pb.REASON_INVALID_TRAJECTORY,
                              f"trajectory has {trajectory.dof} joints, the arm {self.info.dof}")
        token = await self._ensure_control("execute")
        # a long trajectory takes milliseconds to encode: not on the loop that sends the keep-alives
        msg = await asyncio.to_thread(contract.trajectory_to_msg, trajectory)
        req = pb.ExecuteRequest(lease_token=token, trajectory=msg, fingerprint=trajectory.fingerprint())
        timeout = timeout_s or self.default_timeout_s(trajectory)
        call = stub.ExecuteJointTrajectory(req)
        try:
            return await self._guard("execute", self._follow(call), timeout)
        except DeviceTimeout:
            call.cancel()  # the server stops the arm when the call goes away
            await self._stop_quietly()
            raise
        except DeviceError as e:
            if isinstance(e.__cause__, grpc.aio.AioRpcError):
                raise self._rpc_error("execute", e.__cause__) from e.__cause__
            raise
        finally:
            if not call.done():
                call.cancel()

    async def _follow(self, call) -> ExecutionResult:
        started = False
        outcome: ExecutionResult | ArmError | None = None
        async for u in call:  # read to the end of the stream so the call finishes cleanly
            if outcome is not None:
                continue
            if u.phase == pb.EXECUTION_PHASE_STARTED:
                started = True
            elif u.phase == pb.EXECUTION_PHASE_COMPLETED:
                outcome = ExecutionResult(u.execution_id, u.elapsed_s, u.max_following_error_rad,
                                          np.array(u.positions_rad))
            elif u.phase == pb.EXECUTION_PHASE_ABORTED:
                if u.reason == pb.REASON_NOT_CONTROLLER:
                    self._set_lease(None)
                outcome = error_for_reason(self.name, "execute", u.reason, u.text, started=started)
        if outcome is None:
            raise ArmError(self.name, "execute", "the server ended the execution stream without a result")
        if isinstance(outcome, ArmError):
            raise outcome
        return outcome

    async def _stop_quietly(self) -> None:
        try:
            await self.stop()
        except DeviceError as e:
            log.error("%s: stop after execute timeout failed: %s", self.name, e)

    async def _command(self, operation: str, call_fn, timeout_s: float | None) -> None:
        reply = await self._rpc(operation, call_fn, timeout_s)
        if not reply.ok:
            raise error_for_reason(self.name, operation, reply.reason, reply.text)

    async def stop(self, timeout_s: float | None = None) -> None:
        stub = self._stub_or_raise("stop")
        token = self._lease.lease_token if self._lease else ""
        await self._command("stop", lambda t: stub.Stop(pb.LeaseRequest(lease_token=token), timeout=t), timeout_s)

    async def emergency_stop(self, timeout_s: float | None = None) -> None:
        stub = self._stub_or_raise("emergency_stop")
        await self._command("emergency_stop", lambda t: stub.EmergencyStop(
            pb.EmergencyStopRequest(client_name=self._client_name), timeout=t), timeout_s)

    async def clear_faults(self, timeout_s: float | None = None) -> None:
        token = await self._ensure_control("clear_faults")
        stub = self._stub_or_raise("clear_faults")
        await self._command("clear_faults", lambda t: stub.ClearFaults(pb.LeaseRequest(lease_token=token),
                                                                        timeout=t), timeout_s)

    async def camera_calibration(self, timeout_s: float | None = None) -> VisionCalibration:
        stub = self._stub_or_raise("camera_calibration")
        m = await self._rpc("camera_calibration", lambda t: stub.GetCameraCalibration(
            pb.CameraCalibrationRequest(), timeout=t), timeout_s)
        T = np.array(m.T_color_depth.m).reshape(4, 4) if len(m.T_color_depth.m) == 16 else np.eye(4)
        return VisionCalibration(contract.intrinsics_from_msg(m.color), contract.intrinsics_from_msg(m.depth), T)


async def query_arm_server(address: str, timeout_s: float = 5.0, name: str | None = None, *,
                           tls: ArmTlsConfig | None = None,
                           server_uid: int | None = None) -> tuple[ArmInfo, VisionCalibration | None]:
    """Read-only look at an arm server (no control lease, no motion): its ``GetInfo`` and the
    vision module's calibration (None if the backend has none). For ``woundscan devices`` and for
    building a hardware station's calibration before the daemon connects."""
    name = name or f"kinova-arm@{address}"
    try:
        channel, stub, info = await open_arm_link(address, tls=tls, server_uid=server_uid, name=name,
                                                  operation="get_info", timeout_s=timeout_s)
    except grpc.aio.AioRpcError as e:
        if e.code() == grpc.StatusCode.DEADLINE_EXCEEDED:
            raise DeviceTimeout(name, "get_info", f"no answer within {timeout_s:g} s (is `woundscan "
                                                  "arm-server` running there?)") from None
        raise DeviceDisconnected(name, "get_info", f"arm server unreachable ({e.details()})") from None
    try:
        try:
            c = await stub.GetCameraCalibration(pb.CameraCalibrationRequest(), timeout=timeout_s)
        except grpc.aio.AioRpcError:
            return info, None
        T = np.array(c.T_color_depth.m).reshape(4, 4) if len(c.T_color_depth.m) == 16 else np.eye(4)
        return info, VisionCalibration(contract.intrinsics_from_msg(c.color), contract.intrinsics_from_msg(c.depth), T)
    finally:
        await channel.close(None)
