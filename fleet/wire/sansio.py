"""The vocabulary between a node's sans-IO core and its Zenoh driver (docs/runtime.md).

A core's ``handle(event, now)`` takes a :class:`Received` message (or a core-specific event) and returns :class:`Out` messages for the driver to put, and keeps
:class:`LogLine` records for the driver to log; :class:`Wake` tells it that time passed (its
``next_deadline()`` came), :class:`Shutdown` that the driver is ending (a stop or a signal).
"""
from __future__ import annotations

from dataclasses import dataclass
from collections.abc import Callable
from typing import Any, NamedTuple

INFO, WARNING, ERROR = 20, 30, 40  # the numeric levels of the logging module


class Out(NamedTuple):
    """One message to put: a key relative to the run's prefix and its encoded payload."""

    key: str
    payload: bytes


class LogLine(NamedTuple):
    """One line for the driver's log (``level`` as in :mod:`logging`)."""

    level: int
    text: str


@dataclass(frozen=True)
class Received:
    """A message's bytes as they came off one of the core's subscriptions (``source``, an enum of
    the core's), with its relative key where the core needs it (``robot/3/packet``)."""

    source: Any
    payload: bytes
    key: str = ""


@dataclass(frozen=True)
class Wake:
    """Time passed: the driver's wait for the core's ``next_deadline()`` ended."""


@dataclass(frozen=True)
class Shutdown:
    """The driver is ending (a stop message or a signal): the core settles its last accounts."""


LOG_PERIOD_S = 1.0  # at most one log line per kind and node in this many seconds of ``now``


class RateLimiter:
    """At most one log line per kind every ``period`` seconds of ``now``, with a count of the rest.

    Why: on the bus an adversary (or a fault) can send a bad message every microsecond, and a
    node that logs each one floods its log and its disk.  A kind's first line passes; the lines of
    the same kind within ``period`` are only counted, and the next one that passes (or
    :meth:`due`) says how many were held back: ``... (37 more in the last 1.0 s)``.  Pure: the
    caller hands in ``now``, so the limiter is tested without a clock.
    """

    def __init__(self, who: str, period: float = LOG_PERIOD_S) -> None:
        self.who, self.period = who, period
        self._last: dict[str, float] = {}        # kind -> when its last line passed
        self._held: dict[str, tuple[int, int]] = {}  # kind -> (level, lines held back since)

    def line(self, kind: str, level: int, text: str, now: float) -> LogLine | None:
        """The line to log now, or None when ``kind`` already logged within the period."""
        last = self._last.get(kind)
        if last is not None and now - last < self.period:
            held_level, n = self._held.get(kind, (level, 0))
            self._held[kind] = (max(level, held_level), n + 1)
            return None
        self._last[kind] = now
        _, n = self._held.pop(kind, (level, 0))
        if n and last is not None:
            text = f"{text} ({n} more in the last {now - last:.1f} s)"
        return LogLine(level, text)

    def due(self, now: float, force: bool = False) -> list[LogLine]:
        """A count line for every kind whose held-back lines' period is over (all: ``force``)."""
        out = []
        for kind, (level, n) in sorted(self._held.items()):
            last = self._last[kind]
            if force or now - last >= self.period:
                out.append(LogLine(level, f"{self.who}: {n} more {kind} "
                                          f"in the last {max(now - last, 0.0):.1f} s"))
                self._last[kind] = now
                del self._held[kind]
        return out


class Rejections:
    """The messages a node dropped, counted per reason, each reason logged through a limiter.

    ``counts`` is what a node reports (its summary, its stop line, the tests); the log lines go to
    ``say(level, text)`` (the node's own log), at most one per reason per period.
    """

    def __init__(self, who: str, say: Callable[[int, str], None], period: float = LOG_PERIOD_S) -> None:
        self.who, self.say = who, say
        self.counts: dict[str, int] = {}
        self.limiter = RateLimiter(who, period)

    def reject(self, reason: str, text: str, now: float, level: int = WARNING) -> None:
        """Count one dropped message for ``reason`` and maybe log ``text`` (what was wrong)."""
        self.counts[reason] = self.counts.get(reason, 0) + 1
        line = self.limiter.line(reason, level, f"{self.who}: {text}", now)
        if line is not None:
            self.say(*line)

    def flush(self, now: float, force: bool = False) -> None:
        """Log the counts held back for a whole period (every one: ``force``, at the end)."""
        for line in self.limiter.due(now, force):
            self.say(*line)

    @property
    def total(self) -> int:
        return sum(self.counts.values())
