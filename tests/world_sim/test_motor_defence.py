"""The motor side defends itself: the world core refuses what a robot must not do, and halts and
rejoins robots exactly as docs/semantics.md 3b says (node level, in memory, no processes).

- a command only counts from the robot its key names; a command into an obstacle, off the map
  or with an unknown input is refused: the robot stays, an ``Event`` and a counter say so;
- a robot whose commands missed H consecutive ticks is listed halted in ``Tick(H)`` with
  ``k_h = H``; a robot whose liveliness token is gone, in the tick after; from then on its
  commands are ignored and the fleet's ticks no longer wait for it;
- a rejoin request is granted once: ``Tick(k_r)`` names the robot rejoined in its cell, and its
  commands are executed from ``k_r + 1`` on;
- the relay core follows the world: it closes a tick without the packets of the robots the world
  excused (``Missed``) or halted (``Tick.halted``).
"""
from __future__ import annotations

from pathlib import Path

from hypothesis import given, settings, strategies as st

from fleet.wire import keys, protocol
from netem.loss import LinkSpec, LossNetwork
from netem.node import RelayNode, Source as RelaySource
from fleet.mission.configs import robot_configs
from robot_agent.abstraction import Input
from robot_agent.node import Received as RobotReceived, RobotNode, Source as RobotSource
from robot_agent.packet import Packet, encode_packet
from world_sim.node import Alive, Received, Shutdown, Source, Wake

EDGE = '''name = "edge"
grid = 0.2
robot_radius = 0.0704
position_error = 0.02
map = """
....
....
"""

[[robots]]
start_cell = [0, 0]
target_cell = [3, 1]
heading = 180

[[robots]]
start_cell = [3, 1]
target_cell = [0, 0]
heading = 0
'''


def cells(poses: protocol.Poses) -> dict[int, tuple[int, int]]:
    return {row[0]: (row[4], row[5]) for row in poses.poses}


def deliver(h, k: int, silent: tuple[int, ...] = (), why: str = "withheld"):
    """Tick k's packets of every robot but ``silent`` (rows ``why`` for those), each to all."""
    out = []
    for i in h.sc.roster:
        if i not in silent:
            out += h.send_packet(h.packet(i, k, cell=h.node.states[i][0]))
    rows = [(i, j, 0 if i in silent else 1, why if i in silent else "", 0)
            for i in h.sc.roster for j in h.sc.roster if i != j]
    return out + h.delivery(k, rows)


def test_a_command_on_another_robots_key_is_refused_and_counted(world_node) -> None:
    h = world_node("paper-n3")
    h.go_live()
    forged = protocol.encode(protocol.Command(0, 2, int(Input.FWD)))
    assert h.send(Received(Source.COMMAND, forged, "robot/1/cmd")) == []
    assert h.send(Received(Source.COMMAND, forged, "")) == []
    h.send(Received(Source.COMMAND, protocol.encode(protocol.Command(0, 9, 1)), "robot/9/cmd"))
    assert 2 not in h.node.cmds.get(0, {}) and h.node.refusals.counts == {"wrong robot": 2,
                                                                         "unknown robot": 1}
    out = h.decide(0)  # every robot's own command: stay
    assert cells(h.of(protocol.Poses, out)[0]) == {i: s[0] for i, s in h.start.items()}
    h.send(Shutdown())
    assert h.node.summary["refused"] == {"unknown robot": 1, "wrong robot": 2}


def test_a_command_into_an_obstacle_is_refused_and_the_robot_stays(world_node) -> None:
    h = world_node("paper-n3")
    h.go_live()
    assert not h.sc.grid.is_free((9, 2))  # behind robot 1, which faces west from (8, 2)
    out = h.decide(0, {1: Input.BACK})
    [event] = h.of(protocol.Event, out)
    assert (event.kind, event.robots, event.cells) == ("command refused: into an obstacle", (1,),
                                                       ((8, 2), (9, 2)))
    assert cells(h.of(protocol.Poses, out)[0])[1] == (8, 2)
    assert h.node.result.violations == [] and h.node.refusals.counts == {"into an obstacle": 1}


