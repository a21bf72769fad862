"""The derived Foxglove channels: well-known schema names, valid JSON against the schema stored in
the file, and contents that follow the raw messages (robots at their poses, blocked cells).

The schemas in ``recordings.foxglove`` are the project's own copy, so checking messages against them
alone proves nothing about Foxglove.  The authority here is the ``foxglove-sdk`` package (test
extra): its message classes (``foxglove.messages.SceneUpdate`` ...) carry no JSON schema, but
``get_schema()`` returns the type's protobuf ``FileDescriptorSet`` (encoding ``protobuf``), from
which Foxglove's JSON schemas are generated too.  The tests below decode that descriptor, build the
JSON schema of each type from it (snake_case field names, ``time``/``duration`` as ``{sec, nsec}``,
enums as integer constants, every field required, as in Foxglove's published
``schemas/jsonschema``) plus ``additionalProperties: false`` (Foxglove silently ignores an unknown
field, which is exactly the divergence to catch), and check (1) the project's schemas against it,
(2) every recorded message against it with ``jsonschema``, and (3) every recorded message through
the SDK's own constructors (which reject unknown fields and wrong types), encoding it with the SDK
and decoding the protobuf back to the same JSON value.
"""
from __future__ import annotations

import base64
import copy
import json
import struct
from dataclasses import dataclass
from typing import Any

import pytest

from fleet.wire import keys, protocol
from recordings.foxglove import SCENE_UPDATE, SCHEMAS, TOPIC_SCHEMAS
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


# --- the SDK's schemas: a minimal protobuf reader for its FileDescriptorSet -------------------

def _varint(buf: bytes, i: int) -> tuple[int, int]:
    v = shift = 0
    while True:
        b = buf[i]
        i += 1
        v |= (b & 0x7F) << shift
        shift += 7
        if not b & 0x80:
            return v, i


def _wire(buf: bytes):
    """(field number, wire type, value) of every field of one protobuf message."""
    i = 0
    while i < len(buf):
        key, i = _varint(buf, i)
        no, wt = key >> 3, key & 7
        if wt == 0:
            v, i = _varint(buf, i)
        elif wt == 1:
            v, i = buf[i:i + 8], i + 8
        elif wt == 5:
            v, i = buf[i:i + 4], i + 4
        elif wt == 2:
            n, i = _varint(buf, i)
            v, i = buf[i:i + n], i + n
        else:
            raise ValueError(f"wire type {wt}")
        yield no, wt, v


@dataclass(frozen=True)
class _Field:
    name: str
    number: int
    repeated: bool
    type: int  # FieldDescriptorProto.Type
    type_name: str  # full name of a message or enum type, without the leading dot


_MESSAGE, _ENUM = 11, 14
_DOUBLE, _FLOAT, _BOOL, _STRING, _BYTES = 1, 2, 8, 9, 12
_UNSIGNED = {4, 6, 7, 13}  # uint64, fixed64, fixed32, uint32
_SIGNED = {3, 5, 15, 16, 17, 18}  # int64, int32, sfixed32, sfixed64, sint32, sint64
_WKT = {"google.protobuf.Timestamp": "time", "google.protobuf.Duration": "duration"}


