"""The wire messages besides the robot packet: frozen dataclasses, one msgpack codec, a version.

Every message encodes as a msgpack map ``{"v": SCHEMA_VERSION, "type": NAME, ...fields}``.
:func:`decode` assumes an adversary on the bus: a payload over :data:`MAX_MESSAGE_BYTES` is
rejected unread, and the rest is decoded by msgspec against the dataclass annotations (a tagged
union of typed structs built from them), so every field is checked in one C pass: ints are ints
(never bools), tuples have their arity, cells are pairs of ints, strings are strings, the
free-form dicts are string-keyed maps, and the floats that describe the world are finite.  Any
failure is a :class:`MessageError` naming the message type and the field.  The robot packet
itself is :class:`robot_agent.packet.Packet` with its own compact codec.
"""
from __future__ import annotations

import math
import re
from collections.abc import Callable
from dataclasses import MISSING, dataclass, fields
from typing import Any, NamedTuple, TypedDict, Union, get_type_hints

import msgpack
import msgspec

from robot_agent.packet import decode_packet

SCHEMA_VERSION = 1
TICK_SLACK = 8  # how far from a receiver's tick a robot's message may be: further is forged or stale


MAX_MESSAGE_BYTES = 8 << 20  # the largest message: a long run's Summary (paths) or a big Delivery


class MessageError(ValueError):
    """Bytes that do not decode to a known message (the text names the type and the field)."""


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


TICK_S_MIN, TICK_S_MAX = 0.01, 10.0  # the realtime tick periods a TickPeriod may carry (seconds)


@dataclass(frozen=True)
class TickPeriod:
    """The realtime tick period ``tick_s`` (seconds, finite, within TICK_S_MIN..TICK_S_MAX).

    On ``fleet/tick_s`` a request (the live view's ``run/tick_s``; ``tick``: the newest tick the
    sender saw); on ``world/tick_s`` the world's answer: the period in force from tick ``tick``,
    where it was installed (the relay's late-packet deadline follows it there)."""

    tick: int
    tick_s: float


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


@dataclass(frozen=True)
class Rejoin:
    """Robot -> world: a restarted (or reconnected) controller asks to rejoin (docs/semantics.md 3b).

    ``nonce`` names the request: the world grants each one once, so a request repeated until the
    robot sees itself rejoined never rejoins it twice."""

    robot: int
    nonce: int


RELAY_GONE = "relay gone"  # Missed's reason when the world saw the relay's token go and come back


@dataclass(frozen=True)
class Missed:
    """World -> relay: tick ``tick`` goes on without these robots' packets (their command missed
    it, they are gone, or the relay restarted); a row without a packet gets ``reason``.  With
    ``RELAY_GONE`` for the tick whose delivery the world awaits, a relay that survived (the router
    died with its delivery in flight) sends that delivery again; a restarted one closes it blind."""

    tick: int
    robots: tuple[int, ...]
    reason: str = "withheld"


@dataclass(frozen=True)
class Rejected:
    """A component's authentication tally so far (fleet.wire.auth): messages rejected per reason,
    and the identical copies the relay's duplication made (counted apart: not an attack)."""

    component: str
    tick: int
    counts: dict[str, int]
    duplicates: int = 0
    final: bool = False  # the last tally of this process, put as it stops (the supervisor waits for it)
    incarnation: int = 0  # the process's seal start (random per process): a new one is a restart; 0 unknown


@dataclass(frozen=True)
class Flushed:
    """Recorder -> world: every message of ticks up to ``tick`` is written and flushed to the OS
    (``--fsync``: the disk).  Sent when ``Tick(tick + 1)`` closes that tick's chunk; the world
    holds tick k while a live recorder's newest ``tick`` is < k - ``--record-lag``."""

    tick: int


# --- the codec ------------------------------------------------------------------------------

MESSAGES: dict[str, type] = {c.__name__: c for c in
                             (Tick, Poses, Event, Status, Decision, Command, Withheld, Digest, Inbox,
                              Delivery, NetemSet, NetemState, Control, Summary, Rejected,
                              Rejoin, Missed, TickPeriod, Flushed)}


