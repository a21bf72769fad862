"""The ``reach`` completeness rule in the core (docs/semantics.md 3a, 3b): memory, reach sets, check.

Hand cases pin the rule at ages 0, 1, 2 and at saturation; property tests check, for arbitrary
memories, that every translation leaves every reach set alone, against a brute-force BFS written
here (independent of ``robot_agent.reach``).
"""
from __future__ import annotations

import random
from collections import deque

import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from strategies import grids

from robot_agent.abstraction import Input, intended
from robot_agent.grid import GridMap
from robot_agent.memory import TickNews, reach_view, update_memory, virtual_packet
from robot_agent.packet import Packet, encode_packet
from robot_agent.reach import reach_set, reach_table
from robot_agent.step import BETA, RobotConfig, RobotState, step

CORRIDOR = GridMap.from_rows(["........"])  # 8 x 1: (0, 0) .. (7, 0)


class Never(random.Random):
    def random(self) -> float:
        return 0.999999


def pkt(sender: int, tick: int, cell, nxt=None, blocked=(), heading=0, path=()) -> Packet:
    return Packet(sender, tick, tick + 1, cell, heading, nxt or cell, tuple(blocked), tuple(path))


def brute_ball(grid: GridMap, c, a: int) -> set:
    if not grid.is_free(c):
        return set()
    seen, q = {c: 0}, deque([c])
    while q:
        x = q.popleft()
        for n in ((x[0] + 1, x[1]), (x[0] - 1, x[1]), (x[0], x[1] + 1), (x[0], x[1] - 1)):
            if grid.is_free(n) and n not in seen:
                seen[n] = seen[x] + 1
                q.append(n)
    return {x for x, d in seen.items() if d <= a}


def mover(grid: GridMap = CORRIDOR, **kw) -> tuple[RobotConfig, RobotState]:
    """Robot 1 at (2, 0) heading +x, target (7, 0), having announced (3, 0) at tick 9."""
    cfg = RobotConfig(1, (1, 2), grid, (7, 0), starts=((1, (2, 0)), (2, (6, 0))), **kw)
    return cfg, RobotState(tick=10, cell=(2, 0), heading=0, announced=(3, 0), seq=10)


# ---------------------------------------------------------------------------------------------
# Reach sets
# ---------------------------------------------------------------------------------------------

@settings(max_examples=80, deadline=None)
@given(grid=grids(min_side=2, max_side=8, max_obstacle_ratio=0.4), data=st.data())
def test_ball_is_the_bfs_ball_on_free_cells(grid: GridMap, data) -> None:
    free = grid.free_cells()
    assume(free)
    c = data.draw(st.sampled_from(free))
    a = data.draw(st.integers(0, 20))
    t = reach_table(grid)
    assert t.ball(c, a) == brute_ball(grid, c, a)
    for x in free:
        assert t.within(c, a, x) == (x in brute_ball(grid, c, a))
    assert t.ball(c, t.saturation(c)) == t.ball(c, t.saturation(c) + 5)  # saturated: no growth


def test_reach_set_counts_on_the_corridor() -> None:
    assert reach_set(CORRIDOR, (5, 0), (5, 0), 0) == {(5, 0)}
    assert reach_set(CORRIDOR, (5, 0), (4, 0), 0) == {(4, 0), (5, 0)}
    assert len(reach_set(CORRIDOR, (5, 0), (4, 0), 1)) == 4     # 3..6
    assert len(reach_set(CORRIDOR, (5, 0), (4, 0), 2)) == 6     # 2..7
    assert len(reach_set(CORRIDOR, (5, 0), (4, 0), 99)) == 8    # the whole corridor


# ---------------------------------------------------------------------------------------------
# The check, by hand, at ages 0, 1, 2 and saturation
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("peer_cell, peer_tick, allowed", [
    ((5, 0), 9, True),    # age 0: R = {5}; (3, 0) is outside
    ((4, 0), 9, False),   # age 0: R = {4, 3} (next = 3 below)
    ((5, 0), 8, True),    # age 1: R = {4, 5, 6}
    ((5, 0), 7, False),   # age 2: R = {3 .. 7}
    ((6, 0), 7, True),    # age 2: R = {4 .. 7}
    ((7, 0), 6, True),    # age 3: R = {4 .. 7}
    ((7, 0), 5, False),   # age 4: R = {3 .. 7}
    ((7, 0), -1, False),  # the virtual start packet at age 10: saturated, the whole corridor
])
def test_translation_allowed_exactly_outside_every_reach_set(peer_cell, peer_tick, allowed) -> None:
    cfg, st = mover()
    nxt = (3, 0) if peer_cell == (4, 0) else peer_cell
    r = step(cfg, st, [pkt(2, peer_tick, peer_cell, nxt)], st.state, Never())
    age = 9 - peer_tick
    inside = (3, 0) in reach_set(CORRIDOR, peer_cell, nxt, age)
    assert inside is not allowed
    assert (r.applied is Input.FWD) is allowed
    assert r.reason == ("" if allowed else ("occupied" if age == 0 else "stale"))
    assert r.full_knowledge is (age == 0)


