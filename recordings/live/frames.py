"""The Foxglove messages of one tick of the live view: a pure function of what the bus said.

What: :func:`tick_scene` builds the ``foxglove/scene`` ``SceneUpdate`` of tick k from a
:class:`TickView` (the poses at the start of the tick, every robot's decision, the fate of every
packet sent in it, the world's events, the selected robot's view of the reach sets); :func:`stats`
the ``fleet/stats`` row; :func:`log_line` a ``foxglove.Log`` message.  Every entity is in frame
``world`` (metres), coloured as in the plots.

Why one scene per tick: Foxglove redraws a topic from its latest message, so one message that first
deletes everything and then holds the whole tick shows exactly that tick, with nothing stale left
from an earlier one, and a client that subscribes late sees a complete picture at once.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from fleet.wire import protocol
from recordings import foxglove as fx
from recordings.style import robot_rgba01
from robot_agent.grid import Cell, GridMap

NOT_SENT = ("withheld", "halted")
STATS_SCHEMA = "asf.TickStats"
DELETE_ALL = 1  # foxglove.SceneEntityDeletion.Type.ALL
LOG_LEVELS = {"info": 2, "warning": 3, "error": 4}  # foxglove.Log.Level


@dataclass
class TickView:
    """What the live view knows of tick ``tick`` when it draws it."""

    tick: int
    poses: protocol.Poses | None = None
    decisions: dict[int, protocol.Decision] = field(default_factory=dict)
    delivery: protocol.Delivery | None = None
    events: list[protocol.Event] = field(default_factory=list)
    selected: int | None = None                      # whose view of the reach sets is drawn
    reach: dict[int, frozenset[Cell]] = field(default_factory=dict)   # j -> R_j as the selected sees it


def link_counts(delivery: protocol.Delivery | None) -> tuple[int, int, int]:
    """(sent, dropped, late) packet-link fates of one tick's delivery."""
    sent = dropped = late = 0
    for row in delivery.links if delivery is not None else ():
        if len(row) < 4 or row[3] in NOT_SENT:
            continue
        sent += 1
        if row[2] == 0:
            dropped += 1
        elif row[3] == "late":
            late += 1
    return sent, dropped, late


def _tile(grid: GridMap, c: Cell, rgba: dict, size: float, z: float) -> dict[str, Any]:
    x, y = grid.centre(tuple(c))
    g = grid.g
    return {"pose": fx.pose(x, y, z), "size": {"x": fx.rounded(size * g), "y": fx.rounded(size * g), "z": 0.004},
            "color": rgba}


def _line(points: list[tuple[float, float]], rgba: dict, kind: int, z: float, width: float = 0.015) -> dict:
    return {"type": kind, "pose": fx.pose(0, 0, 0), "thickness": width, "scale_invariant": False,
            "points": [{"x": fx.rounded(x), "y": fx.rounded(y), "z": z} for x, y in points],
            "color": rgba, "colors": [], "indices": []}


def _outline(grid: GridMap, c: Cell, rgba: dict, z: float) -> dict:
    x, y = grid.centre(tuple(c))
    h = 0.45 * grid.g
    return _line([(x - h, y - h), (x + h, y - h), (x + h, y + h), (x - h, y + h)], rgba, 1, z)


def _intent(grid: GridMap, d: protocol.Decision, ns: int) -> list[dict]:
    """The robot's cell (an outline) and its announced next cell (a tile and an arrow to it)."""
    rid = d.robot
    ents = [fx.entity(ns, f"cell/{rid}", lines=[_outline(grid, d.cell, robot_rgba01(rid, 0.9), 0.008)])]
    cubes, lines = [], []
    if tuple(d.next_cell) != tuple(d.cell):
        cubes.append(_tile(grid, d.next_cell, robot_rgba01(rid, 0.45), 0.6, 0.006))
        lines.append(_line([grid.centre(tuple(d.cell)), grid.centre(tuple(d.next_cell))],
                           robot_rgba01(rid, 0.9), 0, 0.03, 0.02))
    ents.append(fx.entity(ns, f"next/{rid}", cubes=cubes, lines=lines))
    return ents


def _reach(grid: GridMap, view: TickView, ns: int) -> list[dict]:
    """The selected robot's reach sets of the others: translucent tiles in the other robot's colour."""
    ents = []
    for j, cells in sorted(view.reach.items()):
        tiles = [_tile(grid, c, robot_rgba01(j, 0.18), 0.96, 0.001) for c in sorted(cells)]
        ents.append(fx.entity(ns, f"reach/{j}", cubes=tiles))
    return ents


