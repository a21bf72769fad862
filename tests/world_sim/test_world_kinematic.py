"""The kinematic world and the shared world model (make_world, R of Eq. 27, Eq. 31 checks)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from robot_agent.abstraction import INPUTS, Input, intended
from robot_agent.grid import GridMap
from world_sim.kinematic import KinematicWorld, swept_min_distance
from world_sim.model import make_world, related_state, target_pose, wrap_angle
R_D, E = 0.0704, 0.02
OPEN5 = GridMap.from_rows(["....."] * 5)  # 5 x 5, centre cell (2, 2) at the origin
CENTRE = (2, 2)


@pytest.mark.parametrize("h", range(4))
@pytest.mark.parametrize("u", INPUTS, ids=lambda u: u.name)
def test_every_primitive_ends_in_relation_with_the_intended_successor(h: int, u: Input, in_relation
                                                                         ) -> None:
    w = make_world("kinematic", OPEN5, {1: (CENTRE, h)}, R_D, E)
    rep = w.execute({1: u})
    want = intended((CENTRE, h), u)
    assert rep.cells == {1: want}
    in_relation(OPEN5, rep.poses[1], want)
    assert rep.relation_violations == () and rep.wall_contacts == ()
    assert rep.min_distance_m == math.inf and rep.sim_time_s == 1.0


def test_swap_is_caught_by_the_swept_distance() -> None:
    """Two robots exchanging cells pass through each other halfway: distance 0 < 2 r_d."""
    w = KinematicWorld(OPEN5, {1: ((1, 2), 0), 2: ((2, 2), 2)}, R_D, E)
    rep = w.execute({1: Input.FWD, 2: Input.FWD})
    assert rep.min_distance_m < 2 * R_D
    assert rep.min_distance_m == pytest.approx(0.0, abs=1e-12)
    assert rep.robot_contacts == ((1, 2),)
    # The end poses alone would look fine: the robots are one cell apart again.
    assert rep.cells == {1: ((2, 2), 0), 2: ((1, 2), 2)}


def test_following_into_a_vacated_cell_is_not_a_contact() -> None:
    w = KinematicWorld(OPEN5, {1: ((1, 2), 0), 2: ((2, 2), 0)}, R_D, E)
    rep = w.execute({1: Input.FWD, 2: Input.FWD})
    assert rep.min_distance_m == pytest.approx(OPEN5.g)
    assert rep.robot_contacts == ()


def test_adjacent_robots_moving_apart() -> None:
    w = KinematicWorld(OPEN5, {1: ((1, 2), 2), 2: ((2, 2), 0)}, R_D, E)
    rep = w.execute({1: Input.FWD, 2: Input.FWD})
    assert rep.min_distance_m == pytest.approx(OPEN5.g) and rep.robot_contacts == ()
    assert w.execute({}).min_distance_m == pytest.approx(3 * OPEN5.g)


def test_commanded_into_an_obstacle_or_off_the_map_touches_a_wall() -> None:
    grid = GridMap.from_rows(["...", ".@.", "..."])
    w = KinematicWorld(grid, {1: ((0, 1), 0), 2: ((0, 0), 3)}, R_D, E)
    assert w.execute({1: Input.FWD, 2: Input.FWD}).wall_contacts == (1, 2)


def test_missing_commands_stay_and_unknown_robots_are_rejected() -> None:
    w = KinematicWorld(OPEN5, {1: (CENTRE, 1)}, R_D, E)
    assert w.execute({}).cells == {1: (CENTRE, 1)}
    with pytest.raises(KeyError):
        w.execute({7: Input.FWD})


def test_swept_min_distance_matches_dense_sampling() -> None:
    rng = np.random.default_rng(3)
    for _ in range(20):
        p0 = rng.uniform(-1, 1, (5, 2))
        p1 = p0 + rng.uniform(-0.3, 0.3, (5, 2))
        d, (i, j) = swept_min_distance(p0, p1)
        t = np.linspace(0, 1, 2001)[:, None, None]
        pts = p0 + t * (p1 - p0)                      # (T, N, 2)
        sampled = np.linalg.norm(pts[:, i] - pts[:, j], axis=2).min(axis=0)
        assert np.all(d <= sampled + 1e-12) and np.allclose(d, sampled, atol=1e-3)


@pytest.mark.parametrize("scenario, drop", [("paper-n4", 0.0), ("paper-n4", 0.3), ("warehouse-large", 0.1)])
def test_scenarios_kinematic_follow_the_fleet_simulation(drive_scenario, scenario: str, drop: float
                                                        ) -> None:
    ticks, min_d = drive_scenario("kinematic", scenario, drop, 3)
    assert ticks > 10 and min_d >= 2 * R_D


# -- the shared model ---------------------------------------------------------------------------
def test_make_world_rejects_an_unknown_kind() -> None:
    with pytest.raises(ValueError, match="'gazebo'"):
        make_world("gazebo", OPEN5, {1: (CENTRE, 0)}, R_D, E)


def test_worlds_reject_geometry_violating_eq31_and_bad_starts() -> None:
    with pytest.raises(ValueError, match="Eq. 31"):
        KinematicWorld(OPEN5, {1: (CENTRE, 0)}, 0.09, 0.02)
    with pytest.raises(ValueError, match="both start"):
        KinematicWorld(OPEN5, {1: (CENTRE, 0), 2: (CENTRE, 1)}, R_D, E)
    with pytest.raises(ValueError, match="not a free cell"):
        KinematicWorld(GridMap.from_rows(["@."]), {1: ((0, 0), 0)}, R_D, E)


def test_related_state_is_relation_r_of_eq27() -> None:
    g = OPEN5
    x, y, _ = target_pose(g, (CENTRE, 2))
    assert related_state(g, (x, y, math.pi)) == (CENTRE, 2)
    assert related_state(g, (x, y, -math.pi + 0.005)) == (CENTRE, 2)   # wraps to theta^ = pi
    assert related_state(g, (x + 0.099, y - 0.099, 0.0099)) == (CENTRE, 0)  # |.|_inf <= g/2
    assert related_state(g, (x + 0.101, y, 0.0)) == ((3, 2), 0)        # the neighbour's R
    assert related_state(g, (x, y, 0.011)) is None                     # heading outside R
    assert related_state(g, (x, y, math.pi / 4)) is None
    assert wrap_angle(-math.pi) == math.pi and wrap_angle(3 * math.pi / 2) == pytest.approx(-math.pi / 2)


def test_bench_measure_reports_speed() -> None:
    from world_sim.bench import measure
    r = measure("kinematic", 9, 50)
    assert r["ticks_per_s"] > 0 and r["realtime_factor"] == pytest.approx(r["ticks_per_s"])
    assert r["relation_violations"] == 0 and r["contacts"] == 0
    assert r["min_distance_m"] == pytest.approx(0.4)
