"""``fleet sim``: the node cores in one process, and FleetSim, the independent reference model.

:func:`simulate` is ``fleet sim``: it runs :class:`fleet.runtime.inmemory.InMemoryFleet`, the world
(kinematic), relay, robot and recorder cores of ``fleet run`` on an in-memory bus, so a simulation
and a lock-step ``fleet run --world kinematic`` agree by construction; :func:`sim_summary` keeps
the fields ``fleet sim --json`` has always printed.

:class:`FleetSim` is the reference model the cores are checked against: N robots in lock-step,
ideal motion, the same pure :func:`robot_agent.step.step`, per-link loss through
:class:`netem.loss.LossNetwork` (the relay's model), the monitor and the ledger, in one loop with
no bus, no codec and no node core.  It stays because it is independent of the cores (the tests
compare the two on every scenario, rule, drop rate, fault and random fleet), because the tests
and benchmarks step it tick by tick, swap its ``step`` (a careless shield for ``fleet verify``'s
tests, a timed one for ``fleet bench fleet``) and read its state, and because ``fleet check``
mirrors its tick.  Each tick emits the messages the multi-process runtime puts on Zenoh (to an
optional ``sink(topic_key, payload, tick)``).

With ``auth`` (``hmac`` or ``ed25519``, :mod:`fleet.wire.auth`) every robot seals its packet
once and every receiver opens each copy with its own :class:`fleet.wire.auth.Gate` before its
``step()``, as the robot processes do, so the cost of authentication is measured in one process.
The sink still gets the bare messages (a recorder writes opened payloads), so a run's recording
is the same with and without authentication; only its ``Summary`` gains an ``auth`` entry.
"""
from __future__ import annotations

import random
from collections.abc import Callable
from dataclasses import replace

from fleet.mission.configs import robot_configs
from fleet.mission.results import Fault, Freeze, SimResult, end_verdict
from fleet.mission.scenario import Scenario
from fleet.runtime.inmemory import InMemoryFleet
from fleet.safety.ledger import Ledger
from fleet.safety.monitor import check_tick
from fleet.wire import keys, protocol
from fleet.wire.auth import (
    NONE,
    Sealer,
    make_keyrings,
    merge_tallies,
    robot_name,
    shared_gates,
)
from fleet.wire.records import decision_message
from netem.loss import LossNetwork, fan_out, merge_arrivals
from netem.settings import deterministic
from robot_agent.grid import heading_angle
from robot_agent.memory import REACH, TickNews
from robot_agent.packet import Packet, encode_packet
from robot_agent.rng import tick_rng
from robot_agent.step import ALPHA, BETA, RobotState, StepResult, step

