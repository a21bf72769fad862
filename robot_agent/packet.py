"""The packet every robot broadcasts at step 5 of each tick, and the inbox it is received into.

DESIGN.md section 3: ``{sender, tick, current cell, next cell, blocked cells, trajectory cells}``
plus heading, a waiting flag, an arrived flag and a sequence number.  One codec (msgpack) with a
schema version; :func:`decode_packet` rejects anything malformed with :class:`PacketError`, and
:func:`assemble_inbox` applies the completeness contract: only one well-formed packet per other
robot for the expected tick counts; late, duplicated, stale, malformed or unknown-sender packets
count as missing.
"""
from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import msgpack

from robot_agent.grid import Cell

SCHEMA_VERSION = 1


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
        if m.get("v") != SCHEMA_VERSION:
            raise PacketError(f"packet schema version {m.get('v')!r}, expected {SCHEMA_VERSION}")
        try:
            return Packet(sender=_int(m, "s"), tick=_int(m, "k"), seq=_int(m, "q"),
                          cell=_cell(m["c"], "c"), heading=_heading(m),
                          next_cell=_cell(m["n"], "n"), blocked=_cells(m["b"], "b"),
                          path=_cells(m["t"], "t"), waiting=_bool(m, "w"), arrived=_bool(m, "a"))
        except KeyError as exc:
            raise PacketError(f"packet field {exc.args[0]!r} missing") from None


def encode_packet(p: Packet) -> bytes:
    """The one wire codec: msgpack of :meth:`Packet.to_wire`."""
    return msgpack.packb(p.to_wire(), use_bin_type=True)


def decode_packet(data: bytes) -> Packet:
    """Decode wire bytes; raises PacketError on anything that is not a valid packet."""
    try:
        m = msgpack.unpackb(data, raw=False, strict_map_key=False)
    except Exception as exc:  # msgpack raises several unrelated types on garbage
        raise PacketError(f"not msgpack: {exc}") from None
    return Packet.from_wire(m)


def _flat(cells: Iterable[Cell]) -> list[int]:
    return [v for c in cells for v in c]


def _int(m: dict, k: str) -> int:
    v = m[k]
    if not isinstance(v, int) or isinstance(v, bool):
        raise PacketError(f"packet field {k!r} is not an integer")
    return v


def _heading(m: dict) -> int:
    h = _int(m, "h")
    if not 0 <= h <= 3:
        raise PacketError(f"packet field 'h' is not a heading 0..3: {h}")
    return h


def _bool(m: dict, k: str) -> bool:
    v = m[k]
    if not isinstance(v, bool):
        raise PacketError(f"packet field {k!r} is not a boolean")
    return v


def _cell(v: object, k: str) -> Cell:
    if not (isinstance(v, list) and len(v) == 2 and all(isinstance(i, int) and not isinstance(i, bool) for i in v)):
        raise PacketError(f"packet field {k!r} is not a cell [x, y]")
    return (v[0], v[1])


def _cells(v: object, k: str) -> tuple[Cell, ...]:
    if not (isinstance(v, list) and len(v) % 2 == 0
            and all(isinstance(i, int) and not isinstance(i, bool) for i in v)):
        raise PacketError(f"packet field {k!r} is not a flat list of cells")
    return tuple(zip(v[0::2], v[1::2]))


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
