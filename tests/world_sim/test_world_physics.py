"""The PyBullet world: closed-loop primitives keep the relation R (Eq. 27) within e (Eq. 31),
and the monitor reports distances and contacts truthfully (it does detect real contacts)."""
from __future__ import annotations

import math
import random

import pytest

from robot_agent.abstraction import INPUTS, Input, intended, successors
from robot_agent.grid import GridMap
from world_sim.model import make_world
from world_sim.physics import PhysicsWorld
R_D, E = 0.0704, 0.02
OPEN5 = GridMap.from_rows(["....."] * 5)  # 5 x 5, centre cell (2, 2) at the origin
CENTRE = (2, 2)


@pytest.mark.parametrize("h", range(4))
@pytest.mark.parametrize("u", INPUTS, ids=lambda u: u.name)
def test_every_primitive_ends_in_relation_with_the_intended_successor(h: int, u: Input, in_relation
                                                                         ) -> None:
    with PhysicsWorld(OPEN5, {1: (CENTRE, h)}, R_D, E) as w:
        rep = w.execute({1: u})
        want = intended((CENTRE, h), u)
        assert rep.cells == {1: want}
        assert rep.relation_violations == () and rep.wall_contacts == ()
        in_relation(OPEN5, rep.poses[1], want)
        assert w.poses() == rep.poses and rep.sim_time_s == 1.0


def test_twenty_random_valid_primitives_keep_relation_every_tick(in_relation) -> None:
    grid = GridMap.from_rows([".....", ".@...", "...@.", "....."])
    state = ((0, 0), 0)
    rng = random.Random(7)
    w = make_world("physics", grid, {1: state}, R_D, E)
    try:
        for k in range(20):
            u = rng.choice([u for u in INPUTS if successors(grid, state, u)])
            state = intended(state, u)
            rep = w.execute({1: u})
            assert rep.cells == {1: state}, f"tick {k}"
            assert rep.relation_violations == () and rep.wall_contacts == (), f"tick {k}"
            in_relation(grid, rep.poses[1], state)
            assert rep.sim_time_s == pytest.approx(k + 1.0)
    finally:
        w.close()


@pytest.mark.parametrize("layout", ["back-to-back", "side-by-side"])
def test_adjacent_robots_moving_apart_never_touch(layout: str) -> None:
    if layout == "back-to-back":  # (1,2) faces -x, (2,2) faces +x: both drive forwards
        starts, cmds = {1: ((1, 2), 2), 2: ((2, 2), 0)}, {1: Input.FWD, 2: Input.FWD}
    else:                         # both face +y in neighbouring columns: one forwards, one back
        starts, cmds = {1: ((1, 2), 1), 2: ((2, 2), 1)}, {1: Input.FWD, 2: Input.BACK}
    with PhysicsWorld(OPEN5, starts, R_D, E) as w:
        rep = w.execute(cmds)
        assert rep.robot_contacts == () and rep.wall_contacts == ()
        assert rep.min_distance_m >= 2 * R_D
        assert rep.min_distance_m == pytest.approx(OPEN5.g, abs=0.005)  # the start distance
        assert rep.relation_violations == ()


def test_monitor_detects_a_robot_robot_collision() -> None:
    """The protocol never does this; the world must see it.

    Rigid bodies do not interpenetrate, so the centres stop at about 2 r_d: the contact pair is
    the evidence, the minimum distance only drops to (just about) 2 r_d.
    """
    with PhysicsWorld(OPEN5, {1: ((1, 2), 0), 2: ((2, 2), 2)}, R_D, E) as w:
        rep = w.execute({1: Input.FWD, 2: Input.FWD})  # a head-on swap attempt
        assert rep.robot_contacts == ((1, 2),)
        assert rep.min_distance_m == pytest.approx(2 * R_D, abs=1e-3)
        assert set(rep.relation_violations) == {1, 2}


def test_a_robot_driven_into_a_wall_is_reported_and_the_tick_still_ends() -> None:
    grid = GridMap.from_rows(["...", ".@.", "..."])
    with PhysicsWorld(grid, {1: ((0, 1), 0)}, R_D, E) as w:
        rep = w.execute({1: Input.FWD})
        assert rep.wall_contacts == (1,) and rep.relation_violations == (1,)
        assert rep.cells[1] != ((1, 1), 0) and rep.sim_time_s == 1.0


def test_paper_n4_physics_follows_the_fleet_simulation(drive_scenario) -> None:
    ticks, min_d = drive_scenario("physics", "paper-n4")
    assert ticks > 10 and min_d >= 2 * R_D


@pytest.mark.parametrize("scenario, drop, seed", [("paper-n4", 0.3, 1), ("paper-n3", 0.1, 2)])
def test_lossy_runs_physics_follow_the_fleet_simulation(drive_scenario, scenario: str, drop: float,
                                                        seed: int) -> None:
    """With packet dropouts robots hold translations (Eq. 24); the world must still agree."""
    ticks, min_d = drive_scenario("physics", scenario, drop, seed)
    assert min_d >= 2 * R_D


def test_stepping_the_idle_rest_of_the_tick_changes_nothing_observable() -> None:
    starts = {1: ((1, 1), 0), 2: ((3, 3), 2)}
    seq = [Input.FWD, Input.LEFT, Input.BACK, Input.STAY, Input.RIGHT]
    for skip in (True, False):
        with PhysicsWorld(OPEN5, starts, R_D, E, skip_idle=skip) as w:
            states = dict(starts)
            for u in seq:
                states = {i: intended(s, u) for i, s in states.items()}
                rep = w.execute({1: u, 2: u})
                assert rep.cells == states and rep.relation_violations == ()
            if skip:
                assert w.physics_steps < len(seq) * w.steps_per_tick
            else:
                assert w.physics_steps == len(seq) * w.steps_per_tick


def test_deterministic_and_independent_worlds_in_one_process() -> None:
    a = PhysicsWorld(OPEN5, {1: (CENTRE, 0)}, R_D, E)
    b = PhysicsWorld(OPEN5, {1: (CENTRE, 0)}, R_D, E)
    try:
        for u in (Input.FWD, Input.LEFT, Input.FWD):
            assert a.execute({1: u}).poses == b.execute({1: u}).poses
        b.execute({1: Input.LEFT})
        assert a.poses() != b.poses()
    finally:
        a.close()
        b.close()


def test_close_is_idempotent_and_execute_after_close_fails() -> None:
    w = PhysicsWorld(OPEN5, {1: (CENTRE, 0)}, R_D, E)
    with pytest.raises(KeyError):
        w.execute({3: Input.FWD})
    w.close()
    w.close()
    with pytest.raises(RuntimeError):
        w.execute({1: Input.STAY})


def test_bench_measure_physics_smoke() -> None:
    from world_sim.bench import measure
    r = measure("physics", 2, 3)
    assert r["ticks_per_s"] > 0 and r["relation_violations"] == 0 and r["contacts"] == 0
    assert not math.isinf(r["min_distance_m"])
