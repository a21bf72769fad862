"""The relay node's sans-IO core in memory: events in, messages out, no process, no Zenoh.

Lock-step: a tick is delivered (one final Inbox per receiver, then Delivery) when every robot's
packet or withheld notice of it is in, with the fates of a local seeded
:class:`netem.loss.LossNetwork`; under ``reach`` late copies are queued for the inbox of their
arrival tick, under ``strict`` lost; a malformed packet does not stall its tick; a netem change is
installed at the next tick boundary with a NetemState.  Realtime: copies are due ``delay_s``
after ``now`` (:meth:`RelayNode.next_deadline`), and Tick(k+1) closes Delivery(k) with the
missing senders.  The queryables' answers are pure functions.
"""
from __future__ import annotations

import pytest

from fleet.wire import keys, protocol
from netem.loss import LinkSpec, LossNetwork
from netem.node import (Out, Received, RelayNode, RelayPhase, Shutdown, Source, Wake, set_reply,
                        state_reply)
from robot_agent.packet import Packet, decode_packet, encode_packet

ROSTER = (1, 2, 3)
LATE_SPEC = LinkSpec(0.1, None, 0.8, 0.4, 0.2)  # delay 0.8 s + jitter 0.4 s on 1 s ticks


def packet(i: int, k: int) -> Packet:
    return Packet(sender=i, tick=k, seq=k + 1, cell=(i, i), heading=0, next_cell=(i, i))


def sent(i: int, k: int, withheld: bool = False) -> Received:
    """Robot i's packet (or withheld notice) of tick k as the relay receives it."""
    if withheld:
        return Received(Source.WITHHELD, protocol.encode(protocol.Withheld(k, i, "test")),
                        keys.robot_key(keys.WITHHELD, i))
    return Received(Source.PACKET, encode_packet(packet(i, k)), keys.robot_key(keys.PACKET, i))


def of(out: list[Out], cls: type, key: str | None = None) -> list:
    msgs = [(k, protocol.decode(b)) for k, b in out]
    return [m for k, m in msgs if isinstance(m, cls) and (key is None or k == key)]


def netem_set(**spec) -> bytes:
    link = spec.pop("link", "")
    return protocol.encode(protocol.NetemSet(link, spec))


def expected_rows(ref: LossNetwork, withheld: tuple[int, ...] = ()) -> list[tuple]:
    rows = []
    for i in ROSTER:
        for j in ROSTER:
            if j != i:
                d = ref.decide(i, j)
                rows.append((i, j, 0, "withheld", 0) if i in withheld else (i, j, d.copies, d.reason, d.late))
    return rows


def test_lockstep_delivers_a_tick_when_every_robot_is_in() -> None:
    spec = LinkSpec(0.5, None, 0.0, 0.0, 0.2)
    node = RelayNode(ROSTER, LossNetwork(5, spec, deadline_s=1.0), False)
    ref = LossNetwork(5, spec, deadline_s=1.0)
    assert node.phase is RelayPhase.BEFORE_FIRST_TICK
    for k in range(6):
        withheld = (2,) if k == 3 else ()
        assert node.handle(sent(1, k), 0.0) == [] and node.handle(sent(2, k, 2 in withheld), 0.0) == []
        out = node.handle(sent(3, k), 0.0)
        expect = expected_rows(ref, withheld)
        assert [list(d.links) for d in of(out, protocol.Delivery)] == [expect]
        assert out[-1][0] == keys.DELIVERY  # after every inbox
        for j in ROSTER:
            [inbox] = of(out, protocol.Inbox, keys.robot_key(keys.DELIVERED, j))
            want = [encode_packet(packet(i, k)) for (i, jj, c, _, _) in expect if jj == j for _ in range(c)]
            assert inbox.final and inbox.tick == k and list(inbox.packets) == want
        assert [s.tick for s in of(out, protocol.NetemState)] == ([0] if k == 0 else [])
        assert node.phase is RelayPhase.COLLECTING and node.tick == k + 1


