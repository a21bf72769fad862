"""D(x^) (Eq. 28) against a brute-force BFS over the abstraction, on random small grids."""
from __future__ import annotations

from collections import deque

from hypothesis import assume, given, strategies as st

from robot_agent.abstraction import INPUTS, Input, all_states, intended, successors
from robot_agent.controller import UNREACHABLE, DijkstraController
from robot_agent.grid import GridMap

from strategies import grids


def brute_distance(grid: GridMap, start, goals) -> int:
    """Forward BFS on the 'moved' branch of S^ (Algorithm 1), independent of the controller."""
    seen = {start: 0}
    q = deque([start])
    while q:
        s = q.popleft()
        if s in goals:
            return seen[s]
        for u in INPUTS:
            for t in successors(grid, s, u):
                if t != s and t not in seen and (not u.is_translation or t[0] != s[0]):
                    seen[t] = seen[s] + 1
                    q.append(t)
    return UNREACHABLE


@given(grids(), st.data())
def test_distance_equals_brute_force_bfs(grid: GridMap, data) -> None:
    free = grid.free_cells()
    assume(free)
    target = data.draw(st.sampled_from(free))
    heading = data.draw(st.one_of(st.none(), st.integers(0, 3)))
    ctl = DijkstraController(grid, target, heading)
    goals = {(target, h) for h in range(4)} if heading is None else {(target, heading)}
    for s in all_states(grid):
        assert ctl.distance(s) == brute_distance(grid, s, goals), s


@given(grids(), st.data())
def test_following_d_reaches_the_target_in_distance_steps(grid: GridMap, data) -> None:
    free = grid.free_cells()
    assume(free)
    target = data.draw(st.sampled_from(free))
    ctl = DijkstraController(grid, target)
    for s in all_states(grid):
        d = ctl.distance(s)
        if d == UNREACHABLE:
            assert ctl.input(s) is Input.STAY
            continue
        cur, n = s, 0
        while not ctl.at_goal(cur):
            u = ctl.input(cur)
            nxt = intended(cur, u)
            assert nxt in successors(grid, cur, u)  # D only uses defined transitions (S_C in S^)
            cur, n = nxt, n + 1
        assert n == d
        cells = ctl.path_cells(s)
        assert cells[0] == s[0] and cells[-1] == target


def test_tie_breaking_is_deterministic_and_prefers_forward() -> None:
    grid = GridMap.from_rows(["....."])
    ctl = DijkstraController(grid, (4, 0))
    assert ctl.input(((0, 0), 0)) is Input.FWD
    assert ctl.input(((0, 0), 2)) is Input.BACK  # facing away: backwards is as short and needs no turn
    assert ctl.distance(((0, 0), 1)) == 5        # one rotation, then four translations
    assert DijkstraController(grid, (4, 0)).input(((0, 0), 1)) == ctl.input(((0, 0), 1))


def test_target_heading_is_respected() -> None:
    grid = GridMap.from_rows(["..."])
    ctl = DijkstraController(grid, (2, 0), target_heading=1)
    assert ctl.distance(((2, 0), 0)) == 1 and ctl.input(((2, 0), 0)) is Input.LEFT
    assert ctl.at_goal(((2, 0), 1)) and not ctl.at_goal(((2, 0), 0))
