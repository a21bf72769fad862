"""The original controller S^_C: a Dijkstra table D(x^) towards the target (paper Eq. 28).

Every input costs 1, so Dijkstra reduces to a breadth-first search backwards from the target
states over the deterministic 'moved' branch of Eq. 26 under Algorithm 1 (the controller ignores
other robots, DESIGN.md section 2).  Ties are broken by the fixed input order ``T+, T-, R+, R-``.
The reverse graph depends only on the map and is shared by every robot on that map.
"""
from __future__ import annotations

from collections import deque
from collections.abc import Iterable
from functools import lru_cache

from robot_agent.abstraction import Input, State, all_states, intended
from robot_agent.grid import Cell, GridMap, HEADINGS

UNREACHABLE = -1
TIE_ORDER: tuple[Input, ...] = (Input.FWD, Input.BACK, Input.LEFT, Input.RIGHT)


@lru_cache(maxsize=32)
def move_graph(grid: GridMap) -> tuple[tuple[State, ...], dict[State, tuple[tuple[Input, State], ...]],
                                       dict[State, tuple[State, ...]]]:
    """(states, forward moves, reverse moves) of Algorithm 1's deterministic 'moved' branch."""
    states = tuple(all_states(grid))
    fwd: dict[State, tuple[tuple[Input, State], ...]] = {}
    rev: dict[State, list[State]] = {s: [] for s in states}
    for s in states:
        moves = []
        for u in TIE_ORDER:
            t = intended(s, u)
            if grid.is_free(t[0]):
                moves.append((u, t))
                rev[t].append(s)
        fwd[s] = tuple(moves)
    return states, fwd, {s: tuple(p) for s, p in rev.items()}


def goal_states(cell: Cell, heading: int | None) -> tuple[State, ...]:
    """The target states: one heading, or all four when the target heading is free."""
    return ((cell, heading),) if heading is not None else tuple((cell, h) for h in HEADINGS)


class DijkstraController:
    """D(x^) for one target: ``input(s)`` is the first input of a shortest path (Eq. 28)."""

    def __init__(self, grid: GridMap, target: Cell, target_heading: int | None = None) -> None:
        self.grid = grid
        self.target = target
        self.target_heading = target_heading
        self.goals = frozenset(goal_states(target, target_heading))
        _, self._fwd, rev = move_graph(grid)
        self.dist: dict[State, int] = {g: 0 for g in self.goals if g in self._fwd}
        queue = deque(self.dist)
        while queue:
            t = queue.popleft()
            d = self.dist[t] + 1
            for s in rev[t]:
                if s not in self.dist:
                    self.dist[s] = d
                    queue.append(s)
        self._path_cache: dict[State, tuple[Cell, ...]] = {}

    def distance(self, s: State) -> int:
        """Length of a shortest input sequence from ``s`` to the target (UNREACHABLE if none)."""
        return self.dist.get(s, UNREACHABLE)

    def at_goal(self, s: State) -> bool:
        return s in self.goals

    def input(self, s: State) -> Input:
        """D(s): the first input of a shortest path; ``E`` at the goal or when unreachable."""
        d = self.dist.get(s)
        if not d:
            return Input.STAY
        for u, t in self._fwd[s]:
            if self.dist.get(t) == d - 1:
                return u
        return Input.STAY  # pragma: no cover - BFS guarantees a predecessor on the path

    def next_state(self, s: State) -> State:
        """The state D(s) leads to when the translation succeeds."""
        return intended(s, self.input(s))

    def path_cells(self, s: State) -> tuple[Cell, ...]:
        """Cells the robot passes from ``s`` to the target following D (the planned path T^i)."""
        cached = self._path_cache.get(s)
        if cached is not None:
            return cached
        chain: list[State] = []
        cur = s
        while cur not in self._path_cache and self.dist.get(cur, 0) > 0:
            chain.append(cur)
            cur = self.next_state(cur)
        tail = self._path_cache.get(cur, (cur[0],))
        self._path_cache.setdefault(cur, tail)
        for st in reversed(chain):
            tail = tail if tail[0] == st[0] else (st[0],) + tail
            self._path_cache[st] = tail
        return self._path_cache[s]


def shortest_lengths(grid: GridMap, starts: Iterable[State], targets: Iterable[tuple[Cell, int | None]]
                     ) -> list[int]:
    """Per robot, the abstraction's shortest path length (rotations included), others ignored."""
    return [DijkstraController(grid, c, h).distance(s) for s, (c, h) in zip(starts, targets)]
