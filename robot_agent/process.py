"""The robot process: one robot's five-step loop (DESIGN.md section 3) over Zenoh.

``python -m robot_agent --id I --connect ENDPOINT --prefix P [--scenario NAME_OR_FILE ...]``
(also ``fleet robot``).  Every process loads the same scenario deterministically from the same
options, so it knows the roster, the map and its own start and target without a handshake.
Every decision below is made by the sans-IO :class:`robot_agent.node.RobotNode`; this module is
only its Zenoh driver (subscriptions in, puts out, the clock, the log).

Each tick k:

1. receive: every packet the relay delivered since the robot's last step (``robot/I/delivered``).
   Lock-step: the robot waits for the relay's ``final`` inbox message of tick k-1, which comes
   after every packet on the same key, so FIFO order makes the inbox complete, and for the
   world's ``Tick(k)`` (the world starts tick k once the relay reported ``Delivery(k-1)``).
   Realtime: whatever arrived before the world's ``Tick(k)``; anything later waits for the next
   step.  The raw list goes to :func:`robot_agent.step.step` under either completeness rule
   (``--completeness``): under ``reach`` (docs/semantics.md 3a) every packet of a tick <= k-1,
   late ones included, updates the robot's memory, and the ``Tick(k)``'s halted and rejoined
   robots are its ``news`` (3b); under ``strict`` the core assembles the inbox of tick k-1.
   Rejected packets (malformed, unknown sender, future/stale, duplicated, conflicting) are
   counted and summarised in the log at most once a second, never fatal;
2-4. :func:`robot_agent.step.step` with the pose the world reported (``world/poses`` of tick k),
   then ``Decision`` and ``Command`` to the world;
5. when the world reports the pose after tick k's motion (``Poses(k+1)``) and it is the state the
   step predicted, the packet is broadcast; otherwise (the motion did not happen) the packet is
   withheld (``robot/I/withheld``): the others count it missing, which is safe, and the next
   step resyncs from the sensed pose.

Under shield alpha (lock-step) the robot publishes, as soon as its inbox for tick k-1 is complete,
a digest of its state and pending packets, so the world can prove a deadlock by a repeated joint
state before it starts tick k, exactly as ``fleet sim`` does.
"""
from __future__ import annotations

import argparse
import logging
import queue
import secrets
import sys
import time

from fleet.wire.bus import (Bus, StopFlag, add_connection_args, die_with_parent, open_bus,
                             run_component, setup_logging)
from fleet.wire.auth import NO_AUTH, Keyring
from fleet.wire.errors import UserError
from fleet.mission.options import add_scenario_args, scenario_from_args
from fleet.mission.configs import robot_configs
from robot_agent.abstraction import State
from robot_agent.node import Out, Received, RobotNode, RobotPhase, Shutdown
from robot_agent.step import RobotConfig

log = logging.getLogger("robot")
POLL_S = 0.2  # how often a waiting loop looks at the stop flag


class RobotProcess:
    """The Zenoh driver of one :class:`robot_agent.node.RobotNode`: it only moves bytes.

    Subscriptions enqueue ``Received`` events; the main thread hands each to the node with the
    monotonic clock and puts every message the node returns, then writes its log lines.
    """

    def __init__(self, bus: Bus, cfg: RobotConfig, start: State, seed: int, realtime: bool,
                 stop: StopFlag, keyring: Keyring = NO_AUTH, rejoin: bool = False) -> None:
        self.bus, self.stop = bus, stop
        # a fresh random seq start: a restarted robot never reuses an earlier (tick, seq);
        # a restarted controller asks to rejoin (docs/semantics.md 3b) with a random nonce
        self.node = RobotNode(cfg, start, seed, realtime, keyring, secrets.randbits(40),
                              secrets.randbits(48) if rejoin else None)
        self.q: queue.SimpleQueue = queue.SimpleQueue()
        for key in self.node.publications():
            bus.publisher(key)
        for key, source in self.node.subscriptions().items():
            bus.subscribe(key, lambda k, b, s=source: self.q.put(Received(s, b)))
        bus.announce()
        self._emit(self.node.start())

    def run(self) -> int:
        """Feed events to the node until a stop message or a signal; then flush its summary."""
        while not (self.stop.is_set() or self.node.phase is RobotPhase.STOPPED):
            try:
                event = self.q.get(timeout=POLL_S)
            except queue.Empty:
                continue
            self._emit(self.node.handle(event, time.monotonic()))
        self._emit(self.node.handle(Shutdown(), time.monotonic()))
        return 0

    def _emit(self, out: list[Out]) -> None:
        for key, payload in out:
            self.bus.put(key, payload)
        for level, text in self.node.take_log():
            log.log(level, text)


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--id", type=int, required=True, help="robot id (1-based, as in the scenario)")
    p.add_argument("--realtime", action="store_true",
                   help="follow the world's wall-clock ticks instead of lock-step")
    p.add_argument("--rejoin", action="store_true",
                   help="a restarted controller: ask the world to rejoin the running fleet "
                        "(docs/semantics.md 3b) and start with an empty memory")
    add_scenario_args(p)
    add_connection_args(p)


def run(args: argparse.Namespace) -> int:
    die_with_parent()
    setup_logging(args.log_level, f"robot-{args.id}")
    sc = scenario_from_args(args)
    if args.id not in sc.roster:
        raise UserError("--id", f"{args.id} is not a robot of {sc.name} (robots {list(sc.roster)})")
    spec = next(r for r in sc.robots if r.robot_id == args.id)
    cfg = robot_configs(sc, args.shield, args.completeness)[args.id]
    cfg.controller  # build the D table before going live
    stop = StopFlag().install()
    bus = open_bus(args, f"robot-{args.id}")
    try:
        return RobotProcess(bus, cfg, (spec.start, spec.heading), args.seed, args.realtime, stop,
                            getattr(args, "keyring", NO_AUTH), args.rejoin).run()
    finally:
        bus.close()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m robot_agent", description=__doc__.split("\n\n")[0])
    add_args(p)
    return p


def main(argv: list[str] | None = None) -> int:
    return run_component(lambda: run(build_parser().parse_args(argv)))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