Sink = Callable[[str, bytes, int], None]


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
                 halts: tuple[Fault, ...] = (), rejoins: tuple[Fault, ...] = (),
                 step_fn: Callable[..., StepResult] | None = None, auth: str = NONE, **params) -> None:
        self.sc, self.shield, self.net, self.seed, self.sink = sc, shield, network, seed, sink
        self._init_auth(auth)
        self.step_fn = step_fn or step  # the core's step(); a benchmark passes a timed wrapper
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

    def _init_auth(self, scheme: str) -> None:
        """One sealer per robot and one gate per receiver, keys drawn from the seed (deterministic)."""
        self.auth = scheme
        names = [robot_name(i) for i in self.sc.roster]
        rnd = random.Random(f"auth:{self.seed}")
        rings = make_keyrings(scheme, names, rnd.randbytes)
        self.sealers = {i: Sealer(rings[robot_name(i)]) for i in self.sc.roster}
        gates = shared_gates({robot_name(i): rings[robot_name(i)] for i in self.sc.roster})  # one tag check a packet
        self.gates = {i: gates[robot_name(i)] for i in self.sc.roster}
        self.packet_keys = {i: keys.robot_key(keys.PACKET, i) for i in self.sc.roster}

    def _open_arrivals(self, arrivals: dict[int, list]) -> dict[int, list[Packet]]:
        """Each receiver opens every sealed copy it got (a rejected one would be dropped)."""
        if self.auth == NONE:
            return arrivals
        out: dict[int, list[Packet]] = {}
        for j, items in arrivals.items():
            opened = self.gates[j].open_packet
            out[j] = [p for p, env in items if opened(env) is not None]
        return out

    def auth_summary(self) -> dict:
        """The receivers' rejections per reason and the duplicates they let through."""
        per = {robot_name(i): g.tally() for i, g in self.gates.items() if g.tally()}
        return {"scheme": self.auth, "rejected": per, "rejected_total": merge_tallies(per.values()),
                "duplicates": sum(g.duplicates for g in self.gates.values())}

    def _emit(self, key: str, msg: object) -> None:
        """Send a protocol message (or raw packet bytes) to the sink; encode only if there is one."""
        if self.sink is not None:
            self.sink(key, msg if isinstance(msg, bytes) else protocol.encode(msg), self.tick)

    def _deterministic(self) -> bool:
        """A repeated joint state proves a cycle only under shield alpha and deterministic loss."""
        return self.shield == ALPHA and not self.halts and deterministic(self.net.describe())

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
        arrivals = self._open_arrivals(self.pending.pop(k, {}))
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
            r = self.step_fn(self.cfgs[i], self.states[i], got, self.sensed[i], tick_rng(self.seed, i, k), news)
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
        """Step 5 through the loss model (:func:`netem.loss.fan_out`, as the relay does)."""
        res = self.result
        if self.sink is not None:
            for i in self.sc.roster:
                if i in sent:
                    self._emit(keys.robot_key(keys.PACKET, i), encode_packet(sent[i]))
        offered: dict = sent
        if self.auth != NONE:  # each packet sealed once by its sender; receivers open every copy
            offered = {i: (p, self.sealers[i].seal(self.packet_keys[i], encode_packet(p), k))
                       for i, p in sent.items()}
        rows, arrivals = fan_out(self.net, self.sc.roster, k, offered,
                                 lambda i: "halted" if i in res.halted else "withheld")
        merge_arrivals(self.pending, arrivals)
        offered = [r for r in rows if r[3] not in ("halted", "withheld")]
        res.packets_sent += len(offered)
        res.packets_dropped += sum(r[2] == 0 for r in offered)
        res.packets_late += sum(r[3] == "late" for r in offered)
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
        pending = tuple(sorted((t - k, j, tuple(canon(p[0] if isinstance(p, tuple) else p) for p in ps))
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
        summary = res.summary()
        if self.auth != NONE:
            summary["auth"] = self.auth_summary()
        self._emit(keys.SUMMARY, protocol.Summary(summary))
        return res


SIM_FIELDS = tuple(SimResult("", 0, "", 0.0, 0).summary())  # what fleet sim --json prints


def sim_summary(summary: dict, auth: str = NONE) -> dict:
    """The ``fleet sim`` summary of a world's summary: the fields of :meth:`SimResult.summary`
    (the world's extras, fleet run's ``paths``, ``final`` or the fake clock's ``wall_s``, are not
    fleet sim's), and ``auth`` when authentication was on."""
    out = {k: summary[k] for k in SIM_FIELDS}
    if auth != NONE:
        out["auth"] = summary["auth"]
    return out


def simulate(sc: Scenario, shield: str, network: LossNetwork, seed: int, max_ticks: int,
             completeness: str = REACH, tick_s: float = 1.0, halts: tuple[Fault, ...] = (),
             rejoins: tuple[Fault, ...] = (), auth: str = NONE, recorder=None,
             on_tick: Callable[[InMemoryFleet], None] | None = None, freezes: tuple[Freeze, ...] = ()) -> dict:
    """One ``fleet sim`` run: the node cores on the in-memory bus (``recorder``: an open
    :class:`recordings.writer.McapRecorder`, written by the recorder core and closed); the
    :func:`sim_summary` of the world's summary."""
    fleet = InMemoryFleet(sc, shield, completeness, seed, network, max_ticks=max_ticks, tick_s=tick_s,
                          recorder=recorder, halts=halts, rejoins=rejoins, auth_scheme=auth,
                          on_tick=on_tick, freezes=freezes)
    return sim_summary(fleet.run(), auth)


__all__ = ["SIM_FIELDS", "FleetSim", "Sink", "sim_summary", "simulate"]
