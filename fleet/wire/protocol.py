"""The wire messages besides the robot packet: frozen dataclasses, one msgpack codec, a version.

Every message encodes as a msgpack map ``{"v": SCHEMA_VERSION, "type": NAME, ...fields}``;
:func:`decode` checks the version and the type and rebuilds the dataclass (tuples for lists).
The robot packet itself is :class:`robot_agent.packet.Packet` with its own compact codec.
"""
from __future__ import annotations

from dataclasses import dataclass, fields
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
    inbox: tuple[int, ...]           # senders whose packet was accepted (strict: for tick - 1;
                                     # reach: that updated the memory)
    rejected: int = 0                # packets rejected (late, duplicated, stale, malformed)
    received: tuple[tuple[int, int], ...] = ()      # (sender, tick) of every packet received
    rejections: tuple[tuple[int, str], ...] = ()    # (sender or -1, reason) of each rejection
    stale: bool = False              # held only by stale reach sets (waiting for news)
    full_knowledge: bool = True      # every other robot's packet of tick - 1 was held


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
    """The world starts ``tick``; it names the robots it halted and rejoined (docs/semantics.md 3b)."""

    tick: int
    sim_time: float = 0.0
    halted: tuple[tuple[int, int], ...] = ()               # (robot, k_h)
    rejoined: tuple[tuple[int, int, int, int], ...] = ()   # (robot, k_r, cell x, cell y)


@dataclass(frozen=True)
class Event:
    tick: int
    kind: str
    robots: tuple[int, ...]
    cells: tuple[tuple[int, int], ...] = ()
    detail: str = ""


@dataclass(frozen=True)
class Delivery:
    """The fate of every packet sent at ``tick``: rows (sender, receiver, copies, reason[, late]).

    ``late`` (0 when absent) is how many ticks after tick + 1 the copies arrive: a late packet
    kept under the ``reach`` rule arrives in the inbox of tick ``tick + 1 + late``.
    """

    tick: int
    links: tuple[tuple, ...]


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


# --- the codec ------------------------------------------------------------------------------

MESSAGES: dict[str, type] = {c.__name__: c for c in
                             (Tick, Poses, Event, Status, Decision, Command, Withheld, Digest, Inbox,
                              Delivery, NetemSet, NetemState, Control, Summary)}


_FIELDS: dict[type, tuple[str, ...]] = {}
_DICT_TYPES = {"NetemSet", "NetemState", "Summary"}  # free-form dict fields keep their lists


def _names(cls: type) -> tuple[str, ...]:
    names = _FIELDS.get(cls)
    if names is None:
        names = _FIELDS[cls] = tuple(f.name for f in fields(cls))
    return names


def _tuplify(v: Any) -> Any:
    if isinstance(v, list):
        return tuple(_tuplify(x) for x in v)
    return v


def to_wire(msg: Any) -> dict:
    """The msgpack-ready map: the fields in declaration order, then ``v`` and ``type``.

    Fields hold plain values, tuples or dicts, so a shallow map is enough (no ``asdict`` deep
    copy: on the runtime's hot path a 380-row Delivery is encoded every tick).
    """
    m = {n: getattr(msg, n) for n in _names(type(msg))}
    m["v"] = SCHEMA_VERSION
    m["type"] = type(msg).__name__
    return m


def encode(msg: Any) -> bytes:
    return msgpack.packb(to_wire(msg), use_bin_type=True)


def decode(data: bytes) -> Any:
    """Bytes -> message dataclass; raises MessageError on a bad version, type or field."""
    try:
        m = msgpack.unpackb(data, raw=False, strict_map_key=False, use_list=False)
    except Exception as exc:
        raise MessageError(f"not msgpack: {exc}") from None
    if isinstance(m, dict) and m.get("type") in _DICT_TYPES:
        m = msgpack.unpackb(data, raw=False, strict_map_key=False)  # dict fields keep lists
    return from_wire(m)


def from_wire(m: Any) -> Any:
    """A decoded map -> message dataclass (lists become tuples except in free-form dicts)."""
    if not isinstance(m, dict) or m.get("v") != SCHEMA_VERSION:
        raise MessageError(f"unknown schema version {m.get('v') if isinstance(m, dict) else None!r}")
    cls = MESSAGES.get(m.get("type"))
    if cls is None:
        raise MessageError(f"unknown message type {m.get('type')!r}")
    free = cls.__name__ in _DICT_TYPES
    try:
        return cls(**{k: (m[k] if free else _tuplify(m[k])) for k in _names(cls) if k in m})
    except TypeError as exc:
        raise MessageError(f"{cls.__name__}: {exc}") from None
