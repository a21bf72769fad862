"""``fleet verify``: the safety invariants of docs/semantics.md section 3, checked from a recording alone.

This is deliberately a second implementation, sharing nothing with ``fleet.monitor`` (the online
monitor of the simulation and the world): it reads only recorded messages and the run metadata.

Two views of where the robots were are checked separately, so tampering with either shows:

- the *decision view*: the cell each robot sensed at the start of tick k (``robot/*/decision``),
  and after its last step the cell its last packet reports;
- the *pose view*: the world's ``world/poses`` at the start of tick k (cells, and the physical
  pose when it is a real one).

For every tick k with a "before" (start of k) and an "after" (start of k+1) the checks are:

1. ``two robots in one cell``: no cell holds two robots (also at the first tick);
2. ``swap``: no two robots exchange cells during one tick;
3. ``translation with an incomplete inbox``: a robot that changed cell had accepted, for tick
   k-1, a packet from every other robot (``Decision.inbox``);
4. ``entered a cell it had not announced``: a robot that changed cell entered the next cell its
   packet of tick k-1 announced (so nobody moves at tick 0);
5. ``entered a cell blocked by another robot``: the cell is not in the blocked set of another
   robot's packet of tick k-1 (the blocked sets in force during tick k);

and on every recorded pose:

6. ``centre distance below 2 r_d``: robot centres are at least 2 r_d apart;
7. ``pose outside relation R``: |x - x^|, |y - y^| <= g/2 and |theta - theta^| <= 0.01 rad (Eq. 27).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

from recordings.model import Recording
from robot_agent.grid import Cell

ANGLE_TOL = 0.01  # rad, relation R (Eq. 27)
EPS = 1e-9

KINDS = ("two robots in one cell", "swap", "translation with an incomplete inbox",
         "entered a cell it had not announced", "entered a cell blocked by another robot",
         "centre distance below 2 r_d", "pose outside relation R")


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


@dataclass
class Report:
    ticks: int = 0
    robots: int = 0
    transitions: int = 0
    translations: int = 0
    poses_checked: int = 0
    physical_poses: bool = False
    min_distance: float | None = None
    findings: list[Finding] = field(default_factory=list)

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


def check_transition(rec: Recording, k: int, before: dict[int, Cell], after: dict[int, Cell],
                     view: str) -> tuple[list[Finding], int]:
    """Checks 1-5 for tick k; returns the findings and the number of translations."""
    out = _occupancy(k, after, view)
    roster = set(rec.roster)
    movers = sorted(i for i in after if i in before and after[i] != before[i])
    for a in movers:
        for b in movers:
            if a < b and after[a] == before[b] and after[b] == before[a]:
                out.append(Finding(k, KINDS[1], (a, b), (before[a], before[b]), view))
    prev = rec.packets.get(k - 1, {})
    for i in movers:
        d = rec.decisions.get(k, {}).get(i)
        missing = sorted(roster - {i} - set(d.inbox)) if d is not None else sorted(roster - {i})
        if missing:
            why = "no decision recorded" if d is None else f"no packet from {', '.join(f'MR{j}' for j in missing)}"
            out.append(Finding(k, KINDS[2], (i,), (after[i],), view, why))
        mine = prev.get(i)
        if mine is None or tuple(mine[0].next_cell) != after[i]:
            why = (f"no packet of tick {k - 1}" if mine is None
                   else f"announced ({mine[0].next_cell[0]}, {mine[0].next_cell[1]})")
            out.append(Finding(k, KINDS[3], (i,), (after[i],), view, why))
        for j, (p, _) in sorted(prev.items()):
            if j != i and after[i] in {tuple(c) for c in p.blocked}:
                out.append(Finding(k, KINDS[4], (i, j), (after[i],), view, f"blocked by MR{j}"))
    return out, len(movers)


def check_poses(rec: Recording, report: Report) -> None:
    """Checks 6 and 7 on every ``world/poses`` message."""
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
    report = Report(robots=len(rec.roster))
    ticks = rec.ticks
    report.ticks = len(ticks)
    final = {i: c for i, (c, _) in rec.final_cells().items()}
    views = (("robot/*/decision", rec.decision_cells, True), ("world/poses", rec.pose_cells, False))
    for view, cells_at, use_final in views:
        first = True
        for k in ticks:
            before = cells_at(k)
            if not before:
                continue
            if first:
                report.findings.extend(_occupancy(k, before, view))
                first = False
            after = cells_at(k + 1)
            if not after and use_final and k == max(rec.decisions, default=None):
                after = {i: final[i] for i in before if i in final}
            if not after:
                continue
            found, moved = check_transition(rec, k, before, after, view)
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
                 f"{report.translations} translations")
    if report.poses_checked:
        md = f"{report.min_distance:.4f} m" if report.min_distance is not None else "n/a"
        lines.append(f"  {report.poses_checked} poses checked ({'physical' if report.physical_poses else 'cell centres'})"
                     f"; minimum centre distance {md} (2 r_d = {2 * rec.r_d:.4f} m)")
    else:
        lines.append("  no poses recorded: distance and relation R not checked")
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
            "first": None if f is None else {"tick": f.tick, "kind": f.kind, "robots": list(f.robots),
                                             "cells": [list(c) for c in f.cells], "view": f.view,
                                             "detail": f.detail, "text": str(f)}}