_FIELDS: dict[type, tuple[str, ...]] = {}


def _names(cls: type) -> tuple[str, ...]:
    names = _FIELDS.get(cls)
    if names is None:
        names = _FIELDS[cls] = tuple(f.name for f in fields(cls))
    return names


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


# --- typed decoding -------------------------------------------------------------------------

class _LinkSettings(TypedDict, total=False):
    """One link's loss settings as ``LinkSpec.to_dict`` writes them."""

    drop: float
    ge: Union[list[float], None]
    delay_s: float
    jitter_s: float
    duplicate: float


class _NetemSettings(TypedDict, total=False):
    """``LossNetwork.describe()``: the default link and the per-link (``"S:R"``) overrides."""

    default: _LinkSettings
    links: dict[str, _LinkSettings]


_SPEC = dict[str, Union[float, list[float], None]]  # a NetemSet's fields (unknown names kept:
                                                     # netem.settings names them in its error)
# Where the dataclass annotation is looser than what the wire must hold.
_WIRE_TYPES: dict[str, dict[str, Any]] = {
    "Delivery": {"links": tuple[tuple[int, int, int, str, int], ...]},
    "NetemSet": {"spec": _SPEC},
    "NetemState": {"settings": _NetemSettings},
    "Summary": {"summary": dict[str, Any]},
}
_LEGACY_DELIVERY = {"links": tuple[tuple[int, int, int, str], ...]}  # older recordings: no late


def _wire_struct(cls: type, overrides: dict[str, Any]) -> type:
    """A msgspec struct with ``cls``'s fields and annotations plus ``v``, tagged ``type``."""
    hints = get_type_hints(cls)
    spec: list[tuple] = [("v", int)]
    for f in fields(cls):
        tp = overrides.get(f.name, hints[f.name])
        spec.append((f.name, tp) if f.default is MISSING else (f.name, tp, f.default))
    return msgspec.defstruct(f"{cls.__name__}Wire", spec, kw_only=True, tag_field="type",
                             tag=cls.__name__)


_WIRE: dict[type, type] = {_wire_struct(c, _WIRE_TYPES.get(n, {})): c for n, c in MESSAGES.items()}
_UNION = Union[tuple(_WIRE)]  # type: ignore[valid-type]
_LEGACY = _wire_struct(Delivery, _LEGACY_DELIVERY)
_WIRE[_LEGACY] = Delivery


class _Head(msgspec.Struct):
    """Only the version and the type of a map (to explain a rejection)."""

    v: Any = None
    type: Any = None


def _no_ext(code: int, data: memoryview) -> Any:
    raise ValueError(f"msgpack extension type {code} is not allowed")


_DECODER = msgspec.msgpack.Decoder(_UNION, ext_hook=_no_ext)
_HEAD = msgspec.msgpack.Decoder(_Head, ext_hook=_no_ext)
_LEGACY_DECODER = msgspec.msgpack.Decoder(_LEGACY, ext_hook=_no_ext)
_NOT_PARSED = (msgspec.DecodeError, ValueError, RecursionError)  # garbage, ext, too deep


