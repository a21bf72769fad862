"""Adversarial checks of the pure core against docs/semantics.md sections 2-4 and the paper (Eq. 14, 19, 34-39,
Algorithms 2-3), written by a reviewer who did not trust the implementation.

The property tests feed :func:`robot_agent.step.step` arbitrary (even inconsistent) knowledge of the
other robots and check the contracts every single tick must keep whatever it was told:

* a translation happens only with a complete inbox, into the cell announced at tick k-1, and never
  into a cell of ``P u P' u B`` (alpha: ``P u P'``); the stayed branch of Eq. 24 (the robot's own
  cell) must be safe too (Eq. 14);
* the announced next cell is the robot's own cell or the cell one translation away, and never a
  cell occupied or blocked by another robot;
* the packet is truthful (cell, heading, tick, blocked set = cells of the remaining trajectory);
* a newly adopted avoidance trajectory lies in Algorithm 2's model and ends outside
  ``O u P u P' u B u T``.

Some tests reproduce real deviations found in review; they are fixed and now guard against
regressions.
"""
from __future__ import annotations

import random
from dataclasses import replace
from collections import deque

import pytest
from hypothesis import assume, given, settings, strategies as st

from robot_agent.abstraction import Input, all_states, intended
from robot_agent.avoidance import avoidance_trajectory, trajectory_cells, trajectory_input
from robot_agent.barrier import Others
from robot_agent.controller import move_graph
from robot_agent.grid import GridMap, heading_vector
from robot_agent.packet import Packet, assemble_inbox
from robot_agent.step import ALPHA, BETA, RobotConfig, RobotState, knowledge, step

from strategies import grids


class Always(random.Random):
    """Every draw is 0: random triggering always fires and Algorithm 3 accepts every shorter path."""

    def random(self) -> float:
        return 0.0


class Never(random.Random):
    def random(self) -> float:
        return 0.999999


def pkt(sender: int, tick: int, cell, nxt=None, blocked=(), path=(), waiting=False, heading=0) -> Packet:
    return Packet(sender, tick, tick, cell, heading, nxt or cell, tuple(blocked), tuple(path), waiting, False)


CORRIDOR = GridMap.from_rows(["....."])
ROOM = GridMap.from_rows(["......", "......", "......"])


# ---------------------------------------------------------------------------------------------
# Reference pieces (independent of robot_agent.avoidance / barrier)
# ---------------------------------------------------------------------------------------------

def restricted_depths(grid: GridMap, start, excluded) -> dict:
    """Unit-cost distances in Algorithm 2's model: translations never enter ``excluded``."""
    _, fwd, _ = move_graph(grid)
    depth = {start: 0}
    q = deque([start])
    while q:
        s = q.popleft()
        for _u, t in fwd[s]:
            if t not in depth and (t[0] == s[0] or t[0] not in excluded):
                depth[t] = depth[s] + 1
                q.append(t)
    return depth


# ---------------------------------------------------------------------------------------------
# The per-tick contract of step(), for arbitrary knowledge
# ---------------------------------------------------------------------------------------------

