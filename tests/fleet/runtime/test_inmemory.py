"""The in-memory driver of the node cores (fleet.runtime.inmemory) against ``fleet sim``.

The world, relay and robot cores on an in-memory bus give ``fleet sim``'s run: the same cell
paths, overrides, packet fates, end verdict and violations, for the shipped scenarios and for
random small ones.  The clock is fake: nothing here waits on the wall clock.
"""
from __future__ import annotations

import re

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from strategies import fleets

from fleet.mission.results import default_max_ticks
from fleet.mission.scenario import Scenario, from_mapf, load_scenario
from fleet.mission.spec import RunSpec
from fleet.runtime.inmemory import InMemoryFleet, key_matches
from fleet.runtime.sim import FleetSim
from fleet.wire import keys, protocol
from netem.loss import LinkSpec, LossNetwork
from tests.fleet.runtime.test_sim import (  # the reference model's fault strategies
    faults,
    link_specs,
)

SHIELDS = ["alpha", "beta"]
RULES = ["reach", "strict"]
DROPS = [0.0, 0.5]
SEEDS = [1]
AGREE = ("ticks", "arrived", "all_arrived", "deadlock", "stalled", "completeness", "full_knowledge",
         "shield_overrides", "avoidance_trajectories", "packets_sent", "packets_dropped", "packets_late",
         "makespan", "sum_of_costs", "collisions", "violations")


def network(seed: int, drop: float) -> LossNetwork:
    return LossNetwork(seed, LinkSpec(drop=drop), deadline_s=1.0)


def both(sc: Scenario, shield: str, completeness: str, drop: float, seed: int,
         max_ticks: int | None = None) -> tuple[dict, FleetSim]:
    """The in-memory summary and the FleetSim that ran the same options."""
    mt = max_ticks if max_ticks is not None else default_max_ticks(sc)
    s = InMemoryFleet(sc, shield, completeness, seed, network(seed, drop), max_ticks=mt).run()
    sim = FleetSim(sc, shield, network(seed, drop), seed, completeness=completeness)
    sim.run(mt)
    return s, sim


def assert_agree(s: dict, sim: FleetSim) -> None:
    ref = sim.result
    assert {int(i): [tuple(c) for c in p] for i, p in s["paths"].items()} == ref.paths
    rs = ref.summary()
    for k in AGREE:
        assert s[k] == rs[k], (k, s[k], rs[k])
    assert s["cycle"] == ref.cycle
    assert {int(i): tuple(f["cell"]) for i, f in s["final"].items()} == {i: r.cell for i, r in sim.states.items()}


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("drop", DROPS)
@pytest.mark.parametrize("completeness", RULES)
@pytest.mark.parametrize("shield", SHIELDS)
@pytest.mark.parametrize("scenario", ["paper-n3", "paper-n4", "narrow-passage"])
def test_the_cores_in_memory_give_the_run_of_fleet_sim(scenario: str, shield: str, completeness: str,
                                                        drop: float, seed: int) -> None:
    s, sim = both(load_scenario(scenario), shield, completeness, drop, seed)
    assert_agree(s, sim)
    assert s["world"] == "kinematic" and not s["realtime"]
    assert s["end"] in ("arrived", "max-ticks", "deadlock")


@pytest.mark.parametrize("completeness", RULES)
@pytest.mark.parametrize("shield", SHIELDS)
@settings(max_examples=12, deadline=None)
@given(sc=fleets(), drop=st.sampled_from([0.0, 0.1, 0.3, 0.5, 0.9]), seed=st.integers(0, 10**6))
def test_random_fleets_in_memory_agree_with_fleet_sim(shield: str, completeness: str, sc: Scenario,
                                                      drop: float, seed: int) -> None:
    s, sim = both(sc, shield, completeness, drop, seed, max_ticks=150)
    assert_agree(s, sim)


@pytest.mark.parametrize("completeness", RULES)
def test_late_packets_and_duplicates_agree(completeness: str) -> None:
    """Delay past the tick (late copies kept under reach), jitter, duplicates, a cut link."""
    sc = load_scenario("paper-n4")

    def net() -> LossNetwork:
        n = LossNetwork(3, LinkSpec(drop=0.1, delay_s=0.8, jitter_s=0.6, duplicate=0.2), deadline_s=1.0)
        n.set_link(2, 1, LinkSpec(drop=1.0))
        return n

    mt = 200
    s = InMemoryFleet(sc, "beta", completeness, 3, net(), max_ticks=mt).run()
    sim = FleetSim(sc, "beta", net(), 3, completeness=completeness)
    sim.run(mt)
    assert_agree(s, sim)
    assert s["packets_late"] > 0


