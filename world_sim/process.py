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

Every decision above is made by the sans-IO :class:`world_sim.node.WorldNode`; this module is
only its Zenoh driver (subscriptions and liveliness in, puts out, the clock, the log, stdout).
"""
from __future__ import annotations

import argparse
import json
import logging
import queue
import sys
import time

from fleet.mission.options import add_scenario_args, scenario_from_args
from fleet.mission.results import default_max_ticks, exit_status, print_summary
from fleet.mission.scenario import Scenario
from fleet.wire.bus import (Bus, StopFlag, add_connection_args, die_with_parent, open_bus,
                             run_component, setup_logging)
from fleet.wire.auth import NO_AUTH, Keyring
from fleet.wire.errors import UserError
from robot_agent.memory import REACH
from world_sim.model import World, make_world
from world_sim.node import (COMMAND_TIMEOUT_S, GONE_GRACE_S, Alive, LogLine, Out, Received, RunAborted,
                            Shutdown, Wake, WorldClock, WorldNode, WorldPhase)

__all__ = ["RunAborted", "WorldProcess", "add_args", "build_parser", "main", "run"]

log = logging.getLogger("world")
POLL_S = 0.2  # how often a waiting loop looks at the stop flag
MIN_RECORD_LAG = 2  # Flushed(t) comes once Tick(t + 1) is out: tick k can wait for k - 2 at most
WAKE = Wake()


class WorldProcess:
    """The Zenoh driver of one :class:`world_sim.node.WorldNode`; :meth:`run` returns the summary.

    Subscriptions and liveliness changes enqueue events; the main thread hands each to the node
    with the monotonic clock (or a ``Wake`` when the node's next deadline passes, or a
    ``Shutdown`` once a signal set the stop flag), puts what it returns and writes its log lines.
    """

    def __init__(self, bus: Bus, sc: Scenario, shield: str, world: World, kind: str, seed: int,
                 realtime: bool, tick_s: float, max_ticks: int, wait_for: tuple[str, ...],
                 stop: StopFlag, ready_timeout: float, stall_timeout: float,
                 completeness: str = REACH, keyring: Keyring = NO_AUTH,
                 halting: dict | None = None) -> None:
        """``halting``: the :class:`WorldClock` fields of docs/reliability.md (command timeout,
        H, the relay's comeback, the wait for rejoins)."""
        self.bus, self.stop = bus, stop
        clock = WorldClock(realtime, tick_s, max_ticks, ready_timeout, stall_timeout, **(halting or {}))
        self.node = WorldNode(sc, shield, world, kind, seed, clock, wait_for, completeness, keyring=keyring)
        self.q: queue.SimpleQueue = queue.SimpleQueue()
        for key in self.node.publications():
            bus.publisher(key)
        put = self.q.put
        for key, source in self.node.subscriptions().items():
            bus.subscribe(key, lambda k, b, s=source: put(Received(s, b, k)))
        bus.watch_alive(lambda name, up: put(Alive(name, up)))
        bus.announce()

    def run(self) -> dict:
        """Feed events to the node until it finishes the run; then its summary is out."""
        node = self.node
        event = WAKE  # the first event starts the node's clock
        while True:
            out = node.handle(event, time.monotonic())
            if node.phase is WorldPhase.FINISHED:
                self._emit_last(out)
                return node.summary
            self._emit(out)
            event = self._next_event()

    def _next_event(self) -> Received | Alive | Wake | Shutdown:
        """The next queued event, a Wake when the node's deadline (or the poll) passes first,
        or Shutdown once the stop flag is set."""
        if self.stop.is_set():
            return Shutdown()
        timeout = POLL_S
        due = self.node.next_deadline()
        if due is not None:
            timeout = max(0.0, min(POLL_S, due - time.monotonic()))
        try:
            return self.q.get(timeout=timeout)
        except queue.Empty:
            return WAKE

    def _emit(self, out: list[Out]) -> None:
        for key, payload in out:
            self.bus.put(key, payload)
        _write(self.node.take_log())

    def _emit_last(self, out: list[Out]) -> None:
        """The run's last messages (with ``Summary`` and ``Control(stop)``): the router may be
        gone by now, and the summary still goes to stdout."""
        _write(self.node.take_log())
        try:
            for key, payload in out:
                self.bus.put(key, payload)
        except Exception as exc:
            log.error("world: cannot publish the summary: %s", exc)


def _write(lines: list[LogLine]) -> None:
    for level, text in lines:
        log.log(level, text)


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
    h = p.add_argument_group("faults (docs/reliability.md)")
    h.add_argument("--command-timeout", type=float, default=COMMAND_TIMEOUT_S, metavar="S",
                   help="lock-step: a tick goes on without the commands not in after this long "
                        f"(default {COMMAND_TIMEOUT_S:g} s; 0: wait for every command)")
    h.add_argument("--halt-after", type=int, default=3, metavar="H",
                   help="halt a robot whose commands missed H ticks in a row (default 3)")
    h.add_argument("--comeback-s", type=float, default=GONE_GRACE_S, metavar="S",
                   help="how long a vanished relay may take to come back before the run aborts "
                        f"(default {GONE_GRACE_S:g} s; fleet run --restart raises it)")
    h.add_argument("--rejoin-wait", type=float, default=0.0, metavar="S",
                   help="when only halted robots are not home, how long to wait for them to "
                        "rejoin before the run ends (default 0)")
    h.add_argument("--record-lag", type=int, default=None, metavar="L",
                   help="lock-step with --wait-for recorder: do not start tick k while the recorder's "
                        f"acknowledged tick is below k - L (L >= {MIN_RECORD_LAG}; default: do not wait)")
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
                                args.ready_timeout, args.stall_timeout, args.completeness,
                                keyring=getattr(args, "keyring", NO_AUTH), halting=halting_of(args))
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


def halting_of(args: argparse.Namespace) -> dict:
    """The halting options as :class:`WorldClock` fields (UserError naming a bad one)."""
    for opt, v in (("--command-timeout", args.command_timeout), ("--comeback-s", args.comeback_s),
                   ("--rejoin-wait", args.rejoin_wait)):
        if not (v >= 0 and v != float("inf")):
            raise UserError(opt, f"must be a finite number >= 0, got {v}")
    if args.halt_after < 1:
        raise UserError("--halt-after", f"must be at least 1, got {args.halt_after}")
    check_record_lag(args.record_lag)
    return {"command_timeout": args.command_timeout or None, "halt_after": args.halt_after,
            "comeback_s": args.comeback_s, "rejoin_wait": args.rejoin_wait, "record_lag": args.record_lag}


def check_record_lag(lag: int | None) -> None:
    """``--record-lag``: the recorder acknowledges tick t when ``Tick(t + 1)`` reaches it, so tick
    k can wait for tick k - 2 at the latest (a smaller lag would wait for a Tick not yet sent)."""
    if lag is not None and lag < MIN_RECORD_LAG:
        raise UserError("--record-lag", f"must be at least {MIN_RECORD_LAG}, got {lag}")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m world_sim", description=__doc__.split("\n\n")[0])
    add_args(p)
    return p


def main(argv: list[str] | None = None) -> int:
    return run_component(lambda: run(build_parser().parse_args(argv)))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