def test_a_command_off_the_map_or_with_an_unknown_input_is_refused(world_node, tmp_path: Path) -> None:
    path = tmp_path / "edge.toml"
    path.write_text(EDGE)
    h = world_node(str(path))
    h.go_live()
    out = h.decide(0, {1: Input.FWD, 2: 99})  # robot 1 faces west from (0, 0); 99 is no input
    assert sorted(e.kind for e in h.of(protocol.Event, out)) == ["command refused: off the map",
                                                                  "command refused: unknown input"]
    assert cells(h.of(protocol.Poses, out)[0]) == {1: (0, 0), 2: (3, 1)}
    assert h.node.states[2] == h.start[2]  # not even a rotation came of it
    assert h.node.refusals.counts == {"off the map": 1, "unknown input": 1}


def test_h_missed_commands_halt_the_robot_at_tick_h(world_node) -> None:
    """A frozen robot 2: each tick goes on at the command deadline without it; the relay is told
    (``Missed``); after H = 3 misses ``Tick(3)`` lists it halted since 3, and later ticks no longer
    wait for it; its commands are ignored from then on."""
    h = world_node("paper-n3", command_timeout=1.0, halt_after=3, stall_timeout=60.0)
    h.go_live()
    for k in range(3):
        assert h.decide(k, robots=(1, 3)) == []  # waits for robot 2 until the deadline
        assert h.node.next_deadline() == h.node.t_tick + 1.0
        out = h.send(Wake(), at=h.node.t_tick + 1.0)
        assert [(m.tick, m.robots) for m in h.of(protocol.Missed, out)] == [(k, (2,))]
        [tick] = h.of(protocol.Tick, deliver(h, k, silent=(2,)))
        assert tick.tick == k + 1
        assert tick.halted == ((() if k < 2 else ((2, 3),)))
    assert h.node.halts == [(2, 3, "3 commands missed in a row")]
    out = h.decide(3, {2: Input.FWD}, {2: (1, 7)}, robots=(2,))  # a command of the halted robot
    assert out == []
    out = h.decide(3, robots=(1, 3))  # executed at once: nobody waits for robot 2 any more
    assert cells(h.of(protocol.Poses, out)[0])[2] == (1, 6) and h.of(protocol.Missed, out) == []
    assert h.node.refusals.counts == {"halted robot": 1}
    [tick] = h.of(protocol.Tick, deliver(h, 3, silent=(2,), why="halted"))
    assert tick.halted == ((2, 3),) and h.node.summary is None


def test_a_lost_liveliness_token_halts_the_robot_in_the_next_tick(world_node) -> None:
    h = world_node("paper-n3")
    h.go_live()
    assert h.decide(0, robots=(1, 3)) == []
    out = h.send(Alive("robot-2", False), at=1.0)  # lock-step no longer waits for it
    assert [(m.tick, m.robots) for m in h.of(protocol.Missed, out)] == [(0, (2,))]
    assert h.of(protocol.Poses, out)[0].tick == 1
    [tick] = h.of(protocol.Tick, deliver(h, 0, silent=(2,)))
    assert (tick.tick, tick.halted) == (1, ((2, 1),))
    assert h.node.halts == [(2, 1, "liveliness token gone")]
    h.send(Wake(), at=1.0 + 4 * h.node.clock.comeback_s)  # a robot's loss never aborts the run
    assert h.node.summary is None


def test_a_robot_gone_after_its_command_is_excused_while_the_delivery_is_awaited(world_node) -> None:
    h = world_node("paper-n3")
    h.go_live()
    h.decide(0)  # all three commanded: executed; now waiting for Delivery(0)
    out = h.send(Alive("robot-3", False))
    assert [(m.tick, m.robots) for m in h.of(protocol.Missed, out)] == [(0, (3,))]


