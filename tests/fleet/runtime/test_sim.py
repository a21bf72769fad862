"""The in-process simulation: safety invariants (property), reproduction of Section V, determinism."""
from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from strategies import fleets

from fleet.mission.scenario import Scenario, load_scenario
from fleet.runtime.sim import FleetSim
from netem.loss import LinkSpec, LossNetwork

RULES = ["reach", "strict"]


def run(sc: Scenario, shield: str, drop: float, seed: int, max_ticks: int = 1000, sink=None,
        completeness: str = "reach"):
    return FleetSim(sc, shield, LossNetwork(seed, LinkSpec(drop=drop)), seed, sink=sink,
                    completeness=completeness).run(max_ticks)


@pytest.mark.parametrize("completeness", RULES)
@pytest.mark.parametrize("shield", ["alpha", "beta"])
@settings(max_examples=60, deadline=None)
@given(sc=fleets(), drop=st.sampled_from([0.0, 0.1, 0.3, 0.5, 0.9]), seed=st.integers(0, 10**6))
def test_no_invariant_is_ever_violated(completeness: str, shield: str, sc: Scenario, drop: float,
                                       seed: int) -> None:
    res = run(sc, shield, drop, seed, max_ticks=150, completeness=completeness)
    assert res.violations == []


@pytest.mark.parametrize("completeness", RULES)
@given(sc=fleets(), seed=st.integers(0, 10**6))
@settings(max_examples=30, deadline=None)
def test_ge_duplication_and_per_link_cuts_keep_the_invariants(completeness: str, sc: Scenario,
                                                              seed: int) -> None:
    net = LossNetwork(seed, LinkSpec(ge=(0.1, 0.3, 0.8, 0.05), duplicate=0.2))
    if len(sc.robots) >= 2:
        net.set_link(2, 1, LinkSpec(drop=1.0))
    res = FleetSim(sc, "beta", net, seed, completeness=completeness).run(150)
    assert res.violations == []


@pytest.mark.parametrize("completeness", RULES)
def test_paper_n3_alpha_ends_in_the_section_vb_head_on_deadlock(completeness: str) -> None:
    sc = load_scenario("paper-n3")
    sim = FleetSim(sc, "alpha", LossNetwork(0), 0, completeness=completeness)
    res = sim.run(1000)
    assert res.violations == [] and res.deadlock and res.cycle and not res.all_arrived
    assert res.arrived == [True, False, False]
    # MR2 at (0.0, -0.2) and MR3 at (0.0, -0.6), both announcing (0.0, -0.4), both holding
    mr2, mr3 = sim.states[2], sim.states[3]
    assert sc.grid.centre(mr2.cell) == pytest.approx((0.0, -0.2))
    assert sc.grid.centre(mr3.cell) == pytest.approx((0.0, -0.6))
    assert mr2.announced == mr3.announced and sc.grid.centre(mr2.announced) == pytest.approx((0.0, -0.4))
    assert res.exit_status == 1


@pytest.mark.parametrize("completeness", RULES)
@pytest.mark.parametrize("drop", [0.1, 0.3])
def test_paper_n3_alpha_deadlocks_under_packet_loss_too(drop: float, completeness: str) -> None:
    res = run(load_scenario("paper-n3"), "alpha", drop, 1, max_ticks=400, completeness=completeness)
    assert res.violations == [] and not res.all_arrived and res.deadlock


@pytest.mark.parametrize("completeness", RULES)
@pytest.mark.parametrize("name", ["paper-n3", "paper-n4"])
@pytest.mark.parametrize("drop", [0.0, 0.1, 0.3])
def test_shield_beta_every_robot_arrives_for_50_seeds(name: str, drop: float, completeness: str) -> None:
    sc = load_scenario(name)
    failures = []
    for seed in range(50):
        res = run(sc, "beta", drop, seed, completeness=completeness)
        if res.violations or not res.all_arrived:
            failures.append((seed, res.summary()))
    assert failures == []


def test_narrow_passage_resolves_with_beta() -> None:
    sc = load_scenario("narrow-passage")
    for seed in range(20):
        res = run(sc, "beta", 0.1, seed)
        assert res.all_arrived and not res.violations, seed
        assert res.avoidance_trajectories >= 1
    assert not run(sc, "alpha", 0.0, 0).all_arrived  # Fig. 9: alpha alone deadlocks


def test_same_seed_same_run_and_different_seed_differs() -> None:
    sc = load_scenario("paper-n4")
    logs: list[list] = [[], [], []]
    for log, seed in zip(logs, (5, 5, 6)):
        run(sc, "beta", 0.3, seed, sink=lambda k, b, t, log=log: log.append((k, b, t)))
    assert logs[0] == logs[1]
    assert logs[0] != logs[2]


def test_summary_fields_and_counts() -> None:
    res = run(load_scenario("paper-n4"), "beta", 0.2, 3)
    s = res.summary()
    for key in ("scenario", "robots", "shield", "drop", "seed", "ticks", "arrived", "all_arrived", "collisions",
                "deadlock", "shield_overrides", "avoidance_trajectories", "packets_sent", "packets_dropped",
                "makespan", "sum_of_costs"):
        assert key in s
    assert s["packets_sent"] == s["ticks"] * 4 * 3
    assert 0.1 < s["packets_dropped"] / s["packets_sent"] < 0.3
    assert s["makespan"] == max(res.arrival_tick.values()) <= s["ticks"]
    assert s["sum_of_costs"] >= s["makespan"]


