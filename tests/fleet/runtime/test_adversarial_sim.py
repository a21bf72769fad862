"""Adversarial fleet runs with an independent invariant checker (does not reuse fleet.safety.monitor).

Random maps up to 8 x 8 with high robot density (up to every free cell of the component occupied),
random target headings, Bernoulli loss 0-0.95, Gilbert-Elliott bursts, duplication, late packets and
asymmetric per-link cuts (``LossNetwork.set_link``).  Two drivers:

* :class:`fleet.runtime.sim.FleetSim` stepped tick by tick (``step_all``), comparing ``sim.states`` before
  and after and reading the packets actually delivered (``sim.pending``) and sent;
* an own lock-step loop in which a commanded motion may *not happen* (the robot stays): the runtime
  then withholds that tick's packet (robot_agent/process.py) and the next step resyncs from the
  sensed state.

The checker (:func:`check_tick`) asserts per tick, from ground truth only: no two robots in one cell;
a mover made exactly one translation along its heading into a free cell that no robot occupied at
the start of the tick (so no swap, no following); nobody translates at tick 0; a mover had exactly
one packet of tick k-1 from every other robot among the packets delivered to it (completeness); it
entered the next cell of the packet it broadcast at tick k-1 (commitment); it did not enter a cell
another robot announced or blocked in its packet of tick k-1; robot centres stay >= 2 r_d apart along
the straight-line motion; every broadcast packet tells the truth about its sender's cell and heading.

Some tests reproduce real bugs found in review and fixed since; a strict xfail marks what is still open.
"""
from __future__ import annotations

import math
import random
from dataclasses import dataclass, field, replace

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import fleet.runtime.sim
from fleet.mission.configs import robot_configs
from fleet.mission.scenario import RobotSpec, Scenario, load_scenario, validate
from fleet.mission.scenario import largest_component as scenario_largest_component
from fleet.runtime.sim import FleetSim
from netem.loss import LinkSpec, LossNetwork
from robot_agent.abstraction import Input, intended
from robot_agent.grid import GridMap, heading_vector
from robot_agent.packet import assemble_inbox
from robot_agent.rng import tick_rng
from robot_agent.step import RobotState, step

# ---------------------------------------------------------------------------------------------
# scenarios and networks
# ---------------------------------------------------------------------------------------------

def largest_component(grid: GridMap) -> list:
    return sorted(scenario_largest_component(grid))


def make_scenario(seed: int, w: int, h: int, obstacle_ratio: float, density: float,
                  heading_ratio: float, max_robots: int = 14) -> Scenario:
    """Distinct starts and targets in the largest component; ``density`` of its cells are robots."""
    rng = random.Random(seed)
    cells = [(x, y) for y in range(h) for x in range(w)]
    k = min(int(len(cells) * obstacle_ratio), len(cells) - 1)
    grid = GridMap(w, h, frozenset(rng.sample(cells, k)))
    comp = largest_component(grid)
    n = max(1, min(max_robots, len(comp), round(density * len(comp))))
    starts, targets = rng.sample(comp, n), rng.sample(comp, n)
    specs = tuple(RobotSpec(i + 1, s, rng.randrange(4), t,
                            rng.randrange(4) if rng.random() < heading_ratio else None)
                  for i, (s, t) in enumerate(zip(starts, targets)))
    sc = Scenario("adversarial", grid, specs)
    validate(sc)
    return sc


@st.composite
def scenarios(draw) -> Scenario:
    return make_scenario(draw(st.integers(0, 2 ** 32 - 1)), draw(st.integers(1, 8)), draw(st.integers(1, 8)),
                         draw(st.sampled_from([0.0, 0.1, 0.2, 0.3, 0.45])), draw(st.floats(0.0, 1.0)),
                         draw(st.sampled_from([0.0, 0.5, 1.0])))


@st.composite
def link_specs(draw) -> LinkSpec:
    kind = draw(st.sampled_from(["bernoulli", "ge", "late"]))
    dup = draw(st.sampled_from([0.0, 0.0, 0.1, 0.5]))
    if kind == "ge":
        p, r, bad, good = (draw(st.floats(0.0, 1.0)) for _ in range(4))
        return LinkSpec(ge=(p, r, bad, good * 0.2), duplicate=dup)
    if kind == "late":
        return LinkSpec(drop=draw(st.floats(0.0, 0.5)), delay_s=0.05, jitter_s=0.1, duplicate=dup)
    return LinkSpec(drop=draw(st.sampled_from([0.0, 0.01, 0.1, 0.3, 0.5, 0.8, 0.95])), duplicate=dup)


