"""Algorithm 3: the avoidance trajectory of the deadlock-avoiding AS-Shield beta (Sec. IV-C).

Dijkstra runs from the robot's current state on the restricted model of Algorithm 2, where the
cells ``P u P' u B`` of the other robots are removed.  Every state whose cell is outside
``O u P u P' u B u T`` (and is not the robot's own cell, which would be no avoidance at all) is a
candidate temporal destination; scanning them in a fixed order, a strictly shorter path replaces
the best one only when ``rand() % 10 == 0`` (probability ``accept_prob``), which the paper adds to
break livelocks.  The randomness comes from the injected ``rng``.

The search runs on integer state ids shared per map (:func:`state_index`): the ids follow the
sorted order of the states, which is the scan order of Algorithm 3's loop, so the scan is a walk
over the sorted reached ids.  The BFS visits the moves in the controller's tie order, first in
first out, exactly as the dictionary formulation of :func:`restricted_paths` does.
"""
from __future__ import annotations

import random
from dataclasses import dataclass
from functools import lru_cache

from robot_agent.abstraction import INPUTS, Input, State, intended
from robot_agent.barrier import Others
from robot_agent.controller import move_graph
from robot_agent.grid import Cell, GridMap
from robot_agent.statebits import bfs_levels, cone, state_bits


@dataclass(frozen=True)
class StateIndex:
    """Integer ids of one map's states (sorted order) and their moves, shared by every robot."""

    states: tuple[State, ...]                      # id -> state, sorted
    cell_ids: dict[Cell, int]                      # free cell -> cell id
    cell_of: tuple[int, ...]                       # state id -> cell id
    moves: tuple[tuple[tuple[int, int], ...], ...]  # state id -> ((target id, target cell id or -1), ...)


@lru_cache(maxsize=32)
def state_index(grid: GridMap) -> StateIndex:
    """The :class:`StateIndex` of ``grid``; moves keep the tie order of :func:`move_graph`.

    A move's cell id is -1 when it keeps the cell (a rotation), so Algorithm 2's exclusion never
    applies to it.
    """
    states, fwd, _ = move_graph(grid)
    ordered = tuple(sorted(states))
    sid = {s: i for i, s in enumerate(ordered)}
    cells = sorted({s[0] for s in ordered})
    cid = {c: i for i, c in enumerate(cells)}
    moves = tuple(tuple((sid[t], -1 if t[0] == s[0] else cid[t[0]]) for _u, t in fwd[s]) for s in ordered)
    return StateIndex(ordered, cid, tuple(cid[s[0]] for s in ordered), moves)


def _mask(idx: StateIndex, cells) -> bytearray:
    m = bytearray(len(idx.cell_ids))
    get = idx.cell_ids.get
    for c in cells:
        i = get(c)
        if i is not None:
            m[i] = 1
    return m


def _bfs(idx: StateIndex, start: int, excluded: bytearray) -> tuple[list[int], list[int], list[int]]:
    """(discovery order, parent id or -1, depth or -1) of the FIFO BFS from ``start``."""
    n = len(idx.states)
    parent = [-1] * n
    depth = [-1] * n
    depth[start] = 0
    order = [start]
    moves = idx.moves
    i = 0
    while i < len(order):
        s = order[i]
        i += 1
        d = depth[s] + 1
        for t, c in moves[s]:
            if depth[t] < 0 and (c < 0 or not excluded[c]):
                depth[t] = d
                parent[t] = s
                order.append(t)
    return order, parent, depth


def restricted_paths(grid: GridMap, start: State, excluded: frozenset[Cell]) -> dict[State, State | None]:
    """BFS tree (state -> parent) of Algorithm 2's model from ``start`` (unit input costs).

    Insertion order is the BFS discovery order (parents before children).
    """
    idx = state_index(grid)
    order, parent, _ = _bfs(idx, _ids(grid)[start], _mask(idx, excluded))
    st = idx.states
    return {st[s]: (st[parent[s]] if parent[s] >= 0 else None) for s in order}


@lru_cache(maxsize=32)
def _ids(grid: GridMap) -> dict[State, int]:
    return {s: i for i, s in enumerate(state_index(grid).states)}


def avoidance_trajectory(grid: GridMap, start: State, others: Others, rng: random.Random,
                         accept_prob: float = 0.1) -> tuple[State, ...]:
    """Algorithm 3: a state sequence from ``start`` to a temporal destination, or ``()``.

    Line 5's Dijkstra is a BFS over state sets (:mod:`robot_agent.statebits`).  Lines 6-25 scan
    the states in sorted order; a candidate draws ``rng.random()`` only when its path is shorter
    than the best so far, so the scan jumps straight to the next such candidate (the lowest bit
    of the candidates after it at depth < best).  The path to the chosen destination is the
    parent chain of the FIFO BFS of :func:`restricted_paths`, which is the lexicographically
    smallest shortest input sequence in the tie order: it is rebuilt forwards through the states
    that lie on a shortest path to the destination.
    """
    sb = state_bits(grid)
    excluded = sb.cells(others.current | others.next | others.blocked)
    lv = bfs_levels(sb, sb.index(start), sb.free & ~excluded)
    rest = lv.reached & ~(excluded | sb.cells(others.paths) | sb.cells((start[0],)))
    rand = rng.random
    best = best_len = -1
    while True:
        pool = rest if best < 0 else rest & lv.reach[best_len - 1]  # depth < best_len
        if not pool:
            break
        low = pool & -pool
        rest &= ~((low << 1) - 1)  # the scan has passed this candidate
        if rand() < accept_prob:
            best = low.bit_length() - 1
            best_len = lv.depth(best)
    if best < 0:
        return ()
    on_path = cone(sb, lv, best)
    _, fwd, _ = move_graph(grid)
    path = [start]
    for k in range(1, len(on_path)):
        for _u, t in fwd[path[-1]]:  # tie order: the FIFO BFS's first parent
            if on_path[k] >> sb.index(t) & 1:
                path.append(t)
                break
    return tuple(path)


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