def decode(data: bytes) -> Any:
    """Bytes -> message dataclass; raises MessageError on oversized or malformed bytes, a bad
    version or type, or a field of the wrong type (named in the message)."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise MessageError(f"not bytes but {type(data).__name__}")
    if len(data) > MAX_MESSAGE_BYTES:
        raise MessageError(f"oversized: {len(data)} bytes, the limit is {MAX_MESSAGE_BYTES}")
    try:
        return _build(_DECODER.decode(data))
    except msgspec.ValidationError as exc:
        err = exc
    except _NOT_PARSED as exc:
        raise MessageError(f"not msgpack: {exc}") from None
    try:
        head = _HEAD.decode(data)
    except msgspec.ValidationError:
        raise MessageError("not a message: expected a msgpack map") from None
    except _NOT_PARSED as exc:
        raise MessageError(f"not a message: {exc}") from None
    return _rejected(head.v, head.type, err, lambda: _LEGACY_DECODER.decode(data))


def from_wire(m: Any) -> Any:
    """A decoded map -> message dataclass, with the checks of :func:`decode`."""
    try:
        return _build(msgspec.convert(m, _UNION))
    except msgspec.ValidationError as exc:
        head = m if isinstance(m, dict) else {}
        return _rejected(head.get("v"), head.get("type"), exc, lambda: msgspec.convert(m, _LEGACY))
    except RecursionError:
        raise MessageError("not a message: nested too deeply") from None


def _rejected(v: Any, name: Any, exc: msgspec.ValidationError, legacy: Any) -> Any:
    """Why a map is not a message: the version, the type or the field (a 4-column Delivery of an
    older recording still decodes, through ``legacy``)."""
    if v != SCHEMA_VERSION or isinstance(v, bool):
        raise MessageError(f"unknown schema version {v!r}")
    if not isinstance(name, str) or name not in MESSAGES:
        raise MessageError(f"unknown message type {name!r}")
    if name == "Delivery":
        try:
            return _build(legacy())
        except (msgspec.ValidationError, RecursionError):
            pass
    raise MessageError(f"{name}: {_field_text(exc)}")


_AT = re.compile(r"^(.*?) - at `(key` in `)?\$\.?(.*)`$")
_MISSING_FIELD = re.compile(r"^Object missing required field `(.*)`")


def _field_text(exc: msgspec.ValidationError) -> str:
    """msgspec's "Expected `int`, got `str` - at `$.tick`" as "field 'tick': expected `int`, ..."."""
    text = str(exc)
    m = _MISSING_FIELD.match(text)
    if m:
        return f"field {m.group(1)!r} missing"
    m = _AT.match(text)
    if m:
        what, key, path = m.groups()
        return f"field {path!r}{' (a key)' if key else ''}: {what[:1].lower()}{what[1:]}"
    return text


def _build(wire: Any) -> Any:
    """The dataclass of a decoded wire struct, after the checks its annotations cannot say."""
    cls = _WIRE[type(wire)]
    if wire.v != SCHEMA_VERSION:
        raise MessageError(f"unknown schema version {wire.v!r}")
    msg = cls(*msgspec.structs.astuple(wire)[1:])
    check = _CHECKS.get(cls)
    if check is not None:
        check(msg)
    return msg


# --- what the annotations cannot say: the floats that describe the world are finite ---------

def _finite(name: str, field: str, *values: float) -> None:
    for x in values:
        if not math.isfinite(x):
            raise MessageError(f"{name}: field {field!r}: not a finite number: {x!r}")


def _check_poses(m: Poses) -> None:
    _finite("Poses", "sim_time", m.sim_time)
    isfinite = math.isfinite
    for i, r in enumerate(m.poses):
        if not (isfinite(r[1]) and isfinite(r[2]) and isfinite(r[3])):
            raise MessageError(f"Poses: field 'poses[{i}]': not a finite pose {r[1:4]!r}")


def _check_tick(m: Tick) -> None:
    _finite("Tick", "sim_time", m.sim_time)


def _check_status(m: Status) -> None:
    if math.isnan(m.min_distance_m):  # inf: no two robots yet
        raise MessageError("Status: field 'min_distance_m': not a number")


def _check_link(name: str, field: str, d: dict) -> None:
    for k, x in d.items():
        _finite(name, f"{field}.{k}", *(x if isinstance(x, list) else () if x is None else (x,)))


def _check_netem_set(m: NetemSet) -> None:
    _check_link("NetemSet", "spec", m.spec)


def _check_netem_state(m: NetemState) -> None:
    _check_link("NetemState", "settings.default", m.settings.get("default", {}))
    for link, d in m.settings.get("links", {}).items():
        _check_link("NetemState", f"settings.links.{link}", d)


def _check_tick_period(m: TickPeriod) -> None:
    _finite("TickPeriod", "tick_s", m.tick_s)
    if not TICK_S_MIN <= m.tick_s <= TICK_S_MAX:
        raise MessageError(f"TickPeriod: field 'tick_s': {m.tick_s!r} s is outside {TICK_S_MIN:g}..{TICK_S_MAX:g} s")


