"""The robot node's sans-IO core in memory: events in, messages out, no process, no Zenoh.

Its decisions and packets must be those of the pure :func:`robot_agent.step.step` on the same
inputs under either completeness rule; bad packets are rejected, counted and summarised at most
once a second of the ``now`` it is given; a packet is withheld when the world reports a pose other
than the predicted one; lock-step waits for the final inbox, realtime joins the current tick;
shield alpha sends a digest on a final inbox; a stop message stops it.
"""
from __future__ import annotations

import pytest

from fleet.mission.configs import robot_configs
from fleet.mission.scenario import load_scenario
from fleet.wire import keys, protocol
from fleet.wire.records import decision_message
from robot_agent.grid import heading_angle
from robot_agent.memory import TickNews
from robot_agent.node import (Out, Received, RobotNode, RobotPhase, Shutdown, Source, decode_items,
                              state_digest)
from robot_agent.packet import Packet, decode_packet, encode_packet
from robot_agent.rng import tick_rng
from robot_agent.step import RobotState, step

SC = load_scenario("paper-n3")
START = {r.robot_id: (r.start, r.heading) for r in SC.robots}


def node(rule: str = "reach", shield: str = "beta", realtime: bool = False) -> RobotNode:
    return RobotNode(robot_configs(SC, shield, rule)[1], START[1], 0, realtime)


def poses(k: int, states: dict) -> Received:
    rows = []
    for i, (cell, h) in states.items():
        x, y = SC.grid.centre(cell)
        rows.append((i, x, y, heading_angle(h), cell[0], cell[1], h))
    return Received(Source.POSES, protocol.encode(protocol.Poses(k, tuple(rows))))


def tick(k: int, **kw) -> Received:
    return Received(Source.TICK, protocol.encode(protocol.Tick(k, **kw)))


def inbox(k: int, items=(), final: bool = True) -> Received:
    return Received(Source.INBOX, protocol.encode(protocol.Inbox(k, 1, tuple(items), final)))


def decoded(out: list[Out]) -> list[tuple[str, object]]:
    return [(k, decode_packet(b) if k.endswith("/packet") else protocol.decode(b)) for k, b in out]


@pytest.mark.parametrize("rule", ["strict", "reach"])
def test_the_node_runs_the_pure_step_and_survives_bad_packets(rule: str) -> None:
    n, cfg, states = node(rule), robot_configs(SC, "beta", rule)[1], dict(START)
    st = RobotState.initial(*states[1])
    assert n.handle(poses(0, states), 0.0) == []
    out = decoded(n.handle(tick(0), 0.0))
    res = step(cfg, st, [], st.state, tick_rng(0, 1, 0))
    assert out == [("robot/1/decision", decision_message(0, 1, st.state, res, [])),
                   ("robot/1/cmd", protocol.Command(0, 1, int(res.applied)))]
    assert n.phase is RobotPhase.STEPPED_AWAITING_MOTION

    states[1] = res.state.state  # the world carried out the motion: the packet goes out
    assert decoded(n.handle(poses(1, states), 0.1)) == [("robot/1/packet", res.packet)]
    assert n.phase is RobotPhase.WAITING_FOR_TICK

    p2 = Packet(2, 0, 1, states[2][0], states[2][1], states[2][0])
    p3 = Packet(3, 0, 1, states[3][0], states[3][1], states[3][0])
    stale = Packet(2, 5, 6, states[2][0], states[2][1], states[2][0])
    unknown = Packet(9, 0, 1, (1, 1), 0, (1, 1))
    items = [encode_packet(p) for p in (p2, p3, p3, stale, unknown)] + [b"\x93garbage"]
    assert n.handle(inbox(0, items), 0.2) == []
    c2 = states[2][0]
    out = decoded(n.handle(tick(1, rejoined=((2, 1, c2[0], c2[1]),)), 0.3))
    given, packets = decode_items(items)
    res1 = step(cfg, res.state, given, res.state.state, tick_rng(0, 1, 1), TickNews((), ((2, 1, c2),)))
    assert out[0] == ("robot/1/decision", decision_message(1, 1, res.state.state, res1, packets))
    d1 = out[0][1]
    if rule == "strict":
        assert d1.inbox == (2,) and d1.dropout and d1.rejected == 4 == n.rejected
    else:
        assert d1.inbox == (2, 3) and d1.rejected == 3 == n.rejected
        assert dict(res1.state.memory)[2].seq == -1  # the rejoin's virtual packet replaced p2
    [summary] = [t for _, t in n.take_log() if "packets rejected (" in t]
    assert "malformed" in summary and "unknown sender" in summary

    cell, h = res1.state.state  # a pose other than the predicted one: withheld
    states[1] = (cell, (h + 1) % 4)
    [(key, w)] = decoded(n.handle(poses(2, states), 0.4))
    assert key == "robot/1/withheld" and w.tick == 1 and n.withheld == 1
    assert any("packet withheld" in t for _, t in n.take_log())


