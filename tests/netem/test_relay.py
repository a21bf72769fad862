"""The relay process alone: a router and ``python -m netem``, with the test playing the robots.

The process is the Zenoh driver of :class:`netem.node.RelayNode`, whose decisions (late copies
under ``reach``, realtime timers, malformed packets, staged settings) are tested in memory in
test_node.py.  Here: the lock-step handshake over Zenoh (one final ``Inbox`` per receiver, then
``Delivery``) with the decisions of a local :class:`netem.loss.LossNetwork` with the same seed
(the ``fleet sim`` model), withheld and malformed packets, and live changes with ``fleet netem
set/show`` (the queryables) taking effect at a tick boundary.
"""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

from fleet.wire import keys, protocol
from tap import Tap, fleet_argv, new_prefix, processes_mentioning
from fleet.wire.zconfig import free_port
from netem.loss import LinkSpec, LossNetwork
from robot_agent.packet import Packet, encode_packet

ROSTER = (1, 2, 3)
GUARD_S = 30.0


@pytest.fixture
def relay():
    """(tap, endpoint, prefix) for a router and a relay with drop 0.5, duplicate 0.2, seed 5."""
    prefix, ep = new_prefix("relay"), f"tcp/127.0.0.1:{free_port()}"
    router = subprocess.Popen(fleet_argv("router", "--listen", ep), stdout=subprocess.PIPE, text=True)
    procs = [router]
    tap = None
    try:
        assert "listening on" in router.stdout.readline()
        tap = Tap(ep, prefix)
        procs.append(subprocess.Popen([sys.executable, "-m", "netem", "--scenario", "paper-n3",
                                       "--drop", "0.5", "--duplicate", "0.2", "--seed", "5",
                                       "--connect", ep, "--prefix", prefix]))
        assert tap.wait_for(lambda t: "relay" in t.alive, GUARD_S)
        yield tap, ep, prefix
        tap.put(keys.CONTROL, protocol.encode(protocol.Control("stop")))
        assert procs[1].wait(timeout=GUARD_S) == 0
    finally:
        if tap is not None:
            tap.close()
        for p in procs:
            if p.poll() is None:
                p.terminate()
                p.wait(timeout=GUARD_S)
    assert processes_mentioning(prefix) == []


def packet(i: int, k: int) -> Packet:
    return Packet(sender=i, tick=k, seq=k + 1, cell=(i, i), heading=0, next_cell=(i, i))


def send_tick(tap: Tap, k: int, withheld: tuple[int, ...] = (), garbage: tuple[int, ...] = ()) -> None:
    for i in ROSTER:
        if i in withheld:
            tap.put(keys.robot_key(keys.WITHHELD, i), protocol.encode(protocol.Withheld(k, i, "test")))
        elif i in garbage:
            tap.put(keys.robot_key(keys.PACKET, i), b"\xc1 not a packet")
        else:
            tap.put(keys.robot_key(keys.PACKET, i), encode_packet(packet(i, k)))


def deliveries(tap: Tap, k: int) -> list[protocol.Delivery]:
    return [d for d in tap.of(protocol.Delivery) if d.tick == k]


def test_lockstep_deliveries_follow_the_seeded_loss_model(relay) -> None:
    tap, _, _ = relay
    ref = LossNetwork(5, LinkSpec(0.5, None, 0.0, 0.0, 0.2), deadline_s=1.0)
    for k in range(6):
        send_tick(tap, k, withheld=(2,) if k == 3 else ())
        assert tap.wait_for(lambda t: deliveries(t, k), GUARD_S)
        rows = deliveries(tap, k)[0].links
        expect = []
        for i in ROSTER:
            for j in ROSTER:
                if j != i:
                    d = ref.decide(i, j)
                    expect.append((i, j, 0, "withheld", 0) if (k == 3 and i == 2)
                                  else (i, j, d.copies, d.reason, d.late))
        assert list(rows) == expect
        for j in ROSTER:
            inbox = [m for m in tap.of(protocol.Inbox, keys.robot_key(keys.DELIVERED, j)) if m.tick == k]
            assert len(inbox) == 1 and inbox[0].final
            want = [encode_packet(packet(i, k)) for (i, jj, c, _, _) in expect if jj == j for _ in range(c)]
            assert list(inbox[0].packets) == want
    assert tap.of(protocol.NetemState)[0].tick == 0  # the settings in force, from the first tick


def test_fleet_netem_set_and_show_change_a_link_at_the_next_tick(relay) -> None:
    tap, ep, prefix = relay
    send_tick(tap, 0)
    assert tap.wait_for(lambda t: deliveries(t, 0), GUARD_S)
    conn = ["--connect", ep, "--prefix", prefix]
    r = subprocess.run(fleet_argv("netem", "set", "--link", "2:1", "--drop", "1.0", *conn),
                       capture_output=True, text=True, timeout=GUARD_S)
    assert r.returncode == 0, r.stderr
    assert "staged" in r.stdout and "2:1" in r.stdout
    show = subprocess.run(fleet_argv("netem", "show", "--json", *conn), capture_output=True, text=True,
                          timeout=GUARD_S)
    assert show.returncode == 0 and json.loads(show.stdout)["links"] == {}  # not in force yet
    for k in (1, 2, 3):
        send_tick(tap, k)
        assert tap.wait_for(lambda t: deliveries(t, k), GUARD_S)
        rows = {(i, j): (c, why) for i, j, c, why, _ in deliveries(tap, k)[0].links}
        assert rows[(2, 1)] == (0, "loss")
    states = tap.of(protocol.NetemState)
    assert [s.tick for s in states] == [0, 1]
    assert states[1].settings["links"]["2:1"]["drop"] == 1.0
    assert states[1].settings["default"]["drop"] == 0.5  # the rest is unchanged
    show = subprocess.run(fleet_argv("netem", "show", "--json", *conn), capture_output=True, text=True,
                          timeout=GUARD_S)
    assert json.loads(show.stdout)["links"]["2:1"]["drop"] == 1.0
    bad = subprocess.run(fleet_argv("netem", "set", "--link", "2:7", "--drop", "1", *conn),
                         capture_output=True, text=True, timeout=GUARD_S)
    assert bad.returncode == 2 and "link" in bad.stderr and "Traceback" not in bad.stderr
    r = subprocess.run(fleet_argv("netem", "set", "--drop", "0", *conn), capture_output=True, text=True,
                       timeout=GUARD_S)
    assert r.returncode == 0
    send_tick(tap, 4)
    assert tap.wait_for(lambda t: deliveries(t, 4), GUARD_S)
    rows = {(i, j): c for i, j, c, _, _ in deliveries(tap, 4)[0].links}
    assert rows[(2, 1)] == 0 and all(c >= 1 for (i, j), c in rows.items() if (i, j) != (2, 1))
