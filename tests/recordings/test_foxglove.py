"""The derived Foxglove channels: well-known schema names, the SDK's own schemas stored in the file,
valid messages, and contents that follow the raw messages (robots at their poses, blocked cells).

The authority is the ``foxglove-sdk`` package: its message classes (``foxglove.messages.SceneUpdate``
...) carry no JSON schema, but ``get_schema()`` returns the type's protobuf ``FileDescriptorSet``,
from which the recorded JSON schemas are generated (``recordings.live.schemas``).  The tests check
(1) that the file stores exactly those schemas, and that every field they name is a keyword of the
SDK's constructor; (2) every recorded message with ``jsonschema`` against them plus
``additionalProperties: false`` (Foxglove silently ignores an unknown field, which is exactly the
divergence to catch); (3) every recorded message through the SDK's own constructors (which reject
unknown fields and wrong types), encoding it with the SDK and decoding the protobuf back to the
same JSON value; and that each check bites on a mutated message.
"""
from __future__ import annotations

import base64
import json
import struct
from dataclasses import dataclass
from typing import Any

import pytest

from fleet.wire import keys, protocol
from recordings.foxglove import SCENE_UPDATE, TOPIC_SCHEMAS
from recordings.live.schemas import WELL_KNOWN as _WKT
from recordings.live.schemas import Descriptors, Field, json_schema, wire_fields as _wire
from recordings.live.schemas import _varint as _varint_of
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


# --- the SDK's schemas: its descriptors, and protobuf bytes back to JSON --------------------------

_MESSAGE, _ENUM = 11, 14  # FieldDescriptorProto.Type
_DOUBLE, _FLOAT, _BOOL, _STRING, _BYTES = 1, 2, 8, 9, 12
_Field = Field
_varint = _varint_of


def _strict(schema: dict[str, Any]) -> dict[str, Any]:
    """``schema`` with ``additionalProperties: false`` on every object (Foxglove silently ignores an
    unknown field, which is exactly the divergence to catch)."""
    if isinstance(schema, dict):
        out = {k: _strict(v) for k, v in schema.items()}
        if out.get("type") == "object" and "properties" in out:
            out["additionalProperties"] = False
        return out
    if isinstance(schema, list):
        return [_strict(v) for v in schema]
    return schema


class _Descriptors(Descriptors):
    """The product's descriptor reader (recordings.live.schemas) plus a protobuf decoder."""

    # Protobuf bytes (as the SDK encodes them) back to the JSON value.
    def decode(self, full: str, buf: bytes) -> dict[str, Any]:
        fields = self.messages[full]
        by_number = {f.number: f for f in fields.values()}
        out: dict[str, Any] = {f.name: [] if f.repeated else self._default(f) for f in fields.values()}
        for no, wt, v in _wire(buf):
            f = by_number[no]
            if f.repeated and wt == 2 and f.type not in (_STRING, _BYTES, _MESSAGE):
                vals = list(self._packed(f, v))
            else:
                vals = [self._scalar(f, v)]
            if f.repeated:
                out[f.name].extend(vals)
            else:
                out[f.name] = vals[-1]
        if full in _WKT:
            return {"sec": out["seconds"], "nsec": out["nanos"]}
        return out

    def _default(self, f: _Field) -> Any:
        if f.type == _MESSAGE:
            return self.decode(f.type_name, b"")
        return {_DOUBLE: 0.0, _FLOAT: 0.0, _BOOL: False, _STRING: "", _BYTES: ""}.get(f.type, 0)

    def _packed(self, f: _Field, buf: bytes):
        i = 0
        while i < len(buf):
            if f.type in (_DOUBLE, 6, 16):
                yield self._scalar(f, buf[i:i + 8])
                i += 8
            elif f.type in (_FLOAT, 7, 15):
                yield self._scalar(f, buf[i:i + 4])
                i += 4
            else:
                v, i = _varint(buf, i)
                yield self._scalar(f, v)

    def _scalar(self, f: _Field, v: Any) -> Any:
        t = f.type
        if t == _MESSAGE:
            return self.decode(f.type_name, v)
        fmt = {_DOUBLE: "<d", _FLOAT: "<f", 6: "<Q", 7: "<I", 15: "<i", 16: "<q"}.get(t)
        if fmt:
            return struct.unpack(fmt, v)[0]
        if t == _STRING:
            return v.decode()
        if t == _BYTES:
            return base64.b64encode(v).decode()
        if t == _BOOL:
            return bool(v)
        if t in (17, 18):
            return (v >> 1) ^ -(v & 1)
        return v - (1 << 64) if t in (3, 5, _ENUM) and v >= 1 << 63 else v


@pytest.fixture(scope="module")
def sdk():
    """``foxglove.messages`` and the decoded descriptors of every schema the project writes."""
    fm = pytest.importorskip("foxglove.messages", reason="needs foxglove-sdk (the test extra)")
    descriptors = {}
    for name in sorted(set(TOPIC_SCHEMAS.values())):
        s = getattr(fm, name.split(".")[-1]).get_schema()
        assert (s.name, s.encoding) == (name, "protobuf")
        descriptors[name] = _Descriptors.parse(bytes(s.data))
    return fm, descriptors


def _to_sdk(fm, d: _Descriptors, full: str, obj: dict[str, Any]):
    """``obj`` built with the SDK's constructors: an unknown field or a wrong type raises TypeError."""
    if full in _WKT:
        return getattr(fm, full.split(".")[-1])(**obj)
    fields = d.messages[full]
    kwargs = {}
    for k, v in obj.items():
        f = fields.get(k)
        if f is None:  # let the SDK itself reject the name
            kwargs[k] = v
            continue
        kwargs[k] = [_sdk_value(fm, d, f, x) for x in v] if f.repeated else _sdk_value(fm, d, f, v)
    return getattr(fm, full.split(".")[-1])(**kwargs)


