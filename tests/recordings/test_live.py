"""The live Foxglove view: the sans-IO scene core, the parameters, the timeline, and a real client.

A real WebSocket client (the ``websockets`` package) speaks Foxglove's protocol (subprotocol
``foxglove.sdk.v1``: JSON ``op`` messages, binary message data ``0x01 | u32 subscription | u64
log time | payload``, binary playback control ``0x03``) to a live ``fleet run --foxglove`` and to
``fleet replay --foxglove``.  No test waits on the wall clock for readiness: the client waits for
the server's own lines (``serving``) and messages, each with a generous timeout.
"""
from __future__ import annotations

import json
import os
import signal
import struct
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import given, settings, strategies as st

from fleet.runtime.launch import fleet_argv, new_prefix
from fleet.wire import keys, protocol
from fleet.wire.zconfig import free_port
from recordings.live import tuning
from recordings.live.playback import Timeline, recording_frames
from recordings.live.scene import TOPIC_LOG, TOPIC_SCENE, TOPIC_STATS, TOPICS, Frame, LiveScene, schema_of
from recordings.model import load
from robot_agent.packet import PacketError, decode_packet

websockets_sync = pytest.importorskip("websockets.sync.client", reason="needs websockets (the test extra)")
SUBPROTOCOL = "foxglove.sdk.v1"
TIMEOUT_S = 120.0


# --- in memory: the scene core --------------------------------------------------------------

def _feed(rec) -> tuple[LiveScene, list[Frame]]:
    core = LiveScene.from_meta(rec.meta)
    out: list[Frame] = []
    for m in rec.contents.messages:
        if not m.topic.startswith("foxglove/"):
            out += core.handle(m.topic, m.data, m.log_time)
    return core, out + core.finish(rec.contents.messages[-1].log_time)


def _tick(scene: dict) -> int:
    (hud,) = [e for e in scene["entities"] if e["id"] == "hud"]
    return int({m["key"]: m["value"] for m in hud["metadata"]}["tick"])


def _robots(scene: dict) -> set[int]:
    return {int(e["id"].split("/")[1]) for e in scene["entities"] if e["id"].startswith("robot/")}


@pytest.fixture(scope="module")
def n4_reach(tmp_path_factory) -> Path:
    """paper-n4 under reach with 30 % loss: reach sets widen, links are dropped."""
    from fleet.cli.main import main
    out = tmp_path_factory.mktemp("live") / "n4-reach.mcap"
    assert main(["sim", "--scenario", "paper-n4", "--drop", "0.3", "--seed", "1", "--record", str(out)]) == 0
    return out


def test_one_scene_per_tick_in_order_with_every_robot(n4_reach) -> None:
    rec = load(n4_reach)
    core, frames = _feed(rec)
    scenes = [json.loads(f.data) for f in frames if f.topic == TOPIC_SCENE]
    assert [_tick(s) for s in scenes] == list(range(len(scenes)))
    assert len(scenes) >= len(rec.ticks)  # every tick, then the final poses
    assert all(_robots(s) == set(rec.roster) for s in scenes if _tick(s) in rec.poses)
    assert core.rejected == 0
    first = [f.topic for f in frames[:1]]
    assert first == ["foxglove/map"]


