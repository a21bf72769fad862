"""Symbolic control barrier functions B^alpha, B^beta and the safe input set U^B (Eq. 12-14, 32, 36).

``B^(x^) = min over occupied cells c of |centre(x^) - centre(c)|_inf - 2(r_d + e)``.  On a grid
with ``g > 2(r_d + e)`` (Eq. 31) it is negative exactly on the cells of ``P u P'`` (alpha) or
``P u P' u B`` (beta) and positive elsewhere, so ``B^ >= 0`` iff the cell is not occupied,
announced or blocked by another robot (DESIGN.md section 2).

:func:`safe_inputs` (the shield's check, run every tick) uses exactly that membership test when
the grid satisfies Eq. 31 with a margin (:func:`membership_exact`), and the metric formula
otherwise, so both paths give the same answer.
"""
from __future__ import annotations

import math
from collections.abc import Collection
from dataclasses import dataclass
from functools import cached_property

from robot_agent.abstraction import INPUTS, Input, State, intended, successors
from robot_agent.grid import Cell, GridMap

# float slack of |centre(a) - centre(b)|_inf for distinct cells: g * k computed as a difference of
# two products g * (i - o) is within a few ulps of g * k; 1e-9 m is far above that and far below g
_SLACK = 1e-9
_ALWAYS_SAFE = (Input.STAY, Input.LEFT, Input.RIGHT)


@dataclass(frozen=True)
class Others:
    """What a robot knows of the others at one tick: P, P', B and T (Sec. IV-B, IV-C)."""

    current: frozenset[Cell] = frozenset()   # P^
    next: frozenset[Cell] = frozenset()      # P^'
    blocked: frozenset[Cell] = frozenset()   # B^ = union of the others' B^j
    paths: frozenset[Cell] = frozenset()     # T^ = union of the others' planned paths

    def unsafe(self, beta: bool) -> frozenset[Cell]:
        """The cells whose B^ is negative: ``P u P'`` (Eq. 33) or ``P u P' u B`` (Eq. 37)."""
        return self._unsafe_beta if beta else self._unsafe_alpha

    @cached_property
    def _unsafe_alpha(self) -> frozenset[Cell]:
        return self.current | self.next

    @cached_property
    def _unsafe_beta(self) -> frozenset[Cell]:
        return self.current | self.next | self.blocked


def membership_exact(g: float, r_d: float, e: float) -> bool:
    """True when ``B^(x^) >= 0`` iff the cell of x^ is not an occupied cell (Eq. 31 with a margin).

    The cell itself is at distance 0, so ``B^ = -2(r_d + e) < 0`` there; every other cell is at
    least ``g`` away (up to float slack), so ``B^ >= g - 2(r_d + e) > 0`` when ``g > 2(r_d + e)``.
    """
    return r_d + e > 0 and g - 2 * (r_d + e) > _SLACK


def min_clearance(grid: GridMap, cell: Cell, occupied: Collection[Cell], r_d: float, e: float) -> float:
    """min_c |centre(cell) - centre(c)|_inf - 2(r_d + e): the body of Eq. 32 / Eq. 36."""
    if not occupied:
        return math.inf
    x, y = grid.centre(cell)
    d = min(max(abs(x - cx), abs(y - cy)) for cx, cy in map(grid.centre, occupied))
    return d - 2 * (r_d + e)


def barrier(grid: GridMap, state: State, others: Others, r_d: float, e: float, beta: bool) -> float:
    """B^alpha (Eq. 32) or B^beta (Eq. 36) of ``state`` given the others' cells."""
    return min_clearance(grid, state[0], others.unsafe(beta), r_d, e)


def delta_barrier(grid: GridMap, state: State, u: Input, others: Others, r_d: float, e: float,
                  beta: bool) -> float:
    """Delta B^(x^, u) = min over successors of B^ - B^(x^) (Eq. 13); -inf when undefined."""
    succ = successors(grid, state, u)
    if not succ:
        return -math.inf
    b0 = barrier(grid, state, others, r_d, e, beta)
    b1 = min(barrier(grid, s, others, r_d, e, beta) for s in succ)
    return 0.0 if b1 == b0 else b1 - b0  # inf - inf when nobody else is known


def safe_inputs(grid: GridMap, state: State, others: Others, r_d: float, e: float,
                beta: bool) -> frozenset[Input]:
    """U^B(x^) (Eq. 14): inputs whose every successor keeps B^ >= 0.

    ``E`` and the rotations keep the cell, so they are always safe (DESIGN.md section 2) even when
    stale information makes the robot's own cell look unsafe.
    """
    out = list(_ALWAYS_SAFE)
    if membership_exact(grid.g, r_d, e):
        # successors(FWD/BACK) = {moved, stayed} when the moved cell is free (Algorithm 1), else NULL
        unsafe = others.unsafe(beta)
        if state[0] not in unsafe:
            for u in (Input.FWD, Input.BACK):
                c = intended(state, u)[0]
                if c not in unsafe and grid.is_free(c):
                    out.append(u)
        return frozenset(out)
    for u in (Input.FWD, Input.BACK):
        succ = successors(grid, state, u)
        # Delta B^ + B^ >= 0  <=>  min over successors of B^ >= 0 (Eq. 13-14)
        if succ and min(barrier(grid, s, others, r_d, e, beta) for s in succ) >= 0:
            out.append(u)
    return frozenset(out)