def test_32_robots_on_random_32_32_20_agree() -> None:
    sc = from_mapf("random-32-32-20.map", "random-32-32-20-random-1.scen", 32, 0)
    s, sim = both(sc, "beta", "reach", 0.2, 0)
    assert_agree(s, sim)


def test_a_run_spec_gives_the_same_run_as_its_options() -> None:
    sc = load_scenario("paper-n3")
    net = network(5, 0.3)
    spec = RunSpec(sc, "beta", "strict", 5, net.describe(), max_ticks=80)
    s = InMemoryFleet.from_spec(spec).run()
    sim = FleetSim(sc, "beta", network(5, 0.3), 5, completeness="strict")
    sim.run(80)
    assert_agree(s, sim)
    with pytest.raises(ValueError, match="lock-step"):
        InMemoryFleet.from_spec(RunSpec(sc, "beta", "strict", 5, net.describe(), realtime=True))


def test_the_sink_sees_every_message_on_the_bus_in_tick_order() -> None:
    sc = load_scenario("paper-n4")
    got: list[tuple[str, bytes, int]] = []
    fleet = InMemoryFleet(sc, "alpha", "reach", 0, network(0, 0.0), sink=lambda k, b, t: got.append((k, b, t)))
    s = fleet.run()
    assert len(got) == fleet.messages
    ticks = [protocol.decode(b).tick for k, b, _ in got if k == keys.TICK]
    assert ticks == list(range(s["ticks"]))
    assert [t for _, _, t in got] == sorted(t for _, _, t in got)
    assert protocol.decode(got[-2][1]).summary == s and got[-1][0] == keys.CONTROL
    digests = [k for k, _, _ in got if k.endswith("/digest")]
    assert len(digests) == len(sc.robots) * s["ticks"]  # shield alpha: one per robot per tick


def test_a_recording_of_the_in_memory_run_verifies(tmp_path) -> None:
    from recordings.model import load
    from recordings.reader import scan
    from recordings.verify import verify
    from recordings.writer import McapRecorder, run_metadata
    sc = load_scenario("paper-n3")
    net = network(2, 0.2)
    path = tmp_path / "run.mcap"
    writer = McapRecorder(path, run_metadata(sc, "beta", 2, net, "in-memory", completeness="reach"), sc.source,
                          flush_every_tick=False)
    s = InMemoryFleet(sc, "beta", "reach", 2, net, recorder=writer).run()
    assert writer.closed
    c = scan(path)
    assert c.complete
    counts = c.channel_counts()
    assert counts[keys.TICK] == s["ticks"] and counts[keys.SUMMARY] == 1
    assert counts[keys.DELIVERY] == s["ticks"]
    summary = next(m for m in c.messages if m.topic == keys.SUMMARY)
    assert protocol.decode(summary.data).summary == s
    assert [m.log_time for m in c.messages] == sorted(m.log_time for m in c.messages)
    report = verify(load(path))
    assert report.ok, report.findings


def test_a_component_that_never_comes_up_aborts_on_the_fake_clock() -> None:
    """No robot-2 on the bus: the world's ready timeout passes on the fake clock, not the wall."""
    fleet = InMemoryFleet(load_scenario("paper-n3"), "beta", "reach", 0, network(0, 0.0), ready_timeout=30.0)
    fleet.cores = [c for c in fleet.cores if c.name != "robot-2"]
    s = fleet.run()
    assert s["end"].startswith("aborted") and "robot-2" in s["end"] and s["ticks"] == 0
    assert fleet.now >= 30.0


