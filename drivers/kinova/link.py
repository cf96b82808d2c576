"""The arm link: who may reach the arm server, and how each side checks the other.

Anyone who can open the arm link can take the lease and send a trajectory, so the link is closed:

* **unix socket** (the default, ``unix:/run/woundscan/arm.sock``): the socket is 0600 in a
  directory only its owner can enter (0700), so only the station user (and root) can connect. The
  directory's mode is what makes this race-free: gRPC creates the socket with the umask's mode and
  we tighten it after binding, but nobody else could reach it in between. The client checks that
  the process listening on the socket runs as the expected user (``SO_PEERCRED``).
* **TCP** only with mutual TLS from the site PKI (``woundscan pki``): the server presents
  ``arm-<name>`` and requires a client certificate from the same CA; the client requires the
  server certificate's name to be the one it expects. Plain TCP is refused on both sides.

The server reports the identity its transport authenticates in ``ArmInfo.server_identity``
(``uid:<n>`` or the certificate's common name); ``check_identity`` compares it with what the
client verified itself.
"""

from __future__ import annotations

import errno
import os
import re
import socket
import stat
import struct
from dataclasses import dataclass
from pathlib import Path

import grpc
from pydantic import Field

from woundscan.core.config import StrictModel
from woundscan.core.errors import ConfigError

DEFAULT_SOCKET = "/run/woundscan/arm.sock"
DEFAULT_LISTEN = f"unix:{DEFAULT_SOCKET}"
# the peer may present any site certificate; only these roles may take control of the arm
CONTROL_ROLES = ("station",)
_HOSTPORT = re.compile(r"^(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9.-]+):(\d{1,5})$")


@dataclass(frozen=True)
class ArmAddress:
    """A parsed arm-link address: ``unix:/abs/path`` (also ``unix:///abs/path``) or ``HOST:PORT``."""

    text: str  # what gRPC is given
    socket_path: Path | None = None
    host: str | None = None
    port: int | None = None

    @property
    def is_unix(self) -> bool:
        return self.socket_path is not None


def parse_address(address: str, what: str = "arm address") -> ArmAddress:
    if not isinstance(address, str) or not address:
        raise ConfigError(f"{what}: empty (expected unix:/path/arm.sock or HOST:PORT)")
    if address.startswith("unix:"):
        path = address[len("unix:"):]
        if path.startswith("//"):  # unix:///abs/path
            path = path[2:]
        if not path.startswith("/"):
            raise ConfigError(f"{what} {address!r}: the socket path must be absolute (unix:/run/woundscan/arm.sock)")
        return ArmAddress(f"unix:{path}", socket_path=Path(path))
    m = _HOSTPORT.match(address)
    if not m or int(m.group(2)) > 65535:
        raise ConfigError(f"{what} {address!r}: expected unix:/path/arm.sock or HOST:PORT, e.g. 127.0.0.1:50151")
    return ArmAddress(address, host=m.group(1).strip("[]"), port=int(m.group(2)))


# --------------------------------------------------------------------------------------------
# TLS material (files of the site directory that `woundscan pki` writes)


class ArmTlsConfig(StrictModel):
    """Client side of a TCP arm link: mutual TLS from the site PKI (``woundscan pki``)."""

    ca_certificate: Path = Field(description="the site CA (ca.pem)")
    certificate: Path = Field(description="this station's certificate (station-<name>.pem)")
    private_key: Path = Field(description="its private key (station-<name>.key, 0600)")
    server_name: str = Field(pattern=r"^arm-[a-z0-9][a-z0-9_-]{0,31}$",
                             description="common name the arm server's certificate must carry, e.g. arm-ward3")


def _read(path: Path, what: str) -> bytes:
    try:
        return Path(path).read_bytes()
    except OSError as e:
        raise ConfigError(f"{what} {path}: cannot read: {e.strerror}") from None


@dataclass(frozen=True)
class ServerTls:
    """Server side: the site CA (to check client certificates) and the server's ``arm-<name>`` pair."""

    ca_certificate: Path
    certificate: Path
    private_key: Path

    @classmethod
    def from_dir(cls, directory: str | Path, name: str | None = None) -> "ServerTls":
        """``ca.pem`` and ``arm-<name>.pem/.key`` from a site directory; without ``name`` the one
        ``arm-*.pem`` there."""
        d = Path(directory)
        if name is None:
            found = sorted(d.glob("arm-*.pem"))
            if len(found) != 1:
                raise ConfigError(f"--tls-dir {d}: expected one arm-<name>.pem, found "
                                  f"{len(found) or 'none'} (issue one with `woundscan pki issue arm NAME`, "
                                  "or pick one with --tls-name)")
            stem = found[0].stem
        else:
            stem = name if name.startswith("arm-") else f"arm-{name}"
        tls = cls(d / "ca.pem", d / f"{stem}.pem", d / f"{stem}.key")
        for f in (tls.ca_certificate, tls.certificate, tls.private_key):
            if not f.is_file():
                raise ConfigError(f"--tls-dir {d}: {f.name} is missing")
        return tls

    def credentials(self) -> grpc.ServerCredentials:
        return grpc.ssl_server_credentials(
            [(_read(self.private_key, "arm server key"), _read(self.certificate, "arm server certificate"))],
            root_certificates=_read(self.ca_certificate, "site CA"), require_client_auth=True)

    def common_name(self) -> str:
        return certificate_common_name(self.certificate)


