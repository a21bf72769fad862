"""One robot process alone (``python -m robot_agent``) with the test playing the world and relay.

The process is the Zenoh driver of :class:`robot_agent.node.RobotNode` (whose decisions are
tested in memory in test_node.py): what it publishes must be what the node returns for the same
messages and what the pure :func:`robot_agent.step.step` decides, under either completeness rule;
bad packets are survived and summarised in the log (one line, not one per packet); a packet is
withheld when the world reports a pose other than the predicted one; SIGTERM ends it cleanly
(exit 0, liveliness token gone).
"""
from __future__ import annotations

import signal
import subprocess
import sys

import pytest

from fleet.wire import keys, protocol
from fleet.mission.scenario import load_scenario
from fleet.wire.records import decision_message
from fleet.mission.configs import robot_configs
from tap import Tap, fleet_argv, new_prefix, processes_mentioning
from fleet.wire.zconfig import free_port
from robot_agent.grid import heading_angle
from robot_agent.memory import TickNews
from robot_agent.packet import Packet, decode_packet, encode_packet
from robot_agent.node import Received, RobotNode, Source, decode_items
from robot_agent.rng import tick_rng
from robot_agent.step import RobotState, step

GUARD_S = 30.0
SC = load_scenario("paper-n3")


@pytest.fixture(params=["strict", "reach"])
def robot1(request):
    """(tap, process, completeness) for robot 1 of paper-n3 under each completeness rule."""
    prefix, ep = new_prefix("robot"), f"tcp/127.0.0.1:{free_port()}"
    router = subprocess.Popen(fleet_argv("router", "--listen", ep), stdout=subprocess.PIPE, text=True)
    robot = None
    tap = None
    try:
        assert "listening on" in router.stdout.readline()
        tap = Tap(ep, prefix)
        robot = subprocess.Popen([sys.executable, "-m", "robot_agent", "--id", "1", "--scenario", "paper-n3",
                                  "--seed", "0", "--completeness", request.param, "--connect", ep, "--prefix", prefix,
                                  "--log-level", "INFO"],
                                 stderr=subprocess.PIPE, text=True)
        assert tap.wait_for(lambda t: "robot-1" in t.alive, GUARD_S)
        yield tap, robot, request.param
    finally:
        if tap is not None:
            tap.close()
        for p in (robot, router):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()
    assert processes_mentioning(prefix) == []


class Mirror:
    """Puts on the tap and hands the same bytes to an in-memory :class:`RobotNode`."""

    SOURCES = {keys.POSES: Source.POSES, keys.TICK: Source.TICK,
               keys.robot_key(keys.DELIVERED, 1): Source.INBOX}

    def __init__(self, tap: Tap, node: RobotNode) -> None:
        self.tap, self.node, self.out = tap, node, []

    def put(self, key: str, payload: bytes) -> None:
        self.tap.put(key, payload)
        self.out += self.node.handle(Received(self.SOURCES[key], payload), 0.0)

    def decoded(self, suffix: str) -> list:
        return [decode_packet(b) if k.endswith("/packet") else protocol.decode(b)
                for k, b in self.out if k.endswith(suffix)]


def poses(k: int, states: dict) -> bytes:
    rows = []
    for i, (cell, h) in states.items():
        x, y = SC.grid.centre(cell)
        rows.append((i, x, y, heading_angle(h), cell[0], cell[1], h))
    return protocol.encode(protocol.Poses(k, tuple(rows)))


def start_tick(tap: Tap | Mirror, k: int, states: dict) -> None:
    tap.put(keys.POSES, poses(k, states))
    tap.put(keys.TICK, protocol.encode(protocol.Tick(k)))


def decisions(tap: Tap, k: int) -> list[protocol.Decision]:
    return [d for d in tap.of(protocol.Decision, "robot/1/decision") if d.tick == k]


