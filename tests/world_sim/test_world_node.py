"""The world node's sans-IO core, driven in memory with plain events (no processes, no clock).

A lock-step tick: Poses and Tick out, every command executed in the (kinematic) world, the
relay's Delivery awaited before the next tick; shield alpha's cycle rule; the waits' deadlines
(ready, stall, command deadline and clock in realtime, a component gone) as explicit due times.
"""
from __future__ import annotations

from fleet.wire import keys, protocol
from robot_agent.abstraction import Input
from world_sim.node import GONE_GRACE_S, WARNING, Alive, Received, Shutdown, Source, Wake, WorldPhase

START = {1: (8, 2), 2: (1, 6), 3: (9, 5)}  # paper-n3's start cells; robot 1 faces west


def poses_cells(m: protocol.Poses) -> dict[int, tuple[int, int]]:
    return {row[0]: (row[4], row[5]) for row in m.poses}


def test_a_lock_step_tick_runs_on_events_and_waits_for_the_delivery(world_node) -> None:
    h = world_node("paper-n3")
    node = h.node
    assert h.send(Wake()) == [] and node.phase is WorldPhase.WAITING_FOR_COMPONENTS
    out = h.go_live()
    assert [k for k, _ in out] == [keys.POSES, keys.TICK]
    assert poses_cells(out[0][1]) == START and out[1][1].tick == 0
    assert node.phase is WorldPhase.COLLECTING_COMMANDS
    # robot 1 stays and announces (7, 2); nothing is executed before robot 3's command
    assert h.decide(0, {}, {1: (7, 2)}, robots=(1, 2)) == []
    out = h.decide(0, robots=(3,))
    assert [k for k, _ in out] == [keys.POSES, keys.STATUS]
    poses, status = out[0][1], out[1][1]
    assert poses.tick == 1 and poses_cells(poses) == START and status.tick == 1
    assert node.phase is WorldPhase.WAITING_FOR_DELIVERY and node.result.ticks == 1
    # tick 1 waits for Delivery(0) and the packets it forwards
    rows = [(i, j, 1, "", 0) for i in START for j in START if i != j]
    assert h.delivery(0, rows) == []
    for i in (1, 2):
        assert h.send_packet(h.packet(i, 0, cell=node.states[i][0])) == []
    out = h.send_packet(h.packet(3, 0))
    assert [(k, m.tick) for k, m in out] == [(keys.TICK, 1)]
    assert node.phase is WorldPhase.COLLECTING_COMMANDS and node.k == 1
    # tick 1 (started at t=0): robot 1 moves forward into the cell it announced
    h.send(Wake(), at=1.0)
    out = h.decide(1, {1: Input.FWD})
    assert [k for k, _ in out] == [keys.POSES, keys.STATUS]  # no Event: nothing was violated
    assert poses_cells(out[0][1]) == {**START, 1: (7, 2)}
    assert node.result.paths[1] == [(8, 2), (7, 2)] and node.latency == [0.0, 1.0]
    assert node.result.packets_sent == 6 and node.result.violations == []

def test_the_run_ends_when_every_robot_arrived_after_the_last_delivery(world_node) -> None:
    h = world_node("paper-n3", max_ticks=1)
    h.go_live()
    h.decide(0)
    assert h.node.phase is WorldPhase.LAST_DELIVERY and h.node.end == "max-ticks"
    out = h.all_delivered(0)
    assert [k for k, _ in out] == [keys.SUMMARY, keys.CONTROL]
    s = h.node.summary
    assert h.node.phase is WorldPhase.FINISHED and s == out[0][1].summary
    assert (s["end"], s["ticks"], s["packets_sent"], s["world"]) == ("max-ticks", 1, 6, "kinematic")
    assert out[1][1] == protocol.Control("stop")
    assert h.send(Wake(), at=100.0) == []  # finished: nothing more is decided


def test_alpha_ends_a_run_on_a_repeated_joint_digest(world_node) -> None:
    h = world_node("paper-n3", shield="alpha")
    assert keys.DIGEST in h.node.subscriptions()
    h.msg("NETEM", protocol.NetemState(0, {"default": {"drop": 1.0}}))
    h.go_live()
    for k in (0, 1):
        h.decide(k)
        h.all_delivered(k)
        assert h.of(protocol.Tick)[-1].tick == k  # tick k+1 also waits for every digest
        for i in START:
            out = h.msg("DIGEST", protocol.Digest(k + 1, i, 100 + i), i)
    assert [k for k, _ in out] == [keys.SUMMARY, keys.CONTROL]
    s = h.node.summary
    assert (s["end"], s["cycle"], s["deadlock"], s["ticks"]) == ("deadlock", True, True, 2)


