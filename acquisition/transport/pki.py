"""Site certificates for the bus: one site CA, and one certificate per endpoint (``woundscan pki``).

Every Zenoh link of a site is mutual TLS, and the router's access control matches the peer
certificate's **common name** (DESIGN.md, Safety). So the common name *is* the role:

====================  ==========================  ============================================
role                  common name                 who holds it
====================  ==========================  ============================================
``router``            ``router-<name>``           the site router (``woundscan router``); its
                                                  certificate also carries the host names and
                                                  addresses clients dial (subjectAltName)
``station``           ``station-<name>``          the daemon of station ``<name>`` (its Zenoh
                                                  keys are ``woundscan/<name>/…``)
``operator``          ``operator-<name>``         a console that may send commands
``monitor``           ``monitor-<name>``          a remote monitor (telemetry only)
``arm``               ``arm-<name>``              the arm server of station ``<name>`` when it
                                                  listens on TCP (``woundscan arm-server
                                                  --tls-dir``); its subjectAltName carries the
                                                  common name (what the daemon checks) and any
                                                  ``--host``. The arm server lets only
                                                  ``station-*`` certificates take control
====================  ==========================  ============================================

Files in the site directory: ``ca.pem`` / ``ca.key`` and ``<cn>.pem`` / ``<cn>.key``. Private
keys are created owner-only (0600) with ``O_EXCL`` (never overwritten, never world-readable for
an instant); the directory is 0700. Keys are EC P-256 in PKCS#8, which rustls (Zenoh's TLS)
accepts. ``ca.key`` is only needed to issue certificates: keep it off the stations.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import os
import re
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from woundscan.core.errors import ConfigError, WoundscanError

ROLES = ("router", "station", "operator", "monitor", "arm")
HOST_ROLES = ("router", "arm")  # certificates that carry the names clients dial
NAME_PATTERN = r"^[a-z0-9][a-z0-9_-]{0,31}$"  # same as a station name: a device, never a person's name
_NAME_RE = re.compile(NAME_PATTERN)
DEFAULT_ROUTER_HOSTS = ("localhost", "127.0.0.1", "::1")


class PkiError(WoundscanError):
    """The site directory is missing, incomplete, or a certificate already exists."""


@dataclass(frozen=True)
class Issued:
    role: str
    name: str
    common_name: str
    certificate: Path
    private_key: Path


def common_name(role: str, name: str) -> str:
    if role not in ROLES:
        raise ConfigError(f"role {role!r}: must be one of {', '.join(ROLES)}")
    if not isinstance(name, str) or not _NAME_RE.match(name):
        raise ConfigError(f"{role} name {name!r}: must match {NAME_PATTERN} (a device or console name, "
                          "never a patient identifier)")
    return f"{role}-{name}"


def _write_private(path: Path, data: bytes) -> None:
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        raise PkiError(f"{path} already exists (refusing to overwrite a key)") from None
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(path, 0o600)  # the umask could only have removed bits; make the mode exact


def _write_public(path: Path, data: bytes) -> None:
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    except FileExistsError:
        raise PkiError(f"{path} already exists (refusing to overwrite a certificate)") from None
    with os.fdopen(fd, "wb") as f:
        f.write(data)


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _san(hosts: list[str]) -> x509.SubjectAlternativeName:
    names: list[x509.GeneralName] = []
    for h in hosts:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            if not re.match(r"^[A-Za-z0-9]([A-Za-z0-9.-]{0,252})$", h):
                raise ConfigError(f"host {h!r}: not a DNS name or IP address") from None
            names.append(x509.DNSName(h))
    return x509.SubjectAlternativeName(names)


class SitePki:
    """A site directory: ``SitePki.init(dir)`` creates the CA; ``issue(role, name)`` adds a certificate."""

    def __init__(self, directory: str | Path) -> None:
        self.dir = Path(directory)

    @property
    def ca_certificate(self) -> Path:
        return self.dir / "ca.pem"

    @property
    def ca_key(self) -> Path:
        return self.dir / "ca.key"

    def certificate(self, role: str, name: str) -> Path:
        return self.dir / f"{common_name(role, name)}.pem"

    def private_key(self, role: str, name: str) -> Path:
        return self.dir / f"{common_name(role, name)}.key"

    @classmethod
    def init(cls, directory: str | Path, *, site: str = "site", days: int = 3650) -> "SitePki":
        """Create the directory (0700) and a self-signed site CA in it. Refuses an existing CA."""
        p = cls(directory)
        check_days(days)
        common_name("router", site)  # same naming rule
        p.dir.mkdir(parents=True, exist_ok=True)
        os.chmod(p.dir, 0o700)
        if p.ca_certificate.exists() or p.ca_key.exists():
            raise PkiError(f"{p.dir} already holds a site CA ({p.ca_certificate.name}); use `woundscan pki issue`")
        key = ec.generate_private_key(ec.SECP256R1())
        name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, f"woundscan-ca-{site}")])
        now = dt.datetime.now(dt.timezone.utc)
        cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
                .serial_number(x509.random_serial_number())
                .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=days))
                .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
                .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False, key_encipherment=False,
                                             data_encipherment=False, key_agreement=False, key_cert_sign=True,
                                             crl_sign=True, encipher_only=False, decipher_only=False), critical=True)
                .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
                .sign(key, hashes.SHA256()))
        _write_private(p.ca_key, _key_pem(key))
        _write_public(p.ca_certificate, cert.public_bytes(serialization.Encoding.PEM))
        return p

    def _load_ca(self) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
        for f in (self.ca_certificate, self.ca_key):
            if not f.is_file():
                raise PkiError(f"{f}: missing (create the site with `woundscan pki init {self.dir}`)")
        cert = x509.load_pem_x509_certificate(self.ca_certificate.read_bytes())
        key = serialization.load_pem_private_key(self.ca_key.read_bytes(), password=None)
        return cert, key

    def issue(self, role: str, name: str, *, hosts: list[str] | None = None, days: int = 825) -> Issued:
        """Issue ``<role>-<name>`` signed by the site CA. ``hosts`` go into subjectAltName (the
        router's: the names clients dial, checked on connect); routers default to loopback."""
        cn = common_name(role, name)
        check_days(days)
        if hosts is None:
            hosts = list(DEFAULT_ROUTER_HOSTS) if role == "router" else []
        if role == "arm" and cn not in hosts:
            # the daemon checks the arm's certificate by this name, whatever address it dials
            hosts = [cn, *hosts]
        ca_cert, ca_key = self._load_ca()
        cert_path, key_path = self.certificate(role, name), self.private_key(role, name)
        for f in (cert_path, key_path):
            if f.exists():
                raise PkiError(f"{f} already exists: {cn} was issued before")
        key = ec.generate_private_key(ec.SECP256R1())
        now = dt.datetime.now(dt.timezone.utc)
        b = (x509.CertificateBuilder()
             .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)]))
             .issuer_name(ca_cert.subject).public_key(key.public_key()).serial_number(x509.random_serial_number())
             .not_valid_before(now - dt.timedelta(minutes=5))
             .not_valid_after(min(now + dt.timedelta(days=days), ca_cert.not_valid_after_utc))
             .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
             .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                                          data_encipherment=False, key_agreement=False, key_cert_sign=False,
                                          crl_sign=False, encipher_only=False, decipher_only=False), critical=True)
             # every endpoint may both dial and listen (a station may be a peer on a bench)
             .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                            critical=False)
             .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False))
        if hosts:
            b = b.add_extension(_san(hosts), critical=False)
        cert = b.sign(ca_key, hashes.SHA256())
        _write_private(key_path, _key_pem(key))
        _write_public(cert_path, cert.public_bytes(serialization.Encoding.PEM))
        return Issued(role, name, cn, cert_path, key_path)


def check_days(days: int) -> None:
    if not isinstance(days, int) or not 1 <= days <= 36500:
        raise ConfigError(f"days = {days!r}: must be an integer 1..36500")


def certificate_common_name(path: str | Path) -> str:
    cert = x509.load_pem_x509_certificate(Path(path).read_bytes())
    attrs = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    if not attrs:
        raise PkiError(f"{path}: certificate has no common name")
    return str(attrs[0].value)
