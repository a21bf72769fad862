"""``fleet certs DIR``: the CA and per-component certificates for mutual TLS.

The files are checked with the ``cryptography`` package as a TLS peer would: every certificate
chains to the CA, names its component as common name, is for TLS client and server, routers name
localhost, 127.0.0.1 and every ``--san``; keys are 0600; the credentials files load.  Bad options
exit 2 with one line.  A router and a client using the files are tested in
tests/fleet/runtime/test_lockdown.py.
"""
from __future__ import annotations

import ipaddress
import json
import stat
import subprocess
from pathlib import Path

import pytest
from cryptography import x509
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
from tap import fleet_argv

from fleet.wire.zconfig import load_credentials


def certs(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(fleet_argv("certs", *args), capture_output=True, text=True, timeout=120)


def cert(path: Path) -> x509.Certificate:
    return x509.load_pem_x509_certificate(path.read_bytes())


def mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


@pytest.fixture(scope="module")
def made(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("certs") / "fleet"
    r = certs(str(out), "--robots", "2", "--router", "router-a", "--router", "router-b",
              "--san", "IP:10.0.0.7", "--san", "DNS:hub.example", "--prefix", "asf/site")
    assert r.returncode == 0, r.stderr
    return out


NAMES = ["robot-1", "robot-2", "world", "relay", "recorder", "supervisor", "cli", "foxglove"]


def test_every_certificate_chains_to_the_ca_and_names_its_component(made: Path) -> None:
    ca = cert(made / "ca.pem")
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    for name in ["router-a", "router-b", *NAMES]:
        c = cert(made / f"{name}.pem")
        c.verify_directly_issued_by(ca)  # raises on a bad signature or issuer
        assert c.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == name
        eku = c.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        assert {ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH} <= set(eku)
        assert not c.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    assert not (made / "robot-3.pem").exists()


def test_routers_name_localhost_127_0_0_1_and_every_san(made: Path) -> None:
    for r in ("router-a", "router-b"):
        san = cert(made / f"{r}.pem").extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert set(san.get_values_for_type(x509.DNSName)) == {"localhost", "hub.example"}
        assert set(san.get_values_for_type(x509.IPAddress)) == {ipaddress.ip_address("127.0.0.1"),
                                                                 ipaddress.ip_address("10.0.0.7")}


def test_keys_are_private_and_match_their_certificates(made: Path) -> None:
    from cryptography.hazmat.primitives.serialization import load_pem_private_key
    for name in ["ca", "router-a", *NAMES]:
        key = load_pem_private_key((made / f"{name}.key").read_bytes(), None)
        assert isinstance(key, ec.EllipticCurvePrivateKey)
        assert key.public_key() == cert(made / f"{name}.pem").public_key()
        assert mode(made / f"{name}.key") == 0o600
    assert mode(made / "ca.pem") == 0o644


def test_credentials_files_load_and_acls_bind_the_prefix(made: Path) -> None:
    for name in ["router-a", *NAMES]:
        assert mode(made / f"{name}.json") == 0o600
        cred = load_credentials(str(made / f"{name}.json"))
        assert cred["name"] == name
        assert cred["tls"]["certificate"] == str((made / f"{name}.pem").resolve())
    acl = json.loads((made / "router-a-acl.json").read_text())
    cns = {cn for s in acl["subjects"] for cn in s.get("cert_common_names", [])}
    assert cns == {*NAMES, "router-b"}  # the other site's router, never itself
    assert all(k.startswith("asf/site/") for r in acl["rules"] for k in r["key_exprs"])


@pytest.mark.parametrize("args, field", [
    (["--robots", "0"], "--robots"),
    (["--san", "IP:not-an-ip"], "--san"),
    (["--router", "hub"], "--router"),
    (["--router", "router-x", "--router", "router-x"], "--router"),
    (["--prefix", "bad prefix"], "--prefix"),
])
def test_bad_options_exit_2_with_one_line(tmp_path: Path, args: list[str], field: str) -> None:
    r = certs(str(tmp_path / "c"), *args)
    assert r.returncode == 2 and field in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
    assert not (tmp_path / "c" / "ca.pem").exists()


def test_an_existing_ca_is_kept_unless_forced(tmp_path: Path) -> None:
    out = tmp_path / "c"
    assert certs(str(out), "--robots", "1").returncode == 0
    before = (out / "ca.pem").read_bytes()
    again = certs(str(out), "--robots", "1")
    assert again.returncode == 2 and "--force" in again.stderr
    assert (out / "ca.pem").read_bytes() == before
    assert certs(str(out), "--robots", "1", "--force").returncode == 0
    assert (out / "ca.pem").read_bytes() != before
