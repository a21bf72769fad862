"""The world process: the fleet's clock, its physics (or ideal motion) and its safety monitor.

``python -m world_sim --connect ENDPOINT --prefix P [--scenario ...] [--world physics|kinematic]``
(also ``fleet world``).  It waits until every robot and the relay are live (liveliness tokens),
then runs ticks:

* publish ``Poses(k)`` (the poses sensed at the start of tick k) and ``Tick(k)``;
* collect every robot's ``Decision(k)`` and ``Command(k)`` (lock-step: all of them; realtime: those
  in before the command deadline, half a tick; a robot that misses it stays put);
* execute the commands in the world (:func:`world_sim.model.make_world`) and publish the end
  poses at once as ``Poses(k+1)``, so the robots can confirm their motion and announce;
* check the tick with :func:`fleet.safety.monitor.check_tick` (docs/semantics.md section 3 invariants) and the
  physical checks of the world (centre distance >= 2 r_d, contacts, relation R); every violation
  is an ``Event``.  Whether a translation was allowed is judged by :class:`fleet.safety.ledger.Ledger`,
  the independent reference of the completeness rule (``--completeness reach|strict``): it
  rebuilds every robot's knowledge from the packets (``robot/*/packet``) and their per-link fates
  in the relay's ``Delivery`` rows (a late copy arrives at tick ``k + 1 + late``), never from
  what the robot says it received.  In realtime, where ``Delivery(k-1)`` may not be in when tick
  k is executed, the robot's own report is trusted for that tick;
* lock-step: wait for the relay's ``Delivery(k)`` before tick k+1 starts, so a run is
  reproducible from its seed; realtime: wait for the wall clock.

The run ends as ``fleet sim`` ends it (every robot arrived; a repeated joint state under shield
alpha and deterministic loss, from the robots' ``Digest`` messages; ``--max-ticks``), or on
``Control(stop)``; the end-of-run verdict (deadlock or stalled) is :func:`fleet.mission.results.end_verdict`'s; the world then publishes ``Summary`` and ``Control(stop)`` and exits with the
``fleet sim`` status (0 all arrived, 1 not all arrived, 3 an invariant was violated).
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import queue
import statistics
import sys
import time

from fleet.wire import keys, protocol
from fleet.mission.results import print_summary
from fleet.wire.bus import (Bus, StopFlag, add_connection_args, die_with_parent, open_bus,
                             run_component, setup_logging)
from fleet.wire.errors import UserError
from fleet.safety.ledger import Ledger
from fleet.safety.monitor import Violation, check_tick
from fleet.mission.options import add_scenario_args, scenario_from_args
from fleet.mission.scenario import Scenario
from fleet.mission.results import SimResult, end_verdict, exit_status, percentile
from fleet.mission.results import default_max_ticks
from fleet.mission.configs import robot_configs
from netem.settings import deterministic
from robot_agent.abstraction import Input, State
from robot_agent.memory import REACH, STRICT
from robot_agent.packet import Packet, PacketError, decode_packet
from robot_agent.step import ALPHA, BETA
from world_sim.model import World, WorldTickReport, make_world

log = logging.getLogger("world")
POLL_S = 0.2
CMD_FRACTION = 0.5  # realtime: commands must arrive within this fraction of a tick
GONE_GRACE_S = 0.5  # a vanished component aborts the run unless a stop message follows this soon


class RunAborted(Exception):
    """The run cannot go on (a component vanished or stalled); the message says which."""


class WorldProcess:
    """One run of the world loop; :meth:`run` returns the summary dict."""

    def __init__(self, bus: Bus, sc: Scenario, shield: str, world: World, kind: str, seed: int,
                 realtime: bool, tick_s: float, max_ticks: int, wait_for: tuple[str, ...],
                 stop: StopFlag, ready_timeout: float, stall_timeout: float,
                 completeness: str = REACH) -> None:
        self.bus, self.sc, self.shield, self.world, self.kind = bus, sc, shield, world, kind
        self.realtime, self.tick_s, self.max_ticks, self.stop = realtime, tick_s, max_ticks, stop
        self.ready_timeout, self.stall_timeout = ready_timeout, stall_timeout
        self.completeness = completeness
        self.roster = sc.roster
        self.cfgs = robot_configs(sc, shield, completeness)
        self.required = tuple(f"robot-{i}" for i in self.roster) + ("relay",) + tuple(wait_for)
        self.q: queue.SimpleQueue = queue.SimpleQueue()
        self.alive: set[str] = set()
        self.cmds: dict[int, dict[int, int]] = {}
        self.decisions: dict[int, dict[int, protocol.Decision]] = {}
        self.digests: dict[int, dict[int, int]] = {}
        self.delivered: set[int] = set()
        # the reference of what every robot knew (docs/semantics.md 3a/3b), fed per tick
        self.ledger = Ledger(sc.grid, self.roster, {r.robot_id: r.start for r in sc.robots},
                             completeness, shield == BETA)
        self.packets: dict[tuple[int, int], Packet] = {}   # (sender, tick) -> its step-5 packet
        self.malformed: set[int] = set()                    # senders of an undecodable packet
        self.unresolved: list[protocol.Delivery] = []       # waiting for a packet's contents
        self.arrivals: dict[int, dict[int, list[Packet]]] = {}  # tick -> receiver -> copies
        self.ledger_next = 0                                # the next tick the ledger begins
        self.halted: dict[int, int] = {}                    # robot -> k_h (halting: a later issue)
        self.rejoined: dict[int, tuple[tuple[int, int, tuple[int, int]], ...]] = {}  # tick -> rows
        self.settings: dict | None = None
        self.det = False
        self.seen: set[tuple[int, ...]] = set()
        self.stopped = ""
        res = self.result = SimResult(sc.name, len(sc.robots), shield, 0.0, seed, completeness,
                                      arrival_tick={i: None for i in self.roster},
                                      paths={r.robot_id: [r.start] for r in sc.robots})
        res.arrived = [False] * len(self.roster)
        self.states: dict[int, State] = {r.robot_id: (r.start, r.heading) for r in sc.robots}
        self.still = {i: 0 for i in self.roster}
        self.recent: dict[int, list[protocol.Decision]] = {i: [] for i in self.roster}
        self.min_distance = math.inf
        self.withheld = 0
        self.latency: list[float] = []
        self.sim_time = 0.0
        self.end = ""
        self._started = False
        self.gone: dict[str, float] = {}
        for k in (keys.POSES, keys.TICK, keys.EVENT, keys.STATUS, keys.SUMMARY, keys.CONTROL):
            bus.publisher(k)
        put = self.q.put
        bus.subscribe(keys.COMMAND, lambda k, b: put(("cmd", b)))
        bus.subscribe(keys.DECISION, lambda k, b: put(("decision", b)))
        if shield == ALPHA:
            bus.subscribe(keys.DIGEST, lambda k, b: put(("digest", b)))
        bus.subscribe(keys.DELIVERY, lambda k, b: put(("delivery", b)))
        n = len("robot/")
        bus.subscribe(keys.PACKET, lambda k, b: put(("packet", (k[n:k.find("/", n)], b))))
        bus.subscribe(keys.NETEM_STATE, lambda k, b: put(("netem", b)))
        bus.subscribe(keys.CONTROL, lambda k, b: put(("control", b)))
        bus.watch_alive(lambda name, up: put(("alive", (name, up))))
        bus.announce()

    # -- messages ----------------------------------------------------------------------------
    def _pump(self, timeout: float) -> bool:
        """Handle one queued message (waiting up to ``timeout``); False when none came."""
        try:
            kind, data = self.q.get(timeout=max(0.0, timeout))
        except queue.Empty:
            return False
        if kind == "alive":
            name, up = data
            if up:
                self.alive.add(name)
            else:
                self.alive.discard(name)
                if name in self.required and self._started and not self.end and name not in self.gone:
                    self.gone[name] = time.monotonic()  # a stop message may be just behind it
            return True
        if kind == "packet":
            self._on_packet(*data)
            return True
        try:
            msg = protocol.decode(data)
        except protocol.MessageError as exc:
            log.warning("world: undecodable %s message: %s", kind, exc)
            return True
        if kind == "cmd" and isinstance(msg, protocol.Command):
            self.cmds.setdefault(msg.tick, {})[msg.robot] = msg.input
        elif kind == "decision" and isinstance(msg, protocol.Decision):
            self.decisions.setdefault(msg.tick, {})[msg.robot] = msg
            if msg.robot in self.recent:
                self.recent[msg.robot] = [*self.recent[msg.robot][-3:], msg]
        elif kind == "digest" and isinstance(msg, protocol.Digest):
            self.digests.setdefault(msg.tick, {})[msg.robot] = msg.digest
        elif kind == "delivery" and isinstance(msg, protocol.Delivery):
            self.unresolved.append(msg)
            self._resolve()
        elif kind == "netem" and isinstance(msg, protocol.NetemState):
            self._on_netem(msg)
        elif kind == "control" and isinstance(msg, protocol.Control) and msg.command == "stop":
            self.stopped = self.stopped or "stopped"
        return True

    def _on_packet(self, who: str, data: bytes) -> None:
        """A robot's step-5 packet: its contents, for the ledger (the relay reports its fates)."""
        try:
            sender = int(who)
        except ValueError:
            return
        try:
            p = decode_packet(data)
        except PacketError:
            self.malformed.add(sender)  # its copies carry nothing any robot can use
            return
        if p.tick in self.delivered:
            return  # realtime: it missed its tick at the relay, which reported it missing
        self.packets[(sender, p.tick)] = p
        if self.unresolved:
            self._resolve()

    def _resolvable(self, msg: protocol.Delivery) -> bool:
        """Whether every forwarded packet of ``msg`` is known (lock-step waits for it; in
        realtime an unknown one is simply left out)."""
        if self.realtime:
            return True
        return all((r[0], msg.tick) in self.packets or r[0] in self.malformed
                   for r in msg.links if r[2] > 0)

    def _resolve(self) -> None:
        """Take in the relay's deliveries, in order, once the packets they forward are known."""
        while self.unresolved and self._resolvable(self.unresolved[0]):
            self._count_delivery(self.unresolved.pop(0))

    def _count_delivery(self, msg: protocol.Delivery) -> None:
        """Count the fates of tick ``msg.tick``'s packets and schedule their arrivals for the
        ledger: a copy arrives at tick ``tick + 1 + late`` (late copies only under ``reach``)."""
        res, t = self.result, msg.tick
        for row in msg.links:
            i, j, copies, reason = row[:4]
            late = int(row[4]) if len(row) > 4 else 0
            if reason in ("withheld", "halted"):
                self.withheld += 1
                continue
            res.packets_sent += 1
            res.packets_dropped += copies == 0
            res.packets_late += reason == "late"
            p = self.packets.get((i, t))
            if copies and p is not None:
                at = max(t + 1 + late, self.ledger_next)  # realtime: a delivery that came late
                self.arrivals.setdefault(at, {}).setdefault(j, []).extend([p] * copies)
        for key in [key for key in self.packets if key[1] <= t]:
            del self.packets[key]
        self.delivered.add(t)

    def _why_not(self, k: int, movers: list[int], decs: dict[int, protocol.Decision]) -> dict[int, str]:
        """What forbade each mover's translation ('' if nothing), from the ledger.

        The ledger begins tick k with every copy delivered for it.  In realtime the world may
        execute tick k before ``Delivery(k-1)`` is in: the robot's own report is trusted then.
        """
        exact = k == 0 or k - 1 in self.delivered
        arrivals: dict[int, list[Packet]] = {}
        for t in sorted(t for t in self.arrivals if t <= k):
            for j, ps in self.arrivals.pop(t).items():
                arrivals.setdefault(j, []).extend(ps)
        self.ledger.begin(k, arrivals, self.halted, self.rejoined.pop(k, ()))
        self.ledger_next = k + 1
        if exact:
            return {i: self.ledger.why_not(i, c) for i, c in movers}
        out = {}
        for i, _ in movers:
            d = decs.get(i)
            if d is None or k == 0:
                out[i] = "incomplete inbox: no decision"
            elif self.completeness == STRICT and d.dropout:
                out[i] = "incomplete inbox (the robot's report)"
            else:
                out[i] = ""
        return out

    def _on_netem(self, msg: protocol.NetemState) -> None:
        if self.settings is None:
            d = msg.settings.get("default", {})
            self.result.drop = float("nan") if d.get("ge") else float(d.get("drop", 0.0))
        elif msg.settings != self.settings:
            self.seen.clear()  # a new loss regime: earlier joint states prove nothing
        self.settings = msg.settings
        self.det = self.shield == ALPHA and not self.realtime and deterministic(msg.settings)

    # -- waiting -----------------------------------------------------------------------------
    def _wait(self, done, what, timeout: float | None) -> bool:
        """Pump messages until ``done()``; False on stop; RunAborted after ``timeout`` idle s."""
        last = time.monotonic()
        while not done():
            if self._halted():
                return False
            if self._pump(POLL_S):
                last = time.monotonic()
            elif timeout is not None and time.monotonic() - last > timeout:
                raise RunAborted(f"no progress for {timeout:g} s waiting for {what()}")
        return True

    def wait_ready(self) -> bool:
        def missing() -> str:
            return ", ".join(c for c in self.required if c not in self.alive)
        t0 = time.monotonic()
        while any(c not in self.alive for c in self.required):
            if self._halted():
                return False
            self._pump(POLL_S)
            if time.monotonic() - t0 > self.ready_timeout:
                raise RunAborted(f"timed out after {self.ready_timeout:g} s waiting for {missing()}")
        self._started = True
        return True

    def _missing(self, k: int) -> str:
        """What tick k still waits for (for the stall message)."""
        if k > 0 and k - 1 not in self.delivered:
            if any(d.tick == k - 1 for d in self.unresolved):
                d = next(d for d in self.unresolved if d.tick == k - 1)
                need = sorted({r[0] for r in d.links if r[2] > 0 and (r[0], d.tick) not in self.packets})
                return f"tick {k - 1}: the packet of " + ", ".join(f"robot-{i}" for i in need)
            return f"tick {k - 1}: the relay's delivery"
        if not self._have_digests(k):
            return f"tick {k}: " + ", ".join(f"robot-{i} digest" for i in self.roster
                                             if i not in self.digests.get(k, {}))
        need = [f"robot-{i} command" for i in self.roster if i not in self.cmds.get(k, {})]
        need += [f"robot-{i} decision" for i in self.roster if i not in self.decisions.get(k, {})]
        return f"tick {k}: " + (", ".join(need) or "nothing")

    def _have_digests(self, k: int) -> bool:
        if self.shield != ALPHA or k == 0 or self.realtime:
            return True
        return len(self.digests.get(k, ())) == len(self.roster)

    def _have_all(self, k: int) -> bool:
        n = len(self.roster)
        return len(self.cmds.get(k, ())) == n and len(self.decisions.get(k, ())) == n

    # -- the loop ----------------------------------------------------------------------------
    def _publish_start(self, k: int) -> None:
        """``Tick(k)`` with the robots halted and rejoined in tick k (docs/semantics.md 3b; the
        world halts no robot yet, so both are empty for now)."""
        halted = tuple(sorted(self.halted.items()))
        rejoined = tuple((j, kr, c[0], c[1]) for j, kr, c in self.rejoined.get(k, ()))
        self.bus.put(keys.TICK, protocol.encode(protocol.Tick(k, self.sim_time, halted, rejoined)))

    def _poses_msg(self, k: int, poses: dict, cells: dict[int, State]) -> protocol.Poses:
        rows = tuple((i, float(poses[i][0]), float(poses[i][1]), float(poses[i][2]),
                      cells[i][0][0], cells[i][0][1], cells[i][1]) for i in self.roster)
        return protocol.Poses(k, rows, self.sim_time)

    def run(self) -> dict:
        k = 0
        t0 = time.monotonic()
        try:
            if not self.wait_ready():
                return self._finish(0, t0)
            poses = self.world.poses()
            self.bus.put(keys.POSES, protocol.encode(self._poses_msg(0, poses, self.states)))
            t0 = t_tick = time.monotonic()
            while True:
                if k > 0:
                    if not self._between_ticks(k, t_tick):
                        break
                    if self._cycle(k):
                        break
                t_tick = time.monotonic()
                self._publish_start(k)
                if not self._collect(k, t_tick):
                    break
                self.latency.append(time.monotonic() - t_tick)
                self._execute(k)
                k += 1
                self.result.ticks = k
                self._forget(k)
                if self.result.all_arrived or k >= self.max_ticks:
                    self.end = "arrived" if self.result.all_arrived else "max-ticks"
                    if not self.realtime:  # let the last packets' fate be counted
                        self._wait(lambda: k - 1 in self.delivered, lambda: self._missing(k),
                                   self.stall_timeout)
                    break
        except RunAborted as exc:
            self.stopped = f"aborted: {exc}"
            log.error("world: %s", exc)
        return self._finish(k, t0)

    def _halted(self) -> bool:
        """Stop requested, or a required component gone for GONE_GRACE_S without a stop message."""
        if self.gone and not self.stopped:
            name, t = min(self.gone.items(), key=lambda kv: kv[1])
            if time.monotonic() - t > GONE_GRACE_S:
                self.stopped = f"aborted: {name} went away"
        return self.stop.is_set() or bool(self.stopped)

    def _between_ticks(self, k: int, t_prev: float) -> bool:
        """Wait until tick k may start: lock-step, the relay delivered tick k-1 (and, under shield
        alpha, every robot sent its digest); realtime, the wall clock reaches the tick."""
        if self.realtime:
            t_next = t_prev + self.tick_s
            while time.monotonic() < t_next and not self._halted():
                self._pump(t_next - time.monotonic())
            return not self._halted()
        return self._wait(lambda: k - 1 in self.delivered and self._have_digests(k),
                          lambda: self._missing(k), self.stall_timeout)

    def _collect(self, k: int, t_tick: float) -> bool:
        """Wait for tick k's commands: all of them (lock-step) or those before the deadline."""
        if not self.realtime:
            return self._wait(lambda: self._have_all(k), lambda: self._missing(k), self.stall_timeout)
        deadline = t_tick + CMD_FRACTION * self.tick_s
        while not self._have_all(k) and not self._halted():
            if not self._pump(deadline - time.monotonic()) and time.monotonic() >= deadline:
                break
        return not self._halted()

    def _forget(self, k: int) -> None:
        for d in (self.cmds, self.decisions, self.digests):
            for t in [t for t in d if t < k - 1]:
                del d[t]

    def _cycle(self, k: int) -> bool:
        """``fleet sim``'s rule: under deterministic settings a repeated joint state is a deadlock."""
        if not (self.det and k > 0):
            return False
        joint = tuple(self.digests[k][i] for i in self.roster)
        if joint in self.seen:
            self.result.cycle = self.result.deadlock = True
            self.end = "deadlock"
            return True
        self.seen.add(joint)
        return False

    def _execute(self, k: int) -> None:
        res = self.result
        cmds = self.cmds.get(k, {})
        decs = self.decisions.get(k, {})
        commands = {i: Input(cmds[i]) for i in self.roster if i in cmds and i in decs}
        report = self.world.execute(commands)
        self.sim_time = report.sim_time_s
        before = {i: s[0] for i, s in self.states.items()}
        after_states = self._sensed_states(report)
        self.bus.put(keys.POSES, protocol.encode(self._poses_msg(k + 1, report.poses, after_states)))
        after = {i: s[0] for i, s in after_states.items()}
        last = self._last_decisions(k)  # each robot's latest step before tick k
        announced = {i: (last[i].next_cell if i in last else None) for i in self.roster}
        why = self._why_not(k, [(i, after[i]) for i in self.roster if after[i] != before[i]], decs)
        found = check_tick(k, before, after, announced, {}, {}, why)
        found += self._physical(k, report, after_states)
        for v in found:
            res.violations.append(v)
            self.bus.put(keys.EVENT, protocol.encode(protocol.Event(k, v.kind, v.robots, v.cells)))
        for i in self.roster:
            d = decs.get(i)
            if d is not None:
                res.robot_ticks += 1
                res.full_knowledge_ticks += d.full_knowledge
                res.shield_overrides += d.overridden
                res.avoidance_trajectories += d.event in ("avoidance", "yield")
            moved = after[i] != before[i]
            self.still[i] = 0 if moved else self.still[i] + 1
            if moved:
                res.paths[i].append(after[i])
            at_goal = self.cfgs[i].controller.at_goal(after_states[i])
            if at_goal and res.arrival_tick[i] is None:
                res.arrival_tick[i] = k + 1
            elif not at_goal:
                res.arrival_tick[i] = None
        res.arrived = [res.arrival_tick[i] is not None for i in self.roster]
        self.states = after_states
        self.min_distance = min(self.min_distance, report.min_distance_m)
        self.bus.put(keys.STATUS, protocol.encode(protocol.Status(
            k + 1, sum(res.arrived), res.packets_dropped, res.shield_overrides,
            self.min_distance if math.isfinite(self.min_distance) else -1.0)))

    def _last_decisions(self, k: int) -> dict[int, protocol.Decision]:
        """Per robot, its latest decision before tick k: what it announced and blocks now (in
        lock-step always tick k-1's; in realtime a robot that fell behind may have skipped ticks,
        and a decision that missed the deadline still set the robot's announcement)."""
        out = {}
        for i, ds in self.recent.items():
            before = [d for d in ds if d.tick < k]
            if before:
                out[i] = before[-1]
        return out

    def _sensed_states(self, report: WorldTickReport) -> dict[int, State]:
        """The abstract state of every pose: R's state, else the nearest cell and quarter turn."""
        out = {}
        for i in self.roster:
            s = report.cells.get(i)
            if s is None:
                x, y, th = report.poses[i]
                s = (self.sc.grid.cell_of(x, y), int(round(th / (math.pi / 2))) % 4)
            out[i] = s
        return out

    def _physical(self, k: int, report: WorldTickReport, states: dict[int, State]) -> list[Violation]:
        out = []
        if report.min_distance_m < 2 * self.sc.r_d:
            out.append(Violation(k, f"centre distance {report.min_distance_m:.4f} m below 2 r_d", (), ()))
        for a, b in report.robot_contacts:
            out.append(Violation(k, "robot contact", (a, b), (states[a][0], states[b][0])))
        for i in report.wall_contacts:
            out.append(Violation(k, "wall contact", (i,), (states[i][0],)))
        bad = set(report.relation_violations) | {i for i, s in report.cells.items() if s is None}
        for i in sorted(bad):
            out.append(Violation(k, "pose out of relation R with its cell", (i,), (states[i][0],)))
        return out

    def _finish(self, k: int, t0: float) -> dict:
        res = self.result
        res.ticks = k
        last_reason = {i: ds[-1].reason for i, ds in self.recent.items() if ds}
        end_verdict(res, self.still, last_reason, self.roster)
        if self.stopped and not self.end:
            self.end = self.stopped
        wall = time.monotonic() - t0
        s = res.summary()
        s.update({
            "min_distance_m": self.min_distance if math.isfinite(self.min_distance) else None,
            "world": self.kind, "realtime": self.realtime, "tick_s": self.tick_s,
            "end": self.end or "stopped", "cycle": res.cycle, "packets_withheld": self.withheld,
            "paths": {str(i): [list(c) for c in p] for i, p in res.paths.items()},
            "final": {str(i): {"cell": list(self.states[i][0]), "heading": self.states[i][1],
                               "next_cell": (list(self.recent[i][-1].next_cell)
                                             if self.recent[i] else None)}
                      for i in self.roster},
            "sim_time_s": self.sim_time, "wall_s": round(wall, 4),
            "ticks_per_s": round(k / wall, 2) if wall > 0 else None,
            "decision_latency_ms": {
                "median": round(1e3 * statistics.median(self.latency), 3) if self.latency else None,
                "p99": round(1e3 * percentile(self.latency, 0.99), 3) if self.latency else None},
        })
        try:
            self.bus.put(keys.SUMMARY, protocol.encode(protocol.Summary(s)))
            self.bus.put(keys.CONTROL, protocol.encode(protocol.Control("stop")))
        except Exception as exc:  # the router is gone: the summary still goes to stdout
            log.error("world: cannot publish the summary: %s", exc)
        return s


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--world", choices=("physics", "kinematic"), default="physics",
                   help="PyBullet physics (default) or ideal motion")
    p.add_argument("--gui", action="store_true", help="open the PyBullet GUI (needs a display)")
    p.add_argument("--realtime", action="store_true", help="ticks follow the wall clock")
    p.add_argument("--tick-s", type=float, default=1.0, metavar="S",
                   help="tick length (simulated; wall clock with --realtime; default 1 s)")
    p.add_argument("--wait-for", action="append", default=[], metavar="COMPONENT",
                   help="also wait for this liveliness token (e.g. recorder, supervisor)")
    p.add_argument("--ready-timeout", type=float, default=60.0, metavar="S",
                   help="give up when the fleet is not live after this long (default 60 s)")
    p.add_argument("--stall-timeout", type=float, default=60.0, metavar="S",
                   help="lock-step: abort when a tick makes no progress for this long")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    add_scenario_args(p)
    add_connection_args(p)