def test_the_scene_shows_what_the_messages_say(n4_reach) -> None:
    rec = load(n4_reach)
    _, frames = _feed(rec)
    scenes = {(_tick(s)): s for s in (json.loads(f.data) for f in frames if f.topic == TOPIC_SCENE)}
    stats = {r["tick"]: r for r in (json.loads(f.data) for f in frames if f.topic == TOPIC_STATS)}
    widened = 0
    for k in rec.ticks:
        ents = {e["id"]: e for e in scenes[k]["entities"]}
        rows = [r for r in rec.deliveries.get(k, []) if r[3] not in ("withheld", "halted")]
        lost = sum(1 for r in rows if r[2] == 0)
        assert (stats[k]["sent"], stats[k]["dropped"]) == (len(rows), lost)
        lines = ents["links/dropped"]["lines"]
        assert sum(len(ln["points"]) for ln in lines if ln["color"]["g"] < 0.2) == 2 * lost
        for i, d in rec.decisions.get(k, {}).items():
            assert bool(ents[f"next/{i}"]["cubes"]) == (tuple(d.next_cell) != tuple(d.cell))
            assert len(ents[f"blocked/{i}"]["cubes"]) == len(d.blocked)
        reach = {e: len(ents[e]["cubes"]) for e in ents if e.startswith("reach/")}
        assert set(reach) == {f"reach/{j}" for j in rec.roster if j != rec.roster[0]}
        widened += any(n > 2 for n in reach.values())  # a lost packet widens a reach set
    assert widened > 0
    assert sum(s["dropped"] for s in stats.values()) > 0


def test_strict_draws_no_reach_sets(tmp_path) -> None:
    from fleet.cli.main import main
    out = tmp_path / "strict.mcap"
    assert main(["sim", "--scenario", "paper-n3", "--completeness", "strict", "--record", str(out)]) == 0
    _, frames = _feed(load(out))
    scenes = [json.loads(f.data) for f in frames if f.topic == TOPIC_SCENE]
    assert scenes and not any(e["id"].startswith("reach/") for s in scenes for e in s["entities"])


def test_the_selected_robot_changes_the_view(n4_reach) -> None:
    rec = load(n4_reach)
    core = LiveScene.from_meta(rec.meta)
    core.select(3)
    frames = []
    for m in rec.contents.messages:
        if not m.topic.startswith("foxglove/"):
            frames += core.handle(m.topic, m.data, m.log_time)
    scene = json.loads(next(f.data for f in frames if f.topic == TOPIC_SCENE))
    assert {e["id"] for e in scene["entities"] if e["id"].startswith("reach/")} == {"reach/1", "reach/2", "reach/4"}
    with pytest.raises(ValueError, match="robot 9 is not in the fleet"):
        core.select(9)


@settings(max_examples=200, deadline=None)
@given(st.sampled_from([keys.TICK, keys.POSES, keys.DECISION, keys.DELIVERY, keys.EVENT, keys.NETEM_STATE,
                        keys.PACKET, keys.SUMMARY]), st.binary(max_size=64))
def test_garbage_on_the_bus_is_counted_and_dropped(topic: str, payload: bytes) -> None:
    core = _paper_n3_core()
    core.handle(keys.TICK, protocol.encode(protocol.Tick(0)), 0)
    before = core.rejected
    frames = core.handle(topic, payload, 1)
    assert all(f.topic in TOPICS for f in frames)
    try:
        (decode_packet if topic == keys.PACKET else protocol.decode)(payload)
        valid = True
    except (protocol.MessageError, PacketError):
        valid = False
    if not valid:
        assert core.rejected == before + 1 and frames == []


def _paper_n3_core() -> LiveScene:
    from fleet.mission.scenario import load_scenario
    from netem.loss import LossNetwork
    from recordings.writer import run_metadata
    return LiveScene.from_meta(run_metadata(load_scenario("paper-n3"), "beta", 0, LossNetwork(0), "fleet run"))


def test_a_forged_tick_far_ahead_is_counted_not_drawn() -> None:
    core = _paper_n3_core()
    core.handle(keys.TICK, protocol.encode(protocol.Tick(0)), 0)
    assert core.handle(keys.DELIVERY, protocol.encode(protocol.Delivery(10 ** 9, ())), 1) == []
    assert core.rejected == 1 and core.next_tick == 0



def test_a_recording_holds_the_live_scene_of_every_tick(n4_reach) -> None:
    """fleet sim --record writes foxglove/scene: byte for byte the scenes fleet replay --foxglove
    derives (the first robot's view), one per tick in order, so the layout shows the same view."""
    rec = load(n4_reach)
    recorded = [m for m in rec.contents.messages if m.topic == TOPIC_SCENE]
    derived = [f for f in recording_frames(rec) if f.topic == TOPIC_SCENE]
    assert [(m.log_time, m.data) for m in recorded] == [(f.log_time, f.data) for f in derived]
    assert [_tick(json.loads(m.data)) for m in recorded] == list(range(len(recorded)))
    assert len(recorded) >= len(rec.ticks)


