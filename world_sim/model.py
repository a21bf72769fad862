"""The world interface shared by the physics and the kinematic world (no Zenoh here).

A world is the clock of the fleet: each tick the world process hands it every robot's abstract
input, the world executes the motion primitives and reports the sensed poses.  The report also
carries what the safety argument needs checked physically (docs/semantics.md section 3): the minimum
robot-robot centre distance seen *during* the tick (>= 2 r_d, Eq. 31), contacts, and whether each
end pose is in the relation R of Eq. 27 with the commanded abstract state.

Two tolerances are involved, both from the paper:

* R itself (Eq. 27): ``|(x, y) - centre|_inf <= g/2`` and ``|theta - theta^| <= 0.01 rad``.  The
  ``cells`` of a report are the abstract states the poses are in R with (``None`` if none).
* The position error ``e`` of Eq. 31 (``g > 2 (r_d + e)``): collision freedom additionally needs
  the pose within ``e`` of the *commanded* cell centre.  ``relation_violations`` lists the robots
  whose end pose misses the commanded target by more than ``e`` (inf-norm) or 0.01 rad.
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Protocol

from robot_agent.abstraction import Input, State
from robot_agent.grid import GridMap, heading_angle

Pose = tuple[float, float, float]  # x [m], y [m], theta [rad] in (-pi, pi]

HEADING_TOL = 0.01  # rad, the heading bound of R (Eq. 27)


@dataclass(frozen=True)
class WorldTickReport:
    """What one tick of a world did (see the module docstring for the two tolerances)."""

    poses: dict[int, Pose]
    cells: dict[int, State | None]
    min_distance_m: float
    robot_contacts: tuple[tuple[int, int], ...]
    wall_contacts: tuple[int, ...]
    relation_violations: tuple[int, ...]
    sim_time_s: float


class World(Protocol):
    """A simulated workspace executing one motion primitive per robot per tick."""

    def execute(self, commands: Mapping[int, Input]) -> WorldTickReport:
        """Run one tick; robots missing from ``commands`` execute ``Input.STAY``."""
        ...

    def poses(self) -> dict[int, Pose]:
        """The current sensed pose of every robot."""
        ...

    def close(self) -> None:
        """Release the world's resources (idempotent)."""
        ...


def wrap_angle(a: float) -> float:
    """``a`` wrapped into ``(-pi, pi]`` (the paper's theta range)."""
    w = math.remainder(a, 2.0 * math.pi)
    return math.pi if w == -math.pi else w


def target_pose(grid: GridMap, state: State) -> Pose:
    """The metric pose of an abstract state: the cell centre and the heading angle."""
    x, y = grid.centre(state[0])
    return (x, y, heading_angle(state[1]))


def related_state(grid: GridMap, pose: Pose) -> State | None:
    """The abstract state ``pose`` is in R with (Eq. 27), or ``None`` when no state is.

    The cell is the one whose centre is nearest (so ``|xy - centre|_inf <= g/2`` holds by
    construction); the heading is the nearest quarter turn, and must be within 0.01 rad.
    """
    x, y, th = pose
    cell = grid.cell_of(x, y)
    cx, cy = grid.centre(cell)
    if max(abs(x - cx), abs(y - cy)) > grid.g / 2:
        return None
    h = int(round(th / (math.pi / 2))) % 4
    if abs(wrap_angle(th - heading_angle(h))) > HEADING_TOL:
        return None
    return (cell, h)


def within_error(grid: GridMap, pose: Pose, state: State, e: float) -> bool:
    """True when ``pose`` is within ``e`` (inf-norm) and 0.01 rad of ``state``'s pose."""
    tx, ty, tth = target_pose(grid, state)
    x, y, th = pose
    return max(abs(x - tx), abs(y - ty)) <= e and abs(wrap_angle(th - tth)) <= HEADING_TOL


def check_geometry(grid: GridMap, r_d: float, e: float) -> None:
    """Raise ValueError unless ``g > 2 (r_d + e)`` (Eq. 31) and the radii are positive."""
    if r_d <= 0 or e < 0:
        raise ValueError(f"robot radius {r_d} must be positive and position error {e} >= 0")
    if not grid.g > 2 * (r_d + e):
        raise ValueError(f"grid size {grid.g} m violates Eq. 31: g > 2 (r_d + e) = {2 * (r_d + e)} m")


def make_world(kind: str, grid: GridMap, starts: Mapping[int, State], r_d: float, e: float,
               tick_s: float = 1.0, gui: bool = False) -> World:
    """Build a ``"physics"`` (PyBullet) or ``"kinematic"`` (ideal motion) world.

    ``starts`` maps robot ids to their initial abstract states; every robot starts exactly at its
    cell centre and heading.  Raises ValueError for an unknown ``kind``.
    """
    if kind == "physics":
        from world_sim.physics import PhysicsWorld  # imports pybullet only when needed
        return PhysicsWorld(grid, starts, r_d, e, tick_s=tick_s, gui=gui)
    if kind == "kinematic":
        from world_sim.kinematic import KinematicWorld
        return KinematicWorld(grid, starts, r_d, e, tick_s=tick_s)
    raise ValueError(f"unknown world kind {kind!r} (expected 'physics' or 'kinematic')")
