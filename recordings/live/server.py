"""The live view component: a running fleet in Foxglove, and its loss model as Foxglove parameters.

``python -m recordings.live --spec run.json --foxglove 127.0.0.1:8765`` (``fleet run --foxglove``
starts it; ``fleet spec`` writes the spec for a fleet across machines).  It subscribes to the run's
messages, hands them to the sans-IO :class:`recordings.live.scene.LiveScene` and logs the frames it
returns on a Foxglove WebSocket server.  Once serving it prints ``foxglove: serving ws://HOST:PORT``
on stdout and declares ``alive/foxglove``; with ``--wait-viewer`` it declares the token only once a
client subscribed to ``foxglove/scene`` (``fleet run --foxglove-wait`` makes the world wait for it
before tick 0, so the client sees the run from its first tick).

Parameters (:mod:`recordings.live.tuning`): an edited loss parameter is sent as ``fleet netem set``
sends it, a query on ``netem/set``: the relay acknowledges it (the parameter then shows the staged
value) and installs it at the next tick boundary, where its ``NetemState`` is recorded; a rejected
value keeps the old one and the client gets the relay's message as a status.  ``run/paused`` sends
``Control(pause|resume)`` to the world; ``view/robot`` selects whose reach sets are drawn.
``run/tick_s`` (``--realtime`` runs only; finite, 0.01..10 s, else rejected with a status) sends a
:class:`fleet.wire.protocol.TickPeriod` on ``fleet/tick_s``: the world installs it at its next tick
boundary and publishes ``TickPeriod(k, s)`` on ``world/tick_s`` (recorded; the relay's late-packet
deadline follows it), and the parameter shows the new value once that acknowledgement is in.

Authentication (:mod:`fleet.wire.auth`, the keyring of ``--spec``): every sample is opened by the
component's gate before the core sees it (a forged, replayed or foreign one is counted and
dropped); what it puts (the control message, the ``netem/set`` query) is sealed as identity
``foxglove``, and the relay's acknowledgement is checked.

Zenoh samples are only queued on Zenoh's threads, and the SDK's callbacks only queue requests or
send queries; the main thread alone drives the core and logs.  Nothing here waits on a client.
"""
from __future__ import annotations

import argparse
import queue
import sys
import threading
import time
from typing import Any

from fleet.mission.options import add_scenario_args, network_from_args, scenario_from_args
from fleet.wire import keys, protocol
from fleet.wire.bus import (Bus, StopFlag, add_connection_args, die_with_parent, log, open_bus, run_component,
                            setup_logging)
from fleet.wire.auth import NO_AUTH, Gate, Guard, Keyring
from fleet.wire.errors import UserError
from fleet.wire.sansio import Out
from recordings.live import tuning
from recordings.live.scene import TOPIC_SCENE, LiveScene
from recordings.live.ws import DEFAULT_ADDRESS, Channels, parse_address, start, url
from recordings.writer import run_metadata

COMPONENT = "foxglove"
QUERY_TIMEOUT_S = 5.0
POLL_S = 0.1
DRAIN_S = 0.5  # after the stop message: late samples (the summary) still drawn
SUBSCRIBED = (keys.TICK, keys.POSES, keys.EVENT, keys.DECISION, keys.PACKET, keys.DELIVERY, keys.NETEM_STATE,
              keys.TICK_PERIOD, keys.CONTROL, keys.SUMMARY)


class Auth:
    """The component's seals and gates: the main loop's gate for samples, a lock for the rest."""

    def __init__(self, ring: Keyring) -> None:
        self.guard = Guard(ring, seq0=time.time_ns())  # seqs never reused across restarts
        self.replies = Gate(ring)
        self.lock = threading.Lock()

    def open(self, rel: str, data: bytes) -> bytes | None:
        """A sample's payload (main thread only), or None when the gate dropped it."""
        return self.guard.open(rel, data)

    def seal(self, rel: str, payload: bytes, tick: int) -> bytes:
        with self.lock:
            return self.guard.seal([Out(rel, payload)], tick)[0].payload

    def open_reply(self, rel: str, data: bytes) -> bytes | None:
        with self.lock:
            return self.replies.open(rel, data)


class Controls:
    """The parameters' state shared by the SDK's threads and the main loop (under one lock)."""

    def __init__(self, settings: dict, tick_s: float, selected: int | None, realtime: bool = False) -> None:
        self.lock = threading.Lock()
        self.settings, self.paused, self.tick_s, self.selected = settings, False, tick_s, selected
        self.realtime = realtime  # only a realtime run's tick period can be set

    def values(self) -> dict[str, Any]:
        with self.lock:
            return tuning.parameter_values(self.settings, self.paused, self.tick_s, self.selected)


