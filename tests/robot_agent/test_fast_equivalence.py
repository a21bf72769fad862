"""The optimised shield check and Algorithm 3 give exactly the answers of their direct formulations.

``ref_*`` below are the straightforward implementations (Eq. 13-14 by the metric barrier, Algorithm 3
by a dictionary BFS and a sorted scan); the library versions use a membership test (valid under
Eq. 31) and integer state ids.  Same inputs and the same random stream must give the same output
and consume the same random numbers.
"""
from __future__ import annotations

import random
from collections import deque

from hypothesis import given, strategies as st

from robot_agent.abstraction import INPUTS, Input, all_states, successors
from robot_agent.avoidance import avoidance_trajectory, restricted_paths
from robot_agent.barrier import Others, barrier, safe_inputs
from robot_agent.controller import move_graph
from strategies import grids


def ref_safe_inputs(grid, state, others, r_d, e, beta):
    out = {Input.STAY, Input.LEFT, Input.RIGHT}
    for u in (Input.FWD, Input.BACK):
        succ = successors(grid, state, u)
        if succ and min(barrier(grid, s, others, r_d, e, beta) for s in succ) >= 0:
            out.add(u)
    return frozenset(out)


def ref_restricted_paths(grid, start, excluded):
    _, fwd, _ = move_graph(grid)
    parent = {start: None}
    queue = deque([start])
    while queue:
        s = queue.popleft()
        for _u, t in fwd[s]:
            if t not in parent and (t[0] == s[0] or t[0] not in excluded):
                parent[t] = s
                queue.append(t)
    return parent


def ref_avoidance(grid, start, others, rng, accept_prob=0.1):
    excluded = others.current | others.next | others.blocked
    parent = ref_restricted_paths(grid, start, excluded)
    forbidden = excluded | others.paths | {start[0]}
    depth = {start: 0}
    for s in parent:
        if parent[s] is not None:
            depth[s] = depth[parent[s]] + 1
    best, best_len = None, float("inf")
    for s in sorted(parent):
        if s[0] in forbidden:
            continue
        if depth[s] < best_len and rng.random() < accept_prob:
            best, best_len = s, depth[s]
    if best is None:
        return ()
    out = []
    while best is not None:
        out.append(best)
        best = parent[best]
    return tuple(reversed(out))


@st.composite
def situations(draw):
    grid = draw(grids(max_side=7))
    states = all_states(grid)
    free = grid.free_cells()
    me = draw(st.sampled_from(states)) if states else None
    cells = st.frozensets(st.sampled_from(free), max_size=5) if free else st.just(frozenset())
    others = Others(draw(cells), draw(cells), draw(cells), draw(cells))
    return grid, me, others


@given(situations(), st.sampled_from([(0.0704, 0.02), (0.05, 0.0), (0.0, 0.0), (0.09, 0.02), (0.1, 0.0)]),
       st.booleans())
def test_safe_inputs_equals_the_metric_barrier(sit, params, beta) -> None:
    grid, me, others = sit
    if me is None:
        return
    r_d, e = params
    assert safe_inputs(grid, me, others, r_d, e, beta) == ref_safe_inputs(grid, me, others, r_d, e, beta)


@given(situations(), st.integers(0, 2 ** 32), st.sampled_from([0.1, 0.5, 1.0]))
def test_avoidance_trajectory_equals_the_direct_algorithm_3(sit, seed, p) -> None:
    grid, me, others = sit
    if me is None:
        return
    excluded = others.current | others.next | others.blocked
    assert list(restricted_paths(grid, me, excluded).items()) == list(ref_restricted_paths(grid, me, excluded).items())
    a, b = random.Random(seed), random.Random(seed)
    assert avoidance_trajectory(grid, me, others, a, p) == ref_avoidance(grid, me, others, b, p)
    assert a.random() == b.random()  # the same random numbers were consumed


def test_avoidance_on_a_larger_map_equals_the_direct_algorithm_3() -> None:
    from robot_agent.grid import GridMap
    rng = random.Random(7)
    cells = [(x, y) for x in range(24) for y in range(24)]
    grid = GridMap(24, 24, frozenset(rng.sample(cells, 110)))
    free, states = grid.free_cells(), all_states(grid)
    for trial in range(60):
        pick = lambda k: frozenset(rng.sample(free, k))
        others = Others(pick(12), pick(12), pick(rng.randrange(0, 20)), pick(rng.randrange(0, 150)))
        me = rng.choice(states)
        a, b = random.Random(trial), random.Random(trial)
        assert avoidance_trajectory(grid, me, others, a) == ref_avoidance(grid, me, others, b)
        assert a.random() == b.random()
        for beta in (False, True):
            assert safe_inputs(grid, me, others, 0.0704, 0.02, beta) == ref_safe_inputs(grid, me, others, 0.0704, 0.02, beta)
