"""A small speed benchmark of the worlds, for the runtime benchmark to call.

``measure(kind, robots, ticks)`` places ``robots`` robots on an open square map (every other cell
of every other row, so neighbours are two cells apart), drives them all with the same fixed cycle
of every primitive in lock-step (so their relative positions never change and neighbours stay
0.4 m apart; the cycle returns every robot to its start) and times ``ticks`` ticks of
``World.execute``.
"""
from __future__ import annotations

import math
import time

from robot_agent.abstraction import Input, State
from robot_agent.grid import GridMap
from world_sim.model import make_world

# A closed cycle of primitives that returns every robot to its start state.
CYCLE = (Input.FWD, Input.LEFT, Input.FWD, Input.LEFT, Input.STAY,
         Input.FWD, Input.LEFT, Input.FWD, Input.LEFT, Input.BACK, Input.FWD)


def bench_layout(robots: int) -> tuple[GridMap, dict[int, State]]:
    """An open map with ``robots`` robots spaced two cells apart, all facing +x."""
    side = max(1, math.ceil(math.sqrt(robots)))
    size = 2 * side + 1
    grid = GridMap(size, size, frozenset())
    starts = {i + 1: ((1 + 2 * (i % side), 1 + 2 * (i // side)), 0) for i in range(robots)}
    return grid, starts


def measure(kind: str, robots: int, ticks: int, tick_s: float = 1.0, **world_kw) -> dict:
    """Time ``ticks`` ticks; returns ``ticks_per_s``, ``realtime_factor`` and the safety totals.

    ``world_kw`` is passed to the world (e.g. ``skip_idle=False`` for the physics world).
    """
    grid, starts = bench_layout(robots)
    if world_kw:
        if kind != "physics":
            raise ValueError("world options are only supported for the physics world")
        from world_sim.physics import PhysicsWorld
        world = PhysicsWorld(grid, starts, 0.0704, 0.02, tick_s=tick_s, **world_kw)
    else:
        world = make_world(kind, grid, starts, 0.0704, 0.02, tick_s=tick_s)
    try:
        violations = contacts = 0
        min_d = math.inf
        t0 = time.perf_counter()
        for k in range(ticks):
            rep = world.execute({i: CYCLE[k % len(CYCLE)] for i in starts})
            violations += len(rep.relation_violations)
            contacts += len(rep.robot_contacts) + len(rep.wall_contacts)
            min_d = min(min_d, rep.min_distance_m)
        wall = time.perf_counter() - t0
    finally:
        world.close()
    return {"kind": kind, "robots": robots, "ticks": ticks, "wall_s": wall,
            "ticks_per_s": ticks / wall, "realtime_factor": ticks * tick_s / wall,
            "relation_violations": violations, "contacts": contacts, "min_distance_m": min_d}


if __name__ == "__main__":  # python -m world_sim.bench
    for kind, n, t in (("physics", 4, 60), ("kinematic", 4, 2000), ("kinematic", 100, 200)):
        print(measure(kind, n, t))