@dataclass
class _Descriptors:
    messages: dict[str, dict[str, _Field]]
    enums: dict[str, dict[str, int]]

    @staticmethod
    def parse(data: bytes) -> "_Descriptors":
        d = _Descriptors({}, {})

        def enum(prefix: str, buf: bytes) -> None:
            name, values = "", {}
            for no, _, v in _wire(buf):
                if no == 1:
                    name = v.decode()
                elif no == 2:
                    f = {n: x for n, _, x in _wire(v)}
                    values[f[1].decode()] = f.get(2, 0) - (1 << 64 if f.get(2, 0) >= 1 << 63 else 0)
            d.enums[f"{prefix}.{name}"] = values

        def message(prefix: str, buf: bytes) -> None:
            full = prefix + "." + next(v.decode() for no, _, v in _wire(buf) if no == 1)
            fields: dict[str, _Field] = {}
            for no, _, v in _wire(buf):
                if no == 2:
                    f = {n: x for n, _, x in _wire(v)}
                    fields[f[1].decode()] = _Field(f[1].decode(), f[3], f.get(4) == 3, f[5],
                                                   f.get(6, b"").decode().lstrip("."))
                elif no == 3:
                    message(full, v)
                elif no == 4:
                    enum(full, v)
            d.messages[full] = fields

        for no, _, file in _wire(data):
            if no == 1:
                parts = list(_wire(file))
                package = next((v.decode() for n, _, v in parts if n == 2), "")
                for n, _, v in parts:
                    if n == 4:
                        message(package, v)
                    elif n == 5:
                        enum(package, v)
        return d

    # JSON schema, as Foxglove's generator writes it (plus additionalProperties: false).
    def json_schema(self, full: str) -> dict[str, Any]:
        props = {f.name: self._field_schema(f) for f in self.messages[full].values()}
        return {"title": full, "type": "object", "properties": props, "required": list(props),
                "additionalProperties": False}

    def _field_schema(self, f: _Field) -> dict[str, Any]:
        if f.type == _MESSAGE and f.type_name in _WKT:
            title = _WKT[f.type_name]
            sec = {"type": "integer", "minimum": 0} if title == "time" else {"type": "integer"}
            s = {"type": "object", "title": title, "required": ["sec", "nsec"], "additionalProperties": False,
                 "properties": {"sec": sec, "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}
        elif f.type == _MESSAGE:
            s = self.json_schema(f.type_name)
        elif f.type == _ENUM:
            s = {"title": f.type_name, "oneOf": [{"title": k, "const": v} for k, v in self.enums[f.type_name].items()]}
        elif f.type in (_DOUBLE, _FLOAT):
            s = {"type": "number"}
        elif f.type in _UNSIGNED:
            s = {"type": "integer", "minimum": 0}
        elif f.type in _SIGNED:
            s = {"type": "integer"}
        elif f.type == _BOOL:
            s = {"type": "boolean"}
        elif f.type == _STRING:
            s = {"type": "string"}
        elif f.type == _BYTES:
            s = {"type": "string", "contentEncoding": "base64"}
        else:
            raise ValueError(f"field type {f.type} of {f.name}")
        return {"type": "array", "items": s} if f.repeated else s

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
    for name in SCHEMAS:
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


def _divergences(ours: dict[str, Any], theirs: dict[str, Any], path: str = "") -> list[str]:
    """Where the project's schema ``ours`` says something the SDK's schema ``theirs`` does not."""
    if ours == {"type": "object"}:  # placeholder for a primitive list the project leaves empty
        return [] if theirs.get("type") == "object" else [f"{path}: not an object in the SDK"]
    if "oneOf" in ours or "oneOf" in theirs:
        a, b = ({(o.get("title"), o.get("const")) for o in s.get("oneOf", [])} for s in (ours, theirs))
        return [] if a == b else [f"{path}: enum {sorted(a)} != {sorted(b)}"]
    out = [f"{path}: {k} {ours.get(k)!r} != {theirs.get(k)!r}" for k in ("type", "minimum", "maximum")
           if ours.get(k) != theirs.get(k)]
    if ours.get("type") == "object":
        if ours.get("title") != theirs.get("title"):
            out.append(f"{path}: title {ours.get('title')!r} != {theirs.get('title')!r}")
        props = theirs.get("properties", {})
        for k, sub in ours.get("properties", {}).items():
            if k not in props:
                out.append(f"{path}.{k}: no such field in {theirs.get('title')}")
            else:
                out += _divergences(sub, props[k], f"{path}.{k}")
        out += [f"{path}: required {k!r} is no field" for k in ours.get("required", []) if k not in props]
    if ours.get("type") == "array":
        out += _divergences(ours["items"], theirs.get("items", {}), f"{path}[]")
    return out


def _foxglove_messages(c) -> list[tuple[str, dict[str, Any]]]:
    names = {cid: c.schemas[ch.schema_id].name for cid, ch in c.channels.items() if ch.schema_id}
    return [(names[m.channel_id], json.loads(m.data)) for m in c.messages if m.channel_id in names]


def test_the_project_schemas_match_the_sdk(sdk):
    fm, descriptors = sdk
    for name, ours in SCHEMAS.items():
        assert _divergences(ours, descriptors[name].json_schema(name), name) == []
        assert getattr(fm, name.split(".")[-1]).__doc__.startswith(ours["description"])
    # The check bites: a renamed field, a changed type, a changed enum constant.
    bad = copy.deepcopy(SCHEMAS[SCENE_UPDATE])
    arrow = bad["properties"]["entities"]["items"]["properties"]["arrows"]["items"]
    arrow["properties"]["shaft_len"] = arrow["properties"].pop("shaft_length")
    line = bad["properties"]["entities"]["items"]["properties"]["lines"]["items"]["properties"]
    line["thickness"] = {"type": "integer"}
    line["type"]["oneOf"][0]["const"] = 3
    problems = "\n".join(_divergences(bad, descriptors[SCENE_UPDATE].json_schema(SCENE_UPDATE), SCENE_UPDATE))
    assert "shaft_len: no such field" in problems and "thickness: type" in problems and "type: enum" in problems


def test_every_message_is_valid_for_the_sdk(n4_beta, sdk):
    jsonschema = pytest.importorskip("jsonschema")
    fm, descriptors = sdk
    validators = {name: jsonschema.Draft7Validator(d.json_schema(name)) for name, d in descriptors.items()}
    msgs = _foxglove_messages(scan(n4_beta))
    assert {name for name, _ in msgs} == set(SCHEMAS)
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
    assert jsonschema.Draft7Validator(d.json_schema(SCENE_UPDATE)).is_valid(msg)
    assert _sdk_problems(fm, d, SCENE_UPDATE, msg) is None
    mutate(msg)
    assert not jsonschema.Draft7Validator(d.json_schema(SCENE_UPDATE)).is_valid(msg)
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
