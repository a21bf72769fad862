"""Fixtures shared by the world tests: the relation check and the scenario drive loop.

(The test tree is imported with ``--import-mode=importlib``, so helpers are fixtures.)
"""
from __future__ import annotations

import math
from collections.abc import Callable

import pytest

from robot_agent.abstraction import State
from robot_agent.grid import GridMap
from world_sim.model import HEADING_TOL, Pose, World, target_pose, wrap_angle

R_D, E = 0.0704, 0.02
OPEN5 = GridMap.from_rows(["....."] * 5)  # 5 x 5, centre cell (2, 2) at the origin
CENTRE = (2, 2)


def _assert_in_relation(grid: GridMap, pose: Pose, state: State, e: float = E) -> None:
    """``pose`` is within ``e`` (inf-norm) and 0.01 rad of ``state`` (Eq. 27 with Eq. 31's e)."""
    tx, ty, tth = target_pose(grid, state)
    x, y, th = pose
    assert max(abs(x - tx), abs(y - ty)) <= e, (pose, state)
    assert abs(wrap_angle(th - tth)) <= HEADING_TOL, (pose, state)
    assert -math.pi < th <= math.pi


def _drive_scenario(world_kind: str, scenario: str = "paper-n4", drop: float = 0.0, seed: int = 0,
                    max_ticks: int = 400) -> tuple[int, float]:
    """Run ``scenario`` with shield beta, the world executing the simulation's applied inputs.

    Asserts every tick that the world's cells are the simulation's states, that nothing touched
    and that the pose stayed within R; returns ``(ticks until all arrived, min distance)``.
    """
    from fleet.mission.scenario import load_scenario
    from fleet.runtime.sim import FleetSim
    from netem.loss import LinkSpec, LossNetwork
    from world_sim.model import make_world

    sc = load_scenario(scenario)
    sim = FleetSim(sc, "beta", LossNetwork(seed, LinkSpec(drop=drop)), seed)
    starts = {r.robot_id: (r.start, r.heading) for r in sc.robots}
    world: World = make_world(world_kind, sc.grid, starts, sc.r_d, sc.e)
    min_d = math.inf
    try:
        for k in range(max_ticks):
            results = sim.step_all()
            rep = world.execute({i: r.applied for i, r in results.items()})
            expected = {i: (s.cell, s.heading) for i, s in sim.states.items()}
            assert rep.cells == expected, f"tick {k}"
            assert rep.min_distance_m >= 2 * sc.r_d, f"tick {k}"
            assert rep.robot_contacts == () and rep.wall_contacts == (), f"tick {k}"
            assert rep.relation_violations == (), f"tick {k}"
            for i, st in expected.items():
                _assert_in_relation(sc.grid, rep.poses[i], st, sc.e)
            min_d = min(min_d, rep.min_distance_m)
            if all(t is not None for t in sim.result.arrival_tick.values()):
                return k + 1, min_d
    finally:
        world.close()
    raise AssertionError(f"{scenario} did not finish in {max_ticks} ticks")


@pytest.fixture
def in_relation() -> Callable[..., None]:
    """``in_relation(grid, pose, state, e=E)`` asserts the pose is within e / 0.01 rad of state."""
    return _assert_in_relation


@pytest.fixture
def drive_scenario() -> Callable[..., tuple[int, float]]:
    """``drive_scenario(kind, scenario, drop, seed)`` drives a built-in scenario through a world
    with the in-process fleet simulation's decisions; returns (ticks, min distance)."""
    return _drive_scenario