@pytest.mark.parametrize("keep_late", [True, False], ids=["reach", "strict"])
def test_late_copies_are_queued_for_the_inbox_of_their_arrival_tick(keep_late: bool) -> None:
    """Reach: a copy ``late`` ticks late is sent in the final Inbox(k + late), after the copies
    queued earlier and before that tick's own, exactly as fleet sim's ``pending``; strict: lost."""
    node = RelayNode(ROSTER, LossNetwork(11, LATE_SPEC, deadline_s=1.0, keep_late=keep_late), False)
    ref = LossNetwork(11, LATE_SPEC, deadline_s=1.0, keep_late=keep_late)
    out: list[Out] = []
    for k in range(8):
        for i in ROSTER:
            out += node.handle(sent(i, k, (i, k) == (2, 4)), 0.0)
    pending: dict[int, dict[int, list[bytes]]] = {}
    for k in range(8):
        expect = expected_rows(ref, (2,) if k == 4 else ())
        for i, j, c, _, late in expect:
            if c:
                copies = [encode_packet(packet(i, k))] * c
                pending.setdefault(k + 1 + late, {}).setdefault(j, []).extend(copies)
        [delivery] = [d for d in of(out, protocol.Delivery) if d.tick == k]
        assert list(delivery.links) == expect
        due = pending.pop(k + 1, {})
        for j in ROSTER:
            [inbox] = [m for m in of(out, protocol.Inbox, keys.robot_key(keys.DELIVERED, j)) if m.tick == k]
            assert inbox.final and list(inbox.packets) == due.get(j, [])
    late = [r for d in of(out, protocol.Delivery) for r in d.links if r[3] == "late"]
    sent_at = [(m.tick, decode_packet(p).tick) for m in of(out, protocol.Inbox) for p in m.packets]
    assert late
    if keep_late:  # kept, and some copies really arrive after the next tick
        assert all(r[2] > 0 and r[4] >= 1 for r in late)
        assert any(inbox_tick > tick for inbox_tick, tick in sent_at)
    else:  # lost: every delivered copy is of the inbox's own tick
        assert all(r[2] == 0 for r in late)
        assert all(inbox_tick == tick for inbox_tick, tick in sent_at)


def test_malformed_past_duplicate_and_unknown_packets_do_not_stall_a_tick() -> None:
    node = RelayNode(ROSTER, LossNetwork(0), False)
    node.handle(sent(1, 0), 0.0)
    node.handle(sent(1, 0), 0.0)  # twice: the second copy is dropped
    node.handle(Received(Source.PACKET, encode_packet(packet(9, 0)), "robot/9/packet"), 0.0)
    node.handle(Received(Source.PACKET, b"x", "robot/x/packet"), 0.0)
    node.handle(sent(2, 0), 0.0)
    out = node.handle(Received(Source.PACKET, b"\xc1 not a packet", "robot/3/packet"), 0.0)
    [delivery] = of(out, protocol.Delivery)
    assert delivery.tick == 0 and all(c == 1 for _, _, c, _, _ in delivery.links)
    assert b"\xc1 not a packet" in of(out, protocol.Inbox, "robot/1/delivered")[0].packets
    assert node.handle(sent(3, 0), 0.0) == []  # tick 0 is past now
    log = " | ".join(t for _, t in node.take_log())
    for what in ("twice", "unknown robot 9", "non-numeric", "malformed packet from robot 3", "past tick 0"):
        assert what in log


def test_a_netem_change_is_installed_at_the_next_tick_boundary() -> None:
    """Staged at any time, a change is installed when the next tick is delivered (its fates are
    drawn then), and NetemState says from which tick it is in force."""
    node = RelayNode(ROSTER, LossNetwork(3), False)
    out = [o for i in ROSTER for o in node.handle(sent(i, 0), 0.0)]
    assert [(s.tick, s.settings["links"]) for s in of(out, protocol.NetemState)] == [(0, {})]
    node.handle(sent(1, 1), 0.0)
    node.handle(Received(Source.NETEM_SET, netem_set(link="2:1", drop=1.0)), 0.0)
    assert "staged" in node.take_log()[-1].text and node.net.overrides == {}  # not in force yet
    out = [o for i in ROSTER[1:] for o in node.handle(sent(i, 1), 0.0)]
    [state] = of(out, protocol.NetemState)
    assert state.tick == 1 and state.settings["links"]["2:1"]["drop"] == 1.0
    rows = {(i, j): (c, why) for i, j, c, why, _ in of(out, protocol.Delivery)[0].links}
    assert rows[(2, 1)] == (0, "loss") and rows[(1, 2)] == (1, "")
    node.handle(Received(Source.NETEM_SET, netem_set(link="2:7", drop=1.0)), 0.0)
    assert "rejected netem change" in node.take_log()[-1].text
    out = [o for i in ROSTER for o in node.handle(sent(i, 2), 0.0)]
    assert of(out, protocol.NetemState) == []  # nothing changed: nothing published


