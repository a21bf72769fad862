"""The recorder process over Zenoh: a complete file on a clean stop, at most one tick lost on a
SIGKILL, and ``fleet replay --publish`` as a source.

A router runs in the test process; the published stream is a real run of the simulation (its
sink captures every message with its tick), put on Zenoh tick by tick.
"""
from __future__ import annotations

import signal
import time

import pytest

from fleet.wire import keys, protocol
from fleet.mission.scenario import load_scenario
from fleet.runtime.sim import FleetSim
from netem.loss import LossNetwork, bernoulli
from recordings.model import load, message_tick
from recordings.reader import scan


@pytest.fixture(scope="module")
def ticks_of_messages() -> list[list[tuple[str, bytes]]]:
    """paper-n4 beta at drop 0.2: per tick, the (relative key, payload) pairs the fleet emits."""
    out: list[list[tuple[str, bytes]]] = []

    def sink(key: str, payload: bytes, tick: int) -> None:
        while len(out) <= tick:
            out.append([])
        out[tick].append((key, payload))

    sc = load_scenario("paper-n4")
    FleetSim(sc, "beta", LossNetwork(5, bernoulli(0.2)), 5, sink=sink).run(200)
    return out


def _publish_tick(session, prefix: str, msgs: list[tuple[str, bytes]], pubs: dict) -> None:
    from fleet.wire.zconfig import PUT_LOCKSTEP
    for key, payload in msgs:
        if key not in pubs:
            pubs[key] = session.declare_publisher(keys.full(prefix, key), **PUT_LOCKSTEP)
        pubs[key].put(payload)


def _ticks_on_disk(path) -> set[int]:
    c = scan(path)
    return {message_tick(m.topic, m.data) for m in c.messages if m.topic == keys.TICK}


def test_a_live_recording_holds_every_wire_message(live_recording, n4_beta, fleet):
    live, sim = scan(live_recording), scan(n4_beta)
    assert live.complete and live.chunks >= len(load(n4_beta).ticks)  # at least one chunk per tick
    raw = [(m.topic, m.data) for m in live.messages if not m.topic.startswith("foxglove/")]
    # the replay's messages in their order; a stop (the recorded run's own, replayed, and the
    # test's, from another session) may overtake the last ones in flight, which the recorder
    # still writes as it drains: none is lost
    want = [(m.topic, m.data) for m in sim.messages if not m.topic.startswith("foxglove/")]
    assert [x for x in raw if x[0] != keys.CONTROL] == [x for x in want if x[0] != keys.CONTROL]
    stop = (keys.CONTROL, protocol.encode(protocol.Control("stop")))
    assert [x for x in raw if x[0] == keys.CONTROL] == [x for x in want if x[0] == keys.CONTROL] + [stop]
    times = [m.log_time for m in live.messages]
    assert times == sorted(times) and times[0] > 1e18  # receive times, ns since the epoch
    rec = load(live_recording)
    assert rec.meta["source"] == "fleet run" and rec.meta["prefix"] == "test/live"
    assert live.channel_counts()["foxglove/map"] == 1
    assert fleet("verify", live_recording).rc == 0
    assert fleet("resim", live_recording).rc == 0


def test_sigkill_loses_at_most_the_last_tick(router, client, ticks_of_messages, tmp_path, fleet, start_recorder,
                                             wait_alive):
    out, prefix = tmp_path / "killed.mcap", "test/kill"
    proc = start_recorder(router, prefix, out, "--scenario", "paper-n4", "--drop", "0.2", "--seed", "5")
    pubs: dict = {}
    try:
        wait_alive(client, prefix, proc)
        sent = 12
        for k in range(sent):
            _publish_tick(client, prefix, ticks_of_messages[k], pubs)
        deadline = time.monotonic() + 60
        while not set(range(sent - 1)) <= _ticks_on_disk(out):  # tick k is flushed when k+1 arrives
            assert time.monotonic() < deadline, "the recorder never flushed the ticks it received"
            time.sleep(0.05)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert not scan(out).complete
    r = fleet("recover", out, tmp_path / "fixed.mcap", "--json")
    assert r.rc == 0
    got = _ticks_on_disk(tmp_path / "fixed.mcap")
    assert set(range(sent - 1)) <= got <= set(range(sent))
    assert r.json()["ticks"] == len(got)
    assert fleet("verify", tmp_path / "fixed.mcap").rc == 0
    assert fleet("resim", tmp_path / "fixed.mcap").rc == 0


def test_sigterm_writes_a_complete_indexed_file(router, client, ticks_of_messages, tmp_path, fleet, start_recorder,
                                                wait_alive):
    out, prefix = tmp_path / "term.mcap", "test/term"
    proc = start_recorder(router, prefix, out, "--scenario", "paper-n4", "--drop", "0.2", "--seed", "5",
                          "--compression", "none")
    pubs: dict = {}
    try:
        wait_alive(client, prefix, proc)
        sent = 6
        for k in range(sent):
            _publish_tick(client, prefix, ticks_of_messages[k], pubs)
        deadline = time.monotonic() + 60
        while not set(range(sent - 1)) <= _ticks_on_disk(out):
            assert time.monotonic() < deadline
            time.sleep(0.05)
        time.sleep(0.5)  # past the idle flush: the last tick is on disk too
        assert set(range(sent)) <= _ticks_on_disk(out)
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0
    c = scan(out)
    assert c.complete and _ticks_on_disk(out) == set(range(sent))
    assert sum(c.channel_counts().get(t, 0) for t in c.channel_counts() if not t.startswith("foxglove/")) == \
        sum(len(ticks_of_messages[k]) for k in range(sent))
    j = fleet("info", out, "--json").json()
    assert j["complete"] and j["ticks"] == sent


def test_replay_publish_window_and_topic_filter(router, client, n4_beta, fleet):
    got: list[str] = []
    prefix = "test/replay"
    sub = client.declare_subscriber(keys.full(prefix, "**"), lambda s: got.append(str(s.key_expr)))
    try:
        r = fleet("replay", n4_beta, "--publish", "--connect", router, "--prefix", prefix, "--rate", "0",
                  "--from", "3", "--to", "5", "--topics", "world/*,robot/*/decision")
        assert r.rc == 0
        want = 3 * (3 + 4)  # ticks 3..5: tick + poses + status + four decisions
        deadline = time.monotonic() + 30
        while len(got) < want and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.2)
    finally:
        sub.undeclare()
    assert sorted(set(got)) == sorted({f"{prefix}/world/tick", f"{prefix}/world/poses", f"{prefix}/world/status"}
                                      | {f"{prefix}/robot/{i}/decision" for i in range(1, 5)})
    assert len(got) == want