def test_a_rejoin_is_named_in_the_tick_and_commands_run_from_the_next_one(world_node) -> None:
    h = world_node("paper-n3")
    h.go_live()
    h.decide(0, robots=(1, 3))
    h.send(Alive("robot-2", False))
    deliver(h, 0, silent=(2,))
    h.send(Alive("robot-2", True))  # a new process: its token alone does not rejoin it
    h.decide(1, robots=(1, 3))
    h.msg("REJOIN", protocol.Rejoin(2, 7), 2)
    h.msg("REJOIN", protocol.Rejoin(3, 8), 2)  # on robot 2's key: refused
    [tick] = h.of(protocol.Tick, deliver(h, 1, silent=(2,), why="halted"))
    assert (tick.tick, tick.halted, tick.rejoined) == (2, (), ((2, 2, 1, 6),))
    assert h.node.rejoins == [(2, 2)] and h.node.refusals.counts == {"wrong robot": 1}
    assert h.decide(2, robots=(1, 3)) == []  # tick k_r waits for the rejoined robot's step
    out = h.decide(2, {2: Input.FWD}, {2: (1, 7)}, robots=(2,))
    assert cells(h.of(protocol.Poses, out)[0])[2] == (1, 6)  # k_r: not executed
    h.msg("REJOIN", protocol.Rejoin(2, 7), 2)  # the same request again: granted once only
    [tick] = h.of(protocol.Tick, deliver(h, 2))
    assert (tick.tick, tick.halted, tick.rejoined) == (3, (), ())
    out = h.decide(3, {2: Input.FWD})
    assert cells(h.of(protocol.Poses, out)[0])[2] == (1, 7)  # k_r + 1: executed
    assert h.node.result.violations == []


def test_a_controller_back_after_the_poses_went_out_gets_them_again_and_steps_its_rejoin_tick(world_node) -> None:
    """A restarted controller that subscribed after tick 1 was executed (``Poses(2)`` out, ``Tick(2)``
    not yet) asks to rejoin on the ``Tick(1)`` its token's return brings and is rejoined at 2.  It
    steps tick 2 only from its pose in ``Poses(2)``, so that comes again with the Tick; without
    it the robot waited for a pose that never came, missed 3 commands and was halted again."""
    h = world_node("paper-n3", command_timeout=2.0, halt_after=3)
    h.go_live()
    h.decide(0, robots=(1, 3))
    h.send(Alive("robot-2", False))  # the controller is killed
    deliver(h, 0, silent=(2,))
    h.decide(1, robots=(1, 3))  # tick 1 executed: Poses(2) went out, to subscribers before the new one
    spec = h.sc.robots[h.sc.roster.index(2)]
    robot = RobotNode(robot_configs(h.sc, "beta", "reach")[2], (spec.start, spec.heading), 0, False,
                      seq0=1 << 20, rejoin=99)
    src = {keys.TICK: RobotSource.TICK, keys.POSES: RobotSource.POSES}

    def to_robot(outs) -> list:
        return [o for k, b in outs if k in src for o in robot.handle(RobotReceived(src[k], b), h.now)]

    back = h.node.handle(Alive("robot-2", True), h.now)  # its subscriptions, then its token
    [(key, request)] = to_robot(back)
    assert protocol.decode(request) == protocol.Rejoin(2, 99)
    h.send(Received(Source.REJOIN, request, key))
    tick2 = h.node.handle(Received(Source.PACKET, encode_packet(h.packet(1, 1, cell=h.node.states[1][0])),
                                   "robot/1/packet"), h.now)
    tick2 += h.node.handle(Received(Source.PACKET, encode_packet(h.packet(3, 1, cell=h.node.states[3][0])),
                                    "robot/3/packet"), h.now)
    rows = [(i, j, 0 if i == 2 else 1, "halted" if i == 2 else "", 0) for i in (1, 2, 3) for j in (1, 2, 3) if i != j]
    tick2 += h.node.handle(Received(Source.DELIVERY, protocol.encode(protocol.Delivery(1, tuple(rows))), ""), h.now)
    assert [protocol.decode(b).rejoined for k, b in tick2 if k == keys.TICK] == [((2, 2, 1, 6),)]
    out = dict(to_robot(tick2))  # tick k_r = 2: it steps at once, from the pose it got again
    assert robot.fresh_at == 2 and "robot/2/cmd" in out, f"stuck in tick 2 {robot.phase}, sensed {robot.sensed}"
    assert protocol.decode(out["robot/2/cmd"]).tick == 2
    assert [(k, protocol.decode(b).tick) for k, b in back] == [(keys.TICK, 1), (keys.POSES, 2)]
    for k in ("robot/2/decision", "robot/2/cmd"):
        h.send(Received(Source.DECISION if k.endswith("decision") else Source.COMMAND, out[k], k))
    h.decide(2, robots=(1, 3))  # executed without waiting for a deadline: no command missed
    assert h.node.k == 3 and h.node.misses[2] == 0 and h.node.halts == [(2, 1, "liveliness token gone")]


