"""The in-memory driver of the node cores: lock-step ``fleet run --world kinematic`` in one process.

What: :class:`InMemoryFleet` builds the cores exactly as their Zenoh drivers do (a
:class:`world_sim.node.WorldNode` on :func:`world_sim.model.make_world` ``("kinematic", ...)``, a
:class:`netem.node.RelayNode`, one :class:`robot_agent.node.RobotNode` per robot and, when asked to
record, a :class:`recordings.node.RecorderNode`), each with the constructor arguments its driver
passes, and moves every ``Out`` a core returns to the cores subscribed to its key through a tiny
in-memory bus: one FIFO queue of ``(core, event)``, subscriptions matched as Zenoh key
expressions (``*`` one chunk, ``**`` any), and the liveliness tokens the drivers announce fed to
the world as ``Alive`` events.  The clock is fake and deterministic: ``now`` advances by ``dt``
per event handed to a core; when the queue runs dry before the world finished (a stuck run) it
jumps to the earliest ``next_deadline()`` and wakes the cores that are due, as the drivers do, so
a stall ends with the world's ``aborted`` summary instead of a hang.  :meth:`InMemoryFleet.run`
returns the world's summary dict.

Why: the redesign's "``fleet sim`` becomes the in-memory driver of the same cores" -- a run that
lock-step ``fleet run`` and this driver give alike because they run the same code, only the
transport differs.  Lock-step only: realtime needs a wall clock.
"""
from __future__ import annotations

from collections import deque
from collections.abc import Callable, Iterable

from fleet.mission.configs import robot_configs
from fleet.mission.results import default_max_ticks
from fleet.mission.scenario import Scenario
from fleet.mission.spec import RunSpec
from fleet.wire import keys, protocol
from fleet.wire.sansio import LogLine, Out, Shutdown, Wake
from netem import node as relay_core
from netem.loss import LossNetwork
from recordings import node as recorder_core
from robot_agent import node as robot_core
from robot_agent.memory import REACH
from world_sim import node as world_core
from world_sim.model import make_world

Sink = Callable[[str, bytes, int], None]  # fleet sim's sink: relative key, payload, tick
WAKE = Wake()
IN_MEMORY_PREFIX = "fleet"  # the recorder's key prefix (topics are relative to it)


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
    """One core on the bus: its name (the liveliness token), the node, how events are framed."""

    __slots__ = ("name", "node", "subs")

    def __init__(self, name: str, node, subs: list[tuple[str, Callable[[str, bytes], object]]]) -> None:
        self.name, self.node, self.subs = name, node, subs


