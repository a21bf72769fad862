"""The simulated workspace: the world interface (:mod:`world_sim.model`), an ideal-motion world
(:mod:`world_sim.kinematic`) and a PyBullet world of Khepera IV-like robots
(:mod:`world_sim.physics`).  :func:`make_world` picks one by name."""
from world_sim.model import Pose, World, WorldTickReport, make_world

__all__ = ["Pose", "World", "WorldTickReport", "make_world"]