def test_a_recording_of_a_run_without_a_summary_still_draws_its_last_ticks(tmp_path) -> None:
    """The writer draws the ticks still pending when it closes (a recorder stopped mid-run)."""
    from fleet.cli.main import main
    from recordings.writer import McapRecorder
    src = tmp_path / "src.mcap"
    assert main(["sim", "--scenario", "paper-n3", "--record", str(src)]) == 0
    rec = load(src)
    raw = [m for m in rec.contents.messages if not m.topic.startswith("foxglove/") and m.topic != keys.SUMMARY]
    out = tmp_path / "cut.mcap"
    w = McapRecorder(out, rec.meta)
    for m in raw:
        w.write(m.topic, m.data, m.log_time)
    w.close()
    scenes = [json.loads(m.data) for m in load(out).contents.messages if m.topic == TOPIC_SCENE]
    assert [_tick(s) for s in scenes] == list(range(max(rec.poses) + 1))

# --- schemas: every live frame is valid for the SDK -------------------------------------------

def test_every_live_frame_validates_against_the_sdk(n4_reach) -> None:
    jsonschema = pytest.importorskip("jsonschema")
    from tests.recordings.test_foxglove import _Descriptors, _sdk_problems, _strict
    fm = pytest.importorskip("foxglove.messages")
    descriptors = {n: _Descriptors.parse(bytes(getattr(fm, n.split(".")[-1]).get_schema().data))
                   for n in set(TOPICS.values()) if n.startswith("foxglove.")}
    _, frames = _feed(load(n4_reach))
    core = _paper_n3_core()  # the log: a loss change and an event, as a run publishes them
    frames += core.handle(keys.NETEM_STATE, protocol.encode(protocol.NetemState(0, SETTINGS)), 5)
    frames += core.handle(keys.EVENT, protocol.encode(protocol.Event(0, "collision", (1, 2), ((0, 0),), "x")), 6)
    seen = set()
    for f in frames:
        name = TOPICS[f.topic]
        msg = json.loads(f.data)
        jsonschema.Draft7Validator(_strict(schema_of(f.topic))).validate(msg)
        if name.startswith("foxglove."):
            assert _sdk_problems(fm, descriptors[name], name, msg) is None, (f.topic, msg)
        seen.add(f.topic)
    assert seen >= {"foxglove/map", TOPIC_SCENE, "foxglove/tf", TOPIC_STATS, TOPIC_LOG}


# --- parameters -------------------------------------------------------------------------------

SETTINGS = {"default": {"drop": 0.1, "ge": None, "delay_s": 0.0, "jitter_s": 0.0, "duplicate": 0.0},
            "links": {"2:1": {"drop": 1.0, "ge": None, "delay_s": 0.0, "jitter_s": 0.0, "duplicate": 0.0}}}


def test_parameters_show_the_settings_in_force() -> None:
    v = tuning.parameter_values(SETTINGS, False, 0.5, 2)
    assert v == {"netem/drop": 0.1, "netem/ge": "", "netem/delay_s": 0.0, "netem/jitter_s": 0.0,
                 "netem/duplicate": 0.0, "netem/links": "2:1=1", "run/paused": False, "run/tick_s": 0.5,
                 "view/robot": 2}


