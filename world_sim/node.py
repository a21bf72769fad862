"""The world node's sans-IO core: the clock, the monitor and the end of a run, no I/O, no clock.

What: :class:`WorldNode` turns what the world hears (the robots' ``Command``, ``Decision``,
``Digest`` and step-5 packets, the relay's ``Delivery`` and ``NetemState``, ``Control``, a realtime
``TickPeriod`` and the liveliness of the components) into the world's messages (``Poses``,
``Tick``, ``Event``, ``Status``, a realtime ``TickPeriod`` when it installs one, then ``Summary``
and ``Control(stop)``): ``handle(event, now) -> list[Out]``.  It
sequences the ticks (lock-step: ``Delivery(k-1)`` and, under shield alpha, every digest before
tick k; realtime: a tick every ``tick_s`` and a command deadline half-way through it), executes
the commands in the world model it was given (:class:`world_sim.model.World`, kinematic or
PyBullet: moving the robots is the core's effect on the world, not I/O), checks every tick with
:func:`fleet.safety.monitor.check_tick` and the independent :class:`fleet.safety.ledger.Ledger`,
applies ``fleet sim``'s end rules (all arrived, ``--max-ticks``, a repeated joint digest under
shield alpha and deterministic loss) and the runtime's abort rules (the fleet not live after
``ready_timeout``, no progress for ``stall_timeout``, a component gone without a stop message),
and builds the summary.  Every wait is an explicit due time: the driver wakes the node at
:meth:`WorldNode.next_deadline` with a ``Wake``.  The node is always in one :class:`WorldPhase`;
log lines are data (:meth:`WorldNode.take_log`) and the summary is :attr:`WorldNode.summary`.

Why: as h11 does for HTTP, the decisions are tested in memory with plain events, and the Zenoh
driver (:mod:`world_sim.process`) only moves bytes and reads the clock.
"""
from __future__ import annotations

import enum
import math
import statistics
from collections.abc import Iterable
from dataclasses import dataclass

from fleet.mission.configs import robot_configs
from fleet.mission.results import SimResult, end_verdict, percentile
from fleet.mission.scenario import Scenario
from fleet.safety.ledger import Ledger
from fleet.safety.monitor import Violation, check_tick
from fleet.safety.unknown import UnknownKnowledge
from fleet.wire import keys, protocol
from fleet.wire.auth import NO_AUTH, Guard, Keyring, merge_tallies, owners
from fleet.wire.sansio import ERROR, INFO, WARNING, LogLine, Out, Received, Rejections, Shutdown, Wake
from netem.settings import deterministic
from robot_agent.abstraction import Input, State, intended
from robot_agent.memory import REACH, STRICT
from robot_agent.packet import Packet, PacketError
from robot_agent.step import ALPHA, BETA
from world_sim.model import World, WorldTickReport

CMD_FRACTION = 0.5  # realtime: commands must arrive within this fraction of a tick
COMMAND_TIMEOUT_S = 2.0  # lock-step: a frozen robot costs H ticks of this long, then is halted
GONE_GRACE_S = 0.5  # a vanished component aborts the run unless a stop message follows this soon


class Source(enum.Enum):
    """Which subscription a received message came from (the value names it in the log)."""

    COMMAND = "cmd"
    DECISION = "decision"
    DIGEST = "digest"
    DELIVERY = "delivery"
    PACKET = "packet"
    NETEM = "netem"
    CONTROL = "control"
    REJOIN = "rejoin"
    REJECTED = "rejected"  # a robot's or the relay's authentication tally (protocol.Rejected)
    TICK_PERIOD = "tick period"  # realtime: a new tick period, installed at the next tick boundary
    FLUSHED = "flushed"  # the recorder's acknowledgement (protocol.Flushed): its back-pressure


ROBOT_SOURCES = (Source.COMMAND, Source.DECISION, Source.DIGEST, Source.REJOIN)  # on robot/I/*
OTHERS_ARRIVED = "others arrived"  # the end: every robot arrived but the halted ones


class WorldPhase(enum.Enum):
    """Where the world is in its run."""

    WAITING_FOR_COMPONENTS = "waiting for components"  # every robot, the relay (+ --wait-for)
    COLLECTING_COMMANDS = "collecting commands"        # Tick(k) is out; gathering Command(k)s
    WAITING_FOR_DELIVERY = "waiting for delivery"      # lock-step: Delivery(k-1) (+ digests)
    WAITING_FOR_CLOCK = "waiting for the clock"        # realtime: tick k is due at a wall time
    LAST_DELIVERY = "last delivery"                    # lock-step: counting the last tick's fates
    FINISHED = "finished"                              # the summary is out; nothing more is decided


@dataclass(frozen=True)
class Alive:
    """A liveliness token of the run appeared (``up``) or vanished: ``alive/<name>``."""

    name: str
    up: bool


@dataclass(frozen=True)
class Halt:
    """The driver knows robot ``robot``'s controller is dead (``fleet sim --halt``): the world halts
    it when the next tick starts, as when its liveliness token vanishes, and also before tick 0."""

    robot: int
    why: str = "controller halted"


Event = Received | Alive | Halt | Wake | Shutdown


class RunAborted(Exception):
    """The run cannot go on (a component vanished or stalled); the message says which."""


@dataclass(frozen=True)
class WorldClock:
    """How the world paces its ticks and when it gives up waiting (seconds of ``now``)."""

    realtime: bool = False
    tick_s: float = 1.0
    max_ticks: int = 100
    ready_timeout: float = 60.0
    stall_timeout: float | None = 60.0
    command_timeout: float | None = None  # lock-step: a tick goes on without commands this late
    halt_after: int = 3                    # H: a robot whose commands missed H ticks in a row halts
    comeback_s: float = GONE_GRACE_S       # how long a vanished relay (or router) may take to return
    rejoin_wait: float = 0.0               # every other robot arrived: how long halted ones may
                                           # take to rejoin before the run ends
    record_lag: int | None = None          # lock-step, a recorder required: tick k waits while the
                                           # live recorder's Flushed tick is < k - record_lag
    scheduled_faults: bool = False         # fleet sim --halt/--rejoin: faults are due at set ticks, so
                                           # a repeated joint state proves nothing and halted robots
                                           # neither end nor hold the run (it ticks to max_ticks)


def component_robot(name: str) -> int | None:
    """The robot id of a component name (``robot-3`` -> 3), None for another component."""
    return keys.robot_id_of(name)


def robot_of(key: str) -> int | None:
    """The robot id a relative key names (``robot/3/cmd`` -> 3), None when it names none."""
    return keys.robot_of_key(key)


