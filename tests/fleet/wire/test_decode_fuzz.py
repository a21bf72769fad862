"""Fuzzing every wire decoder: only MessageError / PacketError ever escapes, and what decodes is
typed as the dataclass annotations say.

An adversary on the bus sends arbitrary bytes, maps with the right type tag and a field of the
wrong type (``{"v": 1, "type": "Tick", "tick": "x"}`` killed the relay and every robot before
the decoder was typed), and oversized payloads.  Every decoder of ``protocol.MESSAGES`` and
``decode_packet`` must reject each with its own error, and valid messages must still round-trip.
The type oracle here (:func:`conforms`) is written independently of the codec.
"""
from __future__ import annotations

import math
import types
import typing
from dataclasses import fields
from typing import Any, Union, get_type_hints

import msgpack
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fleet.wire import protocol
from robot_agent.packet import MAX_PACKET_BYTES, Packet, PacketError, decode_packet, encode_packet

NAMES = sorted(protocol.MESSAGES)
I64 = st.integers(-(2 ** 63), 2 ** 63 - 1)
FINITE = st.floats(allow_nan=False, allow_infinity=False)
SCALARS = st.one_of(st.none(), st.booleans(), I64, st.floats(), st.text(max_size=8), st.binary(max_size=8))
ANY_VALUE = st.recursive(SCALARS, lambda inner: st.one_of(
    st.lists(inner, max_size=4), st.dictionaries(st.one_of(st.text(max_size=4), I64), inner, max_size=4)),
    max_leaves=12)
JSONISH = st.recursive(st.one_of(st.none(), st.booleans(), I64, FINITE, st.text(max_size=8)),
                       lambda inner: st.one_of(st.lists(inner, max_size=3),
                                               st.dictionaries(st.text(max_size=4), inner, max_size=3)),
                       max_leaves=8)
LINK = st.fixed_dictionaries({}, optional={"drop": FINITE, "delay_s": FINITE, "jitter_s": FINITE,
                                           "duplicate": FINITE,
                                           "ge": st.one_of(st.none(), st.lists(FINITE, min_size=4, max_size=4))})
# the free-form fields, and the Delivery rows, whose annotations say less than the wire holds
SPECIAL = {
    ("Delivery", "links"): st.lists(st.tuples(I64, I64, I64, st.text(max_size=6), I64), max_size=6).map(tuple),
    ("NetemSet", "spec"): LINK,
    ("NetemState", "settings"): st.fixed_dictionaries({"default": LINK,
                                                       "links": st.dictionaries(st.text(max_size=4), LINK,
                                                                                max_size=2)}),
    ("Summary", "summary"): st.dictionaries(st.text(max_size=6), JSONISH, max_size=4),
    ("Status", "min_distance_m"): st.one_of(FINITE, st.just(math.inf)),
    ("TickPeriod", "tick_s"): st.floats(protocol.TICK_S_MIN, protocol.TICK_S_MAX),  # else rejected
}


def strategy_of(tp: Any) -> st.SearchStrategy:
    """Values of annotation ``tp`` that the wire can carry (64-bit ints, finite floats)."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if tp is bool:
        return st.booleans()
    if tp is int:
        return I64
    if tp is float:
        return FINITE
    if tp is str:
        return st.text(max_size=10)
    if tp is bytes:
        return st.binary(max_size=20)
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return st.lists(strategy_of(args[0]), max_size=5).map(tuple)
        return st.tuples(*(strategy_of(a) for a in args))
    if origin is dict:
        return st.dictionaries(strategy_of(args[0]), strategy_of(args[1]), max_size=4)
    raise AssertionError(f"no strategy for {tp!r} (a new message: add it to SPECIAL)")


def messages(name: str) -> st.SearchStrategy:
    cls = protocol.MESSAGES[name]
    hints = get_type_hints(cls)
    return st.builds(cls, **{f.name: SPECIAL[(name, f.name)] if (name, f.name) in SPECIAL
                             else strategy_of(hints[f.name]) for f in fields(cls)})


def conforms(value: Any, tp: Any) -> bool:
    """Whether ``value`` is of annotation ``tp`` (ints never bools, tuples of their arity)."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if tp is Any:
        return True
    if tp is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if tp is float:
        return isinstance(value, float)
    if tp in (bool, str, bytes, dict):
        return isinstance(value, tp)
    if tp is tuple:
        return isinstance(value, tuple)
    if origin in (Union, types.UnionType):
        return any(conforms(value, a) for a in args)
    if origin is tuple:
        if not isinstance(value, tuple):
            return False
        if len(args) == 2 and args[1] is Ellipsis:
            return all(conforms(v, args[0]) for v in value)
        return len(value) == len(args) and all(conforms(v, a) for v, a in zip(value, args))
    if origin is dict:
        return isinstance(value, dict) and all(conforms(k, args[0]) and conforms(v, args[1])
                                               for k, v in value.items())
    raise AssertionError(f"no check for {tp!r}")


