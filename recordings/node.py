"""The recorder's sans-IO core: which messages to keep, when a tick's chunk is flushed, when to stop.

What: :class:`RecorderNode` turns what the Zenoh driver (:mod:`recordings.recorder`) sees into
effects it carries out on the MCAP writer: ``handle(event, now) -> list[Effect]``.  An event is
``Received(key, payload, recv_ns)`` for one sample of ``<prefix>/**`` (``recv_ns``: the receive
time, ns since the Unix epoch, stamped by the driver on the Zenoh thread: it is the message's
``log_time`` and ``publish_time``, exactly as ``docs/recording.md`` says), ``Signal(name)`` for
SIGTERM/SIGINT, ``Wake`` when no sample came within the driver's wait and ``Shutdown`` once the
driver has unsubscribed and handed over every straggler.  ``now`` is the driver's monotonic clock
(seconds); it only times the idle flush and the stop grace, never a log time.  The effects are
plain data: ``Write(topic, log_time_ns, publish_time_ns, payload)``, ``FlushTick(tick)`` (close
tick ``tick``'s chunk and hand it to the OS), ``Close()`` (write the summary and indexes) and,
with ``acknowledge``, an ``Out`` to put on the bus: ``Flushed(t)`` on ``recorder/flushed`` right
after the ``FlushTick`` that put tick t on disk, so the world can hold the fleet until the
recording keeps up (``fleet run --record-lag``).

The rules: liveliness samples, the recorders' own ``recorder/flushed`` and ``foxglove/*``
(derived by the writer itself) are dropped, everything else is written as received; every
``world/tick`` first flushes the tick before it, and so does a quiet spell of ``IDLE_FLUSH_S``, so a SIGKILL loses at most the tick in progress.
A signal stops at the first quiet moment (at most ``STOP_GRACE_S`` after it while samples keep
coming); a ``fleet/control`` stop message after ``STOP_GRACE_S`` without samples, so late ones
such as the summary are kept.  Samples handed over after the stop are still written: nothing
the subscription delivered is lost.

Why: as for the robot, relay and world cores, the decisions are tested in memory with plain
events (tests/recordings/test_recorder_node.py) and the driver only moves bytes.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass

from fleet.wire import keys, protocol
from fleet.wire.auth import NO_AUTH, Guard, Keyring
from fleet.wire.errors import UserError
from fleet.wire.sansio import LogLine, Out, Rejections, Shutdown, Wake

IDLE_FLUSH_S = 0.25   # flush a partial tick after this long without samples (realtime runs)
STOP_GRACE_S = 0.5    # after a stop message, keep writing until the fleet has been quiet this long
CONTROL_STOP = "fleet/control stop"
UNRECORDED = (keys.ALIVE, keys.RECORDER_FLUSHED)  # tokens, and the recorders' own acknowledgements


class RecorderPhase(enum.Enum):
    """Where the recorder is."""

    WAITING = "waiting for the first tick"  # subscribed; what comes before Tick(0) is written too
    RECORDING = "recording"    # ticks flow: each world/tick closes the previous tick's chunk
    DRAINING = "draining"      # a stop was requested: still writing until the grace ends
    STOPPED = "stopped"        # the grace ended: the driver unsubscribes, stragglers are still written
    CLOSED = "closed"          # Close is out: nothing more is written


LISTENING = (RecorderPhase.WAITING, RecorderPhase.RECORDING, RecorderPhase.DRAINING)


# --- events ---------------------------------------------------------------------------------

@dataclass(frozen=True)
class Received:
    """One sample: its absolute key, its bytes and its receive time (ns since the Unix epoch)."""

    key: str
    payload: bytes
    recv_ns: int


@dataclass(frozen=True)
class Signal:
    """SIGTERM or SIGINT (``name``): stop at the first quiet moment."""

    name: str


Event = Received | Signal | Wake | Shutdown


# --- effects --------------------------------------------------------------------------------

@dataclass(frozen=True)
class Write:
    """Write one raw message on channel ``topic`` (the writer adds the derived Foxglove ones)."""

    topic: str
    log_time_ns: int
    publish_time_ns: int
    payload: bytes


@dataclass(frozen=True)
class FlushTick:
    """Close the chunk of tick ``tick`` (None: what came before the first tick) and flush it."""

    tick: int | None


@dataclass(frozen=True)
class Close:
    """Write the summary and indexes: the file is complete."""


Effect = Write | FlushTick | Close | Out  # Out: a message to put on the bus (``Flushed``), after the flush


def extra_metadata(items: list[str], prefix: str, command_line: str | None = None) -> dict[str, str]:
    """The recorder's own ``run`` metadata: ``--meta KEY=VALUE`` entries, the prefix, the command line."""
    out = {}
    for it in items:
        k, sep, v = it.partition("=")
        if not sep or not k:
            raise UserError("--meta", f"expected KEY=VALUE, got {it!r}")
        out[k] = v
    out["prefix"] = prefix
    if command_line:
        out["command_line"] = command_line
    return out


