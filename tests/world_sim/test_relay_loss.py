"""A relay that vanishes between its ``Inbox`` messages and its ``Delivery``: the world's monitor
treats what it may have delivered as unknown knowledge (fleet.safety.unknown), node level.

- a tick the relay never closed, then closed blind by its successor (every packet ``lost``), is
  unknown: a translation judged by it is counted ``not_checkable``, never a violation, while the
  same move after a relay that stayed and reported the packets lost is one (strict and reach);
- the late copies a vanished relay had promised for later inboxes are not assumed to arrive, and
  the knowledge they would have given is unknown until the ledger holds a newer packet;
- the property behind it: for every robot pair the monitor still judges, its rebuilt memory is
  the one the robot really has, whichever of the unrecorded copies reached it.
"""
from __future__ import annotations

import pytest
from hypothesis import given, settings, strategies as st

from fleet.safety.ledger import Ledger
from fleet.safety.unknown import UnknownKnowledge
from fleet.wire import keys, protocol
from robot_agent.abstraction import Input
from robot_agent.grid import GridMap
from robot_agent.packet import Packet
from world_sim.node import Alive

ENTER = (7, 2)   # paper-n3: robot 1 (at (8, 2), facing west) enters it with one forward move
NEAR = (7, 1)    # a free cell next to ENTER: robot 3's packets claim it (only their contents count)
EVERY = [(i, j) for i in (1, 2, 3) for j in (1, 2, 3) if i != j]


def first_two_ticks(h) -> None:
    """Tick 0 (all stay, every packet delivered), then tick 1 with robot 1 announcing ENTER."""
    h.go_live()
    h.decide(0)
    for p in (h.packet(1, 0), h.packet(2, 0), h.packet(3, 0, cell=NEAR)):
        h.send_packet(p)
    h.delivery(0, [(i, j, 1, "", 0) for i, j in EVERY])
    h.decide(1, {}, {1: ENTER})
    for p in (h.packet(1, 1, next_cell=ENTER), h.packet(2, 1), h.packet(3, 1, cell=NEAR)):
        h.send_packet(p)


def robot_1_aims_at_enter_without_news_of_3(h, k: int) -> None:
    """Tick k's packets (robot 1 announces ENTER, robot 3 claims NEAR) and their delivery, with
    robot 3's copy to robot 1 lost: at tick k+1 robot 1 knows nothing new of robot 3."""
    for p in (h.packet(1, k, next_cell=ENTER), h.packet(2, k), h.packet(3, k, cell=NEAR)):
        h.send_packet(p)
    h.delivery(k, [(i, j, 0 if (i, j) == (3, 1) else 1, "loss" if (i, j) == (3, 1) else "", 0)
                   for i, j in EVERY])


@pytest.mark.parametrize("rule, kind", [("reach", "entered a cell in another robot's reach set"),
                                        ("strict", "translation with an incomplete inbox")])
@pytest.mark.parametrize("relay_died", [False, True], ids=["relay-stayed", "relay-died"])
def test_a_tick_closed_blind_is_unknown_not_a_violation(world_node, rule, kind, relay_died) -> None:
    """Robot 1 enters ENTER at tick 2.  Tick 1's packets (robot 3's says it is in NEAR, one move
    from ENTER, and stays) reached robot 1 or not: a relay that stayed says lost, and then the
    move is a violation (robot 3's reach set of age 1, or a missing packet under strict); a relay
    that died before its delivery may have handed them over: the move is not checkable."""
    h = world_node("paper-n3", completeness=rule, comeback_s=5.0)
    node = h.node
    first_two_ticks(h)
    if relay_died:
        h.send(Alive("relay", False), at=1.0)
        back = h.send(Alive("relay", True), at=2.0)
        assert [(m.tick, m.robots, m.reason) for m in h.of(protocol.Missed, back)] == [(1, (1, 2, 3), protocol.RELAY_GONE)]
        assert [m.tick for m in h.of(protocol.Tick, back)] == [1]  # the successor resyncs on it
    started = h.delivery(1, [(i, j, 0, "lost" if relay_died else "loss", 0) for i, j in EVERY])
    assert [m.tick for m in h.of(protocol.Tick, started)] == [2]
    out = h.decide(2, {1: Input.FWD})
    assert node.states[1][0] == ENTER
    kinds = [v.kind for v in node.result.violations]
    assert kinds == ([] if relay_died else [kind])
    assert [m.kind for k, m in out if k == keys.EVENT] == kinds
    assert node.unknown.ticks == ([1] if relay_died else [])
    assert node.unknown.not_checkable == (1 if relay_died else 0)
    h.decide(3)  # nobody moves: nothing more is judged without knowledge
    assert node.unknown.not_checkable == (1 if relay_died else 0)


def test_strict_judges_in_full_again_one_tick_after_the_blind_one(world_node) -> None:
    """Under strict only tick k-1's copies count: after the blind tick 1, tick 3 is judged by
    tick 2's recorded fates, and a move on a lost packet is a violation again."""
    h = world_node("paper-n3", completeness="strict", comeback_s=5.0)
    first_two_ticks(h)
    h.send(Alive("relay", False), at=1.0)
    h.send(Alive("relay", True), at=2.0)
    h.delivery(1, [(i, j, 0, "lost", 0) for i, j in EVERY])
    h.decide(2, {}, {1: ENTER})
    robot_1_aims_at_enter_without_news_of_3(h, 2)
    h.decide(3, {1: Input.FWD})
    assert [v.kind for v in h.node.result.violations] == ["translation with an incomplete inbox"]
    assert h.node.unknown.skip(3, 1) == frozenset() and h.node.unknown.not_checkable == 0