def test_the_run_ends_when_only_halted_robots_are_not_home(world_node) -> None:
    """Without a wait for rejoins the run ends as soon as every other robot arrived (the halted
    one is reported); with one, the next tick is held until a rejoin or the wait is over."""
    for wait in (0.0, 5.0):
        h = world_node("paper-n3", max_ticks=50, rejoin_wait=wait)
        h.go_live()
        h.decide(0, robots=(1, 3))
        h.send(Alive("robot-2", False), at=0.0)
        h.node.result.arrived = [True, False, True]  # robots 1 and 3 home (a shortcut)
        h.node.result.arrival_tick.update({1: 1, 3: 1})
        h.node._park(0.0)
        deliver(h, 0, silent=(2,))
        if wait:
            assert h.node.summary is None and h.node.next_deadline() <= wait
            h.send(Wake(), at=wait)
        assert h.node.summary is not None, wait


@settings(max_examples=25, deadline=None)
@given(halted=st.sets(st.sampled_from((1, 2, 3))), excused=st.sets(st.sampled_from((1, 2, 3))),
       withheld=st.sets(st.sampled_from((1, 2, 3))))
def test_the_relay_closes_a_tick_without_halted_and_excused_robots(halted, excused, withheld) -> None:
    """Every robot's row is decided once it reported, is excused by ``Missed`` or halted by the
    Tick: ``halted`` rows for halted robots (even if they sent), the Missed reason for excused
    ones that sent nothing, ``withheld`` for a withheld notice; never a delivery before that."""
    roster = (1, 2, 3)
    node = RelayNode(roster, LossNetwork(0, LinkSpec()), False)

    def feed(source, payload: bytes, key: str = "") -> list:
        return [(k, m) for k, m in node.handle(Received(source, payload, key), 0.0)]

    out = feed(RelaySource.TICK, protocol.encode(protocol.Tick(0, 0.0, tuple((i, 0) for i in sorted(halted)))))
    reporters = [i for i in roster if i not in excused or i in withheld]
    for i in reporters:
        if i in withheld:
            msg = protocol.encode(protocol.Withheld(0, i))
            out += feed(RelaySource.WITHHELD, msg, f"robot/{i}/withheld")
        else:
            p = Packet(i, 0, 1, (i, i), 0, (i, i))
            out += feed(RelaySource.PACKET, encode_packet(p), f"robot/{i}/packet")
    if excused - withheld - halted:  # silent robots nobody excused yet: the tick waits for them
        assert not [k for k, _ in out if k == keys.DELIVERY]
    if excused:
        out += feed(RelaySource.MISSED, protocol.encode(protocol.Missed(0, tuple(sorted(excused)), "lost")))
    [delivery] = [protocol.decode(m) for k, m in out if k == keys.DELIVERY]
    for i, j, copies, reason, _ in delivery.links:
        if i in halted:
            assert (copies, reason) == (0, "halted")
        elif i in withheld:
            assert (copies, reason) == (0, "withheld")
        elif i in excused:
            assert (copies, reason) == (0, "lost")
        else:
            assert (copies, reason) == (1, "")


def test_messages_far_from_the_worlds_tick_are_counted_and_never_kept(world_node) -> None:
    """A robot acts on Tick(k): a command, decision or digest for a far tick is forged or stale.
    Kept, a flood of them would grow the world's per-tick tables without bound."""
    h = world_node("paper-n3")
    h.go_live()
    for t in range(100, 400):
        h.send(Received(Source.COMMAND, protocol.encode(protocol.Command(t, 1, int(Input.FWD))), "robot/1/cmd"))
        h.send(Received(Source.DIGEST, protocol.encode(protocol.Digest(t, 1, 5)), "robot/1/digest"))
    assert not [t for t in (*h.node.cmds, *h.node.digests) if t >= 100]
    assert h.node.bad.counts["tick out of window"] == 600
