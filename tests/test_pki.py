"""Site certificates (``woundscan pki``): a CA, role certificates with the names the endpoints need,
owner-only keys, and refusals that name the problem."""

from __future__ import annotations

import stat
import subprocess

import pytest
from cryptography import x509
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.hazmat.primitives import serialization
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from woundscan.acquisition.transport.pki import PkiError, SitePki, certificate_common_name
from woundscan.core.errors import ConfigError
from site_fixtures import WOUNDSCAN, env


def _cert(path) -> x509.Certificate:
    return x509.load_pem_x509_certificate(path.read_bytes())


def test_init_and_issue(tmp_path):
    p = SitePki.init(tmp_path / "site", site="hq")
    assert stat.S_IMODE((tmp_path / "site").stat().st_mode) == 0o700
    ca = _cert(p.ca_certificate)
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca is True
    assert ca.extensions.get_extension_for_class(x509.KeyUsage).value.key_cert_sign is True
    router = p.issue("router", "hq", hosts=["localhost", "10.1.2.3", "router.site.example"])
    station = p.issue("station", "ward3")
    for issued, cn in ((router, "router-hq"), (station, "station-ward3")):
        assert issued.common_name == cn and certificate_common_name(issued.certificate) == cn
        assert stat.S_IMODE(issued.private_key.stat().st_mode) == 0o600
        c = _cert(issued.certificate)
        c.verify_directly_issued_by(ca)  # raises if the CA did not sign it
        assert c.extensions.get_extension_for_class(x509.BasicConstraints).value.ca is False
        eku = c.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        assert {ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH} <= set(eku)
        key = serialization.load_pem_private_key(issued.private_key.read_bytes(), None)
        assert isinstance(key, ec.EllipticCurvePrivateKey)
        assert key.public_key().public_numbers() == c.public_key().public_numbers()
    assert stat.S_IMODE(p.ca_key.stat().st_mode) == 0o600
    san = _cert(router.certificate).extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert san.get_values_for_type(x509.DNSName) == ["localhost", "router.site.example"]
    assert [str(a) for a in san.get_values_for_type(x509.IPAddress)] == ["10.1.2.3"]
    # a router without explicit hosts is reachable on loopback names; a station has no SAN at all
    local = _cert(p.issue("router", "local").certificate).extensions.get_extension_for_class(
        x509.SubjectAlternativeName).value
    assert local.get_values_for_type(x509.DNSName) == ["localhost"]
    with pytest.raises(x509.ExtensionNotFound):
        _cert(station.certificate).extensions.get_extension_for_class(x509.SubjectAlternativeName)
    assert _cert(station.certificate).subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == "station-ward3"


def test_refusals_name_the_problem(tmp_path):
    p = SitePki.init(tmp_path / "site")
    p.issue("operator", "desk1")
    with pytest.raises(PkiError, match="operator-desk1.* was issued before"):
        p.issue("operator", "desk1")
    with pytest.raises(PkiError, match="already holds a site CA"):
        SitePki.init(tmp_path / "site")
    with pytest.raises(ConfigError, match="role 'admin'"):
        p.issue("admin", "x")
    with pytest.raises(ConfigError, match="monitor name 'Jane Doe'"):
        p.issue("monitor", "Jane Doe")
    with pytest.raises(ConfigError, match="host 'bad host'"):
        p.issue("router", "r2", hosts=["bad host"])
    with pytest.raises(ConfigError, match="days = 0"):
        p.issue("station", "s", days=0)
    with pytest.raises(PkiError, match="ca.pem: missing"):
        SitePki(tmp_path / "nowhere").issue("station", "ward3")


def test_cli(tmp_path):
    d = tmp_path / "pki"
    r = subprocess.run([*WOUNDSCAN, "pki", "init", str(d), "--station", "ward3", "--operator", "desk1",
                        "--monitor", "office"], env=env(), capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    for cn in ("router-site", "station-ward3", "operator-desk1", "monitor-office"):
        assert cn in r.stdout
        assert stat.S_IMODE((d / f"{cn}.key").stat().st_mode) == 0o600
        _cert(d / f"{cn}.pem").verify_directly_issued_by(_cert(d / "ca.pem"))
    r = subprocess.run([*WOUNDSCAN, "pki", "issue", "monitor", "clinic", "--dir", str(d)], env=env(),
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and certificate_common_name(d / "monitor-clinic.pem") == "monitor-clinic"
    r = subprocess.run([*WOUNDSCAN, "pki", "issue", "monitor", "clinic", "--dir", str(d)], env=env(),
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "was issued before" in r.stderr
