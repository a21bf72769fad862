"""The in-memory driver of the node cores: ``fleet sim``, and lock-step ``fleet run --world kinematic``
in one process.

What: :class:`InMemoryFleet` builds the cores exactly as their Zenoh drivers do (a
:class:`world_sim.node.WorldNode` on :func:`world_sim.model.make_world` ``("kinematic", ...)``, a
:class:`netem.node.RelayNode`, one :class:`robot_agent.node.RobotNode` per robot and, when asked to
record, a :class:`recordings.node.RecorderNode`), each with the constructor arguments its driver
passes, and moves every ``Out`` a core returns to the cores subscribed to its key through an
in-memory bus: one FIFO queue of ``(core, event)``, subscriptions matched as Zenoh key
expressions (``*`` one chunk, ``**`` any) once per key into a routing table, and the liveliness
tokens the drivers announce fed to the world as ``Alive`` events.  The clock is fake and
deterministic: ``now`` advances by ``dt`` per event handed to a core; when the queue runs dry
before the world finished (a stuck run) it jumps to the earliest ``next_deadline()`` and wakes the
cores that are due, as the drivers do, so a stall ends with the world's ``aborted`` summary
instead of a hang.  :meth:`InMemoryFleet.run` returns the world's summary dict.

Faults (docs/semantics.md 3b, ``fleet sim --halt/--rejoin``) are carried out as processes would
suffer them: a halted robot's core leaves the bus once it has announced the tick before its halt
(its controller died), and the world is told so (:class:`world_sim.node.Halt`, as a vanished
token); a frozen robot's core (``fleet sim --freeze``, a :class:`fleet.mission.results.Freeze`) leaves
the bus without a word, so the world halts it after H missed commands (its ``command_timeout`` on
the fake clock) or at the robot's ``--halt`` tick (told when that tick's previous Tick goes out, as a
token that vanishes then); a rejoining robot gets a new core (a restarted controller, ``rejoin=``), subscribed when
the tick before its rejoin starts, which asks the world to rejoin.  The world runs with
``scheduled_faults``, so halted robots neither end nor hold the run, as ``fleet sim``'s rule is.

Speed without changing what a core computes: one :class:`fleet.wire.protocol.DecodeMemo` shared
by the cores decodes each payload once (every robot reads each ``Poses``, ``Tick`` and peer
packet); one event object is framed per message and subscription kind, not per receiver; under
``--auth`` the robots' gates share one :class:`fleet.wire.auth.VerifyCache`, so each sealed packet's
tag is checked once.

Why: the redesign's "``fleet sim`` becomes the in-memory driver of the same cores" -- lock-step
``fleet run`` and ``fleet sim`` give the same run because they run the same code; only the
transport differs.  Lock-step only: realtime needs a wall clock.
"""
from __future__ import annotations

import random
from collections import deque
from collections.abc import Callable, Iterable

from fleet.mission.configs import robot_configs
from fleet.mission.results import Fault, Freeze, default_max_ticks
from fleet.mission.scenario import Scenario
from fleet.mission.spec import RunSpec
from fleet.wire import auth, keys, protocol
from fleet.wire.sansio import LogLine, Out, Received, Shutdown, Wake
from netem import node as relay_core
from netem.loss import LossNetwork
from recordings import node as recorder_core
from recordings.writer import TICK_NS
from robot_agent import node as robot_core
from robot_agent.memory import REACH
from world_sim import node as world_core
from world_sim.model import make_world

Sink = Callable[[str, bytes, int], None]  # a tap on the bus: relative key, payload, tick
WAKE = Wake()
IN_MEMORY_PREFIX = "fleet"  # the recorder's key prefix (topics are relative to it)
RECORDER_FRAME = ("recorder",)  # the recorder's events: absolute key, payload, receive time
HALTED = "controller halted (fleet sim --halt)"


def key_matches(pattern: str, key: str) -> bool:
    """Whether the concrete relative ``key`` is in the Zenoh key expression ``pattern``."""
    return _match(pattern.split("/"), key.split("/"))


def _match(p: list[str], k: list[str]) -> bool:
    if not p:
        return not k
    if p[0] == "**":
        return any(_match(p[1:], k[i:]) for i in range(len(k) + 1))
    return bool(k) and (p[0] == "*" or p[0] == k[0]) and _match(p[1:], k[1:])