def well_typed(msg: Any) -> bool:
    """Every field as annotated; a Delivery's rows (sender, receiver, copies, reason[, late])."""
    cls = type(msg)
    hints = get_type_hints(cls)
    if not all(conforms(getattr(msg, f.name), hints[f.name]) for f in fields(cls)):
        return False
    if isinstance(msg, protocol.Delivery):
        return all(conforms(r, tuple[int, int, int, str, int]) or conforms(r, tuple[int, int, int, str])
                   for r in msg.links)
    if isinstance(msg, protocol.Poses):
        return all(math.isfinite(x) for r in msg.poses for x in r[1:4]) and math.isfinite(msg.sim_time)
    return True


def wire_map(msg: Any) -> dict:
    return msgpack.unpackb(protocol.encode(msg), raw=False, strict_map_key=False)


# --- arbitrary bytes ------------------------------------------------------------------------

@settings(max_examples=400)
@given(st.binary(max_size=200))
def test_arbitrary_bytes_raise_only_message_error(data: bytes) -> None:
    try:
        msg = protocol.decode(data)
    except protocol.MessageError:
        return
    assert type(msg) in protocol.MESSAGES.values() and well_typed(msg)


@settings(max_examples=400)
@given(st.binary(max_size=200))
def test_arbitrary_bytes_raise_only_packet_error(data: bytes) -> None:
    try:
        p = decode_packet(data)
    except PacketError:
        return
    assert isinstance(p, Packet)


@settings(max_examples=300)
@given(ANY_VALUE)
def test_arbitrary_msgpack_values_raise_only_message_error(value: Any) -> None:
    data = msgpack.packb(value, use_bin_type=True)
    with pytest.raises(protocol.MessageError):
        protocol.decode(data)
    with pytest.raises(PacketError):
        decode_packet(data)


# --- the right type tag, a field of the wrong type ------------------------------------------