def test_lockstep_waits_for_the_final_inbox_of_the_tick_before() -> None:
    n, states = node(), dict(START)
    n.handle(poses(0, states), 0.0)
    n.handle(tick(0), 0.0)
    res = n.awaiting[1]
    states[1] = res.state.state
    n.handle(poses(1, states), 0.0)
    assert n.handle(tick(1), 0.0) == []  # no final inbox of tick 0 yet
    assert n.handle(inbox(0, final=False), 0.0) == []  # a non-final one is not enough
    assert n.phase is RobotPhase.WAITING_FOR_TICK
    out = n.handle(inbox(0), 0.0)
    assert [k for k, _ in out] == ["robot/1/decision", "robot/1/cmd"]
    assert protocol.decode(out[0][1]).tick == 1


def test_a_final_inbox_sent_again_is_dropped_before_and_after_its_step() -> None:
    """The relay re-sends a delivery the world lost with a dead router: the robot may have had it.
    Its packets are taken in once and, under alpha, its digest is not sent a second time."""
    n, states = node(shield="alpha"), dict(START)
    n.handle(poses(0, states), 0.0)
    n.handle(tick(0), 0.0)
    states[1] = n.awaiting[1].state.state
    n.handle(poses(1, states), 0.0)
    items = [encode_packet(Packet(2, 0, 1, START[2][0], START[2][1], START[2][0]))]
    assert [k for k, _ in n.handle(inbox(0, items), 0.0)] == ["robot/1/digest"]
    assert n.handle(inbox(0, items), 0.0) == [] and n.duplicate_inboxes == 1  # before tick 1
    out = decoded(n.handle(tick(1), 0.0))
    assert out[0][1].inbox == (2,)                          # the one copy, not two
    assert n.handle(inbox(0, items), 0.0) == [] and n.duplicate_inboxes == 2  # after it
    assert n.pending == []


def test_realtime_joins_the_current_tick_with_the_newest_pose() -> None:
    n, states = node(realtime=True), dict(START)
    n.handle(poses(0, states), 0.0)
    out = n.handle(tick(3), 0.0)  # fell behind: steps tick 3 with the pose of tick 0
    d = protocol.decode(out[0][1])
    assert d.tick == 3 and (d.cell, d.heading) == START[1]
    assert n.awaiting[0] == 3 and n.phase is RobotPhase.STEPPED_AWAITING_MOTION


def test_shield_alpha_sends_a_digest_on_each_final_inbox_in_lockstep_only() -> None:
    n = node(shield="alpha")
    assert "robot/1/digest" in n.publications()
    items = [encode_packet(Packet(2, 0, 1, START[2][0], START[2][1], START[2][0]))]
    [(key, payload)] = n.handle(inbox(0, items), 0.0)
    assert key == "robot/1/digest"
    assert protocol.decode(payload) == protocol.Digest(1, 1, state_digest(n.state, items, 1))
    assert node(shield="alpha", realtime=True).handle(inbox(0, items), 0.0) == []
    assert "robot/1/digest" not in node().publications()


def test_rejections_are_summarised_at_most_once_a_second_of_now() -> None:
    n = node("strict")
    garbage = [b"\x93garbage"]
    n.handle(poses(0, START), 0.0)
    n.handle(tick(0), 0.0)
    for k, now in ((1, 10.0), (2, 10.5), (3, 11.2)):
        n.handle(poses(k, {**START, 1: n.awaiting[1].state.state}), now)
        n.handle(inbox(k - 1, garbage), now)
        n.handle(tick(k), now)
    lines = [t for _, t in n.take_log() if "packets rejected (" in t]
    assert len(lines) == 2 and lines[1].endswith("; 3 in all")  # 10.0 and 11.2; 10.5 folded in
    n.handle(poses(4, {**START, 1: n.awaiting[1].state.state}), 11.3)
    n.handle(inbox(3, garbage), 11.3)
    n.handle(tick(4), 11.3)
    assert not [t for _, t in n.take_log() if "packets rejected (" in t]
    n.handle(Shutdown(), 11.4)  # the end flushes what is left, then says it stopped
    log = [t for _, t in n.take_log()]
    assert "packets rejected (malformed 1); 4 in all" in log[0] and "stopped at tick" in log[1]


def test_a_stop_message_stops_the_node_and_bad_messages_are_survived() -> None:
    n = node()
    assert n.handle(Received(Source.TICK, b"\xc1not msgpack"), 0.0) == []
    assert n.handle(Received(Source.POSES, protocol.encode(protocol.Poses(0, ()))), 0.0) == []
    levels = [lv for lv, _ in n.take_log()]
    assert levels == [30, 40]  # undecodable: a warning; no pose for me: an error
    n.handle(Received(Source.CONTROL, protocol.encode(protocol.Control("stop"))), 0.0)
    assert n.phase is RobotPhase.STOPPED
    n.handle(poses(0, START), 0.0)
    assert n.handle(tick(0), 0.0) == []


def test_subscriptions_cover_the_keys_a_robot_listens_to() -> None:
    subs = node().subscriptions()
    assert subs == {keys.POSES: Source.POSES, "robot/1/delivered": Source.INBOX,
                    keys.CONTROL: Source.CONTROL, keys.TICK: Source.TICK}
