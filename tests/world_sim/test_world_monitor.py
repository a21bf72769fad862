"""The world process's safety monitor, driven in memory through a fake bus (no processes).

The monitor judges every translation with :class:`fleet.safety.ledger.Ledger`, rebuilt from the robots'
packets and the relay's ``Delivery`` rows (a late copy arrives at tick ``k + 1 + late``), never
from what the robot reports; it takes a delivery in only once the packets it forwards are known.
"""
from __future__ import annotations

import pytest

from fleet.wire import keys, protocol
from fleet.wire.bus import StopFlag
from fleet.mission.scenario import load_scenario
from robot_agent.abstraction import Input
from robot_agent.packet import Packet, encode_packet
from world_sim.model import make_world
from world_sim.process import WorldProcess

from fakes import FakeBus

SC = load_scenario("paper-n3")  # starts 1: (8, 2) facing west, 2: (1, 6), 3: (9, 5)
START = {r.robot_id: (r.start, r.heading) for r in SC.robots}
ENTER = (7, 2)  # robot 1's cell after a forward move from its start


@pytest.fixture
def world():
    w = make_world("kinematic", SC.grid, START, SC.r_d, SC.e)
    yield lambda rule: WorldProcess(FakeBus(), SC, "beta", w, "kinematic", 0, False, 1.0, 100, (),
                                    StopFlag(), 1.0, 1.0, rule)
    w.close()


def feed(wp: WorldProcess, kind: str, data) -> None:
    wp.q.put((kind, data))
    assert wp._pump(0)


def packet(i: int, k: int, cell=None, next_cell=None) -> Packet:
    c = START[i][0] if cell is None else cell
    return Packet(i, k, k + 1, c, START[i][1], c if next_cell is None else next_cell)


def send_packet(wp: WorldProcess, p: Packet) -> None:
    feed(wp, "packet", (str(p.sender), encode_packet(p)))


def delivery(wp: WorldProcess, k: int, rows) -> None:
    feed(wp, "delivery", protocol.encode(protocol.Delivery(k, tuple(rows))))


def decide(wp: WorldProcess, k: int, inputs: dict[int, Input], announce: dict[int, tuple]) -> None:
    for i in SC.roster:
        cell, h = wp.states[i]
        u = inputs.get(i, Input.STAY)
        feed(wp, "decision", protocol.encode(protocol.Decision(
            k, i, cell, h, int(u), int(u), False, False, "", "", announce.get(i, cell), (), (), ())))
        feed(wp, "cmd", protocol.encode(protocol.Command(k, i, int(u))))


def test_a_delivery_waits_for_the_packets_it_forwards_and_schedules_late_copies(world) -> None:
    wp = world("reach")
    p1, p2 = packet(1, 0), packet(2, 0)
    delivery(wp, 0, [(1, 2, 1, "", 0), (1, 3, 1, "late", 2), (2, 1, 0, "loss", 0), (2, 3, 2, "", 0),
                     (3, 1, 0, "withheld", 0), (3, 2, 0, "withheld", 0)])
    assert 0 not in wp.delivered  # robot 1's and 2's packets are not known yet
    send_packet(wp, p1)
    assert 0 not in wp.delivered
    send_packet(wp, p2)
    assert 0 in wp.delivered
    assert wp.arrivals == {1: {2: [p1], 3: [p2, p2]}, 3: {3: [p1]}}
    res = wp.result
    assert (res.packets_sent, res.packets_dropped, res.packets_late, wp.withheld) == (4, 1, 1, 2)
    assert wp._missing(1) != "tick 0: the relay's delivery"


@pytest.mark.parametrize("rule, rows, violation", [
    ("strict", (), "translation with an incomplete inbox"),
    ("reach", (), None),  # only the start cells known, one tick old: (7, 2) is out of reach
    ("reach", ((3, 1, 1, "", 0),), "entered a cell in another robot's reach set"),
    ("reach", ((3, 1, 1, "late", 1),), None),  # robot 1 gets it only at tick 2
], ids=["strict-lost", "reach-lost", "reach-in-reach-set", "reach-late"])
def test_the_monitor_judges_a_translation_by_the_ledger(world, rule, rows, violation) -> None:
    """Robot 1 moves into (7, 2) at tick 1 whatever it knew; robot 3's packet of tick 0 (if
    delivered to robot 1 in time) announces (7, 2) as its next cell."""
    wp = world(rule)
    decide(wp, 0, {}, {1: ENTER})
    wp._execute(0)
    assert wp.result.violations == []
    p3 = packet(3, 0, cell=(8, 3), next_cell=ENTER)
    for p in (packet(1, 0, next_cell=ENTER), packet(2, 0), p3):
        send_packet(wp, p)
    fates = {(i, j): (0, "loss", 0) for i in SC.roster for j in SC.roster if i != j}
    fates.update({(i, j): fate for i, j, *fate in rows})
    delivery(wp, 0, [(i, j, *f) for (i, j), f in fates.items()])
    assert 0 in wp.delivered
    decide(wp, 1, {1: Input.FWD}, {})
    wp._execute(1)
    assert wp.states[1][0] == ENTER
    kinds = [v.kind for v in wp.result.violations]
    assert kinds == ([] if violation is None else [violation])
    events = [m for k, m in wp.bus.puts if k == keys.EVENT]
    assert len(events) == len(kinds)