def test_robot_process_runs_the_pure_step_and_survives_bad_packets(robot1) -> None:
    tap, robot, rule = robot1
    cfg = robot_configs(SC, "beta", rule)[1]
    states = {r.robot_id: (r.start, r.heading) for r in SC.robots}
    st = RobotState.initial(*states[1])
    mirror = Mirror(tap, RobotNode(cfg, states[1], 0, False))

    # tick 0: no inbox; the decision and command are step()'s
    start_tick(mirror, 0, states)
    assert tap.wait_for(lambda t: decisions(t, 0) and t.of(protocol.Command), GUARD_S)
    res = step(cfg, st, [], st.state, tick_rng(0, 1, 0))
    assert decisions(tap, 0) == [decision_message(0, 1, st.state, res, [])]
    assert tap.of(protocol.Command) == [protocol.Command(0, 1, int(res.applied))]
    assert not tap.of(Packet)  # no packet before the world reports the motion

    # the world reports the predicted pose: the packet goes out
    states[1] = res.state.state
    mirror.put(keys.POSES, poses(1, states))
    assert tap.wait_for(lambda t: t.of(Packet), GUARD_S)
    assert tap.of(Packet) == [res.packet]

    # tick 1's inbox: one good packet, a duplicated sender, a stale/future, a malformed and an
    # unknown one; Tick(1) names robot 2 as rejoined at tick 1 in its cell (news reach uses)
    p2 = Packet(2, 0, 1, states[2][0], states[2][1], states[2][0])
    p3 = Packet(3, 0, 1, states[3][0], states[3][1], states[3][0])
    stale = Packet(2, 5, 6, states[2][0], states[2][1], states[2][0])
    unknown = Packet(9, 0, 1, (1, 1), 0, (1, 1))
    items = [encode_packet(p) for p in (p2, p3, p3, stale, unknown)] + [b"\x93garbage"]
    mirror.put(keys.robot_key(keys.DELIVERED, 1), protocol.encode(protocol.Inbox(0, 1, tuple(items), True)))
    c2 = states[2][0]
    mirror.put(keys.TICK, protocol.encode(protocol.Tick(1, 0.0, (), ((2, 1, c2[0], c2[1]),))))
    assert tap.wait_for(lambda t: decisions(t, 1), GUARD_S)
    given, packets = decode_items(items)
    res1 = step(cfg, res.state, given, res.state.state, tick_rng(0, 1, 1), TickNews((), ((2, 1, c2),)))
    assert decisions(tap, 1) == [decision_message(1, 1, res.state.state, res1, packets)]
    assert decisions(tap, 1)[0].received == ((2, 0), (3, 0), (3, 0), (2, 5), (9, 0))

    # the world reports a pose other than the predicted one: the packet is withheld
    cell, h = res1.state.state
    states[1] = (cell, (h + 1) % 4)
    mirror.put(keys.POSES, poses(2, states))
    assert tap.wait_for(lambda t: t.of(protocol.Withheld), GUARD_S)
    assert tap.of(protocol.Withheld)[0].tick == 1 and len(tap.of(Packet)) == 1
    assert robot.poll() is None
    # the driver published exactly what the in-memory node returns for the same messages
    assert tap.of(protocol.Decision, "robot/1/decision") == mirror.decoded("/decision")
    assert tap.of(protocol.Command) == mirror.decoded("/cmd")
    assert tap.of(Packet) == mirror.decoded("/packet")
    assert tap.of(protocol.Withheld) == mirror.decoded("/withheld")

    robot.send_signal(signal.SIGTERM)
    assert robot.wait(timeout=GUARD_S) == 0
    assert tap.wait_for(lambda t: "robot-1" not in t.alive, GUARD_S)
    err = robot.stderr.read()
    assert "malformed" in err and "unknown sender" in err
    assert ("duplicated" in err and "stale" in err) if rule == "strict" else "future" in err
    assert err.count("packets rejected (") == 1  # one summary line, not one line per packet
    assert "Traceback" not in err


def test_robot_process_stops_on_control_stop(robot1) -> None:
    tap, robot, _ = robot1
    tap.put(keys.CONTROL, protocol.encode(protocol.Control("stop")))
    assert robot.wait(timeout=GUARD_S) == 0