def _parameters(values: dict[str, Any], names: list[str] | None = None) -> list:
    import foxglove
    return [foxglove.Parameter(n, value=v, type=foxglove.ParameterType.Float64 if isinstance(v, float) else None)
            for n, v in values.items() if not names or n in names]


class Listener:
    """The SDK's callbacks (``foxglove.websocket.ServerListener``): parameters and subscriptions.

    Every callback the SDK may call is defined (a missing one is logged by the SDK as an error).
    """

    def __init__(self, live: "LiveView") -> None:
        self.live = live

    def on_subscribe(self, client, channel) -> None:
        self.live.requests.put(("subscribed", channel.topic))

    def on_unsubscribe(self, client, channel) -> None:
        self.live.requests.put(("unsubscribed", channel.topic))

    def on_parameters_subscribe(self, param_names: list[str]) -> None:
        """A client watches parameters: the SDK sends it every later ``publish_parameter_values``."""

    def on_parameters_unsubscribe(self, param_names: list[str]) -> None:
        """No client watches these any more (nothing to release)."""

    def on_get_parameters(self, client, param_names: list[str], request_id: str | None = None) -> list:
        return _parameters(self.live.controls.values(), param_names)

    def on_set_parameters(self, client, parameters: list, request_id: str | None = None) -> list:
        for p in parameters:
            try:
                self.live.set_parameter(p.name, p.get_value())
            except tuning.TuningError as exc:
                self.live.tell(str(exc))
            except Exception as exc:  # the bus failed under the query: the client is told, the view goes on
                self.live.tell(f"{p.name}: {type(exc).__name__}: {exc}")
        values = _parameters(self.live.controls.values())
        self.live.publish_parameters()
        return values


