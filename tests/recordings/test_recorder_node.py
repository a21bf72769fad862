"""The recorder's sans-IO core in memory: samples, signals and wakes in, writer effects out.

Everything but liveliness and ``foxglove/*`` is written as received (log and publish time = the
receive time the driver stamped); each ``world/tick`` first flushes the tick before it, and so
does a quiet spell of ``IDLE_FLUSH_S``; a stop message ends the recording after ``STOP_GRACE_S``
without samples, a signal at the first quiet moment; samples handed over after the stop are still
written, then ``Close``.  ``now`` is a plain number here: no clock, no Zenoh, no process.  The last
tests run the Zenoh driver's loop against a fake writer and a real MCAP file, without Zenoh.
"""
from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest

from fleet.wire import keys, protocol
from fleet.wire.errors import UserError
from recordings.model import message_tick
from recordings.node import (CONTROL_STOP, IDLE_FLUSH_S, STOP_GRACE_S, Close, FlushTick, Received,
                             RecorderNode, RecorderPhase, Shutdown, Signal, Wake, Write, extra_metadata)
from recordings.reader import scan
from recordings.recorder import Recorder
from recordings.writer import McapRecorder
from robot_agent.packet import Packet, encode_packet

PREFIX = "test/node"
T0 = 1_700_000_000_000_000_000  # a receive time, ns since the epoch


def sample(key: str, payload: bytes, n: int) -> Received:
    """The n-th sample of the run on relative key ``key``, received at ``T0 + n`` ns."""
    return Received(keys.full(PREFIX, key), payload, T0 + n)


def tick_messages(k: int) -> list[tuple[str, bytes]]:
    """What one tick puts on the wire, in a plausible order (two robots)."""
    out = [(keys.TICK, protocol.encode(protocol.Tick(k))),
           (keys.POSES, protocol.encode(protocol.Poses(k, ((1, 0.1, 0.1, 0.0, 0, 0, 0),))))]
    for i in (1, 2):
        d = protocol.Decision(tick=k, robot=i, cell=(i, 0), heading=0, controller_input=0, applied=0,
                              overridden=False, dropout=False, reason="", event="", next_cell=(i, 0),
                              blocked=(), trajectory=(), inbox=())
        out.append((keys.robot_key(keys.DECISION, i), protocol.encode(d)))
        p = Packet(sender=i, tick=k, seq=k + 1, cell=(i, 0), heading=0, next_cell=(i, 0))
        out.append((keys.robot_key(keys.PACKET, i), encode_packet(p)))
    return out


def run_ticks(ticks: int) -> list[Received]:
    msgs = [m for k in range(ticks) for m in tick_messages(k)]
    msgs.append((keys.SUMMARY, protocol.encode(protocol.Summary({"ticks": ticks, "all_arrived": True}))))
    msgs.append((keys.CONTROL, protocol.encode(protocol.Control("stop"))))
    return [sample(key, payload, n) for n, (key, payload) in enumerate(msgs)]


def feed(node: RecorderNode, events, now: float = 0.0) -> list:
    out = []
    for ev in events:
        out += node.handle(ev, now)
    return out


def writes(effects) -> list[Write]:
    return [e for e in effects if isinstance(e, Write)]


def test_every_sample_is_written_as_received_on_its_key_pattern() -> None:
    node = RecorderNode(PREFIX)
    events = run_ticks(2)
    out = writes(feed(node, events))
    assert [w.payload for w in out] == [ev.payload for ev in events]
    assert [w.log_time_ns for w in out] == [ev.recv_ns for ev in events]
    assert all(w.publish_time_ns == w.log_time_ns for w in out)
    assert {w.topic for w in out} == {keys.TICK, keys.POSES, keys.DECISION, keys.PACKET, keys.SUMMARY,
                                      keys.CONTROL}
    assert node.count == len(events) and node.ticks == 2


def test_liveliness_and_derived_foxglove_samples_are_not_written() -> None:
    node = RecorderNode(PREFIX)
    out = feed(node, [sample("alive/robot-1", b"", 0), sample("foxglove/scene", b"{}", 1),
                      sample(keys.TICK, protocol.encode(protocol.Tick(0)), 2)])
    assert [(w.topic, w.log_time_ns) for w in writes(out)] == [(keys.TICK, T0 + 2)]
    assert node.count == 1


def test_each_world_tick_first_flushes_the_tick_before_it() -> None:
    node = RecorderNode(PREFIX)
    assert node.phase is RecorderPhase.WAITING
    poses0 = sample(keys.POSES, protocol.encode(protocol.Poses(0, ())), 0)  # Poses(0) precedes Tick(0)
    assert feed(node, [poses0]) == [Write(keys.POSES, T0, T0, poses0.payload)]
    effects = feed(node, [sample(key, payload, n) for n, (key, payload) in enumerate(
        tick_messages(0) + tick_messages(1) + tick_messages(2), start=1)])
    assert node.phase is RecorderPhase.RECORDING
    flushes = [e for e in effects if isinstance(e, FlushTick)]
    assert flushes == [FlushTick(None), FlushTick(0), FlushTick(1)]
    # each flush comes right before the Write of the next world/tick: one chunk per tick
    for i, e in enumerate(effects):
        if isinstance(e, FlushTick):
            assert effects[i + 1].topic == keys.TICK
    assert node.tick == 2 and node.unflushed == len(tick_messages(2))