_CHECKS: dict[type, Any] = {Poses: _check_poses, Tick: _check_tick, Status: _check_status,
                            NetemSet: _check_netem_set, NetemState: _check_netem_state,
                            TickPeriod: _check_tick_period}


# --- one decode per payload, for the cores of one process -----------------------------------

SHAREABLE: frozenset[type] = frozenset({Tick, Poses, Event, Status, Decision, Command, Withheld, Digest,
                                        Inbox, Delivery, Control, Rejoin, Missed, TickPeriod, Flushed})
"""The messages whose every field is immutable (numbers, strings, tuples): one decoded object may
serve several readers.  ``Summary``, ``NetemSet``, ``NetemState`` and ``Rejected`` hold dicts."""


class Decoding(NamedTuple):
    """How a node core turns bytes into messages: ``message`` as :func:`decode` and ``packet`` as
    :func:`robot_agent.packet.decode_packet`, with the same results and the same errors."""

    message: Callable[[bytes], Any]
    packet: Callable[[bytes], Any]


PLAIN = Decoding(decode, decode_packet)  # one core per process (every Zenoh driver): decode each time


class _Generations:
    """Two generations of at most ``cap`` entries: when the newer fills, the older is dropped."""

    __slots__ = ("cap", "new", "old")

    def __init__(self, cap: int) -> None:
        self.cap, self.new, self.old = cap, {}, {}

    def get(self, data: bytes) -> Any:
        got = self.new.get(data)
        if got is None:
            got = self.old.get(data)
            if got is not None:
                self.put(data, got)  # still read: it moves up
        return got

    def put(self, data: bytes, value: Any) -> None:
        if len(self.new) >= self.cap:
            self.old, self.new = self.new, {}
        self.new[data] = value


class DecodeMemo:
    """Decoded payloads by their exact bytes, shared by the cores of one process.

    Why: in the in-memory fleet every robot core reads each ``Poses``, each ``Tick`` and every
    other robot's packet, so N cores decoded each payload N times (most of the in-memory run's
    cost over :class:`fleet.runtime.sim.FleetSim`).  A decoded message or packet is a frozen
    dataclass of immutable values, so one object serves every reader, and what each core computes
    is unchanged.  Only successes are kept: a malformed payload is decoded, and rejected with its
    own error, every time.  Only :data:`SHAREABLE` messages and payloads of at most
    ``max_payload`` bytes are kept, in two generations of at most ``max_entries`` each.
    """

    def __init__(self, max_entries: int = 2048, max_payload: int = 64 << 10) -> None:
        if max_entries < 1:
            raise ValueError(f"max_entries must be positive, got {max_entries}")
        self.max_payload = max_payload
        self._messages, self._packets = _Generations(max_entries), _Generations(max_entries)
        self.hits = self.misses = 0

    def decoding(self) -> Decoding:
        """This memo as a core's :class:`Decoding`."""
        return Decoding(self.message, self.packet)

    def message(self, data: bytes) -> Any:
        """:func:`decode`, once per distinct payload."""
        got = self._messages.new.get(data) if type(data) is bytes else None  # the hot path: a hit
        if got is None:
            return self._get(self._messages, data, decode)
        self.hits += 1
        return got

    def packet(self, data: bytes) -> Any:
        """:func:`robot_agent.packet.decode_packet`, once per distinct payload."""
        got = self._packets.new.get(data) if type(data) is bytes else None
        if got is None:
            return self._get(self._packets, data, decode_packet)
        self.hits += 1
        return got

    def _get(self, memo: _Generations, data: bytes, fn: Callable[[bytes], Any]) -> Any:
        if type(data) is not bytes or len(data) > self.max_payload:
            return fn(data)
        got = memo.get(data)
        if got is not None:
            self.hits += 1
            return got
        self.misses += 1
        got = fn(data)  # raises on a malformed payload: nothing is kept
        if fn is not decode or type(got) in SHAREABLE:
            memo.put(data, got)
        return got
