"""Zenoh session configuration for every fleet component (router, robots, relay, world, recorder).

Defaults follow the project's rules: explicit ``tcp/127.0.0.1:PORT`` endpoints, multicast and
gossip scouting off, so a fleet never talks to anything it was not told about.  For multi-machine
fleets a Zenoh JSON5 config file can be given; the explicit endpoints are applied on top of it.

A component's Zenoh identity comes from its *credentials file* (``--credentials FILE``, JSON,
owner-only): usrpwd (``user``, ``password``; a router's ``dictionary_file``) or mutual TLS
(``root_ca_certificate``, ``certificate``, ``private_key``; relative paths are relative to the
file).  ``fleet run`` writes one per component; ``fleet certs`` writes one per certificate.
"""
from __future__ import annotations

import json
import random
import socket
from collections.abc import Sequence
from pathlib import Path

import zenoh

from fleet.wire.errors import UserError

# For ``declare_publisher``: lock-step traffic is reliable and blocks rather than drops.
PUT_LOCKSTEP = {"congestion_control": zenoh.CongestionControl.BLOCK,
                "reliability": zenoh.Reliability.RELIABLE}


_PORT_FLOOR = 20000             # free_port picks from [_PORT_FLOOR, the ephemeral range's start)
_EPHEMERAL_RANGE = Path("/proc/sys/net/ipv4/ip_local_port_range")
_handed: set[int] = set()       # the ports this process has handed out (never twice)
_port_rng = random.SystemRandom()