def network(draw, sc: Scenario, seed: int) -> LossNetwork:
    net = LossNetwork(seed, draw(link_specs()), deadline_s=0.1)
    ids = list(sc.roster)
    if len(ids) >= 2:
        for _ in range(draw(st.integers(0, 4))):
            a, b = draw(st.sampled_from(ids)), draw(st.sampled_from(ids))
            if a != b:  # one direction only: i hears j, j does not hear i
                net.set_link(a, b, draw(st.sampled_from([LinkSpec(drop=1.0), LinkSpec(drop=0.9)])) if draw(
                    st.booleans()) else draw(link_specs()))
    return net


# ---------------------------------------------------------------------------------------------
# the independent checker
# ---------------------------------------------------------------------------------------------

@dataclass
class Tally:
    ticks: int = 0
    translations: int = 0
    problems: list = field(default_factory=list)


def check_tick(sc: Scenario, k: int, before: dict, after: dict, delivered: dict, sent_prev: dict,
               sent_now: dict, t: Tally, strict_commitment: bool = True, blocked_free: bool = False) -> None:
    """``before``/``after``: robot -> true (cell, heading) at the start of tick k / k+1; ``delivered``:
    robot -> raw packets delivered for tick k; ``sent_prev``/``sent_now``: robot -> packet actually
    broadcast at tick k-1 / k (absent when none was)."""
    bad = t.problems.append
    roster = sc.roster
    cells = {i: s[0] for i, s in after.items()}
    if len(set(cells.values())) != len(cells):
        bad((k, "two robots in one cell", cells))
    occupied = {s[0]: i for i, s in before.items()}
    for i in roster:
        (c0, h0), (c1, h1) = before[i], after[i]
        if c0 == c1:
            if (h1 - h0) % 4 == 2:
                bad((k, "half turn in one tick", i))
            continue
        t.translations += 1
        dx, dy = heading_vector(h0)
        if h1 != h0 or c1 not in ((c0[0] + dx, c0[1] + dy), (c0[0] - dx, c0[1] - dy)):
            bad((k, "not a single translation", i, c0, c1))
        if not sc.grid.is_free(c1):
            bad((k, "entered an obstacle", i, c1))
        if c1 in occupied:
            bad((k, "entered a cell occupied at the start of the tick", i, occupied[c1], c1))
        if k == 0:
            bad((k, "translated at tick 0", i))
            continue
        mine = sent_prev.get(i)
        if strict_commitment and (mine is None or mine.next_cell != c1):
            bad((k, "entered a cell its packet of tick k-1 did not announce", i, c1, mine and mine.next_cell))
        for j in roster:
            if j == i:
                continue
            got = [p for p in delivered[i] if p.sender == j and p.tick == k - 1]
            if len(got) != 1:
                bad((k, "translated without exactly one packet of tick k-1 from", i, j, len(got)))
            pj = sent_prev.get(j)
            if pj is not None and c1 in pj.blocked:
                bad((k, "entered a cell blocked by", i, j, c1))
            if pj is not None and c1 == pj.next_cell:
                bad((k, "entered a cell announced by", i, j, c1))
    limit = 2 * sc.r_d
    ids = list(roster)
    for s in (0.0, 0.25, 0.5, 0.75, 1.0):
        pos = {}
        for i in ids:
            a, b = sc.grid.centre(before[i][0]), sc.grid.centre(after[i][0])
            pos[i] = (a[0] + s * (b[0] - a[0]), a[1] + s * (b[1] - a[1]))
        for x in range(len(ids)):
            for y in range(x + 1, len(ids)):
                d = math.dist(pos[ids[x]], pos[ids[y]])
                if d < limit - 1e-12:
                    bad((k, "centre distance below 2 r_d", ids[x], ids[y], d))
    for i, p in sent_now.items():
        if (p.sender, p.tick, p.cell, p.heading) != (i, k, after[i][0], after[i][1]):
            bad((k, "untruthful packet", i, p))
    if blocked_free:  # Def. 10: nobody blocks a cell another robot stands on
        for i, p in sent_now.items():
            for j in roster:
                if j != i and cells[j] in p.blocked:
                    bad((k, "robot stands in a cell blocked by another", j, i, cells[j]))
    t.ticks += 1