def test_a_new_loss_regime_forgets_the_joint_states_seen(world_node) -> None:
    h = world_node("paper-n3", shield="alpha")
    h.msg("NETEM", protocol.NetemState(0, {"default": {"drop": 1.0}}))
    h.go_live()
    for k in (0, 1):
        h.decide(k)
        h.all_delivered(k)
        if k == 1:
            h.msg("NETEM", protocol.NetemState(1, {"default": {"drop": 0.0}}))
        for i in START:
            h.msg("DIGEST", protocol.Digest(k + 1, i, 7), i)
    assert h.node.phase is WorldPhase.COLLECTING_COMMANDS and h.of(protocol.Tick)[-1].tick == 2


def test_a_stalled_tick_aborts_at_its_deadline(world_node) -> None:
    h = world_node("paper-n3", stall_timeout=5.0)
    h.go_live()
    assert h.node.next_deadline() == 5.0
    h.decide(0, robots=(1,))          # progress at t=3: the deadline moves
    h.send(Wake(), at=3.0)
    assert h.node.next_deadline() == 5.0
    h.send(Received(Source.COMMAND, b"\xc1", "robot/2/cmd"), at=3.0)  # undecodable, still progress
    assert h.node.take_log()[0].level == WARNING
    assert h.node.next_deadline() == 8.0
    assert h.send(Wake(), at=7.9) == []
    out = h.send(Wake(), at=h.node.next_deadline())
    assert [k for k, _ in out] == [keys.SUMMARY, keys.CONTROL]
    want = ("no progress for 5 s waiting for tick 0: robot-2 command, robot-3 command, "
            "robot-2 decision, robot-3 decision")
    assert h.node.summary["end"] == f"aborted: {want}"
    assert [t for _, t in h.node.take_log()] == [f"world: {want}"]
    assert h.node.next_deadline() is None


def test_a_fleet_not_live_in_time_aborts_naming_what_is_missing(world_node) -> None:
    h = world_node("paper-n3", ready_timeout=2.0)
    h.send(Alive("robot-1", True), at=10.0)  # the first event starts the clock
    h.send(Alive("relay", True), at=11.0)
    assert h.node.next_deadline() == 12.0
    h.send(Wake(), at=12.0)
    assert h.node.summary["end"] == "aborted: timed out after 2 s waiting for robot-2, robot-3"
    assert h.node.summary["ticks"] == 0 and h.of(protocol.Poses) == []


def test_a_component_gone_aborts_unless_a_stop_message_follows(world_node) -> None:
    h = world_node("paper-n3")
    h.go_live()
    h.send(Alive("relay", False), at=1.0)
    assert h.node.next_deadline() == 1.0 + GONE_GRACE_S
    h.send(Wake(), at=1.0 + GONE_GRACE_S)
    assert h.node.summary["end"] == "aborted: relay went away"
    h = world_node("paper-n3")
    h.go_live()
    h.send(Alive("relay", False), at=1.0)
    h.msg("CONTROL", protocol.Control("stop"))
    assert h.node.summary["end"] == "stopped"


def test_a_signal_ends_the_run_with_its_summary(world_node) -> None:
    h = world_node("paper-n3")
    h.go_live()
    h.decide(0)
    out = h.send(Shutdown(), at=2.0)
    assert [k for k, _ in out] == [keys.SUMMARY, keys.CONTROL]
    s = h.node.summary
    assert (s["end"], s["ticks"], s["wall_s"]) == ("stopped", 1, 2.0)


def test_realtime_ticks_follow_the_command_deadline_and_the_clock(world_node) -> None:
    h = world_node("paper-n3", realtime=True, tick_s=1.0)
    h.go_live()
    assert h.node.next_deadline() == 0.5  # the command deadline: half a tick
    h.decide(0, {1: Input.LEFT}, robots=(1,))
    out = h.send(Wake(), at=0.5)        # robots 2 and 3 missed it: they stay put
    assert [k for k, _ in out] == [keys.POSES, keys.STATUS]
    assert h.node.states == {**{i: (c, h.start[i][1]) for i, c in START.items()},
                             1: ((8, 2), (h.start[1][1] + 1) % 4)}
    assert h.node.phase is WorldPhase.WAITING_FOR_CLOCK and h.node.next_deadline() == 1.0
    assert h.send(Wake(), at=0.9) == []
    out = h.send(Wake(), at=1.0)
    assert [(k, m.tick) for k, m in out] == [(keys.TICK, 1)]
    assert h.node.next_deadline() == 1.5
    assert h.node.summary is None


def test_the_driver_puts_what_the_node_decides_and_returns_its_summary(world_node) -> None:
    """The Zenoh driver over a fake bus: a stop flag already set ends the run at once."""
    from fakes import FakeBus
    from fleet.wire.bus import StopFlag
    from world_sim.process import WorldProcess

    h = world_node("paper-n3")
    bus, stop = FakeBus(), StopFlag()
    proc = WorldProcess(bus, h.sc, "beta", h.world, "kinematic", 0, False, 1.0, 10, (), stop,
                        5.0, 5.0, "reach")
    proc.q.put(Alive("robot-1", True))
    stop.set()
    summary = proc.run()
    assert summary["end"] == "stopped" and summary["ticks"] == 0
    assert [k for k, _ in bus.puts] == [keys.SUMMARY, keys.CONTROL]
    assert bus.of(protocol.Summary)[0].summary == summary


