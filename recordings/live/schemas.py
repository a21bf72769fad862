"""The JSON schemas of the Foxglove channels, generated from the ``foxglove-sdk`` message descriptors.

What: :func:`json_schema` returns the JSON schema of a Foxglove well-known type (``foxglove.SceneUpdate``,
``foxglove.FrameTransforms``, ``foxglove.Log``) as Foxglove's generator writes its published
``schemas/jsonschema`` files: snake_case field names, ``time``/``duration`` as ``{sec, nsec}``, enums as
integer constants, every field listed as required.

Why from the SDK: the SDK's message classes carry no JSON schema, but ``get_schema()`` returns the
type's protobuf ``FileDescriptorSet``, the source Foxglove generates its JSON schemas from.  Reading
that descriptor (a minimal protobuf reader below, no protobuf dependency) makes the SDK the one
authority on field names and types, so a recording or a live channel never carries a hand-written
schema that could drift from Foxglove's.
"""
from __future__ import annotations

import functools
import json
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

_MESSAGE, _ENUM = 11, 14
_DOUBLE, _FLOAT, _BOOL, _STRING, _BYTES = 1, 2, 8, 9, 12
_UNSIGNED = {4, 6, 7, 13}  # uint64, fixed64, fixed32, uint32
_SIGNED = {3, 5, 15, 16, 17, 18}  # int64, int32, sfixed32, sfixed64, sint32, sint64
WELL_KNOWN = {"google.protobuf.Timestamp": "time", "google.protobuf.Duration": "duration"}


def _varint(buf: bytes, i: int) -> tuple[int, int]:
    v = shift = 0
    while True:
        b = buf[i]
        i += 1
        v |= (b & 0x7F) << shift
        shift += 7
        if not b & 0x80:
            return v, i


def wire_fields(buf: bytes) -> Iterator[tuple[int, int, Any]]:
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
class Field:
    """One field of a descriptor: ``type`` is ``FieldDescriptorProto.Type``."""

    name: str
    number: int
    repeated: bool
    type: int
    type_name: str  # full name of a message or enum type, without the leading dot


@dataclass
class Descriptors:
    """The message and enum types of one ``FileDescriptorSet``."""

    messages: dict[str, dict[str, Field]]
    enums: dict[str, dict[str, int]]

    @classmethod
    def parse(cls, data: bytes) -> "Descriptors":
        d = cls({}, {})
        for no, _, file in wire_fields(data):
            if no == 1:
                parts = list(wire_fields(file))
                package = next((v.decode() for n, _, v in parts if n == 2), "")
                for n, _, v in parts:
                    if n == 4:
                        d._message(package, v)
                    elif n == 5:
                        d._enum(package, v)
        return d

    def _enum(self, prefix: str, buf: bytes) -> None:
        name, values = "", {}
        for no, _, v in wire_fields(buf):
            if no == 1:
                name = v.decode()
            elif no == 2:
                f = {n: x for n, _, x in wire_fields(v)}
                values[f[1].decode()] = f.get(2, 0) - (1 << 64 if f.get(2, 0) >= 1 << 63 else 0)
        self.enums[f"{prefix}.{name}"] = values

    def _message(self, prefix: str, buf: bytes) -> None:
        full = prefix + "." + next(v.decode() for no, _, v in wire_fields(buf) if no == 1)
        fields: dict[str, Field] = {}
        for no, _, v in wire_fields(buf):
            if no == 2:
                f = {n: x for n, _, x in wire_fields(v)}
                fields[f[1].decode()] = Field(f[1].decode(), f[3], f.get(4) == 3, f[5],
                                              f.get(6, b"").decode().lstrip("."))
            elif no == 3:
                self._message(full, v)
            elif no == 4:
                self._enum(full, v)
        self.messages[full] = fields

    def json_schema(self, full: str) -> dict[str, Any]:
        """The JSON schema of message type ``full``, as Foxglove's generator writes it."""
        props = {f.name: self._field_schema(f) for f in self.messages[full].values()}
        return {"title": full, "type": "object", "properties": props, "required": list(props)}

    def _field_schema(self, f: Field) -> dict[str, Any]:
        s = self._scalar_schema(f)
        return {"type": "array", "items": s} if f.repeated else s

    def _scalar_schema(self, f: Field) -> dict[str, Any]:
        if f.type == _MESSAGE and f.type_name in WELL_KNOWN:
            title = WELL_KNOWN[f.type_name]
            sec = {"type": "integer", "minimum": 0} if title == "time" else {"type": "integer"}
            return {"type": "object", "title": title, "required": ["sec", "nsec"],
                    "properties": {"sec": sec, "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}
        if f.type == _MESSAGE:
            return self.json_schema(f.type_name)
        if f.type == _ENUM:
            return {"title": f.type_name,
                    "oneOf": [{"title": k, "const": v} for k, v in self.enums[f.type_name].items()]}
        simple = {_DOUBLE: "number", _FLOAT: "number", _BOOL: "boolean", _STRING: "string"}
        if f.type in simple:
            return {"type": simple[f.type]}
        if f.type in _UNSIGNED:
            return {"type": "integer", "minimum": 0}
        if f.type in _SIGNED:
            return {"type": "integer"}
        if f.type == _BYTES:
            return {"type": "string", "contentEncoding": "base64"}
        raise ValueError(f"field type {f.type} of {f.name}")


def sdk_class(name: str) -> Any:
    """The SDK's message class of ``foxglove.X`` (ImportError when foxglove-sdk is missing)."""
    import foxglove.messages as fm
    return getattr(fm, name.split(".")[-1])


@functools.lru_cache(maxsize=None)
def descriptors(name: str) -> Descriptors:
    """The decoded descriptor set of the SDK's ``name`` (e.g. ``foxglove.SceneUpdate``)."""
    s = sdk_class(name).get_schema()
    if (s.name, s.encoding) != (name, "protobuf"):
        raise ValueError(f"the SDK's schema of {name} is {s.name!r} in {s.encoding!r}, not protobuf")
    return Descriptors.parse(bytes(s.data))


@functools.lru_cache(maxsize=None)
def json_schema(name: str) -> dict[str, Any]:
    """The JSON schema of the SDK's ``name``, with the SDK's one-line description."""
    doc = (sdk_class(name).__doc__ or "").strip().splitlines()
    s = descriptors(name).json_schema(name)
    return {"title": name, "description": doc[0].strip() if doc else "", **s}


def schema_bytes(name: str) -> bytes:
    """The schema record data of ``name`` (compact, deterministic JSON)."""
    return json.dumps(json_schema(name), separators=(",", ":")).encode()
