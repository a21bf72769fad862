"""Packet codec round trips (property) and the inbox completeness contract."""
from __future__ import annotations

import msgpack
import pytest
from hypothesis import given, strategies as st

from robot_agent.packet import SCHEMA_VERSION, Packet, PacketError, assemble_inbox, decode_packet, encode_packet

cells = st.tuples(st.integers(-5, 60), st.integers(-5, 60))
packets = st.builds(Packet, sender=st.integers(1, 1000), tick=st.integers(0, 10**6), seq=st.integers(0, 10**6),
                    cell=cells, heading=st.integers(0, 3), next_cell=cells,
                    blocked=st.lists(cells, max_size=20).map(tuple), path=st.lists(cells, max_size=80).map(tuple),
                    waiting=st.booleans(), arrived=st.booleans())


@given(packets)
def test_round_trip(p: Packet) -> None:
    assert decode_packet(encode_packet(p)) == p


@given(st.binary(max_size=64))
def test_garbage_never_crashes_the_decoder(data: bytes) -> None:
    try:
        decode_packet(data)
    except PacketError:
        pass


@pytest.mark.parametrize("mutate, field", [
    (lambda m: m.update(v=SCHEMA_VERSION + 1), "version"),
    (lambda m: m.pop("c"), "'c'"),
    (lambda m: m.update(c=[1]), "'c'"),
    (lambda m: m.update(b=[1, 2, 3]), "'b'"),
    (lambda m: m.update(s="1"), "'s'"),
    (lambda m: m.update(w=1), "'w'"),
])
def test_malformed_fields_are_named(mutate, field: str) -> None:
    m = Packet(1, 0, 0, (0, 0), 0, (1, 0)).to_wire()
    mutate(m)
    with pytest.raises(PacketError, match=field):
        decode_packet(msgpack.packb(m))


def _p(sender: int, tick: int) -> Packet:
    return Packet(sender, tick, tick, (sender, 0), 0, (sender, 0))


def test_inbox_keeps_one_packet_per_other_robot_for_previous_tick() -> None:
    inbox = assemble_inbox(1, 5, (1, 2, 3, 4), [_p(2, 4), encode_packet(_p(3, 4)), _p(4, 3), _p(9, 4),
                                                  b"\x00junk", _p(1, 4)])
    assert set(inbox.packets) == {2, 3}
    reasons = sorted(r.split(":")[0] for _, r in inbox.rejected)
    assert reasons == ["malformed", "stale", "unknown sender", "unknown sender"]


def test_duplicated_packet_counts_as_missing() -> None:
    inbox = assemble_inbox(1, 5, (1, 2, 3), [_p(2, 4), _p(2, 4), _p(3, 4)])
    assert set(inbox.packets) == {3}
    assert (2, "duplicated") in inbox.rejected
