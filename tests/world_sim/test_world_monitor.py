"""The world's safety monitor, driven in memory through the sans-IO core (no processes, no bus).

The monitor judges every translation with :class:`fleet.safety.ledger.Ledger`, rebuilt from the robots'
packets and the relay's ``Delivery`` rows (a late copy arrives at tick ``k + 1 + late``), never
from what the robot reports; it takes a delivery in only once the packets it forwards are known.
"""
from __future__ import annotations

import pytest

from fleet.wire import keys, protocol
from robot_agent.abstraction import Input
from world_sim.node import WorldPhase

ENTER = (7, 2)  # paper-n3: robot 1's cell after a forward move from its start (8, 2) facing west


def test_a_delivery_waits_for_the_packets_it_forwards_and_schedules_late_copies(world_node) -> None:
    h = world_node("paper-n3", completeness="reach")
    node = h.node
    p1, p2 = h.packet(1, 0), h.packet(2, 0)
    h.delivery(0, [(1, 2, 1, "", 0), (1, 3, 1, "late", 2), (2, 1, 0, "loss", 0), (2, 3, 2, "", 0),
                   (3, 1, 0, "withheld", 0), (3, 2, 0, "withheld", 0)])
    assert 0 not in node.delivered  # robot 1's and 2's packets are not known yet
    h.send_packet(p1)
    assert 0 not in node.delivered
    h.send_packet(p2)
    assert 0 in node.delivered
    assert node.arrivals == {1: {2: [p1], 3: [p2, p2]}, 3: {3: [p1]}}
    res = node.result
    assert (res.packets_sent, res.packets_dropped, res.packets_late, node.withheld) == (4, 1, 1, 2)
    assert node.missing(1) != "tick 0: the relay's delivery"
    assert node.phase is WorldPhase.WAITING_FOR_COMPONENTS and h.puts == []


@pytest.mark.parametrize("rule, rows, violation", [
    ("strict", (), "translation with an incomplete inbox"),
    ("reach", (), None),  # only the start cells known, one tick old: (7, 2) is out of reach
    ("reach", ((3, 1, 1, "", 0),), "entered a cell in another robot's reach set"),
    ("reach", ((3, 1, 1, "late", 1),), None),  # robot 1 gets it only at tick 2
], ids=["strict-lost", "reach-lost", "reach-in-reach-set", "reach-late"])
def test_the_monitor_judges_a_translation_by_the_ledger(world_node, rule, rows, violation) -> None:
    """Robot 1 moves into (7, 2) at tick 1 whatever it knew; robot 3's packet of tick 0 (if
    delivered to robot 1 in time) announces (7, 2) as its next cell."""
    h = world_node("paper-n3", completeness=rule)
    h.go_live()
    h.decide(0, {}, {1: ENTER})
    assert h.node.k == 1 and h.node.result.violations == []
    p3 = h.packet(3, 0, cell=(8, 3), next_cell=ENTER)
    for p in (h.packet(1, 0, next_cell=ENTER), h.packet(2, 0), p3):
        h.send_packet(p)
    fates = {(i, j): (0, "loss", 0) for i in h.sc.roster for j in h.sc.roster if i != j}
    fates.update({(i, j): fate for i, j, *fate in rows})
    started = h.delivery(0, [(i, j, *f) for (i, j), f in fates.items()])
    assert 0 in h.node.delivered
    assert [m.tick for m in h.of(protocol.Tick, started)] == [1]
    out = h.decide(1, {1: Input.FWD}, {})
    assert h.node.states[1][0] == ENTER
    kinds = [v.kind for v in h.node.result.violations]
    assert kinds == ([] if violation is None else [violation])
    events = [m for k, m in out if k == keys.EVENT]
    assert [e.kind for e in events] == kinds
