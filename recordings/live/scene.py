"""The live view's sans-IO core: bus messages in, Foxglove frames out, one scene per tick.

What: :class:`LiveScene` takes every message of a run (``handle(topic, payload, log_time_ns)``, the
topic being the key pattern, as in a recording) and returns the :class:`Frame` s to log:

- ``foxglove/map`` once, and again whenever the driver asks (a client subscribed, a seek);
- ``foxglove/tf`` per ``world/poses``;
- ``foxglove/scene``, ``fleet/stats`` once per tick k, when the relay's ``Delivery(k)`` is in (or
  ``Tick(k+1)``, or the end of the run): :func:`recordings.live.frames.tick_scene`;
- ``foxglove/log`` for the world's events and every change of the loss settings or of the
  realtime tick period (the world's ``TickPeriod``, kept in :attr:`LiveScene.tick_s`).

Under ``reach`` it rebuilds every robot's knowledge with the independent
:class:`fleet.safety.ledger.Ledger` (from the packets and their per-link fates, as the world's
monitor does), so the scene can show the reach sets a selected robot holds of the others.

Why sans-IO: the same core serves a running fleet (:mod:`recordings.live.server`) and a recording
(:mod:`recordings.live.playback`), and is tested in memory.  It reads no clock: times come in.  On
the bus it assumes an adversary: a message that does not decode, or names a tick outside the window
it keeps, is counted in :attr:`LiveScene.rejected` and dropped.
"""
from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import msgspec

from fleet.safety.ledger import Ledger
from fleet.wire import keys, protocol
from recordings import foxglove as fx
from recordings.live import frames
from robot_agent.grid import Cell, GridMap
from robot_agent.packet import Packet, PacketError, decode_packet

TOPIC_SCENE = fx.TOPIC_SCENE
TOPIC_LOG = "foxglove/log"
TOPIC_STATS = "fleet/stats"
LOG = "foxglove.Log"
TOPICS = {fx.TOPIC_MAP: fx.SCENE_UPDATE, TOPIC_SCENE: fx.SCENE_UPDATE, fx.TOPIC_TF: fx.FRAME_TRANSFORMS,
          TOPIC_LOG: LOG, TOPIC_STATS: frames.STATS_SCHEMA}
WINDOW = 256        # ticks ahead of the next tick to draw that a message may name
# The per-tick frames are the bulk of the view's JSON: msgspec encodes them about 9x faster than
# the json module (measured on warehouse-large's frames).  Its floats may read 1e-6 for 1e-06, the
# same JSON number; the map and transforms keep ``fx.dump``, byte for byte the recorded channels'.
_dump = msgspec.json.Encoder().encode
PACKET_MEMORY = 64  # ticks a packet is kept for its late copies


@dataclass(frozen=True)
class Frame:
    """One message to log: a topic of :data:`TOPICS`, its JSON bytes, its log time (ns)."""

    topic: str
    data: bytes
    log_time: int


@dataclass
class _Pending:
    poses: dict[int, protocol.Poses] = field(default_factory=dict)
    decisions: dict[int, dict[int, protocol.Decision]] = field(default_factory=dict)
    deliveries: dict[int, protocol.Delivery] = field(default_factory=dict)
    events: dict[int, list[protocol.Event]] = field(default_factory=dict)