def test_late_copies_a_vanished_relay_promised_are_not_assumed(world_node) -> None:
    """Delivery(0) promises robot 1 a late copy of robot 3's packet in its inbox of tick 2; the
    relay vanishes during tick 1 (after Delivery(0), so tick 0's inbox went out): the ledger
    drops the promise, and robot 1's knowledge of 3 is unknown until a newer packet is recorded."""
    h = world_node("paper-n3", completeness="reach", comeback_s=5.0)
    node = h.node
    h.go_live()
    h.decide(0)
    for p in (h.packet(1, 0), h.packet(2, 0), h.packet(3, 0, cell=NEAR)):
        h.send_packet(p)
    h.delivery(0, [(i, j, 1, "late", 1) if (i, j) == (3, 1) else (i, j, 1, "", 0) for i, j in EVERY])
    assert 1 in node.arrivals[2]  # promised: robot 3's packet of tick 0, in robot 1's inbox of tick 2
    h.send(Alive("relay", False), at=1.0)
    back = h.send(Alive("relay", True), at=2.0)
    assert h.of(protocol.Missed, back) == [] and node.unknown.ticks == []  # tick 0 was delivered
    assert 2 not in node.arrivals and node.unknown.unsure == {1: {3: 0}}
    h.decide(1, {}, {1: ENTER})
    robot_1_aims_at_enter_without_news_of_3(h, 1)
    h.decide(2, {1: Input.FWD})
    assert node.ledger.mem[1][3].tick == -1  # the start's virtual packet: the promise is not counted
    assert node.result.violations == [] and node.unknown.not_checkable == 1
    for p in (h.packet(1, 2, cell=ENTER), h.packet(2, 2), h.packet(3, 2, cell=NEAR)):
        h.send_packet(p)
    h.delivery(2, [(i, j, 1, "", 0) for i, j in EVERY])
    h.decide(3)
    assert node.ledger.mem[1][3].tick == 2 and node.unknown.unsure == {}  # known again


# --- the property: whatever the unrecorded copies did, what is still judged is exact -------

GRID = GridMap.from_rows(["......"] * 4)
ROSTER = (1, 2, 3)
STARTS = {1: (0, 0), 2: (5, 3), 3: (2, 2)}
FREE = [(x, y) for x in range(6) for y in range(4)]
cells = st.sampled_from(FREE)
fates = st.tuples(st.integers(0, 2), st.integers(0, 2))  # (copies, late)


@settings(max_examples=150, deadline=None)
@given(ticks=st.integers(3, 7), data=st.data(), rule=st.sampled_from(["reach", "strict"]))
def test_every_pair_still_judged_has_the_robots_real_memory(ticks: int, data, rule: str) -> None:
    """Ticks 0..ticks-1 with random packets and per-link fates; the relay vanishes before its
    delivery of tick u.  The robots' real ledger gets every copy that really arrived (for tick u
    and the promised late copies: an arbitrary subset); the monitor's gets what a recorded
    delivery vouches for, as the world feeds it.  Wherever the monitor still judges robot i's
    knowledge (every robot it does not leave out), both give every move the same verdict."""
    u = data.draw(st.integers(0, ticks - 2), label="blind tick")
    real = Ledger(GRID, ROSTER, STARTS, rule, True)
    seen = Ledger(GRID, ROSTER, STARTS, rule, True)
    unknown = UnknownKnowledge(ROSTER, rule)
    due_real: dict[int, dict[int, list[Packet]]] = {}
    due_seen: dict[int, dict[int, list[Packet]]] = {}
    for k in range(ticks):
        for led, due in ((real, due_real), (seen, due_seen)):
            led.begin(k, due.pop(k, {}), {})
        unknown.settle(seen.mem, ())
        for i in ROSTER:
            keep = unknown.skip(k, i)
            for c in FREE:  # the verdict on every move the monitor still judges is the exact one
                assert seen.why_not(i, c, keep) == real.why_not(i, c, keep), (k, i, c, keep)
            if rule == "reach":  # and so is the memory of every robot it does not leave out
                assert all(seen.mem[i][j] == real.mem[i][j] for j in ROSTER if j != i and j not in keep)
        if k == u:  # the relay dies: promised copies after Inbox(u-1) and tick u's are unrecorded
            for at in [t for t in due_seen if t > u]:
                for j, ps in due_seen.pop(at).items():
                    for p in ps:
                        unknown.copies_unknown(j, p.sender, p.tick)
            unknown.tick_unknown(u)
            for at in [t for t in due_real if t > u]:  # what the dead relay really handed over
                due_real[at] = {j: [p for p in ps if data.draw(st.booleans())] for j, ps in due_real[at].items()}
        for s in ROSTER:
            c = data.draw(cells)
            p = Packet(s, k, k + 1, c, 0, data.draw(st.one_of(st.just(c), cells)))
            for r in ROSTER:
                if r == s:
                    continue
                copies, late = data.draw(fates)
                late = late if rule == "reach" else 0
                if k == u:
                    arrived = data.draw(st.integers(0, 2))  # whatever the dead relay did
                    due_real.setdefault(k + 1, {}).setdefault(r, []).extend([p] * arrived)
                    continue
                for due in (due_real, due_seen):
                    due.setdefault(k + 1 + late, {}).setdefault(r, []).extend([p] * copies)
