"""Reach sets on the free-cell graph (docs/semantics.md section 3a), cached per map.

``Ball(c, a)`` is the set of free cells at most ``a`` 4-neighbour moves from ``c`` (obstacles
block, other robots do not).  The shield's check only asks "is cell ``t`` in ``Ball(c, a)``?",
which is ``dist(c, t) <= a``: one lookup in the breadth-first distances from ``c``, computed once
per map and source cell and shared by every robot on the map.  The sets themselves are built only
where a whole set is needed (Algorithm 3 under the ``reach`` rule, the monitors), from the source
cell's cells sorted by distance, so ``Ball(c, a)`` is a prefix of one list.
"""
from __future__ import annotations

from bisect import bisect_right
from dataclasses import dataclass, field
from functools import lru_cache

from robot_agent.grid import Cell, GridMap

UNREACHED = 1 << 30  # distance of a cell in another component (or an obstacle)
_STEPS = ((1, 0), (-1, 0), (0, 1), (0, -1))


@dataclass
class _Source:
    dist: dict[Cell, int]
    order: tuple[Cell, ...]          # reached cells sorted by distance (BFS order)
    depths: tuple[int, ...]          # their distances, non-decreasing
    balls: dict[int, frozenset[Cell]] = field(default_factory=dict)


class ReachTable:
    """Breadth-first distances of one map, one source cell at a time, memoised."""

    def __init__(self, grid: GridMap) -> None:
        self.grid = grid
        self._src: dict[Cell, _Source] = {}
        free = set(grid.free_cells())
        self._nbrs: dict[Cell, tuple[Cell, ...]] = {
            c: tuple(n for n in ((c[0] + dx, c[1] + dy) for dx, dy in _STEPS) if n in free) for c in free}

    def _source(self, c: Cell) -> _Source:
        s = self._src.get(c)
        if s is None:
            s = self._src[c] = self._bfs(c)
        return s

    def _bfs(self, c: Cell) -> _Source:
        nbrs = self._nbrs
        if c not in nbrs:
            return _Source({}, (), ())
        dist = {c: 0}
        order = [c]
        i = 0
        while i < len(order):  # the list is the FIFO queue
            cur = order[i]
            i += 1
            d = dist[cur] + 1
            for n in nbrs[cur]:
                if n not in dist:
                    dist[n] = d
                    order.append(n)
        return _Source(dist, tuple(order), tuple(dist[o] for o in order))

    def distance(self, a: Cell, b: Cell) -> int:
        """Moves between ``a`` and ``b`` on the free-cell graph (:data:`UNREACHED` if none)."""
        return self._source(a).dist.get(b, UNREACHED)

    def within(self, c: Cell, age: int, t: Cell) -> bool:
        """``t in Ball(c, age)``."""
        return self._source(c).dist.get(t, UNREACHED) <= age

    def ball(self, c: Cell, age: int) -> frozenset[Cell]:
        """``Ball(c, age)``: the free cells at most ``age`` moves from ``c``."""
        s = self._source(c)
        if s.depths and age >= s.depths[-1]:
            age = s.depths[-1]  # saturated: the whole component
        b = s.balls.get(age)
        if b is None:
            b = s.balls[age] = frozenset(s.order[:bisect_right(s.depths, age)])
        return b

    def saturation(self, c: Cell) -> int:
        """The smallest age from which ``Ball(c, age)`` no longer grows (the eccentricity of c)."""
        s = self._source(c)
        return s.depths[-1] if s.depths else 0


@lru_cache(maxsize=32)
def reach_table(grid: GridMap) -> ReachTable:
    """The :class:`ReachTable` of ``grid``, shared by every robot and run on that map."""
    return ReachTable(grid)


def reach_set(grid: GridMap, cell: Cell, next_cell: Cell, age: int) -> frozenset[Cell]:
    """``R_j = Ball(cell(pi_j), a_j) u Ball(next(pi_j), a_j)`` (docs/semantics.md section 3a)."""
    t = reach_table(grid)
    return t.ball(cell, age) | t.ball(next_cell, age)