class LiveScene:
    """See the module docstring; build one with :meth:`from_meta` (the run metadata)."""

    def __init__(self, grid: GridMap, roster: Iterable[int], r_d: float, targets: dict[int, Cell],
                 starts: dict[int, Cell], completeness: str, shield: str, netem: dict | None = None) -> None:
        self.deriver = fx.FoxgloveDeriver(grid, roster, r_d, targets)
        self.roster = tuple(roster)
        self.ledger = (Ledger(grid, self.roster, starts, completeness, shield == "beta")
                       if completeness == "reach" else None)
        self.selected: int | None = self.roster[0] if self.roster else None
        self.netem = netem or {}
        self.tick_s: float | None = None  # the world's newest TickPeriod (realtime), None before one
        self.next_tick = 0          # the next tick to draw
        self.ledger_tick = -1       # the tick the ledger last began
        self.rejected = 0
        self.arrived: dict[int, bool] = {}   # per robot, from its newest packet
        self.dropped_total = self.overrides = 0
        self._p = _Pending()
        self._packets: dict[tuple[int, int], Packet] = {}
        self._arrivals: dict[int, dict[int, list[tuple[int, int, int]]]] = {}  # k -> r -> (s, t, copies)
        self._halted: dict[int, int] = {}
        self._map_sent = False
        self.watched: frozenset[str] | None = None  # the topics a client reads (None: all); others are not built

    @staticmethod
    def from_meta(meta: dict[str, Any]) -> "LiveScene":
        """A core for the run described by the ``run`` metadata (``recordings.writer.run_metadata``)."""
        d = fx.FoxgloveDeriver.from_meta(meta)
        if d is None:
            raise ValueError("the run metadata has no map (map_rows, grid, robots, robot_radius)")
        starts = {int(k): tuple(v[0]) for k, v in dict(meta.get("starts", {})).items()}
        return LiveScene(d.grid, d.roster, d.r_d, d.targets, starts, str(meta.get("completeness", "strict")),
                         str(meta.get("shield", "beta")), dict(meta.get("loss_model") or {}))

    # -- the driver's requests -----------------------------------------------------------------
    def select(self, robot: int) -> None:
        """Draw the reach sets robot ``robot`` holds (ValueError: not a robot of the fleet)."""
        if robot not in self.roster:
            raise ValueError(f"robot {robot} is not in the fleet (robots {list(self.roster)})")
        self.selected = robot

    def map_frame(self, ns: int) -> Frame:
        self._map_sent = True
        return Frame(fx.TOPIC_MAP, fx.dump(self.deriver.map_scene(ns)), ns)

    def netem_drop(self) -> float:
        return float(self.netem.get("default", {}).get("drop", 0.0) or 0.0)

    # -- events --------------------------------------------------------------------------------
    def handle(self, topic: str, payload: bytes, ns: int) -> list[Frame]:
        """One bus message (``topic`` = its key pattern) received at ``ns``; the frames it completes."""
        out = [] if self._map_sent else [self.map_frame(ns)]
        if topic == keys.PACKET:
            self._on_packet(payload)
            return out
        if topic == keys.TICK_PERIOD_SET:  # a request: the world's TickPeriod on world/tick_s counts
            return out
        try:
            msg = protocol.decode(payload)
        except protocol.MessageError:
            self.rejected += 1
            return out
        tick = getattr(msg, "tick", None)
        if isinstance(tick, int) and not isinstance(msg, protocol.Status) and \
                not self.next_tick - PACKET_MEMORY <= tick <= self.next_tick + WINDOW:
            self.rejected += 1
            return out
        return out + self._on(msg, ns)

    def finish(self, ns: int) -> list[Frame]:
        """The end of the run: draw every tick still pending, then the final poses."""
        last = max([*self._p.poses, *self._p.decisions, *self._p.deliveries, self.next_tick - 1])
        return self._draw_until(last, ns)

    def _on(self, msg: Any, ns: int) -> list[Frame]:
        p = self._p
        if isinstance(msg, protocol.Tick):
            out = self._draw_until(msg.tick - 1, ns)
            self._begin(msg)
            return out
        if isinstance(msg, protocol.Poses):
            p.poses[msg.tick] = msg
            if not self._wanted(fx.TOPIC_TF):
                return []
            return [Frame(fx.TOPIC_TF, fx.dump(self.deriver.transforms(msg, ns)), ns)]
        if isinstance(msg, protocol.Decision) and msg.robot in self.roster:
            p.decisions.setdefault(msg.tick, {})[msg.robot] = msg
        elif isinstance(msg, protocol.Delivery):
            p.deliveries[msg.tick] = msg
            self._queue_arrivals(msg)
            return self._draw_until(msg.tick, ns)
        elif isinstance(msg, protocol.Event):
            p.events.setdefault(msg.tick, []).append(msg)
            who = " ".join(f"MR{r}" for r in msg.robots)
            return self._log(ns, "error", f"tick {msg.tick}: {msg.kind} {who} {msg.detail}".strip())
        elif isinstance(msg, protocol.NetemState) and isinstance(msg.settings, dict):
            self.netem = msg.settings
            return self._log(ns, "info", f"loss settings from tick {msg.tick}: {fx.dump(msg.settings).decode()}")
        elif isinstance(msg, protocol.TickPeriod):
            self.tick_s = msg.tick_s
            return self._log(ns, "info", f"tick period {msg.tick_s:g} s from tick {msg.tick}")
        elif isinstance(msg, protocol.Summary):
            return self.finish(ns)
        return []

    def _wanted(self, topic: str) -> bool:
        return self.watched is None or topic in self.watched

    def _log(self, ns: int, level: str, text: str) -> list[Frame]:
        """A log frame, built only when a client reads the log topic (or nothing filters)."""
        if not self._wanted(TOPIC_LOG):
            return []
        return [Frame(TOPIC_LOG, fx.dump(frames.log_line(ns, level, text)), ns)]

    # -- knowledge (reach) ---------------------------------------------------------------------
    def _on_packet(self, payload: bytes) -> None:
        try:
            pk = decode_packet(payload)
        except PacketError:
            self.rejected += 1
            return
        if pk.sender not in self.roster or not self.next_tick - PACKET_MEMORY <= pk.tick <= self.next_tick + WINDOW:
            self.rejected += 1
            return
        self._packets[(pk.sender, pk.tick)] = pk
        self.arrived[pk.sender] = pk.arrived

    def _queue_arrivals(self, d: protocol.Delivery) -> None:
        """Copies of the packet of s at tick t reach r in its inbox of tick t + 1 + late."""
        for row in d.links:
            if len(row) < 4 or not isinstance(row[2], int) or row[2] <= 0 or row[1] not in self.roster:
                continue
            late = row[4] if len(row) > 4 and isinstance(row[4], int) else 0
            at = d.tick + 1 + max(0, late)
            self._arrivals.setdefault(at, {}).setdefault(row[1], []).append((row[0], d.tick, row[2]))

    def _begin(self, t: protocol.Tick) -> None:
        """Step 1 of tick k in every robot's ledger: the copies delivered for it, the world's news."""
        self._halted = {int(j): int(kh) for j, kh, *_ in t.halted}
        if self.ledger is None or t.tick <= self.ledger_tick:
            return
        rows = self._arrivals.pop(t.tick, {})
        arrivals = {r: [self._packets[(s, tk)] for s, tk, n in got if (s, tk) in self._packets for _ in range(n)]
                    for r, got in rows.items()}
        rejoined = [(int(j), int(kr), (int(x), int(y))) for j, kr, x, y in t.rejoined]
        self.ledger.begin(t.tick, arrivals, self._halted, rejoined)
        self.ledger_tick = t.tick
        for key in [key for key in self._packets if key[1] < t.tick - PACKET_MEMORY]:
            del self._packets[key]
        for k in [k for k in self._arrivals if k < t.tick]:
            del self._arrivals[k]

    def _reach_view(self, k: int) -> dict[int, frozenset[Cell]]:
        i = self.selected
        if self.ledger is None or i is None or self.ledger_tick != k:
            return {}
        return {j: frozenset(self.ledger.reach_set(i, j)) for j in self.roster if j != i}

    # -- drawing -------------------------------------------------------------------------------
    def _draw_until(self, last: int, ns: int) -> list[Frame]:
        out: list[Frame] = []
        while self.next_tick <= last:
            out += self._draw(self.next_tick, ns)
            self.next_tick += 1
        return out

    def _draw(self, k: int, ns: int) -> list[Frame]:
        p = self._p
        drawn = self._wanted(TOPIC_SCENE)
        view = frames.TickView(k, p.poses.pop(k, None), p.decisions.pop(k, {}), p.deliveries.pop(k, None),
                               p.events.pop(k, []), self.selected, self._reach_view(k) if drawn else {})
        for d in (p.poses, p.decisions, p.deliveries, p.events):
            for old in [t for t in d if t < k]:
                del d[old]
        self.dropped_total += frames.link_counts(view.delivery)[1]
        self.overrides += sum(1 for d in view.decisions.values() if d.overridden)
        st = frames.stats(view, len(self.roster), sum(self.arrived.values()), self.dropped_total,
                          self.overrides, self.netem_drop())
        out = [Frame(TOPIC_SCENE, _dump(frames.tick_scene(self.deriver, view, st, ns)), ns)] if drawn else []
        return out + ([Frame(TOPIC_STATS, _dump(st), ns)] if self._wanted(TOPIC_STATS) else [])


def schema_of(topic: str) -> dict[str, Any]:
    """The JSON schema of a live topic: the SDK's for Foxglove types, the project's for ``fleet/stats``."""
    name = TOPICS[topic]
    if name == frames.STATS_SCHEMA:
        return frames.STATS_JSON_SCHEMA
    from recordings.live.schemas import json_schema
    return json_schema(name)
