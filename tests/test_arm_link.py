"""The arm link is closed (issue 15.3): only the station user reaches the arm server's unix socket,
TCP needs mutual TLS from the site PKI, the client checks who it talks to, and the server checks
every trajectory itself — joint limits, joint speeds, a workspace box — whoever sends it.

The servers run in their own processes (``woundscan arm-server`` via the launcher); the trajectory
tests talk to them with the raw gRPC stub, as a process bypassing the daemon's gate would.
"""

from __future__ import annotations

import asyncio
import errno
import math
import os
import socket
import stat
import time

import grpc
import numpy as np
import pytest

from woundscan.core.errors import ConfigError, DeviceError
from woundscan.core.trajectory import GateBypassError, JointTrajectory
from woundscan.drivers.kinova import link
from woundscan.drivers.kinova.pb import arm_pb2 as pb
from woundscan.drivers.kinova.pb import arm_pb2_grpc as pb_grpc
from woundscan.drivers.kinova.client import ArmClient, ArmError, ArmIdentityMismatch, query_arm_server
from woundscan.drivers.kinova.guard import ServerGuard, WorkspaceBox, flange_poses
from woundscan.drivers.kinova.launcher import ArmServerProcess

from arm_fixtures import gc_frozen, grpc_aio_engine  # noqa: F401
from sim_truth import Truth

DEG = math.pi / 180
NOBODY = 65534
WORKSPACE = {"min_m": [-0.9, -0.9, 0.30], "max_m": [0.9, 0.9, 1.2]}  # "the bed" is below z = 0.30 m
TIME_SCALE = 4.0


class Gate:
    def __init__(self):
        self.issued = set()

    def issue(self, tr):
        self.issued.add(id(tr))
        return tr

    def verify(self, tr):
        if id(tr) not in self.issued:
            raise GateBypassError("not issued")


def quintic(q0, q1, T, dt=0.002) -> JointTrajectory:
    t = np.linspace(0.0, T, int(round(T / dt)) + 1)
    s = t / T
    d = np.asarray(q1, float) - np.asarray(q0, float)
    return JointTrajectory(t, np.asarray(q0, float) + np.outer(10 * s**3 - 15 * s**4 + 6 * s**5, d),
                           np.outer((30 * s**2 - 60 * s**3 + 30 * s**4) / T, d),
                           np.outer((60 * s - 180 * s**2 + 120 * s**3) / T**2, d))


# --- addresses and refusals at start ---------------------------------------------------------