def run_checked_sim(sc: Scenario, shield: str, net: LossNetwork, seed: int, ticks: int,
                    blocked_free: bool = False, **params) -> tuple[FleetSim, Tally]:
    params.setdefault("completeness", "strict")  # the checker below is the strict contract's
    sim = FleetSim(sc, shield, net, seed, **params)
    t, sent_prev = Tally(), {}
    for k in range(ticks):
        before = {i: s.state for i, s in sim.states.items()}
        delivered = {i: list(sim.pending.get(k, {}).get(i, ())) for i in sc.roster}
        results = sim.step_all()
        after = {i: s.state for i, s in sim.states.items()}
        sent_now = {i: r.packet for i, r in results.items()}
        check_tick(sc, k, before, after, delivered, sent_prev, sent_now, t, blocked_free=blocked_free)
        sent_prev = sent_now
        if all(sim.cfgs[i].controller.at_goal(sim.states[i].state) for i in sc.roster):
            break
    return sim, t


def run_with_motion_failures(sc: Scenario, shield: str, net: LossNetwork, seed: int, ticks: int,
                             fail_prob: float, strict_commitment: bool, blocked_free: bool = False,
                             **params) -> tuple[Tally, int]:
    """Own lock-step loop: a commanded motion fails with ``fail_prob`` and that packet is withheld."""
    params.setdefault("completeness", "strict")
    cfgs = robot_configs(sc, shield, **params)
    states = {r.robot_id: RobotState.initial(r.start, r.heading) for r in sc.robots}
    actual = {r.robot_id: (r.start, r.heading) for r in sc.robots}
    delivered: dict = {i: [] for i in sc.roster}
    fail = random.Random(f"motion:{seed}")
    t, sent_prev, withheld = Tally(), {}, 0
    for k in range(ticks):
        results = {i: step(cfgs[i], states[i], assemble_inbox(i, k, sc.roster, delivered[i]).packets,
                           actual[i], tick_rng(seed, i, k)) for i in sc.roster}
        after = {i: (r.state.state if r.applied is Input.STAY or fail.random() >= fail_prob else actual[i])
                 for i, r in results.items()}
        sent_now = {i: r.packet for i, r in results.items() if after[i] == r.state.state}
        withheld += len(results) - len(sent_now)
        check_tick(sc, k, actual, after, delivered, sent_prev, sent_now, t, strict_commitment, blocked_free)
        nxt: dict = {i: [] for i in sc.roster}
        for i, p in sent_now.items():
            for j in sc.roster:
                if j != i:
                    nxt[j].extend([p] * net.decide(i, j).copies)
        delivered, sent_prev, actual = nxt, sent_now, after
        states = {i: r.state for i, r in results.items()}
    return t, withheld


# ---------------------------------------------------------------------------------------------
# property tests
# ---------------------------------------------------------------------------------------------

@settings(max_examples=150, deadline=None)
@given(sc=scenarios(), seed=st.integers(0, 10 ** 6), shield=st.sampled_from(["alpha", "beta"]), data=st.data())
def test_fleet_sim_keeps_every_invariant_under_adversarial_networks(sc, seed, shield, data) -> None:
    net = network(data.draw, sc, seed)
    params = data.draw(st.sampled_from([{}, {"patience": 1, "trigger_prob": 1.0, "accept_prob": 1.0},
                                        {"patience": 2, "trigger_prob": 0.9, "yield_hold": 3}]))
    sim, t = run_checked_sim(sc, shield, net, seed, 80, **params)
    assert sim.result.violations == []
    assert t.problems == []


@settings(max_examples=100, deadline=None)
@given(sc=scenarios(), seed=st.integers(0, 10 ** 6), shield=st.sampled_from(["alpha", "beta"]),
       fail_prob=st.sampled_from([0.05, 0.3, 0.7]), data=st.data())
def test_motions_that_do_not_happen_keep_the_fleet_safe(sc, seed, shield, fail_prob, data) -> None:
    """Safety under failed motions (the commitment-to-a-sent-packet contract is tested below)."""
    net = network(data.draw, sc, seed)
    t, _ = run_with_motion_failures(sc, shield, net, seed, 80, fail_prob, strict_commitment=False)
    assert t.problems == []


# ---------------------------------------------------------------------------------------------
# deterministic edge cases
# ---------------------------------------------------------------------------------------------

def corridor_scenario() -> Scenario:
    grid = GridMap.from_rows(["......", ".@@@@.", "......"])
    specs = (RobotSpec(1, (0, 0), 0, (5, 2)), RobotSpec(2, (5, 0), 2, (0, 2)),
             RobotSpec(3, (2, 2), 0, (3, 0), 1), RobotSpec(4, (0, 2), 3, (4, 0)))
    return Scenario("ring", grid, specs)