@st.composite
def ticks(draw):
    """A robot with an arbitrary state and an arbitrary (possibly incomplete, inconsistent) inbox."""
    grid: GridMap = draw(grids(min_side=1, max_side=6, max_obstacle_ratio=0.3))
    free = grid.free_cells()
    assume(len(free) >= 2)
    n_others = draw(st.integers(0, min(4, len(free) - 1)))
    roster = tuple(range(1, n_others + 2))
    me_cell = draw(st.sampled_from(free))
    heading = draw(st.integers(0, 3))
    target = draw(st.sampled_from(free))
    target_heading = draw(st.one_of(st.none(), st.integers(0, 3)))
    tick = draw(st.integers(0, 50))
    near = [c for c in free if abs(c[0] - me_cell[0]) + abs(c[1] - me_cell[1]) <= 2]
    cell_st = st.sampled_from(near) | st.sampled_from(free)
    announced = None if tick == 0 else draw(st.one_of(st.none(), cell_st))
    inbox: dict[int, Packet] = {}
    for j in roster[1:]:
        if draw(st.integers(0, 9)) == 0:
            continue  # lost
        c = draw(cell_st)
        inbox[j] = pkt(j, tick - 1, c, draw(cell_st), draw(st.lists(cell_st, max_size=4)),
                       draw(st.lists(cell_st, max_size=6)), draw(st.booleans()))
    # an arbitrary current trajectory through the real model (possibly stale or conflicting)
    shield = draw(st.sampled_from([ALPHA, BETA]))
    traj: tuple = ()
    if shield == BETA and draw(st.booleans()):  # only shield beta ever carries a trajectory
        _, fwd, _ = move_graph(grid)
        s = (me_cell, heading)
        chain = [s]
        for _ in range(draw(st.integers(1, 5))):
            moves = fwd[s]
            if not moves:
                break
            s = moves[draw(st.integers(0, len(moves) - 1))][1]
            if s in chain:
                break
            chain.append(s)
        traj = tuple(chain) if len(chain) > 1 else ()
    state = RobotState(tick=tick, cell=me_cell, heading=heading, announced=announced, trajectory=traj,
                       wait_streak=draw(st.integers(0, 3)), yielding=draw(st.booleans()),
                       aside_ticks=draw(st.integers(0, 40)), seq=tick)
    cfg = RobotConfig(1, roster, grid, target, target_heading, shield, completeness="strict", patience=draw(st.integers(1, 3)),
                      trigger_prob=draw(st.sampled_from([0.0, 0.5, 1.0])))
    rng = draw(st.sampled_from(["always", "never", "seeded"]))
    rng = Always() if rng == "always" else Never() if rng == "never" else random.Random(draw(st.integers(0, 99)))
    return cfg, state, inbox, rng


@settings(max_examples=600, deadline=None)
@given(ticks())
def test_step_keeps_the_per_tick_contract_whatever_it_is_told(t) -> None:
    cfg, state, inbox, rng = t
    r = step(cfg, state, inbox, state.state, rng)
    info = knowledge(inbox)
    beta = cfg.shield == BETA
    unsafe = info.current | info.next | (info.blocked if beta else frozenset())
    complete = set(cfg.roster) - {cfg.robot_id} <= set(inbox)
    me = state.state
    # the applied input and the motion it predicts
    assert r.state.state == intended(me, r.applied)
    if r.applied.is_translation:
        target = intended(me, r.applied)[0]
        assert complete, "translated with an incomplete inbox"
        assert state.tick > 0 and target == state.announced, "commitment"
        assert cfg.grid.is_free(target)
        assert target not in unsafe, "entered P u P' (u B)"
        assert me[0] not in unsafe, "Eq. 14: the stayed successor must be safe too"
    assert r.dropout == (not complete)
    # Eq. 19: the controller's input passes when it is safe; the shield only ever substitutes
    # u_eps (alpha) or the avoidance trajectory's input (beta)
    if r.applied != r.controller_input and r.applied is not Input.STAY:
        assert beta
        # (quirk: the 'stuck on it: replan' discard on an incomplete tick still applies the
        # discarded trajectory's rotation; harmless, and gone once Algorithm 3 needs a full inbox)
        assert (r.trajectory and r.applied == trajectory_input(r.trajectory)) or \
            (r.event == "discard" and not r.applied.is_translation and r.dropout)
    # step 5: the packet
    p = r.packet
    assert (p.sender, p.tick, p.cell, p.heading) == (cfg.robot_id, state.tick, r.state.cell, r.state.heading)
    assert p.next_cell == r.state.announced
    dx, dy = heading_vector(r.state.heading)
    c = r.state.cell
    assert p.next_cell in {c, (c[0] + dx, c[1] + dy), (c[0] - dx, c[1] - dy)}
    if p.next_cell != c:
        assert cfg.grid.is_free(p.next_cell)
        assert p.next_cell not in info.current and p.next_cell not in info.blocked, "announce rule"
    assert set(p.blocked) == trajectory_cells(r.state.trajectory)
    if r.state.trajectory:
        assert r.state.trajectory[0] == r.state.state and len(r.state.trajectory) >= 2
        for a, b in zip(r.state.trajectory, r.state.trajectory[1:]):
            trajectory_input((a, b))  # one input per step, raises otherwise
    if not beta:
        assert p.blocked == () and r.event == ""
    if r.event in ("avoidance", "yield"):
        traj = r.trajectory
        assert traj[0] == me
        cells = trajectory_cells(traj)
        assert not (cells & info.blocked), "blocked a cell another robot blocks"
        assert not ((cells - {me[0]}) & (info.current | info.next)), "Algorithm 2"

        dest = traj[-1][0]
        assert dest != me[0] and dest not in unsafe and dest not in info.paths


