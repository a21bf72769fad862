"""A fleet's certificates for mutual TLS: one CA, one certificate per router and component.

What: :func:`make_certs` writes into a directory ``ca.pem`` (the CA certificate, which every side
trusts), ``ca.key`` (kept to sign more; needed by no component), and per name ``NAME.pem``,
``NAME.key`` and ``NAME.json`` (the credentials file that ``--credentials`` takes; its paths are
relative, so the three files and ``ca.pem`` can be copied to the machine that runs ``NAME``).
A router's certificate names the hosts it is reached at (SAN ``DNS:localhost``, ``IP:127.0.0.1``
plus the ``--san`` ones); every certificate is for both TLS client and server, since routers
connect to each other.  The common name is the component name, which the routers' access control
matches (``fleet.runtime.credentials``).  Keys are ECDSA P-256, files 0600.

Why not openssl: the ``cryptography`` package makes the same files from Python, on every OS,
without a shell.
"""
from __future__ import annotations

import datetime as dt
import ipaddress
import json
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from fleet.wire.errors import UserError
from fleet.wire.zconfig import CREDENTIALS_VERSION

CA_NAME = "ca"
MANIFEST = "fleet-certs.json"
DEFAULT_SANS = ("DNS:localhost", "IP:127.0.0.1")
VALID_DAYS = 825


@dataclass(frozen=True)
class CertPlan:
    """What :func:`make_certs` makes: the routers (with their SANs) and the other components."""

    routers: tuple[str, ...]
    components: tuple[str, ...]
    sans: tuple[str, ...] = DEFAULT_SANS


def component_names(robots: int) -> tuple[str, ...]:
    """Every non-router identity of a fleet of ``robots`` robots."""
    return (*(f"robot-{i}" for i in range(1, robots + 1)), "world", "relay", "recorder", "supervisor",
            "cli", "foxglove")


def parse_san(text: str, option: str = "--san") -> x509.GeneralName:
    """``DNS:host`` or ``IP:addr`` (a bare address or host name is accepted too)."""
    kind, sep, value = text.partition(":")
    if not sep or kind.upper() not in ("DNS", "IP"):
        kind, value = ("IP", text) if _is_ip(text) else ("DNS", text)
    if kind.upper() == "IP":
        try:
            return x509.IPAddress(ipaddress.ip_address(value))
        except ValueError:
            raise UserError(option, f"{text!r}: not an IP address") from None
    if not value or any(c.isspace() for c in value):
        raise UserError(option, f"{text!r}: expected DNS:host or IP:address")
    return x509.DNSName(value)


def _is_ip(text: str) -> bool:
    try:
        ipaddress.ip_address(text)
    except ValueError:
        return False
    return True


def make_certs(out: Path, plan: CertPlan, now: dt.datetime | None = None) -> list[Path]:
    """Write the CA and every certificate of ``plan`` into ``out``; return the files written."""
    out.mkdir(parents=True, exist_ok=True)
    now = now or dt.datetime.now(dt.timezone.utc)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_cert = _ca_certificate(ca_key, now)
    written = [_write(out / f"{CA_NAME}.pem", ca_cert.public_bytes(serialization.Encoding.PEM), mode=0o644),
               _write_key(out / f"{CA_NAME}.key", ca_key)]
    sans = [parse_san(s) for s in plan.sans]
    for name in plan.routers:
        written += _issue(out, name, sans, ca_key, ca_cert, now)
    for name in plan.components:
        written += _issue(out, name, [], ca_key, ca_cert, now)
    manifest = {"v": CREDENTIALS_VERSION, "routers": list(plan.routers), "components": list(plan.components),
                "sans": list(plan.sans)}
    written.append(_write(out / MANIFEST, json.dumps(manifest, indent=1).encode(), mode=0o644))
    return written


def _ca_certificate(key: ec.EllipticCurvePrivateKey, now: dt.datetime) -> x509.Certificate:
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "as-shield-fleet CA")])
    return (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
            .serial_number(x509.random_serial_number()).not_valid_before(now - dt.timedelta(minutes=5))
            .not_valid_after(now + dt.timedelta(days=VALID_DAYS))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                         content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False,
                                         encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .sign(key, hashes.SHA256()))


def _issue(out: Path, name: str, sans: Sequence[x509.GeneralName], ca_key: ec.EllipticCurvePrivateKey,
           ca_cert: x509.Certificate, now: dt.datetime) -> list[Path]:
    """``NAME.key``, ``NAME.pem`` (CN = name, signed by the CA) and the ``NAME.json`` credentials."""
    key = ec.generate_private_key(ec.SECP256R1())
    b = (x509.CertificateBuilder()
         .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
         .issuer_name(ca_cert.subject).public_key(key.public_key())
         .serial_number(x509.random_serial_number()).not_valid_before(now - dt.timedelta(minutes=5))
         .not_valid_after(now + dt.timedelta(days=VALID_DAYS))
         .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
         .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                               ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
         .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()),
                        critical=False))
    if sans:
        b = b.add_extension(x509.SubjectAlternativeName(list(sans)), critical=False)
    cert = b.sign(ca_key, hashes.SHA256())
    cred = {"v": CREDENTIALS_VERSION, "name": name,
            "tls": {"root_ca_certificate": f"{CA_NAME}.pem", "certificate": f"{name}.pem",
                    "private_key": f"{name}.key"}}
    return [_write_key(out / f"{name}.key", key),
            _write(out / f"{name}.pem", cert.public_bytes(serialization.Encoding.PEM), mode=0o644),
            _write(out / f"{name}.json", json.dumps(cred, indent=1).encode())]


def _write_key(path: Path, key: ec.EllipticCurvePrivateKey) -> Path:
    return _write(path, key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                          serialization.NoEncryption()))


def _write(path: Path, data: bytes, mode: int = 0o600) -> Path:
    """Write ``data`` to a file created with ``mode`` (never briefly readable by others)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(path, mode)
    return path


def read_manifest(certs: Path, option: str = "--tls-dir") -> dict:
    """The manifest ``fleet certs`` wrote (which routers and components ``certs`` holds)."""
    try:
        doc = json.loads((certs / MANIFEST).read_text())
        return {"routers": [str(n) for n in doc["routers"]], "components": [str(n) for n in doc["components"]]}
    except OSError:
        raise UserError(option, f"{certs}: no {MANIFEST} here (make the directory with fleet certs)") from None
    except (ValueError, KeyError, TypeError):
        raise UserError(option, f"{certs / MANIFEST}: not a fleet certs manifest") from None


def names_missing(certs: Path, names: Iterable[str]) -> list[str]:
    """The names of ``names`` that have no credentials file in ``certs``."""
    return [n for n in names if not (certs / f"{n}.json").is_file()]