def test_only_fresh_blocked_sets_hold_a_translation() -> None:
    cfg, st = mover(shield=BETA)
    fresh = step(cfg, st, [pkt(2, 9, (7, 0), blocked=[(3, 0), (7, 0)])], st.state, Never())
    assert fresh.applied is Input.STAY and fresh.reason == "blocked"
    cfg, st = mover(shield=BETA)
    st = RobotState(tick=10, cell=(2, 0), heading=0, announced=(3, 0), seq=10,
                    memory=((2, pkt(2, 8, (7, 0), blocked=[(3, 0), (7, 0)])),))
    stale = step(cfg, st, [], st.state, Never())  # age 1: R = {6, 7}; its B is not fresh
    assert stale.applied is Input.FWD


def test_own_cell_in_a_reach_set_does_not_forbid_leaving_it() -> None:
    """The stayed branch is the robot's own cell: entering nothing, it needs no check."""
    cfg = RobotConfig(1, (1, 2), CORRIDOR, (0, 0), starts=((1, (2, 0)), (2, (6, 0))))
    st = RobotState(tick=10, cell=(2, 0), heading=2, announced=(1, 0), seq=10)  # heading -x
    r = step(cfg, st, [pkt(2, 7, (4, 0))], st.state, Never())  # age 2: R = {2 .. 6} holds (2, 0)
    assert (2, 0) in reach_set(CORRIDOR, (4, 0), (4, 0), 2)
    assert (1, 0) not in reach_set(CORRIDOR, (4, 0), (4, 0), 2)
    assert r.applied is Input.FWD and r.state.cell == (1, 0)


def test_commitment_still_binds_under_reach() -> None:
    cfg, st = mover()
    st = RobotState(tick=10, cell=(2, 0), heading=0, announced=(2, 0), seq=10)
    r = step(cfg, st, [pkt(2, 9, (7, 0))], st.state, Never())
    assert r.applied is Input.STAY and r.reason == "commitment"


def test_the_announcement_avoids_last_known_cells_only() -> None:
    cfg, st = mover()
    st = RobotState(tick=10, cell=(2, 0), heading=0, announced=(2, 0), seq=10)
    r = step(cfg, st, [pkt(2, 5, (3, 0))], st.state, Never())  # last known at (3, 0)
    assert r.packet.next_cell == (2, 0)
    r = step(cfg, st, [pkt(2, 5, (5, 0))], st.state, Never())  # stale but elsewhere: announce
    assert r.packet.next_cell == (3, 0)


def test_a_robot_waiting_for_news_is_not_a_deadlock_suspect() -> None:
    cfg, st = mover(patience=1, trigger_prob=1.0)
    st = RobotState(tick=10, cell=(2, 0), heading=0, announced=(3, 0), seq=10, wait_streak=0)
    r = step(cfg, st, [pkt(2, 5, (6, 0))], st.state, Never())  # age 4: R = {2..7}... stale
    assert r.stale and r.state.wait_streak == 0 and r.event == ""


# ---------------------------------------------------------------------------------------------
# Memory
# ---------------------------------------------------------------------------------------------

OTHERS = frozenset({2, 3})
STARTS = {1: (0, 0), 2: (5, 0), 3: (7, 0)}


def test_newest_wins_and_late_packets_still_narrow() -> None:
    mem, acc, rej = update_memory(OTHERS, STARTS, 10, (), [pkt(2, 4, (5, 0)), pkt(2, 7, (4, 0)),
                                                           pkt(2, 6, (6, 0))])
    assert dict(mem)[2].tick == 7 and set(acc) == {2} and rej == ()
    mem2, acc2, _ = update_memory(OTHERS, STARTS, 11, mem, [pkt(2, 5, (6, 0))])  # older: no change
    assert mem2 == mem and acc2 == {}
    mem3, _, _ = update_memory(OTHERS, STARTS, 11, mem, [pkt(2, 8, (4, 0))])  # late but newer
    assert dict(mem3)[2].tick == 8


def test_conflicting_packets_leave_the_sender_unheard_and_duplicates_are_harmless() -> None:
    a, b = pkt(2, 9, (5, 0)), pkt(2, 9, (4, 0))
    mem, acc, rej = update_memory(OTHERS, STARTS, 10, (), [a, b, a])
    assert 2 not in dict(mem) and acc == {} and any("conflict" in why for _, why in rej)
    mem, acc, rej = update_memory(OTHERS, STARTS, 10, (), [a, a, encode_packet(a)])
    assert dict(mem)[2] == a and rej == ()