def test_a_malformed_tick_still_closes_the_chunk_and_is_written() -> None:
    node = RecorderNode(PREFIX)
    feed(node, [sample(key, payload, n) for n, (key, payload) in enumerate(tick_messages(0))])
    out = feed(node, [sample(keys.TICK, b"\xc1", 9), sample(keys.TICK, protocol.encode(protocol.Tick(2)), 10)])
    assert out == [FlushTick(0), Write(keys.TICK, T0 + 9, T0 + 9, b"\xc1"),
                   FlushTick(None), Write(keys.TICK, T0 + 10, T0 + 10, protocol.encode(protocol.Tick(2)))]
    assert node.ticks == 3


def test_a_quiet_spell_flushes_the_tick_in_progress_once() -> None:
    node = RecorderNode(PREFIX)
    assert node.next_deadline() is None
    feed(node, [sample(key, payload, n) for n, (key, payload) in enumerate(tick_messages(4))], now=10.0)
    assert node.next_deadline() == 10.0 + IDLE_FLUSH_S
    assert node.handle(Wake(), 10.0 + IDLE_FLUSH_S / 2) == []
    assert node.handle(Wake(), 10.0 + IDLE_FLUSH_S) == [FlushTick(4)]
    assert node.handle(Wake(), 11.0) == []  # nothing new: no second flush
    assert node.next_deadline() is None and node.phase is RecorderPhase.RECORDING
    # the next tick finds nothing to flush: the partial tick is already on disk
    assert node.handle(sample(keys.TICK, protocol.encode(protocol.Tick(5)), 99), 12.0) == [
        Write(keys.TICK, T0 + 99, T0 + 99, protocol.encode(protocol.Tick(5)))]


def test_a_stop_message_ends_after_a_quiet_grace_and_keeps_late_samples() -> None:
    node = RecorderNode(PREFIX)
    events = run_ticks(3)
    *body, summary, stop = events
    effects = feed(node, body, now=1.0)
    effects += node.handle(stop, 2.0)
    assert node.phase is RecorderPhase.DRAINING and node.stop_reason == CONTROL_STOP
    assert node.next_deadline() == 2.0 + min(IDLE_FLUSH_S, STOP_GRACE_S)
    effects += node.handle(summary, 2.5)  # the summary trails the stop message: still recorded
    effects += node.handle(Wake(), 2.5 + STOP_GRACE_S / 2)   # the idle flush, but not quiet long enough
    assert effects[-1] == FlushTick(2) and node.phase is RecorderPhase.DRAINING
    assert node.next_deadline() == 2.5 + STOP_GRACE_S
    assert node.handle(Wake(), 2.5 + STOP_GRACE_S) == []
    assert node.phase is RecorderPhase.STOPPED and node.next_deadline() is None
    late = sample(keys.EVENT, b"straggler", 100)   # arrived while the driver unsubscribed
    effects += node.handle(late, 3.0)
    effects += node.handle(Shutdown(), 3.0)
    assert effects[-1] == Close() and node.phase is RecorderPhase.CLOSED
    assert [w.payload for w in writes(effects)] == [ev.payload for ev in body + [stop, summary, late]]
    assert node.handle(sample(keys.EVENT, b"after close", 101), 4.0) == []
    assert node.handle(Shutdown(), 4.0) == []  # one Close only
    assert node.count == len(events) + 1


def test_a_signal_stops_at_the_first_quiet_moment() -> None:
    node = RecorderNode(PREFIX)
    feed(node, run_ticks(1)[:3], now=0.0)
    assert node.handle(Signal("SIGTERM"), 1.0) == []
    assert node.phase is RecorderPhase.DRAINING and node.stop_reason == "SIGTERM"
    backlog = feed(node, run_ticks(1)[3:5], now=1.1)  # what was queued is still written
    assert len(writes(backlog)) == 2 and node.phase is RecorderPhase.DRAINING
    assert node.handle(Wake(), 1.15) == []
    assert node.phase is RecorderPhase.STOPPED


def test_a_signal_under_a_steady_stream_stops_after_the_grace() -> None:
    node = RecorderNode(PREFIX)
    node.handle(Signal("SIGINT"), 0.0)
    n = 0
    while node.phase is RecorderPhase.DRAINING:  # a sample every 1/8 s, never a quiet moment
        n += 1
        assert len(writes(node.handle(sample(keys.EVENT, b"x", n), n / 8))) == 1
    assert n / 8 == STOP_GRACE_S