def _ephemeral_start() -> int:
    """The first port of the kernel's ephemeral range: Linux's, else 49152 (the IANA start, and
    macOS's and Windows' default; a BSD configured lower loses the protection, not correctness)."""
    try:
        return int(_EPHEMERAL_RANGE.read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return 49152


def free_port(host: str = "127.0.0.1") -> int:
    """An unused TCP port on ``host`` (for tests and the supervisor's default router), never 7447.

    Picked at random *below* the ephemeral range and never twice in one process: a port from
    ``bind(0)`` is released before the router binds it, and the kernel gives the same range to
    every outgoing connection's source port, so with fleets running side by side a client's
    connect could take it in between (the router then fails to listen)."""
    top = _ephemeral_start()
    if top - _PORT_FLOOR >= 1000:
        for _ in range(200):
            port = _port_rng.randrange(_PORT_FLOOR, top)
            if port == 7447 or port in _handed:
                continue
            with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
                try:
                    s.bind((host, port))
                except OSError:
                    continue
            _handed.add(port)
            return port
    for _ in range(200):   # no room below the range (or it is used up): the kernel picks
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.bind((host, 0))
            port = s.getsockname()[1]
        if port != 7447 and port not in _handed:
            _handed.add(port)
            return port
    raise OSError(f"no free TCP port on {host} that this process has not handed out already")


def check_endpoint(ep: str, option: str = "--connect") -> str:
    """Validate a Zenoh locator of the form ``tcp/HOST:PORT`` (UserError naming ``option``)."""
    proto, _, rest = ep.partition("/")
    host, _, port = rest.rpartition(":")
    if proto not in ("tcp", "udp", "quic", "tls", "unixsock-stream") or not host or not port.isdigit():
        raise UserError(option, f"expected an endpoint like tcp/127.0.0.1:7448, got {ep!r}")
    return ep


def make_config(mode: str = "client", connect: Sequence[str] = (), listen: Sequence[str] = (),
                config_file: str | None = None, credentials: str | None = None) -> zenoh.Config:
    """A Zenoh config: ``mode`` 'router', 'peer' or 'client', explicit endpoints, scouting off,
    and the identity of ``credentials`` (a credentials file, see the module docstring)."""
    if config_file:
        if not Path(config_file).exists():
            raise UserError("--zenoh-config", f"{config_file}: no such file")
        try:
            conf = zenoh.Config.from_file(config_file)
        except Exception as exc:  # zenoh raises ZError with the parser's message
            raise UserError("--zenoh-config", f"{config_file}: {exc}") from None
    else:
        conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps([check_endpoint(e) for e in connect]))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps([check_endpoint(e, "--listen") for e in listen]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    if credentials:
        apply_credentials(conf, load_credentials(credentials), listening=mode == "router")
    return conf


def open_session(mode: str = "client", connect: Sequence[str] = (), listen: Sequence[str] = (),
                 config_file: str | None = None, credentials: str | None = None) -> zenoh.Session:
    """Open a session; the caller must ``close()`` it (an unclosed session keeps Python alive)."""
    return zenoh.open(make_config(mode, connect, listen, config_file, credentials))


# --- credentials files ----------------------------------------------------------------------
CREDENTIALS_VERSION = 1
MAX_CREDENTIALS_BYTES = 64 << 10
TLS_FILES = ("root_ca_certificate", "certificate", "private_key")


def load_credentials(path: str, option: str = "--credentials") -> dict:
    """Read a credentials file: ``{"v": 1, "name": ..., "usrpwd": {...}}`` or ``"tls": {...}``.

    TLS paths come back absolute (resolved against the file's directory) and must exist.
    UserError naming ``option`` and the file on anything else (exit 2).
    """
    p = Path(path)
    try:
        if p.stat().st_size > MAX_CREDENTIALS_BYTES:
            raise UserError(option, f"{path}: larger than {MAX_CREDENTIALS_BYTES} bytes")
        doc = json.loads(p.read_bytes().decode("utf-8"))
    except OSError as exc:
        raise UserError(option, f"{path}: cannot read the credentials: {exc.strerror}") from None
    except (UnicodeDecodeError, ValueError):
        raise UserError(option, f"{path}: not a credentials file (JSON)") from None
    if not isinstance(doc, dict) or doc.get("v") != CREDENTIALS_VERSION:
        raise UserError(option, f"{path}: credentials version {doc.get('v') if isinstance(doc, dict) else None!r}, "
                                f"expected {CREDENTIALS_VERSION}")
    if isinstance(doc.get("usrpwd"), dict):
        return {"name": str(doc.get("name", "")), "usrpwd": _usrpwd(doc["usrpwd"], path, option, p.parent)}
    if isinstance(doc.get("tls"), dict):
        return {"name": str(doc.get("name", "")), "tls": _tls_paths(doc["tls"], path, option, p.parent)}
    raise UserError(option, f"{path}: give a 'usrpwd' or a 'tls' object")


def _usrpwd(d: dict, path: str, option: str, base: Path) -> dict:
    out = {k: d[k] for k in ("user", "password") if isinstance(d.get(k), str) and d[k]}
    if "dictionary_file" in d:
        out["dictionary_file"] = _existing(d["dictionary_file"], "dictionary_file", path, option, base)
    if set(out) & {"user", "password"} not in (set(), {"user", "password"}) or not out:
        raise UserError(option, f"{path}: usrpwd needs both 'user' and 'password' (or a 'dictionary_file')")
    return out


def _tls_paths(d: dict, path: str, option: str, base: Path) -> dict:
    return {k: _existing(d.get(k), k, path, option, base) for k in TLS_FILES}


def _existing(v, field: str, path: str, option: str, base: Path) -> str:
    if not isinstance(v, str) or not v:
        raise UserError(option, f"{path}: field {field!r} must name a file")
    f = (base / v).resolve()
    if not f.is_file():
        raise UserError(option, f"{path}: {field} {f}: no such file")
    return str(f)


def apply_credentials(conf: zenoh.Config, cred: dict, listening: bool = False) -> None:
    """Put the identity of ``cred`` (from :func:`load_credentials`) into ``conf``.

    TLS is mutual: the same certificate proves this side when it connects and, for a router
    (``listening``), when it accepts.
    """
    if "usrpwd" in cred:
        conf.insert_json5("transport/auth/usrpwd", json.dumps(cred["usrpwd"]))
        return
    tls = cred["tls"]
    link = {"root_ca_certificate": tls["root_ca_certificate"], "enable_mtls": True,
            "connect_certificate": tls["certificate"], "connect_private_key": tls["private_key"]}
    if listening:
        link.update(listen_certificate=tls["certificate"], listen_private_key=tls["private_key"])
    conf.insert_json5("transport/link/tls", json.dumps(link))