def test_future_unknown_and_malformed_packets_are_rejected() -> None:
    mem, acc, rej = update_memory(OTHERS, STARTS, 10, (), [pkt(2, 10, (5, 0)), pkt(9, 9, (1, 0)), b"\x00junk"])
    assert mem == () and acc == {}
    assert [w.split(":")[0] for _, w in rej] == ["future", "unknown sender", "malformed"]


def test_virtual_start_packets_and_rejoin() -> None:
    view = reach_view(CORRIDOR, OTHERS, 0, (), STARTS)
    assert [(p.packet.cell, p.age) for p in view.peers] == [((5, 0), 0), ((7, 0), 0)]
    news = TickNews(rejoined=((2, 20, (1, 0)),))
    mem, _, _ = update_memory(OTHERS, STARTS, 20, ((2, pkt(2, 3, (5, 0))),), [], news)
    assert dict(mem)[2] == virtual_packet(2, 19, (1, 0))
    peer = reach_view(CORRIDOR, OTHERS, 20, mem, STARTS).peers[0]
    assert peer.age == 0 and reach_set(CORRIDOR, peer.packet.cell, peer.packet.next_cell, 0) == {(1, 0)}


def test_a_halted_robot_has_its_reach_set_frozen_at_the_halt() -> None:
    mem = ((2, pkt(2, 4, (5, 0))),)
    for k in (6, 10, 50):
        peer = reach_view(CORRIDOR, OTHERS, k, mem, STARTS, TickNews(halted=((2, 6),))).peers[0]
        assert peer.halted and peer.age == 1 and peer.fresh  # R_2(6): a = 6 - 1 - 4
    unfrozen = reach_view(CORRIDOR, OTHERS, 50, mem, STARTS).peers[0]
    assert unfrozen.age == 45 and not unfrozen.fresh


# ---------------------------------------------------------------------------------------------
# Property: whatever the memory, no translation enters a reach set
# ---------------------------------------------------------------------------------------------

@st.composite
def reach_ticks(draw):
    grid: GridMap = draw(grids(min_side=3, max_side=7, max_obstacle_ratio=0.3))
    free = grid.free_cells()
    assume(len(free) >= 4)
    n = draw(st.integers(2, 4))
    cells = draw(st.lists(st.sampled_from(free), min_size=n, max_size=n, unique=True))
    roster = tuple(range(1, n + 1))
    starts = tuple(zip(roster, cells))
    tick = draw(st.integers(1, 12))
    received = []
    for j in roster[1:]:
        for _ in range(draw(st.integers(0, 2))):
            t = draw(st.integers(-1, tick - 1))
            c = draw(st.sampled_from(free))
            nx = draw(st.sampled_from(free))
            bl = draw(st.lists(st.sampled_from(free), max_size=3))
            received.append(pkt(j, t, c, nx, bl, draw(st.integers(0, 3))))
    halted = tuple((j, draw(st.integers(0, tick))) for j in roster[1:] if draw(st.booleans()) and
                   draw(st.integers(0, 3)) == 0)
    me, h = cells[0], draw(st.integers(0, 3))
    announced = draw(st.one_of(st.none(), st.sampled_from(free)))
    shield = draw(st.sampled_from(["alpha", "beta"]))
    target = draw(st.sampled_from(free))
    cfg = RobotConfig(1, roster, grid, target, None, shield, starts=starts, trigger_prob=draw(
        st.sampled_from([0.0, 1.0])), patience=draw(st.integers(1, 3)))
    state = RobotState(tick=tick, cell=me, heading=h, announced=announced, seq=tick,
                       wait_streak=draw(st.integers(0, 3)))
    return cfg, state, received, TickNews(halted=halted)


@settings(max_examples=400, deadline=None)
@given(reach_ticks())
def test_no_translation_enters_a_reach_set_whatever_the_memory(t) -> None:
    cfg, state, received, news = t
    r = step(cfg, state, received, state.state, random.Random(0), news)
    mem = dict(r.state.memory)
    starts = dict(cfg.starts)
    halted = dict(news.halted)
    if r.applied.is_translation:
        c = intended(state.state, r.applied)[0]
        assert c == state.announced
        for j in cfg.others:
            p = mem.get(j) or virtual_packet(j, -1, starts[j])
            age = max(0, halted[j] - 1 - p.tick) if j in halted else state.tick - 1 - p.tick
            assert c not in brute_ball(cfg.grid, p.cell, age) | brute_ball(cfg.grid, p.next_cell, age)
            if cfg.shield == BETA and age == 0 and j not in halted:
                assert c not in p.blocked
    nxt = r.packet.next_cell
    if nxt != r.state.cell:
        assert nxt not in {(mem.get(j) or virtual_packet(j, -1, starts[j])).cell for j in cfg.others}
    assert r.packet.cell == intended(state.state, r.applied)[0]