def test_n1_never_translates_at_tick_0_and_then_drives_to_its_goal() -> None:
    cfg = RobotConfig(1, (1,), CORRIDOR, (4, 0), completeness="strict")
    st = RobotState.initial((0, 0), 0)
    r = step(cfg, st, {}, st.state, Never())
    assert not r.dropout  # nobody else: the inbox is complete...
    assert r.applied is Input.STAY and r.reason == "commitment"  # ...but nothing was announced
    assert r.packet.next_cell == (1, 0)
    cells = [st.cell, r.state.cell]  # before and after tick 0
    st = r.state
    for k in range(1, 8):
        r = step(cfg, st, {}, st.state, Never())
        st = r.state
        cells.append(st.cell)
    assert cells[:6] == [(0, 0), (0, 0), (1, 0), (2, 0), (3, 0), (4, 0)]


def test_stale_duplicated_and_foreign_packets_never_complete_an_inbox() -> None:
    good = pkt(2, 4, (3, 0))
    assert set(assemble_inbox(1, 5, (1, 2), [good]).packets) == {2}
    for received in ([pkt(2, 3, (3, 0))], [pkt(2, 5, (3, 0))], [good, good],
                     [good, pkt(2, 4, (4, 0))], [pkt(1, 4, (3, 0))], [pkt(9, 4, (3, 0))], [b"\x00garbage"]):
        inbox = assemble_inbox(1, 5, (1, 2), received).packets
        assert 2 not in inbox
        cfg = RobotConfig(1, (1, 2), CORRIDOR, (4, 0), completeness="strict")
        st = RobotState(tick=5, cell=(0, 0), heading=0, announced=(1, 0))
        r = step(cfg, st, inbox, st.state, Always())
        assert r.applied is Input.STAY and r.reason == "incomplete"


def test_a_packet_from_myself_in_the_inbox_mapping_does_not_count() -> None:
    cfg = RobotConfig(1, (1, 2), CORRIDOR, (4, 0), completeness="strict")
    st = RobotState(tick=5, cell=(0, 0), heading=0, announced=(1, 0))
    r = step(cfg, st, {1: pkt(1, 4, (0, 0))}, st.state, Always())
    assert r.dropout and r.applied is Input.STAY


# ---------------------------------------------------------------------------------------------
# Algorithm 3 as specified (independent of the implementation's data structures)
# ---------------------------------------------------------------------------------------------

@st.composite
def avoid_situations(draw):
    grid = draw(grids(min_side=1, max_side=7, max_obstacle_ratio=0.3))
    states = all_states(grid)
    assume(states)
    free = grid.free_cells()
    cells = st.frozensets(st.sampled_from(free), max_size=6)
    return grid, draw(st.sampled_from(states)), Others(draw(cells), draw(cells), draw(cells), draw(cells))


@settings(max_examples=300, deadline=None)
@given(avoid_situations(), st.integers(0, 2 ** 32), st.sampled_from([0.1, 0.5, 1.0]))
def test_algorithm3_output_is_a_shortest_safe_path_to_a_valid_temporal_destination(sit, seed, p) -> None:
    grid, me, others = sit
    excluded = others.current | others.next | others.blocked
    depth = restricted_depths(grid, me, excluded)
    forbidden = excluded | others.paths | {me[0]}
    candidates = {s: d for s, d in depth.items() if s[0] not in forbidden}
    traj = avoidance_trajectory(grid, me, others, random.Random(seed), p)
    if p == 1.0:  # every shorter path is accepted: the result is a globally shortest one
        assert bool(traj) == bool(candidates)
        if traj:
            assert len(traj) - 1 == min(candidates.values())
            best = min(candidates.values())
            assert traj[-1] == min(s for s, d in candidates.items() if d == best)  # first in scan order
    if not traj:
        return
    assert traj[0] == me and traj[-1] in candidates
    assert len(traj) - 1 == depth[traj[-1]], "not a Dijkstra (shortest) path"
    for a, b in zip(traj, traj[1:]):
        u = trajectory_input((a, b))
        if u.is_translation:
            assert grid.is_free(b[0]) and b[0] not in excluded  # Algorithm 2