def sensed_states(sc: Scenario, report: WorldTickReport) -> dict[int, State]:
    """The abstract state of every pose: R's state, else the nearest cell and quarter turn."""
    out = {}
    for i in sc.roster:
        s = report.cells.get(i)
        if s is None:
            x, y, th = report.poses[i]
            s = (sc.grid.cell_of(x, y), int(round(th / (math.pi / 2))) % 4)
        out[i] = s
    return out


def physical_violations(sc: Scenario, k: int, report: WorldTickReport,
                        states: dict[int, State]) -> list[Violation]:
    """The world's own checks of tick k: centre distance >= 2 r_d, contacts, relation R."""
    out = []
    if report.min_distance_m < 2 * sc.r_d:
        out.append(Violation(k, f"centre distance {report.min_distance_m:.4f} m below 2 r_d", (), ()))
    for a, b in report.robot_contacts:
        out.append(Violation(k, "robot contact", (a, b), (states[a][0], states[b][0])))
    for i in report.wall_contacts:
        out.append(Violation(k, "wall contact", (i,), (states[i][0],)))
    bad = set(report.relation_violations) | {i for i, s in report.cells.items() if s is None}
    for i in sorted(bad):
        out.append(Violation(k, "pose out of relation R with its cell", (i,), (states[i][0],)))
    return out