def test_the_first_stop_names_the_reason() -> None:
    node = RecorderNode(PREFIX)
    stop = sample(keys.CONTROL, protocol.encode(protocol.Control("stop")), 0)
    node.handle(stop, 0.0)
    node.handle(Signal("SIGTERM"), 0.1)
    assert node.stop_reason == CONTROL_STOP  # the stop message's grace still applies
    node.handle(Wake(), 0.2)
    assert node.phase is RecorderPhase.DRAINING

    node = RecorderNode(PREFIX)
    node.handle(Signal("SIGINT"), 0.0)
    assert writes(node.handle(stop, 0.1))  # the stop message is still recorded
    assert node.stop_reason == "SIGINT"
    assert "stopped by SIGINT" in node.report("x.mcap")


def test_other_control_messages_do_not_stop() -> None:
    node = RecorderNode(PREFIX)
    node.handle(sample(keys.CONTROL, protocol.encode(protocol.Control("pause")), 0), 0.0)
    node.handle(sample(keys.CONTROL, b"\xc1", 1), 0.0)
    assert node.phase is RecorderPhase.WAITING and not node.stop_reason and node.count == 2


def test_keys_and_metadata() -> None:
    node = RecorderNode("asf/warehouse1")
    assert node.subscription() == "asf/warehouse1/**"
    assert node.token() == "asf/warehouse1/alive/recorder"
    assert extra_metadata(["a=1", "b=x=y"], "asf/warehouse1", "fleet run") == {
        "a": "1", "b": "x=y", "prefix": "asf/warehouse1", "command_line": "fleet run"}
    assert extra_metadata([], "p") == {"prefix": "p"}
    with pytest.raises(UserError):
        extra_metadata(["novalue"], "p")


def test_the_node_imports_no_zenoh_and_no_clock() -> None:
    tree = ast.parse((Path(__file__).resolve().parents[2] / "recordings" / "node.py").read_text())
    mods = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    mods |= {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
    bad = {m for m in mods if m.split(".")[0] in {"zenoh", "time", "mcap", "threading", "queue", "signal", "os"}
           or m in {"fleet.wire.bus", "fleet.wire.zconfig", "recordings.writer", "recordings.recorder"}}
    assert not bad
    code = ("import sys, recordings.node; print([m for m in ('zenoh', 'mcap', 'recordings.writer') "
            "if m in sys.modules])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


# --- the driver's loop, without Zenoh -----------------------------------------------------------

class FakeWriter:
    def __init__(self) -> None:
        self.calls: list[tuple] = []

    def write(self, topic: str, payload: bytes, log_time_ns: int, publish_time_ns: int | None = None) -> None:
        self.calls.append(("write", topic, payload, log_time_ns, publish_time_ns))

    def end_tick(self) -> None:
        self.calls.append(("end_tick",))

    def close(self) -> None:
        self.calls.append(("close",))


def zenoh_sample(ev: Received) -> SimpleNamespace:
    """What a Zenoh subscriber callback gets, as far as the driver looks at it."""
    return SimpleNamespace(key_expr=ev.key, payload=SimpleNamespace(to_bytes=lambda: ev.payload))


def test_the_driver_carries_out_the_effects_and_loses_nothing_on_a_signal() -> None:
    w = FakeWriter()
    rec = Recorder(w, PREFIX)
    events = run_ticks(3)[:-1]  # no stop message: the signal ends it
    for ev in events[:-3]:
        rec.on_sample(zenoh_sample(ev))
    rec.request_stop("SIGTERM")
    rec.run()   # the backlog, then the first quiet moment
    assert rec.node.phase is RecorderPhase.STOPPED and rec.stop_reason == "SIGTERM"
    for ev in events[-3:]:  # arrived while undeclaring
        rec.on_sample(zenoh_sample(ev))
    rec.finish()
    assert w.calls[-1] == ("close",)
    written = [c for c in w.calls if c[0] == "write"]
    assert [(c[1], c[2]) for c in written] == [(keys.topic_of(PREFIX, ev.key), ev.payload) for ev in events]
    assert all(c[3] == c[4] and c[3] > T0 for c in written)  # stamped on receipt, ns since the epoch
    kinds = [c[0] if c[0] != "write" else c[1] for c in w.calls]
    assert [kinds[i + 1] for i, k in enumerate(kinds) if k == "end_tick"][:2] == [keys.TICK, keys.TICK]


def test_the_driver_writes_one_chunk_per_tick_into_a_complete_file(tmp_path) -> None:
    out = tmp_path / "node.mcap"
    meta = {"scenario": "tiny", "source": "test"}
    writer = McapRecorder(out, meta, foxglove_channels=False, compression="none")
    rec = Recorder(writer, PREFIX)
    events = run_ticks(4)
    for ev in events:
        rec._apply(rec.node.handle(ev, 0.0))
    rec.finish()
    c = scan(out)
    assert c.complete and writer.closed
    assert c.chunks >= 4  # ticks 0..2 each closed by the next tick, then tick 3 and the rest
    assert [m.data for m in c.messages] == [ev.payload for ev in events]
    assert [m.log_time for m in c.messages] == [ev.recv_ns for ev in events]
    assert [message_tick(m.topic, m.data) for m in c.messages if m.topic == keys.TICK] == [0, 1, 2, 3]
