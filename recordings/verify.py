"""``fleet verify``: the safety invariants of docs/semantics.md section 3, checked from a recording alone.

This is deliberately a second implementation, sharing nothing with ``fleet.safety.monitor`` (the online
monitor of the simulation and the world): it reads only recorded messages and the run metadata.
What every robot *knew* is never taken from the robot's own account (``Decision.inbox``): it is
rebuilt by :class:`fleet.safety.ledger.Ledger` (the reference implementation of the completeness rule,
shared with no robot code) from the recorded packets (``robot/*/packet``, by sender and tick),
their per-link fates (``relay/delivery`` rows ``(sender, receiver, copies, reason[, late])``: the
copies of a packet of tick t arrive in the inbox of tick ``t + 1 + late``), and the world's
``Tick`` news (halted and rejoined robots, docs/semantics.md 3b).  A rejoined robot starts again
with an empty memory.  A recording without any ``relay/delivery`` falls back to the robots'
own account (``Decision.received``, else ``Decision.inbox``), and the report says so.

Two views of where the robots were are checked separately, so tampering with either shows:

- the *decision view*: the cell each robot sensed at the start of tick k (``robot/*/decision``),
  and after its last step the cell its last packet reports;
- the *pose view*: the world's ``world/poses`` at the start of tick k (cells, and the physical
  pose when it is a real one).

For every tick k with a "before" (start of k) and an "after" (start of k+1) the checks are:

1. ``two robots in one cell``: no cell holds two robots (also at the first tick);
2. ``swap``: no two robots exchange cells during one tick;
3. ``translation with an incomplete inbox`` (``strict``): a robot that changed cell had exactly
   one copy of every other robot's packet of tick k-1 in its rebuilt inbox (duplicates count as
   missing);
4. ``entered a cell it had not announced``: a robot that changed cell entered the next cell its
   packet of tick k-1 announced (so nobody moves at tick 0);
5. ``entered a cell blocked by another robot``: ``strict``: the cell is not in the blocked set of
   another robot's packet of tick k-1; ``reach``: not in the blocked set of a packet of tick k-1
   the robot held (a fresh one);
6. ``entered a cell in another robot's reach set``: the cell lies outside every other robot's
   reach set ``R_j(k)`` rebuilt from the robot's memory (``reach``; under ``strict``, with a
   complete inbox, ``R_j`` is j's cell and announced next cell);
7. ``entered a cell another robot announced``: the cell is not the next cell another robot j
   announced at tick k-1, unless j was in it;

on every recorded packet of tick k:

8. ``announced another robot's cell``: a next cell other than the sender's own is not the last
   known cell of another robot in the sender's rebuilt memory at tick k (``strict``: of a robot
   whose packet of tick k-1 it received);

and on every recorded pose:

9. ``centre distance below 2 r_d``: robot centres are at least 2 r_d apart;
10. ``pose outside relation R``: |x - x^|, |y - y^| <= g/2 and |theta - theta^| <= 0.01 rad (Eq. 27).

A recording in segments (a recorder restarted by ``fleet run --restart on-failure``) lacks the
messages of the ticks around each restart: :func:`recorder_gaps` names them (``recording gap:
ticks a..b, recorder restart``).  A check that needs a lost message is *not checkable* (counted
per kind), never passed nor failed: checks 4 and 7 (and 5 under ``strict``) need the packets of
tick k-1; checks 3, 5, 6 and 8 need robot i's knowledge of robot j, which is unknown from the
gap until a recorded delivery (or rejoin) gives i something of j newer than the gap, because
i may hold a packet whose fate was lost.  Checks 1, 2, 9 and 10 need no knowledge and are made
on every recorded state (docs/recording.md says exactly what holds across a gap).
"""
from __future__ import annotations

import math
import re
from collections.abc import Iterator
from dataclasses import dataclass, field

from fleet.safety.ledger import Ledger
from fleet.wire import keys
from recordings.model import Recording, message_tick
from robot_agent.grid import Cell
from robot_agent.packet import Packet