@pytest.mark.parametrize("name,value,want", [
    ("netem/drop", 1, [protocol.NetemSet("", {"drop": 1.0})]),
    ("netem/duplicate", 0.2, [protocol.NetemSet("", {"duplicate": 0.2})]),
    ("netem/delay_s", 0.05, [protocol.NetemSet("", {"delay_s": 0.05})]),
    ("netem/ge", "0.05,0.3,1,0", [protocol.NetemSet("", {"ge": [0.05, 0.3, 1.0, 0.0]})]),
    ("netem/ge", "", [protocol.NetemSet("", {"ge": None})]),
    ("netem/links", "2:1=1.0", []),
    ("netem/links", "", [protocol.NetemSet("2:1", {}, clear=True)]),
    ("netem/links", "2:1=0.5, 3:2=1", [protocol.NetemSet("2:1", {"drop": 0.5}), protocol.NetemSet("3:2", {"drop": 1.0})]),
])
def test_a_parameter_is_the_netem_set_of_the_cli(name, value, want) -> None:
    assert tuning.netem_changes(name, value, SETTINGS, [1, 2, 3]) == want


@pytest.mark.parametrize("name,value,needle", [
    ("netem/drop", "high", "netem/drop: expected a number"),
    ("netem/drop", True, "netem/drop: expected a number"),
    ("netem/ge", "0.1,0.2", "netem/ge: expected four numbers"),
    ("netem/links", "2-1=1", "netem/links: expected S:R=DROP"),
    ("netem/links", "2:9=1", "netem/links: 2:9 is not a link"),
    ("netem/bogus", 1, "netem/bogus: not a loss parameter"),
])
def test_a_bad_parameter_names_itself(name, value, needle) -> None:
    with pytest.raises(tuning.TuningError, match=needle):
        tuning.netem_changes(name, value, SETTINGS, [1, 2, 3])


# --- the timeline -----------------------------------------------------------------------------

