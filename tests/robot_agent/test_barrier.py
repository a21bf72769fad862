"""B^alpha, B^beta, Delta B^ and U^B on hand cases (Eq. 12-14, 32, 36)."""
from __future__ import annotations

import math

import pytest

from robot_agent.abstraction import Input
from robot_agent.barrier import Others, barrier, delta_barrier, safe_inputs
from robot_agent.grid import GridMap

G = GridMap.from_rows(["....", "....", "...."])  # 4 x 3, g = 0.2
R, E = 0.0704, 0.02
ME = ((1, 1), 0)  # facing +x: FWD -> (2, 1), BACK -> (0, 1)


def test_barrier_values_match_eq32() -> None:
    o = Others(current=frozenset({(3, 1)}))
    assert barrier(G, ME, o, R, E, beta=False) == pytest.approx(0.4 - 2 * (R + E))
    assert barrier(G, ((3, 1), 0), o, R, E, beta=False) == pytest.approx(-2 * (R + E))
    assert barrier(G, ME, Others(), R, E, beta=False) == math.inf


def test_alpha_ignores_blocked_cells_beta_does_not() -> None:
    o = Others(blocked=frozenset({(2, 1)}))
    assert barrier(G, ((2, 1), 0), o, R, E, beta=False) == math.inf
    assert barrier(G, ((2, 1), 0), o, R, E, beta=True) < 0
    assert Input.FWD in safe_inputs(G, ME, o, R, E, beta=False)
    assert Input.FWD not in safe_inputs(G, ME, o, R, E, beta=True)


@pytest.mark.parametrize("where", ["current", "next"])
def test_translation_into_occupied_or_announced_cell_is_unsafe(where: str) -> None:
    o = Others(**{where: frozenset({(2, 1)})})
    u = safe_inputs(G, ME, o, R, E, beta=False)
    assert Input.FWD not in u and Input.BACK in u
    assert delta_barrier(G, ME, Input.FWD, o, R, E, False) + barrier(G, ME, o, R, E, False) < 0


def test_stay_and_rotations_always_safe_even_when_own_cell_looks_unsafe() -> None:
    o = Others(next=frozenset({(1, 1)}))  # stale info: someone announced my cell
    u = safe_inputs(G, ME, o, R, E, beta=True)
    assert {Input.STAY, Input.LEFT, Input.RIGHT} <= u
    # the 'stayed' successor of a translation is my own (unsafe-looking) cell: Eq. 14 forbids it
    assert Input.FWD not in u and Input.BACK not in u


def test_undefined_translation_is_not_in_u_b() -> None:
    u = safe_inputs(G, ((3, 1), 0), Others(), R, E, beta=False)  # FWD leaves the map
    assert Input.FWD not in u and Input.BACK in u
    assert delta_barrier(G, ((3, 1), 0), Input.FWD, Others(), R, E, False) == -math.inf


def test_diagonal_neighbour_does_not_block() -> None:
    o = Others(current=frozenset({(2, 2)}))
    assert Input.FWD in safe_inputs(G, ME, o, R, E, beta=False)