ANGLE_TOL = 0.01  # rad, relation R (Eq. 27)
EPS = 1e-9
STRICT, REACH = "strict", "reach"

KINDS = ("two robots in one cell", "swap", "translation with an incomplete inbox",
         "entered a cell it had not announced", "entered a cell blocked by another robot",
         "centre distance below 2 r_d", "pose outside relation R",
         "entered a cell in another robot's reach set", "entered a cell another robot announced",
         "announced another robot's cell")
INCOMPLETE, UNANNOUNCED, BLOCKED = KINDS[2], KINDS[3], KINDS[4]
REACH_SET, ANNOUNCED_BY_OTHER, ANNOUNCED_OTHERS_CELL = KINDS[7], KINDS[8], KINDS[9]
PACKETS_VIEW = "robot/*/packet"
FROM_DELIVERIES = "relay/delivery"
FROM_DECISIONS = "robot/*/decision (no relay/delivery recorded: the robots' own account)"


@dataclass(frozen=True)
class Finding:
    """One violated invariant: when, what, who and where (and from which recorded view)."""

    tick: int
    kind: str
    robots: tuple[int, ...]
    cells: tuple[Cell, ...]
    view: str
    detail: str = ""

    def __str__(self) -> str:
        extra = f" ({self.detail})" if self.detail else ""
        cells = ", ".join(f"({c[0]}, {c[1]})" for c in self.cells)
        robots = ", ".join(f"MR{r}" for r in self.robots)
        return f"tick {self.tick}: {self.kind}: {robots} at {cells} [{self.view}]{extra}"


@dataclass(frozen=True)
class Gap:
    """Ticks ``first..last`` not fully recorded: a recorder restart between two segments."""

    first: int
    last: int
    why: str = "recorder restart"

    def __str__(self) -> str:
        return f"recording gap: ticks {self.first}..{self.last}, {self.why}"


@dataclass
class Report:
    ticks: int = 0
    robots: int = 0
    transitions: int = 0
    translations: int = 0
    poses_checked: int = 0
    physical_poses: bool = False
    min_distance: float | None = None
    completeness: str = STRICT
    knowledge: str = FROM_DELIVERIES    # where the robots' knowledge was rebuilt from
    packets_checked: int = 0
    findings: list[Finding] = field(default_factory=list)
    gaps: list[Gap] = field(default_factory=list)
    unchecked: dict[str, int] = field(default_factory=dict)  # kind -> checks not checkable (gaps)
    unchecked_at: set[tuple[int, str, int]] = field(default_factory=set)  # (tick, kind, robot)

    @property
    def ok(self) -> bool:
        return not self.findings

    @property
    def first(self) -> Finding | None:
        return min(self.findings, key=lambda f: (f.tick, KINDS.index(f.kind))) if self.findings else None


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def _heading_angle(h: int) -> float:
    return (0.0, math.pi / 2, math.pi, -math.pi / 2)[h % 4]


def _occupancy(tick: int, cells: dict[int, Cell], view: str) -> list[Finding]:
    by: dict[Cell, list[int]] = {}
    for i, c in cells.items():
        by.setdefault(c, []).append(i)
    return [Finding(tick, KINDS[0], tuple(sorted(ids)), (c,), view)
            for c, ids in sorted(by.items()) if len(ids) > 1]


# --- the rebuilt knowledge -------------------------------------------------------------------

def _arrivals(rec: Recording) -> dict[int, dict[int, list[Packet]]]:
    """Arrival tick -> receiver -> every copy delivered to it, from the packets and their fates."""
    out: dict[int, dict[int, list[Packet]]] = {}
    if rec.has_deliveries:
        for t, rows in rec.deliveries.items():
            sent = rec.packets.get(t, {})
            for s, r, copies, _reason, late in rows:
                if copies > 0 and s in sent:
                    out.setdefault(t + 1 + max(0, late), {}).setdefault(r, []).extend([sent[s][0]] * copies)
        return out
    for k, per in rec.decisions.items():   # fallback: the robots' own account
        for i, d in per.items():
            got: list[Packet] = []
            pairs = d.received or tuple((j, k - 1) for j in d.inbox)
            for s, t in pairs:
                p = rec.packets.get(t, {}).get(s)
                if p is not None:
                    got.append(p[0])
            out.setdefault(k, {})[i] = got
    return out


