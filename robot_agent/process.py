"""The robot process: one robot's five-step loop (DESIGN.md section 3) over Zenoh.

``python -m robot_agent --id I --connect ENDPOINT --prefix P [--scenario NAME_OR_FILE ...]``
(also ``fleet robot``).  Every process loads the same scenario deterministically from the same
options, so it knows the roster, the map and its own start and target without a handshake.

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
import hashlib
import logging
import queue
import sys
import time
from collections import Counter
from dataclasses import replace

from fleet.wire import keys, protocol
from fleet.wire.bus import (Bus, StopFlag, add_connection_args, die_with_parent, open_bus,
                             run_component, setup_logging)
from fleet.wire.errors import UserError
from fleet.mission.options import add_scenario_args, scenario_from_args
from fleet.wire.records import decision_message
from fleet.mission.configs import robot_configs
from robot_agent.abstraction import State
from robot_agent.memory import NO_NEWS, TickNews
from robot_agent.packet import Packet, PacketError, decode_packet, encode_packet
from robot_agent.rng import tick_rng
from robot_agent.step import ALPHA, RobotConfig, RobotState, StepResult, step

log = logging.getLogger("robot")
POLL_S = 0.2  # how often a waiting loop looks at the stop flag
REJECT_LOG_S = 1.0  # at most one summary line of rejected packets per this many seconds


def state_digest(state: RobotState, pending: list[bytes], k: int | None = None) -> int:
    """A stable 63-bit digest of the state and the pending packets at the start of tick ``k``.

    Absolute ticks are removed as ``fleet sim``'s joint key removes them: the state's counters
    are zeroed and every packet's tick (in the reach memory and pending) becomes its age
    ``k - tick``, so a repeated digest means a repeated state.
    """
    k = state.tick if k is None else k

    def canon(p: Packet) -> Packet:
        return replace(p, tick=k - p.tick, seq=0)

    pk: list[object] = []
    for b in pending:
        try:
            pk.append(canon(decode_packet(b)))
        except PacketError:
            pk.append(b)
    st = replace(state, tick=0, seq=0, memory=tuple((j, canon(p)) for j, p in state.memory))
    text = repr((st, tuple(pk)))
    return int.from_bytes(hashlib.blake2b(text.encode(), digest_size=8).digest(), "big") >> 1


def decode_items(raw: list[bytes]) -> tuple[list[Packet | bytes], list[Packet]]:
    """(what step() receives: each packet decoded, undecodable bytes kept in place for the core
    to reject, the decoded packets alone for the Decision record)."""
    items: list[Packet | bytes] = []
    packets: list[Packet] = []
    for b in raw:
        try:
            p = decode_packet(b)
        except PacketError:
            items.append(b)
            continue
        items.append(p)
        packets.append(p)
    return items, packets


def tick_news(msg: protocol.Tick) -> TickNews:
    """``Tick(k)``'s halted and rejoined robots as the core's :class:`TickNews` (section 3b)."""
    return TickNews(tuple((int(r), int(kh)) for r, kh in msg.halted),
                    tuple((int(r), int(kr), (int(x), int(y))) for r, kr, x, y in msg.rejoined))


class RobotProcess:
    """The event loop of one robot: subscriptions feed one queue; the main thread steps."""

    def __init__(self, bus: Bus, cfg: RobotConfig, start: State, seed: int, realtime: bool,
                 stop: StopFlag) -> None:
        self.bus, self.cfg, self.seed, self.realtime, self.stop = bus, cfg, seed, realtime, stop
        self.me = cfg.robot_id
        self.state = RobotState.initial(*start)
        self.q: queue.SimpleQueue = queue.SimpleQueue()
        self.sensed: dict[int, State] = {}
        self.finals: set[int] = set()
        self.pending: list[bytes] = []
        self.news: dict[int, TickNews] = {}
        self.latest_tick = -1
        self.next_tick = 0
        self.awaiting: tuple[int, StepResult] | None = None
        self.rejected = 0
        self.reject_reasons: Counter[str] = Counter()  # since the last summary line
        self.reject_logged = -float("inf")
        self.withheld = 0
        self.stopped = False
        me = self.me
        self.k_decision = keys.robot_key(keys.DECISION, me)
        self.k_cmd = keys.robot_key(keys.COMMAND, me)
        self.k_packet = keys.robot_key(keys.PACKET, me)
        self.k_withheld = keys.robot_key(keys.WITHHELD, me)
        self.k_digest = keys.robot_key(keys.DIGEST, me)
        for k in (self.k_decision, self.k_cmd, self.k_packet, self.k_withheld):
            bus.publisher(k)
        if cfg.shield == ALPHA:
            bus.publisher(self.k_digest)
        put = self.q.put
        bus.subscribe(keys.POSES, lambda k, b: put(("poses", b)))
        bus.subscribe(keys.robot_key(keys.DELIVERED, me), lambda k, b: put(("inbox", b)))
        bus.subscribe(keys.CONTROL, lambda k, b: put(("control", b)))
        bus.subscribe(keys.TICK, lambda k, b: put(("tick", b)))
        bus.announce()

    # -- events -------------------------------------------------------------------------
    def _on(self, kind: str, data: bytes) -> None:
        try:
            msg = protocol.decode(data)
        except protocol.MessageError as exc:
            log.warning("robot %d: undecodable %s message: %s", self.me, kind, exc)
            return
        if kind == "poses" and isinstance(msg, protocol.Poses):
            for row in msg.poses:
                if row[0] == self.me:
                    self.sensed[msg.tick] = ((row[4], row[5]), row[6])
                    break
            else:
                log.error("robot %d: no pose for me in Poses(%d)", self.me, msg.tick)
        elif kind == "inbox" and isinstance(msg, protocol.Inbox):
            self.pending.extend(msg.packets)
            if msg.final:
                self.finals.add(msg.tick)
                if self.cfg.shield == ALPHA and not self.realtime:
                    d = state_digest(self.state, self.pending, msg.tick + 1)
                    self.bus.put(self.k_digest, protocol.encode(protocol.Digest(msg.tick + 1, self.me, d)))
        elif kind == "tick" and isinstance(msg, protocol.Tick):
            self.latest_tick = max(self.latest_tick, msg.tick)
            if msg.halted or msg.rejoined:
                self.news[msg.tick] = tick_news(msg)
        elif kind == "control" and isinstance(msg, protocol.Control):
            if msg.command == "stop":
                self.stopped = True

    # -- the loop -------------------------------------------------------------------------
    def run(self) -> int:
        while not (self.stop.is_set() or self.stopped):
            try:
                kind, data = self.q.get(timeout=POLL_S)
            except queue.Empty:
                continue
            self._on(kind, data)
            self._advance()
        self._log_rejections(force=True)
        log.info("robot %d: stopped at tick %d (%d packets rejected, %d withheld)", self.me,
                 self.next_tick, self.rejected, self.withheld)
        return 0

    def _advance(self) -> None:
        if self.awaiting is not None:
            k, res = self.awaiting
            end = self.sensed.get(k + 1)
            if end is None:
                return
            self._announce(k, res, end)
        k = self.next_tick
        if self.latest_tick < k:
            return  # the world has not started tick k
        if self.realtime:
            k = self.latest_tick  # a robot that fell behind joins the current tick
            sensed = self.sensed.get(k) or self.sensed.get(max(self.sensed, default=-1))
            if sensed is None:
                return
        else:
            sensed = self.sensed.get(k)
            if sensed is None or (k > 0 and k - 1 not in self.finals):
                return
        self._step(k, sensed)

    def _step(self, k: int, sensed: State) -> None:
        cfg = self.cfg
        items, packets = decode_items(self.pending)
        self.pending = []
        self.finals.discard(k - 1)
        # skipped ticks (realtime): no packet of tick k-1 went out, so nothing is announced for k
        st = self.state if self.state.tick == k else replace(self.state, tick=k, announced=None)
        news = self.news.pop(k, NO_NEWS)
        res = step(cfg, st, items, sensed, tick_rng(self.seed, self.me, k), news)
        if res.rejected:
            self.rejected += len(res.rejected)
            self.reject_reasons.update(why.split(":", 1)[0] for _, why in res.rejected)
            self._log_rejections()
        self.bus.put(self.k_decision, protocol.encode(decision_message(k, self.me, sensed, res, packets)))
        self.bus.put(self.k_cmd, protocol.encode(protocol.Command(k, self.me, int(res.applied))))
        self.awaiting = (k, res)
        for t in [t for t in self.sensed if t < k]:
            del self.sensed[t]
        for t in [t for t in self.news if t < k]:
            del self.news[t]

    def _log_rejections(self, force: bool = False) -> None:
        """One summary line of the packets rejected since the last one, at most once a second."""
        if not self.reject_reasons:
            return
        now = time.monotonic()
        if not force and now - self.reject_logged < REJECT_LOG_S:
            return
        self.reject_logged = now
        what = ", ".join(f"{why} {n}" for why, n in sorted(self.reject_reasons.items()))
        log.info("robot %d: %d packets rejected (%s); %d in all", self.me,
                 sum(self.reject_reasons.values()), what, self.rejected)
        self.reject_reasons.clear()

    def _announce(self, k: int, res: StepResult, end: State) -> None:
        """Step 5: broadcast the packet only when the world carried out the predicted motion."""
        if end == res.state.state:
            self.bus.put(self.k_packet, encode_packet(res.packet))
        else:
            self.withheld += 1
            why = f"world reports {end}, expected {res.state.state}"
            log.info("robot %d tick %d: packet withheld: %s", self.me, k, why)
            self.bus.put(self.k_withheld, protocol.encode(protocol.Withheld(k, self.me, why)))
        self.state = res.state
        self.awaiting = None
        self.next_tick = k + 1


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--id", type=int, required=True, help="robot id (1-based, as in the scenario)")
    p.add_argument("--realtime", action="store_true",
                   help="follow the world's wall-clock ticks instead of lock-step")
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
        return RobotProcess(bus, cfg, (spec.start, spec.heading), args.seed, args.realtime, stop).run()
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
