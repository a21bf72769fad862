"""An independent reference of what every robot knew: memories, reach sets and the translation rule.

The monitors (``fleet sim``, the world process) and ``fleet verify`` rebuild every robot's
knowledge from the packets and their per-link fates alone, never from what the robot says it
received, and check each translation against it (docs/semantics.md sections 3, 3a, 3b).  This
module shares no code with ``robot_agent.memory``/``robot_agent.reach``: it is the second
implementation that catches a shield that misjudges its knowledge (for example one that uses the
last known cells instead of the reach sets).

``strict``: robot i may translate at tick k only if exactly one copy of every other robot's
packet of tick k-1 reached it for tick k.  ``reach``: i keeps the newest packet of every other
robot (by tick; two different packets of one sender for one tick leave it unheard for that tick;
before any packet, the virtual packet of tick -1 at the start cell); the cell i enters at tick k
must lie outside ``Ball(cell, a) u Ball(next, a)`` of every other robot, ``a = k-1-tick``, frozen
at ``k_h`` while the robot is halted, and outside the blocked set of every other robot whose
newest packet is of tick k-1 (shield beta).
"""
from __future__ import annotations

from collections import deque
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

from robot_agent.grid import Cell, GridMap
from robot_agent.packet import Packet

FAR = 10 ** 9


class Distances:
    """Breadth-first distances on the free cells of one map (4-neighbour moves)."""

    def __init__(self, grid: GridMap) -> None:
        self.grid = grid
        self._d: dict[Cell, dict[Cell, int]] = {}

    def __call__(self, a: Cell, b: Cell) -> int:
        d = self._d.get(a)
        if d is None:
            d = self._d[a] = self._from(a)
        return d.get(b, FAR)

    def _from(self, a: Cell) -> dict[Cell, int]:
        if not self.grid.is_free(a):
            return {}
        out, q = {a: 0}, deque([a])
        while q:
            c = q.popleft()
            for n in ((c[0] + 1, c[1]), (c[0] - 1, c[1]), (c[0], c[1] + 1), (c[0], c[1] - 1)):
                if n not in out and self.grid.is_free(n):
                    out[n] = out[c] + 1
                    q.append(n)
        return out

    def ball(self, c: Cell, age: int) -> set[Cell]:
        if c not in self._d:
            self(c, c)
        return {x for x, d in self._d[c].items() if d <= age}


@dataclass(frozen=True)
class Known:
    """Receiver i's newest packet of sender j: what the reference rebuilt."""

    tick: int
    cell: Cell
    next_cell: Cell
    blocked: frozenset[Cell]
    real: bool               # False for a virtual packet (start or rejoin)


class Ledger:
    """Every robot's knowledge of every other, fed with the deliveries of each tick."""

    def __init__(self, grid: GridMap, roster: Iterable[int], starts: Mapping[int, Cell], completeness: str,
                 beta: bool) -> None:
        self.roster = tuple(roster)
        self.completeness, self.beta = completeness, beta
        self.dist = Distances(grid)
        self.starts = dict(starts)
        self.mem: dict[int, dict[int, Known]] = {
            i: {j: Known(-1, starts[j], starts[j], frozenset(), False) for j in self.roster if j != i}
            for i in self.roster}
        self.copies: dict[int, dict[int, int]] = {i: {} for i in self.roster}  # strict: k-1 copies
        self.halted: dict[int, int] = {}
        self.tick = 0

    def begin(self, k: int, arrivals: Mapping[int, Iterable[Packet]], halted: Mapping[int, int],
              rejoined: Iterable[tuple[int, int, Cell]] = ()) -> None:
        """Step 1 of tick k: ``arrivals[i]`` is every copy delivered to i for tick k."""
        self.tick, self.halted = k, dict(halted)
        rejoined = tuple(rejoined)
        for j, _k_r, _cell in rejoined:  # the new controller knows nothing yet, but this tick's news
            self.mem[j] = {i: Known(-1, self.starts[i], self.starts[i], frozenset(), False)
                           for i in self.roster if i != j}
        for i in self.roster:
            got = list(arrivals.get(i, ()))
            self.copies[i] = {}
            for p in got:
                if p.tick == k - 1:
                    self.copies[i][p.sender] = self.copies[i].get(p.sender, 0) + 1
            self._absorb(i, k, got)
        for j, k_r, cell in rejoined:
            for i in self.roster:
                if i != j and self.mem[i][j].tick <= k_r - 1:
                    self.mem[i][j] = Known(k_r - 1, cell, cell, frozenset(), False)

    def _absorb(self, i: int, k: int, got: list[Packet]) -> None:
        seen: dict[tuple[int, int], Packet | None] = {}
        for p in got:
            if p.sender == i or p.sender not in self.mem[i] or p.tick > k - 1:
                continue
            key = (p.sender, p.tick)
            seen[key] = p if key not in seen or seen[key] == p else None
        for (j, t), p in sorted(seen.items()):
            old = self.mem[i][j]
            if p is not None and t > old.tick:
                self.mem[i][j] = Known(t, tuple(p.cell), tuple(p.next_cell),
                                       frozenset(tuple(c) for c in p.blocked), True)

    def age(self, i: int, j: int) -> int:
        kn = self.mem[i][j]
        if j in self.halted:
            return max(0, self.halted[j] - 1 - kn.tick)
        return self.tick - 1 - kn.tick

    def fresh(self, i: int) -> bool:
        """Whether i held every other robot's packet of tick k-1 (or the robot is halted)."""
        return all(self.mem[i][j].tick == self.tick - 1 or j in self.halted for j in self.mem[i])

    def in_reach(self, i: int, j: int, c: Cell) -> bool:
        kn, a = self.mem[i][j], self.age(i, j)
        return self.dist(kn.cell, c) <= a or self.dist(kn.next_cell, c) <= a

    def reach_set(self, i: int, j: int) -> set[Cell]:
        kn, a = self.mem[i][j], self.age(i, j)
        return self.dist.ball(kn.cell, a) | self.dist.ball(kn.next_cell, a)

    def why_not(self, i: int, c: Cell, skip: frozenset[int] = frozenset()) -> str:
        """'' when robot i was allowed to translate into c at this tick, else what forbade it;
        the robots in ``skip`` are left out (``fleet verify``: i's knowledge of them is unknown)."""
        if self.completeness == "strict":
            missing = [j for j in self.roster if j != i and j not in skip and self.copies[i].get(j) != 1]
            if missing:
                return "incomplete inbox: " + ", ".join(
                    f"MR{j} x{self.copies[i].get(j, 0)}" for j in missing)
        for j in self.mem[i]:
            if j in skip:
                continue
            if self.in_reach(i, j, c):
                return f"in the reach set of MR{j} (age {self.age(i, j)})"
            kn = self.mem[i][j]
            if self.beta and kn.tick == self.tick - 1 and j not in self.halted and c in kn.blocked:
                return f"blocked by MR{j}"
        return ""



__all__ = ["Ledger", "Known", "Distances"]