def test_single_robot_arrives_and_never_moves_at_tick_0() -> None:
    sc = Scenario("n1", GridMap.from_rows(["...", ".@.", "..."]), (RobotSpec(1, (0, 0), 0, (2, 2), 3),))
    sim, t = run_checked_sim(sc, "beta", LossNetwork(0, LinkSpec(drop=0.9)), 0, 50)
    assert t.problems == [] and sim.result.violations == []
    assert sim.cfgs[1].controller.at_goal(sim.states[1].state)


def test_fully_packed_component_never_translates() -> None:
    grid = GridMap.from_rows(["...", "...", "..@"])
    free = grid.free_cells()
    rng = random.Random(3)
    targets = rng.sample(free, len(free))
    sc = Scenario("packed", grid, tuple(RobotSpec(i + 1, s, rng.randrange(4), tg)
                                        for i, (s, tg) in enumerate(zip(free, targets))))
    for shield in ("alpha", "beta"):
        sim, t = run_checked_sim(sc, shield, LossNetwork(1), 1, 60)
        assert t.problems == [] and t.translations == 0 and sim.result.violations == []


@pytest.mark.parametrize("cut", ["all", "deaf", "mute"])
def test_total_loss_on_some_links_stops_exactly_the_robots_that_cannot_hear_everyone(cut: str) -> None:
    sc = corridor_scenario()
    net = LossNetwork(5)
    for a in sc.roster:
        for b in sc.roster:
            if a != b and (cut == "all" or (cut == "deaf" and b == 1) or (cut == "mute" and a == 1)):
                net.set_link(a, b, LinkSpec(drop=1.0))
    sim, t = run_checked_sim(sc, "beta", net, 5, 120)
    assert t.problems == [] and sim.result.violations == []
    moved = {i for i, p in sim.result.paths.items() if len(p) > 1}
    if cut == "all":
        assert moved == set()
    elif cut == "deaf":  # robot 1 hears nobody: it never translates, the others may
        assert 1 not in moved
    else:  # nobody hears robot 1: only robot 1 may translate
        assert moved <= {1}


def test_asymmetric_link_i_hears_j_but_j_does_not_hear_i() -> None:
    sc = corridor_scenario()
    net = LossNetwork(2)
    net.set_link(1, 2, LinkSpec(drop=1.0))  # robot 2 never hears robot 1
    sim, t = run_checked_sim(sc, "beta", net, 2, 200)
    assert t.problems == [] and sim.result.violations == []
    assert len(sim.result.paths[2]) == 1  # robot 2 never translates
    assert len(sim.result.paths[1]) > 1  # robot 1 (which hears everyone) still moves


def test_gilbert_elliott_bursts_and_duplicates_on_a_dense_map() -> None:
    for seed in range(6):
        sc = make_scenario(seed, 6, 6, 0.1, 0.6, 0.5)
        net = LossNetwork(seed, LinkSpec(ge=(0.2, 0.2, 1.0, 0.05), duplicate=0.3))
        sim, t = run_checked_sim(sc, "beta", net, seed, 120)
        assert t.problems == [] and sim.result.violations == [], seed


# ---------------------------------------------------------------------------------------------
# bugs found in review, fixed: these now guard against regressions
# ---------------------------------------------------------------------------------------------

def _lossy_fleet_blocked_cells(seeds) -> list:
    found = []
    for seed in seeds:
        sc = make_scenario(seed, 6, 6, 0.15, 0.35, 0.0)
        _sim, t = run_checked_sim(sc, "beta", LossNetwork(seed, LinkSpec(drop=0.3)), seed, 150, blocked_free=True)
        found += [(seed, p) for p in t.problems]
    return found


def test_no_robot_ever_stands_in_a_cell_blocked_by_another_robot() -> None:
    assert _lossy_fleet_blocked_cells(range(12)) == []


def test_motion_failures_never_lead_to_a_translation_without_a_sent_announcement() -> None:
    problems = []
    for seed in range(8):
        sc = make_scenario(seed, 5, 5, 0.1, 0.3, 0.0)
        t, withheld = run_with_motion_failures(sc, "beta", LossNetwork(seed, LinkSpec(drop=0.05)), seed, 120,
                                               0.2, strict_commitment=True)
        assert withheld > 0
        problems += t.problems
    assert problems == []


