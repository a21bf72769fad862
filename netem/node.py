"""The relay node's sans-IO core: every decision of the drop-injecting relay, no I/O, no clock.

What: :class:`RelayNode` turns the robots' packets and withheld notices, the world's ``Tick``
(realtime), ``NetemSet`` changes and ``Control`` into the relay's messages (``Inbox`` per
receiver, ``Delivery``, ``NetemState``): ``handle(event, now) -> list[Out]``.  Lock-step, a tick
is delivered when every robot's packet of it is in, late copies (``reach``) queued for the inbox
of their arrival tick; realtime, each surviving copy is due ``delay_s`` after ``now``, and the
driver wakes the node at :meth:`RelayNode.next_deadline`.  Loss settings staged by a change are
installed at the next tick boundary, where ``NetemState`` is published; so is the world's
``TickPeriod`` (realtime ``run/tick_s``): from its tick on it is the late-packet deadline.  The queryables' answers
are the pure :func:`set_reply` and :func:`state_reply`.  Log lines are data
(:meth:`RelayNode.take_log`).

Why: as h11 does for HTTP, the decisions are tested in memory with plain events (the same seeds
give the same messages as ``fleet sim``), and the Zenoh driver (:mod:`netem.relay`) only moves
bytes.
"""
from __future__ import annotations

import enum
import heapq
from collections.abc import Iterable
from dataclasses import dataclass

from fleet.wire import keys, protocol
from fleet.wire.auth import NO_AUTH, Guard, Keyring, owners, robot_name
from fleet.wire.sansio import INFO, WARNING, LogLine, Out, Received, Rejections, Shutdown, Wake
from netem.loss import LossNetwork, Row, fan_out, merge_arrivals
from netem.settings import NetemSettings, SettingsError
from robot_agent.packet import PacketError


class Source(enum.Enum):
    """Which subscription a received message came from."""

    PACKET = "packet"
    WITHHELD = "withheld"
    NETEM_SET = "set"
    CONTROL = "control"
    TICK = "tick"
    MISSED = "missed"
    TICK_PERIOD = "tick period"  # the world's TickPeriod: the late-packet deadline from a tick on


class RelayPhase(enum.Enum):
    """Where the relay is."""

    BEFORE_FIRST_TICK = "before the first tick"  # the first boundary publishes the settings
    COLLECTING = "collecting"    # lock-step: gathering tick ``tick``'s packet of every robot
    FORWARDING = "forwarding"    # realtime: in the world's tick ``tick``, copies go as they are due
    STOPPED = "stopped"          # a stop message came: nothing more is decided


@dataclass(frozen=True)
class Reply:
    """A queryable's answer: ``ok`` -> reply with ``payload``, else reply_err with it."""

    ok: bool
    payload: bytes
    log: LogLine | None = None


def stage(settings: NetemSettings, data: bytes) -> dict:
    """Stage the ``NetemSet`` in ``data``; returns the staged settings (raises on a bad one)."""
    msg = protocol.decode(data)
    if not isinstance(msg, protocol.NetemSet):
        raise SettingsError(f"expected a NetemSet message, got {type(msg).__name__}")
    return settings.apply(msg)


def set_reply(settings: NetemSettings, tick: int, data: bytes) -> Reply:
    """The answer to a ``netem/set`` query: the staged settings, or the error that names the field."""
    try:
        staged = stage(settings, data)
    except (SettingsError, protocol.MessageError) as exc:
        return Reply(False, str(exc).encode())
    line = LogLine(WARNING, f"netem change staged (applies at the next tick boundary): {staged}")
    return Reply(True, protocol.encode(protocol.NetemState(tick, staged)), line)


def state_reply(net: LossNetwork, tick: int) -> bytes:
    """The answer to a ``netem/state`` query: the settings in force."""
    return protocol.encode(protocol.NetemState(tick, net.describe()))