def test_a_robot_that_goes_silent_stalls_the_run_on_the_fake_clock() -> None:
    """robot-3 stops answering after tick 2: the stall timeout ends the run as aborted."""
    fleet = InMemoryFleet(load_scenario("paper-n3"), "beta", "reach", 0, network(0, 0.0), stall_timeout=5.0)
    r3 = next(c for c in fleet.cores if c.name == "robot-3")
    real = r3.node.handle
    r3.node.handle = lambda ev, now: real(ev, now) if fleet.world_node.k <= 2 else []
    s = fleet.run()
    assert s["end"].startswith("aborted: no progress for 5 s") and s["ticks"] == 3


@pytest.mark.parametrize("pattern, key, ok", [
    ("robot/*/packet", "robot/3/packet", True), ("robot/*/packet", "robot/3/cmd", False),
    ("robot/2/delivered", "robot/2/delivered", True), ("robot/2/delivered", "robot/12/delivered", False),
    ("world/tick", "world/tick", True), ("world/tick", "world/tick/x", False),
    ("**", "robot/1/packet", True), ("**", "fleet/control", True), ("robot/**", "robot", True),
])
def test_key_expressions_match_as_zenoh_does(pattern: str, key: str, ok: bool) -> None:
    assert key_matches(pattern, key) is ok


# --- fleet sim is this driver: faults, late packets, authentication, the decode memo -------

@pytest.mark.parametrize("completeness", RULES)
@pytest.mark.parametrize("shield", SHIELDS)
@settings(max_examples=15, deadline=None)
@given(data=st.data(), seed=st.integers(0, 10**6))
def test_halts_rejoins_and_late_packets_agree_with_the_reference_model(completeness: str, shield: str,
                                                                       data, seed: int) -> None:
    """--halt/--rejoin carried out by the cores (a controller leaves the bus, a new one rejoins)
    give FleetSim's run: the same paths, halts, counts and verdict."""
    sc = data.draw(fleets())
    spec = data.draw(link_specs())
    halts, rejoins = data.draw(faults(sc))
    s = InMemoryFleet(sc, shield, completeness, seed, LossNetwork(seed, spec, deadline_s=1.0), max_ticks=120,
                      halts=halts, rejoins=rejoins).run()
    sim = FleetSim(sc, shield, LossNetwork(seed, spec, deadline_s=1.0), seed, completeness=completeness,
                   halts=halts, rejoins=rejoins)
    sim.run(120)
    assert_agree(s, sim)
    assert s["halted"] == sim.result.summary()["halted"]
    assert [h[:2] for h in s["halts"]] == sorted(([f.robot, f.tick] for f in halts if f.tick < s["ticks"]),
                                                 key=lambda h: (h[1], h[0]))


def test_fleet_sim_prints_the_reference_models_summary() -> None:
    """``simulate`` (what ``fleet sim`` runs) gives exactly the fields and values FleetSim gives."""
    from fleet.mission.results import Fault
    from fleet.runtime.sim import SIM_FIELDS, simulate
    sc = load_scenario("paper-n4")

    def net() -> LossNetwork:
        return LossNetwork(3, LinkSpec(drop=0.2, delay_s=0.8, jitter_s=0.4), deadline_s=1.0)

    for rule in RULES:
        halts, rejoins = (Fault(4, 6),), (Fault(4, 20),)
        s = simulate(sc, "beta", net(), 3, 300, completeness=rule, halts=halts, rejoins=rejoins)
        ref = FleetSim(sc, "beta", net(), 3, completeness=rule, halts=halts, rejoins=rejoins).run(300).summary()
        assert tuple(s) == SIM_FIELDS and s == ref