def _dropped(view: TickView, ns: int) -> dict:
    """The links whose packet of this tick was lost (red) or is late (orange), sender to receiver."""
    where = {row[0]: (row[1], row[2]) for row in view.poses.poses} if view.poses else {}
    lost, late = [], []
    for row in view.delivery.links if view.delivery else ():
        if len(row) < 4 or row[3] in NOT_SENT or row[0] not in where or row[1] not in where:
            continue
        if row[2] == 0:
            lost += [where[row[0]], where[row[1]]]
        elif row[3] == "late":
            late += [where[row[0]], where[row[1]]]
    lines = [_line(pts, rgba, 2, 0.16, 0.008) for pts, rgba in
             ((lost, fx.color(0.85, 0.1, 0.1, 0.8)), (late, fx.color(1.0, 0.55, 0.0, 0.8))) if pts]
    return fx.entity(ns, "links/dropped", lines=lines)


def _events(grid: GridMap, view: TickView, ns: int) -> dict:
    cubes, texts = [], []
    for e in view.events:
        for c in e.cells:
            cubes.append(_tile(grid, c, fx.color(0.9, 0.0, 0.0, 0.6), 1.0, 0.012))
        if e.cells:
            x, y = grid.centre(tuple(e.cells[0]))
            texts.append(fx.text(x, y, 0.3, f"{e.kind} {' '.join(f'MR{r}' for r in e.robots)}",
                                 fx.color(0.8, 0.0, 0.0), 0.05))
    return fx.entity(ns, "events", cubes=cubes, texts=texts)


def _hud(grid: GridMap, view: TickView, st: dict[str, Any], ns: int) -> dict:
    """A label above the map: tick, arrived, this tick's losses; its metadata names the tick."""
    x0, y1 = grid.centre((0, grid.height - 1))
    line = (f"tick {view.tick}  arrived {st['arrived']}/{st['robots']}  "
            f"lost {st['dropped']}/{st['sent']}  drop {st['netem_drop']:g}")
    if view.selected is not None and view.reach:
        line += f"  reach sets seen by MR{view.selected}"
    e = fx.entity(ns, "hud", texts=[fx.text(x0, y1 + grid.g, 0.05, line, fx.color(0.1, 0.1, 0.1), 0.07)])
    e["metadata"] = [{"key": "tick", "value": str(view.tick)}, {"key": "robots", "value": str(st["robots"])}]
    return e


def tick_scene(deriver: fx.FoxgloveDeriver, view: TickView, st: dict[str, Any], ns: int) -> dict[str, Any]:
    """The ``foxglove/scene`` message of one tick (see the module docstring)."""
    grid = deriver.grid
    ents: list[dict] = []
    if view.poses is not None:
        ents += deriver.robots_scene(view.poses, ns)["entities"]
    for _rid, d in sorted(view.decisions.items()):
        ents += _intent(grid, d, ns) + deriver.shield_scene(d, ns)["entities"]
    ents += _reach(grid, view, ns)
    ents += [_dropped(view, ns), _events(grid, view, ns), _hud(grid, view, st, ns)]
    return {"deletions": [{"timestamp": fx.time_of(ns), "type": DELETE_ALL, "id": ""}], "entities": ents}


STATS_FIELDS = {"tick": "integer", "robots": "integer", "arrived": "integer", "sent": "integer",
                "dropped": "integer", "late": "integer", "drop_rate": "number", "dropped_total": "integer",
                "overrides": "integer", "netem_drop": "number", "selected": "integer"}
STATS_JSON_SCHEMA: dict[str, Any] = {
    "title": STATS_SCHEMA, "description": "One tick of a fleet: progress and packet losses",
    "type": "object", "properties": {k: {"type": t} for k, t in STATS_FIELDS.items()},
    "required": list(STATS_FIELDS)}


def stats(view: TickView, robots: int, arrived: int, dropped_total: int, overrides: int,
          netem_drop: float) -> dict[str, Any]:
    """The ``fleet/stats`` row of one tick (a Plot panel draws ``drop_rate`` or ``arrived``)."""
    sent, dropped, late = link_counts(view.delivery)
    return {"tick": view.tick, "robots": robots, "arrived": arrived, "sent": sent, "dropped": dropped,
            "late": late, "drop_rate": round(dropped / sent, 6) if sent else 0.0,
            "dropped_total": dropped_total, "overrides": overrides, "netem_drop": float(netem_drop),
            "selected": -1 if view.selected is None else view.selected}


def log_line(ns: int, level: str, message: str, name: str = "fleet") -> dict[str, Any]:
    """A ``foxglove.Log`` message (the Log panel lists the run's events and setting changes)."""
    return {"timestamp": fx.time_of(ns), "level": LOG_LEVELS[level], "message": message, "name": name,
            "file": "", "line": 0}


def transforms(poses: protocol.Poses, ns: int, deriver: fx.FoxgloveDeriver) -> dict[str, Any]:
    return deriver.transforms(poses, ns)
