"""Sets of abstract states as Python integers, for the breadth-first search of Algorithm 3.

Bit ``((x * height + y) << 2) | h`` stands for the state ``((x, y), h)``, so increasing bit order
is the sorted order of the states (Algorithm 3 scans candidates in that order).  One BFS level of
the moved branch of Eq. 26 (Algorithm 2: translations may not enter an excluded cell, rotations
keep the cell) is then a handful of shifts and masks on whole sets instead of a loop over states:
a translation along +x is a shift by ``4 * height`` of the states heading 0 (``T+``) or 2 (``T-``)
whose +x neighbour is free, and so on for the other three directions; a rotation moves a bit
within its group of four.
"""
from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from functools import lru_cache

from robot_agent.abstraction import State
from robot_agent.grid import Cell, GridMap, HEADINGS, heading_vector


@dataclass(frozen=True)
class StateBits:
    """The per-map masks (shared by every robot on the map)."""

    height: int
    free: int                                  # every state on a free cell
    cell_mask: dict[Cell, int]                 # free cell -> its four states
    moves: tuple[tuple[int, int], ...]         # (shift, sources) of the +x, -x, +y, -y translations
    heading: tuple[int, int, int, int]         # free states with heading h

    def index(self, s: State) -> int:
        (x, y), h = s
        return ((x * self.height + y) << 2) | h

    def state(self, i: int) -> State:
        c, h = divmod(i, 4)
        x, y = divmod(c, self.height)
        return ((x, y), h)

    def cells(self, cells: Iterable[Cell]) -> int:
        """The states of the given cells (cells off the map or in obstacles contribute nothing)."""
        get = self.cell_mask.get
        m = 0
        for c in cells:
            m |= get(c, 0)
        return m

    def rotations(self, s: int) -> int:
        """Every state one rotation (R+ or R-) away from a state of ``s``."""
        h0, h1, h2, h3 = self.heading
        return (((s & (h0 | h1 | h2)) << 1) | ((s & h3) >> 3)        # R+: h -> h + 1
                | ((s & (h1 | h2 | h3)) >> 1) | ((s & h0) << 3))     # R-: h -> h - 1

    def translations(self, s: int) -> int:
        """Every state one defined translation (T+ or T-, Algorithm 1) away from a state of ``s``."""
        out = 0
        for shift, src in self.moves:
            f = s & src
            if f:
                out |= (f << shift) if shift > 0 else (f >> -shift)
        return out

    def translation_sources(self, t: int) -> int:
        """Every state from which one defined translation reaches a state of ``t``."""
        out = 0
        for shift, src in self.moves:
            out |= ((t >> shift) if shift > 0 else (t << -shift)) & src
        return out


@lru_cache(maxsize=32)
def state_bits(grid: GridMap) -> StateBits:
    """The :class:`StateBits` of ``grid``."""
    hgt = grid.height
    cell_mask: dict[Cell, int] = {}
    heading = [0, 0, 0, 0]
    free = 0
    for c in grid.free_cells():
        base = (c[0] * hgt + c[1]) << 2
        cell_mask[c] = 0b1111 << base
        free |= cell_mask[c]
        for h in HEADINGS:
            heading[h] |= 1 << (base | h)
    moves = []
    for d in ((1, 0), (-1, 0), (0, 1), (0, -1)):
        src = 0
        for h in HEADINGS:
            v = heading_vector(h)
            sign = 1 if v == d else -1 if (-v[0], -v[1]) == d else 0  # T+ along h, or T- against it
            if not sign:
                continue
            for c in grid.free_cells():
                if grid.is_free((c[0] + d[0], c[1] + d[1])):
                    src |= 1 << (((c[0] * hgt + c[1]) << 2) | h)
        moves.append(((d[0] * hgt + d[1]) * 4, src))
    return StateBits(hgt, free, cell_mask, tuple(moves), tuple(heading))  # type: ignore[arg-type]


@dataclass(frozen=True)
class Levels:
    """BFS levels from one state: ``levels[k]`` the states at depth k, ``reach[k]`` at depth <= k."""

    levels: tuple[int, ...]
    reach: tuple[int, ...]

    @property
    def reached(self) -> int:
        return self.reach[-1]

    def depth(self, i: int) -> int:
        """Depth of state bit ``i`` (which must be reached)."""
        bit = 1 << i
        lo, hi = 0, len(self.reach) - 1
        while lo < hi:  # the first k with the bit in reach[k]
            mid = (lo + hi) // 2
            if self.reach[mid] & bit:
                hi = mid
            else:
                lo = mid + 1
        return lo


def bfs_levels(sb: StateBits, start: int, allowed: int) -> Levels:
    """BFS of the moved branch from state bit ``start``; translations may only enter ``allowed``."""
    frontier = 1 << start
    seen = frontier
    levels, reach = [frontier], [seen]
    while True:
        nxt = ((sb.translations(frontier) & allowed) | sb.rotations(frontier)) & ~seen
        if not nxt:
            return Levels(tuple(levels), tuple(reach))
        seen |= nxt
        levels.append(nxt)
        reach.append(seen)
        frontier = nxt


def cone(sb: StateBits, lv: Levels, goal: int) -> list[int]:
    """``out[k]``: the states at depth k that lie on a shortest path to state bit ``goal``."""
    d = lv.depth(goal)
    out = [0] * (d + 1)
    out[d] = cur = 1 << goal
    for k in range(d - 1, -1, -1):
        cur = (sb.translation_sources(cur) | sb.rotations(cur)) & lv.levels[k]
        out[k] = cur
    return out


__all__ = ["StateBits", "state_bits", "Levels", "bfs_levels", "cone"]
