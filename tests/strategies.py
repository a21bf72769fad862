"""Hypothesis strategies for grids and cells."""
from __future__ import annotations

from hypothesis import strategies as st

from robot_agent.grid import GridMap


@st.composite
def grids(draw, min_side: int = 2, max_side: int = 6, max_obstacle_ratio: float = 0.35) -> GridMap:
    w = draw(st.integers(min_side, max_side))
    h = draw(st.integers(min_side, max_side))
    cells = [(x, y) for x in range(w) for y in range(h)]
    k = draw(st.integers(0, int(len(cells) * max_obstacle_ratio)))
    obstacles = draw(st.lists(st.sampled_from(cells), min_size=k, max_size=k, unique=True))
    return GridMap(w, h, frozenset(obstacles))