def test_the_queryable_replies_are_pure_functions_of_the_settings() -> None:
    net = LossNetwork(0, LinkSpec(0.5))
    node = RelayNode(ROSTER, net, False)
    reply = set_reply(node.settings, 4, netem_set(link="2:1", drop=1.0))
    assert reply.ok and "staged" in reply.log.text
    staged = protocol.decode(reply.payload)
    assert staged.tick == 4 and staged.settings["links"]["2:1"]["drop"] == 1.0
    assert protocol.decode(state_reply(net, 4)).settings["links"] == {}  # not in force yet
    bad = node.answer_set(netem_set(link="2:7", drop=1.0))
    assert not bad.ok and b"link" in bad.payload
    assert not node.answer_set(protocol.encode(protocol.Control("stop"))).ok
    assert protocol.decode(node.answer_state()) == protocol.NetemState(0, net.describe())


def test_realtime_copies_are_due_after_their_delay_and_ticks_close_deliveries() -> None:
    spec = LinkSpec(0.0, None, 0.3, 0.0, 0.0)
    node = RelayNode(ROSTER, LossNetwork(1, spec, deadline_s=1.0), True)
    assert keys.TICK in node.subscriptions()
    out = node.handle(Received(Source.TICK, protocol.encode(protocol.Tick(0))), 10.0)
    assert [s.tick for s in of(out, protocol.NetemState)] == [0] and node.phase is RelayPhase.FORWARDING
    assert node.handle(sent(1, 0), 10.0) == [] and node.next_deadline() == pytest.approx(10.3)
    node.handle(sent(2, 0, withheld=True), 10.1)
    assert node.handle(Wake(), 10.29) == []
    out = node.handle(Wake(), 10.3)
    assert [(m.tick, m.receiver, m.final) for m in of(out, protocol.Inbox)] == [(0, 2, False), (0, 3, False)]
    assert node.next_deadline() is None
    out = node.handle(Received(Source.TICK, protocol.encode(protocol.Tick(1))), 11.0)
    [delivery] = of(out, protocol.Delivery)
    assert delivery.tick == 0 and list(delivery.links) == [
        (1, 2, 1, "", 0), (1, 3, 1, "", 0), (2, 1, 0, "withheld", 0), (2, 3, 0, "withheld", 0),
        (3, 1, 0, "missing", 0), (3, 2, 0, "missing", 0)]
    assert node.dropped == 2 and node.forwarded == 2
    assert node.handle(sent(3, 0), 11.1) == [] and node.next_deadline() is None  # past: lost
    assert "after the deadline" in node.take_log()[-1].text


def test_a_stop_message_stops_the_relay() -> None:
    node = RelayNode(ROSTER, LossNetwork(0), False)
    node.handle(Received(Source.CONTROL, b"\xc1"), 0.0)
    assert "undecodable control" in node.take_log()[0].text
    node.handle(Received(Source.CONTROL, protocol.encode(protocol.Control("stop"))), 0.0)
    assert node.phase is RelayPhase.STOPPED
    assert [node.handle(sent(i, 0), 0.0) for i in ROSTER] == [[], [], []]
    node.handle(Shutdown(), 0.0)
    assert "stopped at tick 0" in node.take_log()[-1].text