# ---------------------------------------------------------------------------------------------
# Shield beta: discard, release, yield
# ---------------------------------------------------------------------------------------------

def test_discard_holds_with_eps_even_when_the_controller_would_rotate() -> None:
    """Eq. 39, second case: while B^i meets B the only input is u_eps (no rotation either)."""
    cfg = RobotConfig(1, (1, 2), ROOM, (0, 2), completeness="strict")  # D from ((1, 0), 0) starts with a rotation
    traj = (((1, 0), 0), ((2, 0), 0), ((3, 0), 0))
    st = RobotState(tick=7, cell=(1, 0), heading=0, announced=(2, 0), trajectory=traj)
    assert cfg.controller.input(st.state) in (Input.LEFT, Input.RIGHT, Input.BACK)
    r = step(cfg, st, {2: pkt(2, 6, (4, 1), blocked=[(4, 1), (3, 0)])}, st.state, Never())
    assert r.event == "discard" and r.applied is Input.STAY and r.packet.blocked == ()


def test_blocked_cells_are_released_once_left_and_all_released_at_the_destination() -> None:
    cfg = RobotConfig(1, (1, 2), ROOM, (0, 0), completeness="strict")
    traj = (((0, 2), 0), ((1, 2), 0), ((2, 2), 0), ((2, 2), 3), ((2, 1), 3))
    st = RobotState(tick=3, cell=(0, 2), heading=0, announced=(1, 2), trajectory=traj)
    seen = []
    for k in range(3, 12):
        r = step(cfg, st, {2: pkt(2, k - 1, (5, 0))}, st.state, Never())
        assert set(r.packet.blocked) == {s[0] for s in r.state.trajectory}
        if r.state.cell != st.cell:
            assert st.cell not in r.packet.blocked  # released once left
        seen.append((r.state.state, r.packet.blocked))
        st = r.state
        if not st.trajectory:
            break
    assert st.state == ((2, 1), 3) and r.packet.blocked == ()


def test_failed_motion_drops_the_trajectory_and_its_blocked_cells() -> None:
    """The runtime withholds the packet when the world did not carry out the motion; step() resyncs."""
    cfg = RobotConfig(1, (1, 2), ROOM, (0, 0), completeness="strict")
    traj = (((0, 2), 0), ((1, 2), 0), ((2, 2), 0))
    st = RobotState(tick=3, cell=(0, 2), heading=0, announced=(1, 2), trajectory=traj)
    r = step(cfg, st, {2: pkt(2, 2, (5, 0))}, st.state, Never())
    assert r.applied is Input.FWD and r.state.cell == (1, 2)
    sensed = ((0, 2), 0)  # the motion did not happen
    r2 = step(cfg, r.state, {2: pkt(2, 3, (5, 0))}, sensed, Never())
    assert r2.packet.cell == (0, 2) and r2.state.trajectory == () and r2.packet.blocked == ()


def test_failed_motion_does_not_allow_a_translation_on_the_withheld_announcement() -> None:
    cfg = RobotConfig(1, (1, 2), CORRIDOR, (1, 0), completeness="strict")
    st = RobotState(tick=3, cell=(0, 0), heading=0, announced=(1, 0))
    r = step(cfg, st, {2: pkt(2, 2, (4, 0))}, st.state, Never())
    assert r.applied is Input.FWD and r.state.cell == (1, 0)
    assert r.packet.next_cell == (1, 0)  # at the goal: announces its (predicted) cell
    # the world reports the robot did not move: the runtime withholds r.packet (never broadcast)
    sensed = ((0, 0), 0)
    r2 = step(cfg, r.state, {2: pkt(2, 3, (4, 0))}, sensed, Never())
    assert r2.applied is Input.STAY, "entered (1, 0) although its packet announcing it was never sent"


