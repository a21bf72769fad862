"""The kinematic world: ideal motion primitives, for large or fast runs (no physics engine).

Each tick every robot's pose jumps to the intended successor of its abstract state (cell centre
and heading), so the pose is always exactly in the relation R of Eq. 27 with its commanded state
(zero position error).  What is still checked is the motion *during* the tick: every robot moves
in a straight line from its old to its new centre at constant speed over the tick, and the
minimum centre distance over that motion is computed in closed form for every pair (exact, so a
swap of two robots, which passes through distance 0 halfway, is always caught).
"""
from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from robot_agent.abstraction import Input, State, intended
from robot_agent.grid import GridMap
from world_sim.model import Pose, WorldTickReport, check_geometry, related_state, target_pose


def validate_starts(grid: GridMap, starts: Mapping[int, State]) -> None:
    """Raise ValueError unless every start cell is free and no two robots share one."""
    seen: dict = {}
    for rid, (cell, h) in starts.items():
        if not grid.is_free(cell):
            raise ValueError(f"robot {rid} starts in {cell}, which is not a free cell")
        if h not in (0, 1, 2, 3):
            raise ValueError(f"robot {rid} has heading {h}, expected 0..3")
        if cell in seen:
            raise ValueError(f"robots {seen[cell]} and {rid} both start in {cell}")
        seen[cell] = rid


def swept_min_distance(p0: np.ndarray, p1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pairwise minimum distance of points moving linearly from ``p0`` to ``p1`` (shape (N, 2)).

    Returns ``(d, (i, j))``: the minimum over t in [0, 1] of ``|a_i(t) - a_j(t)|`` for every pair
    i < j, with the pair indices.  The relative motion is linear, so the minimiser is the clipped
    projection ``t* = clip(-(d0 . dv) / |dv|^2, 0, 1)``.
    """
    i, j = np.triu_indices(len(p0), k=1)
    d0 = p0[i] - p0[j]
    dv = (p1[i] - p0[i]) - (p1[j] - p0[j])
    vv = np.einsum("ij,ij->i", dv, dv)
    t = np.where(vv > 0, -np.einsum("ij,ij->i", d0, dv) / np.where(vv > 0, vv, 1.0), 0.0)
    t = np.clip(t, 0.0, 1.0)
    return np.hypot(*(d0 + t[:, None] * dv).T), (i, j)


class KinematicWorld:
    """Ideal-motion :class:`~world_sim.model.World`: poses jump to the intended successor."""

    def __init__(self, grid: GridMap, starts: Mapping[int, State], r_d: float, e: float,
                 tick_s: float = 1.0) -> None:
        check_geometry(grid, r_d, e)
        validate_starts(grid, starts)
        if tick_s <= 0:
            raise ValueError(f"tick_s must be positive, got {tick_s}")
        self.grid, self.r_d, self.e, self.tick_s = grid, r_d, e, tick_s
        self.ids: tuple[int, ...] = tuple(sorted(starts))
        self.states: dict[int, State] = {i: starts[i] for i in self.ids}
        self.sim_time_s = 0.0

    def poses(self) -> dict[int, Pose]:
        return {i: target_pose(self.grid, s) for i, s in self.states.items()}

    def execute(self, commands: Mapping[int, Input]) -> WorldTickReport:
        """Move every robot to ``intended(state, u)``; unknown robot ids raise KeyError."""
        for rid in commands:
            if rid not in self.states:
                raise KeyError(f"command for unknown robot {rid}")
        before = self.states
        after = {i: intended(s, commands.get(i, Input.STAY)) for i, s in before.items()}
        g = self.grid
        p0 = np.array([g.centre(before[i][0]) for i in self.ids], dtype=float).reshape(-1, 2)
        p1 = np.array([g.centre(after[i][0]) for i in self.ids], dtype=float).reshape(-1, 2)
        min_d, contacts = float("inf"), []
        if len(self.ids) > 1:
            d, (pi, pj) = swept_min_distance(p0, p1)
            min_d = float(d.min())
            contacts = [(self.ids[a], self.ids[b]) for a, b in zip(pi[d < 2 * self.r_d], pj[d < 2 * self.r_d])]
        # A disk of radius r_d < g/2 moving between two adjacent free cells stays inside their
        # union, so it touches a wall exactly when it is sent into an obstacle or off the map.
        walls = tuple(i for i in self.ids if not g.is_free(after[i][0]))
        self.states = after
        self.sim_time_s += self.tick_s
        poses = self.poses()
        return WorldTickReport(
            poses=poses, cells={i: related_state(g, p) for i, p in poses.items()},
            min_distance_m=min_d, robot_contacts=tuple(sorted(contacts)), wall_contacts=walls,
            relation_violations=(), sim_time_s=self.sim_time_s)

    def close(self) -> None:
        """Nothing to release."""