def fully_recorded(rec: Recording, t: int) -> bool:
    """Whether tick t's ``Tick``, its ``Delivery`` and every packet the delivery forwards are recorded."""
    if t not in rec.tick_messages or t not in rec.deliveries:
        return False
    sent = rec.packets.get(t, {})
    return all(s in sent for s, _r, copies, _why, _late in rec.deliveries[t] if copies > 0)


def recorder_gaps(rec: Recording) -> list[Gap]:
    """The ticks lost at each segment boundary: after the last fully recorded tick of the segments
    before it, up to the first fully recorded tick after that (or the end of the recording).

    Only segment boundaries make gaps: a single file missing a tick's messages is checked as it
    is (a deleted delivery or packet stays a finding, never an excuse).
    """
    c = rec.contents
    if not c.boundaries:
        return []
    bounds = [0, *c.boundaries, len(c.messages)]
    full = sorted(t for t in rec.ticks if fully_recorded(rec, t))
    end = max(rec.ticks, default=-1)
    out: list[Gap] = []
    lo = -1
    for s in range(len(bounds) - 2):  # the boundary after segment s
        seg = [message_tick(m.topic, m.data) for m in c.messages[bounds[s]:bounds[s + 1]] if m.topic == keys.TICK]
        top = max((t for t in seg if t is not None), default=lo)
        lo = max([lo, *(t for t in full if t <= top)])
        hi = next((t for t in full if t > lo), end + 1)
        if hi > lo + 1 and not (out and out[-1].last >= hi - 1):
            out.append(Gap(lo + 1, hi - 1))
    return out


class Knowledge:
    """The :class:`fleet.safety.ledger.Ledger` driven through a recording, one tick at a time.

    Across a recording gap (:func:`recorder_gaps`), ``unsure[i]`` holds the robots j whose
    packet robot i may hold without the recording saying so: from the gap's first tick until the
    ledger's memory of j in i is newer than the gap (``reach``), or while tick k-1 is lost
    (``strict``).  Checks that need those pairs are counted in ``unchecked``, not made.
    """

    def __init__(self, rec: Recording) -> None:
        self.rec = rec
        self.completeness = rec.completeness
        starts = {i: c for i, (c, _h) in rec.starts.items()}
        roster = rec.roster
        for i in roster:
            if i not in starts:  # no start recorded: only the first recorded cell can stand for it
                first = min(rec.decisions, default=None)
                c = rec.decision_cells(first).get(i) if first is not None else None
                starts[i] = c or rec.pose_cells(min(rec.poses, default=0)).get(i) or (0, 0)
        self.starts = starts
        self.ledger = Ledger(rec.grid, roster, starts, self.completeness, rec.meta.get("shield") == "beta")
        self.arrivals = _arrivals(rec)
        self.halted: dict[int, int] = {}
        self.gaps = recorder_gaps(rec)
        self.lost = {t for g in self.gaps for t in range(g.first, g.last + 1)}
        self.unsure: dict[int, set[int]] = {i: set() for i in roster}
        self.gap_end = -1
        self.unchecked: dict[str, int] = {}
        self.unchecked_at: set[tuple[int, str, int]] = set()  # (tick, kind, robot) not checked

    def not_checkable(self, k: int, kind: str, robot: int, n: int = 1) -> None:
        """Count ``n`` checks of ``kind`` on ``robot``'s tick k that need a message lost in a gap."""
        if n:
            self.unchecked[kind] = self.unchecked.get(kind, 0) + n
            self.unchecked_at.add((k, kind, robot))

    def ticks(self, first: int, last: int) -> Iterator[int]:
        """Advance the ledger through ticks ``first..last``; yields each tick once it is begun."""
        for k in range(first, last + 1):
            halted, rejoined = self.rec.news(k)  # the ledger gives a rejoined robot an empty memory
            self.halted = halted
            self.ledger.begin(k, self.arrivals.get(k, {}), halted, rejoined)
            self._settle(k)
            yield k

    def _settle(self, k: int) -> None:
        """Which pairs are unknown at tick k (see the class docstring)."""
        mem = self.ledger.mem
        begun = [g for g in self.gaps if g.first <= k and g.last > self.gap_end]  # (the first
        if begun:                                  # tick verified may be inside the first gap)
            self.gap_end = max(g.last for g in begun)
            self.unsure = {i: set(mem[i]) for i in mem}
        if self.completeness == STRICT:
            self.unsure = {i: set(mem[i]) if k - 1 in self.lost else set() for i in mem}
            return
        self.unsure = {i: {j for j in js if mem[i][j].tick <= self.gap_end} for i, js in self.unsure.items()}

    def why_not(self, i: int, c: Cell) -> str:
        """What forbade i's move into c, leaving out the robots i's knowledge of is unknown."""
        if i not in self.ledger.mem:
            return "not in the roster"
        skip = frozenset(self.unsure.get(i, ()))
        if skip:
            k = self.ledger.tick
            for kind in (INCOMPLETE, REACH_SET) if self.completeness == STRICT else (REACH_SET, BLOCKED):
                self.not_checkable(k, kind, i, len(skip))
        return self.ledger.why_not(i, c, skip)

    def known_cells(self, i: int) -> set[Cell]:
        """Robot i's last known cells of the others: under strict only of the packets of k-1 held."""
        led = self.ledger
        if i not in led.mem:
            return set()
        unsure = self.unsure.get(i, set())
        if self.completeness == STRICT:
            return {tuple(kn.cell) for j, kn in led.mem[i].items()
                    if led.copies[i].get(j) == 1 and kn.tick == led.tick - 1 and j not in unsure}
        return {tuple(kn.cell) for j, kn in led.mem[i].items() if j not in unsure}


