"""No node core dies of a message: every wrong-typed message on every key it subscribes to is
counted per reason, and logged at most once per reason and second.

Before the decoder was typed, 19 (node, key, message) combinations raised a TypeError (for
example ``{"v": 1, "type": "Tick", "tick": "x"}`` on the tick key killed the relay and every
robot), and a flood wrote one log line per message.  Each core is fed, on each subscription:
garbage, an oversized payload, every message type with its first field of the wrong type, and
every well-formed message of another type, 30 times each at the same ``now``.
"""
from __future__ import annotations

from dataclasses import fields
from typing import Any

import msgpack
import pytest

from fleet.mission.configs import robot_configs
from fleet.mission.scenario import load_scenario
from fleet.wire import protocol
from fleet.wire.sansio import RateLimiter, Received, Rejections, WARNING
from netem.loss import LossNetwork
from netem.node import RelayNode
from recordings import node as recorder
from robot_agent.node import RobotNode
from world_sim.model import make_world
from world_sim.node import WorldClock, WorldNode

SC = load_scenario("paper-n3")
REPEAT = 30
GOOD = [protocol.Tick(0), protocol.Poses(0, ((1, 0.0, 0.0, 0.0, 1, 1, 0),)), protocol.Command(0, 1, 0),
        protocol.Control("go"), protocol.Summary({}), protocol.Delivery(0, ()), protocol.Digest(0, 1, 5),
        protocol.Inbox(0, 1, (), True), protocol.Withheld(0, 1), protocol.Event(0, "x", ())]


def wrong_typed() -> list[bytes]:
    """Every message type with its first field a string (or, for a string field, a number)."""
    out = []
    for name, cls in sorted(protocol.MESSAGES.items()):
        first = fields(cls)[0]
        out.append(msgpack.packb({"v": 1, "type": name, first.name: 7 if first.type == "str" else "x"}))
    return out


BAD = [b"", b"\xc1", b"\x00" * 10, msgpack.packb([1, 2]), msgpack.packb({"v": 1, "type": "Tick", "tick": "x"}),
       msgpack.packb({"v": 1, "type": "Nope"}), b"\x91" * (protocol.MAX_MESSAGE_BYTES + 1), *wrong_typed()]


def nodes() -> dict[str, Any]:
    world = make_world("kinematic", SC.grid, {r.robot_id: (r.start, r.heading) for r in SC.robots},
                       SC.r_d, SC.e)
    return {
        "robot": RobotNode(robot_configs(SC, "alpha", "reach")[1], (SC.robots[0].start, SC.robots[0].heading),
                           0, False),
        "relay": RelayNode(SC.roster, LossNetwork(0), True),
        "world": WorldNode(SC, "alpha", world, "kinematic", 0, WorldClock(stall_timeout=None)),
    }


def feed(name: str, node: Any, payloads: list[bytes], now: float) -> int:
    """Every payload REPEAT times on every subscription; returns the number of events handed in."""
    n = 0
    for key, source in node.subscriptions().items():
        concrete = key.replace("*", "2")
        for payload in payloads:
            for _ in range(REPEAT):
                node.handle(Received(source, payload, concrete), now)
                n += 1
    return n


@pytest.mark.parametrize("name", ["robot", "relay", "world"])
def test_no_bad_message_kills_a_node_and_each_is_counted(name: str) -> None:
    node = nodes()[name]
    feed(name, node, BAD, now=1.0)
    counts = node.bad.counts
    undecodable = sum(n for why, n in counts.items() if why.startswith(("undecodable", "malformed")))
    assert undecodable >= REPEAT * len(BAD), counts  # at least once on every key, every time
    lines = node.take_log()
    per_reason = len(counts)
    assert len(lines) <= per_reason + 2, [t for _, t in lines]  # one per reason (+ start/stop)