@pytest.mark.parametrize("name", NAMES)
@settings(max_examples=60, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_a_wrong_typed_field_is_rejected_or_still_typed(name: str, data: st.DataObject) -> None:
    """Replace one field of a valid message by any value: either MessageError naming the type,
    or a message whose every field is of its annotated type."""
    m = wire_map(data.draw(messages(name)))
    field = data.draw(st.sampled_from([f.name for f in fields(protocol.MESSAGES[name])]))
    m[field] = data.draw(ANY_VALUE)
    try:
        msg = protocol.decode(msgpack.packb(m, use_bin_type=True))
    except protocol.MessageError as exc:
        assert str(exc).startswith(f"{name}: field ") or "not msgpack" in str(exc)
        return
    assert type(msg) is protocol.MESSAGES[name] and well_typed(msg)


@pytest.mark.parametrize("name", NAMES)
@settings(max_examples=5, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_every_field_of_the_wrong_type_names_the_message_and_the_field(name: str, data) -> None:
    cls = protocol.MESSAGES[name]
    hints = get_type_hints(cls)
    example = data.draw(messages(name))
    for f in fields(cls):
        bad: Any = "x" if hints[f.name] is not str else 7
        m = {**wire_map(example), f.name: bad}
        with pytest.raises(protocol.MessageError, match=f"^{name}: field '{f.name}"):
            protocol.decode(msgpack.packb(m, use_bin_type=True))


def test_the_tick_that_killed_the_fleet_is_a_named_rejection() -> None:
    data = msgpack.packb({"v": 1, "type": "Tick", "tick": "x"})
    with pytest.raises(protocol.MessageError, match="^Tick: field 'tick': expected `int`, got `str`"):
        protocol.decode(data)


@pytest.mark.parametrize("m, why", [
    ({"v": 1, "type": "Command", "tick": True, "robot": 1, "input": 0}, "Command: field 'tick'"),
    ({"v": 1, "type": "Poses", "tick": 1, "poses": [[1, 0.0, 0.0, 0.0, 1, 1]]}, "Poses: field 'poses"),
    ({"v": 1, "type": "Poses", "tick": 1, "poses": [[1, float("nan"), 0.0, 0.0, 1, 1, 0]]}, "finite"),
    ({"v": 1, "type": "Tick", "tick": 1, "sim_time": float("inf")}, "Tick: field 'sim_time'"),
    ({"v": 1, "type": "Tick", "tick": 1, "halted": [[1, 2, 3]]}, "Tick: field 'halted"),
    ({"v": 1, "type": "Event", "tick": 1, "kind": "x", "robots": [1], "cells": [[1, "2"]]}, "cells"),
    ({"v": 1, "type": "Inbox", "tick": 1, "receiver": 1, "packets": ["not bytes"]}, "packets"),
    ({"v": 1, "type": "NetemState", "tick": 1, "settings": {"default": []}}, "settings"),
    ({"v": 1, "type": "NetemSet", "link": "", "spec": {"drop": "x"}}, "spec"),
    ({"v": 1, "type": "NetemSet", "link": "", "spec": {"drop": float("nan")}}, "finite"),
    ({"v": 1, "type": "Summary", "summary": [1, 2]}, "Summary: field 'summary'"),
    ({"v": 1, "type": "Delivery", "tick": 1, "links": [[1, 2, 1]]}, "Delivery: field 'links"),
    ({"v": 1, "type": "Control"}, "Control: field 'command' missing"),
    ({"v": True, "type": "Control", "command": "stop"}, "schema version"),
    ({"v": 1, "type": ["Tick"], "tick": 1}, "unknown message type"),
])
def test_typical_attacks_are_named(m: dict, why: str) -> None:
    with pytest.raises(protocol.MessageError, match=why):
        protocol.decode(msgpack.packb(m, use_bin_type=True))


def test_extension_types_and_deep_nesting_are_rejected() -> None:
    ext = msgpack.packb({"v": 1, "type": "Summary", "summary": {"a": msgpack.ExtType(5, b"x")}})
    nested = b"\x83\xa1v\x01\xa4type\xa7Summary\xa7summary\x81\xa1a" + b"\x91" * 200_000 + b"\xc0"
    for data in (ext, nested):
        with pytest.raises(protocol.MessageError):
            protocol.decode(data)
    with pytest.raises(PacketError):
        decode_packet(b"\x81\xa1v" + b"\x91" * 200_000 + b"\xc0")


def test_a_four_column_delivery_of_an_older_recording_still_decodes() -> None:
    msg = protocol.Delivery(3, ((1, 2, 1, ""), (2, 1, 0, "loss")))
    assert protocol.decode(protocol.encode(msg)) == msg


# --- oversized ----------------------------------------------------------------------------

def test_an_oversized_message_is_rejected_unread() -> None:
    """One byte over the limit: 'oversized', although the bytes are a valid Summary."""
    pad = "x" * protocol.MAX_MESSAGE_BYTES
    data = protocol.encode(protocol.Summary({"pad": pad}))
    assert len(data) > protocol.MAX_MESSAGE_BYTES
    with pytest.raises(protocol.MessageError, match="oversized"):
        protocol.decode(data)
    ok = protocol.encode(protocol.Summary({"pad": "x" * (protocol.MAX_MESSAGE_BYTES - 100)}))
    assert len(ok) <= protocol.MAX_MESSAGE_BYTES and protocol.decode(ok).summary["pad"][0] == "x"


def test_an_oversized_packet_is_rejected_unread() -> None:
    path = tuple((i % 1000, i // 1000) for i in range(MAX_PACKET_BYTES // 4))
    data = encode_packet(Packet(1, 0, 0, (0, 0), 0, (1, 0), (), path))
    assert len(data) > MAX_PACKET_BYTES
    with pytest.raises(PacketError, match="oversized"):
        decode_packet(data)


@pytest.mark.parametrize("bad", ["a str", 42, None, [b"x"]])
def test_a_payload_that_is_not_bytes_is_rejected(bad: Any) -> None:
    with pytest.raises(protocol.MessageError):
        protocol.decode(bad)
    with pytest.raises(PacketError):
        decode_packet(bad)


# --- the packet's fields -------------------------------------------------------------------

PACKET_FIELDS = ("v", "s", "k", "q", "c", "h", "n", "b", "t", "w", "a")


@settings(max_examples=300)
@given(st.sampled_from(PACKET_FIELDS), ANY_VALUE)
def test_a_wrong_typed_packet_field_is_rejected_or_still_typed(field: str, value: Any) -> None:
    m = Packet(2, 7, 7, (1, 2), 1, (1, 3), ((4, 4),), ((1, 3), (1, 4))).to_wire()
    m[field] = value
    try:
        p = decode_packet(msgpack.packb(m, use_bin_type=True))
    except PacketError as exc:
        assert repr(field) in str(exc) or "version" in str(exc) or "not msgpack" in str(exc)
        return
    assert conforms(p.sender, int) and conforms(p.tick, int) and conforms(p.seq, int)
    assert conforms(p.cell, tuple[int, int]) and conforms(p.next_cell, tuple[int, int])
    assert conforms(p.blocked, tuple[tuple[int, int], ...]) and conforms(p.path, tuple[tuple[int, int], ...])
    assert p.heading in (0, 1, 2, 3) and isinstance(p.waiting, bool) and isinstance(p.arrived, bool)


def test_a_packet_map_converts_with_the_same_checks() -> None:
    good = Packet(2, 7, 7, (1, 2), 1, (1, 3), ((4, 4),))
    assert Packet.from_wire(good.to_wire()) == good
    with pytest.raises(PacketError, match="'h'"):
        Packet.from_wire({**good.to_wire(), "h": 4})


# --- valid messages still round-trip --------------------------------------------------------

@pytest.mark.parametrize("name", NAMES)
@settings(max_examples=40, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_every_valid_message_round_trips(name: str, data: st.DataObject) -> None:
    msg = data.draw(messages(name))
    back = protocol.decode(protocol.encode(msg))
    assert back == msg and well_typed(back)
    assert protocol.from_wire(wire_map(msg)) == msg