def _sdk_value(fm, d: _Descriptors, f: _Field, v: Any) -> Any:
    if f.type == _MESSAGE:
        if not isinstance(v, dict):
            raise TypeError(f"{f.name}: {v!r} is not an object")
        return _to_sdk(fm, d, f.type_name, v)
    if f.type == _ENUM:  # e.g. foxglove.LinePrimitive.Type -> foxglove.messages.LinePrimitiveLineType
        parent = f.type_name.split(".")[-2]
        members = {"".join(w.capitalize() for w in k.split("_")) for k in d.enums[f.type_name]}
        (cls,) = [c for n, c in vars(fm).items() if n.startswith(parent) and isinstance(c, type)
                  and members <= set(dir(c))]
        matches = [getattr(cls, m) for m in members if getattr(cls, m).value == v and type(v) is int]
        if not matches:
            raise TypeError(f"{f.name}: {v!r} is not a {f.type_name}")
        return matches[0]
    return v


def _sdk_problems(fm, d: _Descriptors, name: str, msg: dict[str, Any]) -> str | None:
    """Why ``msg`` is not a valid ``name`` for the SDK, or None: constructors, encode, decode, compare."""
    try:
        encoded = _to_sdk(fm, d, name, msg).encode()
    except (TypeError, ValueError, OverflowError) as e:
        return f"{type(e).__name__}: {e}"
    back = d.decode(name, encoded)
    return None if back == msg else "the SDK's encoding decodes to a different message"


def _foxglove_messages(c) -> list[tuple[str, dict[str, Any]]]:
    names = {cid: c.schemas[ch.schema_id].name for cid, ch in c.channels.items() if ch.schema_id}
    return [(names[m.channel_id], json.loads(m.data)) for m in c.messages if m.channel_id in names]


def test_the_recorded_schemas_are_the_sdks(n4_beta, sdk):
    fm, descriptors = sdk
    c = scan(n4_beta)
    for ch in c.channels.values():
        if ch.topic.startswith("foxglove/"):
            s = c.schemas[ch.schema_id]
            recorded = json.loads(s.data)
            assert recorded == json_schema(s.name) == {"description": recorded["description"],
                                                       **descriptors[s.name].json_schema(s.name)}
            assert getattr(fm, s.name.split(".")[-1]).__doc__.strip().startswith(recorded["description"])


def test_the_schema_fields_are_the_sdk_constructors(sdk):
    """Every field the generated schemas name is a keyword of the SDK's constructor, and a name the
    SDK does not know is rejected by it (so the schemas cannot invent a field)."""
    fm, descriptors = sdk
    checked = 0
    for d in descriptors.values():
        for full, fields in d.messages.items():
            if not full.startswith("foxglove.") or full.count(".") > 1:
                continue
            cls = getattr(fm, full.split(".")[-1])
            for name, f in fields.items():
                plain = {_DOUBLE: 0.0, _FLOAT: 0.0, _BOOL: False, _STRING: "", _BYTES: b""}.get(f.type, 0)
                value = [] if f.repeated else None if f.type == _MESSAGE else plain
                value = _sdk_value(fm, d, f, 0) if f.type == _ENUM and not f.repeated else value
                cls(**{name: value})
                checked += 1
            with pytest.raises(TypeError):
                cls(shaft_len=None)
    assert checked > 50


def test_every_message_is_valid_for_the_sdk(n4_beta, sdk):
    jsonschema = pytest.importorskip("jsonschema")
    fm, descriptors = sdk
    validators = {name: jsonschema.Draft7Validator(_strict(d.json_schema(name))) for name, d in descriptors.items()}
    msgs = _foxglove_messages(scan(n4_beta))
    assert {name for name, _ in msgs} == set(TOPIC_SCHEMAS.values())
    for name, msg in msgs:
        validators[name].validate(msg)
        assert _sdk_problems(fm, descriptors[name], name, msg) is None, msg


@pytest.mark.parametrize("mutate", [
    pytest.param(lambda m: m["entities"][0]["arrows"][0].update(shaft_len=m["entities"][0]["arrows"][0].pop("shaft_length")),
                 id="renamed-field"),
    pytest.param(lambda m: m["entities"][0]["texts"][0].update(font_size="0.06"), id="number-as-string"),
    pytest.param(lambda m: m["entities"][0].update(frame_locked=0), id="int-for-bool"),
    pytest.param(lambda m: m["entities"][0]["timestamp"].update(nsec=0.5), id="float-for-integer"),
    pytest.param(lambda m: m["entities"][0]["cylinders"][0].update(color=[1, 0, 0, 1]), id="array-for-message"),
])
def test_a_diverging_message_is_caught(n4_beta, sdk, mutate):
    jsonschema = pytest.importorskip("jsonschema")
    fm, descriptors = sdk
    d = descriptors[SCENE_UPDATE]
    msg = next(m for name, m in _foxglove_messages(scan(n4_beta))
               if name == SCENE_UPDATE and m["entities"] and m["entities"][0]["arrows"])
    assert jsonschema.Draft7Validator(_strict(d.json_schema(SCENE_UPDATE))).is_valid(msg)
    assert _sdk_problems(fm, d, SCENE_UPDATE, msg) is None
    mutate(msg)
    assert not jsonschema.Draft7Validator(_strict(d.json_schema(SCENE_UPDATE))).is_valid(msg)
    assert _sdk_problems(fm, d, SCENE_UPDATE, msg) is not None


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
