"""The finite abstraction S^ of one robot (paper Eq. 24-26, Algorithms 1 and 2).

A state is ``(cell, heading)``.  Five inputs: ``T+``/``T-`` translate one cell forwards/backwards
along the heading, ``R+``/``R-`` rotate by +-pi/2, ``E`` stays (DESIGN.md section 1).  Translations
are nondeterministic: the successor set is ``{moved, stayed}`` because a robot that detected a
packet dropout refuses to translate (Eq. 24).  A transition that leaves the workspace or enters an
obstacle (Algorithm 1), or, in the restricted model of Algorithm 2, a cell of ``P u P' u B``,
is undefined and returns the empty set.
"""
from __future__ import annotations

from collections.abc import Collection
from enum import IntEnum

from robot_agent.grid import Cell, GridMap, Heading, HEADINGS, heading_vector

State = tuple[Cell, Heading]


class Input(IntEnum):
    """The five abstract inputs of U^ (Eq. 25); values are the wire encoding."""

    STAY = 0   # u_eps
    FWD = 1    # u_t+ : +g along the heading
    BACK = 2   # u_t- : -g along the heading
    LEFT = 3   # u_r+ : +pi/2
    RIGHT = 4  # u_r- : -pi/2

    @property
    def is_translation(self) -> bool:
        return self in (Input.FWD, Input.BACK)

    @property
    def symbol(self) -> str:
        return ("E", "T+", "T-", "R+", "R-")[self.value]


INPUTS: tuple[Input, ...] = tuple(Input)


def intended(state: State, u: Input) -> State:
    """The successor Eq. 26 intends for ``u``, ignoring the map (no 'stayed' branch)."""
    (x, y), h = state
    if u is Input.FWD or u is Input.BACK:
        dx, dy = heading_vector(h)
        s = 1 if u is Input.FWD else -1
        return ((x + s * dx, y + s * dy), h)
    if u is Input.LEFT:
        return ((x, y), (h + 1) % 4)
    if u is Input.RIGHT:
        return ((x, y), (h - 1) % 4)
    return state


def successors(grid: GridMap, state: State, u: Input,
               excluded: Collection[Cell] = ()) -> frozenset[State]:
    """r^(x, u): the successor set of Eq. 24/26 under Algorithm 1 (or 2 with ``excluded``).

    ``excluded`` holds the cells Algorithm 2 removes (``P u P' u B`` of the other robots); with
    the default empty collection this is Algorithm 1.  Returns the empty set for NULL.
    """
    nxt = intended(state, u)
    if not u.is_translation:
        return frozenset({nxt})
    cell = nxt[0]
    if not grid.is_free(cell) or cell in excluded:
        return frozenset()
    return frozenset({nxt, state})


def enabled_inputs(grid: GridMap, state: State, excluded: Collection[Cell] = ()) -> list[Input]:
    """U(x) = the inputs with a non-empty successor set (Definition 1)."""
    return [u for u in INPUTS if successors(grid, state, u, excluded)]


def all_states(grid: GridMap) -> list[State]:
    """X^ restricted to free cells, in a fixed order (cell-major, then heading)."""
    return [(c, h) for c in grid.free_cells() for h in HEADINGS]


def count_transitions(grid: GridMap) -> tuple[int, int, int]:
    """(states, defined state-input pairs, successor edges) of S^ on ``grid``."""
    states = all_states(grid)
    pairs = edges = 0
    for s in states:
        for u in INPUTS:
            n = len(successors(grid, s, u))
            pairs += n > 0
            edges += n
    return len(states), pairs, edges