class _Core:
    """One core on the bus: its name (the liveliness token), the node, its subscriptions as
    ``(key expression, frame)``; a frame ``(source, keyed)`` makes ``Received(source, payload[,
    key])``, :data:`RECORDER_FRAME` the recorder's event."""

    __slots__ = ("live", "name", "node", "robot", "subs")

    def __init__(self, name: str, node, subs: list[tuple[str, tuple]], robot: int | None = None) -> None:
        self.name, self.node, self.subs, self.robot = name, node, subs, robot
        self.live = True  # False once it left the bus (a halted controller): it hears nothing more


def _subs(node, keyed: bool) -> list[tuple[str, tuple]]:
    return [(key, (src, keyed)) for key, src in node.subscriptions().items()]


def _faults(halts: Iterable[Fault], rejoins: Iterable[Fault]) -> tuple[dict[int, list[int]], dict[int, list[int]]]:
    """Per robot, its halt ticks (ascending); per tick t, the robots whose new controller starts
    when Tick(t) does (they rejoin at t + 1)."""
    h: dict[int, list[int]] = {}
    for f in sorted(halts, key=lambda f: f.tick):
        h.setdefault(f.robot, []).append(f.tick)
    r: dict[int, list[int]] = {}
    for f in rejoins:
        r.setdefault(f.tick - 1, []).append(f.robot)
    return h, r