_MR = re.compile(r"MR(\d+)")


def _ledger_findings(k: int, i: int, c: Cell, why: str, completeness: str, view: str) -> list[Finding]:
    if not why:
        return []
    m = _MR.search(why)
    other = (int(m.group(1)),) if m else ()
    if why.startswith("incomplete"):
        return [Finding(k, INCOMPLETE, (i,), (c,), view, why)]
    if why.startswith("blocked"):
        if completeness == STRICT:
            return []  # strict: every packet of k-1 is in force (check 5 below)
        return [Finding(k, BLOCKED, (i, *other), (c,), view, why)]
    return [Finding(k, REACH_SET, (i, *other), (c,), view, why)]


def _announced(rec: Recording, k: int, i: int, c: Cell, prev: dict[int, tuple[Packet, bytes]],
               before: dict[int, Cell], view: str, know: Knowledge) -> list[Finding]:
    """Checks 4, 7 (and 5 under strict) of mover i into c, against the packets of tick k-1.

    When tick k-1 was lost in a recording gap a missing packet may have been sent: the checks that
    need it are not checkable (counted), and only the recorded packets are checked.
    """
    out = []
    lost = k - 1 in know.lost
    strict = know.completeness == STRICT
    mine = prev.get(i)
    if mine is None and lost:
        know.not_checkable(k, UNANNOUNCED, i)
    elif mine is None or tuple(mine[0].next_cell) != c:
        why = (f"no packet of tick {k - 1}" if mine is None
               else f"announced ({mine[0].next_cell[0]}, {mine[0].next_cell[1]})")
        out.append(Finding(k, UNANNOUNCED, (i,), (c,), view, why))
    if lost:
        missing = sum(j not in prev for j in rec.roster if j != i)
        know.not_checkable(k, ANNOUNCED_BY_OTHER, i, missing)
        know.not_checkable(k, BLOCKED, i, missing if strict else 0)
    for j, (p, _) in sorted(prev.items()):
        if j == i:
            continue
        if strict and c in {tuple(b) for b in p.blocked}:
            out.append(Finding(k, BLOCKED, (i, j), (c,), view, f"blocked by MR{j}"))
        if tuple(p.next_cell) == c and before.get(j) != c:
            out.append(Finding(k, ANNOUNCED_BY_OTHER, (i, j), (c,), view, f"MR{j} announced it at tick {k - 1}"))
    return out


