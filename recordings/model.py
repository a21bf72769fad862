"""A recording decoded into the run it describes: metadata, and per tick what every robot did.

:func:`load` reads a file written by ``fleet sim --record`` or the recorder process and indexes
its raw channels by the tick *inside* each message (never by ``log_time``, which is a receive time
in live recordings): decisions and packets per tick and robot, poses and deliveries per tick.
Messages that do not decode are counted, never fatal: a recording of a faulty run must still be
inspectable.  Bad input (missing file, not MCAP, no ``run`` metadata, a truncated file where a
complete one is needed) raises :class:`~fleet.wire.errors.UserError` naming the file.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack

from fleet.wire import keys, protocol
from fleet.wire.errors import UserError
from recordings.reader import McapContents, scan
from robot_agent.grid import Cell, GridMap
from robot_agent.packet import Packet, PacketError, decode_packet

RUN_METADATA = "run"
NOT_SENT = ("withheld", "halted")  # delivery-row reasons of a packet that was never sent
STRING_KEYS = frozenset({"scenario", "shield", "command_line", "source", "created_wall_clock", "prefix",
                         "log_time"})


def decode_meta(raw: dict[str, str]) -> dict[str, Any]:
    """Inverse of :func:`recordings.writer.encode_meta`."""
    out: dict[str, Any] = {}
    for k, v in raw.items():
        if k in STRING_KEYS:
            out[k] = v
            continue
        try:
            out[k] = json.loads(v)
        except ValueError:
            out[k] = v
    return out


def message_tick(topic: str, data: bytes) -> int | None:
    """The tick a raw message belongs to (its ``tick`` field, ``k`` for packets), if it has one."""
    if topic.startswith("foxglove/"):
        return None
    try:
        m = msgpack.unpackb(data, raw=False, strict_map_key=False)
    except Exception:
        return None
    if not isinstance(m, dict):
        return None
    t = m.get("tick", m.get("k"))
    return t if isinstance(t, int) and not isinstance(t, bool) else None


@dataclass
class Recording:
    """One recorded run; see the module docstring."""

    path: Path
    contents: McapContents
    meta: dict[str, Any]
    decisions: dict[int, dict[int, protocol.Decision]] = field(default_factory=dict)
    packets: dict[int, dict[int, tuple[Packet, bytes]]] = field(default_factory=dict)
    poses: dict[int, protocol.Poses] = field(default_factory=dict)
    deliveries: dict[int, list[tuple[int, int, int, str, int]]] = field(default_factory=dict)  # + late
    tick_messages: dict[int, protocol.Tick] = field(default_factory=dict)
    commands: dict[int, dict[int, protocol.Command]] = field(default_factory=dict)
    events: list[protocol.Event] = field(default_factory=list)
    netem: list[protocol.NetemState] = field(default_factory=list)
    withheld: dict[tuple[int, int], str] = field(default_factory=dict)  # (tick, robot) -> why
    summary: dict | None = None
    undecodable: dict[str, int] = field(default_factory=dict)
    duplicates: dict[str, int] = field(default_factory=dict)

    # --- the run's parameters, from the metadata ---
    @property
    def roster(self) -> tuple[int, ...]:
        return tuple(int(r) for r in self.meta.get("robots", ()))

    @property
    def grid(self) -> GridMap:
        """The map, with the recorded metres-to-cell origin (older recordings: the default one)."""
        origin = self.meta.get("origin")
        o = (int(origin[0]), int(origin[1])) if isinstance(origin, (list, tuple)) and len(origin) == 2 else None
        return GridMap.from_rows(list(self.meta["map_rows"]), float(self.meta["grid"]), o)

    @property
    def completeness(self) -> str:
        """The completeness rule of the run; a recording made before it was recorded is 'strict'."""
        return str(self.meta.get("completeness", "strict"))

    @property
    def has_deliveries(self) -> bool:
        """Whether the packets' per-link fates (``relay/delivery``) were recorded."""
        return bool(self.deliveries)

    def news(self, tick: int) -> tuple[dict[int, int], tuple[tuple[int, int, Cell], ...]]:
        """``Tick(tick)``'s halted robots (robot -> k_h) and rejoins (robot, k_r, cell)."""
        t = self.tick_messages.get(tick)
        if t is None:
            return {}, ()
        halted = {int(r): int(kh) for r, kh in t.halted}
        rejoined = tuple((int(r), int(kr), (int(x), int(y))) for r, kr, x, y in t.rejoined)
        return halted, rejoined

    def not_sent(self, tick: int, robot: int) -> str:
        """Why ``robot`` sent no packet at ``tick`` ('' when nothing says so): the runtime's
        ``robot/*/withheld``, or a ``withheld``/``halted`` delivery row."""
        why = self.withheld.get((tick, robot), "")
        if why:
            return why
        for s, _r, copies, reason, _late in self.deliveries.get(tick, ()):
            if s == robot and not copies and reason in NOT_SENT:
                return reason
        return ""

    @property
    def r_d(self) -> float:
        return float(self.meta.get("robot_radius", 0.0704))

    @property
    def e(self) -> float:
        return float(self.meta.get("position_error", 0.02))

    @property
    def starts(self) -> dict[int, tuple[Cell, int]]:
        return {int(k): ((v[0][0], v[0][1]), int(v[1])) for k, v in self.meta.get("starts", {}).items()}

    @property
    def targets(self) -> dict[int, tuple[Cell, int | None]]:
        return {int(k): ((v[0][0], v[0][1]), v[1]) for k, v in self.meta.get("targets", {}).items()}

    @property
    def ticks(self) -> list[int]:
        """The ticks that ran (a ``world/tick`` or a decision), sorted; a ``world/poses`` of the
        state after the last tick is an observation, not a tick."""
        return sorted(set(self.tick_messages) | set(self.decisions))

    def decision_cells(self, tick: int) -> dict[int, Cell]:
        return {i: tuple(d.cell) for i, d in self.decisions.get(tick, {}).items()}

    def pose_cells(self, tick: int) -> dict[int, Cell]:
        p = self.poses.get(tick)
        return {} if p is None else {int(r[0]): (int(r[4]), int(r[5])) for r in p.poses}

    def final_cells(self) -> dict[int, tuple[Cell, int]]:
        """Each robot's state after its last recorded step (the cell and heading its packet reports)."""
        out: dict[int, tuple[Cell, int]] = {}
        for t in sorted(self.packets):
            for i, (p, _) in self.packets[t].items():
                out[i] = (p.cell, p.heading)
        return out

    def paths(self) -> dict[int, list[Cell]]:
        """Each robot's cell sequence over the run (consecutive repeats removed)."""
        seq: dict[int, list[Cell]] = {i: [] for i in self.roster}
        for t in self.ticks:
            cells = self.pose_cells(t) or self.decision_cells(t)
            for i, c in cells.items():
                seq.setdefault(i, [])
                if not seq[i] or seq[i][-1] != c:
                    seq[i].append(c)
        for i, (c, _) in self.final_cells().items():
            s = seq.setdefault(i, [])
            if not s or s[-1] != c:
                s.append(c)
        return seq


