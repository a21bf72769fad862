"""Foxglove-viewable channels derived from the raw wire messages while a recording is written.

Opening a recording in Foxglove (or Lichtblick) shows the fleet moving in the 3D panel: the raw
channels are msgpack, which Foxglove cannot draw, so next to them the writer adds JSON channels
with Foxglove's well-known schemas (schema encoding ``jsonschema``, message encoding ``json``):

- ``foxglove/map`` (``foxglove.SceneUpdate``, once, at the first message): the floor, the
  obstacle cells as cubes, every robot's target as a flat ring with a label;
- ``foxglove/robots`` (``foxglove.SceneUpdate``, per ``world/poses``): each robot as a cylinder
  of radius r_d at its sensed pose, an arrow for its heading and an ``MRi`` label;
- ``foxglove/tf`` (``foxglove.FrameTransforms``, per ``world/poses``): ``world -> robot_i``;
- ``foxglove/shield`` (``foxglove.SceneUpdate``, per ``robot/*/decision``): the robot's blocked
  cells as translucent tiles, its avoidance trajectory as a line strip, and a label when the
  shield overrode it;
- ``foxglove/scene`` (``foxglove.SceneUpdate``, once per tick): the live view's whole scene of the
  tick (:mod:`recordings.live.recorded`), so the shipped layout shows a recording as it shows a
  running fleet.

The schemas are the ``foxglove-sdk`` package's own: :mod:`recordings.live.schemas` generates each
JSON schema from the SDK's message descriptor, so a recording opens in Foxglove with nothing to
configure and no hand-written schema can drift from Foxglove's.  ``tests/recordings/test_foxglove.py``
checks every recorded message through the SDK's constructors.  The live view
(:mod:`recordings.live`) builds its per-tick scene from the same builders.

Everything is a pure function of the raw messages and the run metadata, so same-seed simulations
give byte-identical derived channels.
"""
from __future__ import annotations

import json
import math
from collections.abc import Iterable
from typing import Any

from fleet.wire import keys, protocol
from recordings.style import robot_rgba01
from robot_agent.grid import GridMap

MESSAGE_ENCODING = "json"
SCHEMA_ENCODING = "jsonschema"
FRAME = "world"
TOPIC_MAP = "foxglove/map"
TOPIC_ROBOTS = "foxglove/robots"
TOPIC_TF = "foxglove/tf"
TOPIC_SHIELD = "foxglove/shield"
TOPIC_SCENE = "foxglove/scene"  # the live view's per-tick scene (recordings.live.recorded writes it)
SCENE_UPDATE = "foxglove.SceneUpdate"
FRAME_TRANSFORMS = "foxglove.FrameTransforms"
TOPIC_SCHEMAS = {TOPIC_MAP: SCENE_UPDATE, TOPIC_ROBOTS: SCENE_UPDATE, TOPIC_SHIELD: SCENE_UPDATE,
                 TOPIC_TF: FRAME_TRANSFORMS, TOPIC_SCENE: SCENE_UPDATE}
ROBOT_HEIGHT = 0.1
OBSTACLE_HEIGHT = 0.12


# --- JSON schemas: the SDK's -------------------------------------------------------------------

def schema_bytes(name: str) -> bytes:
    """The schema record data of ``name``: the SDK's JSON schema (:mod:`recordings.live.schemas`)."""
    from recordings.live.schemas import schema_bytes as sdk_schema_bytes
    return sdk_schema_bytes(name)


# --- message builders ----------------------------------------------------------------------

def _time(ns: int) -> dict[str, int]:
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _r(v: float) -> float:
    return round(float(v), 6)


def _pose(x: float, y: float, z: float, theta: float = 0.0) -> dict[str, Any]:
    return {"position": {"x": _r(x), "y": _r(y), "z": _r(z)},
            "orientation": {"x": 0.0, "y": 0.0, "z": _r(math.sin(theta / 2)), "w": _r(math.cos(theta / 2))}}