def check_transition(rec: Recording, k: int, before: dict[int, Cell], after: dict[int, Cell],
                     view: str, know: Knowledge) -> tuple[list[Finding], int]:
    """Checks 1-7 for tick k (``know`` begun at tick k); returns the findings and the translations."""
    out = _occupancy(k, after, view)
    movers = sorted(i for i in after if i in before and after[i] != before[i])
    for a in movers:
        for b in movers:
            if a < b and after[a] == before[b] and after[b] == before[a]:
                out.append(Finding(k, KINDS[1], (a, b), (before[a], before[b]), view))
    prev = rec.packets.get(k - 1, {})
    for i in movers:
        c = after[i]
        out.extend(_ledger_findings(k, i, c, know.why_not(i, c), know.completeness, view))
        out.extend(_announced(rec, k, i, c, prev, before, view, know))
    return out, len(movers)


def check_announcements(rec: Recording, k: int, know: Knowledge) -> tuple[list[Finding], int]:
    """Check 8 on the packets of tick k (``know`` begun at tick k)."""
    out, n = [], 0
    for i, (p, _) in sorted(rec.packets.get(k, {}).items()):
        n += 1
        nxt = tuple(p.next_cell)
        if nxt == tuple(p.cell):
            continue
        know.not_checkable(k, ANNOUNCED_OTHERS_CELL, i, len(know.unsure.get(i, ())))
        if nxt in know.known_cells(i):
            owners = sorted(j for j, kn in know.ledger.mem.get(i, {}).items() if tuple(kn.cell) == nxt)
            out.append(Finding(k, ANNOUNCED_OTHERS_CELL, (i, *owners), (nxt,), PACKETS_VIEW,
                               "the last known cell of " + ", ".join(f"MR{j}" for j in owners)))
    return out, n


def check_poses(rec: Recording, report: Report) -> None:
    """Checks 9 and 10 on every ``world/poses`` message."""
    g, grid, limit = rec.grid.g, rec.grid, 2 * rec.r_d
    for k, msg in sorted(rec.poses.items()):
        rows = [(int(r[0]), float(r[1]), float(r[2]), float(r[3]), (int(r[4]), int(r[5])), int(r[6]))
                for r in msg.poses]
        report.poses_checked += len(rows)
        for rid, x, y, th, cell, h in rows:
            cx, cy = grid.centre(cell)
            dth = abs(_wrap(th - _heading_angle(h)))
            if abs(x - cx) > g / 2 + EPS or abs(y - cy) > g / 2 + EPS or dth > ANGLE_TOL + EPS:
                report.findings.append(Finding(k, KINDS[6], (rid,), (cell,), "world/poses",
                                               f"pose ({x:.3f}, {y:.3f}, {th:.3f}) vs cell centre "
                                               f"({cx:.3f}, {cy:.3f}) heading {_heading_angle(h):.3f}"))
            if abs(x - cx) > EPS or abs(y - cy) > EPS:
                report.physical_poses = True
        for a in range(len(rows)):
            for b in range(a + 1, len(rows)):
                ra, rb = rows[a], rows[b]
                dist = math.hypot(ra[1] - rb[1], ra[2] - rb[2])
                if report.min_distance is None or dist < report.min_distance:
                    report.min_distance = dist
                if dist < limit - EPS:
                    report.findings.append(Finding(k, KINDS[5], (ra[0], rb[0]), (ra[4], rb[4]), "world/poses",
                                                   f"{dist:.4f} m < {limit:.4f} m"))


