"""Knowledge the ledger cannot rebuild: the copies a vanished relay may or may not have delivered.

What: a relay that dies (or is cut off by a router restart) between its ``Inbox`` messages and
its ``Delivery`` may have handed some robots tick u's packets that no ``Delivery`` records, and
the late copies it had promised for later inboxes (``late`` rows of earlier ticks) may never
come.  :class:`UnknownKnowledge` keeps which robot's knowledge of which other is unknown since
then, and :meth:`UnknownKnowledge.judge` asks :meth:`fleet.safety.ledger.Ledger.why_not` to leave
exactly those robots out, counting each translation judged so (``not_checkable``).

Why it is sound both ways: the ledger is fed only the copies a recorded ``Delivery`` says were
handed over by a relay still alive to hand them (the caller drops the promised ones and the
fates of a tick closed blind), so it never assumes a packet a robot may lack; and what a robot
may hold beyond that is only packets of ticks <= u.  So:

- ``reach``: robot i's memory of j is unknown from then on until the ledger's newest packet of j
  in i is of a tick > u (then the robot's newest is that same packet: anything unrecorded is
  older), or i rejoined (its memory starts empty), or j rejoined after u (the virtual packet of
  tick k_r - 1 >= u + 1), as ``fleet verify`` treats a recording gap (docs/recording.md);
- ``strict``: only tick k-1's copies count, so tick u + 1 is unknown for every robot and every
  other tick is judged in full.

Checks that need no knowledge (two robots in one cell, swap, commitment, announced cells,
distance, relation R) are untouched.  Pure: no I/O.
"""
from __future__ import annotations

from collections.abc import Iterable, Mapping

from fleet.safety.ledger import Known, Ledger
from robot_agent.grid import Cell
from robot_agent.memory import STRICT


class UnknownKnowledge:
    """Per receiver, the senders it may know more of than the ledger, and since which tick."""

    def __init__(self, roster: Iterable[int], completeness: str) -> None:
        self.roster, self.completeness = tuple(roster), completeness
        self.ticks: list[int] = []                   # ticks closed without a Delivery of their fates
        self.unsure: dict[int, dict[int, int]] = {}  # reach: i -> j -> u (i may hold j's packets <= u)
        self.not_checkable = 0                       # translations judged without some robot

    def tick_unknown(self, u: int) -> None:
        """Tick u's copies reached an unknown subset of the robots (its Delivery never came)."""
        if u in self.ticks:
            return
        self.ticks.append(u)
        if self.completeness != STRICT:
            for i in self.roster:
                for j in self.roster:
                    if j != i:
                        self._mark(i, j, u)

    def copies_unknown(self, receiver: int, sender: int, tick: int) -> None:
        """A copy of ``sender``'s packet of ``tick`` was promised to ``receiver`` and may not come."""
        if self.completeness != STRICT and receiver != sender:
            self._mark(receiver, sender, tick)

    def _mark(self, i: int, j: int, u: int) -> None:
        thr = self.unsure.setdefault(i, {})
        thr[j] = max(thr.get(j, u), u)

    def settle(self, mem: Mapping[int, Mapping[int, Known]], rejoined: Iterable[tuple[int, int, Cell]]) -> None:
        """After the ledger began a tick: what it now knows for sure again (module docstring)."""
        for j, _k_r, _cell in rejoined:
            self.unsure.pop(j, None)  # its memory started again, empty: exactly the ledger's
        for i in list(self.unsure):
            thr = self.unsure[i]
            for j in [j for j, u in thr.items() if mem[i][j].tick > u]:
                del thr[j]
            if not thr:
                del self.unsure[i]

    def skip(self, k: int, i: int) -> frozenset[int]:
        """The robots whose knowledge in robot i the ledger cannot rebuild at tick k."""
        if self.completeness == STRICT:
            return frozenset(j for j in self.roster if j != i) if k - 1 in self.ticks else frozenset()
        return frozenset(self.unsure.get(i, ()))

    def judge(self, ledger: Ledger, k: int, i: int, c: Cell) -> str:
        """:meth:`Ledger.why_not` for robot i entering c at tick k, with the unknown left out."""
        skip = self.skip(k, i)
        if skip:
            self.not_checkable += 1
        return ledger.why_not(i, c, skip)

    def summary(self) -> dict:
        return {"fates_unknown": sorted(self.ticks), "not_checkable": self.not_checkable}


__all__ = ["UnknownKnowledge"]
