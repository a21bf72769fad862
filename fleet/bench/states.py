"""``fleet bench states``: Fig. 10's state and transition counts, the paper's and our own.

Conventional method [31]: the N robots' abstractions composed into one system.  The paper counts
positions only: ``51!/(51-N)!`` states and ``5^N`` times as many transitions.  Our abstraction also
has headings, so its composed system has ``P(F, N) * 4^N`` states, and its defined joint
state-input pairs are ``N! * e_N(w)`` with ``w(c)`` the defined inputs summed over the four headings
of cell ``c`` and ``e_N`` the elementary symmetric polynomial (distinct cells, every robot's input
defined by Algorithm 1).  With AS-Shields each robot keeps its own controller and shield: the
paper's ``102N`` states and ``510N`` transitions, ours ``2 * 4F * N`` and ``2 * pairs * N``.
"""
from __future__ import annotations

import argparse
import json
from math import perm

from fleet.mission.scenario import load_scenario
from robot_agent.abstraction import HEADINGS, INPUTS, successors
from robot_agent.grid import GridMap


def elementary_symmetric(ws: list[int], n: int) -> int:
    """e_n(ws) by the standard O(len * n) recurrence (exact integers)."""
    e = [1] + [0] * n
    for w in ws:
        for k in range(n, 0, -1):
            e[k] += e[k - 1] * w
    return e[n]


def cell_weights(grid: GridMap) -> list[int]:
    return [sum(1 for h in HEADINGS for u in INPUTS if successors(grid, (c, h), u)) for c in grid.free_cells()]


def fig10_rows(grid: GridMap, max_n: int) -> list[dict]:
    free = len(grid.free_cells())
    ws = cell_weights(grid)
    pairs = sum(ws)
    rows = []
    for n in range(1, max_n + 1):
        fact = perm(n)
        rows.append({"n": n, "paper_states": perm(free, n), "paper_transitions": 5 ** n * perm(free, n),
                     "composed_states": perm(free, n) * 4 ** n,
                     "composed_transitions": fact * elementary_symmetric(ws, n),
                     "paper_shield_states": 2 * free * n, "paper_shield_transitions": 2 * 5 * free * n,
                     "shield_states": 2 * 4 * free * n, "shield_transitions": 2 * pairs * n})
    return rows


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("states", help="Fig. 10: composed-system vs AS-Shield state/transition counts")
    p.add_argument("--scenario", default="paper-n3", help="scenario whose map is counted")
    p.add_argument("--max-n", type=int, default=6)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_states)


def cmd_states(args: argparse.Namespace) -> int:
    from fleet.wire.errors import UserError
    if args.max_n < 1:
        raise UserError("--max-n", "must be at least 1")
    grid = load_scenario(args.scenario).grid
    rows = fig10_rows(grid, args.max_n)
    if args.json:
        print(json.dumps({"map_free_cells": len(grid.free_cells()), "rows": rows}))
        return 0
    print(f"Fig. 10 on {args.scenario}'s map ({len(grid.free_cells())} free cells)")
    hdr = ("N", "paper states", "paper trans.", "ours states", "ours trans.",
           "shield paper st/tr", "shield ours st/tr")
    print(f"{hdr[0]:>2} {hdr[1]:>16} {hdr[2]:>18} {hdr[3]:>20} {hdr[4]:>22} {hdr[5]:>18} {hdr[6]:>18}")
    for r in rows:
        print(f"{r['n']:>2} {r['paper_states']:>16,} {r['paper_transitions']:>18,} {r['composed_states']:>20,} "
              f"{r['composed_transitions']:>22,} {r['paper_shield_states']:>8}/{r['paper_shield_transitions']:<9}"
              f" {r['shield_states']:>8}/{r['shield_transitions']:<9}")
    return 0