def test_per_link_cut_stops_the_receiver_translating_under_strict() -> None:
    sc = load_scenario("paper-n3")
    net = LossNetwork(0)
    net.set_link(2, 1, LinkSpec(drop=1.0))
    sim = FleetSim(sc, "beta", net, 0, completeness="strict")
    res = sim.run(200)
    assert res.paths[1] == [sc.robots[0].start] and res.violations == []
    assert sim.last_reason[1] == "incomplete"  # robot 1 waits for news that never comes


def test_per_link_cut_under_reach_lets_the_receiver_move_outside_the_reach_set() -> None:
    """Under reach, robot 1 never hears robot 2, so R_2 grows by one cell a tick from MR2's start
    (the virtual packet): robot 1 moves only while its next cell is farther than the age."""
    from robot_agent.reach import reach_table
    sc = load_scenario("paper-n3")
    net = LossNetwork(0)
    net.set_link(2, 1, LinkSpec(drop=1.0))
    sim = FleetSim(sc, "beta", net, 0)
    start2 = sc.robots[1].start
    dist = reach_table(sc.grid).distance
    moves = []
    for _ in range(60):
        before = sim.sensed[1][0]
        k = sim.tick
        sim.step_all()
        after = sim.sensed[1][0]
        if after != before:
            moves.append((k, after))
    # R_2(k) = Ball(start_2, a) with a = (k - 1) - (-1) = k: every entered cell lies outside it
    assert moves and sim.result.violations == []
    assert all(dist(start2, c) > k for k, c in moves), moves


@st.composite
def link_specs(draw) -> LinkSpec:
    ge = draw(st.one_of(st.none(), st.tuples(*(st.sampled_from([0.0, 0.05, 0.3, 0.8, 1.0]),) * 4)))
    return LinkSpec(drop=draw(st.sampled_from([0.0, 0.1, 0.3, 0.5, 0.8, 0.95])), ge=ge,
                    delay_s=draw(st.sampled_from([0.0, 0.5, 0.9, 1.5])),
                    jitter_s=draw(st.sampled_from([0.0, 0.4, 1.0, 2.5])),
                    duplicate=draw(st.sampled_from([0.0, 0.2])))


@st.composite
def faults(draw, sc: Scenario) -> tuple:
    from fleet.mission.results import Fault
    halts, rejoins = [], []
    for r in sc.robots:
        if draw(st.integers(0, 3)) == 0:
            k = draw(st.integers(0, 40))
            halts.append(Fault(r.robot_id, k))
            if draw(st.booleans()):
                rejoins.append(Fault(r.robot_id, k + draw(st.integers(1, 30))))
    return tuple(halts), tuple(rejoins)


@pytest.mark.parametrize("completeness", RULES)
@pytest.mark.parametrize("shield", ["alpha", "beta"])
@settings(max_examples=40, deadline=None)
@given(data=st.data(), seed=st.integers(0, 10**6))
def test_loss_bursts_delay_reordering_duplicates_halts_and_rejoins_keep_the_invariants(
        completeness: str, shield: str, data, seed: int) -> None:
    """Late packets arrive out of order (jitter beyond the tick), robots halt and rejoin."""
    sc = data.draw(fleets())
    net = LossNetwork(seed, data.draw(link_specs()), deadline_s=1.0)
    halts, rejoins = data.draw(faults(sc))
    sim = FleetSim(sc, shield, net, seed, completeness=completeness, halts=halts, rejoins=rejoins)
    res = sim.run(120)
    assert res.violations == []
    assert sim.net.keep_late is (completeness == "reach")
    if net.default.delay_s > 1.0:  # every packet that is not lost misses its tick
        if completeness == "reach":  # ... and still arrives: only the lost ones count as dropped
            assert res.packets_late + res.packets_dropped == res.packets_sent
        else:  # ... and is lost to strict
            assert res.packets_dropped == res.packets_sent


def test_delay_and_jitter_make_packets_late_in_fleet_sim_as_in_fleet_run() -> None:
    """--delay 0.8 --jitter 0.4 with 1 s ticks: about half the packets miss the next tick."""
    sc = load_scenario("paper-n4")
    for rule in RULES:
        res = FleetSim(sc, "beta", LossNetwork(0, LinkSpec(delay_s=0.8, jitter_s=0.4), deadline_s=1.0), 0,
                       completeness=rule).run(400)
        assert res.violations == [] and res.all_arrived
        assert 0.35 < res.packets_late / res.packets_sent < 0.65
        assert (res.packets_dropped == res.packets_late) is (rule == "strict")  # strict: late is lost


def test_a_halted_robot_is_passed_and_a_rejoined_one_arrives() -> None:
    from fleet.mission.results import Fault
    sc = load_scenario("paper-n4")
    sim = FleetSim(sc, "beta", LossNetwork(0, LinkSpec(drop=0.2)), 0, halts=(Fault(4, 5),), rejoins=(Fault(4, 40),))
    res = sim.run(600)
    assert res.violations == [] and res.all_arrived and res.halted == {}
    halted = FleetSim(sc, "beta", LossNetwork(0, LinkSpec(drop=0.2)), 0, halts=(Fault(4, 5),))
    res2 = halted.run(300)
    assert res2.violations == [] and res2.halted == {4: 5}
    assert res2.arrived[:3] == [True, True, True] and not res2.arrived[3]