def test_the_online_monitor_catches_a_robot_that_misreports_its_inbox(monkeypatch) -> None:
    real = fleet.runtime.sim.step

    def overconfident(cfg, state, inbox, sensed, rng, *news):
        """Drives into its announced cell when only the inbox was incomplete, and hides the dropout."""
        r = real(cfg, state, inbox, sensed, rng, *news)
        u = r.controller_input
        if r.reason == "incomplete" and u.is_translation and intended(sensed, u)[0] == state.announced:
            nxt = intended(sensed, u)
            return replace(r, applied=u, dropout=False, state=replace(r.state, cell=nxt[0], heading=nxt[1]))
        return r

    monkeypatch.setattr(fleet.runtime.sim, "step", overconfident)
    sc = corridor_scenario()
    sim, t = run_checked_sim(sc, "beta", LossNetwork(4, LinkSpec(drop=0.5)), 4, 60)
    assert any("exactly one packet" in p[1] for p in t.problems)  # the independent checker sees it
    assert any(v.kind == "translation with an incomplete inbox" for v in sim.result.violations)


def test_a_zero_radius_scenario_is_rejected_or_still_collision_free() -> None:
    sc = Scenario("points", GridMap.from_rows(["....."]),
                  (RobotSpec(1, (0, 0), 0, (4, 0)), RobotSpec(2, (4, 0), 2, (0, 0))), r_d=0.0, e=0.0)
    try:
        validate(sc)
    except Exception:
        return  # rejected: fine
    sim, t = run_checked_sim(sc, "beta", LossNetwork(0), 0, 30)
    assert sim.result.violations == [] and t.problems == []


# ---------------------------------------------------------------------------------------------
# liveness of shield beta (drop 0): minimal deadlocks found in review
# ---------------------------------------------------------------------------------------------

def arrivals(rows, robots, seeds=range(10), ticks=1000) -> list[bool]:
    grid = GridMap.from_rows(rows)
    sc = Scenario("live", grid, tuple(RobotSpec(i + 1, *r) for i, r in enumerate(robots)))
    validate(sc)
    out = []
    for seed in seeds:
        res = FleetSim(sc, "beta", LossNetwork(seed), seed).run(ticks)
        assert res.violations == []
        out.append(res.all_arrived)
    return out


def test_goal_parked_robot_at_the_mouth_of_a_dead_end_lets_the_other_robot_in() -> None:
    # y3 ..   robot 1 at (0, 1) facing south must reach the dead end (1, 0),
    # y2 ..   reachable only through (0, 0) where robot 2 is parked at its goal.
    # y1 .@   Solvable: 1 waits in the 2x2 room, 2 steps up into it, 1 passes, 2 returns.
    # y0 ..
    assert all(arrivals(["..", "..", ".@", ".."], [((0, 1), 3, (1, 0)), ((0, 0), 3, (0, 0))]))


PING_PONG_ROWS = ["@....", "..@@.", ".@...", "....."]
PING_PONG_ROBOTS = [((3, 3), 1, (1, 2)), ((1, 3), 1, (1, 3)), ((0, 1), 3, (0, 1))]


@pytest.mark.xfail(strict=True, reason="LIVENESS (slow, not a deadlock): two goal-parked robots guard the "
                   "only entrances ((1, 3) and, via the pocket (0, 2), (0, 1)) of robot 1's goal (1, 2); robot 2 "
                   "yields into the pocket behind the goal, then robots 1 and 2 yield to each other in turn "
                   "until the random draws break the cycle: seed 3 needs 1,819 ticks "
                   "(test_the_yield_ping_pong_is_slow_not_a_deadlock)")
def test_goal_between_two_parked_robots() -> None:
    assert all(arrivals(PING_PONG_ROWS, PING_PONG_ROBOTS))


def test_the_yield_ping_pong_is_slow_not_a_deadlock() -> None:
    """Why the xfail above fails: one seed of ten needs more than its 1,000 ticks, and every seed
    arrives given 2,000. The ping-pong is a cycle that beta's random draws leave with some
    probability each round, not a trap: over 2,000 seeds every run arrives (docs/assurance.md,
    "Liveness findings"). So no state such a run visits is stuck in the sense of ``fleet check``'s
    liveness report (no resolution reaches all arrived): the run's own continuation is one."""
    assert arrivals(PING_PONG_ROWS, PING_PONG_ROBOTS) == [True] * 3 + [False] + [True] * 6
    assert all(arrivals(PING_PONG_ROWS, PING_PONG_ROBOTS, ticks=2000))


def test_the_built_in_ping_pong_scenario_is_this_one() -> None:
    """``fleet sim --scenario goal-between-parked --seed 3`` reproduces the slow run from the CLI."""
    sc = load_scenario("goal-between-parked")
    assert sc.grid == GridMap.from_rows(PING_PONG_ROWS)
    assert [(r.start, r.heading, r.target) for r in sc.robots] == PING_PONG_ROBOTS
