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
"""
from __future__ import annotations

import argparse
import heapq
import logging
import queue
import sys
import time
from collections.abc import Iterable

from fleet.wire import keys, protocol
from fleet.wire.bus import (Bus, StopFlag, add_connection_args, die_with_parent, open_bus,
                             run_component, setup_logging)
from fleet.wire.errors import UserError
from fleet.mission.options import add_scenario_args, network_from_args, scenario_from_args
from netem.loss import LossNetwork
from robot_agent.memory import REACH
from netem.settings import NetemSettings, SettingsError
from robot_agent.packet import PacketError, decode_packet

log = logging.getLogger("relay")
POLL_S = 0.2


class Relay:
    """The relay's event loop; Zenoh callbacks only enqueue, the main thread decides."""

    def __init__(self, bus: Bus, roster: Iterable[int], net: LossNetwork, realtime: bool,
                 stop: StopFlag) -> None:
        self.bus, self.net, self.realtime, self.stop = bus, net, realtime, stop
        self.roster = tuple(roster)
        self.settings = NetemSettings(net, self.roster)
        self.q: queue.SimpleQueue = queue.SimpleQueue()
        self.got: dict[int, dict[int, bytes | None]] = {}
        self.rows: dict[int, list[tuple[int, int, int, str, int]]] = {}
        self.late: dict[int, dict[int, list[bytes]]] = {}  # lock-step: arrival tick -> receiver -> copies
        self.expect: dict[int, int] = {i: 0 for i in self.roster}  # next tick per sender
        self.tick = 0                 # lock-step: next tick to deliver; realtime: world's tick
        self.first = True
        self.timers: list[tuple[float, int, int, int, tuple[bytes, ...]]] = []
        self.seq = 0
        self.stopped = False
        self.forwarded = self.dropped = 0
        self.k_delivered = {j: keys.robot_key(keys.DELIVERED, j) for j in self.roster}
        for k in (*self.k_delivered.values(), keys.DELIVERY, keys.NETEM_STATE):
            bus.publisher(k)
        put = self.q.put
        n = len("robot/")
        bus.subscribe(keys.PACKET, lambda k, b: put(("packet", k[n:k.index("/", n)], b)))
        bus.subscribe(keys.WITHHELD, lambda k, b: put(("withheld", k[n:k.index("/", n)], b)))
        bus.subscribe(keys.NETEM_SET, lambda k, b: put(("set", "", b)))
        bus.subscribe(keys.CONTROL, lambda k, b: put(("control", "", b)))
        if realtime:
            bus.subscribe(keys.TICK, lambda k, b: put(("tick", "", b)))
        bus.queryable(keys.NETEM_SET, self._on_set_query)
        bus.queryable(keys.NETEM_STATE, self._on_state_query)
        bus.announce()

    # -- netem control (Zenoh threads) -----------------------------------------------------
    def _stage(self, data: bytes) -> dict:
        msg = protocol.decode(data)
        if not isinstance(msg, protocol.NetemSet):
            raise SettingsError(f"expected a NetemSet message, got {type(msg).__name__}")
        staged = self.settings.apply(msg)
        log.warning("netem change staged (applies at the next tick boundary): %s", staged)
        return staged

    def _on_set_query(self, query) -> None:
        try:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            staged = self._stage(payload)
            query.reply(query.key_expr, protocol.encode(protocol.NetemState(self.tick, staged)))
        except (SettingsError, protocol.MessageError) as exc:
            query.reply_err(str(exc).encode())

    def _on_state_query(self, query) -> None:
        query.reply(query.key_expr, protocol.encode(protocol.NetemState(self.tick, self.net.describe())))

    # -- the loop ----------------------------------------------------------------------------
    def run(self) -> int:
        while not (self.stop.is_set() or self.stopped):
            timeout = POLL_S
            if self.timers:
                timeout = max(0.0, min(POLL_S, self.timers[0][0] - time.monotonic()))
            try:
                kind, who, data = self.q.get(timeout=timeout)
            except queue.Empty:
                kind = ""
            if kind:
                self._on(kind, who, data)
            self._fire_timers()
        log.info("relay: stopped at tick %d (%d copies forwarded, %d packets dropped)", self.tick,
                 self.forwarded, self.dropped)
        return 0

    def _on(self, kind: str, who: str, data: bytes) -> None:
        if kind == "set":
            try:
                self._stage(data)
            except (SettingsError, protocol.MessageError) as exc:
                log.warning("relay: rejected netem change: %s", exc)
            return
        if kind in ("control", "tick"):
            try:
                msg = protocol.decode(data)
            except protocol.MessageError as exc:
                log.warning("relay: undecodable %s: %s", kind, exc)
                return
            if isinstance(msg, protocol.Control) and msg.command == "stop":
                self.stopped = True
            elif isinstance(msg, protocol.Tick):
                self._realtime_boundary(msg.tick)
            return
        try:
            sender = int(who)
        except ValueError:
            log.warning("relay: %s from a non-numeric robot key %r", kind, who)
            return
        if sender not in self.expect:
            log.warning("relay: %s from unknown robot %d dropped", kind, sender)
            return
        tick = self._tick_of(kind, sender, data)
        if tick is None:
            return
        payload = data if kind == "packet" else None
        if self.realtime:
            self._realtime_packet(sender, tick, payload)
        else:
            self._lockstep_packet(sender, tick, payload)

    def _tick_of(self, kind: str, sender: int, data: bytes) -> int | None:
        """The tick a packet/withheld notice belongs to (a malformed packet: its sender's next)."""
        try:
            if kind == "packet":
                tick = decode_packet(data).tick
            else:
                msg = protocol.decode(data)
                if not isinstance(msg, protocol.Withheld):
                    raise protocol.MessageError(type(msg).__name__)
                tick = msg.tick
        except (PacketError, protocol.MessageError) as exc:
            tick = self.expect[sender]
            log.warning("relay: malformed %s from robot %d (forwarded as tick %d): %s", kind,
                        sender, tick, exc)
        self.expect[sender] = max(self.expect[sender], tick + 1)
        return tick

    def _boundary(self, tick: int) -> None:
        """A tick boundary: install staged settings; publish them when changed (and at first)."""
        if self.settings.install(self.net) or self.first:
            self.first = False
            self.bus.put(keys.NETEM_STATE, protocol.encode(protocol.NetemState(tick, self.net.describe())))
            log.info("relay: tick %d: loss settings %s", tick, self.net.describe())

    # -- lock-step ---------------------------------------------------------------------------
    def _lockstep_packet(self, sender: int, tick: int, payload: bytes | None) -> None:
        if tick < self.tick:
            log.warning("relay: robot %d sent a packet for past tick %d (now %d): dropped", sender,
                        tick, self.tick)
            return
        got = self.got.setdefault(tick, {})
        if sender in got:
            log.warning("relay: robot %d sent tick %d twice: second copy dropped", sender, tick)
            return
        got[sender] = payload
        while len(self.got.get(self.tick, ())) == len(self.roster):
            self._deliver_tick(self.tick, self.got.pop(self.tick))
            self.tick += 1

    def _deliver_tick(self, k: int, got: dict[int, bytes | None]) -> None:
        self._boundary(k)
        out: dict[int, list[bytes]] = {j: [] for j in self.roster}
        rows = []
        decide = self.net.decide
        late = self.late
        due = late.pop(k + 1, {})  # earlier ticks' late copies arrive first, as in fleet sim
        for j, pk in due.items():
            out[j].extend(pk)
        for i in self.roster:
            b = got[i]
            for j in self.roster:
                if j == i:
                    continue
                d = decide(i, j)
                if b is None:
                    rows.append((i, j, 0, "withheld", 0))
                    continue
                rows.append((i, j, d.copies, d.reason, d.late))
                if not d.copies:
                    self.dropped += 1
                elif d.late:
                    late.setdefault(k + 1 + d.late, {}).setdefault(j, []).extend([b] * d.copies)
                else:
                    out[j].extend([b] * d.copies)
        for pk in out.values():
            self.forwarded += len(pk)
        for j, pk in out.items():
            self.bus.put(self.k_delivered[j], protocol.encode(protocol.Inbox(k, j, tuple(pk), True)))
        self.bus.put(keys.DELIVERY, protocol.encode(protocol.Delivery(k, tuple(rows))))

    # -- realtime ----------------------------------------------------------------------------
    def _realtime_boundary(self, tick: int) -> None:
        for t in sorted(t for t in self.rows if t < tick):
            rows = self.rows.pop(t)
            seen = {r[0] for r in rows}
            rows += [(i, j, 0, "missing", 0) for i in self.roster if i not in seen
                     for j in self.roster if j != i]
            self.dropped += sum(1 for r in rows if r[2] == 0 and r[3] != "withheld")
            self.bus.put(keys.DELIVERY, protocol.encode(protocol.Delivery(t, tuple(rows))))
        self.tick = max(self.tick, tick)
        self.rows.setdefault(tick, [])
        self._boundary(tick)

    def _realtime_packet(self, sender: int, tick: int, payload: bytes | None) -> None:
        if tick < self.tick:
            log.info("relay: robot %d's packet of tick %d came after the deadline (tick %d): lost",
                     sender, tick, self.tick)
            return
        rows = self.rows.setdefault(tick, [])
        now = time.monotonic()
        for j in self.roster:
            if j == sender:
                continue
            d = self.net.decide(sender, j)
            if payload is None:
                rows.append((sender, j, 0, "withheld", 0))
                continue
            rows.append((sender, j, d.copies, d.reason, d.late))
            if d.copies:
                self.seq += 1
                heapq.heappush(self.timers, (now + d.delay_s, self.seq, j, tick, (payload,) * d.copies))

    def _fire_timers(self) -> None:
        now = time.monotonic()
        while self.timers and self.timers[0][0] <= now:
            _, _, j, tick, pk = heapq.heappop(self.timers)
            self.forwarded += len(pk)
            self.bus.put(self.k_delivered[j], protocol.encode(protocol.Inbox(tick, j, pk, False)))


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
        return Relay(bus, sc.roster, net, args.realtime, stop).run()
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