class LiveView:
    """The driver: Zenoh in, the core, the SDK's server out (see the module docstring)."""

    def __init__(self, bus: Bus, core: LiveScene, controls: Controls, stop: StopFlag, wait_viewer: bool,
                 keyring: Keyring = NO_AUTH) -> None:
        self.bus, self.core, self.controls, self.stop = bus, core, controls, stop
        self.auth = Auth(keyring)
        self.wait_viewer = wait_viewer
        self.samples: queue.SimpleQueue = queue.SimpleQueue()
        self.requests: queue.SimpleQueue = queue.SimpleQueue()
        self.channels = Channels()
        self.core.watched = frozenset()  # no client yet: nothing is built but the knowledge
        self.server = None
        self.stopped_at: float | None = None
        self.drawn = 0
        for rel in SUBSCRIBED:
            bus.subscribe(rel, self._on_sample)
        bus.publisher(keys.CONTROL)
        bus.publisher(keys.TICK_PERIOD_SET)

    def _on_sample(self, rel: str, payload: bytes) -> None:  # Zenoh thread: queue only
        self.samples.put((rel, payload, time.time_ns()))

    def serve(self, host: str, port: int) -> None:
        from foxglove.websocket import Capability
        self.server = start(self.channels, host, port, f"as-shield-fleet {self.bus.prefix}", Listener(self),
                            [Capability.Parameters])
        if not self.wait_viewer:
            self.bus.announce()

    # -- parameters (SDK threads) ----------------------------------------------------------------
    def set_parameter(self, name: str, value: Any) -> None:
        c = self.controls
        if name in tuning.NETEM:
            with c.lock:
                settings = c.settings
            for msg in tuning.netem_changes(name, value, settings, self.core.roster):
                staged = self._netem_set(msg)
                with c.lock:
                    c.settings = staged
        elif name == tuning.PAUSED:
            paused = bool(value)
            msg = protocol.encode(protocol.Control("pause" if paused else "resume"))
            self.bus.put(keys.CONTROL, self.auth.seal(keys.CONTROL, msg, self.core.next_tick))
            with c.lock:
                c.paused = paused
        elif name == tuning.TICK_S:
            s = tuning.tick_period(value, c.realtime)
            msg = protocol.encode(protocol.TickPeriod(self.core.next_tick, s))
            self.bus.put(keys.TICK_PERIOD_SET, self.auth.seal(keys.TICK_PERIOD_SET, msg, self.core.next_tick))
            # acknowledged when the world's TickPeriod says from which tick it is in force
        elif name == tuning.ROBOT:
            robot = int(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else None
            if robot not in self.core.roster:
                raise tuning.TuningError(f"{name}: robot {value!r} is not in the fleet {list(self.core.roster)}")
            self.requests.put(("select", robot))
            with c.lock:
                c.selected = robot
        else:
            raise tuning.TuningError(f"{name}: not a parameter of this fleet (read-only or unknown)")

    def _netem_set(self, msg: protocol.NetemSet) -> dict:
        """The ``fleet netem set`` query: the relay's acknowledgement (staged settings) or its error."""
        sealed = self.auth.seal(keys.NETEM_SET, protocol.encode(msg), self.core.next_tick)
        replies = self.bus.session.get(self.bus.key(keys.NETEM_SET), payload=sealed, timeout=QUERY_TIMEOUT_S)
        for reply in replies:
            if reply.ok is None:
                raise tuning.TuningError(reply.err.payload.to_bytes().decode(errors="replace"))
            data = self.auth.open_reply(keys.NETEM_STATE, reply.ok.payload.to_bytes())
            try:
                state = protocol.decode(data) if data is not None else None
            except protocol.MessageError:
                continue
            if isinstance(state, protocol.NetemState):
                return state.settings
        raise tuning.TuningError(f"no relay acknowledged the change within {QUERY_TIMEOUT_S:g} s")

    def tell(self, text: str) -> None:
        from foxglove import StatusLevel
        if self.server is not None:
            self.server.publish_status(text, StatusLevel.Error)

    def publish_parameters(self) -> None:
        if self.server is not None:
            self.server.publish_parameter_values(_parameters(self.controls.values()))

    # -- the main loop -----------------------------------------------------------------------------
    def run(self) -> int:
        """Until a signal, or DRAIN_S after the run's stop message."""
        while not self.stop.is_set():
            if self.stopped_at is not None and time.monotonic() - self.stopped_at > DRAIN_S:
                break
            self._requests()
            try:
                rel, payload, ns = self.samples.get(timeout=POLL_S)
            except queue.Empty:
                continue
            opened = self.auth.open(rel, payload)
            if opened is None:
                self.core.rejected += 1  # not authentic for this run: counted, never drawn
                continue
            self._sample(keys.topic_of("", rel), opened, ns)
        log.info("foxglove: %d samples drawn, %d rejected", self.drawn, self.core.rejected)
        return 0

    def _sample(self, topic: str, payload: bytes, ns: int) -> None:
        self.drawn += 1
        self.channels.log(self.core.handle(topic, payload, ns))
        if topic == keys.NETEM_STATE:
            with self.controls.lock:
                self.controls.settings = self.core.netem
            self.publish_parameters()
        elif topic == keys.TICK_PERIOD and self.core.tick_s is not None:
            with self.controls.lock:
                self.controls.tick_s = self.core.tick_s
            self.publish_parameters()
        elif topic == keys.CONTROL and self.stopped_at is None:
            try:
                stop = protocol.decode(payload) == protocol.Control("stop")
            except protocol.MessageError:
                stop = False
            if stop:
                self.stopped_at = time.monotonic()

    def _requests(self) -> None:
        while True:
            try:
                what, value = self.requests.get_nowait()
            except queue.Empty:
                return
            if what == "select":
                self.core.select(value)
            elif what == "unsubscribed":
                self.core.watched = self.channels.watched()
            elif what == "subscribed":
                self.core.watched = self.channels.watched()
                self.channels.log([self.core.map_frame(time.time_ns())])
                if value == TOPIC_SCENE:
                    self.bus.announce()  # declared once: --wait-viewer lets the fleet start now

    def close(self) -> None:
        if self.server is not None:
            self.server.stop()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m recordings.live", description=__doc__.split("\n\n")[0])
    p.add_argument("--foxglove", default=DEFAULT_ADDRESS, metavar="HOST:PORT",
                   help=f"where the WebSocket server listens (default {DEFAULT_ADDRESS})")
    p.add_argument("--wait-viewer", action="store_true",
                   help="declare alive/foxglove only once a client subscribed to foxglove/scene")
    p.add_argument("--tick-s", type=float, default=1.0, metavar="S", help="the run's tick length (shown)")
    p.add_argument("--realtime", action="store_true", help="a realtime run: run/tick_s can be set")
    add_scenario_args(p)
    add_connection_args(p)
    return p


def run(args: argparse.Namespace) -> int:
    die_with_parent()
    setup_logging(args.log_level, COMPONENT)
    host, port = parse_address(args.foxglove)
    try:
        import foxglove  # noqa: F401
    except ImportError:
        raise UserError("--foxglove", "needs the foxglove-sdk package (pip install foxglove-sdk)") from None
    sc = scenario_from_args(args)
    net = network_from_args(args, sc)
    core = LiveScene.from_meta(run_metadata(sc, args.shield, args.seed, net, "fleet run",
                                            completeness=args.completeness))
    stop = StopFlag().install()
    bus = open_bus(args, COMPONENT)
    controls = Controls(net.describe(), args.tick_s, core.selected, args.realtime)
    live = LiveView(bus, core, controls, stop, args.wait_viewer, getattr(args, "keyring", NO_AUTH))
    try:
        live.serve(host, port)
        print(f"foxglove: serving {bus.prefix} on {url(host, live.server.port)}", flush=True)
        return live.run()
    finally:
        live.close()
        bus.close()


def main(argv: list[str] | None = None) -> int:
    return run_component(lambda: run(build_parser().parse_args(argv)))