@pytest.mark.parametrize("name", ["robot", "relay", "world"])
def test_a_message_of_the_wrong_type_on_a_key_is_counted(name: str) -> None:
    node = nodes()[name]
    feed(name, node, [protocol.encode(m) for m in GOOD], now=1.0)
    assert node.bad.total > 0
    assert len(node.take_log()) <= len(node.bad.counts) + 3 * len(GOOD)  # not once per message


def test_the_recorder_writes_bad_samples_and_counts_the_malformed_ticks() -> None:
    node = recorder.RecorderNode("asf/t")
    written = 0
    for payload in BAD:
        for key in ("asf/t/world/tick", "asf/t/fleet/control", "asf/t/robot/2/packet"):
            for _ in range(REPEAT):
                written += sum(isinstance(e, recorder.Write) for e in
                               node.handle(recorder.Received(key, payload, 1), 1.0))
    assert written == len(BAD) * 3 * REPEAT  # a recording of a faulty run keeps everything
    assert node.bad.counts == {"malformed tick": len(BAD) * REPEAT}
    assert len(node.take_log()) == 1


def test_suppressed_lines_are_counted_on_the_next_line() -> None:
    lim = RateLimiter("relay", 1.0)
    assert lim.line("bad", WARNING, "relay: bad packet", 10.0).text == "relay: bad packet"
    assert [lim.line("bad", WARNING, "relay: bad packet", 10.0 + i / 100) for i in range(1, 38)] == [None] * 37
    assert lim.line("other", WARNING, "relay: other", 10.5) is not None  # kinds are apart
    line = lim.line("bad", WARNING, "relay: bad packet", 11.0)
    assert line.text == "relay: bad packet (37 more in the last 1.0 s)"
    assert lim.due(11.5) == [] and lim.due(99.0) == []  # nothing held back


def test_held_back_lines_are_reported_after_a_period_or_at_the_end() -> None:
    lines: list[tuple[int, str]] = []
    bad = Rejections("world", lambda level, text: lines.append((level, text)))
    for i in range(5):
        bad.reject("malformed packet", f"malformed packet {i}", 0.0)
    assert bad.counts == {"malformed packet": 5} and bad.total == 5 and len(lines) == 1
    bad.flush(0.5)
    assert len(lines) == 1  # the period is not over
    bad.flush(1.0)
    assert lines[-1] == (WARNING, "world: 4 more malformed packet in the last 1.0 s")
    bad.reject("malformed packet", "again", 1.2)
    bad.flush(1.3, force=True)
    assert lines[-1] == (WARNING, "world: 1 more malformed packet in the last 0.3 s")


@pytest.mark.parametrize("rid", ["²", "0002", "9" * 5000])
def test_a_sealed_message_on_a_key_with_a_crafted_robot_id_is_counted_not_raised(rid: str) -> None:
    """An envelope passes the run-id check before its key is looked at, and the run id travels in
    clear: anyone who copied it could put on ``robot/²/cmd``, where ``int('²')`` raises.  The
    world's gate must count it as from a sender who may not put there, and live on."""
    import secrets

    from fleet.wire.auth import Sealer, make_keyrings
    rings = make_keyrings("hmac", ["world", "relay", "supervisor", "recorder", "cli",
                                   *(f"robot-{r.robot_id}" for r in SC.robots)], secrets.token_bytes)
    world = make_world("kinematic", SC.grid, {r.robot_id: (r.start, r.heading) for r in SC.robots},
                       SC.r_d, SC.e)
    node = WorldNode(SC, "alpha", world, "kinematic", 0, WorldClock(stall_timeout=None), keyring=rings["world"])
    key = f"robot/{rid}/cmd"
    sealed = Sealer(rings["robot-1"]).seal(key, protocol.encode(protocol.Command(0, 1, 0)), 0)
    source = node.subscriptions()["robot/*/cmd"]
    for _ in range(REPEAT):
        node.handle(Received(source, sealed, key), 1.0)
    tally = node.guard.gate.tally()
    assert sum(tally.values()) == REPEAT and set(tally) <= {"wrong-sender", "unknown-sender"}, tally