def test_the_timeline_plays_pauses_and_seeks(n4_reach) -> None:
    frames = recording_frames(load(n4_reach))
    t = Timeline(frames)
    assert t.advance(t.end) == []  # paused at the start
    t.control(True, 1.0, None)
    mid = frames[len(frames) // 2].log_time
    first = t.advance(mid)
    rest = t.advance(t.end)
    assert first + rest == frames and t.state.status == "ended"
    state, now = t.control(True, 2.0, mid)
    assert state.did_seek and state.status == "playing" and state.speed == 2.0
    assert [f.topic for f in now] == ["foxglove/map", TOPIC_SCENE, TOPIC_STATS]
    assert all(f.log_time <= mid for f in now)
    assert t.advance(t.end) == [f for f in frames if f.log_time > mid]


# --- a real client against the processes -------------------------------------------------------

class Client:
    """A minimal Foxglove WebSocket client: advertisements, subscriptions, data, parameters."""

    def __init__(self, url: str) -> None:
        self._connection = websockets_sync.connect(url, subprotocols=[SUBPROTOCOL], open_timeout=TIMEOUT_S,
                                                   max_size=None)
        self.ws = self._connection.__enter__()
        assert self.ws.subprotocol == SUBPROTOCOL
        self.channels: dict[str, int] = {}
        self.subs: dict[int, str] = {}
        self.params: dict[str, object] = {}
        self.data: list[tuple[str, int, dict]] = []
        self.statuses: list[str] = []

    def pump(self) -> None:
        """One message from the server, recorded by kind."""
        m = self.ws.recv(timeout=TIMEOUT_S)
        if isinstance(m, str):
            op = json.loads(m)
            if op["op"] == "advertise":
                self.channels.update({c["topic"]: c["id"] for c in op["channels"]})
            elif op["op"] == "parameterValues":
                self.params.update({p["name"]: p.get("value") for p in op["parameters"]})
            elif op["op"] == "status":
                self.statuses.append(op["message"])
        elif m[0] == 1:
            sub, ts = struct.unpack_from("<IQ", m, 1)
            self.data.append((self.subs[sub], ts, json.loads(m[13:])))

    def subscribe(self, *topics: str) -> None:
        while not all(t in self.channels for t in topics):
            self.pump()
        subs = [{"id": len(self.subs) + n, "channelId": self.channels[t]} for n, t in enumerate(topics)]
        self.subs.update({s["id"]: t for s, t in zip(subs, topics)})
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def watch_parameters(self, *names: str) -> None:
        """Parameter updates the server publishes later (a Parameters panel's subscription)."""
        self.ws.send(json.dumps({"op": "subscribeParameterUpdates", "parameterNames": list(names)}))

    def set_parameter(self, name: str, value) -> None:
        self.params.pop(name, None)
        self.ws.send(json.dumps({"op": "setParameters", "id": name,
                                 "parameters": [{"name": name, "value": value}]}))
        while name not in self.params:
            self.pump()

    def until(self, done) -> None:
        while not done():
            self.pump()

    def of(self, topic: str) -> list[dict]:
        return [msg for t, _, msg in self.data if t == topic]

    def close(self) -> None:
        self._connection.__exit__(None, None, None)


def _url_from(stream, needle: str) -> str:
    """Read a process's lines (blocking: the pipe is the event) until one names the URL."""
    for line in stream:
        if needle in line:
            return next(w for w in line.split() if w.startswith("ws://")).rstrip(";,.")
    raise AssertionError(f"the process ended without printing {needle!r}")


def _fleet(*args: str, stdout=subprocess.PIPE) -> subprocess.Popen:
    return subprocess.Popen(fleet_argv(*args), stdout=stdout, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)


def _stop(p: subprocess.Popen) -> None:
    if p.poll() is None:
        os.killpg(p.pid, signal.SIGTERM)
        try:
            p.wait(timeout=TIMEOUT_S)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()


def _run_args(tmp_path: Path, *extra: str) -> list[str]:
    return ["run", "--scenario", "paper-n4", "--world", "kinematic", "--json", "--foxglove-wait",
            "--foxglove", f"127.0.0.1:{free_port()}", "--listen", f"tcp/127.0.0.1:{free_port()}",
            "--prefix", new_prefix("live"), "--record", str(tmp_path / "run.mcap"), *extra]


def test_a_live_run_streams_every_tick_and_takes_a_drop_parameter(tmp_path) -> None:
    p = _fleet(*_run_args(tmp_path, "--max-ticks", "60"))
    client = None
    try:
        client = Client(_url_from(p.stderr, "watch in Foxglove"))
        client.subscribe(TOPIC_SCENE, TOPIC_STATS)  # the fleet starts now (--foxglove-wait)
        client.until(lambda: len(client.of(TOPIC_SCENE)) >= 3)
        client.set_parameter("run/paused", True)
        client.set_parameter("netem/drop", 1.0)
        assert client.params["netem/drop"] == 1.0  # acknowledged by the relay (staged)
        client.set_parameter("run/paused", False)
        client.until(lambda: any(r["netem_drop"] == 1.0 and r["sent"] for r in client.of(TOPIC_STATS)))
        out, err = p.communicate(timeout=TIMEOUT_S)
    finally:
        if client is not None:
            client.close()
        _stop(p)
    summary = json.loads(out.strip().splitlines()[-1])
    scenes = client.of(TOPIC_SCENE)
    ticks = [_tick(s) for s in scenes]
    assert ticks == list(range(len(ticks)))
    assert [(_tick(s), _robots(s)) for s in scenes if _robots(s) != {1, 2, 3, 4}] == []
    rec = load(tmp_path / "run.mcap")
    (change,) = [n for n in rec.netem if n.settings["default"]["drop"] == 1.0]
    assert 3 <= change.tick <= summary["ticks"]
    recorded = [json.loads(m.data) for m in rec.contents.messages if m.topic == TOPIC_SCENE]  # the recorder's
    assert [_tick(s) for s in recorded] == list(range(len(recorded))) and len(recorded) >= summary["ticks"]
    for k, rows in rec.deliveries.items():
        sent = [r for r in rows if r[3] not in ("withheld", "halted")]
        assert all(r[2] == 0 for r in sent) if k >= change.tick else all(r[2] > 0 for r in sent), (k, change.tick)
    stats = {r["tick"]: r for r in client.of(TOPIC_STATS)}
    assert all(r["drop_rate"] == 0.0 for k, r in stats.items() if k < change.tick)
    assert all(r["drop_rate"] == 1.0 for k, r in stats.items() if k >= change.tick and r["sent"])



def _tick_periods(rec) -> tuple[list[protocol.TickPeriod], list[protocol.TickPeriod]]:
    """The recorded requests on ``fleet/tick_s`` and the world's answers on ``world/tick_s``."""
    got = {keys.TICK_PERIOD_SET: [], keys.TICK_PERIOD: []}
    for m in rec.contents.messages:
        if m.topic in got:
            got[m.topic].append(protocol.decode(m.data))
    return got[keys.TICK_PERIOD_SET], got[keys.TICK_PERIOD]


def test_a_live_realtime_run_takes_a_tick_period_from_the_next_tick(tmp_path) -> None:
    """run/tick_s: a value out of bounds is rejected with a message; a good one reaches the world,
    which installs it at a tick boundary after the request and says so (recorded, summarised), and
    the parameter then shows it."""
    p = _fleet(*_run_args(tmp_path, "--realtime", "--tick-s", "0.5", "--max-ticks", "14"))
    client = None
    try:
        client = Client(_url_from(p.stderr, "watch in Foxglove"))
        client.subscribe(TOPIC_SCENE, TOPIC_LOG)
        client.watch_parameters("run/tick_s")
        client.until(lambda: len(client.of(TOPIC_SCENE)) >= 2)
        client.set_parameter("run/tick_s", 20.0)
        client.until(lambda: any("run/tick_s: expected seconds within 0.01..10" in t for t in client.statuses))
        assert client.params["run/tick_s"] == 0.5  # rejected: the old period stays
        seen = max(_tick(s) for s in client.of(TOPIC_SCENE))
        client.set_parameter("run/tick_s", 0.2)
        client.until(lambda: client.params.get("run/tick_s") == 0.2)  # the world's acknowledgement
        # the parameter update can overtake the log frame queued just before it (data messages wait
        # in the client's backlog): read on until it is in, before the client stops reading
        client.until(lambda: any("tick period 0.2 s from tick" in m["message"] for m in client.of(TOPIC_LOG)))
        out, err = p.communicate(timeout=TIMEOUT_S)
    finally:
        if client is not None:
            client.close()
        _stop(p)
    summary = json.loads(out.strip().splitlines()[-1])
    (k0, s0), (k, s) = summary["tick_periods"]
    assert (k0, s0, s, summary["tick_s"]) == (0, 0.5, 0.2, 0.5)
    assert seen + 2 <= k <= summary["ticks"]  # the world had begun tick seen + 1 before it was drawn
    requests, answers = _tick_periods(load(tmp_path / "run.mcap"))
    assert answers == [protocol.TickPeriod(k, 0.2)]
    (request,) = requests
    assert request.tick_s == 0.2 and seen < request.tick < k  # never applied to a tick begun before
    assert any(f"tick period 0.2 s from tick {k}" in m["message"] for m in client.of(TOPIC_LOG))


def test_run_tick_s_is_checked_before_it_is_sent() -> None:
    assert tuning.tick_period(0.25, True) == 0.25 and tuning.tick_period(1, True) == 1.0
    for bad in (0.001, 10.5, float("nan"), float("inf"), -1.0):
        with pytest.raises(tuning.TuningError, match="run/tick_s: expected seconds within 0.01..10"):
            tuning.tick_period(bad, True)
    with pytest.raises(tuning.TuningError, match="run/tick_s: expected a number"):
        tuning.tick_period("fast", True)
    with pytest.raises(tuning.TuningError, match="only a --realtime run has a tick period"):
        tuning.tick_period(0.25, False)


@settings(max_examples=100, deadline=None)
@given(st.floats(allow_nan=True, allow_infinity=True))
def test_only_sane_tick_periods_decode(s: float) -> None:
    """On the bus a TickPeriod outside 0.01..10 s (or not finite) is malformed: the world never
    installs it, whoever sealed it."""
    data = protocol.encode(protocol.TickPeriod(3, s))
    if protocol.TICK_S_MIN <= s <= protocol.TICK_S_MAX:
        assert protocol.decode(data) == protocol.TickPeriod(3, s)
    else:
        with pytest.raises(protocol.MessageError, match="TickPeriod: field 'tick_s'"):
            protocol.decode(data)


def test_the_scene_logs_the_worlds_tick_period_not_the_requests() -> None:
    core = _paper_n3_core()
    core.handle(keys.TICK, protocol.encode(protocol.Tick(0)), 0)
    assert core.handle(keys.TICK_PERIOD_SET, protocol.encode(protocol.TickPeriod(0, 0.2)), 1) == []
    assert core.tick_s is None and core.rejected == 0
    (log,) = core.handle(keys.TICK_PERIOD, protocol.encode(protocol.TickPeriod(1, 0.2)), 2)
    assert log.topic == TOPIC_LOG and json.loads(log.data)["message"] == "tick period 0.2 s from tick 1"
    assert core.tick_s == 0.2

def test_a_client_that_never_reads_does_not_hold_the_fleet(tmp_path) -> None:
    p = _fleet(*_run_args(tmp_path))
    client = None
    try:
        client = Client(_url_from(p.stderr, "watch in Foxglove"))
        client.subscribe(TOPIC_SCENE, "foxglove/tf", TOPIC_STATS, TOPIC_LOG)  # then never reads again
        out, err = p.communicate(timeout=TIMEOUT_S)
    finally:
        if client is not None:
            client.close()
        _stop(p)
    assert p.returncode == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["all_arrived"] and summary["ticks"] == 45  # the same run as without a viewer


def test_fleet_replay_serves_every_tick_in_order(n4_reach) -> None:
    p = _fleet("replay", str(n4_reach), "--foxglove", f"127.0.0.1:{free_port()}")
    client = None
    try:
        client = Client(_url_from(p.stdout, "serving"))
        client.subscribe(TOPIC_SCENE)
        request = b"play"
        client.ws.send(struct.pack("<BBfBQI", 3, 0, 1000.0, 0, 0, len(request)) + request)
        rec = load(n4_reach)
        last = max(rec.poses)
        client.until(lambda: any(_tick(s) == last for s in client.of(TOPIC_SCENE)))
    finally:
        if client is not None:
            client.close()
        _stop(p)
    assert p.returncode == 0
    assert [_tick(s) for s in client.of(TOPIC_SCENE)] == list(range(last + 1))
    assert set(rec.ticks) <= set(range(last + 1))



def _reach_ids(scene: dict) -> set[str]:
    return {e["id"] for e in scene["entities"] if e["id"].startswith("reach/")}


def test_the_timeline_swaps_in_another_robots_view_where_it_is(n4_reach) -> None:
    rec = load(n4_reach)
    t = Timeline(recording_frames(rec))
    t.control(True, 1.0, None)
    mid = t.frames[len(t.frames) // 2].log_time
    t.advance(mid)
    cursor = t.cursor
    now = t.replace(recording_frames(rec, 3))
    assert t.cursor == cursor and [f.topic for f in now] == ["foxglove/map", TOPIC_SCENE, TOPIC_STATS]
    assert _reach_ids(json.loads(now[1].data)) == {"reach/1", "reach/2", "reach/4"}
    assert all(_reach_ids(json.loads(f.data)) <= {"reach/1", "reach/2", "reach/4"}
               for f in t.advance(t.end) if f.topic == TOPIC_SCENE)
    with pytest.raises(ValueError, match="robot 9 is not in the fleet"):
        recording_frames(rec, 9)


def test_fleet_replay_draws_the_reach_sets_of_the_selected_robot(n4_reach) -> None:
    p = _fleet("replay", str(n4_reach), "--foxglove", f"127.0.0.1:{free_port()}")
    client = None
    try:
        client = Client(_url_from(p.stdout, "serving"))
        client.subscribe(TOPIC_SCENE)
        client.watch_parameters("view/robot")
        client.set_parameter("view/robot", 9)
        client.until(lambda: any("view/robot: robot 9 is not in the fleet" in t for t in client.statuses))
        assert client.params["view/robot"] == 1
        request = b"seek"
        seek = load(n4_reach).contents.messages[-1].log_time // 2
        client.ws.send(struct.pack("<BBfBQI", 3, 1, 1.0, 1, seek, len(request)) + request)  # pause, seek
        client.until(lambda: len(client.of(TOPIC_SCENE)) >= 1)
        assert _reach_ids(client.of(TOPIC_SCENE)[-1]) == {"reach/2", "reach/3", "reach/4"}
        tick = _tick(client.of(TOPIC_SCENE)[-1])
        client.set_parameter("view/robot", 3)
        client.until(lambda: client.params.get("view/robot") == 3 and len(client.of(TOPIC_SCENE)) >= 2)
    finally:
        if client is not None:
            client.close()
        _stop(p)
    last = client.of(TOPIC_SCENE)[-1]
    assert _tick(last) == tick and _reach_ids(last) == {"reach/1", "reach/2", "reach/4"}

def test_bad_foxglove_addresses_are_user_errors(n4_reach) -> None:
    for args in (["run", "--foxglove", "nowhere"], ["replay", str(n4_reach), "--foxglove", "h:p"]):
        r = subprocess.run(fleet_argv(*args), capture_output=True, text=True, timeout=TIMEOUT_S)
        assert r.returncode == 2 and "--foxglove: expected HOST:PORT" in r.stderr and "Traceback" not in r.stderr
    r = subprocess.run(fleet_argv("run", "--foxglove-wait"), capture_output=True, text=True, timeout=TIMEOUT_S)
    assert r.returncode == 2 and "--foxglove-wait: needs --foxglove" in r.stderr


def test_the_shipped_layout_names_the_live_and_recorded_topics() -> None:
    from importlib.resources import files
    from recordings.foxglove import TOPIC_SCHEMAS
    from recordings.live.frames import STATS_FIELDS
    layout = json.loads(files("recordings").joinpath("foxglove-layout.json").read_text())
    panels, stack = [], [layout["content"]]
    while stack:
        c = stack.pop()
        stack += [i["content"] for i in c.get("items", [])]
        if c.get("type") == "panel":
            panels.append(c)
    kinds = {p["panelType"] for p in panels}
    assert {"ThreeDee", "Parameters", "Plot", "Log"} <= kinds
    (three,) = [p for p in panels if p["panelType"] == "ThreeDee"]
    assert set(three["config"]["topics"]) <= set(TOPICS) | set(TOPIC_SCHEMAS)
    assert three["config"]["followTf"] == "world"
    (plot,) = [p for p in panels if p["panelType"] == "Plot"]
    for series in plot["config"]["paths"]:
        topic, _, path = series["value"].partition(".")
        assert topic == TOPIC_STATS and path in STATS_FIELDS


def test_nothing_is_built_for_topics_no_client_reads(n4_reach) -> None:
    """No client: only the knowledge advances; a client from tick 10 on gets the same scenes."""
    rec = load(n4_reach)
    _, everything = _feed(rec)
    core = LiveScene.from_meta(rec.meta)
    core.watched = frozenset()
    got: list[Frame] = []
    for m in rec.contents.messages:
        if m.topic.startswith("foxglove/"):
            continue
        if core.next_tick == 10 and core.watched == frozenset():
            core.watched = frozenset({TOPIC_SCENE})
        got += core.handle(m.topic, m.data, m.log_time)
    scenes = [f for f in got if f.topic == TOPIC_SCENE]
    assert {f.topic for f in got} <= {"foxglove/map", TOPIC_SCENE}
    want = [f for f in everything if f.topic == TOPIC_SCENE][10:10 + len(scenes)]
    assert scenes and [json.loads(f.data) for f in scenes] == [json.loads(f.data) for f in want]