@pytest.mark.parametrize("shield", SHIELDS)
@pytest.mark.parametrize("after_command", [False, True])
def test_a_frozen_controller_is_halted_after_h_missed_commands_and_no_one_stalls(shield: str,
                                                                                after_command: bool) -> None:
    """``fleet sim --freeze``: robot 2's controller stops dead (its token stays) before its step of
    tick 5, or right after sending tick 5's command, so that tick's packet (and under alpha its
    digest) never comes.  The world goes on without the packet ``command_timeout`` after the tick
    (the relay delivers: a lost packet to the others), misses the next H commands and halts it;
    robot 2 moves no more.  Before the fix a controller frozen after its command stalled the
    lock-step run until the stall timeout, and under alpha any frozen controller did (the digest)."""
    from fleet.mission.results import Fault, Freeze
    sc = load_scenario("paper-n4")
    fleet = InMemoryFleet(sc, shield, "reach", 0, network(0, 0.0), max_ticks=60,
                          freezes=(Freeze(2, 5, after_command),))
    s = fleet.run()
    k_h = 5 + after_command + 3  # H = 3 commands missed in a row
    assert s["end"] == "max-ticks" and s["ticks"] == 60 and s["collisions"] == 0, s["end"]
    assert s["halted"] == {"2": k_h} and s["halts"] == [[2, k_h, "3 commands missed in a row"]]
    dead = InMemoryFleet(sc, shield, "reach", 0, network(0, 0.0), max_ticks=60, halts=(Fault(2, 5),)).run()
    got, before = s["paths"]["2"], dead["paths"]["2"]  # its cells up to tick 4, and tick 5's move
    assert got[:len(before)] == before and len(got) - len(before) <= after_command
    excused = [ln.text for _, ln in fleet.logs if "the relay goes on without them" in ln.text]
    assert excused == (["world: tick 5: no packet from robot(s) 2 2 s after the tick: the relay goes on "
                        "without them"] if after_command else [])


def test_a_robot_frozen_after_its_last_command_does_not_hold_the_end() -> None:
    """Frozen after the command of the last tick: the last delivery goes on without its packet
    ``command_timeout`` later (2 s on the fake clock), not at the stall timeout (found in review)."""
    from fleet.mission.results import Freeze
    fleet = InMemoryFleet(load_scenario("paper-n4"), "beta", "reach", 0, network(0, 0.0), max_ticks=10,
                          freezes=(Freeze(2, 9, True),))
    s = fleet.run()
    assert s["end"] == "max-ticks" and s["ticks"] == 10 and fleet.now < 5.0
    assert [ln.text for n, ln in fleet.logs if n == "world" and "no packet" in ln.text] == [
        "world: tick 9: no packet from robot(s) 2 2 s after the tick: the relay goes on without them"]


@pytest.mark.parametrize("freeze, halts, rejoins, halted", [
    ((2, 0), ((2, 1),), (), {"2": 1}),          # told during tick 0, halted from 1 (not at 0)
    ((2, 0), ((2, 0),), ((2, 5),), {}),         # the halt at 0 takes the controller: the freeze is moot
    ((2, 4), ((2, 2),), ((2, 3),), {"2": 7}),   # a freeze after a rejoin is the new controller's
])
def test_freezes_with_halts_and_rejoins(freeze, halts, rejoins, halted) -> None:
    from fleet.mission.results import Fault, Freeze
    sc = load_scenario("paper-n4")
    s = InMemoryFleet(sc, "beta", "reach", 0, network(0, 0.0), max_ticks=80, freezes=(Freeze(*freeze),),
                      halts=tuple(Fault(*h) for h in halts), rejoins=tuple(Fault(*r) for r in rejoins)).run()
    assert s["halted"] == halted and s["collisions"] == 0
    if not halted:  # as if never frozen
        ref = InMemoryFleet(sc, "beta", "reach", 0, network(0, 0.0), max_ticks=80,
                            halts=tuple(Fault(*h) for h in halts), rejoins=tuple(Fault(*r) for r in rejoins)).run()
        assert s["paths"] == ref["paths"] and s["arrived"] == ref["arrived"]


def test_a_freeze_at_the_halt_tick_is_the_halt() -> None:
    """A controller frozen before its step of tick k and halted at k is ``--halt j@k``: the same
    run (the world hears of it one message earlier, within the same tick)."""
    from fleet.mission.results import Fault, Freeze
    sc = load_scenario("paper-n4")
    a = InMemoryFleet(sc, "beta", "reach", 2, network(2, 0.3), max_ticks=120, halts=(Fault(3, 7),)).run()
    b = InMemoryFleet(sc, "beta", "reach", 2, network(2, 0.3), max_ticks=120, halts=(Fault(3, 7),),
                      freezes=(Freeze(3, 7),)).run()
    assert a["halted"] == b["halted"] == {"3": 7}
    assert {k: a[k] for k in AGREE + ("paths",)} == {k: b[k] for k in AGREE + ("paths",)}


