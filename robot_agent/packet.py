"""The packet every robot broadcasts at step 5 of each tick, and the inbox it is received into.

DESIGN.md section 3: ``{sender, tick, current cell, next cell, blocked cells, trajectory cells}``
plus heading, a waiting flag, an arrived flag and a sequence number.  One codec (msgpack) with a
schema version; :func:`decode_packet` rejects anything malformed with :class:`PacketError`, and
:func:`assemble_inbox` applies the completeness contract: only one well-formed packet per other
robot for the expected tick counts; late, duplicated, stale, malformed or unknown-sender packets
count as missing.

The decoder assumes an adversary: a payload over :data:`MAX_PACKET_BYTES` is rejected unread, and
the rest is decoded by msgspec (a pure codec: no I/O) into a typed struct, so every field's type
is checked in one C pass and the error names the field.
"""
from __future__ import annotations

import re
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Annotated, Any

import msgpack
import msgspec

from robot_agent.grid import Cell

SCHEMA_VERSION = 1
MAX_PACKET_BYTES = 1 << 20  # a packet is a few hundred bytes; 1 MiB holds a 170 000-cell path


class PacketError(ValueError):
    """A packet that does not decode to a valid :class:`Packet`."""


@dataclass(frozen=True)
class Packet:
    """What robot ``sender`` tells the others at the end of tick ``tick``."""

    sender: int
    tick: int
    seq: int
    cell: Cell
    heading: int
    next_cell: Cell
    blocked: tuple[Cell, ...] = ()
    path: tuple[Cell, ...] = ()
    waiting: bool = False
    arrived: bool = False

    def to_wire(self) -> dict:
        """The msgpack-ready map (cells flattened to ``[x0, y0, x1, y1, ...]``)."""
        return {"v": SCHEMA_VERSION, "s": self.sender, "k": self.tick, "q": self.seq,
                "c": list(self.cell), "h": self.heading, "n": list(self.next_cell),
                "b": _flat(self.blocked), "t": _flat(self.path), "w": self.waiting, "a": self.arrived}

    @staticmethod
    def from_wire(m: object) -> "Packet":
        """Inverse of :meth:`to_wire`; raises PacketError naming the bad field."""
        if not isinstance(m, dict):
            raise PacketError("packet is not a map")
        try:
            return _packet(msgspec.convert(m, _Wire))
        except msgspec.ValidationError as exc:
            raise _explain(m.get("v"), exc) from None
        except RecursionError:
            raise PacketError("packet nested too deeply") from None


def encode_packet(p: Packet) -> bytes:
    """The one wire codec: msgpack of :meth:`Packet.to_wire`."""
    return msgpack.packb(p.to_wire(), use_bin_type=True)


def decode_packet(data: bytes) -> Packet:
    """Decode wire bytes; raises PacketError on anything that is not a valid packet."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise PacketError(f"packet is not bytes but {type(data).__name__}")
    if len(data) > MAX_PACKET_BYTES:
        raise PacketError(f"oversized packet: {len(data)} bytes, the limit is {MAX_PACKET_BYTES}")
    try:
        return _packet(_DECODER.decode(data))
    except msgspec.ValidationError as exc:
        err = exc
    except (msgspec.DecodeError, ValueError, RecursionError) as exc:
        raise PacketError(f"not msgpack: {exc}") from None
    try:
        v = _HEAD.decode(data).v
    except msgspec.ValidationError:
        raise PacketError("packet is not a map") from None
    except (msgspec.DecodeError, ValueError, RecursionError) as exc:
        raise PacketError(f"not a packet: {exc}") from None
    raise _explain(v, err)


class _Wire(msgspec.Struct, gc=False):
    """The wire map of :meth:`Packet.to_wire`, typed (cells flat, heading 0..3)."""

    v: int
    s: int
    k: int
    q: int
    c: tuple[int, int]
    h: Annotated[int, msgspec.Meta(ge=0, le=3)]
    n: tuple[int, int]
    b: tuple[int, ...]
    t: tuple[int, ...]
    w: bool
    a: bool


class _Head(msgspec.Struct):
    """Only the version of a map (to explain a rejection)."""

    v: Any = None


def _no_ext(code: int, data: memoryview) -> Any:
    raise ValueError(f"msgpack extension type {code} is not allowed")


_DECODER = msgspec.msgpack.Decoder(_Wire, ext_hook=_no_ext)
_HEAD = msgspec.msgpack.Decoder(_Head, ext_hook=_no_ext)


def _packet(w: _Wire) -> Packet:
    if w.v != SCHEMA_VERSION:
        raise PacketError(f"packet schema version {w.v!r}, expected {SCHEMA_VERSION}")
    b, t = w.b, w.t
    if len(b) % 2 or len(t) % 2:
        raise PacketError(f"packet field {'b' if len(b) % 2 else 't'!r} is not a flat list of cells")
    return Packet(w.s, w.k, w.q, w.c, w.h, w.n, tuple(zip(b[0::2], b[1::2])),
                  tuple(zip(t[0::2], t[1::2])), w.w, w.a)


_AT = re.compile(r"^(.*) - at `\$\.([a-z])")
_MISSING_FIELD = re.compile(r"^Object missing required field `(.*)`")


def _explain(v: object, exc: msgspec.ValidationError) -> PacketError:
    """Why a map is not a packet: its version, a missing field or the field of the wrong type."""
    if v != SCHEMA_VERSION or isinstance(v, bool):
        return PacketError(f"packet schema version {v!r}, expected {SCHEMA_VERSION}")
    text = str(exc)
    m = _MISSING_FIELD.match(text)
    if m:
        return PacketError(f"packet field {m.group(1)!r} missing")
    m = _AT.match(text)
    if m:
        return PacketError(f"packet field {m.group(2)!r}: {text}")
    return PacketError(f"packet: {text}")


def _flat(cells: Iterable[Cell]) -> list[int]:
    return [v for c in cells for v in c]


@dataclass(frozen=True)
class Inbox:
    """The packets accepted for one tick and why the others were rejected."""

    packets: dict[int, Packet]
    rejected: tuple[tuple[int | None, str], ...] = ()


def assemble_inbox(me: int, tick: int, roster: Iterable[int],
                   received: Iterable[Packet | bytes]) -> Inbox:
    """Step 1 of the loop: keep, per other robot, its one packet sent at tick ``tick - 1``.

    A sender whose packet for that tick arrives twice counts as missing (DESIGN.md section 3).
    """
    others = set(roster) - {me}
    seen: dict[int, Packet] = {}
    dup: set[int] = set()
    rejected: list[tuple[int | None, str]] = []
    for item in received:
        try:
            p = decode_packet(item) if isinstance(item, (bytes, bytearray)) else item
        except PacketError as exc:
            rejected.append((None, f"malformed: {exc}"))
            continue
        if p.sender not in others:
            rejected.append((p.sender, "unknown sender"))
        elif p.tick != tick - 1:
            rejected.append((p.sender, f"stale: tick {p.tick}, expected {tick - 1}"))
        elif p.sender in seen or p.sender in dup:
            dup.add(p.sender)
            rejected.append((p.sender, "duplicated"))
        else:
            seen[p.sender] = p
    for s in dup:
        seen.pop(s, None)
    return Inbox(seen, tuple(rejected))
