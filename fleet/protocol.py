"""The wire messages besides the robot packet: frozen dataclasses, one msgpack codec, a version.

Every message encodes as a msgpack map ``{"v": SCHEMA_VERSION, "type": NAME, ...fields}``;
:func:`decode` checks the version and the type and rebuilds the dataclass (tuples for lists).
The robot packet itself is :class:`robot_agent.packet.Packet` with its own compact codec.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any

import msgpack

SCHEMA_VERSION = 1


class MessageError(ValueError):
    """Bytes that do not decode to a known message."""


@dataclass(frozen=True)
class Decision:
    """What one robot's controller and shield did at one tick (recorded; used by verify/resim)."""

    tick: int
    robot: int
    cell: tuple[int, int]            # sensed at the start of the tick
    heading: int
    controller_input: int            # D(x^) (robot_agent.abstraction.Input)
    applied: int                     # after the shield
    overridden: bool
    dropout: bool                    # inbox incomplete
    reason: str                      # why a wanted translation was held
    event: str                       # avoidance / yield / discard
    next_cell: tuple[int, int]       # announced for tick + 1
    blocked: tuple[tuple[int, int], ...]
    trajectory: tuple[tuple[int, int, int], ...]  # avoidance trajectory states (x, y, heading)
    inbox: tuple[int, ...]           # senders whose packet for tick - 1 was accepted
    rejected: int = 0                # packets rejected (late, duplicated, stale, malformed)


@dataclass(frozen=True)
class Command:
    tick: int
    robot: int
    input: int


@dataclass(frozen=True)
class Poses:
    """Poses sensed at the start of ``tick``: rows (robot, x, y, theta, cell_x, cell_y, heading)."""

    tick: int
    poses: tuple[tuple[int, float, float, float, int, int, int], ...]
    sim_time: float = 0.0


@dataclass(frozen=True)
class Tick:
    tick: int
    sim_time: float = 0.0


@dataclass(frozen=True)
class Event:
    tick: int
    kind: str
    robots: tuple[int, ...]
    cells: tuple[tuple[int, int], ...] = ()
    detail: str = ""


@dataclass(frozen=True)
class Delivery:
    """The fate of every packet sent at ``tick``: rows (sender, receiver, copies, reason)."""

    tick: int
    links: tuple[tuple[int, int, int, str], ...]


@dataclass(frozen=True)
class NetemSet:
    """A change of loss settings; ``link`` is ``"S:R"`` or ``""`` for the default."""

    link: str
    spec: dict
    clear: bool = False


@dataclass(frozen=True)
class NetemState:
    tick: int
    settings: dict


@dataclass(frozen=True)
class Control:
    command: str  # 'stop'


@dataclass(frozen=True)
class Summary:
    summary: dict


MESSAGES: dict[str, type] = {c.__name__: c for c in
                             (Decision, Command, Poses, Tick, Event, Delivery, NetemSet, NetemState,
                              Control, Summary)}


def _tuplify(v: Any) -> Any:
    if isinstance(v, list):
        return tuple(_tuplify(x) for x in v)
    return v


def to_wire(msg: Any) -> dict:
    d = asdict(msg)
    d["v"] = SCHEMA_VERSION
    d["type"] = type(msg).__name__
    return d


def encode(msg: Any) -> bytes:
    return msgpack.packb(to_wire(msg), use_bin_type=True)


def decode(data: bytes) -> Any:
    """Bytes -> message dataclass; raises MessageError on a bad version, type or field."""
    try:
        m = msgpack.unpackb(data, raw=False, strict_map_key=False)
    except Exception as exc:
        raise MessageError(f"not msgpack: {exc}") from None
    return from_wire(m)


def from_wire(m: Any) -> Any:
    if not isinstance(m, dict) or m.get("v") != SCHEMA_VERSION:
        raise MessageError(f"unknown schema version {m.get('v') if isinstance(m, dict) else None!r}")
    cls = MESSAGES.get(m.get("type"))
    if cls is None:
        raise MessageError(f"unknown message type {m.get('type')!r}")
    names = {f.name for f in fields(cls)}
    try:
        return cls(**{k: (v if k in ("spec", "settings", "summary") else _tuplify(v))
                      for k, v in m.items() if k in names})
    except TypeError as exc:
        raise MessageError(f"{cls.__name__}: {exc}") from None


# --- multi-process runtime (issue 3) ---

@dataclass(frozen=True)
class Inbox:
    """Relay -> one robot: wire packets delivered for ``tick`` (sent at step 5 of that tick).

    Lock-step: exactly one message per receiver and tick with ``final`` set, so the robot knows
    its inbox is complete (FIFO on one key).  Realtime: one message per delivered packet as its
    delay expires, ``final`` unset; whatever has not arrived by the next tick counts as missing.
    """

    tick: int
    receiver: int
    packets: tuple[bytes, ...]
    final: bool = True


@dataclass(frozen=True)
class Withheld:
    """Robot -> relay: no packet for ``tick``; the world did not carry out its motion."""

    tick: int
    robot: int
    reason: str = ""


@dataclass(frozen=True)
class Digest:
    """Robot -> world: a digest of its state and pending packets at the start of ``tick``.

    The joint digest repeating under deterministic settings proves a cycle, the rule
    ``fleet sim`` uses to end a shield-alpha deadlock.
    """

    tick: int
    robot: int
    digest: int


@dataclass(frozen=True)
class Status:
    """World -> supervisor: progress after ``tick`` ticks (drives the progress bar)."""

    tick: int
    arrived: int
    dropped: int
    overrides: int
    min_distance_m: float = float("inf")


MESSAGES.update({c.__name__: c for c in (Inbox, Withheld, Digest, Status)})
