"""The robot node's sans-IO core: every decision of one robot process, with no I/O and no clock.

What: :class:`RobotNode` turns the messages one robot receives (the world's ``Poses`` and
``Tick``, the relay's ``Inbox`` on ``robot/I/delivered``, ``Control``) into the messages it sends
(``Decision``, ``Command``, then its packet or a ``Withheld`` notice, and under shield alpha a
``Digest``): ``handle(event, now) -> list[Out]``, each :class:`Out` a relative key and its bytes.
The node is always in one :class:`RobotPhase`; log lines are returned as data
(:meth:`RobotNode.take_log`), and ``now`` is only used to rate-limit the rejection summary.

Why: as h11 does for HTTP, the decisions live apart from the transport, so they are tested in
memory with plain events, and the Zenoh driver (:mod:`robot_agent.process`) is a thin loop that
moves bytes between the bus and this core.  The five-step loop itself is still the pure
:func:`robot_agent.step.step`; this module schedules it (lock-step or realtime, docs/runtime.md)
and frames its inputs and outputs.
"""
from __future__ import annotations

import enum
import hashlib
from collections import Counter
from collections.abc import Callable
from dataclasses import replace

from fleet.wire import keys, protocol
from fleet.wire.auth import NO_AUTH, Guard, Keyring, robot_name
from fleet.wire.records import decision_message
from fleet.wire.sansio import ERROR, INFO, WARNING, LogLine, Out, Received, Rejections, Shutdown
from robot_agent.abstraction import State
from robot_agent.memory import NO_NEWS, TickNews
from robot_agent.packet import Packet, PacketError, decode_packet, encode_packet
from robot_agent.rng import tick_rng
from robot_agent.step import ALPHA, RobotConfig, RobotState, StepResult, step

REJECT_LOG_S = 1.0  # at most one summary line of rejected packets per this many seconds


class Source(enum.Enum):
    """Which subscription a received message came from."""

    POSES = "poses"
    INBOX = "inbox"
    TICK = "tick"
    CONTROL = "control"


class RobotPhase(enum.Enum):
    """Where the robot is in its loop."""

    WAITING_FOR_TICK = "waiting for tick"        # needs Tick(k), Poses(k) (+ final inbox k-1)
    STEPPED_AWAITING_MOTION = "awaiting motion"  # stepped tick k, needs Poses(k+1) to announce
    REJOINING = "rejoining"                      # (re)started or halted: asks the world to rejoin
    STOPPED = "stopped"                          # a stop message came: nothing more is decided


def state_digest(state: RobotState, pending: list[bytes], k: int | None = None,
                 decode: Callable[[bytes], Packet] = decode_packet) -> int:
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
            pk.append(canon(b if isinstance(b, Packet) else decode(b)))
        except PacketError:
            pk.append(b)
    st = replace(state, tick=0, seq=0, memory=tuple((j, canon(p)) for j, p in state.memory))
    text = repr((st, tuple(pk)))
    return int.from_bytes(hashlib.blake2b(text.encode(), digest_size=8).digest(), "big") >> 1


def decode_items(raw: list[Packet | bytes],
                 decode: Callable[[bytes], Packet] = decode_packet) -> tuple[list[Packet | bytes], list[Packet]]:
    """(what step() receives: each packet decoded, undecodable bytes kept in place for the core
    to reject, the decoded packets alone for the Decision record).  Items already decoded (the
    authenticated path decodes on arrival, to check the sender) pass as they are."""
    items: list[Packet | bytes] = []
    packets: list[Packet] = []
    for b in raw:
        try:
            p = b if isinstance(b, Packet) else decode(b)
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


