"""Algorithm 3: the avoidance trajectory of the deadlock-avoiding AS-Shield beta (Sec. IV-C).

Dijkstra runs from the robot's current state on the restricted model of Algorithm 2, where the
cells ``P u P' u B`` of the other robots are removed.  Every state whose cell is outside
``O u P u P' u B u T`` (and is not the robot's own cell, which would be no avoidance at all) is a
candidate temporal destination; scanning them in a fixed order, a strictly shorter path replaces
the best one only when ``rand() % 10 == 0`` (probability ``accept_prob``), which the paper adds to
break livelocks.  The randomness comes from the injected ``rng``.
"""
from __future__ import annotations

import random
from collections import deque

from robot_agent.abstraction import INPUTS, Input, State, intended
from robot_agent.barrier import Others
from robot_agent.controller import move_graph
from robot_agent.grid import Cell, GridMap


def restricted_paths(grid: GridMap, start: State, excluded: frozenset[Cell]) -> dict[State, State | None]:
    """BFS tree (state -> parent) of Algorithm 2's model from ``start`` (unit input costs)."""
    _, fwd, _ = move_graph(grid)
    parent: dict[State, State | None] = {start: None}
    queue = deque([start])
    while queue:
        s = queue.popleft()
        for _u, t in fwd[s]:
            if t not in parent and (t[0] == s[0] or t[0] not in excluded):
                parent[t] = s
                queue.append(t)
    return parent


def _unwind(parent: dict[State, State | None], goal: State) -> tuple[State, ...]:
    out: list[State] = []
    cur: State | None = goal
    while cur is not None:
        out.append(cur)
        cur = parent[cur]
    return tuple(reversed(out))


def avoidance_trajectory(grid: GridMap, start: State, others: Others, rng: random.Random,
                         accept_prob: float = 0.1) -> tuple[State, ...]:
    """Algorithm 3: a state sequence from ``start`` to a temporal destination, or ``()``."""
    excluded = others.current | others.next | others.blocked
    parent = restricted_paths(grid, start, excluded)
    forbidden = excluded | others.paths | {start[0]}
    depth: dict[State, int] = {start: 0}
    for s in parent:  # BFS insertion order gives parents before children
        p = parent[s]
        if p is not None:
            depth[s] = depth[p] + 1
    best: State | None = None
    best_len = float("inf")
    for s in sorted(parent):
        if s[0] in forbidden:
            continue
        if depth[s] < best_len and rng.random() < accept_prob:
            best, best_len = s, depth[s]
    return _unwind(parent, best) if best is not None else ()


def trajectory_cells(traj: tuple[State, ...]) -> frozenset[Cell]:
    """B^i: every cell on the trajectory, the robot's own cell included."""
    return frozenset(s[0] for s in traj)


def trajectory_input(traj: tuple[State, ...]) -> Input:
    """The input that takes ``traj[0]`` to ``traj[1]`` (``E`` at the temporal destination)."""
    if len(traj) < 2:
        return Input.STAY
    for u in INPUTS:
        if intended(traj[0], u) == traj[1]:
            return u
    raise ValueError(f"trajectory step {traj[0]} -> {traj[1]} is not one input")