class RelayNode:
    """The relay's decisions: each packet's fate per directed link, and when to deliver it."""

    def __init__(self, roster: Iterable[int], net: LossNetwork, realtime: bool,
                 keyring: Keyring = NO_AUTH, seq0: int = 0,
                 decoding: protocol.Decoding = protocol.PLAIN) -> None:
        """``decoding``: how bytes become messages (the in-memory fleet shares one memo)."""
        self.net, self.realtime = net, realtime
        self._decode, self._decode_packet = decoding
        self.roster = tuple(roster)
        # sealed messages out, every message checked in (fleet.wire.auth); a robot's sealed packet
        # is forwarded as it came, so the robots check it end to end
        self.guard = Guard(keyring, seq0, keys.RELAY_REJECTED, clocked=True)  # may restart mid-run
        self._sealed = b""  # the received message as it came (what a packet is forwarded as)
        self.settings = NetemSettings(net, self.roster)
        self.phase = RelayPhase.BEFORE_FIRST_TICK
        self.got: dict[int, dict[int, bytes | None]] = {}  # lock-step: tick -> sender -> packet
        self.rows: dict[int, list[Row]] = {}                # realtime: tick -> Delivery rows so far
        self.late: dict[int, dict[int, list[bytes]]] = {}  # lock-step: arrival tick -> receiver -> copies
        self.expect: dict[int, int] = {i: 0 for i in self.roster}  # next tick per sender
        self.tick = 0                 # lock-step: next tick to deliver; realtime: world's tick
        self.last_delivered: tuple[int, tuple[Out, ...]] | None = None  # re-sent when the world lost it
        self.timers: list[tuple[float, int, int, int, tuple[bytes, ...]]] = []  # realtime, a heap
        self.seq = 0
        self.forwarded = self.dropped = 0
        self.k_delivered = {j: keys.robot_key(keys.DELIVERED, j) for j in self.roster}
        self._log: list[LogLine] = []
        self.bad = Rejections("relay", self._say)  # messages dropped or malformed, per reason
        self.halted_at: dict[int, frozenset[int]] = {}   # tick -> robots its Tick lists halted
        self.excused: dict[int, dict[int, str]] = {}     # lock-step: tick -> robot -> row reason
        self.synced = False                               # a Tick came (a restart starts there)
        self.period: protocol.TickPeriod | None = None    # the world's newest, until its tick begins

    # -- what the driver wires up -----------------------------------------------------------
    def subscriptions(self) -> dict[str, Source]:
        """The keys to subscribe to, each with the source its messages are tagged with."""
        subs = {keys.PACKET: Source.PACKET, keys.WITHHELD: Source.WITHHELD,
                keys.NETEM_SET: Source.NETEM_SET, keys.CONTROL: Source.CONTROL,
                keys.TICK: Source.TICK,  # halted robots (3b); lock-step: a restart's resync
                keys.TICK_PERIOD: Source.TICK_PERIOD}
        if not self.realtime:
            subs[keys.MISSED] = Source.MISSED
        return subs

    def publications(self) -> list[str]:
        """The keys this node may put on (declared up front by the driver)."""
        extra = [keys.RELAY_REJECTED] if self.guard.enabled else []
        return [*self.k_delivered.values(), keys.DELIVERY, keys.NETEM_STATE, *extra]

    def take_log(self) -> list[LogLine]:
        """The log lines decided since the last call (the driver writes them)."""
        lines, self._log = self._log, []
        return lines

    def next_deadline(self) -> float | None:
        """The monotonic time the next realtime copy is due (None: nothing is waiting)."""
        return self.timers[0][0] if self.timers else None

    def answer_set(self, data: bytes) -> Reply:
        """A ``netem/set`` query (any thread: the settings lock, the tick is only read; the
        driver serialises it with :meth:`handle`, which shares the guard).  Only an authentic
        ``NetemSet`` of the supervisor or the CLI is staged; the reply is sealed."""
        g = self.guard
        opened = g.open(keys.NETEM_SET, data)
        if opened is None:
            return Reply(False, b"netem/set: not authenticated for this run (rejected and counted)")
        r = set_reply(self.settings, self.tick, opened)
        return Reply(r.ok, g.seal([Out(keys.NETEM_STATE, r.payload)], self.tick)[0].payload, r.log) if r.ok else r

    def answer_state(self) -> bytes:
        """A ``netem/state`` query (sealed)."""
        return self.guard.seal([Out(keys.NETEM_STATE, state_reply(self.net, self.tick))], self.tick)[0].payload

    # -- events -------------------------------------------------------------------------------
    def handle(self, event: Received | Wake | Shutdown, now: float) -> list[Out]:
        """Take one event at monotonic time ``now``; return the messages to put, in order.

        A received message first passes the guard (authentic, from its key's owner, fresh, and a
        packet naming the robot of its key), so a forged copy never takes an authentic one's slot;
        a dropped one is only counted.  What goes out is sealed, with the tally when it changed.
        """
        g = self.guard
        if isinstance(event, Received):
            self._sealed = event.payload
            if g.enabled:
                event = self._open(event)
                if event is None:
                    return g.seal(g.report(self.tick), self.tick)
        out = self._handle(event, now)
        if not g.enabled:
            return out
        last = isinstance(event, Shutdown)  # the whole tally as it stops: nothing counted goes unreported
        return g.seal(out + (g.final_report(self.tick) if last else g.report(self.tick)), self.tick)

    def _open(self, ev: Received) -> Received | None:
        """The event with its authenticated payload, or None (counted by the gate)."""
        key = ev.key or next(k for k, src in self.subscriptions().items() if src is ev.source)
        payload = self.guard.open(key, ev.payload)
        if payload is None:
            return None
        if ev.source is Source.PACKET:
            try:
                named = self._decode_packet(payload).sender
            except PacketError:
                named = None  # authentic but malformed: handled as before
            if named is not None and robot_name(named) not in owners(key):
                self.guard.gate.count("wrong-sender")
                return None
        return Received(ev.source, payload, key)

    def _handle(self, event: Received | Wake | Shutdown, now: float) -> list[Out]:
        if isinstance(event, Shutdown):
            self.phase = RelayPhase.STOPPED
            self.bad.flush(now, force=True)
            self._say(INFO, f"relay: stopped at tick {self.tick} ({self.forwarded} copies forwarded, "
                            f"{self.dropped} packets dropped)")
            return []
        if self.phase is RelayPhase.STOPPED:
            return []
        out = self._on(event, now) if isinstance(event, Received) else []
        self.bad.flush(now)
        return out + self._fire_timers(now)

    def _say(self, level: int, text: str) -> None:
        self._log.append(LogLine(level, text))

    def _on(self, ev: Received, now: float) -> list[Out]:
        if ev.source is Source.NETEM_SET:
            try:
                staged = stage(self.settings, ev.payload)
                line = self.bad.limiter.line("netem change staged", WARNING, "netem change staged (applies "
                                             f"at the next tick boundary): {staged}", now)
                self._log += [line] if line else []
            except (SettingsError, protocol.MessageError) as exc:
                self.bad.reject("netem change", f"rejected netem change: {exc}", now)
            return []
        if ev.source in (Source.CONTROL, Source.TICK, Source.MISSED, Source.TICK_PERIOD):
            return self._on_clock(ev, now)
        sender = self._sender(ev, now)
        if sender is None:
            return []
        tick = self._tick_of(ev, sender, now)
        if tick > self.tick + protocol.TICK_SLACK:  # a robot sends for the tick it acts in: a packet far
            self.bad.reject("tick out of window",  # ahead is forged, and kept it grows memory
                            f"robot {sender}: tick {tick} far ahead of {self.tick}", now)
            return []
        payload = self._sealed if ev.source is Source.PACKET else None  # forwarded as it came
        if self.realtime:
            self._realtime_packet(sender, tick, payload, now)
            return []
        return self._lockstep_packet(sender, tick, payload, now)

    def _on_clock(self, ev: Received, now: float) -> list[Out]:
        """A stop message, or (realtime) the world's next tick."""
        try:
            msg = self._decode(ev.payload)
        except protocol.MessageError as exc:
            self.bad.reject(f"undecodable {ev.source.value}", f"undecodable {ev.source.value}: {exc}", now)
            return []
        if isinstance(msg, protocol.Control) and msg.command == "stop":
            self.phase = RelayPhase.STOPPED
        elif isinstance(msg, protocol.Tick) and ev.source is Source.TICK:
            self.halted_at[msg.tick] = frozenset(int(r) for r, _ in msg.halted)
            if self.realtime:
                return self._realtime_boundary(msg.tick)
            return self._lockstep_tick(msg.tick)
        elif isinstance(msg, protocol.TickPeriod) and ev.source is Source.TICK_PERIOD:
            self.period = msg
            self._install_period(self.tick)  # its tick may have begun already (another key)
        elif isinstance(msg, protocol.Missed) and ev.source is Source.MISSED and not self.realtime:
            if msg.tick >= self.tick:
                self.excused.setdefault(msg.tick, {}).update({int(r): msg.reason for r in msg.robots})
            elif msg.reason == protocol.RELAY_GONE and self.last_delivered is not None \
                    and self.last_delivered[0] == msg.tick:
                # the world never got our tick: the router died with it in flight (we did not
                # restart, so we hold it): the same inboxes and Delivery again, sealed afresh
                return list(self.last_delivered[1])
            return self._deliver_ready()
        elif not isinstance(msg, (protocol.Control, protocol.Tick, protocol.TickPeriod)):
            self.bad.reject(f"unexpected on {ev.source.value}",
                            f"unexpected {type(msg).__name__} on {ev.source.value}: dropped", now)
        return []

    def _sender(self, ev: Received, now: float) -> int | None:
        """The robot of ``robot/I/packet`` or ``robot/I/withheld``, when it is one of the fleet."""
        sender = keys.robot_of_key(ev.key)
        if sender is None:
            self.bad.reject("non-numeric robot key", f"{ev.source.value} from a non-numeric robot key "
                                                     f"{ev.key[:40]!r}", now)
            return None
        if sender not in self.expect:
            self.bad.reject("unknown robot", f"{ev.source.value} from unknown robot {sender} dropped", now)
            return None
        return sender

    def _tick_of(self, ev: Received, sender: int, now: float) -> int:
        """The tick a packet/withheld notice belongs to (a malformed packet: its sender's next)."""
        try:
            if ev.source is Source.PACKET:
                tick = self._decode_packet(ev.payload).tick
            else:
                msg = self._decode(ev.payload)
                if not isinstance(msg, protocol.Withheld):
                    raise protocol.MessageError(type(msg).__name__)
                tick = msg.tick
        except (PacketError, protocol.MessageError) as exc:
            tick = self.expect[sender]
            self.bad.reject(f"malformed {ev.source.value}", f"malformed {ev.source.value} from robot "
                                                            f"{sender} (forwarded as tick {tick}): {exc}", now)
        if tick <= self.tick + protocol.TICK_SLACK:  # a far tick is refused by the caller: it moves nothing
            self.expect[sender] = max(self.expect[sender], tick + 1)
        return tick

    def _boundary(self, tick: int) -> list[Out]:
        """A tick boundary: install staged settings; publish them when changed (and at first)."""
        first = self.phase is RelayPhase.BEFORE_FIRST_TICK
        self.phase = RelayPhase.FORWARDING if self.realtime else RelayPhase.COLLECTING
        self._install_period(tick)
        if not (self.settings.install(self.net) or first):
            return []
        self._say(INFO, f"relay: tick {tick}: loss settings {self.net.describe()}")
        return [Out(keys.NETEM_STATE, protocol.encode(protocol.NetemState(tick, self.net.describe())))]

    def _install_period(self, tick: int) -> None:
        """The world's tick period, once its tick has begun: a copy delayed longer is late."""
        p = self.period
        if p is None or p.tick > tick or self.phase is RelayPhase.BEFORE_FIRST_TICK:
            return
        self.period = None
        if self.net.deadline_s is not None and self.net.deadline_s != p.tick_s:
            self.net.deadline_s = p.tick_s
            self._say(INFO, f"relay: tick {tick}: late-packet deadline {p.tick_s:g} s")

    # -- lock-step ---------------------------------------------------------------------------
    def _lockstep_packet(self, sender: int, tick: int, payload: bytes | None, now: float) -> list[Out]:
        """Keep one packet (None: withheld) per sender and tick; deliver every complete tick."""
        if tick < self.tick:
            self.bad.reject("past tick", f"robot {sender} sent a packet for past tick {tick} "
                                         f"(now {self.tick}): dropped", now)
            return []
        got = self.got.setdefault(tick, {})
        if sender in got:
            self.bad.reject("duplicate", f"robot {sender} sent tick {tick} twice: second copy dropped", now)
            return []
        got[sender] = payload
        return self._deliver_ready()

    def _lockstep_tick(self, t: int) -> list[Out]:
        """The world's Tick(t): a relay that starts late (restarted) starts at tick t; tick t
        may now be complete without the robots it lists as halted."""
        if not self.synced:
            self.synced = True
            if t > self.tick:  # a restart: earlier ticks went to its predecessor
                self.tick = t
                for d in (self.got, self.excused, self.late):
                    for old in [x for x in d if x < t or (d is self.late and x <= t)]:
                        del d[old]
        return self._deliver_ready()

    def _complete(self, t: int) -> bool:
        """Whether every robot of tick t reported, is excused (``Missed``) or halted in Tick(t)."""
        got, excused, halted = self.got.get(t, {}), self.excused.get(t, {}), self.halted_at.get(t, ())
        return all(i in got or i in excused or i in halted for i in self.roster)

    def _deliver_ready(self) -> list[Out]:
        """Deliver every complete tick, in order."""
        out: list[Out] = []
        while self._complete(self.tick):
            out += self._deliver_tick(self.tick, self.got.pop(self.tick, {}))
            self.excused.pop(self.tick, None)
            self.halted_at = {t: h for t, h in self.halted_at.items() if t > self.tick}
            self.tick += 1
        return out

    def _deliver_tick(self, k: int, got: dict[int, bytes | None]) -> list[Out]:
        """Tick k's fates (:func:`netem.loss.fan_out`, as in ``fleet sim``): one final Inbox per
        receiver with every copy due at k + 1 (earlier ticks' late copies first), then Delivery(k).
        A robot halted in Tick(k) sends nothing (``halted``); one the world excused and that sent
        nothing gets the reason the world gave (``withheld``, or ``relay gone`` after a restart)."""
        out = self._boundary(k)
        halted, excused = self.halted_at.get(k, frozenset()), self.excused.get(k, {})
        sent = {i: p for i, p in got.items() if i not in halted}

        def unsent(i: int) -> str:
            return "halted" if i in halted else "withheld" if i in got else excused.get(i, "withheld")

        rows, arrivals = fan_out(self.net, self.roster, k, sent, unsent)
        merge_arrivals(self.late, arrivals)
        self.dropped += sum(1 for r in rows if r[2] == 0 and r[3] not in ("withheld", "halted"))
        due = self.late.pop(k + 1, {})
        for j in self.roster:
            pk = due.get(j, [])
            self.forwarded += len(pk)
            out.append(Out(self.k_delivered[j], protocol.encode(protocol.Inbox(k, j, tuple(pk), True))))
        out.append(Out(keys.DELIVERY, protocol.encode(protocol.Delivery(k, tuple(rows)))))
        self.last_delivered = (k, tuple(o for o in out if o.key != keys.NETEM_STATE))
        return out

    # -- realtime ----------------------------------------------------------------------------
    def _realtime_boundary(self, tick: int) -> list[Out]:
        """``Tick(tick)``: close every earlier tick's Delivery (absent senders ``missing``)."""
        out: list[Out] = []
        for t in sorted(t for t in self.rows if t < tick):
            rows = self.rows.pop(t)
            seen, halted = {r[0] for r in rows}, self.halted_at.pop(t, frozenset())
            rows += [(i, j, 0, "halted" if i in halted else "missing", 0) for i in self.roster
                     if i not in seen for j in self.roster if j != i]
            self.dropped += sum(1 for r in rows if r[2] == 0 and r[3] not in ("withheld", "halted"))
            out.append(Out(keys.DELIVERY, protocol.encode(protocol.Delivery(t, tuple(rows)))))
        self.tick = max(self.tick, tick)
        self.rows.setdefault(tick, [])
        return out + self._boundary(tick)

    def _realtime_packet(self, sender: int, tick: int, payload: bytes | None, now: float) -> None:
        """Decide every link's fate now; a surviving copy is due ``delay_s`` from ``now``."""
        if tick < self.tick:
            self.bad.reject("after the deadline", f"robot {sender}'s packet of tick {tick} came after "
                                                  f"the deadline (tick {self.tick}): lost", now, INFO)
            return
        rows = self.rows.setdefault(tick, [])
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

    def _fire_timers(self, now: float) -> list[Out]:
        """Every realtime copy due by ``now``, each in its own non-final Inbox."""
        out: list[Out] = []
        while self.timers and self.timers[0][0] <= now:
            _, _, j, tick, pk = heapq.heappop(self.timers)
            self.forwarded += len(pk)
            out.append(Out(self.k_delivered[j], protocol.encode(protocol.Inbox(tick, j, pk, False))))
        return out