def test_addresses_and_plain_tcp_is_refused_everywhere(capsys):
    from woundscan.acquisition.settings import load_config
    from woundscan.drivers.kinova import server_main

    assert link.parse_address("unix:///run/woundscan/arm.sock").socket_path.as_posix() == "/run/woundscan/arm.sock"
    assert link.parse_address("[::1]:50151").port == 50151
    with pytest.raises(ConfigError, match="absolute"):
        link.parse_address("unix:arm.sock")
    assert server_main.DEFAULT_LISTEN == link.DEFAULT_LISTEN
    # the server refuses plain TCP at start, in one line
    assert server_main.main(["arm-server", "--listen", "127.0.0.1:0"]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "plain TCP is refused" in err and "--tls-dir" in err
    # so does the client, and the station config
    with pytest.raises(ConfigError, match="TCP needs mutual TLS"):
        ArmClient("127.0.0.1:50151", Gate())
    with pytest.raises(ConfigError, match="plain TCP is refused"):
        load_config(None, {"arm.address": "127.0.0.1:50151"})
    assert load_config(None, {"arm.address": "unix:/run/woundscan/arm.sock"}).arm.address


async def test_host_refuses_plain_tcp_and_an_open_socket_directory(tmp_path):
    from woundscan.drivers.kinova.server import ArmServiceHost
    from woundscan.mocks.arm_sim import SimGen3Backend

    host = ArmServiceHost(SimGen3Backend())
    with pytest.raises(link.ListenRefused, match="plain TCP is refused"):
        await host.start("127.0.0.1:0")
    d = tmp_path / "open"
    d.mkdir(mode=0o755)
    os.chmod(d, 0o755)
    with pytest.raises(link.ListenRefused, match="mode 0755"):
        await host.start(f"unix:{d / 'arm.sock'}")


# --- the unix socket -------------------------------------------------------------------------


@pytest.fixture(scope="module")
def unix_server(tmp_path_factory):
    cfg = tmp_path_factory.mktemp("arm") / "arm.toml"
    cfg.write_text("[server]\nwatchdog_timeout_s = 0.3\nlease_timeout_s = 0.6\n[server.workspace]\n"
                   f"min_m = {WORKSPACE['min_m']}\nmax_m = {WORKSPACE['max_m']}\n")
    s = ArmServerProcess(backend="sim", time_scale=TIME_SCALE, seed=5, via_cli=True, config=cfg)
    s.start(timeout_s=60.0)
    yield s
    s.close()


def _connect_as(uid: int, path: str) -> int:
    """errno of a connect() to ``path`` from a forked child running as ``uid`` (0 = connected)."""
    pid = os.fork()
    if pid == 0:  # child: no grpc, no asyncio, only the syscalls
        code = 99
        try:
            os.setgid(uid)
            os.setuid(uid)
            with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
                s.connect(path)
            code = 0
        except OSError as e:
            code = e.errno or 98
        finally:
            os._exit(code)
    _, status = os.waitpid(pid, 0)
    return os.waitstatus_to_exitcode(status)


def test_socket_is_owner_only_and_another_user_cannot_open_the_link(unix_server):
    path = unix_server.socket_path
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o600 and stat.S_ISSOCK(os.stat(path).st_mode)
    assert stat.S_IMODE(os.stat(path.parent).st_mode) == 0o700
    assert os.stat(path).st_uid == os.geteuid()
    assert _connect_as(os.geteuid(), str(path)) == 0  # the owner can
    assert _connect_as(NOBODY, str(path)) == errno.EACCES  # the directory stops 'nobody'
    # and with the directory opened up, the socket's own mode still does
    os.chmod(path.parent, 0o755)
    try:
        assert _connect_as(NOBODY, str(path)) == errno.EACCES
        os.chmod(path, 0o666)
        assert _connect_as(NOBODY, str(path)) == 0  # the check above can fail: the modes are what refuses
    finally:
        os.chmod(path, 0o600)
        os.chmod(path.parent, 0o700)


async def test_client_checks_who_listens_on_the_socket(unix_server):
    info, _ = await query_arm_server(unix_server.address, 10.0)
    assert info.server_identity == f"uid:{os.geteuid()}"
    with pytest.raises(ArmIdentityMismatch, match=f"runs as uid {os.geteuid()}, expected uid 4242"):
        await query_arm_server(unix_server.address, 5.0, server_uid=4242)
    c = ArmClient(unix_server.address, Gate(), server_uid=4242)
    with pytest.raises(ArmIdentityMismatch):
        await c.connect(5.0)
    assert not c.connected


def test_launcher_gives_a_private_unix_socket_and_refuses_one_in_use(unix_server):
    assert unix_server.address.startswith("unix:/") and unix_server.socket_path.name == "arm.sock"
    other = ArmServerProcess(backend="sim", listen=unix_server.address)
    from woundscan.core.errors import DeviceBusy

    with pytest.raises(DeviceBusy, match="already in use"):
        other.start()
    other.close()


# --- the server's own trajectory check, over the raw stub --------------------------------------


class RawController:
    """A process that bypasses the daemon: raw gRPC stub, its own lease and keep-alives."""

    def __init__(self, address: str) -> None:
        self.channel = link.open_channel(address)
        self.stub = pb_grpc.ArmStub(self.channel)
        self.token = ""
        self._ka: asyncio.Task | None = None

    async def __aenter__(self) -> "RawController":
        lease = None
        for _ in range(50):  # a previous test's lease may take a moment to lapse
            lease = await self.stub.AcquireControl(pb.AcquireControlRequest(client_name="raw"), timeout=5.0)
            if lease.granted:
                break
            await asyncio.sleep(0.1)
        assert lease.granted, lease.text
        self.token = lease.lease_token
        self._ka = asyncio.create_task(self._keepalive())
        return self

    async def _keepalive(self) -> None:
        async def beats():
            seq = 0
            while True:
                seq += 1
                yield pb.KeepAliveRequest(lease_token=self.token, sequence=seq, client_time_s=time.time())
                await asyncio.sleep(0.01)

        call = self.stub.KeepAlive(beats())
        try:
            async for _ in call:
                pass
        finally:
            call.cancel()

    async def q(self) -> np.ndarray:
        call = self.stub.StreamState(pb.StateRequest(rate_hz=100))
        try:
            async for m in call:
                return np.array(m.positions_rad)
        finally:
            call.cancel()

    async def execute(self, tr: JointTrajectory) -> list[pb.ExecutionUpdate]:
        from woundscan.drivers.kinova.contract import trajectory_to_msg

        req = pb.ExecuteRequest(lease_token=self.token, trajectory=trajectory_to_msg(tr))
        return [u async for u in self.stub.ExecuteJointTrajectory(req, timeout=60.0)]

    async def __aexit__(self, *exc) -> None:
        self._ka.cancel()
        await asyncio.gather(self._ka, return_exceptions=True)
        await self.stub.ReleaseControl(pb.LeaseRequest(lease_token=self.token), timeout=5.0)
        await self.channel.close(None)


def _refused(updates, reason: int, rule: str) -> str:
    assert len(updates) == 1, [pb.ExecutionPhase.Name(u.phase) for u in updates]
    u = updates[0]
    assert u.phase == pb.EXECUTION_PHASE_ABORTED and u.reason == reason, (pb.ReasonCode.Name(u.reason), u.text)
    assert u.text.startswith(f"arm server check {rule}: "), u.text
    return u.text


async def test_server_refuses_a_trajectory_into_the_bed_sent_past_the_daemon(unix_server):
    truth = Truth(unix_server.address)
    async with RawController(unix_server.address) as raw:
        q0 = await raw.q()
        q_bed = q0 + 0.6 * np.eye(7)[1]  # the shoulder forward: the flange ends 15 cm above the base plane
        _, p = flange_poses(quintic(q0, q_bed, 4.0).q)
        assert p[0, 2] > WORKSPACE["min_m"][2] > p[-1, 2]  # the premise: it starts inside and ends below
        text = _refused(await raw.execute(quintic(q0, q_bed, 4.0)), pb.REASON_WORKSPACE, "workspace")
        assert "flange at" in text and "below the box's z min 0.300 m" in text
        # the arm did not move
        assert np.abs(np.array(truth.get().positions_rad) - q0).max() < 1e-3
    truth.channel.close()


async def test_server_refuses_too_fast_and_beyond_the_limit_and_runs_a_legal_move(unix_server):
    truth = Truth(unix_server.address)
    async with RawController(unix_server.address) as raw:
        q0 = await raw.q()
        # J1 by 1 rad in 0.5 s: 3.75 rad/s peak, its limit 1.40 rad/s
        text = _refused(await raw.execute(quintic(q0, q0 + np.eye(7)[0], 0.5)), pb.REASON_INVALID_JOINT_SPEED,
                        "joint_speed")
        assert "J1 velocity" in text and "permitted ±80.0°/s" in text
        # a trajectory that lies in qd (all zero) while q jumps: the mean speed between samples counts
        liar = quintic(q0, q0 + np.eye(7)[0], 0.5)
        liar = JointTrajectory(liar.t_s, liar.q, np.zeros_like(liar.qd), np.zeros_like(liar.qdd))
        assert "moves at" in _refused(await raw.execute(liar), pb.REASON_INVALID_JOINT_SPEED, "joint_speed")
        # J2 slowly to 130°, beyond its ±128.9° limit
        q_far = q0.copy()
        q_far[1] = 130 * DEG
        text = _refused(await raw.execute(quintic(q0, q_far, 8.0)), pb.REASON_JOINT_LIMIT, "joint_position")
        assert "J2 = 1" in text and "permitted -128.90 … 128.90°" in text
        assert np.abs(np.array(truth.get().positions_rad) - q0).max() < 1e-3
        # a legal move (flange up and back) still executes
        q1 = q0 - 0.3 * np.eye(7)[1]
        updates = await raw.execute(quintic(q0, q1, 1.0))
        assert updates[-1].phase == pb.EXECUTION_PHASE_COMPLETED, (updates[-1].reason, updates[-1].text)
        assert np.abs(np.array(truth.get().positions_rad) - q1).max() < 0.5 * DEG
        updates = await raw.execute(quintic(q1, q0, 1.0))
        assert updates[-1].phase == pb.EXECUTION_PHASE_COMPLETED
    truth.channel.close()


def test_guard_kinematics_match_pinocchio_and_a_braked_arm_may_move_back():
    from woundscan.drivers.kinova.kinematics import Gen3Kinematics

    kin = Gen3Kinematics()
    q = np.random.default_rng(0).uniform(-3, 3, size=(25, 7))
    R, p = flange_poses(q)
    for i in range(len(q)):
        T = kin.fk(q[i])
        np.testing.assert_allclose(p[i], T[:3, 3], atol=1e-12)
        np.testing.assert_allclose(R[i], T[:3, :3], atol=1e-12)
    lim = np.full(7, 2.0)
    g = ServerGuard(-lim, lim, np.full(7, 1.0), WorkspaceBox(min_m=[-2, -2, -2], max_m=[2, 2, 2]))
    held = np.zeros(7)
    held[3] = 2.05  # braked just beyond the limit after a joint-limit fault
    back = quintic(held, held - 0.2 * np.eye(7)[3], 1.0)
    assert g.check(back, held, 0.0175) is None  # moving back inside is allowed
    out = quintic(held, held + 0.05 * np.eye(7)[3], 1.0)
    assert g.check(out, held, 0.0175).rule == "joint_position"  # further out is not
    assert g.check(back, np.zeros(7)).rule == "joint_position"  # nor leaving from inside


# --- TCP with mutual TLS ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    from woundscan.acquisition.transport.pki import SitePki

    d = tmp_path_factory.mktemp("pki")
    p = SitePki.init(d / "site", site="test")
    for role, name in (("arm", "bench"), ("station", "bench"), ("operator", "desk")):
        p.issue(role, name)
    other = SitePki.init(d / "other", site="other")
    other.issue("station", "bench")
    return p, other


def _tls(pki, role="station", name="bench", server_name="arm-bench") -> link.ArmTlsConfig:
    return link.ArmTlsConfig(ca_certificate=pki.ca_certificate, certificate=pki.certificate(role, name),
                             private_key=pki.private_key(role, name), server_name=server_name)


@pytest.fixture(scope="module")
def tls_server(site):
    pki, _ = site
    s = ArmServerProcess(backend="sim", listen="127.0.0.1:0", tls_dir=pki.dir, time_scale=TIME_SCALE,
                         via_cli=True, client_tls=_tls(pki))
    s.start(timeout_s=60.0)
    yield s
    s.close()


async def _get_info(address: str, creds: grpc.ChannelCredentials | None, name: str = "arm-bench"):
    opts = [("grpc.ssl_target_name_override", name)]
    ch = grpc.aio.insecure_channel(address) if creds is None else grpc.aio.secure_channel(address, creds, opts)
    try:
        return await pb_grpc.ArmStub(ch).GetInfo(pb.InfoRequest(), timeout=3.0)
    finally:
        await ch.close(None)


async def test_tcp_needs_a_client_certificate_from_the_site_ca(site, tls_server):
    pki, other = site
    ca = pki.ca_certificate.read_bytes()
    assert "tls=arm-bench" in tls_server.log_text()
    # plain TCP: no
    with pytest.raises(grpc.aio.AioRpcError) as e:
        await _get_info(tls_server.address, None)
    assert e.value.code() == grpc.StatusCode.UNAVAILABLE
    # TLS without a client certificate: no
    with pytest.raises(grpc.aio.AioRpcError) as e:
        await _get_info(tls_server.address, grpc.ssl_channel_credentials(root_certificates=ca))
    assert e.value.code() == grpc.StatusCode.UNAVAILABLE
    # a certificate from another CA: no
    bad = grpc.ssl_channel_credentials(root_certificates=ca,
                                       private_key=other.private_key("station", "bench").read_bytes(),
                                       certificate_chain=other.certificate("station", "bench").read_bytes())
    with pytest.raises(grpc.aio.AioRpcError) as e:
        await _get_info(tls_server.address, bad)
    assert e.value.code() == grpc.StatusCode.UNAVAILABLE
    # the site's station certificate: yes, and the server is who the client expects
    good = grpc.ssl_channel_credentials(root_certificates=ca,
                                        private_key=pki.private_key("station", "bench").read_bytes(),
                                        certificate_chain=pki.certificate("station", "bench").read_bytes())
    assert (await _get_info(tls_server.address, good)).server_identity == "arm-bench"
    c = ArmClient(tls_server.address, Gate(), tls=_tls(pki))
    await c.connect(10.0)
    try:
        assert c.has_control and c.info.server_identity == "arm-bench"
    finally:
        await c.close()


async def test_tls_client_checks_the_server_name_and_only_a_station_takes_control(site, tls_server):
    pki, _ = site
    # expecting another arm: the TLS handshake fails on the name
    with pytest.raises(DeviceError):
        await query_arm_server(tls_server.address, 2.0, tls=_tls(pki, server_name="arm-ward9"))
    # an operator certificate may look, not move
    info, _ = await query_arm_server(tls_server.address, 5.0, tls=_tls(pki, "operator", "desk"))
    assert info.server_identity == "arm-bench"
    c = ArmClient(tls_server.address, Gate(), tls=_tls(pki, "operator", "desk"))
    with pytest.raises(ArmError, match="REASON_NOT_CONTROLLER.*operator-desk"):
        await c.connect(5.0)