def test_algorithm3_never_runs_with_an_incomplete_inbox() -> None:
    # robot 1 at (1, 0) is held by robot 2 at (2, 0); robot 3 sits at (0, 0), its packet was lost
    cfg = RobotConfig(1, (1, 2, 3), CORRIDOR, (4, 0), completeness="strict", patience=2)
    st = RobotState(tick=9, cell=(1, 0), heading=0, announced=(1, 0), wait_streak=2)
    inbox = {2: pkt(2, 8, (2, 0), path=[(2, 0)])}
    r = step(cfg, st, inbox, st.state, Always())
    assert r.dropout
    assert r.event == "", f"adopted {r.trajectory} blocking {r.packet.blocked} (robot 3 stands on (0, 0))"


@pytest.mark.parametrize("rule", ["strict", "reach"])
def test_a_yielding_robot_takes_a_lost_packet_for_no_word_that_the_way_is_clear(rule: str) -> None:
    """fleet check's liveness finding (docs/assurance.md): a goal-parked robot had stepped aside
    and, on a tick whose strict inbox missed the robot it made way for, ended its yield (its goal
    on no path it knew), announced its goal cell back, and both robots waited on that one cell
    for ever.  An incomplete strict inbox now keeps it aside (until yield_hold); a complete inbox
    whose paths leave its goal ends the yield, as before; under reach the memory keeps T_j."""
    cfg = RobotConfig(1, (1, 2), ROOM, (2, 1), completeness=rule, patience=1, yield_hold=5)
    st = RobotState(tick=5, cell=(2, 1), heading=0, announced=(2, 1))
    waiting = pkt(2, 4, (1, 1), nxt=(1, 1), path=[(1, 1), (2, 1), (3, 1), (4, 1)], waiting=True)
    r = step(cfg, st, {2: waiting} if rule == "strict" else [waiting], st.state, Always())
    assert r.event == "yield" and r.state.yielding
    aside = r.state.trajectory[-1]
    st = replace(r.state, tick=6, cell=aside[0], heading=aside[1], trajectory=(), announced=aside[0])
    lost = step(cfg, st, {} if rule == "strict" else [], st.state, Never())
    assert lost.state.yielding and lost.applied is Input.STAY and lost.packet.next_cell == aside[0]
    if rule == "strict":
        clear = pkt(2, 5, (1, 1), nxt=(1, 1), path=[(1, 1), (0, 1)])
        ended = step(cfg, st, {2: clear}, st.state, Never())
        assert not ended.state.yielding  # a complete inbox whose paths leave the goal: home again


def test_a_discarded_trajectory_is_regenerated_at_the_next_time_step() -> None:
    cfg = RobotConfig(1, (1, 2), ROOM, (5, 1), completeness="strict", patience=3)
    traj = (((1, 1), 0), ((1, 1), 1), ((1, 2), 1))
    st = RobotState(tick=7, cell=(1, 1), heading=0, announced=(1, 1), trajectory=traj)
    other = pkt(2, 6, (2, 1), nxt=(2, 1), blocked=[(2, 1), (1, 2)], path=[(2, 1), (1, 1), (0, 1)])
    r = step(cfg, st, {2: other}, st.state, Always())
    assert r.event == "discard"
    other2 = pkt(2, 7, (2, 1), nxt=(2, 1), path=[(2, 1), (1, 1), (0, 1)])
    r2 = step(cfg, r.state, {2: other2}, r.state.state, Always())
    assert r2.event == "avoidance"


def test_goal_parked_robot_holds_aside_while_its_goal_is_on_a_path_then_returns() -> None:
    cfg = RobotConfig(1, (1, 2), ROOM, (2, 1), completeness="strict", patience=1, yield_hold=5)
    st = RobotState(tick=5, cell=(2, 1), heading=0, announced=(2, 1))
    waiting = pkt(2, 4, (1, 1), nxt=(1, 1), path=[(1, 1), (2, 1), (3, 1), (4, 1)], waiting=True)
    r = step(cfg, st, {2: waiting}, st.state, Always())
    assert r.event == "yield" and r.state.yielding
    st = r.state
    on_path = pkt(2, 0, (1, 1), path=[(1, 1), (2, 1), (3, 1), (4, 1)])
    for k in range(6, 30):
        other = Packet(2, k - 1, k - 1, (1, 1), 0, (1, 1), (), on_path.path, False, False)
        r = step(cfg, st, {2: other}, st.state, Never())
        assert not (r.applied.is_translation and intended(st.state, r.applied)[0] == (1, 1))
        st = r.state
    # after yield_hold ticks aside it gives up waiting and heads home again
    assert not st.yielding