def verify(rec: Recording) -> Report:
    """Every invariant over the whole recording; the report lists every finding."""
    know = Knowledge(rec)
    report = Report(robots=len(rec.roster), completeness=know.completeness,
                    knowledge=FROM_DELIVERIES if rec.has_deliveries else FROM_DECISIONS,
                    gaps=know.gaps, unchecked=know.unchecked, unchecked_at=know.unchecked_at)
    ticks = rec.ticks
    report.ticks = len(ticks)
    final = {i: c for i, (c, _) in rec.final_cells().items()}
    last_decision = max(rec.decisions, default=None)
    views = (("robot/*/decision", rec.decision_cells, True), ("world/poses", rec.pose_cells, False))
    first = {view: True for view, _, _ in views}
    tickset = set(ticks)
    last = max([*ticks, *rec.packets], default=-1)
    for k in know.ticks(min([*ticks, *rec.packets], default=0), last):
        found, n = check_announcements(rec, k, know)
        report.findings.extend(found)
        report.packets_checked += n
        if k not in tickset:
            continue
        for view, cells_at, use_final in views:
            before = cells_at(k)
            if not before:
                continue
            if first[view]:
                report.findings.extend(_occupancy(k, before, view))
                first[view] = False
            after = cells_at(k + 1)
            if not after and use_final and k == last_decision:
                after = {i: final[i] for i in before if i in final}
            if not after:
                continue
            found, moved = check_transition(rec, k, before, after, view, know)
            report.findings.extend(found)
            report.transitions += 1
            if use_final:
                report.translations += moved
    check_poses(rec, report)
    return report


def format_report(rec: Recording, report: Report) -> str:
    lines = []
    if report.ok:
        lines.append(f"{rec.path}: OK, every docs/semantics.md section 3 invariant holds")
    else:
        lines.append(f"{rec.path}: VIOLATED: {report.first}")
        if len(report.findings) > 1:
            lines.append(f"  {len(report.findings)} findings in all")
    lines.append(f"  {report.ticks} ticks, {report.robots} robots, {report.transitions} transitions checked, "
                 f"{report.translations} translations, {report.packets_checked} packets checked")
    rule = report.completeness + ("" if "completeness" in rec.meta else " (not recorded: read as strict)")
    lines.append(f"  completeness rule {rule}; knowledge rebuilt from {report.knowledge}")
    if report.poses_checked:
        md = f"{report.min_distance:.4f} m" if report.min_distance is not None else "n/a"
        lines.append(f"  {report.poses_checked} poses checked ({'physical' if report.physical_poses else 'cell centres'})"
                     f"; minimum centre distance {md} (2 r_d = {2 * rec.r_d:.4f} m)")
    else:
        lines.append("  no poses recorded: distance and relation R not checked")
    for g in report.gaps:
        lines.append(f"  {g}")
    if report.unchecked:
        what = ", ".join(f"{kind} {n}" for kind, n in sorted(report.unchecked.items()))
        lines.append(f"  not checkable (they need messages lost in a gap): {sum(report.unchecked.values())} ({what})")
    if rec.events:
        lines.append(f"  note: the run's own monitors recorded {len(rec.events)} event(s) on world/event")
    return "\n".join(lines)


def report_json(rec: Recording, report: Report) -> dict:
    """The ``fleet verify --json`` object."""
    f = report.first
    return {"file": str(rec.path), "ok": report.ok, "ticks": report.ticks, "robots": report.robots,
            "transitions": report.transitions, "translations": report.translations,
            "poses_checked": report.poses_checked, "physical_poses": report.physical_poses,
            "min_distance_m": report.min_distance, "violations": len(report.findings),
            "completeness": report.completeness, "knowledge": report.knowledge,
            "packets_checked": report.packets_checked,
            "kinds": sorted({f.kind for f in report.findings}),
            "gaps": [{"first": g.first, "last": g.last, "why": g.why, "text": str(g)} for g in report.gaps],
            "not_checkable": dict(sorted(report.unchecked.items())),
            "first": None if f is None else {"tick": f.tick, "kind": f.kind, "robots": list(f.robots),
                                             "cells": [list(c) for c in f.cells], "view": f.view,
                                             "detail": f.detail, "text": str(f)}}
