"""The conventional composed system (fleet.bench.composed): Fig. 10 counts, safety, closed-loop behaviour."""
from __future__ import annotations

import random
from functools import lru_cache
from itertools import combinations, permutations, product

import pytest

from fleet.bench.composed import compose, composed_controller, input_digits, local_model, rollout, synthesise
from fleet.bench.states import fig10_rows
from fleet.mission.scenario import load_scenario
from robot_agent.controller import DijkstraController
from robot_agent.grid import GridMap

PAPER = load_scenario("paper-n4")
FIG10 = {1: (51, 255), 2: (2550, 63750), 3: (124950, 15618750)}
TINY = GridMap.from_rows(["....", ".@..", "...."])  # 11 free cells, a loop around one obstacle


@lru_cache(maxsize=None)
def paper_position(n: int):
    """The position model of Table 2's first n robots on the paper map, with its controller."""
    return composed_controller(PAPER.grid, [(r.target, None) for r in PAPER.robots[:n]], "position")


@pytest.mark.parametrize("n", [1, 2, 3])
def test_position_model_counts_are_fig10_on_the_paper_map(n: int) -> None:
    comp = paper_position(n)
    row = fig10_rows(PAPER.grid, n)[-1]
    assert (comp.states, comp.examined) == FIG10[n]
    assert (comp.states, comp.examined) == (row["paper_states"], row["paper_transitions"])


@pytest.mark.parametrize("n", [1, 2])
def test_headings_model_counts_are_bench_states_formulas(n: int) -> None:
    comp = compose(PAPER.grid, n, "headings")
    row = fig10_rows(PAPER.grid, n)[-1]
    assert comp.states == row["composed_states"]            # P(F, N) 4^N
    assert comp.defined == row["composed_transitions"]      # N! e_N(w): every robot input defined
    assert comp.examined == 5 ** n * comp.states


def _brute_force_safe(grid: GridMap, n: int, model: str) -> tuple[int, int]:
    """(safe pairs, successor edges) by enumerating every outcome combination."""
    lm = local_model(grid, model)
    safe = edges = 0
    for loc in product(range(lm.size), repeat=n):
        cells = [int(lm.cell_of[l]) for l in loc]
        if len(set(cells)) < n:
            continue
        for u in product(range(5), repeat=n):
            nxt = [int(lm.succ[l, ui]) for l, ui in zip(loc, u)]
            if min(nxt) < 0:
                continue
            choices = [((l, t) if lm.translation[ui] else (t,)) for l, t, ui in zip(loc, nxt, u)]
            ok = True
            outcomes = list(product(*choices))
            for out in outcomes:
                after = [int(lm.cell_of[x]) for x in out]
                swap = any(after[i] == cells[j] and after[j] == cells[i] and after[i] != cells[i]
                           for i, j in combinations(range(n), 2))
                if len(set(after)) < n or swap:
                    ok = False
                    break
            if ok:
                safe += 1
                edges += len(outcomes)
    return safe, edges


@pytest.mark.parametrize("model, n", [("position", 2), ("position", 3), ("headings", 2)])
def test_barrier_keeps_exactly_the_pairs_all_of_whose_outcomes_are_safe(model: str, n: int) -> None:
    comp = compose(TINY, n, model)
    assert (comp.safe, comp.edges) == _brute_force_safe(TINY, n, model)


def test_single_robot_fixed_point_is_the_dijkstra_distance() -> None:
    target = PAPER.robots[0].target
    comp = composed_controller(PAPER.grid, [(target, None)], "headings")
    ctl = DijkstraController(PAPER.grid, target)
    for k, l in enumerate(comp.locals[:, 0]):
        assert comp.rank[k] == ctl.distance(comp.model.states[int(l)])


def test_every_edge_of_the_synthesised_controller_is_safe_and_goes_down() -> None:
    comp = composed_controller(TINY, [((0, 0), None), ((3, 2), None)], "headings")
    lm = comp.model
    for k in range(comp.states):
        r, u = int(comp.rank[k]), int(comp.policy[k])
        if r <= 0:
            continue
        loc = [int(x) for x in comp.locals[k]]
        ud = input_digits(u, comp.n)
        choices = [((l, int(lm.succ[l, ui])) if lm.translation[ui] else (int(lm.succ[l, ui]),))
                   for l, ui in zip(loc, ud)]
        for out in product(*choices):
            if list(out) == loc:
                continue  # the all-stayed retry
            cells = [int(lm.cell_of[x]) for x in out]
            assert len(set(cells)) == comp.n
            assert 0 <= comp.rank[comp.index(out)] < r


@pytest.mark.parametrize("model, grid, robots, p_stay", [
    ("headings", TINY, [((0, 0), 0, (3, 2)), ((3, 2), 2, (0, 0))], 0.0),
    ("headings", TINY, [((0, 0), 0, (3, 2)), ((3, 2), 2, (0, 0))], 0.4),
    ("headings", TINY, [((0, 0), 1, (2, 0)), ((2, 0), 0, (0, 2)), ((0, 2), 3, (0, 0))], 0.3),
    ("position", None, None, 0.3),
])
def test_closed_loop_is_collision_free_and_arrives(model, grid, robots, p_stay) -> None:
    if grid is None:  # Table 2 on the paper map
        grid = PAPER.grid
        robots = [(r.start, r.heading, r.target) for r in PAPER.robots[:3]]
    comp = (paper_position(len(robots)) if grid is PAPER.grid
            else composed_controller(grid, [(t, None) for _, _, t in robots], model))
    start = tuple(comp.model.local(s, h) for s, h, _ in robots)
    for seed in range(5):
        ro = rollout(comp, start, random.Random(seed), p_stay)
        assert ro.collisions == 0 and ro.swaps == 0
        assert ro.arrived
        assert ro.cells[-1] == tuple(t for _, _, t in robots)
        for a, b in zip(ro.cells, ro.cells[1:]):  # independent re-check of the trace
            assert len(set(b)) == len(b)
            assert not any(b[i] == a[j] and b[j] == a[i] and a[i] != b[i]
                           for i, j in permutations(range(len(a)), 2))


def test_goal_states_are_the_product_of_the_robots_goals() -> None:
    comp = synthesise(compose(TINY, 2, "position"), [(0,), (5,)])
    assert int((comp.rank == 0).sum()) == 1
    assert comp.domain == comp.states  # connected map, two robots: every joint state can finish