class InMemoryFleet:
    """Lock-step run of the world, relay and robot cores over an in-memory bus (module docstring).

    ``network`` is used as the relay's :class:`LossNetwork` (its ``keep_late`` is set from
    ``completeness``, as the relay driver does); give it ``deadline_s=tick_s`` as ``fleet run``
    does.  ``sink(key, payload, tick)`` sees every message put on the bus (sealed under
    ``auth``); ``recorder`` (an open :class:`recordings.writer.McapRecorder`) is written by a
    :class:`RecorderNode` core, as ``fleet record`` does, and closed at the end; the world then
    waits for its token.  Its receive time is no clock but the latest Tick: tick k's messages are
    logged from ``k * TICK_NS`` on, 1 ns apart in bus order (unique, increasing, and
    ``log_time // TICK_NS`` is the tick in progress).  ``halts``/``rejoins``: ``fleet sim --halt/--rejoin``.  ``auth``: every
    core seals and checks as under ``fleet run --auth`` (keys drawn from the seed).
    ``on_tick(fleet)`` is called each time the world has executed a tick.
    """

    def __init__(self, sc: Scenario, shield: str, completeness: str, seed: int, network: LossNetwork,
                 max_ticks: int | None = None, tick_s: float = 1.0, sink: Sink | None = None,
                 recorder=None, dt: float = 1e-6, ready_timeout: float = 60.0,
                 stall_timeout: float | None = 60.0, wait_for: Iterable[str] = (),
                 halts: Iterable[Fault] = (), rejoins: Iterable[Fault] = (), auth_scheme: str = auth.NONE,
                 on_tick: Callable[[InMemoryFleet], None] | None = None, freezes: Iterable[Freeze] = ()) -> None:
        if not dt > 0:
            raise ValueError(f"dt must be positive, got {dt}")
        self.sc, self.shield, self.completeness, self.seed = sc, shield, completeness, seed
        self.sink, self.recorder, self.dt, self.on_tick = sink, recorder, dt, on_tick
        self.max_ticks = max_ticks if max_ticks is not None else default_max_ticks(sc)
        self.memo = protocol.DecodeMemo()
        self.decoding = self.memo.decoding()
        self.halts, self.rejoins = _faults(halts, rejoins)
        self.freezes: dict[int, Freeze] = {f.robot: f for f in freezes}
        self.frozen: set[int] = set()  # robots whose controller froze (their token stays)
        self._rings(auth_scheme)
        self._build(network, tick_s, ready_timeout, stall_timeout, tuple(wait_for))
        self._routes: dict[str, list[tuple[tuple, list[_Core]]]] = {}
        self.q: deque[tuple[_Core, object]] = deque()
        self.now = 0.0
        self.tick = 0           # the latest Tick on the bus (the sink's and the recording's tick)
        self.ticked = False     # a Tick has been on the bus
        self.log_ns = -1        # the recorder's receive time of the last message put
        self.events = 0         # events handed to a core
        self.messages = 0       # messages put on the bus
        self.logs: list[tuple[str, LogLine]] = []
        self.summary: dict | None = None

    def _rings(self, scheme: str) -> None:
        """Every component's keyring (from the seed, as ``fleet sim --auth`` always did), and one
        gate per component, those of one key material sharing a verify cache."""
        self.auth = scheme
        names = [auth.robot_name(i) for i in self.sc.roster] + [auth.WORLD, auth.RELAY, auth.RECORDER]
        self.keyrings = auth.make_keyrings(scheme, names, random.Random(f"auth:{self.seed}").randbytes)
        self.gates = auth.shared_gates(self.keyrings) if scheme != auth.NONE else {}

    def _guarded(self, name: str, node):
        """``node`` with its guard's gate swapped for the shared one (same keyring, fresh state)."""
        if name in self.gates:
            node.guard.gate = self.gates[name]
        return node

    def _build(self, network: LossNetwork, tick_s: float, ready_timeout: float,
               stall_timeout: float | None, wait_for: tuple[str, ...]) -> None:
        """The cores, as world_sim.process, netem.relay, robot_agent.process and fleet record
        build them."""
        sc, rings, dec = self.sc, self.keyrings, self.decoding
        wait = wait_for + ((keys.RECORDER,) if self.recorder is not None else ())
        self.world = make_world("kinematic", sc.grid, {r.robot_id: (r.start, r.heading) for r in sc.robots},
                                sc.r_d, sc.e, tick_s=tick_s)
        # a frozen controller sends no command: the world goes on without it after the timeout of
        # fleet run's world, on the fake clock (without freezes it waits for every command)
        clock = world_core.WorldClock(False, tick_s, self.max_ticks, ready_timeout, stall_timeout,
                                      command_timeout=world_core.COMMAND_TIMEOUT_S if self.freezes else None,
                                      scheduled_faults=bool(self.halts or self.freezes))
        self.world_node = self._guarded(auth.WORLD, world_core.WorldNode(
            sc, self.shield, self.world, "kinematic", self.seed, clock, wait, self.completeness,
            rings[auth.WORLD], decoding=dec))
        network.keep_late = self.completeness == REACH
        self.relay_node = self._guarded(auth.RELAY, relay_core.RelayNode(
            sc.roster, network, False, rings[auth.RELAY], decoding=dec))
        self.cfgs = robot_configs(sc, self.shield, self.completeness)
        for cfg in self.cfgs.values():
            _ = cfg.controller  # the D table, built before going live as the process does
        self.cores: list[_Core] = [_Core("world", self.world_node, _subs(self.world_node, True)),
                                   _Core("relay", self.relay_node, _subs(self.relay_node, True))]
        self.robot_nodes: dict[int, robot_core.RobotNode] = {}
        for r in sc.robots:
            self.cores.append(self._robot(r.robot_id, (r.start, r.heading)))
        self.recorder_node = None
        if self.recorder is not None:
            self.recorder_node = self._guarded(auth.RECORDER, recorder_core.RecorderNode(
                IN_MEMORY_PREFIX, rings[auth.RECORDER]))
            self.cores.append(_Core(keys.RECORDER, self.recorder_node, [("**", RECORDER_FRAME)]))

    def _robot(self, i: int, start, rejoin: int | None = None, seq0: int = 0) -> _Core:
        """Robot i's core (``rejoin``: a restarted controller's, with that nonce)."""
        name = auth.robot_name(i)
        node = self._guarded(name, robot_core.RobotNode(self.cfgs[i], start, self.seed, False,
                                                        self.keyrings[name], seq0, rejoin,
                                                        decoding=self.decoding))
        self.robot_nodes[i] = node
        return _Core(name, node, _subs(node, False), i)

    @classmethod
    def from_spec(cls, spec: RunSpec, **kw) -> InMemoryFleet:
        """The run a :class:`RunSpec` stands for (lock-step; the relay's network as its driver
        builds it, ``deadline_s`` the spec's tick)."""
        if spec.realtime:
            raise ValueError("the in-memory driver is lock-step only (the spec says realtime)")
        return cls(spec.scenario, spec.shield, spec.completeness, spec.seed,
                   spec.network_model(deadline_s=spec.tick_s), max_ticks=spec.max_ticks,
                   tick_s=spec.tick_s, **kw)

    def progress(self) -> tuple[int, int, int, int]:
        """(ticks executed, robots arrived, packets dropped, shield overrides) so far: the world's
        count, for a progress bar."""
        r = self.world_node.result
        return self.world_node.k, sum(r.arrived), r.packets_dropped, r.shield_overrides

    # -- the bus ------------------------------------------------------------------------------
    def _route(self, key: str) -> list[tuple[tuple, list[_Core]]]:
        """The cores subscribed to ``key``, grouped by frame (matched once per key)."""
        route = self._routes.get(key)
        if route is None:
            groups: dict[tuple, list[_Core]] = {}
            for c in self.cores:
                for pat, frame in c.subs:
                    if key_matches(pat, key):
                        groups.setdefault(frame, []).append(c)
            route = self._routes[key] = list(groups.items())
        return route

    def _frame(self, frame: tuple, key: str, payload: bytes) -> object:
        if frame is RECORDER_FRAME:
            return recorder_core.Received(keys.full(IN_MEMORY_PREFIX, key), payload, self.log_ns)
        source, keyed = frame
        return Received(source, payload, key) if keyed else Received(source, payload)

    def _put(self, outs: list[Out]) -> None:
        q = self.q
        for key, payload in outs:
            self.messages += 1
            starts = None
            if key == keys.TICK:
                self.tick, self.ticked = self._tick_of(payload), True
                self._tell_frozen_halts()
                starts = self.rejoins.get(self.tick)
                if starts:
                    self._restart(starts)
            self.log_ns = max(self.log_ns + 1, self.tick * TICK_NS)
            if self.sink is not None:
                self.sink(key, payload, self.tick)
            for frame, cores in self._route(key):
                ev = self._frame(frame, key, payload)  # one event for every core of this frame
                for c in cores:
                    q.append((c, ev))
            if starts:
                for j in starts:
                    self._put(self.robot_nodes[j].start())

    def _tick_of(self, payload: bytes) -> int:
        """The tick a ``world/tick`` payload starts (an envelope's payload, under ``auth``)."""
        if self.auth != auth.NONE:
            payload = auth.peek(payload) or b""
        return self.decoding.message(payload).tick

    def _handle(self, core: _Core, event: object) -> None:
        if not core.live:
            return
        self.events += 1
        self.now += self.dt
        node = core.node
        out = node.handle(event, self.now)
        if node is self.recorder_node:
            self._apply(out)
            return
        if out:
            self._put(out)
        log = node.take_log()
        if log:
            self.logs += [(core.name, line) for line in log]
        if core.robot is not None and core.robot in self.freezes:
            self._maybe_freeze(core)
        if core.live and core.robot is not None and core.robot in self.halts:
            self._maybe_halt(core)
        elif node is self.world_node and self.on_tick is not None and node.k != self._seen_k:
            self._seen_k = node.k
            self.on_tick(self)

    def _apply(self, effects: list) -> None:
        """The recorder's effects on the writer (recordings.recorder.Recorder._apply)."""
        for e in effects:
            if isinstance(e, recorder_core.Write):
                self.recorder.write(e.topic, e.payload, e.log_time_ns, e.publish_time_ns)
            elif isinstance(e, recorder_core.FlushTick):
                self.recorder.end_tick()
            elif isinstance(e, recorder_core.Close):
                self.recorder.close()

    # -- faults (docs/semantics.md 3b) --------------------------------------------------------
    def _maybe_halt(self, core: _Core) -> None:
        """Robot j's controller dies once it has announced the tick before its halt: its core
        leaves the bus, and the world hears of it before that tick's delivery."""
        j = core.robot
        due = self.halts[j]
        if not due or core.node.next_tick < due[0]:
            return
        self._moot_freeze(j, due.pop(0))
        self._leave(core)
        self.q.append((self.cores[0], world_core.Halt(j, HALTED)))

    def _maybe_freeze(self, core: _Core) -> None:
        """Robot j's controller freezes before stepping its freeze tick (it has announced the
        tick before), or right after sending that tick's command: it leaves the bus, unsaid."""
        f = self.freezes[core.robot]
        node = core.node
        due = (node.awaiting is not None and node.awaiting[0] >= f.tick) if f.after_command \
            else node.next_tick >= f.tick
        if due:
            del self.freezes[core.robot]
            self.frozen.add(core.robot)
            self._leave(core)
            self._tell_frozen_halts()  # frozen after its command: its halt may be due this tick

    def _moot_freeze(self, j: int, k_h: int) -> None:
        """A halt at ``k_h`` took robot j's controller first: a freeze due by then is moot (one
        after a later rejoin is the new controller's)."""
        f = self.freezes.get(j)
        if f is not None and f.tick <= k_h:
            del self.freezes[j]

    def _tell_frozen_halts(self) -> None:
        """A frozen robot's ``--halt`` at k_h: the world hears of it (its token vanishes) while
        tick k_h - 1 is on, so it halts the robot when tick k_h starts (never before Tick(0):
        a halt at 0 is handled when the fleet goes live)."""
        if not self.ticked:
            return
        for j in sorted(self.frozen):
            due = self.halts.get(j)
            while due and due[0] - 1 <= self.tick:
                due.pop(0)
                self.q.append((self.cores[0], world_core.Halt(j, HALTED)))

    def _leave(self, core: _Core) -> None:
        core.live = False
        self.cores.remove(core)
        self._routes.clear()

    def _restart(self, robots: list[int]) -> None:
        """The new controllers of robots rejoining at ``self.tick + 1``: subscribed now, so they
        hear this Tick, their pose and their inbox for the rejoin tick (and nothing older)."""
        for j in robots:
            old, spec = self.robot_nodes[j], self.sc.robots[self.sc.roster.index(j)]
            core = self._robot(j, (spec.start, spec.heading), rejoin=self.tick + 1,
                               seq0=old.guard.sealer.seq)  # never reuses an earlier (tick, seq)
            self.frozen.discard(j)
            self.cores.append(core)
        self._routes.clear()

    # -- running ------------------------------------------------------------------------------
    def _deadlines(self) -> list[tuple[float, _Core]]:
        out = []
        for c in self.cores:
            nd = getattr(c.node, "next_deadline", None)
            due = nd() if nd is not None else None
            if due is not None:
                out.append((due, c))
        return out

    def _wake_due(self) -> bool:
        """The queue is dry: jump the clock to the earliest deadline and wake who is due."""
        due = self._deadlines()
        if not due:
            return False
        t = min(d for d, _ in due)
        self.now = max(self.now, t)
        for d, c in due:
            if d <= self.now:
                self._handle(c, WAKE)
        return True

    def _go_live(self) -> None:
        """bus.announce(): each component's token once its subscriptions are declared, and any
        other --wait-for name (e.g. "supervisor") as present from the start; a robot halted at
        tick 0 came up, and its controller died before the first tick."""
        world = self.world_node
        self._handle(self.cores[0], WAKE)  # the world driver's first event starts its clock
        for core in [c for c in self.cores if self.halts.get(c.robot, [None])[0] == 0]:
            self._moot_freeze(core.robot, self.halts[core.robot].pop(0))
            self._leave(core)
            self.q.append((self.cores[0], world_core.Halt(core.robot, HALTED)))
        for core in [c for c in self.cores if c.robot in self.freezes]:
            self._maybe_freeze(core)  # frozen before tick 0: it came up and never stepped
        names = [c.name for c in self.cores[1:]]
        names += [n for n in world.required if n not in names and n != "world"]
        for name in names:
            self.q.append((self.cores[0], world_core.Alive(name, True)))

    def run(self) -> dict:
        """Run until the world core finishes; returns its summary (also :attr:`summary`)."""
        world = self.world_node
        self._seen_k = -1
        self._routes.clear()
        try:
            self._go_live()
            while world.phase is not world_core.WorldPhase.FINISHED:
                if self.q:
                    self._handle(*self.q.popleft())
                elif not self._wake_due():
                    raise RuntimeError(f"in-memory fleet stuck with no deadline: {world.missing(world.k)}")
            self._drain()  # the stop message and the summary reach everyone
            self._shutdown()
        finally:
            self.world.close()
        self.summary = world.summary
        return world.summary

    def _drain(self) -> None:
        while self.q:
            self._handle(*self.q.popleft())

    def _shutdown(self) -> None:
        """What the drivers do after their loops: Shutdown to the relay and the robots (their
        last tallies reach the recorder); the recorder drains (its grace passes on the fake
        clock), then closes the file."""
        for c in list(self.cores[1:]):
            if c.node is not self.recorder_node:
                self._handle(c, Shutdown())
        self._drain()
        rec = self.recorder_node
        if rec is not None:
            rc = next(c for c in self.cores if c.node is rec)
            while rec.phase in recorder_core.LISTENING:
                due = rec.next_deadline()
                self.now = max(self.now, due if due is not None else self.now + recorder_core.STOP_GRACE_S)
                self._handle(rc, WAKE)
            self._handle(rc, Shutdown())


def run_in_memory(sc: Scenario, shield: str, completeness: str, seed: int, network: LossNetwork,
                  **kw) -> dict:
    """One lock-step run on the in-memory bus; the world's summary."""
    return InMemoryFleet(sc, shield, completeness, seed, network, **kw).run()


__all__ = ["InMemoryFleet", "Sink", "key_matches", "run_in_memory"]
