"""The derived Foxglove channels: well-known schema names, valid JSON against the schema stored in
the file, and contents that follow the raw messages (robots at their poses, blocked cells)."""
from __future__ import annotations

import json

import pytest

from fleet.wire import keys, protocol
from recordings.foxglove import SCENE_UPDATE, TOPIC_SCHEMAS
from recordings.model import load
from recordings.reader import scan


def test_channels_use_the_foxglove_schemas(n4_beta):
    c = scan(n4_beta)
    foxglove = {ch.topic: ch for ch in c.channels.values() if ch.topic.startswith("foxglove/")}
    assert set(foxglove) == set(TOPIC_SCHEMAS)
    for topic, ch in foxglove.items():
        s = c.schemas[ch.schema_id]
        assert ch.message_encoding == "json" and s.encoding == "jsonschema"
        assert s.name == TOPIC_SCHEMAS[topic] and json.loads(s.data)["title"] == s.name
    raw = {ch.topic: ch for ch in c.channels.values() if not ch.topic.startswith("foxglove/")}
    assert all(ch.message_encoding == "msgpack" and ch.schema_id == 0 for ch in raw.values())


def test_every_message_validates_against_its_schema(n4_beta):
    jsonschema = pytest.importorskip("jsonschema")
    c = scan(n4_beta)
    validators = {cid: jsonschema.Draft7Validator(json.loads(c.schemas[ch.schema_id].data))
                  for cid, ch in c.channels.items() if ch.schema_id}
    n = 0
    for m in c.messages:
        if m.channel_id in validators:
            validators[m.channel_id].validate(json.loads(m.data))
            n += 1
    assert n > 0


def test_scene_follows_the_raw_messages(n4_beta):
    c = scan(n4_beta)
    rec = load(n4_beta)
    poses = {}
    for m in c.messages:
        if m.topic == keys.POSES:
            p = protocol.decode(m.data)
            poses[m.log_time] = {r[0]: (r[1], r[2]) for r in p.poses}
    checked = 0
    for m in c.messages:
        if m.topic == "foxglove/robots":
            msg = json.loads(m.data)
            for e in msg["entities"]:
                rid = int(e["id"].split("/")[1])
                pos = e["cylinders"][0]["pose"]["position"]
                x, y = poses[m.log_time][rid]
                assert abs(pos["x"] - x) < 1e-6 and abs(pos["y"] - y) < 1e-6
                checked += 1
        elif m.topic == "foxglove/shield":
            msg = json.loads(m.data)
            ent = {e["id"]: e for e in msg["entities"]}
            (rid,) = {int(k.split("/")[1]) for k in ent}
            d = rec.decisions[m.log_time // 1_000_000_000][rid]
            assert len(ent[f"blocked/{rid}"]["cubes"]) == len(d.blocked)
            assert bool(ent[f"trajectory/{rid}"]["lines"]) == bool(d.trajectory)
    assert checked == 4 * len(poses)
    (first_map,) = [json.loads(m.data) for m in c.messages if m.topic == "foxglove/map"]
    obstacles = {e["id"]: e for e in first_map["entities"]}["map/obstacles"]["cubes"]
    assert len(obstacles) == len(rec.grid.obstacles)
    assert SCENE_UPDATE == "foxglove.SceneUpdate"
