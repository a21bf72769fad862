"""The in-process fleet simulation: N robots in lock-step, ideal motion, per-link packet loss.

Every robot runs the same pure :func:`robot_agent.step.step` as the robot processes; packets go
through :class:`netem.loss.LossNetwork`, the model the relay uses.  Each tick emits the messages
the multi-process runtime puts on Zenoh (to an optional ``sink(topic_key, payload, tick)``), so a
``fleet sim --record`` file has the same channels as a ``fleet run --record`` file.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace

from fleet import keys, protocol
from fleet.monitor import Violation, check_tick
from fleet.scenario import Scenario
from netem.loss import LossNetwork
from robot_agent.abstraction import Input
from robot_agent.grid import heading_angle
from robot_agent.packet import Packet, assemble_inbox, encode_packet
from robot_agent.rng import tick_rng
from robot_agent.step import ALPHA, RobotConfig, RobotState, StepResult, step

Sink = Callable[[str, bytes, int], None]
STUCK_TICKS = 10  # a non-arrived robot that has not moved for this long is 'held' at the end


def robot_configs(sc: Scenario, shield: str, **params) -> dict[int, RobotConfig]:
    """One :class:`RobotConfig` per robot of ``sc``."""
    return {r.robot_id: RobotConfig(r.robot_id, sc.roster, sc.grid, r.target, r.target_heading,
                                    shield, sc.r_d, sc.e, **params) for r in sc.robots}


def inbox_complete(me: int, tick: int, roster, delivered) -> bool:
    """The monitor's own view of completeness: exactly one copy from every other robot's tick-1 packet.

    Independent of the robot's ``dropout`` flag, so a step that misjudges its inbox is caught.
    """
    counts: dict[int, int] = {}
    for p in delivered:
        if p.tick == tick - 1:
            counts[p.sender] = counts.get(p.sender, 0) + 1
    return all(counts.get(j) == 1 for j in roster if j != me)


def decision_message(tick: int, rid: int, sensed: tuple, res: StepResult, inbox, rejected: int
                     ) -> protocol.Decision:
    """The recorded form of one step (shared by the simulation and the robot process)."""
    return protocol.Decision(
        tick=tick, robot=rid, cell=sensed[0], heading=sensed[1], controller_input=int(res.controller_input),
        applied=int(res.applied), overridden=res.overridden, dropout=res.dropout, reason=res.reason,
        event=res.event, next_cell=res.packet.next_cell, blocked=res.packet.blocked,
        trajectory=tuple((c[0], c[1], h) for c, h in res.trajectory), inbox=tuple(sorted(inbox)),
        rejected=rejected)


@dataclass
class SimResult:
    scenario: str
    robots: int
    shield: str
    drop: float
    seed: int
    ticks: int = 0
    arrived: list[bool] = field(default_factory=list)
    violations: list[Violation] = field(default_factory=list)
    deadlock: bool = False
    cycle: bool = False
    shield_overrides: int = 0
    avoidance_trajectories: int = 0
    packets_sent: int = 0
    packets_dropped: int = 0
    arrival_tick: dict[int, int | None] = field(default_factory=dict)
    paths: dict[int, list[tuple[int, int]]] = field(default_factory=dict)

    @property
    def all_arrived(self) -> bool:
        return bool(self.arrived) and all(self.arrived)

    @property
    def makespan(self) -> int | None:
        return max(self.arrival_tick.values()) if self.all_arrived else None

    @property
    def sum_of_costs(self) -> int | None:
        return sum(self.arrival_tick.values()) if self.all_arrived else None

    @property
    def exit_status(self) -> int:
        """0 all arrived safely, 1 not all arrived, 3 an invariant was violated."""
        return 3 if self.violations else (0 if self.all_arrived else 1)

    def summary(self) -> dict:
        return {"scenario": self.scenario, "robots": self.robots, "shield": self.shield,
                "drop": self.drop, "seed": self.seed, "ticks": self.ticks, "arrived": self.arrived,
                "all_arrived": self.all_arrived, "collisions": len(self.violations),
                "violations": [str(v) for v in self.violations[:10]], "deadlock": self.deadlock,
                "shield_overrides": self.shield_overrides,
                "avoidance_trajectories": self.avoidance_trajectories,
                "packets_sent": self.packets_sent, "packets_dropped": self.packets_dropped,
                "makespan": self.makespan, "sum_of_costs": self.sum_of_costs}


class FleetSim:
    """Lock-step simulation of a scenario; :meth:`run` returns a :class:`SimResult`."""

    def __init__(self, sc: Scenario, shield: str, network: LossNetwork, seed: int,
                 sink: Sink | None = None, **params) -> None:
        self.sc, self.shield, self.net, self.seed, self.sink = sc, shield, network, seed, sink
        self.cfgs = robot_configs(sc, shield, **params)
        self.states = {r.robot_id: RobotState.initial(r.start, r.heading) for r in sc.robots}
        self.pending: dict[int, list[Packet]] = {i: [] for i in sc.roster}
        self.sent_prev: dict[int, Packet] = {}
        self.tick = 0
        self.still = {i: 0 for i in sc.roster}
        drop = network.default.drop if network.default.ge is None else float("nan")
        self.result = SimResult(sc.name, len(sc.robots), shield, drop, seed,
                                arrival_tick={i: None for i in sc.roster},
                                paths={r.robot_id: [r.start] for r in sc.robots})

    def _emit(self, key: str, msg: object) -> None:
        """Send a protocol message (or raw packet bytes) to the sink; encode only if there is one."""
        if self.sink is not None:
            self.sink(key, msg if isinstance(msg, bytes) else protocol.encode(msg), self.tick)

    def _deterministic(self) -> bool:
        specs = [self.net.default, *self.net.overrides.values()]
        return self.shield == ALPHA and all(s.drop in (0.0, 1.0) and s.ge is None and not s.duplicate
                                            and not s.jitter_s for s in specs)

    def step_all(self) -> dict[int, StepResult]:
        """Run one tick of every robot, deliver their packets and check the invariants."""
        k, res, sc = self.tick, self.result, self.sc
        before = {i: s.cell for i, s in self.states.items()}
        self._emit(keys.TICK, protocol.Tick(k))
        if self.sink is not None:
            self._emit(keys.POSES, self._poses())
        results: dict[int, StepResult] = {}
        for i in sc.roster:
            st = self.states[i]
            inbox = assemble_inbox(i, k, sc.roster, self.pending[i])
            r = step(self.cfgs[i], st, inbox.packets, st.state, tick_rng(self.seed, i, k))
            results[i] = r
            if self.sink is not None:
                self._emit(keys.robot_key(keys.DECISION, i),
                           decision_message(k, i, st.state, r, inbox.packets, len(inbox.rejected)))
                self._emit(keys.robot_key(keys.COMMAND, i), protocol.Command(k, i, int(r.applied)))
            res.shield_overrides += r.overridden
            res.avoidance_trajectories += r.event in ("avoidance", "yield")
        after = {i: r.state.cell for i, r in results.items()}
        announced = {i: self.states[i].announced for i in sc.roster}
        complete = {i: inbox_complete(i, k, sc.roster, self.pending[i]) for i in sc.roster}
        for v in check_tick(k, before, after, announced, complete, self.sent_prev):
            res.violations.append(v)
            self._emit(keys.EVENT, protocol.Event(k, v.kind, v.robots, v.cells))
        self._deliver(k, results)
        for i, r in results.items():
            self.states[i] = r.state
            self.still[i] = 0 if after[i] != before[i] else self.still[i] + 1
            if after[i] != before[i]:
                res.paths[i].append(after[i])
            at_goal = self.cfgs[i].controller.at_goal(r.state.state)
            if at_goal and res.arrival_tick[i] is None:
                res.arrival_tick[i] = k + 1
            elif not at_goal:
                res.arrival_tick[i] = None
        self.tick = k + 1
        res.ticks = self.tick
        return results

    def _deliver(self, k: int, results: dict[int, StepResult]) -> None:
        nxt: dict[int, list[Packet]] = {i: [] for i in self.sc.roster}
        rows = []
        for i, r in results.items():
            if self.sink is not None:
                self._emit(keys.robot_key(keys.PACKET, i), encode_packet(r.packet))
            for j in self.sc.roster:
                if j == i:
                    continue
                d = self.net.decide(i, j)
                self.result.packets_sent += 1
                self.result.packets_dropped += d.copies == 0
                nxt[j].extend([r.packet] * d.copies)
                rows.append((i, j, d.copies, d.reason))
        self._emit(keys.DELIVERY, protocol.Delivery(k, tuple(rows)))
        self.pending = nxt
        self.sent_prev = {i: r.packet for i, r in results.items()}

    def _poses(self) -> protocol.Poses:
        rows = []
        for i, s in self.states.items():
            x, y = self.sc.grid.centre(s.cell)
            rows.append((i, x, y, heading_angle(s.heading), s.cell[0], s.cell[1], s.heading))
        return protocol.Poses(self.tick, tuple(rows))

    def _joint_key(self) -> tuple:
        """The joint state with tick counters removed: a repeat proves a cycle (alpha, no loss)."""
        states = tuple(replace(s, tick=0, seq=0) for s in self.states.values())
        pending = tuple(tuple(replace(p, tick=0, seq=0) for p in ps) for ps in self.pending.values())
        return (states, pending)  # kept whole, not hashed: a hash collision would fake a proof

    def run(self, max_ticks: int, on_tick: Callable[["FleetSim"], None] | None = None) -> SimResult:
        """Tick until all arrive, a provable deadlock (repeated joint state), or ``max_ticks``."""
        seen: set[tuple] = set()
        det = self._deterministic()
        res = self.result
        while self.tick < max_ticks:
            self.step_all()
            if on_tick:
                on_tick(self)
            res.arrived = [res.arrival_tick[i] is not None for i in self.sc.roster]
            if res.all_arrived:
                break
            if det:
                key = self._joint_key()
                if key in seen:
                    res.cycle = res.deadlock = True
                    break
                seen.add(key)
        res.arrived = [res.arrival_tick[i] is not None for i in self.sc.roster]
        if not res.all_arrived and not res.deadlock:
            waiting = [i for i, a in zip(self.sc.roster, res.arrived) if not a]
            res.deadlock = all(self.still[i] >= STUCK_TICKS for i in waiting)
        self._emit(keys.SUMMARY, protocol.Summary(res.summary()))
        return res


def default_max_ticks(sc: Scenario) -> int:
    """A tick budget that scales with the map: generous for the paper's small maps."""
    return max(500, 4 * (sc.grid.width + sc.grid.height) * max(1, len(sc.robots)))


__all__ = ["FleetSim", "SimResult", "robot_configs", "decision_message", "default_max_ticks", "Input"]
