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
from fleet.ledger import Ledger
from fleet.monitor import Violation, check_tick
from fleet.scenario import Scenario
from netem.loss import LossNetwork
from robot_agent.abstraction import Input
from robot_agent.grid import heading_angle
from robot_agent.memory import REACH, TickNews
from robot_agent.packet import Packet, encode_packet
from robot_agent.rng import tick_rng
from robot_agent.step import ALPHA, BETA, RobotConfig, RobotState, StepResult, step

Sink = Callable[[str, bytes, int], None]
STUCK_TICKS = 10  # a non-arrived robot that has not moved for this long is 'held' at the end
UNINFORMED = ("stale", "incomplete")  # hold reasons of a robot waiting for news


def robot_configs(sc: Scenario, shield: str, completeness: str = REACH, **params) -> dict[int, RobotConfig]:
    """One :class:`RobotConfig` per robot of ``sc`` (every start cell known: the virtual packets)."""
    starts = tuple((r.robot_id, r.start) for r in sc.robots)
    return {r.robot_id: RobotConfig(r.robot_id, sc.roster, sc.grid, r.target, r.target_heading,
                                    shield, sc.r_d, sc.e, completeness=completeness, starts=starts,
                                    **params) for r in sc.robots}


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


@dataclass(frozen=True)
class Fault:
    """``--halt ID@TICK`` or ``--rejoin ID@TICK`` (docs/semantics.md 3b)."""

    robot: int
    tick: int


@dataclass
class SimResult:
    scenario: str
    robots: int
    shield: str
    drop: float
    seed: int
    completeness: str = REACH
    ticks: int = 0
    arrived: list[bool] = field(default_factory=list)
    violations: list[Violation] = field(default_factory=list)
    deadlock: bool = False
    stalled: bool = False
    cycle: bool = False
    shield_overrides: int = 0
    avoidance_trajectories: int = 0
    packets_sent: int = 0
    packets_dropped: int = 0
    packets_late: int = 0
    robot_ticks: int = 0
    full_knowledge_ticks: int = 0
    arrival_tick: dict[int, int | None] = field(default_factory=dict)
    paths: dict[int, list[tuple[int, int]]] = field(default_factory=dict)
    halted: dict[int, int] = field(default_factory=dict)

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

    @property
    def full_knowledge(self) -> float | None:
        """The fraction of robot-ticks with every other robot's packet of the previous tick."""
        return round(self.full_knowledge_ticks / self.robot_ticks, 4) if self.robot_ticks else None

    def summary(self) -> dict:
        return {"scenario": self.scenario, "robots": self.robots, "shield": self.shield,
                "completeness": self.completeness,
                "drop": self.drop, "seed": self.seed, "ticks": self.ticks, "arrived": self.arrived,
                "all_arrived": self.all_arrived, "collisions": len(self.violations),
                "violations": [str(v) for v in self.violations[:10]], "deadlock": self.deadlock,
                "stalled": self.stalled, "full_knowledge": self.full_knowledge,
                "shield_overrides": self.shield_overrides,
                "avoidance_trajectories": self.avoidance_trajectories,
                "packets_sent": self.packets_sent, "packets_dropped": self.packets_dropped,
                "packets_late": self.packets_late,
                "halted": {str(i): k for i, k in sorted(self.halted.items())},
                "makespan": self.makespan, "sum_of_costs": self.sum_of_costs}


def end_verdict(res: SimResult, still: dict[int, int], last_reason: dict[int, str],
                roster: tuple[int, ...]) -> None:
    """The end-of-run rule: every unarrived, unhalted robot held ``STUCK_TICKS`` ticks is a
    deadlock when some hold rests on fresh knowledge, and a stall when all wait for news."""
    if res.all_arrived or res.deadlock:
        return
    waiting = [i for i, a in zip(roster, res.arrived) if not a and i not in res.halted]
    if not waiting or not all(still[i] >= STUCK_TICKS for i in waiting):
        return
    if all(last_reason.get(i, "") in UNINFORMED for i in waiting):
        res.stalled = True
    else:
        res.deadlock = True