def test_a_realtime_tick_period_is_installed_at_the_next_tick_boundary(world_node) -> None:
    """run/tick_s: a TickPeriod request is staged, and from the next Tick on the period (and the
    command deadline half-way through it) is the new one; the world says so, and the summary."""
    h = world_node("paper-n3", realtime=True, tick_s=1.0)
    h.go_live()
    assert h.msg("TICK_PERIOD", protocol.TickPeriod(0, 0.25)) == []  # staged: tick 0 keeps 1 s
    h.decide(0)
    h.send(Wake(), at=0.5)
    assert h.node.next_deadline() == 1.0  # tick 0 still lasts the old period
    out = h.send(Wake(), at=1.0)
    assert [(k, m) for k, m in out] == [(keys.TICK_PERIOD, protocol.TickPeriod(1, 0.25)),
                                        (keys.TICK, protocol.Tick(1, 1.0))]
    assert h.node.next_deadline() == 1.125  # tick 1's command deadline: half of 0.25 s
    h.decide(1)
    h.send(Wake(), at=1.125)
    assert h.node.next_deadline() == 1.25
    assert [m.tick for _, m in h.send(Wake(), at=1.25) if isinstance(m, protocol.Tick)] == [2]
    h.send(Shutdown(), at=1.3)
    assert h.node.summary["tick_periods"] == [[0, 1.0], [1, 0.25]] and h.node.summary["tick_s"] == 1.0


def test_a_tick_period_for_a_lock_step_run_is_counted_and_dropped(world_node) -> None:
    h = world_node("paper-n3")
    h.go_live()
    h.msg("TICK_PERIOD", protocol.TickPeriod(0, 0.25))
    h.decide(0)
    h.all_delivered(0)
    assert not h.of(protocol.TickPeriod) and h.node.tick_s == 1.0
    assert h.node.bad.counts["tick period in lock-step"] == 1


def alpha_with_tick_1_executed_at_0_3(world_node, **clock):
    """A lock-step alpha world (2 s command timeout) with tick 0 delivered, every digest of tick 1
    in, and tick 1 executed at 0.3."""
    h = world_node("paper-n3", shield="alpha", command_timeout=2.0, stall_timeout=60.0, **clock)
    h.go_live()
    h.now = 0.1
    h.decide(0)
    h.all_delivered(0)
    for i in h.sc.roster:
        h.msg("DIGEST", protocol.Digest(1, i, 7), i)
    h.now = 0.3
    h.decide(1)
    return h


def test_a_silent_robots_deadline_fires_once_and_excuses_only_the_packets_not_seen(world_node) -> None:
    """Lock-step, ``command_timeout`` after tick k was executed with its delivery not in: the world
    tells the relay to go on without the packets it has not seen (``Missed``, once) and stops
    waiting for the digests of k + 1; the deadline is then not returned again, so a driver never
    polls on a passed one (found in review: with the relay gone it was returned for ever, and
    the world process spun)."""
    h = alpha_with_tick_1_executed_at_0_3(world_node, comeback_s=10.0)
    for i in (1, 3):  # robot 2 froze after its command: no packet of tick 1
        h.send_packet(h.packet(i, 1, cell=h.node.states[i][0]))
    assert h.node.next_deadline() == 2.3
    assert h.send(Wake(), at=2.2) == []
    missed = h.of(protocol.Missed, h.send(Wake(), at=2.3))
    assert missed == [protocol.Missed(1, (2,))]
    assert "no packet from robot(s) 2 2 s after the tick" in h.node.take_log()[-1].text
    h.send(Alive("relay", False), at=2.4)  # nothing comes now: the deadline is the relay's comeback
    assert h.node.next_deadline() == 12.4 and h.of(protocol.Missed, h.send(Wake(), at=5.0)) == []
    assert h.node.next_deadline() == 12.4


def test_alpha_goes_on_without_a_frozen_robots_digest_at_the_silent_deadline(world_node) -> None:
    """Shield alpha, lock-step: tick 1 is delivered, but robot 2 (frozen) never sends its digest
    for tick 2.  The world waits for it until ``command_timeout`` after tick 1 was executed, then
    starts tick 2 without it (and concludes no cycle from that tick)."""
    h = alpha_with_tick_1_executed_at_0_3(world_node)
    h.all_delivered(1)
    for i in (1, 3):
        h.msg("DIGEST", protocol.Digest(2, i, 7), i)
    assert h.node.k == 2 and h.of(protocol.Tick)[-1].tick == 1 and h.node.next_deadline() == 2.3
    assert h.send(Wake(), at=2.2) == [] and h.of(protocol.Tick)[-1].tick == 1
    h.send(Wake(), at=2.3)
    assert h.of(protocol.Tick)[-1].tick == 2 and not h.node.result.cycle
