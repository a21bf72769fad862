"""Online safety monitor of the invariants of docs/semantics.md section 3 over one tick of a fleet.

The in-process simulation and the world process feed it the cells before and after every tick,
who translated, with which inbox, and the blocked sets in force.  ``fleet verify`` re-checks the
same invariants from a recording with its own independent code.
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from robot_agent.grid import Cell
from robot_agent.packet import Packet


@dataclass(frozen=True)
class Violation:
    tick: int
    kind: str
    robots: tuple[int, ...]
    cells: tuple[Cell, ...]

    def __str__(self) -> str:
        return f"tick {self.tick}: {self.kind} robots {list(self.robots)} cells {list(self.cells)}"


def check_tick(tick: int, before: Mapping[int, Cell], after: Mapping[int, Cell],
               announced: Mapping[int, Cell | None], complete: Mapping[int, bool],
               sent_prev: Mapping[int, Packet], why_not: Mapping[int, str] | None = None) -> list[Violation]:
    """Violations of the tick ``tick`` transition ``before -> after``.

    ``announced[i]`` is the next cell robot i announced at tick-1, ``complete[i]`` whether its
    inbox was complete, ``sent_prev`` the packets sent at tick-1 (whose blocked sets are in force).
    With ``why_not`` (from :class:`fleet.safety.ledger.Ledger`: what forbade each mover's translation,
    '' if nothing), the completeness, reach-set and blocked-set checks follow the rebuilt
    knowledge instead (docs/semantics.md 3a), and ``complete``/``sent_prev`` are not used.
    """
    out: list[Violation] = []
    by_cell: dict[Cell, list[int]] = {}
    for i, c in after.items():
        by_cell.setdefault(c, []).append(i)
    for c, ids in sorted(by_cell.items()):
        if len(ids) > 1:
            out.append(Violation(tick, "two robots in one cell", tuple(sorted(ids)), (c,)))
    movers = [i for i in after if after[i] != before[i]]
    for i in movers:
        for j in movers:
            if i < j and after[i] == before[j] and after[j] == before[i]:
                out.append(Violation(tick, "swap", (i, j), (before[i], before[j])))
        if why_not is not None:
            if why_not.get(i):
                out.append(Violation(tick, _kind(why_not[i]), (i,), (after[i],)))
        elif not complete.get(i, False):
            out.append(Violation(tick, "translation with an incomplete inbox", (i,), (after[i],)))
        if announced.get(i) != after[i]:
            out.append(Violation(tick, "entered a cell it had not announced", (i,), (after[i],)))
        for j, p in sent_prev.items() if why_not is None else ():
            if j != i and after[i] in p.blocked:
                out.append(Violation(tick, "entered a cell blocked by another robot", (i, j), (after[i],)))
        for j in before:
            if j != i and after[i] == before[j] and not (after.get(j) == before[i]):
                out.append(Violation(tick, "entered a cell occupied at the start of the tick", (i, j), (after[i],)))
            if j != i and after[i] == announced.get(j) and after[i] != before[j]:
                out.append(Violation(tick, "entered a cell another robot announced", (i, j), (after[i],)))
    return out


def _kind(why: str) -> str:
    """The violation kind of a :meth:`fleet.safety.ledger.Ledger.why_not` reason."""
    if why.startswith("incomplete"):
        return "translation with an incomplete inbox"
    if why.startswith("blocked"):
        return "entered a cell blocked by another robot"
    return "entered a cell in another robot's reach set"