def test_a_robot_halted_for_good_does_not_end_the_run_early() -> None:
    """fleet sim's rule: a halted robot neither ends nor holds the run; it ticks to --max-ticks."""
    from fleet.mission.results import Fault
    s = InMemoryFleet(load_scenario("paper-n4"), "beta", "reach", 0, network(0, 0.2), max_ticks=150,
                      halts=(Fault(4, 5),)).run()
    assert s["ticks"] == 150 and s["end"] == "max-ticks" and s["halted"] == {"4": 5}
    assert s["arrived"] == [True, True, True, False] and s["collisions"] == 0


@pytest.mark.parametrize("scheme", ["hmac", "ed25519"])
def test_authentication_changes_nothing_but_the_envelopes(scheme: str, tmp_path) -> None:
    """--auth: every core seals and checks; the run, and every recorded message but the sealed
    inbox contents, the tallies and the summary, are those of the run without it."""
    from recordings.reader import scan
    from recordings.writer import McapRecorder, run_metadata
    sc = load_scenario("paper-n4")
    got = {}
    for a in ("none", scheme):
        net = LossNetwork(1, LinkSpec(drop=0.3, duplicate=0.2, delay_s=0.8, jitter_s=0.4), deadline_s=1.0)
        w = McapRecorder(tmp_path / f"{a}.mcap", run_metadata(sc, "beta", 1, net, "fleet sim"), sc.source)
        s = InMemoryFleet(sc, "beta", "reach", 1, net, recorder=w, auth_scheme=a).run()
        msgs = [(m.topic, m.data) for m in scan(tmp_path / f"{a}.mcap").messages]
        got[a] = (s, [m for m in msgs if not m[0].endswith(("rejected", "delivered", "summary"))
                      and not m[0].startswith("foxglove/")])  # derived, stamped with log times
    (plain, plain_msgs), (sealed, sealed_msgs) = got["none"], got[scheme]
    for k in AGREE:
        assert sealed[k] == plain[k], k
    assert sealed_msgs == plain_msgs
    assert sealed["auth"]["scheme"] == scheme and sealed["auth"]["rejected_total"] == {}
    assert sealed["auth"]["duplicates"] > 0  # the relay's duplicates pass, counted apart


def test_every_payload_is_decoded_once() -> None:
    """The shared memo: each robot packet is decoded once, not by the relay, the world and every
    receiver; every other read of it is a hit."""
    sc = load_scenario("warehouse-large")
    fleet = InMemoryFleet(sc, "beta", "reach", 0, network(0, 0.0))
    memo, decoded = fleet.memo, []
    real = memo._get  # the slow path: a payload the memo does not hold yet

    def counting(gens, data, fn):
        decoded.append(fn.__name__)
        return real(gens, data, fn)
    memo._get = counting
    s = fleet.run()
    n = len(sc.robots)
    packets = decoded.count("decode_packet")
    assert s["all_arrived"] and s["packets_withheld"] == 0
    assert packets == s["packets_sent"] // (n - 1)  # one decode per packet sent
    assert memo.hits >= packets * n  # the relay's or the world's read, and each receiver's


@given(st.one_of(st.binary(max_size=64), st.builds(lambda t, h: protocol.encode(protocol.Tick(t, 0.0, h)),
                                                    st.integers(-5, 10**6),
                                                    st.lists(st.tuples(st.integers(0, 9), st.integers(0, 99)),
                                                             max_size=3).map(tuple))))
@settings(max_examples=200, deadline=None)
def test_the_memo_decodes_as_the_codec_does(data: bytes) -> None:
    """Same message or the same error, on the first read and on every later one."""
    memo = protocol.DecodeMemo(max_entries=2)
    for _ in range(3):
        try:
            want = protocol.decode(data)
        except protocol.MessageError as exc:
            with pytest.raises(protocol.MessageError, match=re.escape(str(exc))):
                memo.message(data)
        else:
            assert memo.message(data) == want


def test_the_memo_is_bounded_and_keeps_only_shareable_messages() -> None:
    memo = protocol.DecodeMemo(max_entries=4)
    for t in range(100):
        b = protocol.encode(protocol.Tick(t))
        assert memo.message(b) is memo.message(b)  # the second read is the first one's object
    assert len(memo._messages.new) + len(memo._messages.old) <= 8
    summary = protocol.encode(protocol.Summary({"ticks": 3}))
    assert memo.message(summary) is not memo.message(summary)  # holds a dict: never shared
