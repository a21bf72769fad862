"""Hypothesis strategies for grids and small fleets."""
from __future__ import annotations

import random

from hypothesis import assume
from hypothesis import strategies as st

from fleet.mission.scenario import RobotSpec, Scenario, validate
from robot_agent.controller import DijkstraController
from robot_agent.grid import GridMap


@st.composite
def grids(draw, min_side: int = 2, max_side: int = 6, max_obstacle_ratio: float = 0.35) -> GridMap:
    w = draw(st.integers(min_side, max_side))
    h = draw(st.integers(min_side, max_side))
    cells = [(x, y) for x in range(w) for y in range(h)]
    k = draw(st.integers(0, int(len(cells) * max_obstacle_ratio)))
    obstacles = draw(st.lists(st.sampled_from(cells), min_size=k, max_size=k, unique=True))
    return GridMap(w, h, frozenset(obstacles))


@st.composite
def fleets(draw) -> Scenario:
    """A valid scenario of 1-6 robots with reachable targets on a random 3x3..7x7 grid."""
    grid: GridMap = draw(grids(min_side=3, max_side=7, max_obstacle_ratio=0.3))
    free = grid.free_cells()
    assume(len(free) >= 3)
    n = draw(st.integers(1, min(6, len(free) - 1)))
    rng = random.Random(draw(st.integers(0, 2**32)))
    starts, targets = rng.sample(free, n), rng.sample(free, n)
    specs = tuple(RobotSpec(i + 1, s, rng.randrange(4), t) for i, (s, t) in enumerate(zip(starts, targets)))
    for r in specs:
        assume(DijkstraController(grid, r.target).distance((r.start, r.heading)) >= 0)
    sc = Scenario("prop", grid, specs)
    validate(sc)
    return sc