class InMemoryFleet:
    """Lock-step run of the world, relay and robot cores over an in-memory bus (module docstring).

    ``network`` is used as the relay's :class:`LossNetwork` (its ``keep_late`` is set from
    ``completeness``, as the relay driver does); give it ``deadline_s=tick_s`` as ``fleet run``
    does.  ``sink(key, payload, tick)`` (``fleet sim``'s, e.g. :meth:`McapRecorder.sink`) sees
    every message put on the bus; ``recorder`` (an open :class:`recordings.writer.McapRecorder`,
    ``flush_every_tick=False``) is written by a :class:`RecorderNode` core, as ``fleet record``
    does, and closed at the end; the world then waits for its token (``--wait-for recorder``).
    """

    def __init__(self, sc: Scenario, shield: str, completeness: str, seed: int, network: LossNetwork,
                 max_ticks: int | None = None, tick_s: float = 1.0, sink: Sink | None = None,
                 recorder=None, dt: float = 1e-6, ready_timeout: float = 60.0,
                 stall_timeout: float | None = 60.0, wait_for: Iterable[str] = ()) -> None:
        if not dt > 0:
            raise ValueError(f"dt must be positive, got {dt}")
        self.sc, self.shield, self.completeness, self.seed = sc, shield, completeness, seed
        self.sink, self.recorder, self.dt = sink, recorder, dt
        self.max_ticks = max_ticks if max_ticks is not None else default_max_ticks(sc)
        wait = tuple(wait_for) + ((keys.RECORDER,) if recorder is not None else ())
        # world_sim.process.run
        self.world = make_world("kinematic", sc.grid, {r.robot_id: (r.start, r.heading) for r in sc.robots},
                                sc.r_d, sc.e, tick_s=tick_s)
        clock = world_core.WorldClock(False, tick_s, self.max_ticks, ready_timeout, stall_timeout)
        self.world_node = world_core.WorldNode(sc, shield, self.world, "kinematic", seed, clock, wait,
                                               completeness)
        # netem.relay.run
        network.keep_late = completeness == REACH
        self.relay_node = relay_core.RelayNode(sc.roster, network, False)
        # robot_agent.process.run (each process builds the fleet's configs and takes its own)
        cfgs = robot_configs(sc, shield, completeness)
        self.robot_nodes: dict[int, robot_core.RobotNode] = {}
        for r in sc.robots:
            cfg = cfgs[r.robot_id]
            _ = cfg.controller  # the D table, built before going live as the process does
            self.robot_nodes[r.robot_id] = robot_core.RobotNode(cfg, (r.start, r.heading), seed, False)
        self.recorder_node = recorder_core.RecorderNode(IN_MEMORY_PREFIX) if recorder is not None else None

        self.cores: list[_Core] = [self._wrap_world(), self._wrap_relay()]
        self.cores += [self._wrap_robot(i, n) for i, n in self.robot_nodes.items()]
        if self.recorder_node is not None:
            self.cores.append(self._wrap_recorder())
        self._routes: dict[str, list[tuple[_Core, Callable[[str, bytes], object]]]] = {}
        self.q: deque[tuple[_Core, object]] = deque()
        self.now = 0.0
        self.tick = 0           # the latest Tick on the bus (the sink's tick)
        self.events = 0         # events handed to a core
        self.messages = 0       # messages put on the bus
        self.logs: list[tuple[str, LogLine]] = []
        self.summary: dict | None = None

    @classmethod
    def from_spec(cls, spec: RunSpec, **kw) -> InMemoryFleet:
        """The run a :class:`RunSpec` stands for (lock-step; the relay's network as its driver
        builds it, ``deadline_s`` the spec's tick)."""
        if spec.realtime:
            raise ValueError("the in-memory driver is lock-step only (the spec says realtime)")
        return cls(spec.scenario, spec.shield, spec.completeness, spec.seed,
                   spec.network_model(deadline_s=spec.tick_s), max_ticks=spec.max_ticks,
                   tick_s=spec.tick_s, **kw)

    # -- the cores' subscriptions, framed as each driver frames them --------------------------
    def _wrap_world(self) -> _Core:
        n = self.world_node
        subs = [(key, lambda k, b, s=src: world_core.Received(s, b, k)) for key, src in n.subscriptions().items()]
        return _Core("world", n, subs)

    def _wrap_relay(self) -> _Core:
        n = self.relay_node
        subs = [(key, lambda k, b, s=src: relay_core.Received(s, b, k)) for key, src in n.subscriptions().items()]
        return _Core("relay", n, subs)

    def _wrap_robot(self, i: int, n: robot_core.RobotNode) -> _Core:
        subs = [(key, lambda k, b, s=src: robot_core.Received(s, b)) for key, src in n.subscriptions().items()]
        return _Core(f"robot-{i}", n, subs)

    def _wrap_recorder(self) -> _Core:
        # the recorder gets absolute keys and a receive time (here the fake clock, in ns)
        def frame(k: str, b: bytes) -> recorder_core.Received:
            return recorder_core.Received(keys.full(IN_MEMORY_PREFIX, k), b, round(self.now * 1e9))
        return _Core(keys.RECORDER, self.recorder_node, [("**", frame)])

    def _subscribers(self, key: str) -> list[tuple[_Core, Callable[[str, bytes], object]]]:
        subs = self._routes.get(key)
        if subs is None:
            subs = self._routes[key] = [(c, frame) for c in self.cores for pat, frame in c.subs
                                        if key_matches(pat, key)]
        return subs

    # -- the bus ------------------------------------------------------------------------------
    def _put(self, outs: list[Out]) -> None:
        for key, payload in outs:
            self.messages += 1
            if key == keys.TICK and (self.sink is not None or self.recorder is not None):
                self.tick = protocol.decode(payload).tick
            if self.sink is not None:
                self.sink(key, payload, self.tick)
            for core, frame in self._subscribers(key):
                self.q.append((core, frame(key, payload)))

    def _handle(self, core: _Core, event: object) -> None:
        self.events += 1
        self.now += self.dt
        out = core.node.handle(event, self.now)
        if core.node is self.recorder_node:
            self._apply(out)
            return
        self._put(out)
        for line in core.node.take_log():
            self.logs.append((core.name, line))

    def _apply(self, effects: list) -> None:
        """The recorder's effects on the writer (recordings.recorder.Recorder._apply)."""
        for e in effects:
            if isinstance(e, recorder_core.Write):
                self.recorder.write(e.topic, e.payload, e.log_time_ns, e.publish_time_ns)
            elif isinstance(e, recorder_core.FlushTick):
                self.recorder.end_tick()
            elif isinstance(e, recorder_core.Close):
                self.recorder.close()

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

    def run(self) -> dict:
        """Run until the world core finishes; returns its summary (also :attr:`summary`)."""
        world = self.world_node
        try:
            self._handle(self.cores[0], WAKE)  # the world driver's first event starts its clock
            # bus.announce(): each component's token, once its subscriptions are declared, and
            # any other --wait-for name (e.g. "supervisor") as present from the start
            names = [c.name for c in self.cores[1:]]
            names += [n for n in world.required if n not in names and n != "world"]
            for name in names:
                self.q.append((self.cores[0], world_core.Alive(name, True)))
            while world.phase is not world_core.WorldPhase.FINISHED:
                if self.q:
                    self._handle(*self.q.popleft())
                elif not self._wake_due():
                    raise RuntimeError(f"in-memory fleet stuck with no deadline: {world.missing(world.k)}")
            while self.q:  # the stop message and the summary reach everyone
                self._handle(*self.q.popleft())
            self._shutdown()
        finally:
            self.world.close()
        self.summary = world.summary
        return world.summary

    def _shutdown(self) -> None:
        """What the drivers do after their loops: Shutdown to the relay and the robots; the
        recorder drains (its grace passes on the fake clock), then closes the file."""
        for c in self.cores[1:]:
            if c.node is self.recorder_node:
                continue
            self._handle(c, Shutdown())
        rec = self.recorder_node
        if rec is not None:
            rc = self.cores[-1]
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
