"""The recorded form of one robot's step, shared by the simulation, the robot process and resim."""
from __future__ import annotations

from fleet.wire import protocol
from robot_agent.step import StepResult


def decision_message(tick: int, rid: int, sensed: tuple, res: StepResult, received=()) -> protocol.Decision:
    """The recorded form of one step (shared by the simulation, the robot process and resim).

    ``received`` are the packets the robot was handed for the tick (recorded as (sender, tick)).
    """
    return protocol.Decision(
        tick=tick, robot=rid, cell=sensed[0], heading=sensed[1], controller_input=int(res.controller_input),
        applied=int(res.applied), overridden=res.overridden, dropout=res.dropout, reason=res.reason,
        event=res.event, next_cell=res.packet.next_cell, blocked=res.packet.blocked,
        trajectory=tuple((c[0], c[1], h) for c, h in res.trajectory), inbox=tuple(sorted(res.inbox)),
        rejected=len(res.rejected), received=tuple((p.sender, p.tick) for p in received),
        rejections=tuple((-1 if s is None else s, why) for s, why in res.rejected),
        stale=res.stale, full_knowledge=res.full_knowledge)
