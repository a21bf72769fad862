"""Transitions of S^ (Eq. 24-26, Algorithms 1 and 2) for every input, heading, wall and obstacle."""
from __future__ import annotations

import pytest

from robot_agent.abstraction import INPUTS, Input, all_states, count_transitions, enabled_inputs, successors
from robot_agent.grid import GridMap, heading_angle, heading_from_degrees

OPEN = GridMap.from_rows(["...", "...", "..."])  # 3x3, centre (1, 1)
STEP = {0: (1, 0), 1: (0, 1), 2: (-1, 0), 3: (0, -1)}


@pytest.mark.parametrize("h", range(4))
def test_translations_are_nondeterministic_moved_or_stayed(h: int) -> None:
    s = ((1, 1), h)
    dx, dy = STEP[h]
    assert successors(OPEN, s, Input.FWD) == {((1 + dx, 1 + dy), h), s}
    assert successors(OPEN, s, Input.BACK) == {((1 - dx, 1 - dy), h), s}


@pytest.mark.parametrize("h", range(4))
def test_rotations_and_stay_are_deterministic(h: int) -> None:
    s = ((1, 1), h)
    assert successors(OPEN, s, Input.LEFT) == {((1, 1), (h + 1) % 4)}
    assert successors(OPEN, s, Input.RIGHT) == {((1, 1), (h - 1) % 4)}
    assert successors(OPEN, s, Input.STAY) == {s}


def test_heading_wraparound_matches_eq26() -> None:
    assert heading_angle(3) == pytest.approx(-3.14159265 / 2)
    assert successors(OPEN, ((1, 1), 2), Input.LEFT) == {((1, 1), 3)}   # pi + pi/2 -> -pi/2
    assert successors(OPEN, ((1, 1), 3), Input.RIGHT) == {((1, 1), 2)}  # -pi/2 - pi/2 -> pi
    assert heading_from_degrees(270) == 3 and heading_from_degrees(-90) == 3


@pytest.mark.parametrize("h", range(4))
def test_leaving_the_workspace_is_null(h: int) -> None:
    corner = {0: (2, 1), 1: (1, 2), 2: (0, 1), 3: (1, 0)}[h]
    assert successors(OPEN, (corner, h), Input.FWD) == frozenset()
    assert successors(OPEN, (corner, (h + 2) % 4), Input.BACK) == frozenset()
    assert Input.FWD not in enabled_inputs(OPEN, (corner, h))


def test_entering_an_obstacle_is_null_and_algorithm2_excludes_cells() -> None:
    grid = GridMap.from_rows(["...", ".@.", "..."])
    assert successors(grid, ((0, 1), 0), Input.FWD) == frozenset()  # (1, 1) is the obstacle
    assert successors(grid, ((0, 1), 2), Input.BACK) == frozenset()
    assert successors(OPEN, ((0, 1), 0), Input.FWD, excluded={(1, 1)}) == frozenset()
    assert successors(OPEN, ((0, 1), 0), Input.FWD, excluded={(2, 2)}) == {((1, 1), 0), ((0, 1), 0)}
    # rotations are never excluded: they keep the cell
    assert successors(OPEN, ((1, 1), 0), Input.LEFT, excluded={(1, 1)}) == {((1, 1), 1)}


def test_exact_counts_on_open_3x3() -> None:
    # 9 cells x 4 headings; from each state 3 non-translating inputs + translations that stay inside.
    states, pairs, edges = count_transitions(OPEN)
    assert states == 36
    # per cell: FWD+BACK defined over the 4 headings = 2 * (number of in-bounds neighbours)
    neighbours = sum(len([d for d in STEP.values() if OPEN.is_free((x + d[0], y + d[1]))])
                     for x in range(3) for y in range(3))
    assert pairs == 36 * 3 + 2 * neighbours
    assert edges == 36 * 3 + 2 * 2 * neighbours
    assert len(all_states(OPEN)) == 36 and len(INPUTS) == 5


def test_paper_map_has_51_free_cells() -> None:
    from fleet.mission.scenario import load_scenario
    grid = load_scenario("paper-n3").grid
    assert (grid.width, grid.height) == (11, 11)
    assert len(grid.free_cells()) == 51
    assert count_transitions(grid)[0] == 204
