"""The drop-injecting relay: forwards every robot's packet to every other robot through netem.

``python -m netem --connect ENDPOINT --prefix P [--scenario ...] [--drop ...]`` (also
``fleet relay``).  Robots publish their step-5 packets on ``robot/I/packet`` (or a ``Withheld``
notice on ``robot/I/withheld``); the relay decides the fate of each packet on each directed link
with :class:`netem.loss.LossNetwork` (one ``decide`` call per packet per link per tick, in the
same order as ``fleet sim``, so the seeded streams give the same decisions) and delivers the
survivors on ``robot/J/delivered``.

Lock-step (default): when tick k's packet (or withheld notice) of every robot is in, the relay
sends each receiver one ``Inbox(k, final=True)`` holding all its surviving copies, then publishes
``Delivery(k)`` with one row ``(sender, receiver, copies, reason, late)`` per directed link.  The
final inbox tells the robot its inbox is complete (same key and publisher, so nothing of tick k
can trail it); ``Delivery(k)`` tells the world tick k+1 may start.  A packet delayed past the
tick deadline (``--tick-s``) is ``late``: under ``--completeness strict`` it is lost; under
``reach`` (the default) the network keeps it (``LossNetwork.keep_late``) and its copies arrive
at tick ``k + 1 + late``: they are queued and sent in the final ``Inbox(k + late)``, ahead of that
tick's own packets, exactly as ``fleet sim`` delivers them.

Realtime (``--realtime``): each surviving copy is delivered on its own after its delay; a packet
delayed past the tick is lost under ``strict`` and simply arrives later under ``reach`` (the
robot's memory uses it at its next step); ``Delivery(k)`` goes out when ``Tick(k+1)`` arrives,
listing the packets that never came as ``missing``.

Loss settings change live (``fleet netem set``: a ``NetemSet`` query or put on ``netem/set``);
a change is staged and installed at the next tick boundary, where the relay publishes
``NetemState(k)`` (also at the first tick, so a recording starts with the settings in force).
``fleet netem show`` queries ``netem/state``.

Every decision above is made by the sans-IO :class:`netem.node.RelayNode`; this module is only
its Zenoh driver (subscriptions and queryables in, puts out, the clock, the log).
"""
from __future__ import annotations

import argparse
import logging
import queue
import secrets
import threading
import sys
import time
from collections.abc import Iterable

from fleet.wire import keys
from fleet.wire.bus import (Bus, StopFlag, add_connection_args, die_with_parent, open_bus,
                             run_component, setup_logging)
from fleet.wire.auth import NO_AUTH, Keyring
from fleet.wire.errors import UserError
from fleet.mission.options import add_scenario_args, network_from_args, scenario_from_args
from netem.loss import LossNetwork
from netem.node import LogLine, Out, Received, RelayNode, RelayPhase, Shutdown, Wake
from robot_agent.memory import REACH

log = logging.getLogger("relay")
POLL_S = 0.2  # how often a waiting loop looks at the stop flag
WAKE = Wake()


class Relay:
    """The Zenoh driver of one :class:`netem.node.RelayNode`: it only moves bytes.

    Subscriptions enqueue ``Received`` events; the main thread hands each to the node with the
    monotonic clock (or a ``Wake`` when the node's next deadline passes) and puts what it
    returns.  The queryables answer on Zenoh threads with the node's pure replies.
    """

    def __init__(self, bus: Bus, roster: Iterable[int], net: LossNetwork, realtime: bool,
                 stop: StopFlag, keyring: Keyring = NO_AUTH) -> None:
        self.bus, self.stop = bus, stop
        # a fresh random seq start: a restarted relay never reuses an earlier (tick, seq)
        self.node = RelayNode(roster, net, realtime, keyring, secrets.randbits(40))
        self.lock = threading.Lock()  # the queryables (Zenoh threads) and the loop share the guard
        self.q: queue.SimpleQueue = queue.SimpleQueue()
        for key in self.node.publications():
            bus.publisher(key)
        for key, source in self.node.subscriptions().items():
            bus.subscribe(key, lambda k, b, s=source: self.q.put(Received(s, b, k)))
        bus.queryable(keys.NETEM_SET, self._on_set_query)
        bus.queryable(keys.NETEM_STATE, self._on_state_query)
        bus.announce()

    def _on_set_query(self, query) -> None:
        payload = query.payload.to_bytes() if query.payload is not None else b""
        with self.lock:
            reply = self.node.answer_set(payload)
        if reply.log is not None:
            _write([reply.log])
        if reply.ok:
            query.reply(query.key_expr, reply.payload)
        else:
            query.reply_err(reply.payload)

    def _on_state_query(self, query) -> None:
        with self.lock:
            answer = self.node.answer_state()
        query.reply(query.key_expr, answer)

    def run(self) -> int:
        """Feed events to the node until a stop message or a signal, waking it when copies are due."""
        while not (self.stop.is_set() or self.node.phase is RelayPhase.STOPPED):
            timeout = POLL_S
            due = self.node.next_deadline()
            if due is not None:
                timeout = max(0.0, min(POLL_S, due - time.monotonic()))
            try:
                event = self.q.get(timeout=timeout)
            except queue.Empty:
                event = WAKE
            with self.lock:
                out = self.node.handle(event, time.monotonic())
            self._emit(out)
        with self.lock:
            out = self.node.handle(Shutdown(), time.monotonic())
        self._emit(out)
        return 0

    def _emit(self, out: list[Out]) -> None:
        for key, payload in out:
            self.bus.put(key, payload)
        _write(self.node.take_log())


def _write(lines: list[LogLine]) -> None:
    for level, text in lines:
        log.log(level, text)


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--realtime", action="store_true", help="forward as packets come (wall clock)")
    p.add_argument("--tick-s", type=float, default=1.0, metavar="S",
                   help="tick length: a packet delayed longer is lost (default 1 s)")
    add_scenario_args(p)
    add_connection_args(p)


def run(args: argparse.Namespace) -> int:
    die_with_parent()
    setup_logging(args.log_level, "relay")
    if not args.tick_s > 0:
        raise UserError("--tick-s", "must be positive")
    sc = scenario_from_args(args)
    net = network_from_args(args, sc, deadline_s=args.tick_s)
    net.keep_late = args.completeness == REACH
    stop = StopFlag().install()
    bus = open_bus(args, "relay")
    try:
        return Relay(bus, sc.roster, net, args.realtime, stop, getattr(args, "keyring", NO_AUTH)).run()
    finally:
        bus.close()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m netem", description=__doc__.split("\n\n")[0])
    add_args(p)
    return p


def main(argv: list[str] | None = None) -> int:
    return run_component(lambda: run(build_parser().parse_args(argv)))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