def certificate_common_name(path: Path) -> str:
    """The subject CN (the Kortex bridge's environment may lack ``cryptography``: then the file
    name, which `woundscan pki` makes the common name)."""
    try:
        from cryptography import x509
        from cryptography.x509.oid import NameOID
    except ImportError:
        return Path(path).stem
    cert = x509.load_pem_x509_certificate(_read(path, "certificate"))
    attrs = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    if not attrs:
        raise ConfigError(f"{path}: certificate has no common name")
    return str(attrs[0].value)


# --------------------------------------------------------------------------------------------
# client side


def channel_options(address: ArmAddress, tls: ArmTlsConfig | None) -> list[tuple[str, object]]:
    opts: list[tuple[str, object]] = [("grpc.enable_retries", 0)]
    if tls is not None:
        # the server certificate must name the arm we expect, whatever host name we dialled
        opts.append(("grpc.ssl_target_name_override", tls.server_name))
    return opts


def _client_credentials(tls: ArmTlsConfig) -> grpc.ChannelCredentials:
    return grpc.ssl_channel_credentials(root_certificates=_read(tls.ca_certificate, "site CA"),
                                        private_key=_read(tls.private_key, "station key"),
                                        certificate_chain=_read(tls.certificate, "station certificate"))


def require_closed(address: ArmAddress, tls: ArmTlsConfig | None) -> None:
    if not address.is_unix and tls is None:
        raise ConfigError(f"arm address {address.text}: TCP needs mutual TLS ([arm.tls] from the site PKI); "
                          "on the station PC use the unix socket (unix:/run/woundscan/arm.sock)")


def open_channel(address: str | ArmAddress, tls: ArmTlsConfig | None = None, *, aio: bool = True):
    """A gRPC channel to an arm server: a unix socket, or TCP with mutual TLS (never plain TCP)."""
    a = parse_address(address) if isinstance(address, str) else address
    require_closed(a, tls)
    mod = grpc.aio if aio else grpc
    opts = channel_options(a, tls)
    if tls is None:
        return mod.insecure_channel(a.text, options=opts)
    return mod.secure_channel(a.text, _client_credentials(tls), options=opts)


def unix_peer_uid(path: Path, timeout_s: float = 1.0) -> int:
    """uid of the process listening on the unix socket (``SO_PEERCRED``: the kernel's word, not the
    server's). Raises OSError (ENOENT / ECONNREFUSED: nobody listens; EACCES: we may not connect)."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(timeout_s)
        s.connect(str(path))
        creds = s.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i"))
    _pid, uid, _gid = struct.unpack("3i", creds)
    return uid


def expected_identity(address: ArmAddress, tls: ArmTlsConfig | None, server_uid: int | None) -> str:
    if address.is_unix:
        return f"uid:{os.geteuid() if server_uid is None else server_uid}"
    assert tls is not None
    return tls.server_name


def verify_transport_peer(address: ArmAddress, server_uid: int | None, timeout_s: float) -> str | None:
    """Before the handshake on a unix socket: who listens there? None if it is the expected user,
    else why not. (Over TLS gRPC itself checks the server certificate's name.)"""
    if not address.is_unix:
        return None
    want = os.geteuid() if server_uid is None else server_uid
    uid = unix_peer_uid(address.socket_path, timeout_s)
    if uid != want:
        return f"the process listening on {address.socket_path} runs as uid {uid}, expected uid {want}"
    return None


# --------------------------------------------------------------------------------------------
# server side


class ListenRefused(ConfigError):
    """The arm server will not listen there (plain TCP, an unsafe socket directory, a live server)."""


def prepare_unix_socket(path: Path) -> None:
    """Make ``path``'s directory owner-only (create it 0700) and clear a stale socket.

    Refuses a directory others can enter (the socket would be reachable before we tighten its
    mode), a path that is not a socket, and a socket another server still answers on (gRPC would
    silently unlink it and take it over)."""
    d = path.parent
    if not d.exists():
        os.makedirs(d, mode=0o700, exist_ok=True)
        os.chmod(d, 0o700)
    st = os.stat(d)
    if st.st_uid != os.geteuid():
        raise ListenRefused(f"socket directory {d} belongs to uid {st.st_uid}, not to this user "
                            f"(uid {os.geteuid()}): use a directory of your own (0700)")
    if st.st_mode & 0o077:
        raise ListenRefused(f"socket directory {d} has mode {stat.S_IMODE(st.st_mode):04o}: others could reach the "
                            "socket; use a directory only the station user can enter (chmod 0700)")
    try:
        lst = os.lstat(path)
    except FileNotFoundError:
        return
    if not stat.S_ISSOCK(lst.st_mode):
        raise ListenRefused(f"{path} exists and is not a socket")
    try:
        unix_peer_uid(path, 0.5)
    except OSError as e:
        if e.errno in (errno.ECONNREFUSED, errno.ENOENT):
            os.unlink(path)  # left behind by a server that was killed
            return
        raise ListenRefused(f"{path}: cannot check whether a server listens there: {e.strerror}") from None
    raise ListenRefused(f"{path}: another arm server is listening there")


def secure_unix_socket(path: Path) -> None:
    """After binding: the socket owner-only (0600)."""
    os.chmod(path, 0o600)
    mode = stat.S_IMODE(os.stat(path).st_mode)
    if mode != 0o600:
        raise ListenRefused(f"{path}: could not make the socket 0600 (mode {mode:04o})")


def client_common_name(context) -> str | None:
    """The CN of the TLS client certificate of an RPC (None on a unix socket)."""
    try:
        auth = context.auth_context()
    except Exception:
        return None
    cn = auth.get("x509_common_name") if auth else None
    return cn[0].decode() if cn else None