class WorldNode:
    """The world's decisions: when a tick starts and ends, what it did, and when the run ends."""

    def __init__(self, sc: Scenario, shield: str, world: World, kind: str, seed: int,
                 clock: WorldClock, wait_for: Iterable[str] = (), completeness: str = REACH,
                 keyring: Keyring = NO_AUTH, decoding: protocol.Decoding = protocol.PLAIN) -> None:
        """``decoding``: how bytes become messages (the in-memory fleet shares one memo)."""
        self.sc, self.shield, self.world, self.kind, self.clock = sc, shield, world, kind, clock
        self._decode, self._decode_packet = decoding
        # sealed messages out; only authentic, fresh messages of their key's owner in: a Command
        # is executed only if robot I sealed it for robot/I/cmd (fleet.wire.auth)
        self.guard = Guard(keyring)
        self.tallies: dict[str, protocol.Rejected] = {}  # the others' authentication tallies
        self.realtime, self.tick_s = clock.realtime, clock.tick_s
        self.completeness = completeness
        self.roster = sc.roster
        self.cfgs = robot_configs(sc, shield, completeness)
        self.required = tuple(f"robot-{i}" for i in self.roster) + ("relay",) + tuple(wait_for)
        self.phase = WorldPhase.WAITING_FOR_COMPONENTS
        self.k = 0                        # the tick being started or collected (then the next one)
        self.t0: float | None = None      # the run's start (tick 0's from then on), for wall_s
        self.t_tick = 0.0                 # when tick k (or the last one) started
        self.t_executed = 0.0             # lock-step: when tick k - 1 was executed (its Poses out)
        self.excused_tick = -1            # lock-step: the last tick whose silent robots were excused
        self.last_progress = 0.0          # the last message, or the start of the current wait
        self._init_bookkeeping()
        self._init_result(seed)
        self.summary: dict | None = None
        self._log: list[LogLine] = []
        self.bad = Rejections("world", self._say)  # messages dropped or malformed, per reason

    def _init_bookkeeping(self) -> None:
        sc = self.sc
        self.paused = False  # Control(pause|resume): no new tick starts while paused
        self.staged_tick_s: float | None = None    # realtime: a TickPeriod for the next tick boundary
        self.tick_periods: list[tuple[int, float]] = [(0, self.clock.tick_s)]  # (from tick, period)
        self.alive: set[str] = set()
        self.gone: dict[str, float] = {}  # required component -> when it vanished
        self.cmds: dict[int, dict[int, int]] = {}
        self.decisions: dict[int, dict[int, protocol.Decision]] = {}
        self.digests: dict[int, dict[int, int]] = {}
        self.delivered: set[int] = set()
        # the reference of what every robot knew (docs/semantics.md 3a/3b), fed per tick
        self.ledger = Ledger(sc.grid, self.roster, {r.robot_id: r.start for r in sc.robots},
                             self.completeness, self.shield == BETA)
        self.packets: dict[tuple[int, int], Packet] = {}   # (sender, tick) -> its step-5 packet
        self.malformed: set[int] = set()                    # senders of an undecodable packet
        self.unresolved: list[protocol.Delivery] = []       # waiting for a packet's contents
        self.arrivals: dict[int, dict[int, list[Packet]]] = {}  # tick -> receiver -> copies
        self.ledger_next = 0                                # the next tick the ledger begins
        self.halted: dict[int, int] = {}                    # robot -> k_h (docs/semantics.md 3b)
        self.rejoined: dict[int, tuple[tuple[int, int, tuple[int, int]], ...]] = {}  # tick -> rows
        self._init_halting()
        self._init_durability()
        self.settings: dict | None = None
        self.det = False
        self.seen: set[tuple[int, ...]] = set()
        self.stopped = ""       # why the run was stopped or aborted ('' while it goes on)
        self.interrupted = False
        self.end = ""

    def _init_result(self, seed: int) -> None:
        sc = self.sc
        res = self.result = SimResult(sc.name, len(sc.robots), self.shield, 0.0, seed,
                                      self.completeness,
                                      arrival_tick={i: None for i in self.roster},
                                      paths={r.robot_id: [r.start] for r in sc.robots})
        res.arrived = [False] * len(self.roster)
        res.halted = self.halted  # one dict: the summary's and end_verdict's halted robots
        self.states: dict[int, State] = {r.robot_id: (r.start, r.heading) for r in sc.robots}
        self.still = {i: 0 for i in self.roster}
        self.recent: dict[int, list[protocol.Decision]] = {i: [] for i in self.roster}
        self.min_distance = math.inf
        self.withheld = 0
        self.latency: list[float] = []
        self.sim_time = 0.0

    # -- what the driver wires up -----------------------------------------------------------
    def subscriptions(self) -> dict[str, Source]:
        """The keys to subscribe to, each with the source its messages are tagged with."""
        subs = {keys.COMMAND: Source.COMMAND, keys.DECISION: Source.DECISION}
        if self.shield == ALPHA:
            subs[keys.DIGEST] = Source.DIGEST
        subs.update({keys.DELIVERY: Source.DELIVERY, keys.PACKET: Source.PACKET,
                     keys.NETEM_STATE: Source.NETEM, keys.CONTROL: Source.CONTROL,
                     keys.REJOIN: Source.REJOIN, keys.TICK_PERIOD_SET: Source.TICK_PERIOD})
        if self.guard.enabled:
            subs.update({keys.ROBOT_REJECTED: Source.REJECTED, keys.RELAY_REJECTED: Source.REJECTED})
        if self._back_pressure():
            subs[keys.RECORDER_FLUSHED] = Source.FLUSHED
        return subs

    def publications(self) -> list[str]:
        """The keys this node may put on (declared up front by the driver)."""
        return [keys.POSES, keys.TICK, keys.EVENT, keys.STATUS, keys.SUMMARY, keys.CONTROL,
                keys.MISSED, keys.TICK_PERIOD]

    def take_log(self) -> list[LogLine]:
        """The log lines decided since the last call (the driver writes them)."""
        lines, self._log = self._log, []
        return lines

    def next_deadline(self) -> float | None:
        """The monotonic time the node must next be woken at (None: only a message moves it)."""
        if self.phase is WorldPhase.FINISHED or self.t0 is None:
            return None
        due = self._phase_deadline()
        if self.gone and not self.stopped:
            grace = min(self.gone.values()) + self.clock.comeback_s
            due = grace if due is None else min(due, grace)
        return due

    def _phase_deadline(self) -> float | None:
        """When the current wait times out, or its realtime step is due."""
        if self.phase is WorldPhase.WAITING_FOR_COMPONENTS:
            return self.t0 + self.clock.ready_timeout
        if self.phase is WorldPhase.WAITING_FOR_CLOCK:
            return None if self.paused else self.t_tick + self.tick_s
        if self.phase is WorldPhase.COLLECTING_COMMANDS and self.realtime:
            return self.t_tick + CMD_FRACTION * self.tick_s
        due = self._wait_deadline()
        if self.clock.stall_timeout is None:
            return due
        stall = self.last_progress + self.clock.stall_timeout
        return stall if due is None else min(due, stall)

    def _wait_deadline(self) -> float | None:
        """Lock-step: the command deadline; waiting for a delivery, the deadline of the robots that
        fell silent after their command (:meth:`_excuse_silent`), the end of the wait for halted
        robots to rejoin, or of a vanished recorder's comeback (the earliest)."""
        if self.phase is WorldPhase.COLLECTING_COMMANDS and self.clock.command_timeout is not None:
            return self.t_tick + self.clock.command_timeout
        if self.phase not in (WorldPhase.WAITING_FOR_DELIVERY, WorldPhase.LAST_DELIVERY):
            return None
        due = []
        if self.clock.command_timeout is not None and self._silent_wait():
            due.append(self.t_executed + self.clock.command_timeout)
        if self.phase is WorldPhase.WAITING_FOR_DELIVERY:
            if self.parked_since is not None:
                due.append(self.parked_since + self.clock.rejoin_wait)
            if self.recorder_gone is not None:
                due.append(self.recorder_gone + self.clock.comeback_s)
        return min(due, default=None)

    def _silent_wait(self) -> bool:
        """Whether the delivery wait may be waiting on a silent robot and its deadline has not
        fired yet (once per tick, so a passed deadline never makes the driver poll): tick
        k - 1's delivery is not in, or (shield alpha) a digest is missing."""
        return self.excused_tick != self.k - 1 and (self.k - 1 not in self.delivered
                                                    or not self._have_digests(self.k))

    def _silent_late(self, now: float) -> bool:
        """Lock-step: ``command_timeout`` has passed since tick k - 1 was executed."""
        timeout = self.clock.command_timeout
        return not self.realtime and timeout is not None and now >= self.t_executed + timeout

    def _excuse_silent(self, now: float) -> list[Out] | None:
        """A controller that froze after sending its command (SIGSTOP, a hang) sends no packet
        and no digest, though its token stays: ``command_timeout`` after tick k - 1 was executed,
        the relay is told to go on without the packets not seen (``Missed``; a robot that withheld
        is excused harmlessly, as the relay keeps what it got), so the other robots take it as a
        lost packet, and the missed commands that follow halt it after H ticks (docs/semantics.md
        3b).  Without this a robot frozen between its command and its packet stalled the whole
        lock-step run until the stall timeout (``fleet sim --freeze``'s ``after_command`` found it)."""
        k = self.k - 1
        if self.excused_tick == k or not self._silent_late(now):
            return None
        self.excused_tick = k  # from now on the digests of tick k + 1 are not waited for either
        if k in self.delivered:
            return None
        silent = tuple(i for i in self.expected() if (i, k) not in self.packets and i not in self.malformed)
        if not silent:
            return None
        self._say(INFO, f"world: tick {k}: no packet from robot(s) {', '.join(map(str, silent))} "
                        f"{self.clock.command_timeout:g} s after the tick: the relay goes on without them")
        return [Out(keys.MISSED, protocol.encode(protocol.Missed(k, silent)))]

    # -- events -------------------------------------------------------------------------------
    def handle(self, event: Event, now: float) -> list[Out]:
        """Take one event at monotonic time ``now``; return the messages to put, in order.

        The first event's ``now`` is the start of the run (the ready timeout counts from it).  A
        received message first passes the guard; a dropped one is only counted (it is no progress).
        What goes out is sealed.
        """
        g = self.guard
        if not g.enabled:
            return self._handle(event, now)
        if isinstance(event, Received):
            payload = g.open(event.key, event.payload)
            if payload is None or self.phase is WorldPhase.FINISHED:
                return []
            if event.source is Source.REJECTED:
                self._on_tally(event.key, payload)
                return []
            if event.source is Source.PACKET and not self._names_its_key(event.key, payload):
                return []
            event = Received(event.source, payload, event.key)
        return g.seal(self._handle(event, now), self.k)

    def _names_its_key(self, key: str, payload: bytes) -> bool:
        """An authentic packet must name the robot of its key (else counted ``wrong-sender``)."""
        try:
            named = self._decode_packet(payload).sender
        except PacketError:
            return True  # authentic but malformed: handled as before
        if f"robot-{named}" in owners(key):
            return True
        self.guard.gate.count("wrong-sender")
        return False

    def _on_tally(self, key: str, payload: bytes) -> None:
        """Keep the newest tally of the robot or relay whose key it came on."""
        try:
            msg = protocol.decode(payload)
        except protocol.MessageError:
            return
        if isinstance(msg, protocol.Rejected):
            self.tallies[next(iter(owners(key)))] = msg

    def _auth_summary(self) -> dict:
        """Every component's rejections per reason (its newest tally), and their total."""
        if not self.guard.enabled:
            return {"auth": {"scheme": "none"}}
        per = {"world": self.guard.gate.tally()}
        per.update({n: dict(t.counts) for n, t in sorted(self.tallies.items())})
        dups = sum(t.duplicates for t in self.tallies.values())
        return {"auth": {"scheme": self.guard.ring.scheme, "rejected": per,
                         "rejected_total": merge_tallies(per.values()), "duplicates": dups}}

    def _handle(self, event: Event, now: float) -> list[Out]:
        if self.phase is WorldPhase.FINISHED:
            return []
        if self.t0 is None:
            self.t0 = now
        if isinstance(event, Shutdown):
            self.interrupted = True
        elif isinstance(event, Alive):
            self._on_alive(event, now)
        elif isinstance(event, Halt):
            if event.robot in self.states and not (self.end or self.stopped):
                self._robot_gone(event.robot, event.why)
        elif isinstance(event, Received):
            self.last_progress = now
            self._on(event, now)
        self.bad.flush(now, force=isinstance(event, Shutdown))
        return self._advance(now)

    def _say(self, level: int, text: str) -> None:
        self._log.append(LogLine(level, text))

    def _on_alive(self, ev: Alive, now: float) -> None:
        """A token came or went: a robot's loss halts it (3b); the relay's may abort the run."""
        self.last_progress = now
        if ev.up:
            self.alive.add(ev.name)
            if self.gone.pop(ev.name, None) is not None and ev.name == "relay":
                self._extra += self._republish()  # a restarted relay resyncs on what it hears
            if ev.name == keys.RECORDER:
                self._recorder_back()
            j = component_robot(ev.name)
            if (j in self.lost or j in self.halted) and self.last_tick is not None and not self.end:
                # a controller back on the bus (restarted, or a restarted router): the tick in
                # progress, so it sees itself halted (now or at the next tick) and asks to rejoin
                self._extra += self._tick_in_progress()
            return
        self.alive.discard(ev.name)
        started = self.phase is not WorldPhase.WAITING_FOR_COMPONENTS
        if not started or self.end or self.stopped:
            return
        j = component_robot(ev.name)
        if j in self.states:
            self._robot_gone(j)
        elif ev.name == keys.RECORDER and ev.name in self.required:
            self.recorder_gone = now  # not fatal: the run goes on (docs/reliability.md)
        elif ev.name in self.required and ev.name != keys.RECORDER and ev.name not in self.gone:
            self.gone[ev.name] = now  # a stop message may be just behind it

    def _tick_in_progress(self) -> list[Out]:
        """``Tick(k)`` again and, once tick k was executed, the ``Poses(k+1)`` that followed it:
        a controller that subscribed after they went out asks to rejoin on that Tick, is rejoined
        at k + 1 and steps k + 1 from its pose in ``Poses(k+1)``; without it, it would wait for a
        pose that never comes until H missed commands halt it again (docs/semantics.md 3b)."""
        out = [Out(keys.TICK, self.last_tick)]
        if self.last_poses is not None and self.last_poses[0] > self.last_tick_k:
            out.append(Out(keys.POSES, self.last_poses[1]))
        return out

    def _on(self, ev: Received, now: float) -> None:
        """Record what one message says."""
        if ev.source is Source.PACKET:
            n = len("robot/")
            self._on_packet(ev.key[n:ev.key.find("/", n)], ev.payload, now)
            return
        try:
            msg = self._decode(ev.payload)
        except protocol.MessageError as exc:
            self.bad.reject(f"undecodable {ev.source.value}",
                            f"undecodable {ev.source.value} message: {exc}", now)
            return
        src = ev.source
        if src in ROBOT_SOURCES and not self._from_named(src, ev.key, msg, now):
            return
        tick = getattr(msg, "tick", None)
        if src in ROBOT_SOURCES and isinstance(tick, int) and abs(tick - self.k) > protocol.TICK_SLACK:
            # a robot acts on Tick(k): anything far from k is forged or stale, and kept it would
            # grow cmds/decisions/digests without bound (_forget only drops ticks below k - 1)
            self.bad.reject("tick out of window", f"{ev.key}: tick {tick} far from {self.k}", now)
            return
        if src is Source.COMMAND and isinstance(msg, protocol.Command):
            self.cmds.setdefault(msg.tick, {})[msg.robot] = msg.input
            if msg.tick < self.k:  # late, but alive: only H silent ticks in a row halt a robot
                self.misses[msg.robot] = 0
        elif src is Source.DECISION and isinstance(msg, protocol.Decision):
            self.decisions.setdefault(msg.tick, {})[msg.robot] = msg
            if msg.robot in self.recent:
                self.recent[msg.robot] = [*self.recent[msg.robot][-3:], msg]
        elif src is Source.DIGEST and isinstance(msg, protocol.Digest):
            self.digests.setdefault(msg.tick, {})[msg.robot] = msg.digest
        elif src is Source.DELIVERY and isinstance(msg, protocol.Delivery):
            if msg.tick in self.delivered or any(d.tick == msg.tick for d in self.unresolved):
                return  # a restarted relay may close a tick its predecessor closed
            self.unresolved.append(msg)
            self._resolve()
        elif src is Source.NETEM and isinstance(msg, protocol.NetemState):
            self._on_netem(msg)
        elif src is Source.CONTROL and isinstance(msg, protocol.Control):
            if msg.command == "stop":
                self.stopped = self.stopped or "stopped"
            elif msg.command in ("pause", "resume"):  # fleet run --foxglove: run/paused
                self.paused = msg.command == "pause"
        elif src is Source.REJOIN and isinstance(msg, protocol.Rejoin):
            self._on_rejoin(msg)
        elif src is Source.TICK_PERIOD and isinstance(msg, protocol.TickPeriod):
            self._on_tick_period(msg, now)
        elif src is Source.FLUSHED and isinstance(msg, protocol.Flushed):
            self.flushed = max(self.flushed, msg.tick)
        else:
            self.bad.reject(f"unexpected on {src.value}",
                            f"unexpected {type(msg).__name__} on {src.value}: dropped", now)

    def _on_packet(self, who: str, data: bytes, now: float) -> None:
        """A robot's step-5 packet: its contents, for the ledger (the relay reports its fates)."""
        try:
            sender = int(who)
        except ValueError:
            self.bad.reject("non-numeric robot key", f"packet from a non-numeric robot key {who[:40]!r}", now)
            return
        try:
            p = self._decode_packet(data)
        except PacketError as exc:
            self.malformed.add(sender)  # its copies carry nothing any robot can use
            self.bad.reject("malformed packet", f"malformed packet from robot {sender}: {exc}", now)
            return
        if p.tick in self.delivered:
            return  # realtime: it missed its tick at the relay, which reported it missing
        self.packets[(sender, p.tick)] = p
        if self.unresolved:
            self._resolve()

    def _on_netem(self, msg: protocol.NetemState) -> None:
        if self.settings is None:
            d = msg.settings.get("default", {})
            self.result.drop = float("nan") if d.get("ge") else float(d.get("drop", 0.0))
        elif msg.settings != self.settings:
            self.seen.clear()  # a new loss regime: earlier joint states prove nothing
        self.settings = msg.settings
        self.det = self.shield == ALPHA and not self.realtime and deterministic(msg.settings)

    # -- the relay's deliveries and the ledger -----------------------------------------------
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
        packets, arrivals, floor = self.packets, self.arrivals, self.ledger_next
        known = t not in self.unknown.ticks  # closed blind: unknown
        sent = dropped = late_n = withheld = 0  # counted in locals: 4 032 rows a tick at N = 64
        for row in msg.links:
            i, j, copies, reason = row[0], row[1], row[2], row[3]
            if reason == "withheld" or reason == "halted":
                withheld += 1
                continue
            sent += 1
            dropped += copies == 0
            late_n += reason == "late"
            p = packets.get((i, t)) if copies and known else None
            if p is not None:
                at = max(t + 1 + (int(row[4]) if len(row) > 4 else 0), floor)  # realtime: came late
                arrivals.setdefault(at, {}).setdefault(j, []).extend([p] * copies)
        self.withheld += withheld
        res.packets_sent += sent
        res.packets_dropped += dropped
        res.packets_late += late_n
        for key in [key for key in self.packets if key[1] <= t]:
            del self.packets[key]
        self.delivered.add(t)

    def _why_not(self, k: int, movers: list[tuple[int, tuple[int, int]]],
                 decs: dict[int, protocol.Decision]) -> dict[int, str]:
        """What forbade each mover's translation ('' if nothing), from the ledger.

        The ledger begins tick k with every copy delivered for it.  In realtime the world may
        execute tick k before ``Delivery(k-1)`` is in: the robot's own report is trusted then.
        """
        exact = k == 0 or k - 1 in self.delivered
        arrivals: dict[int, list[Packet]] = {}
        for t in sorted(t for t in self.arrivals if t <= k):
            for j, ps in self.arrivals.pop(t).items():
                arrivals.setdefault(j, []).extend(ps)
        rejoined = self.rejoined.pop(k, ())
        self.ledger.begin(k, arrivals, self.halted, rejoined)
        self.unknown.settle(self.ledger.mem, rejoined)
        self.ledger_next = k + 1
        if exact:
            return {i: self.unknown.judge(self.ledger, k, i, c) for i, c in movers}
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

    # -- what the waits wait for --------------------------------------------------------------
    def _is_halted(self, now: float) -> bool:
        """Stop requested, or a required component gone for GONE_GRACE_S without a stop message."""
        if self.gone and not self.stopped:
            name, t = min(self.gone.items(), key=lambda kv: kv[1])
            if now - t >= self.clock.comeback_s:
                self.stopped = f"aborted: {name} went away"
        return self.interrupted or bool(self.stopped)

    def _stalled(self, now: float) -> bool:
        timeout = self.clock.stall_timeout
        return timeout is not None and now - self.last_progress >= timeout

    def _stall(self) -> RunAborted:
        return RunAborted(f"no progress for {self.clock.stall_timeout:g} s waiting for "
                          f"{self.missing(self.k)}")

    def missing(self, k: int) -> str:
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
        live = self.expected()
        need = [f"robot-{i} command" for i in live if i not in self.cmds.get(k, {})]
        need += [f"robot-{i} decision" for i in live if i not in self.decisions.get(k, {})]
        return f"tick {k}: " + (", ".join(need) or "nothing")

    def expected(self) -> list[int]:
        """The robots whose commands the current tick waits for: not halted, not gone."""
        return [i for i in self.roster if i not in self.halted and i not in self.lost]

    def _have_digests(self, k: int) -> bool:
        if self.shield != ALPHA or k == 0 or self.realtime:
            return True
        got = self.digests.get(k, {})
        return all(i in got for i in self.expected())

    def _have_all(self, k: int) -> bool:
        cmds, decs = self.cmds.get(k, {}), self.decisions.get(k, {})
        return all(i in cmds and i in decs for i in self.expected())

    # -- the phases ---------------------------------------------------------------------------
    def _advance(self, now: float) -> list[Out]:
        """Move through the phases as far as what is in allows (each step may enable the next)."""
        out, self._extra = self._extra, []
        while self.phase is not WorldPhase.FINISHED:
            try:
                step = self._step_phase(now)
            except RunAborted as exc:
                self.stopped = f"aborted: {exc}"
                self._say(ERROR, f"world: {exc}")
                step = self._finish(now)
            if step is None:
                return out
            out += step
        return out

    def _step_phase(self, now: float) -> list[Out] | None:
        """One transition out of the current phase, or None when it must keep waiting."""
        phase = self.phase
        if phase is WorldPhase.WAITING_FOR_COMPONENTS:
            return self._await_components(now)
        if phase is WorldPhase.COLLECTING_COMMANDS:
            return self._await_commands(now)
        if phase is WorldPhase.WAITING_FOR_DELIVERY:
            excused = self._excuse_silent(now)
            if excused is not None:
                return excused
            digests = self._have_digests(self.k) or self.excused_tick == self.k - 1  # a frozen robot sends none
            if self.k - 1 in self.delivered and digests and not self.paused:
                return self._next_tick(now)
            if self.paused:
                self.last_progress = now  # a paused run is not stalled
            return self._halt_or_stall(now)
        if phase is WorldPhase.WAITING_FOR_CLOCK:
            if self._is_halted(now):
                return self._finish(now)
            return self._next_tick(now) if now >= self.t_tick + self.tick_s and not self.paused else None
        # LAST_DELIVERY: let the last packets' fate be counted
        if self.k - 1 in self.delivered:
            return self._finish(now)
        excused = self._excuse_silent(now)
        if excused is not None:
            return excused
        return self._halt_or_stall(now)

    def _halt_or_stall(self, now: float) -> list[Out] | None:
        """A lock-step wait that is not done: end on a stop, abort when it stalled."""
        if self._is_halted(now):
            return self._finish(now)
        if self._stalled(now):
            raise self._stall()
        return None

    def _await_components(self, now: float) -> list[Out] | None:
        if all(c in self.alive for c in self.required):
            poses = self.world.poses()
            out = [self._poses_out(0, poses, self.states)]
            self.t0 = self.t_tick = now
            return out + self._start_tick(now)
        if self._is_halted(now):
            return self._finish(now)
        if now - self.t0 >= self.clock.ready_timeout:
            missing = ", ".join(c for c in self.required if c not in self.alive)
            raise RunAborted(f"timed out after {self.clock.ready_timeout:g} s waiting for {missing}")
        return None

    def _await_commands(self, now: float) -> list[Out] | None:
        """Tick k's commands: all of them (lock-step) or those in before the deadline."""
        if not self.realtime:
            timeout = self.clock.command_timeout
            late = timeout is not None and now >= self.t_tick + timeout
            if self._have_all(self.k) or (late and not self._is_halted(now)):
                return self._end_tick(now)
            return self._halt_or_stall(now)
        if self._is_halted(now):
            return self._finish(now)
        if self._have_all(self.k) or now >= self.t_tick + CMD_FRACTION * self.tick_s:
            return self._end_tick(now)
        return None

    def _next_tick(self, now: float) -> list[Out]:
        """Tick k may start: unless ``fleet sim``'s cycle rule ends the run first."""
        if self._cycle(self.k):
            return self._finish(now)
        if self._parked_wait(now) or self._recorder_wait(now):
            return self._finish(now) if self._is_halted(now) else None
        if self.end:  # the wait for halted robots to rejoin is over
            return self._finish(now)
        return self._start_tick(now)

    def _recorder_wait(self, now: float) -> bool:
        """Lock-step: hold the next tick while a vanished recorder may still come back (restarts
        on: ``comeback_s`` above the default), so only the tick in progress goes unrecorded, and
        while a live one lags (``record_lag``, :meth:`_recorder_behind`)."""
        since = self.recorder_gone
        if self.realtime:
            return False
        if since is not None and keys.RECORDER in self.alive:
            since = self.recorder_gone = None
        if since is None:
            return self._recorder_behind(now)
        return self.clock.comeback_s > GONE_GRACE_S and now - since < self.clock.comeback_s

    def _start_tick(self, now: float) -> list[Out]:
        """``Tick(k)`` with the robots halted and rejoined in tick k (docs/semantics.md 3b)."""
        k = self.k
        self.t_tick = self.last_progress = now
        self.phase = WorldPhase.COLLECTING_COMMANDS
        self._apply_news(k)
        halted = tuple(sorted(self.halted.items()))
        rejoined = tuple((j, kr, c[0], c[1]) for j, kr, c in self.rejoined.get(k, ()))
        self.last_tick, self.last_tick_k = protocol.encode(protocol.Tick(k, self.sim_time, halted, rejoined)), k
        return self._install_tick_period(k) + [Out(keys.TICK, self.last_tick)]

    def _on_tick_period(self, msg: protocol.TickPeriod, now: float) -> None:
        """A new realtime tick period (decoded, so finite and within bounds): staged for the next
        tick boundary; a lock-step run has no period to change (counted and dropped)."""
        if not self.realtime:
            self.bad.reject("tick period in lock-step", "a TickPeriod for a lock-step run: dropped", now)
            return
        self.staged_tick_s = msg.tick_s

    def _install_tick_period(self, k: int) -> list[Out]:
        """At the start of tick k: the staged period is in force from k on (tick k lasts it), and
        ``TickPeriod(k, s)`` says so to the relay (its late-packet deadline), the live view and the
        recording."""
        s, self.staged_tick_s = self.staged_tick_s, None
        if s is None or s == self.tick_s:
            return []
        self.tick_s = s
        self.tick_periods.append((k, s))
        self._say(INFO, f"world: tick period {s:g} s from tick {k}")
        return [Out(keys.TICK_PERIOD, protocol.encode(protocol.TickPeriod(k, s)))]

    def _end_tick(self, now: float) -> list[Out]:
        """Execute tick k; then the run ends, or the next tick is awaited."""
        self.latency.append(now - self.t_tick)
        self.t_executed = now
        out = self._execute(self.k)
        self.k += 1
        k = self.result.ticks = self.k
        self._forget(k)
        self.last_progress = now
        self._park(now)
        if self.result.all_arrived or k >= self.clock.max_ticks or self._parked_over(now):
            self.end = ("arrived" if self.result.all_arrived else "max-ticks"
                        if k >= self.clock.max_ticks else OTHERS_ARRIVED)
            if self.realtime:
                return out + self._finish(now)
            self.phase = WorldPhase.LAST_DELIVERY
        else:
            self.phase = WorldPhase.WAITING_FOR_CLOCK if self.realtime else WorldPhase.WAITING_FOR_DELIVERY
        return out

    def _forget(self, k: int) -> None:
        for d in (self.cmds, self.decisions, self.digests):
            for t in [t for t in d if t < k - 1]:
                del d[t]

    def _cycle(self, k: int) -> bool:
        """``fleet sim``'s rule: under deterministic settings a repeated joint state is a deadlock."""
        if not (self.det and k > 0) or self.halts or self.clock.scheduled_faults:  # as fleet sim: none with halts
            return False
        got = self.digests.get(k, {})
        if any(i not in got for i in self.roster):  # a frozen robot sent none: no evidence
            return False
        joint = tuple(got[i] for i in self.roster)
        if joint in self.seen:
            self.result.cycle = self.result.deadlock = True
            self.end = "deadlock"
            return True
        self.seen.add(joint)
        return False

    # -- one tick in the world ----------------------------------------------------------------
    def _poses_msg(self, k: int, poses: dict, cells: dict[int, State]) -> protocol.Poses:
        rows = tuple((i, float(poses[i][0]), float(poses[i][1]), float(poses[i][2]),
                      cells[i][0][0], cells[i][0][1], cells[i][1]) for i in self.roster)
        return protocol.Poses(k, rows, self.sim_time)

    def _poses_out(self, k: int, poses: dict, cells: dict[int, State]) -> Out:
        """``Poses(k)``, kept as the newest (a controller back on the bus gets it again)."""
        self.last_poses = (k, protocol.encode(self._poses_msg(k, poses, cells)))
        return Out(keys.POSES, self.last_poses[1])

    def _execute(self, k: int) -> list[Out]:
        """Run tick k's commands in the world; publish the end poses, the violations, the status."""
        cmds, decs = self.cmds.get(k, {}), self.decisions.get(k, {})
        out = self._count_misses(k, cmds, decs)
        commands = {}
        for i in self.roster:
            if i in cmds and i in decs and i not in self.halted and i not in self.rejoined_now:
                commands[i] = self._admit(k, i, cmds[i], out)
        report = self.world.execute(commands)
        self.sim_time = report.sim_time_s
        before = {i: s[0] for i, s in self.states.items()}
        after_states = sensed_states(self.sc, report)
        out.append(self._poses_out(k + 1, report.poses, after_states))
        after = {i: s[0] for i, s in after_states.items()}
        last = self._last_decisions(k)  # each robot's latest step before tick k
        # a controller rejoined in tick k starts afresh: its predecessor's announcement binds no one (3b)
        announced = {i: (last[i].next_cell if i in last and i not in self.rejoined_now else None)
                     for i in self.roster}
        why = self._why_not(k, [(i, after[i]) for i in self.roster if after[i] != before[i]], decs)
        found = check_tick(k, before, after, announced, {}, {}, why)
        found += physical_violations(self.sc, k, report, after_states)
        for v in found:
            self.result.violations.append(v)
            out.append(Out(keys.EVENT, protocol.encode(protocol.Event(k, v.kind, v.robots, v.cells))))
        self._account(k, decs, before, after, after_states)
        self.min_distance = min(self.min_distance, report.min_distance_m)
        res = self.result
        out.append(Out(keys.STATUS, protocol.encode(protocol.Status(
            k + 1, sum(res.arrived), res.packets_dropped, res.shield_overrides,
            self.min_distance if math.isfinite(self.min_distance) else -1.0))))
        return out

    def _account(self, k: int, decs: dict[int, protocol.Decision], before: dict, after: dict,
                 after_states: dict[int, State]) -> None:
        """Count tick k's decisions, motions and arrivals into the result."""
        res = self.result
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

    # -- the motor side defends itself (docs/semantics.md 3b, docs/reliability.md) -------------
    def _init_halting(self) -> None:
        self.lost: set[int] = set()              # robots whose token is gone, not yet halted
        self.misses: dict[int, int] = {i: 0 for i in self.roster}  # commands missed in a row
        self.to_halt: dict[int, str] = {}        # robot -> why: halted when the next tick starts
        self.rejoin_req: dict[int, int] = {}     # robot -> nonce of its pending rejoin request
        self.granted: set[tuple[int, int]] = set()  # (robot, nonce) of every rejoin granted
        self.rejoined_now: set[int] = set()      # rejoined in the current tick: not executed yet
        self.halts: list[tuple[int, int, str]] = []  # (robot, k_h, why), in order
        self.rejoins: list[tuple[int, int]] = []     # (robot, k_r), in order
        self.refusals = Rejections("world", self._say)  # commands refused, per reason
        self.parked_since: float | None = None   # since when only halted robots are not home
        self.last_tick: bytes | None = None      # the last Tick out: a restarted relay resyncs
        self.last_tick_k = -1                    # its tick
        self.last_poses: tuple[int, bytes] | None = None  # the last Poses out (tick, payload)
        self.recorder_gone: float | None = None  # when the recorder's token vanished
        self._extra: list[Out] = []              # what an event decided outside a phase step

    def _from_named(self, src: Source, key: str, msg: object, now: float) -> bool:
        """Whether a robot's message comes from the robot its key names (else counted, dropped)."""
        robot, j = getattr(msg, "robot", None), robot_of(key)
        if j is None or robot != j:
            self.refusals.reject("wrong robot", f"{type(msg).__name__} of robot {robot!r} on "
                                                f"{key[:40] or 'no key'!r}: dropped", now)
            return False
        if j not in self.states:
            self.refusals.reject("unknown robot", f"{src.value} of unknown robot {j}: dropped", now)
            return False
        return True

    def _admit(self, k: int, i: int, value: int, out: list[Out]) -> Input:
        """What the world carries out of robot i's command: the input, unless it is unknown or
        would leave the map or enter an obstacle; then the robot stays (an Event says so)."""
        cell = self.states[i][0]
        try:
            u = Input(value)
        except ValueError:
            return self._refuse(k, i, "unknown input", f"{value!r}", (cell,), out)
        target = intended(self.states[i], u)[0]
        if target == cell or self.sc.grid.is_free(target):
            return u
        why = "into an obstacle" if self.sc.grid.in_bounds(target) else "off the map"
        return self._refuse(k, i, why, f"{u.name} from {cell} to {target}", (cell, target), out)

    def _refuse(self, k: int, i: int, why: str, what: str, cells: tuple, out: list[Out]) -> Input:
        self.refusals.reject(why, f"tick {k}: robot {i}'s command {what} refused: {why}",
                             self.last_progress)
        out.append(Out(keys.EVENT, protocol.encode(protocol.Event(
            k, f"command refused: {why}", (i,), cells, what))))
        return Input.STAY

    def _count_misses(self, k: int, cmds: dict, decs: dict) -> list[Out]:
        """Tick k's missed commands: H in a row halt the robot at k + 1 (3b); the relay is told
        not to wait for the packets of robots that missed the tick or are gone (``Missed``)."""
        missed = []
        for i in self.roster:
            if i in self.halted:
                if i in cmds:
                    self.refusals.reject("halted robot", f"tick {k}: command of halted robot {i} "
                                                         "ignored", self.last_progress, INFO)
                continue
            if i in cmds and i in decs:
                self.misses[i] = 0
                if i in self.lost:
                    missed.append(i)  # executed, but no packet will come
                continue
            missed.append(i)
            self.misses[i] += 1
            if self.misses[i] >= self.clock.halt_after:
                self.to_halt.setdefault(i, f"{self.misses[i]} commands missed in a row")
        if not missed or self.realtime:  # realtime: the relay closes a tick at the next Tick
            return []
        return [Out(keys.MISSED, protocol.encode(protocol.Missed(k, tuple(missed))))]

    def _robot_gone(self, j: int, why: str = "liveliness token gone") -> None:
        """Robot j's controller is gone: not waited for, halted when the next tick starts."""
        if j in self.halted or j in self.lost:
            return
        self.lost.add(j)
        self.to_halt.setdefault(j, why)
        if self.phase in (WorldPhase.WAITING_FOR_DELIVERY, WorldPhase.LAST_DELIVERY) \
                and self.k - 1 not in self.delivered:  # lock-step: tick k-1's packet will not come
            self._extra.append(Out(keys.MISSED, protocol.encode(protocol.Missed(self.k - 1, (j,)))))

    def _on_rejoin(self, msg: protocol.Rejoin) -> None:
        """A restarted (or reconnected) controller asks to rejoin; granted when a tick starts."""
        j = msg.robot
        if (j, msg.nonce) in self.granted or self.end or self.stopped:
            return
        self.rejoin_req[j] = msg.nonce
        if j not in self.halted:
            self._robot_gone(j, "restarted")  # the controller that was to command is gone

    def _apply_news(self, k: int) -> None:
        """Tick k's news (3b): the robots to halt from k on, then the rejoin requests granted."""
        for j, why in sorted(self.to_halt.items()):
            if j not in self.halted:
                self.halted[j] = k
                self.halts.append((j, k, why))
                self._say(WARNING, f"world: robot {j} halted at tick {k}: {why}")
        self.to_halt.clear()
        rows = []
        for j, nonce in sorted(self.rejoin_req.items()):
            self.granted.add((j, nonce))
            self.halted.pop(j, None)
            self.lost.discard(j)
            self.misses[j] = 0
            rows.append((j, k, self.states[j][0]))
            self.rejoins.append((j, k))
            self._say(WARNING, f"world: robot {j} rejoined at tick {k} in cell {self.states[j][0]}")
        self.rejoin_req.clear()
        self.rejoined_now = {j for j, _, _ in rows}
        if rows:
            self.rejoined[k] = tuple(rows)

    def _parked(self) -> bool:
        """Every robot that is not halted (or about to be) has arrived, and some robot is."""
        down = set(self.halted) | set(self.to_halt) | self.lost
        return bool(down) and all(a or i in down for i, a in zip(self.roster, self.result.arrived))

    def _park(self, now: float) -> None:
        if self.clock.scheduled_faults or not self._parked():
            self.parked_since = None
        elif self.parked_since is None:
            self.parked_since = now

    def _parked_over(self, now: float) -> bool:
        """Only halted robots are not home, and none rejoined within ``rejoin_wait``."""
        return (self.parked_since is not None and not self.rejoin_req
                and now - self.parked_since >= self.clock.rejoin_wait)

    def _parked_wait(self, now: float) -> bool:
        """Lock-step: hold the next tick while a halted robot may still rejoin (True: wait)."""
        back = any(f"robot-{j}" in self.alive for j in self.to_halt)  # reconnected (a router restart):
        if self.realtime or self.parked_since is None or self.rejoin_req or back:  # announce its halt,
            return False                                                    # then it asks to rejoin
        if self._parked_over(now):
            self.end = OTHERS_ARRIVED
            return False
        return True

    def _republish(self) -> list[Out]:
        """For a restarted relay: the tick in progress and, when its delivery is awaited, the
        word that none of its packets will come (the relay's predecessor took them)."""
        if self.last_tick is None or self.phase is WorldPhase.FINISHED:
            return []
        self._relay_back()
        out = [Out(keys.TICK, self.last_tick)]
        if self.phase in (WorldPhase.WAITING_FOR_DELIVERY, WorldPhase.LAST_DELIVERY) \
                and self.k - 1 not in self.delivered:
            out.append(Out(keys.MISSED, protocol.encode(protocol.Missed(self.k - 1, self.roster, protocol.RELAY_GONE))))
        return out

    def _halting_summary(self) -> dict:
        return {"halts": [list(h) for h in self.halts], "rejoins": [list(r) for r in self.rejoins],
                "refused": dict(sorted(self.refusals.counts.items())), **self._durability_summary()}

    # -- what a restart may lose: the recording's back-pressure, a relay's blind tick ----------
    def _init_durability(self) -> None:
        self.flushed = -1                     # the recorder's newest acknowledged tick (Flushed)
        self.recorder_held: set[int] = set()  # ticks whose start waited for the recorder
        self.lag_off = False                  # the recorder stalled the fleet once: never again
        self.unknown = UnknownKnowledge(self.roster, self.completeness)  # fleet.safety.unknown

    def _back_pressure(self) -> bool:
        """Whether ticks wait for the recorder's acknowledgements (lock-step, a recorder required)."""
        return self.clock.record_lag is not None and not self.realtime and keys.RECORDER in self.required

    def _recorder_back(self) -> None:
        """A (restarted) recorder is subscribed: it records from the next tick to start on, so
        the ticks before that one count as acknowledged (they are the gap it will never write)."""
        started = self.k + (self.phase is WorldPhase.COLLECTING_COMMANDS)
        self.flushed = max(self.flushed, started - 1)

    def _recorder_behind(self, now: float) -> bool:
        """Hold tick k while the live recorder acknowledged less than k - record_lag (a recorder
        gone is not waited for here; one that acknowledges nothing for the stall timeout while its
        token stays is not waited for again: the fleet never stops for its recording)."""
        lag = self.clock.record_lag
        if (not self._back_pressure() or self.lag_off or keys.RECORDER not in self.alive
                or lag is None or self.flushed >= self.k - lag):
            return False
        if self._stalled(now):
            self.lag_off = True
            self._say(WARNING, f"world: no Flushed from the recorder past tick {self.flushed} for "
                               f"{self.clock.stall_timeout:g} s: ticks no longer wait for it")
            return False
        self.recorder_held.add(self.k)
        return True

    def _relay_back(self) -> None:
        """A relay came back (restarted, or reconnected after a router restart): the copies its
        predecessor may have handed over unrecorded are unknown knowledge (fleet.safety.unknown).
        They are the promised ones of every inbox after the last ``Inbox(d)`` a ``Delivery(d)``
        vouches for, and, when tick k-1's delivery is awaited, every copy of tick k-1."""
        if self.realtime:
            return
        d = max(self.delivered, default=-1)
        for at in [t for t in self.arrivals if t > d + 1]:
            for j, ps in self.arrivals.pop(at).items():
                for p in ps:
                    self.unknown.copies_unknown(j, p.sender, p.tick)
        if self.phase in (WorldPhase.WAITING_FOR_DELIVERY, WorldPhase.LAST_DELIVERY) \
                and self.k - 1 not in self.delivered:
            self.unknown.tick_unknown(self.k - 1)
            self._say(WARNING, f"world: tick {self.k - 1}: the relay went away before its delivery; "
                               "what it delivered is unknown to the monitor")

    def _durability_summary(self) -> dict:
        rec = None
        if self._back_pressure():
            rec = {"lag": self.clock.record_lag, "flushed": self.flushed,
                   "held_ticks": len(self.recorder_held), "gave_up": self.lag_off}
        return {"recorder": rec, **self.unknown.summary()}

    # -- the end ------------------------------------------------------------------------------
    def _finish(self, now: float) -> list[Out]:
        """The end-of-run verdict and the summary; then ``Summary`` and ``Control(stop)``."""
        res = self.result
        res.ticks = k = self.k
        last_reason = {i: ds[-1].reason for i, ds in self.recent.items() if ds}
        end_verdict(res, self.still, last_reason, self.roster)
        if self.stopped and not self.end:
            self.end = self.stopped
        self.phase = WorldPhase.FINISHED
        wall = now - self.t0
        s = res.summary()
        s.update({
            "min_distance_m": self.min_distance if math.isfinite(self.min_distance) else None,
            "world": self.kind, "realtime": self.realtime, "tick_s": self.clock.tick_s,
            "tick_periods": [list(p) for p in self.tick_periods],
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
        s.update(self._halting_summary())
        s.update(self._auth_summary())
        self.summary = s
        return [Out(keys.SUMMARY, protocol.encode(protocol.Summary(s))),
                Out(keys.CONTROL, protocol.encode(protocol.Control("stop")))]
