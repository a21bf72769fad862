"""The relay node's sans-IO core: every decision of the drop-injecting relay, no I/O, no clock.

What: :class:`RelayNode` turns the robots' packets and withheld notices, the world's ``Tick``
(realtime), ``NetemSet`` changes and ``Control`` into the relay's messages (``Inbox`` per
receiver, ``Delivery``, ``NetemState``): ``handle(event, now) -> list[Out]``.  Lock-step, a tick
is delivered when every robot's packet of it is in, late copies (``reach``) queued for the inbox
of their arrival tick; realtime, each surviving copy is due ``delay_s`` after ``now``, and the
driver wakes the node at :meth:`RelayNode.next_deadline`.  Loss settings staged by a change are
installed at the next tick boundary, where ``NetemState`` is published.  The queryables' answers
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
from fleet.wire.sansio import INFO, WARNING, LogLine, Out, Received, Shutdown, Wake
from netem.loss import LossNetwork, Row, fan_out, merge_arrivals
from netem.settings import NetemSettings, SettingsError
from robot_agent.packet import PacketError, decode_packet


class Source(enum.Enum):
    """Which subscription a received message came from."""

    PACKET = "packet"
    WITHHELD = "withheld"
    NETEM_SET = "set"
    CONTROL = "control"
    TICK = "tick"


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

    def __init__(self, roster: Iterable[int], net: LossNetwork, realtime: bool) -> None:
        self.net, self.realtime = net, realtime
        self.roster = tuple(roster)
        self.settings = NetemSettings(net, self.roster)
        self.phase = RelayPhase.BEFORE_FIRST_TICK
        self.got: dict[int, dict[int, bytes | None]] = {}  # lock-step: tick -> sender -> packet
        self.rows: dict[int, list[Row]] = {}                # realtime: tick -> Delivery rows so far
        self.late: dict[int, dict[int, list[bytes]]] = {}  # lock-step: arrival tick -> receiver -> copies
        self.expect: dict[int, int] = {i: 0 for i in self.roster}  # next tick per sender
        self.tick = 0                 # lock-step: next tick to deliver; realtime: world's tick
        self.timers: list[tuple[float, int, int, int, tuple[bytes, ...]]] = []  # realtime, a heap
        self.seq = 0
        self.forwarded = self.dropped = 0
        self.k_delivered = {j: keys.robot_key(keys.DELIVERED, j) for j in self.roster}
        self._log: list[LogLine] = []

    # -- what the driver wires up -----------------------------------------------------------
    def subscriptions(self) -> dict[str, Source]:
        """The keys to subscribe to, each with the source its messages are tagged with."""
        subs = {keys.PACKET: Source.PACKET, keys.WITHHELD: Source.WITHHELD,
                keys.NETEM_SET: Source.NETEM_SET, keys.CONTROL: Source.CONTROL}
        if self.realtime:
            subs[keys.TICK] = Source.TICK
        return subs

    def publications(self) -> list[str]:
        """The keys this node may put on (declared up front by the driver)."""
        return [*self.k_delivered.values(), keys.DELIVERY, keys.NETEM_STATE]

    def take_log(self) -> list[LogLine]:
        """The log lines decided since the last call (the driver writes them)."""
        lines, self._log = self._log, []
        return lines

    def next_deadline(self) -> float | None:
        """The monotonic time the next realtime copy is due (None: nothing is waiting)."""
        return self.timers[0][0] if self.timers else None

    def answer_set(self, data: bytes) -> Reply:
        """A ``netem/set`` query (any thread: the settings lock, the tick is only read)."""
        return set_reply(self.settings, self.tick, data)

    def answer_state(self) -> bytes:
        """A ``netem/state`` query."""
        return state_reply(self.net, self.tick)

    # -- events -------------------------------------------------------------------------------
    def handle(self, event: Received | Wake | Shutdown, now: float) -> list[Out]:
        """Take one event at monotonic time ``now``; return the messages to put, in order."""
        if isinstance(event, Shutdown):
            self.phase = RelayPhase.STOPPED
            self._say(INFO, f"relay: stopped at tick {self.tick} ({self.forwarded} copies forwarded, "
                            f"{self.dropped} packets dropped)")
            return []
        if self.phase is RelayPhase.STOPPED:
            return []
        out = self._on(event, now) if isinstance(event, Received) else []
        return out + self._fire_timers(now)

    def _say(self, level: int, text: str) -> None:
        self._log.append(LogLine(level, text))

    def _on(self, ev: Received, now: float) -> list[Out]:
        if ev.source is Source.NETEM_SET:
            try:
                staged = stage(self.settings, ev.payload)
                self._say(WARNING, f"netem change staged (applies at the next tick boundary): {staged}")
            except (SettingsError, protocol.MessageError) as exc:
                self._say(WARNING, f"relay: rejected netem change: {exc}")
            return []
        if ev.source in (Source.CONTROL, Source.TICK):
            return self._on_clock(ev)
        sender = self._sender(ev)
        if sender is None:
            return []
        tick = self._tick_of(ev, sender)
        payload = ev.payload if ev.source is Source.PACKET else None
        if self.realtime:
            self._realtime_packet(sender, tick, payload, now)
            return []
        return self._lockstep_packet(sender, tick, payload)

    def _on_clock(self, ev: Received) -> list[Out]:
        """A stop message, or (realtime) the world's next tick."""
        try:
            msg = protocol.decode(ev.payload)
        except protocol.MessageError as exc:
            self._say(WARNING, f"relay: undecodable {ev.source.value}: {exc}")
            return []
        if isinstance(msg, protocol.Control) and msg.command == "stop":
            self.phase = RelayPhase.STOPPED
        elif isinstance(msg, protocol.Tick) and self.realtime:
            return self._realtime_boundary(msg.tick)
        return []

    def _sender(self, ev: Received) -> int | None:
        """The robot of ``robot/I/packet`` or ``robot/I/withheld``, when it is one of the fleet."""
        parts = ev.key.split("/")
        who = parts[1] if len(parts) >= 3 else ev.key
        try:
            sender = int(who)
        except ValueError:
            self._say(WARNING, f"relay: {ev.source.value} from a non-numeric robot key {who!r}")
            return None
        if sender not in self.expect:
            self._say(WARNING, f"relay: {ev.source.value} from unknown robot {sender} dropped")
            return None
        return sender

    def _tick_of(self, ev: Received, sender: int) -> int:
        """The tick a packet/withheld notice belongs to (a malformed packet: its sender's next)."""
        try:
            if ev.source is Source.PACKET:
                tick = decode_packet(ev.payload).tick
            else:
                msg = protocol.decode(ev.payload)
                if not isinstance(msg, protocol.Withheld):
                    raise protocol.MessageError(type(msg).__name__)
                tick = msg.tick
        except (PacketError, protocol.MessageError) as exc:
            tick = self.expect[sender]
            self._say(WARNING, f"relay: malformed {ev.source.value} from robot {sender} "
                               f"(forwarded as tick {tick}): {exc}")
        self.expect[sender] = max(self.expect[sender], tick + 1)
        return tick

    def _boundary(self, tick: int) -> list[Out]:
        """A tick boundary: install staged settings; publish them when changed (and at first)."""
        first = self.phase is RelayPhase.BEFORE_FIRST_TICK
        self.phase = RelayPhase.FORWARDING if self.realtime else RelayPhase.COLLECTING
        if not (self.settings.install(self.net) or first):
            return []
        self._say(INFO, f"relay: tick {tick}: loss settings {self.net.describe()}")
        return [Out(keys.NETEM_STATE, protocol.encode(protocol.NetemState(tick, self.net.describe())))]

    # -- lock-step ---------------------------------------------------------------------------
    def _lockstep_packet(self, sender: int, tick: int, payload: bytes | None) -> list[Out]:
        """Keep one packet (None: withheld) per sender and tick; deliver every complete tick."""
        if tick < self.tick:
            self._say(WARNING, f"relay: robot {sender} sent a packet for past tick {tick} "
                               f"(now {self.tick}): dropped")
            return []
        got = self.got.setdefault(tick, {})
        if sender in got:
            self._say(WARNING, f"relay: robot {sender} sent tick {tick} twice: second copy dropped")
            return []
        got[sender] = payload
        out: list[Out] = []
        while len(self.got.get(self.tick, ())) == len(self.roster):
            out += self._deliver_tick(self.tick, self.got.pop(self.tick))
            self.tick += 1
        return out

    def _deliver_tick(self, k: int, got: dict[int, bytes | None]) -> list[Out]:
        """Tick k's fates (:func:`netem.loss.fan_out`, as in ``fleet sim``): one final Inbox per
        receiver with every copy due at k + 1 (earlier ticks' late copies first), then Delivery(k)."""
        out = self._boundary(k)
        rows, arrivals = fan_out(self.net, self.roster, k, got)
        merge_arrivals(self.late, arrivals)
        self.dropped += sum(1 for r in rows if r[2] == 0 and r[3] != "withheld")
        due = self.late.pop(k + 1, {})
        for j in self.roster:
            pk = due.get(j, [])
            self.forwarded += len(pk)
            out.append(Out(self.k_delivered[j], protocol.encode(protocol.Inbox(k, j, tuple(pk), True))))
        out.append(Out(keys.DELIVERY, protocol.encode(protocol.Delivery(k, tuple(rows)))))
        return out

    # -- realtime ----------------------------------------------------------------------------
    def _realtime_boundary(self, tick: int) -> list[Out]:
        """``Tick(tick)``: close every earlier tick's Delivery (absent senders ``missing``)."""
        out: list[Out] = []
        for t in sorted(t for t in self.rows if t < tick):
            rows = self.rows.pop(t)
            seen = {r[0] for r in rows}
            rows += [(i, j, 0, "missing", 0) for i in self.roster if i not in seen
                     for j in self.roster if j != i]
            self.dropped += sum(1 for r in rows if r[2] == 0 and r[3] != "withheld")
            out.append(Out(keys.DELIVERY, protocol.encode(protocol.Delivery(t, tuple(rows)))))
        self.tick = max(self.tick, tick)
        self.rows.setdefault(tick, [])
        return out + self._boundary(tick)

    def _realtime_packet(self, sender: int, tick: int, payload: bytes | None, now: float) -> None:
        """Decide every link's fate now; a surviving copy is due ``delay_s`` from ``now``."""
        if tick < self.tick:
            self._say(INFO, f"relay: robot {sender}'s packet of tick {tick} came after the deadline "
                            f"(tick {self.tick}): lost")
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
