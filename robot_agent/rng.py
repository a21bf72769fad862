"""Per-tick random streams derived from the run seed, so any tick can be replayed alone.

``tick_rng(seed, robot, tick)`` is what the runtime passes to :func:`robot_agent.step.step`;
``fleet resim`` rebuilds the same stream from the recorded seed.
"""
from __future__ import annotations

import random


def tick_rng(seed: int, robot: int, tick: int) -> random.Random:
    """A fresh ``random.Random`` for one robot and tick (string seeding is stable across runs)."""
    return random.Random(f"as-shield:{seed}:{robot}:{tick}")