class RobotNode:
    """One robot's decisions between messages: when to step, what to send, what to withhold."""

    def __init__(self, cfg: RobotConfig, start: State, seed: int, realtime: bool,
                 keyring: Keyring = NO_AUTH, seq0: int = 0, rejoin: int | None = None,
                 decoding: protocol.Decoding = protocol.PLAIN) -> None:
        """``rejoin``: a restarted controller, which asks the world to rejoin (section 3b) with
        this nonce (the driver draws it) and starts with an empty memory in the tick it names.
        ``decoding``: how bytes become messages (the in-memory fleet shares one memo)."""
        self.cfg, self.seed, self.realtime = cfg, seed, realtime
        self._decode, self._decode_packet = decoding
        self.me = me = cfg.robot_id
        self.nonce = rejoin or 0              # the request's nonce (+1 for every later request)
        self.fresh_at: int | None = None      # the tick the world rejoined this controller at
        # sealed messages out, every message and every peer's packet checked in (fleet.wire.auth)
        self.guard = Guard(keyring, seq0, keys.robot_key(keys.ROBOT_REJECTED, me), clocked=True)
        self._key_of: dict[Source, str] | None = None
        self.phase = RobotPhase.WAITING_FOR_TICK
        self.state = RobotState.initial(*start)
        self.sensed: dict[int, State] = {}       # tick -> my pose the world reported
        self.duplicate_inboxes = 0               # final inboxes of a tick already taken in
        self.last_final = -1                     # lock-step: the newest final inbox's tick (they come
                                                 # in tick order: tick k may start once it is k-1)
        self.pending: list[Packet | bytes] = []  # delivered since the last step
        self.news: dict[int, TickNews] = {}      # tick -> its halted/rejoined robots
        self.latest_tick = -1                    # the newest Tick the world started
        self.next_tick = 0
        self.awaiting: tuple[int, StepResult] | None = None  # set in STEPPED_AWAITING_MOTION
        self.rejected = self.withheld = 0
        self.reject_reasons: Counter[str] = Counter()  # since the last summary line
        self.reject_logged = -float("inf")
        self._log: list[LogLine] = []
        self.bad = Rejections(f"robot {me}", self._say)  # messages dropped, per reason
        self.k_decision = keys.robot_key(keys.DECISION, me)
        self.k_cmd = keys.robot_key(keys.COMMAND, me)
        self.k_packet = keys.robot_key(keys.PACKET, me)
        self.k_withheld = keys.robot_key(keys.WITHHELD, me)
        self.k_digest = keys.robot_key(keys.DIGEST, me)
        self.k_rejoin = keys.robot_key(keys.REJOIN, me)
        if rejoin is not None:
            self.phase = RobotPhase.REJOINING

    # -- what the driver wires up -----------------------------------------------------------
    def subscriptions(self) -> dict[str, Source]:
        """The keys to subscribe to, each with the source its messages are tagged with."""
        return {keys.POSES: Source.POSES, keys.robot_key(keys.DELIVERED, self.me): Source.INBOX,
                keys.CONTROL: Source.CONTROL, keys.TICK: Source.TICK}

    def publications(self) -> list[str]:
        """The keys this node may put on (declared up front by the driver)."""
        out = [self.k_decision, self.k_cmd, self.k_packet, self.k_withheld, self.k_rejoin]
        out += [self.guard.report_key] if self.guard.enabled else []
        return out + [self.k_digest] if self.cfg.shield == ALPHA else out

    def take_log(self) -> list[LogLine]:
        """The log lines decided since the last call (the driver writes them)."""
        lines, self._log = self._log, []
        return lines

    # -- events -------------------------------------------------------------------------------
    def handle(self, event: Received | Shutdown, now: float) -> list[Out]:
        """Take one event at monotonic time ``now``; return the messages to put, in order.

        A received message first passes the guard (authentic, from its key's owner, fresh); a
        dropped one is only counted.  What goes out is sealed, with the tally when it changed.
        """
        g = self.guard
        if isinstance(event, Received) and g.enabled:
            if self._key_of is None:  # each subscription is one exact key
                self._key_of = {src: k for k, src in self.subscriptions().items()}
            payload = g.open(self._key_of[event.source], event.payload)
            if payload is None:
                return g.seal(g.report(self.next_tick), self.seal_tick)
            event = Received(event.source, payload, event.key)
        out = self._handle(event, now)
        if not g.enabled:
            return out
        last = isinstance(event, Shutdown)  # the whole tally as it stops: nothing counted goes unreported
        return g.seal(out + (g.final_report(self.next_tick) if last else g.report(self.next_tick)), self.seal_tick)

    @property
    def seal_tick(self) -> int:
        """The tick its envelopes carry: a restarted controller's ``next_tick`` is 0 until it
        rejoins, and its rejoin requests must not look older than the receivers' freshness window
        (the nemesis found them all ``stale`` at the world once the run was past tick 64)."""
        return max(self.next_tick, self.latest_tick)

    def start(self) -> list[Out]:
        """What goes out before any event: a restarted controller's first rejoin request."""
        if self.phase is not RobotPhase.REJOINING or self.guard.enabled:
            return []  # sealed, it would carry tick 0: stale at the world past tick 64; the first Tick asks
        out = [self._rejoin_request()]
        return self.guard.seal(out, self.next_tick) if self.guard.enabled else out

    def _handle(self, event: Received | Shutdown, now: float) -> list[Out]:
        if isinstance(event, Shutdown):
            self.phase = RobotPhase.STOPPED
            self._log_rejections(now, force=True)
            self.bad.flush(now, force=True)
            self._say(INFO, f"robot {self.me}: stopped at tick {self.next_tick} ({self.rejected} "
                            f"packets rejected, {self.withheld} withheld, "
                            f"{self.duplicate_inboxes} inboxes sent again)")
            return []
        if self.phase is RobotPhase.STOPPED:
            return []
        out = self._on(event, now)
        self.bad.flush(now)
        if self.phase not in (RobotPhase.STOPPED, RobotPhase.REJOINING):
            out += self._advance(now)
        return out

    def _say(self, level: int, text: str) -> None:
        self._log.append(LogLine(level, text))

    def _on(self, ev: Received, now: float) -> list[Out]:
        """Record what one message says; only a final inbox under alpha answers at once."""
        try:
            msg = self._decode(ev.payload)
        except protocol.MessageError as exc:
            self.bad.reject(f"undecodable {ev.source.value}",
                            f"undecodable {ev.source.value} message: {exc}", now)
            return []
        if ev.source is Source.POSES and isinstance(msg, protocol.Poses):
            self._on_poses(msg, now)
        elif ev.source is Source.INBOX and isinstance(msg, protocol.Inbox):
            return self._on_inbox(msg)
        elif ev.source is Source.TICK and isinstance(msg, protocol.Tick):
            self.latest_tick = max(self.latest_tick, msg.tick)
            if msg.halted or msg.rejoined:
                self.news[msg.tick] = tick_news(msg)
            return self._on_tick_news(msg)
        elif ev.source is Source.CONTROL and isinstance(msg, protocol.Control):
            if msg.command == "stop":
                self.phase = RobotPhase.STOPPED
        else:
            self.bad.reject(f"unexpected on {ev.source.value}",
                            f"unexpected {type(msg).__name__} on {ev.source.value}: dropped", now)
        return []

    # -- halted and rejoined (docs/semantics.md 3b) -------------------------------------------
    def _on_tick_news(self, msg: protocol.Tick) -> list[Out]:
        """Rejoining: start afresh in the tick that names me rejoined, else ask again.  Running:
        a Tick that lists me halted means the world ignores my commands (I was frozen or cut
        off), so I drop my state and ask to rejoin, as a restarted controller does."""
        me = self.me
        if self.phase is RobotPhase.REJOINING:
            if any(int(r[0]) == me for r in msg.rejoined):
                self._rejoined_at(msg.tick)
                return []
            return [self._rejoin_request()]
        if self.phase is not RobotPhase.STOPPED and any(int(r) == me for r, _ in msg.halted):
            self._say(WARNING, f"robot {me}: the world halted me (Tick {msg.tick}): asking to rejoin")
            self.phase, self.awaiting, self.nonce = RobotPhase.REJOINING, None, self.nonce + 1
            return [self._rejoin_request()]
        return []

    def _rejoin_request(self) -> Out:
        return Out(self.k_rejoin, protocol.encode(protocol.Rejoin(self.me, self.nonce)))

    def _rejoined_at(self, k: int) -> None:
        """The world rejoined me at tick k: step k from my sensed pose with an empty memory."""
        self._say(WARNING, f"robot {self.me}: rejoined at tick {k}")
        self.phase, self.fresh_at, self.next_tick, self.awaiting = RobotPhase.WAITING_FOR_TICK, k, k, None
        for t in [t for t in self.sensed if t < k]:
            del self.sensed[t]

    def _on_poses(self, msg: protocol.Poses, now: float) -> None:
        for row in msg.poses:
            if row[0] == self.me:
                self.sensed[msg.tick] = ((row[4], row[5]), row[6])
                return
        self.bad.reject("no pose for me", f"no pose for me in Poses({msg.tick})", now, ERROR)

    def _on_inbox(self, msg: protocol.Inbox) -> list[Out]:
        """Queue the packets; under lock-step alpha a final inbox completes tick k+1's digest.
        A final inbox of a tick already taken in (the relay re-sends a delivery the world lost
        with a dead router) is dropped: its packets are in, and its digest was sent."""
        if msg.final and not self.realtime:
            if msg.tick <= self.last_final:  # lock-step final inboxes come in tick order
                self.duplicate_inboxes += 1
                return []
            self.last_final = msg.tick
        self.pending.extend(self._open_packets(msg.packets))
        if not msg.final or self.cfg.shield != ALPHA or self.realtime:
            return []
        d = state_digest(self.state, self.pending, msg.tick + 1, self._decode_packet)
        return [Out(self.k_digest, protocol.encode(protocol.Digest(msg.tick + 1, self.me, d)))]

    def _open_packets(self, sealed: tuple[bytes, ...]) -> list[Packet | bytes]:
        """Every peer's packet checked end to end: sealed by the robot it names (an identical copy
        is the relay's duplication and passes, as without authentication)."""
        if not self.guard.enabled:
            return list(sealed)
        gate, out = self.guard.gate, []
        for b in sealed:
            got = gate.open_packet(b)
            if got is None:
                continue
            try:
                p = self._decode_packet(got.payload)
            except PacketError:
                out.append(got.payload)  # authentic but malformed: step() rejects it, as before
                continue
            if robot_name(p.sender) != got.sender:
                gate.count("wrong-sender")
                continue
            out.append(p)
        return out

    # -- the loop ---------------------------------------------------------------------------
    def _advance(self, now: float) -> list[Out]:
        """Announce the awaited motion once its end pose is in, then step when tick k is ready."""
        out: list[Out] = []
        if self.phase is RobotPhase.STEPPED_AWAITING_MOTION:
            k, res = self.awaiting
            end = self.sensed.get(k + 1)
            if end is None:
                return out
            out += self._announce(k, res, end)
        ready = self._ready()
        if ready is not None:
            out += self._step(*ready, now)
        return out

    def _ready(self) -> tuple[int, State] | None:
        """(the tick to step, my sensed pose for it) when it can be stepped, else None.

        Lock-step: tick ``next_tick`` once its Tick, Poses and the final inbox of the tick before
        are in.  Realtime: a robot that fell behind joins the world's current tick, with the
        newest pose it has.
        """
        k = self.next_tick
        if self.latest_tick < k:
            return None  # the world has not started tick k
        if self.realtime:
            k = self.latest_tick
            sensed = self.sensed.get(k) or self.sensed.get(max(self.sensed, default=-1))
            return None if sensed is None else (k, sensed)
        sensed = self.sensed.get(k)
        if sensed is None or (k > 0 and self.last_final < k - 1 and k != self.fresh_at):
            return None
        return k, sensed

    def _step(self, k: int, sensed: State, now: float) -> list[Out]:
        """Steps 1-4: run :func:`step` on everything delivered; send Decision and Command."""
        items, packets = decode_items(self.pending, self._decode_packet)
        self.pending = []
        # skipped ticks (realtime): no packet of tick k-1 went out, so nothing is announced for k
        st = self.state if self.state.tick == k else replace(self.state, tick=k, announced=None)
        if k == self.fresh_at:  # section 3b: a new controller, an empty memory, in its cell
            st = replace(RobotState.initial(*sensed), tick=k)
        news = self.news.pop(k, NO_NEWS)
        res = step(self.cfg, st, items, sensed, tick_rng(self.seed, self.me, k), news)
        if res.rejected:
            self.rejected += len(res.rejected)
            self.reject_reasons.update(why.split(":", 1)[0] for _, why in res.rejected)
            self._log_rejections(now)
        out = [Out(self.k_decision, protocol.encode(decision_message(k, self.me, sensed, res, packets))),
               Out(self.k_cmd, protocol.encode(protocol.Command(k, self.me, int(res.applied))))]
        self.awaiting = (k, res)
        self.phase = RobotPhase.STEPPED_AWAITING_MOTION
        for t in [t for t in self.sensed if t < k]:
            del self.sensed[t]
        for t in [t for t in self.news if t < k]:
            del self.news[t]
        return out

    def _log_rejections(self, now: float, force: bool = False) -> None:
        """One summary line of the packets rejected since the last one, at most once a second."""
        if not self.reject_reasons:
            return
        if not force and now - self.reject_logged < REJECT_LOG_S:
            return
        self.reject_logged = now
        what = ", ".join(f"{why} {n}" for why, n in sorted(self.reject_reasons.items()))
        self._say(INFO, f"robot {self.me}: {sum(self.reject_reasons.values())} packets rejected "
                        f"({what}); {self.rejected} in all")
        self.reject_reasons.clear()

    def _announce(self, k: int, res: StepResult, end: State) -> list[Out]:
        """Step 5: broadcast the packet only when the world carried out the predicted motion."""
        if end == res.state.state:
            out = Out(self.k_packet, encode_packet(res.packet))
        else:
            self.withheld += 1
            why = f"world reports {end}, expected {res.state.state}"
            self._say(INFO, f"robot {self.me} tick {k}: packet withheld: {why}")
            out = Out(self.k_withheld, protocol.encode(protocol.Withheld(k, self.me, why)))
        self.state = res.state
        self.awaiting = None
        self.next_tick = k + 1
        self.phase = RobotPhase.WAITING_FOR_TICK
        return [out]
