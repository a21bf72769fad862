"""Zenoh session configuration for every fleet component (router, robots, relay, world, recorder).

Defaults follow the project's rules: explicit ``tcp/127.0.0.1:PORT`` endpoints, multicast and
gossip scouting off, so a fleet never talks to anything it was not told about.  For multi-machine
fleets a Zenoh JSON5 config file can be given; the explicit endpoints are applied on top of it.
"""
from __future__ import annotations

import json
import socket
from collections.abc import Sequence
from pathlib import Path

import zenoh

from fleet.wire.errors import UserError

# For ``declare_publisher``: lock-step traffic is reliable and blocks rather than drops.
PUT_LOCKSTEP = {"congestion_control": zenoh.CongestionControl.BLOCK,
                "reliability": zenoh.Reliability.RELIABLE}


def free_port(host: str = "127.0.0.1") -> int:
    """An unused TCP port on ``host`` (for tests and the supervisor's default router)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def check_endpoint(ep: str, option: str = "--connect") -> str:
    """Validate a Zenoh locator of the form ``tcp/HOST:PORT`` (UserError naming ``option``)."""
    proto, _, rest = ep.partition("/")
    host, _, port = rest.rpartition(":")
    if proto not in ("tcp", "udp", "quic", "tls", "unixsock-stream") or not host or not port.isdigit():
        raise UserError(option, f"expected an endpoint like tcp/127.0.0.1:7448, got {ep!r}")
    return ep


def make_config(mode: str = "client", connect: Sequence[str] = (), listen: Sequence[str] = (),
                config_file: str | None = None) -> zenoh.Config:
    """A Zenoh config: ``mode`` 'router', 'peer' or 'client', explicit endpoints, scouting off."""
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
    return conf


def open_session(mode: str = "client", connect: Sequence[str] = (), listen: Sequence[str] = (),
                 config_file: str | None = None) -> zenoh.Session:
    """Open a session; the caller must ``close()`` it (an unclosed session keeps Python alive)."""
    return zenoh.open(make_config(mode, connect, listen, config_file))