def _count(d: dict[str, int], topic: str) -> None:
    d[topic] = d.get(topic, 0) + 1


def load(path: str | Path, allow_truncated: bool = False) -> Recording:
    """Read and decode a recording; see the module docstring for the errors."""
    contents = scan(path)
    path = Path(path)
    if not contents.complete and not allow_truncated:
        raise UserError(str(path), f"truncated MCAP file ({contents.stop_reason}; "
                        f"{len(contents.messages)} messages readable); salvage it with "
                        f"'fleet recover {path} FIXED.mcap'")
    runs = [m for m in contents.metadata if m.name == RUN_METADATA]
    if not runs:
        raise UserError(str(path), "no 'run' metadata record: not a recording of fleet sim or fleet run")
    rec = Recording(path, contents, decode_meta(dict(runs[0].metadata)))
    for k in ("robots", "map_rows", "grid"):
        if k not in rec.meta:
            raise UserError(str(path), f"the 'run' metadata has no {k!r} key")
    check_meta(rec.meta, str(path))
    for m in contents.messages:
        _index(rec, m.topic, m.data)
    return rec


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_cell(v: Any) -> bool:
    return isinstance(v, list) and len(v) == 2 and all(_is_int(x) for x in v)


def _is_state(v: Any, heading_optional: bool) -> bool:
    """``[[x, y], heading]`` (a target's heading may be null)."""
    return (isinstance(v, list) and len(v) == 2 and _is_cell(v[0])
            and (_is_int(v[1]) or (heading_optional and v[1] is None)))