def run(args: argparse.Namespace) -> int:
    die_with_parent()
    setup_logging(args.log_level, "world")
    if not args.tick_s > 0:
        raise UserError("--tick-s", "must be positive")
    sc = scenario_from_args(args)
    max_ticks = args.max_ticks if args.max_ticks is not None else default_max_ticks(sc)
    if max_ticks < 1:
        raise UserError("--max-ticks", "must be at least 1")
    stop = StopFlag().install()
    bus = open_bus(args, "world")
    try:
        world = make_world(args.world, sc.grid, {r.robot_id: (r.start, r.heading) for r in sc.robots},
                           sc.r_d, sc.e, tick_s=args.tick_s, gui=args.gui)
        try:
            proc = WorldProcess(bus, sc, args.shield, world, args.world, args.seed, args.realtime,
                                args.tick_s, max_ticks, tuple(args.wait_for), stop,
                                args.ready_timeout, args.stall_timeout, args.completeness)
            summary = proc.run()
        finally:
            world.close()
    finally:
        bus.close()
    if args.json:
        print(json.dumps(summary))
    else:
        print_summary(summary, sys.stdout)
        print(f"  min centre distance {summary['min_distance_m']} m; ended: {summary['end']}")
    if summary["end"].startswith("aborted"):
        print(f"world: {summary['end']}", file=sys.stderr)
        return 1
    return exit_status(summary)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m world_sim", description=__doc__.split("\n\n")[0])
    add_args(p)
    return p


def main(argv: list[str] | None = None) -> int:
    return run_component(lambda: run(build_parser().parse_args(argv)))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
