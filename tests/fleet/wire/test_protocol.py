"""The one message codec (fleet.wire.protocol): round trips, the schema version, rejection of bad input."""
from __future__ import annotations

from dataclasses import asdict

import msgpack
import pytest
from hypothesis import given
from hypothesis import strategies as st

from fleet.wire import protocol

EXAMPLES = [
    protocol.Decision(3, 2, (1, 2), 1, 1, 0, True, False, "occupied", "", (1, 3), ((4, 4),),
                      ((1, 2, 0), (1, 3, 1)), (1, 3), 2),
    protocol.Command(3, 2, 4),
    protocol.Poses(4, ((1, 0.1, -0.2, 3.14159, 5, 4, 2), (2, 0.0, 0.0, -1.5707963, 5, 5, 3)), 4.0),
    protocol.Tick(9, 9.0),
    protocol.Event(2, "swap", (1, 2), ((1, 1), (1, 2)), "detail"),
    protocol.Delivery(5, tuple((i, j, (i + j) % 3, "loss" if (i + j) % 3 == 0 else "")
                               for i in range(1, 21) for j in range(1, 21) if i != j)),
    protocol.NetemSet("2:1", {"drop": 1.0, "ge": [0.1, 0.2, 0.3, 0.4]}, False),
    protocol.NetemState(7, {"default": {"drop": 0.2, "ge": None}, "links": {"2:1": {"drop": 1.0}}}),
    protocol.Control("stop"),
    protocol.Summary({"scenario": "paper-n3", "arrived": [True, False], "paths": {"1": [[1, 2]]}}),
    protocol.Inbox(3, 1, (b"\x81\xa1v\x01", b"", b"x" * 200), True),
    protocol.Withheld(3, 2, "world reports ((1, 2), 0), expected ((1, 3), 0)"),
    protocol.Digest(4, 1, 2 ** 62 + 12345),
    protocol.Status(10, 2, 7, 30, 0.2828),
]


@pytest.mark.parametrize("msg", EXAMPLES, ids=lambda m: type(m).__name__)
def test_round_trip(msg) -> None:
    assert protocol.decode(protocol.encode(msg)) == msg


@pytest.mark.parametrize("msg", EXAMPLES, ids=lambda m: type(m).__name__)
def test_wire_map_is_the_dataclass_fields_plus_version_and_type(msg) -> None:
    m = msgpack.unpackb(protocol.encode(msg), raw=False, strict_map_key=False)
    ref = msgpack.unpackb(msgpack.packb({**asdict(msg), "v": protocol.SCHEMA_VERSION,
                                         "type": type(msg).__name__}), raw=False, strict_map_key=False)
    assert m == ref and m["v"] == protocol.SCHEMA_VERSION


cells = st.tuples(st.integers(-100, 100), st.integers(-100, 100))


@given(st.builds(protocol.Decision, tick=st.integers(0, 10**6), robot=st.integers(1, 999), cell=cells,
                 heading=st.integers(0, 3), controller_input=st.integers(0, 4), applied=st.integers(0, 4),
                 overridden=st.booleans(), dropout=st.booleans(), reason=st.text(max_size=12),
                 event=st.sampled_from(["", "avoidance", "yield", "discard"]), next_cell=cells,
                 blocked=st.lists(cells, max_size=10).map(tuple),
                 trajectory=st.lists(st.tuples(st.integers(0, 50), st.integers(0, 50), st.integers(0, 3)),
                                     max_size=10).map(tuple),
                 inbox=st.lists(st.integers(1, 99), max_size=8).map(tuple), rejected=st.integers(0, 9)))
def test_decision_round_trip_property(msg: protocol.Decision) -> None:
    assert protocol.decode(protocol.encode(msg)) == msg


@given(st.builds(protocol.Delivery, tick=st.integers(0, 10**6),
                 links=st.lists(st.tuples(st.integers(1, 64), st.integers(1, 64), st.integers(0, 2),
                                          st.sampled_from(["", "loss", "late"])), max_size=30).map(tuple)))
def test_delivery_round_trip_property(msg: protocol.Delivery) -> None:
    assert protocol.decode(protocol.encode(msg)) == msg


@pytest.mark.parametrize("data", [b"\xc1", msgpack.packb([1, 2]), msgpack.packb({"v": 99, "type": "Tick"}),
                                  msgpack.packb({"v": protocol.SCHEMA_VERSION, "type": "Nope"}),
                                  msgpack.packb({"v": protocol.SCHEMA_VERSION, "type": "Tick"})])
def test_rejects_bad_input(data: bytes) -> None:
    with pytest.raises(protocol.MessageError):
        protocol.decode(data)