class FleetSim:
    """Lock-step simulation of a scenario; :meth:`run` returns a :class:`SimResult`.

    ``halts``/``rejoins`` inject the faults of docs/semantics.md 3b: from a halt's tick the
    robot's controller is dead and the world executes nothing for it; at a rejoin's tick a new
    controller starts in its cell with an empty memory, and the world executes its commands from
    the next tick on.  Under ``reach`` a packet delayed past the tick (``--delay/--jitter``)
    arrives at a later tick instead of being lost.
    """

    def __init__(self, sc: Scenario, shield: str, network: LossNetwork, seed: int,
                 sink: Sink | None = None, completeness: str = REACH,
                 halts: tuple[Fault, ...] = (), rejoins: tuple[Fault, ...] = (), **params) -> None:
        self.sc, self.shield, self.net, self.seed, self.sink = sc, shield, network, seed, sink
        self.completeness = completeness
        network.keep_late = completeness == REACH
        self.cfgs = robot_configs(sc, shield, completeness, **params)
        self.states = {r.robot_id: RobotState.initial(r.start, r.heading) for r in sc.robots}
        self.sensed = {i: s.state for i, s in self.states.items()}
        self.pending: dict[int, dict[int, list[Packet]]] = {}  # arrival tick -> receiver -> copies
        self.tick = 0
        self.still = {i: 0 for i in sc.roster}
        self.last_reason: dict[int, str] = {}
        self.halts, self.rejoins = tuple(halts), tuple(rejoins)
        self.ledger = Ledger(sc.grid, sc.roster, {r.robot_id: r.start for r in sc.robots},
                             completeness, shield == BETA)
        drop = network.default.drop if network.default.ge is None else float("nan")
        self.result = SimResult(sc.name, len(sc.robots), shield, drop, seed, completeness,
                                arrival_tick={i: None for i in sc.roster},
                                paths={r.robot_id: [r.start] for r in sc.robots})

    def _emit(self, key: str, msg: object) -> None:
        """Send a protocol message (or raw packet bytes) to the sink; encode only if there is one."""
        if self.sink is not None:
            self.sink(key, msg if isinstance(msg, bytes) else protocol.encode(msg), self.tick)

    def _deterministic(self) -> bool:
        specs = [self.net.default, *self.net.overrides.values()]
        return self.shield == ALPHA and not self.halts and all(
            s.drop in (0.0, 1.0) and s.ge is None and not s.duplicate and not s.jitter_s for s in specs)

    def _news(self, k: int) -> TickNews:
        """Tick(k)'s halted and rejoined robots; starts the rejoined robots' new controllers."""
        res = self.result
        for f in self.halts:
            if f.tick == k and f.robot not in res.halted:
                res.halted[f.robot] = k
        rejoined = []
        for f in self.rejoins:
            if f.tick == k and f.robot in res.halted:
                del res.halted[f.robot]
                cell, heading = self.sensed[f.robot]
                self.states[f.robot] = replace(RobotState.initial(cell, heading), tick=k)
                rejoined.append((f.robot, k, cell))
        return TickNews(tuple(sorted(res.halted.items())), tuple(rejoined))

    def step_all(self) -> dict[int, StepResult]:
        """Run one tick of every live robot, deliver their packets and check the invariants."""
        k, res, sc = self.tick, self.result, self.sc
        news = self._news(k)
        before = {i: s[0] for i, s in self.sensed.items()}
        arrivals = self.pending.pop(k, {})
        self._emit(keys.TICK, protocol.Tick(k, 0.0, news.halted,
                                            tuple((j, kr, c[0], c[1]) for j, kr, c in news.rejoined)))
        if self.sink is not None:
            self._emit(keys.POSES, self._poses())
        self.ledger.begin(k, arrivals, res.halted, news.rejoined)
        results: dict[int, StepResult] = {}
        for i in sc.roster:
            if i in res.halted:
                continue
            got = arrivals.get(i, [])
            r = step(self.cfgs[i], self.states[i], got, self.sensed[i], tick_rng(self.seed, i, k), news)
            results[i] = r
            res.robot_ticks += 1
            res.full_knowledge_ticks += r.full_knowledge
            self.last_reason[i] = r.reason
            if self.sink is not None:
                self._emit(keys.robot_key(keys.DECISION, i), decision_message(k, i, self.sensed[i], r, got))
                self._emit(keys.robot_key(keys.COMMAND, i), protocol.Command(k, i, int(r.applied)))
            res.shield_overrides += r.overridden
            res.avoidance_trajectories += r.event in ("avoidance", "yield")
        rejoined = {j for j, _, _ in news.rejoined}
        executed = {i: r.state.state for i, r in results.items() if i not in rejoined}
        after_states = {i: executed.get(i, self.sensed[i]) for i in sc.roster}
        after = {i: s[0] for i, s in after_states.items()}
        announced = {i: self.states[i].announced for i in sc.roster}
        why = {i: self.ledger.why_not(i, after[i]) for i in sc.roster if after[i] != before[i]}
        for v in check_tick(k, before, after, announced, {}, {}, why):
            res.violations.append(v)
            self._emit(keys.EVENT, protocol.Event(k, v.kind, v.robots, v.cells))
        sent = {i: r.packet for i, r in results.items() if after_states[i] == r.state.state}
        self._deliver(k, sent)
        for i, r in results.items():
            self.states[i] = r.state
        self._account(k, before, after_states)
        self.tick = k + 1
        res.ticks = self.tick
        return results

    def _account(self, k: int, before: dict, after_states: dict) -> None:
        res = self.result
        for i in self.sc.roster:
            moved = after_states[i][0] != before[i]
            self.sensed[i] = after_states[i]
            self.still[i] = 0 if moved else self.still[i] + 1
            if moved:
                res.paths[i].append(after_states[i][0])
            at_goal = self.cfgs[i].controller.at_goal(after_states[i])
            if at_goal and res.arrival_tick[i] is None:
                res.arrival_tick[i] = k + 1
            elif not at_goal:
                res.arrival_tick[i] = None

    def _deliver(self, k: int, sent: dict[int, Packet]) -> None:
        """Step 5 through the loss model: one decision per directed link, as the relay does."""
        rows = []
        res, decide, pending, roster = self.result, self.net.decide, self.pending, self.sc.roster
        sent_n = dropped = late = 0
        for i in roster:
            p = sent.get(i)
            if p is not None and self.sink is not None:
                self._emit(keys.robot_key(keys.PACKET, i), encode_packet(p))
            gone = "halted" if i in res.halted else "withheld"
            for j in roster:
                if j == i:
                    continue
                d = decide(i, j)
                if p is None:
                    rows.append((i, j, 0, gone, 0))
                    continue
                sent_n += 1
                if d.copies:
                    pending.setdefault(k + 1 + d.late, {}).setdefault(j, []).extend([p] * d.copies)
                else:
                    dropped += 1
                late += d.reason == "late"
                rows.append((i, j, d.copies, d.reason, d.late))
        res.packets_sent += sent_n
        res.packets_dropped += dropped
        res.packets_late += late
        self._emit(keys.DELIVERY, protocol.Delivery(k, tuple(rows)))

    def _poses(self) -> protocol.Poses:
        rows = []
        for i, s in self.states.items():
            x, y = self.sc.grid.centre(s.cell)
            rows.append((i, x, y, heading_angle(s.heading), s.cell[0], s.cell[1], s.heading))
        return protocol.Poses(self.tick, tuple(rows))

    def _joint_key(self) -> tuple:
        """The joint state with absolute ticks removed (memory ticks become ages): a repeat
        proves a cycle (alpha, deterministic loss)."""
        k = self.tick

        def canon(p: Packet) -> Packet:
            return replace(p, tick=k - p.tick, seq=0)

        states = tuple(replace(s, tick=0, seq=0, memory=tuple((j, canon(p)) for j, p in s.memory))
                       for s in self.states.values())
        pending = tuple(sorted((t - k, j, tuple(canon(p) for p in ps))
                               for t, by in self.pending.items() for j, ps in by.items()))
        return (states, tuple(self.sensed.values()), pending)  # kept whole: a hash collision would fake a proof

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
        end_verdict(res, self.still, self.last_reason, self.sc.roster)
        self._emit(keys.SUMMARY, protocol.Summary(res.summary()))
        return res


def default_max_ticks(sc: Scenario) -> int:
    """A tick budget that scales with the map: generous for the paper's small maps."""
    return max(500, 4 * (sc.grid.width + sc.grid.height) * max(1, len(sc.robots)))


__all__ = ["FleetSim", "SimResult", "Fault", "robot_configs", "decision_message", "end_verdict",
           "default_max_ticks", "Input"]