def is_stop(payload: bytes) -> bool:
    """Whether ``payload`` is a ``Control("stop")`` message."""
    try:
        msg = protocol.decode(payload)
    except protocol.MessageError:
        return False
    return isinstance(msg, protocol.Control) and msg.command == "stop"


def tick_of(payload: bytes) -> int | None:
    """The tick a ``world/tick`` payload starts (None if it is not a ``Tick``)."""
    try:
        msg = protocol.decode(payload)
    except protocol.MessageError:
        return None
    return msg.tick if isinstance(msg, protocol.Tick) else None


class RecorderNode:
    """The recorder's decisions: what to write, when to flush a tick, when the recording ends."""

    def __init__(self, prefix: str, keyring: Keyring = NO_AUTH, acknowledge: bool = False, seq0: int = 0) -> None:
        # every sample checked (fleet.wire.auth): an authentic one is written opened (its payload,
        # as without authentication, so every tool reads it); a dropped one is only counted, and
        # the tally is written at the end on ``recorder/rejected``
        self.guard = Guard(keyring, seq0, clocked=True)  # seq0: a restarted recorder never reuses a seal's seq
        # ``acknowledge``: put ``Flushed(t)`` on ``recorder/flushed`` once tick t is on disk (the
        # back-pressure of ``fleet run --record``: docs/recording.md)
        self.acknowledge = acknowledge
        self.acked: int | None = None   # the newest tick acknowledged
        self.last_ns = 0                 # the newest receive time (the tally's log time)
        self.prefix = prefix.strip("/")  # to make topics relative
        self.key_prefix = prefix          # to make key expressions, as given
        self.phase = RecorderPhase.WAITING
        self.tick: int | None = None    # the tick in progress (the last world/tick's)
        self.count = 0                  # raw messages written
        self.ticks = 0                  # world/tick messages written
        self.unflushed = 0              # raw messages written since the last flush
        self.stop_reason = ""           # the first stop's: a signal's name or CONTROL_STOP
        self.stop_at: float | None = None   # when the stop was requested (``now``)
        self.last: float | None = None      # when the last sample came (the first event's ``now``)
        self._log: list[LogLine] = []
        self.bad = Rejections("recorder", self._say)  # malformed samples (still written), per reason

    # -- what the driver wires up -----------------------------------------------------------
    def subscription(self) -> str:
        """The key expression to subscribe to: everything of the run."""
        return keys.full(self.key_prefix, "**")

    def token(self) -> str:
        """The liveliness token that tells the supervisor the recorder is subscribed."""
        return keys.full(self.key_prefix, keys.alive(keys.RECORDER))

    def next_deadline(self) -> float | None:
        """When a ``Wake`` is due even if no sample comes: the idle flush, a stop message's grace."""
        if self.phase not in LISTENING or self.last is None:
            return None
        due = []
        if self.unflushed:
            due.append(self.last + IDLE_FLUSH_S)
        if self.phase is RecorderPhase.DRAINING and self.stop_reason == CONTROL_STOP:
            due.append(self.last + STOP_GRACE_S)
        return min(due, default=None)

    def take_log(self) -> list[LogLine]:
        """The log lines decided since the last call (at most one per reason and second)."""
        lines, self._log = self._log, []
        return lines

    def _say(self, level: int, text: str) -> None:
        self._log.append(LogLine(level, text))

    # -- events -------------------------------------------------------------------------------
    def handle(self, event: Event, now: float) -> list[Effect]:
        """Take one event at monotonic time ``now``; return the effects to carry out, in order."""
        if self.last is None:
            self.last = now
        if self.phase is RecorderPhase.CLOSED:
            return []
        if isinstance(event, Received):
            return self._on_sample(event, now)
        if isinstance(event, Signal):
            self._request_stop(event.name, now)
            return []
        if isinstance(event, Wake):
            return self._on_wake(now)
        self.phase = RecorderPhase.CLOSED
        return self._tally() + [Close()]

    def _tally(self) -> list[Effect]:
        """The recorder's own authentication tally, written last (authentication on only)."""
        g = self.guard
        if not g.enabled:
            return []
        msg = protocol.Rejected(keys.RECORDER, self.tick or 0, g.gate.tally(), g.gate.duplicates,
                                incarnation=g.incarnation)
        return [Write(keys.RECORDER_REJECTED, self.last_ns, self.last_ns, protocol.encode(msg))]

    def _request_stop(self, reason: str, now: float) -> None:
        if not self.stop_reason:  # the first stop counts
            self.stop_reason, self.stop_at = reason, now
            if self.phase in LISTENING:
                self.phase = RecorderPhase.DRAINING

    def _on_sample(self, ev: Received, now: float) -> list[Effect]:
        self.last = now
        topic = keys.topic_of(self.prefix, ev.key)  # the subscription is <prefix>/**
        out: list[Effect] = []
        if topic not in UNRECORDED and not topic.startswith("foxglove/"):  # foxglove/*: the writer derives it
            opened = self._open(ev)
            out = [] if opened is None else self._write(topic, opened, now)
        if (self.phase is RecorderPhase.DRAINING and self.stop_reason != CONTROL_STOP
                and now - self.stop_at >= STOP_GRACE_S):
            self.phase = RecorderPhase.STOPPED  # a signal: samples kept coming for the whole grace
        return out

    def _open(self, ev: Received) -> Received | None:
        """The sample with its authenticated payload, or None when the gate dropped it."""
        self.last_ns = max(self.last_ns, ev.recv_ns)
        if not self.guard.enabled:
            return ev
        base = self.prefix + "/"
        rel = ev.key[len(base):] if ev.key.startswith(base) else ev.key
        payload = self.guard.open(rel, ev.payload)
        return None if payload is None else Received(ev.key, payload, ev.recv_ns)

    def _write(self, topic: str, ev: Received, now: float) -> list[Effect]:
        out: list[Effect] = []
        ack: list[Effect] = []
        if topic == keys.TICK:
            if self.unflushed:  # the previous tick is complete: its own chunk, on disk
                out.append(FlushTick(self.tick))
                self.unflushed = 0
            ack = self._ack(self.tick, tick_of(ev.payload))
            self.tick = tick_of(ev.payload)
            if self.tick is None:
                self.bad.reject("malformed tick", "a world/tick sample that is no Tick (written as is)", now)
            self.ticks += 1
            if self.phase is RecorderPhase.WAITING:
                self.phase = RecorderPhase.RECORDING
        out.append(Write(topic, ev.recv_ns, ev.recv_ns, ev.payload))
        self.count += 1
        self.unflushed += 1
        if topic == keys.CONTROL and is_stop(ev.payload):
            self._request_stop(CONTROL_STOP, now)
        self.bad.flush(now)
        return out + ack

    def _ack(self, done: int | None, new: int | None) -> list[Effect]:
        """``Flushed(done)`` when ``Tick(new)`` closed tick ``done`` (this incarnation saw its
        ``Tick``, and ``new`` is later: a re-sent ``Tick`` closes nothing), sealed for the world."""
        if not self.acknowledge or done is None or new is None or new <= done:
            return []
        if self.acked is not None and done <= self.acked:
            return []
        self.acked = done
        out = [Out(keys.RECORDER_FLUSHED, protocol.encode(protocol.Flushed(done)))]
        return list(self.guard.seal(out, done))

    def _on_wake(self, now: float) -> list[Effect]:
        out: list[Effect] = []
        quiet = now - self.last
        if self.unflushed and quiet >= IDLE_FLUSH_S:
            out.append(FlushTick(self.tick))
            self.unflushed = 0
        if self.phase is RecorderPhase.DRAINING and (self.stop_reason != CONTROL_STOP or quiet >= STOP_GRACE_S):
            self.phase = RecorderPhase.STOPPED
        return out

    def report(self, out: str) -> str:
        """The driver's last line."""
        return (f"recorder: {self.count} messages, {self.ticks} ticks written to {out} "
                f"(stopped by {self.stop_reason or 'end'})")