def _color(r: float, g: float, b: float, a: float = 1.0) -> dict[str, float]:
    return {"r": r, "g": g, "b": b, "a": a}


def _entity(ns: int, eid: str, **prims: list) -> dict[str, Any]:
    e: dict[str, Any] = {"timestamp": _time(ns), "frame_id": FRAME, "id": eid,
                         "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": False, "metadata": []}
    for kind in ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models"):
        e[kind] = prims.get(kind, [])
    return e


def _text(x: float, y: float, z: float, text: str, color: dict, size: float = 0.06) -> dict[str, Any]:
    return {"pose": _pose(x, y, z), "billboard": True, "font_size": size, "scale_invariant": False,
            "color": color, "text": text}


def _dump(msg: dict[str, Any]) -> bytes:
    return json.dumps(msg, separators=(",", ":")).encode()


# The builders the live scene (recordings.live.frames) shares with the recorded channels.
time_of, pose, color, entity, text, dump, rounded = _time, _pose, _color, _entity, _text, _dump, _r


class FoxgloveDeriver:
    """Turns raw messages into Foxglove messages; needs the run metadata for the map and sizes."""

    def __init__(self, grid: GridMap, roster: Iterable[int], r_d: float,
                 targets: dict[int, tuple[int, int]] | None = None) -> None:
        self.grid, self.roster, self.r_d = grid, tuple(roster), r_d
        self.targets = targets or {}
        self._map_sent = False

    @staticmethod
    def from_meta(meta: dict[str, Any]) -> "FoxgloveDeriver | None":
        """A deriver for a run described by ``recordings.writer.run_metadata``; None if it lacks a map."""
        try:
            o = meta.get("origin")
            grid = GridMap.from_rows(list(meta["map_rows"]), float(meta["grid"]),
                                     (int(o[0]), int(o[1])) if isinstance(o, (list, tuple)) and len(o) == 2 else None)
            targets = {int(k): tuple(v[0]) for k, v in dict(meta.get("targets", {})).items()}
            return FoxgloveDeriver(grid, [int(r) for r in meta["robots"]], float(meta["robot_radius"]), targets)
        except (KeyError, TypeError, ValueError):
            return None

    def derive(self, topic: str, payload: bytes, log_time: int) -> list[tuple[str, bytes]]:
        """The Foxglove messages (topic, JSON bytes) that raw message ``topic``/``payload`` yields."""
        out: list[tuple[str, bytes]] = []
        if not self._map_sent:
            self._map_sent = True
            out.append((TOPIC_MAP, _dump(self.map_scene(log_time))))
        if topic not in (keys.POSES, keys.DECISION):
            return out
        try:
            msg = protocol.decode(payload)
        except protocol.MessageError:
            return out
        if isinstance(msg, protocol.Poses):
            out.append((TOPIC_ROBOTS, _dump(self.robots_scene(msg, log_time))))
            out.append((TOPIC_TF, _dump(self.transforms(msg, log_time))))
        elif isinstance(msg, protocol.Decision):
            out.append((TOPIC_SHIELD, _dump(self.shield_scene(msg, log_time))))
        return out

    def map_scene(self, ns: int) -> dict[str, Any]:
        g = self.grid.g
        cubes = []
        for c in sorted(self.grid.obstacles):
            x, y = self.grid.centre(c)
            cubes.append({"pose": _pose(x, y, OBSTACLE_HEIGHT / 2), "size": {"x": g, "y": g, "z": OBSTACLE_HEIGHT},
                          "color": _color(0.3, 0.3, 0.3)})
        x0, y0 = self.grid.centre((0, 0))
        x1, y1 = self.grid.centre((self.grid.width - 1, self.grid.height - 1))
        floor = {"pose": _pose((x0 + x1) / 2, (y0 + y1) / 2, -0.005),
                 "size": {"x": _r(x1 - x0 + g), "y": _r(y1 - y0 + g), "z": 0.01},
                 "color": _color(0.95, 0.95, 0.95)}
        rings, labels = [], []
        for rid, cell in sorted(self.targets.items()):
            x, y = self.grid.centre(cell)
            rings.append({"pose": _pose(x, y, 0.002), "size": {"x": _r(0.8 * g), "y": _r(0.8 * g), "z": 0.004},
                          "bottom_scale": 1.0, "top_scale": 1.0, "color": robot_rgba01(rid, 0.35)})
            labels.append(_text(x, y, 0.03, f"T{rid}", robot_rgba01(rid)))
        return {"deletions": [], "entities": [
            _entity(ns, "map/floor", cubes=[floor]), _entity(ns, "map/obstacles", cubes=cubes),
            _entity(ns, "map/targets", cylinders=rings, texts=labels)]}

    def robots_scene(self, poses: protocol.Poses, ns: int) -> dict[str, Any]:
        ents = []
        d = 2 * self.r_d
        for rid, x, y, theta, *_ in poses.poses:
            col = robot_rgba01(rid)
            body = {"pose": _pose(x, y, ROBOT_HEIGHT / 2, theta), "size": {"x": _r(d), "y": _r(d), "z": ROBOT_HEIGHT},
                    "bottom_scale": 1.0, "top_scale": 1.0, "color": col}
            nose = {"pose": _pose(x, y, ROBOT_HEIGHT + 0.01, theta), "shaft_length": _r(0.6 * self.r_d),
                    "shaft_diameter": 0.012, "head_length": _r(0.5 * self.r_d), "head_diameter": 0.03,
                    "color": _color(0.0, 0.0, 0.0)}
            ents.append(_entity(ns, f"robot/{rid}", cylinders=[body], arrows=[nose],
                                texts=[_text(x, y, ROBOT_HEIGHT + 0.06, f"MR{rid}", col)]))
        return {"deletions": [], "entities": ents}

    def transforms(self, poses: protocol.Poses, ns: int) -> dict[str, Any]:
        out = []
        for rid, x, y, theta, *_ in poses.poses:
            p = _pose(x, y, 0.0, theta)
            out.append({"timestamp": _time(ns), "parent_frame_id": FRAME, "child_frame_id": f"robot_{rid}",
                        "translation": p["position"], "rotation": p["orientation"]})
        return {"transforms": out}

    def shield_scene(self, d: protocol.Decision, ns: int) -> dict[str, Any]:
        g, rid = self.grid.g, d.robot
        tiles = []
        for c in d.blocked:
            x, y = self.grid.centre(tuple(c))
            tiles.append({"pose": _pose(x, y, 0.003), "size": {"x": _r(0.9 * g), "y": _r(0.9 * g), "z": 0.006},
                          "color": robot_rgba01(rid, 0.3)})
        lines = []
        if d.trajectory:
            pts = []
            for cx, cy, _h in d.trajectory:
                x, y = self.grid.centre((cx, cy))
                pts.append({"x": _r(x), "y": _r(y), "z": 0.02})
            lines.append({"type": 0, "pose": _pose(0, 0, 0), "thickness": 0.02, "scale_invariant": False,
                          "points": pts, "color": robot_rgba01(rid, 0.9), "colors": [], "indices": []})
        texts = []
        if d.overridden or d.event:
            label = d.event or (f"held: {d.reason}" if d.reason else "overridden")
            x, y = self.grid.centre(tuple(d.cell))
            texts.append(_text(x, y, ROBOT_HEIGHT + 0.12, label, _color(0.1, 0.1, 0.1), 0.045))
        return {"deletions": [], "entities": [
            _entity(ns, f"blocked/{rid}", cubes=tiles), _entity(ns, f"trajectory/{rid}", lines=lines),
            _entity(ns, f"status/{rid}", texts=texts)]}