def check_meta(meta: dict[str, Any], where: str) -> None:
    """The 'run' metadata the tools read is of the right shape (metadata records carry no CRC,
    so a corrupt byte there must be one UserError, not a traceback in ``fleet info``)."""
    def bad(key: str, what: str) -> UserError:
        return UserError(where, f"the 'run' metadata's {key!r} is not {what}")
    rows, robots = meta["map_rows"], meta["robots"]
    if not (isinstance(robots, list) and all(_is_int(r) for r in robots)):
        raise bad("robots", "a list of robot ids")
    if not (isinstance(rows, list) and rows and all(isinstance(r, str) and len(r) == len(rows[0]) for r in rows)):
        raise bad("map_rows", "a list of equal-length rows")
    for key, default in (("grid", 0.2), ("robot_radius", 0.0704), ("position_error", 0.02)):
        v = meta.get(key, default)
        if not (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v >= 0):
            raise bad(key, "a finite number of metres")
    if "origin" in meta and not _is_cell(meta["origin"]):
        raise bad("origin", "a cell [x, y]")
    for key, optional in (("starts", False), ("targets", True)):
        v = meta.get(key, {})
        if not (isinstance(v, dict) and all(k.isdigit() and _is_state(s, optional) for k, s in v.items())):
            raise bad(key, "a map of robot id to [[x, y], heading]")
    try:
        GridMap.from_rows(list(rows), float(meta["grid"]))
    except ValueError as exc:
        raise bad("map_rows", f"a map ({exc})") from None


def _delivery_row(r: Any) -> tuple[int, int, int, str, int] | None:
    """(sender, receiver, copies, reason, late); a 4-column row (older recordings) has late 0."""
    try:
        if len(r) not in (4, 5):
            return None
        late = int(r[4]) if len(r) == 5 else 0
        return (int(r[0]), int(r[1]), int(r[2]), str(r[3]), late)
    except (TypeError, ValueError):
        return None


def _index(rec: Recording, topic: str, data: bytes) -> None:
    if topic.startswith("foxglove/"):
        return  # derived channels
    if topic == keys.PACKET:
        try:
            p = decode_packet(data)
        except PacketError:
            _count(rec.undecodable, topic)
            return
        per = rec.packets.setdefault(p.tick, {})
        if p.sender in per:
            _count(rec.duplicates, topic)
        else:
            per[p.sender] = (p, data)
        return
    try:
        msg = protocol.decode(data)
    except protocol.MessageError:
        _count(rec.undecodable, topic)
        return
    if isinstance(msg, protocol.Decision):
        per_d = rec.decisions.setdefault(msg.tick, {})
        if msg.robot in per_d:
            _count(rec.duplicates, topic)
        else:
            per_d[msg.robot] = msg
    elif isinstance(msg, protocol.Poses):
        rec.poses.setdefault(msg.tick, msg)
    elif isinstance(msg, protocol.Tick):
        rec.tick_messages.setdefault(msg.tick, msg)
    elif isinstance(msg, protocol.Delivery):
        if msg.tick in rec.deliveries:  # the first one counts, as for the world: a relay that outlived
            _count(rec.duplicates, topic)  # its router re-sends it, a restarted one closes it again
            return
        rows = rec.deliveries.setdefault(msg.tick, [])
        for r in msg.links:
            row = _delivery_row(r)
            if row is None:
                _count(rec.undecodable, topic)
            else:
                rows.append(row)
    elif isinstance(msg, protocol.Command):
        rec.commands.setdefault(msg.tick, {}).setdefault(msg.robot, msg)
    elif isinstance(msg, protocol.Event):
        rec.events.append(msg)
    elif isinstance(msg, protocol.NetemState):
        rec.netem.append(msg)
    elif isinstance(msg, protocol.Summary):
        rec.summary = dict(msg.summary)
    elif type(msg).__name__ == "Withheld":  # runtime: the motion did not happen, no packet sent
        rec.withheld[(msg.tick, msg.robot)] = msg.reason
