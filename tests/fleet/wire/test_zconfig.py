"""fleet.wire.zconfig.free_port: ports a router can still bind when fleets run side by side."""
from __future__ import annotations

import socket

import pytest

from fleet.wire import zconfig


def test_free_ports_are_below_the_ephemeral_range_distinct_and_bindable() -> None:
    top = zconfig._ephemeral_start()
    if top - zconfig._PORT_FLOOR < 1000:
        pytest.skip(f"this kernel's ephemeral range starts at {top}: no room below it")
    ports = [zconfig.free_port() for _ in range(300)]
    assert len(set(ports)) == 300                     # never the same port twice in one process
    assert all(zconfig._PORT_FLOOR <= p < top for p in ports)
    assert 7447 not in ports
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", ports[-1]))              # released: a router can listen there


def test_a_port_in_use_is_never_handed_out(monkeypatch: pytest.MonkeyPatch) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        busy = held.getsockname()[1]
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.bind(("127.0.0.1", 0))
            spare = s.getsockname()[1]
        picks = iter([busy, 7447, busy, spare, spare])
        monkeypatch.setattr(zconfig, "_ephemeral_start", lambda: 60000)
        monkeypatch.setattr(zconfig._port_rng, "randrange", lambda lo, hi: next(picks))
        monkeypatch.setattr(zconfig, "_handed", set())
        assert zconfig.free_port() == spare           # the busy port and 7447 were passed over
        with pytest.raises(StopIteration):            # and a port handed out is not handed again:
            zconfig.free_port()                       # the second `spare` is skipped, no picks left


def test_without_room_below_the_ephemeral_range_the_kernel_picks(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(zconfig, "_ephemeral_start", lambda: zconfig._PORT_FLOOR + 10)
    port = zconfig.free_port()
    assert 0 < port < 65536
