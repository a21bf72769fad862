"""One robot process alone (``python -m robot_agent``) with the test playing the world and relay.

Its decisions and packets must be those of the pure :func:`robot_agent.step.step` on the same
inputs; late/duplicated/stale/malformed/unknown packets are rejected, counted and survived; a
packet is withheld when the world reports a pose other than the predicted one; SIGTERM ends it
cleanly (exit 0, liveliness token gone).
"""
from __future__ import annotations

import signal
import subprocess
import sys

import pytest

from fleet import keys, protocol
from fleet.scenario import load_scenario
from fleet.sim import decision_message, robot_configs
from fleet.testing import Tap, fleet_argv, new_prefix, processes_mentioning
from fleet.zconfig import free_port
from robot_agent.grid import heading_angle
from robot_agent.packet import Packet, assemble_inbox, encode_packet
from robot_agent.rng import tick_rng
from robot_agent.step import RobotState, step

GUARD_S = 30.0
SC = load_scenario("paper-n3")


@pytest.fixture
def robot1():
    prefix, ep = new_prefix("robot"), f"tcp/127.0.0.1:{free_port()}"
    router = subprocess.Popen(fleet_argv("router", "--listen", ep), stdout=subprocess.PIPE, text=True)
    robot = None
    tap = None
    try:
        assert "listening on" in router.stdout.readline()
        tap = Tap(ep, prefix)
        robot = subprocess.Popen([sys.executable, "-m", "robot_agent", "--id", "1", "--scenario", "paper-n3",
                                  "--seed", "0", "--connect", ep, "--prefix", prefix, "--log-level", "INFO"],
                                 stderr=subprocess.PIPE, text=True)
        assert tap.wait_for(lambda t: "robot-1" in t.alive, GUARD_S)
        yield tap, robot
    finally:
        if tap is not None:
            tap.close()
        for p in (robot, router):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()
    assert processes_mentioning(prefix) == []


def poses(k: int, states: dict) -> bytes:
    rows = []
    for i, (cell, h) in states.items():
        x, y = SC.grid.centre(cell)
        rows.append((i, x, y, heading_angle(h), cell[0], cell[1], h))
    return protocol.encode(protocol.Poses(k, tuple(rows)))


def start_tick(tap: Tap, k: int, states: dict) -> None:
    tap.put(keys.POSES, poses(k, states))
    tap.put(keys.TICK, protocol.encode(protocol.Tick(k)))


def decisions(tap: Tap, k: int) -> list[protocol.Decision]:
    return [d for d in tap.of(protocol.Decision, "robot/1/decision") if d.tick == k]


def test_robot_process_runs_the_pure_step_and_survives_bad_packets(robot1) -> None:
    tap, robot = robot1
    cfg = robot_configs(SC, "beta")[1]
    states = {r.robot_id: (r.start, r.heading) for r in SC.robots}
    st = RobotState.initial(*states[1])

    # tick 0: no inbox; the decision and command are step()'s
    start_tick(tap, 0, states)
    assert tap.wait_for(lambda t: decisions(t, 0) and t.of(protocol.Command), GUARD_S)
    res = step(cfg, st, {}, st.state, tick_rng(0, 1, 0))
    assert decisions(tap, 0) == [decision_message(0, 1, st.state, res, {}, 0)]
    assert tap.of(protocol.Command) == [protocol.Command(0, 1, int(res.applied))]
    assert not tap.of(Packet)  # no packet before the world reports the motion

    # the world reports the predicted pose: the packet goes out
    states[1] = res.state.state
    tap.put(keys.POSES, poses(1, states))
    assert tap.wait_for(lambda t: t.of(Packet), GUARD_S)
    assert tap.of(Packet) == [res.packet]

    # tick 1's inbox: one good packet, a duplicated sender, a stale, a malformed and an unknown one
    p2 = Packet(2, 0, 1, states[2][0], states[2][1], states[2][0])
    p3 = Packet(3, 0, 1, states[3][0], states[3][1], states[3][0])
    stale = Packet(2, 5, 6, states[2][0], states[2][1], states[2][0])
    unknown = Packet(9, 0, 1, (1, 1), 0, (1, 1))
    items = [encode_packet(p) for p in (p2, p3, p3, stale, unknown)] + [b"\x93garbage"]
    tap.put(keys.robot_key(keys.DELIVERED, 1), protocol.encode(protocol.Inbox(0, 1, tuple(items), True)))
    tap.put(keys.TICK, protocol.encode(protocol.Tick(1)))
    assert tap.wait_for(lambda t: decisions(t, 1), GUARD_S)
    inbox = assemble_inbox(1, 1, SC.roster, items)
    assert set(inbox.packets) == {2} and len(inbox.rejected) == 4
    res1 = step(cfg, res.state, inbox.packets, res.state.state, tick_rng(0, 1, 1))
    assert decisions(tap, 1) == [decision_message(1, 1, res.state.state, res1, inbox.packets, 4)]
    assert decisions(tap, 1)[0].dropout and decisions(tap, 1)[0].inbox == (2,)

    # the world reports a pose other than the predicted one: the packet is withheld
    cell, h = res1.state.state
    states[1] = (cell, (h + 1) % 4)
    tap.put(keys.POSES, poses(2, states))
    assert tap.wait_for(lambda t: t.of(protocol.Withheld), GUARD_S)
    assert tap.of(protocol.Withheld)[0].tick == 1 and len(tap.of(Packet)) == 1
    assert robot.poll() is None

    robot.send_signal(signal.SIGTERM)
    assert robot.wait(timeout=GUARD_S) == 0
    assert tap.wait_for(lambda t: "robot-1" not in t.alive, GUARD_S)
    err = robot.stderr.read()
    assert "duplicated" in err and "malformed" in err and "unknown sender" in err and "stale" in err
    assert "Traceback" not in err


def test_robot_process_stops_on_control_stop(robot1) -> None:
    tap, robot = robot1
    tap.put(keys.CONTROL, protocol.encode(protocol.Control("stop")))
    assert robot.wait(timeout=GUARD_S) == 0