def test_the_relay_core_imports_no_io_clock_or_threads() -> None:
    """Like the robot core (tests/test_sans_io.py): the decisions read no clock and do no I/O."""
    import ast
    from pathlib import Path

    import netem.node
    tree = ast.parse(Path(netem.node.__file__).read_text())
    names = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    names |= {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
    bad = {"zenoh", "time", "threading", "logging", "queue", "fleet.wire.bus", "socket", "os"}
    assert not {m for m in names if m in bad or m.split(".")[0] in bad}



def _period(k: int, s: float) -> Received:
    return Received(Source.TICK_PERIOD, protocol.encode(protocol.TickPeriod(k, s)), keys.TICK_PERIOD)


def _tick(k: int) -> Received:
    return Received(Source.TICK, protocol.encode(protocol.Tick(k)))


@pytest.mark.parametrize("period_first", [True, False], ids=["period-first", "tick-first"])
def test_realtime_the_late_deadline_follows_the_worlds_tick_period(period_first: bool) -> None:
    """The world's TickPeriod(k, s) (run/tick_s) sets the late-packet deadline from tick k on,
    whichever of it and Tick(k) comes first (two keys): a 0.3 s delay is on time on 1 s ticks and
    one tick late on 0.2 s ticks."""
    node = RelayNode(ROSTER, LossNetwork(1, LinkSpec(0.0, None, 0.3, 0.0, 0.0), deadline_s=1.0), True)
    assert node.subscriptions()[keys.TICK_PERIOD] is Source.TICK_PERIOD
    node.handle(_tick(0), 10.0)
    if period_first:
        node.handle(_period(1, 0.2), 10.4)  # announced for tick 1: tick 0 keeps its 1 s deadline
        assert node.net.deadline_s == 1.0
    node.handle(sent(1, 0), 10.5)
    out = node.handle(_tick(1), 11.0)
    if not period_first:
        assert node.net.deadline_s == 1.0
        node.handle(_period(1, 0.2), 11.01)  # tick 1 has begun: in force at once
    assert node.net.deadline_s == 0.2
    (d0,) = of(out, protocol.Delivery)
    assert [(r[2], r[3], r[4]) for r in d0.links if r[0] == 1] == [(1, "", 0), (1, "", 0)]
    node.handle(sent(1, 1), 11.05)
    (d1,) = of(node.handle(_tick(2), 11.2), protocol.Delivery)
    assert d1.tick == 1 and [(r[2], r[3], r[4]) for r in d1.links if r[0] == 1] == [(0, "late", 1)] * 2
    assert "late-packet deadline 0.2 s" in " ".join(line.text for line in node.take_log())


def test_a_packet_far_ahead_of_the_relays_tick_is_counted_and_moves_nothing() -> None:
    """A robot sends for the tick it acts in; packets for ticks far ahead are forged (or a bug)
    and would otherwise fill per-tick tables and push the sender's expected tick away."""
    node = RelayNode(ROSTER, LossNetwork(0), False)
    for k in range(50, 250):
        assert node.handle(sent(1, k), 0.0) == []
    assert node.bad.counts["tick out of window"] == 200 and node.expect[1] == 0
    node.handle(sent(1, 0), 0.0)
    node.handle(sent(2, 0), 0.0)
    out = node.handle(sent(3, 0), 0.0)
    assert [d.tick for d in of(out, protocol.Delivery)] == [0]  # tick 0 still closes as usual


def missed(k: int, reason: str = protocol.RELAY_GONE) -> Received:
    return Received(Source.MISSED, protocol.encode(protocol.Missed(k, ROSTER, reason)), keys.MISSED)


def test_a_delivery_the_world_lost_is_sent_again_and_only_the_last_one() -> None:
    """A router that died with Delivery(k) in flight: the world says Missed(k, RELAY_GONE) when the
    relay is back on the bus. A relay that did not restart holds tick k: the same inboxes and the
    same Delivery again (a restarted one has nothing and delivers tick k blind, as before)."""
    node = RelayNode(ROSTER, LossNetwork(3, LinkSpec(0.3, None, 0.0, 0.0, 0.0)), False)
    outs = {}
    for k in range(2):
        for i in ROSTER:
            out = node.handle(sent(i, k), 0.0)
        outs[k] = out
    again = node.handle(missed(1), 0.0)
    same = lambda out: [(key, protocol.decode(b)) for key, b in out if key != keys.NETEM_STATE]
    assert same(again) == same(outs[1]) and again[-1][0] == keys.DELIVERY
    assert node.handle(missed(0), 0.0) == []              # an older tick: nothing held
    assert node.handle(missed(1, "lost"), 0.0) == []       # only on the world's word that the
    assert node.handle(missed(1, "withheld"), 0.0) == []   # relay was gone, no other excuse
    assert node.tick == 2                                  # and nothing moved on
