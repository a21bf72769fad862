"""Every robot's configuration from a scenario: the one place a fleet's ``RobotConfig`` is built."""
from __future__ import annotations

from fleet.mission.scenario import Scenario
from robot_agent.memory import REACH
from robot_agent.step import RobotConfig


def robot_configs(sc: Scenario, shield: str, completeness: str = REACH, **params) -> dict[int, RobotConfig]:
    """One :class:`RobotConfig` per robot of ``sc`` (every start cell known: the virtual packets)."""
    starts = tuple((r.robot_id, r.start) for r in sc.robots)
    return {r.robot_id: RobotConfig(r.robot_id, sc.roster, sc.grid, r.target, r.target_heading,
                                    shield, sc.r_d, sc.e, completeness=completeness, starts=starts,
                                    **params) for r in sc.robots}
