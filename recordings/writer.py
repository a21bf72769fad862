"""MCAP writer shared by ``fleet sim --record`` and the recorder process.

One channel per key pattern (``fleet.wire.keys``), message encoding ``msgpack``, the payload exactly as
it was sent on the wire.  ``log_time`` is the receive time for live recordings; the in-process
simulation has no clock and logs tick ``k`` at ``k * TICK_NS``, so same-seed runs give the same
messages, schemas and attachments byte for byte; only the metadata's provenance fields (creation
time, command line, package versions) differ (tests/recordings/test_golden.py).  Metadata record
``run`` holds scenario, seed, shield, completeness rule, loss model, map and its metres-to-cell
origin, starts and targets, package versions and the command line; the scenario source is
attached as ``scenario.toml``.

Next to the raw channels the writer adds the JSON ``foxglove/*`` channels derived from them
(:mod:`recordings.foxglove`), so one file serves the project's tools and Foxglove alike.  The live
recorder (:mod:`recordings.node` decides, :meth:`end_tick` carries it out) closes every tick's
chunk and flushes it to the OS when the next ``world/tick`` arrives: a killed recorder loses at
most the tick in progress, and ``fleet recover`` salvages the rest.  ``flush_every_tick`` does
the same inside the writer for callers without a node.
"""
from __future__ import annotations

import io
import json
import os
import sys
import time
from dataclasses import fields
from importlib import metadata as pkg_metadata
from pathlib import Path
from typing import Any

from mcap.writer import CompressionType, Writer

from fleet.wire import keys
from fleet.wire.errors import UserError
from recordings import foxglove
from recordings.live.recorded import RecordedScene
from robot_agent.memory import COMPLETENESS, REACH

TICK_NS = 1_000_000_000
ENCODING = "msgpack"
PROFILE = "as-shield-fleet"
FORMAT_VERSION = 1
COMPRESSIONS = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
ROBOT_PARAMS = ("patience", "trigger_prob", "accept_prob", "yield_hold")


def versions() -> dict[str, str]:
    out = {}
    for pkg in ("as-shield-fleet", "eclipse-zenoh", "pybullet", "msgpack", "mcap", "numpy"):
        try:
            out[pkg] = pkg_metadata.version(pkg)
        except pkg_metadata.PackageNotFoundError:
            out[pkg] = "not installed"
    return out


def encode_meta(run_meta: dict[str, Any]) -> dict[str, str]:
    """MCAP metadata values are strings: strings stay, everything else is JSON."""
    return {k: v if isinstance(v, str) else json.dumps(v) for k, v in run_meta.items()}


class McapRecorder:
    """Writes wire messages to an MCAP file, one channel per key pattern, plus Foxglove channels."""

    def __init__(self, path: str | Path, run_meta: dict[str, Any], scenario_source: str = "",
                 chunk_size: int = 64 * 1024, compression: str = "zstd", foxglove_channels: bool = True,
                 flush_every_tick: bool = False, fsync: bool = False) -> None:
        self.path = Path(path)
        if compression not in COMPRESSIONS:
            raise UserError("--compression", f"expected one of {', '.join(COMPRESSIONS)}, got {compression!r}")
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fh = open(self.path, "wb")
        except OSError as exc:
            raise UserError(str(path), f"cannot write recording: {exc.strerror}") from None
        self._compression = COMPRESSIONS[compression]
        self._w = Writer(self._fh, chunk_size=chunk_size, compression=self._compression)
        self._w.start(profile=PROFILE, library=f"as-shield-fleet {versions()['as-shield-fleet']}")
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._seq: dict[int, int] = {}
        self._w.add_metadata("run", encode_meta(run_meta))
        if scenario_source:
            now = time.time_ns()
            self._w.add_attachment(now, now, "scenario.toml", "application/toml", scenario_source.encode())
        self._w.flush()  # header, metadata and attachment are on disk before the first message
        self._deriver = foxglove.FoxgloveDeriver.from_meta(run_meta) if foxglove_channels else None
        self._scene = RecordedScene.from_meta(run_meta) if foxglove_channels else None  # foxglove/scene
        self.flush_every_tick, self.fsync = flush_every_tick, fsync
        self.count = 0          # raw messages written
        self.ticks = 0          # world/tick messages written
        self._unflushed = 0
        self.closed = False

    def channel(self, topic: str, encoding: str = ENCODING, schema: str | None = None) -> int:
        """The channel id of ``topic``, registering it (and its schema) on first use."""
        cid = self._channels.get(topic)
        if cid is None:
            sid = 0
            if schema is not None:
                sid = self._schemas.get(schema, 0)
                if not sid:
                    sid = self._schemas[schema] = self._w.register_schema(
                        schema, foxglove.SCHEMA_ENCODING, foxglove.schema_bytes(schema))
            cid = self._channels[topic] = self._w.register_channel(topic, encoding, sid)
        return cid

    def _add(self, cid: int, log_time_ns: int, payload: bytes, publish_time_ns: int) -> None:
        seq = self._seq.get(cid, 0)
        self._seq[cid] = seq + 1
        self._w.add_message(cid, log_time_ns, payload, publish_time_ns, seq)
        self._unflushed += 1

    def write(self, topic: str, payload: bytes, log_time_ns: int, publish_time_ns: int | None = None) -> None:
        """Write one raw message on channel ``topic`` and the Foxglove messages derived from it."""
        if topic == keys.TICK:
            if self.flush_every_tick and self._unflushed:
                self.end_tick()
            self.ticks += 1
        self._add(self.channel(topic), log_time_ns, payload,
                  publish_time_ns if publish_time_ns is not None else log_time_ns)
        self.count += 1
        if self._deriver is not None:
            for ftopic, data in self._deriver.derive(topic, payload, log_time_ns):
                cid = self.channel(ftopic, foxglove.MESSAGE_ENCODING, foxglove.TOPIC_SCHEMAS[ftopic])
                self._add(cid, log_time_ns, data, log_time_ns)
        if self._scene is not None:
            self._add_scene(self._scene.derive(topic, payload, log_time_ns))

    def _add_scene(self, frames: list[tuple[str, str, bytes, int]]) -> None:
        for ftopic, schema, data, ns in frames:
            self._add(self.channel(ftopic, foxglove.MESSAGE_ENCODING, schema), ns, data, ns)

    def end_tick(self) -> None:
        """Close the chunk in progress and hand it to the OS (and the disk, with ``fsync``)."""
        if self.closed or not self._unflushed:
            return
        self._w.flush()
        if self.fsync:
            os.fsync(self._fh.fileno())
        self._unflushed = 0

    def warm_up(self) -> None:
        """Run every per-message code path once, off the file, before the recorder says it is live.

        Why: a recorder's first messages took 5-30 ms each on an idle machine (imports, the SDK's
        schemas, the map scene, the first zstd chunk), ten times that under load, while lock-step
        ticks take about 30 ms: a recorder killed a few ticks in had written nothing.  The derived
        messages and the scratch chunk go to memory and are dropped; the file is untouched.
        """
        if self._deriver is not None:
            scratch = foxglove.FoxgloveDeriver(self._deriver.grid, self._deriver.roster, self._deriver.r_d,
                                               self._deriver.targets)
            for sample in _warm_samples(self._deriver):
                scratch.derive(*sample)
            for name in set(foxglove.TOPIC_SCHEMAS.values()):
                foxglove.schema_bytes(name)
        w = Writer(io.BytesIO(), compression=self._compression)
        w.start()
        w.add_message(w.register_channel("warm-up", ENCODING, 0), 0, b"\x80" * 64, 0, 0)
        w.flush()

    def sink(self, key: str, payload: bytes, tick: int) -> None:
        """The ``fleet.runtime.sim`` sink: relative key, payload, tick (logged at ``tick * TICK_NS``)."""
        self.write(keys.topic_of("", key), payload, tick * TICK_NS)

    def close(self) -> None:
        """Write the summary and indexes: the file is complete and indexed."""
        if not self.closed:
            if self._scene is not None:
                self._add_scene(self._scene.finish())  # the ticks a run without a summary left
            self._w.finish()
            self._fh.close()
            self.closed = True


def _warm_samples(d: foxglove.FoxgloveDeriver) -> list[tuple[str, bytes, int]]:
    """A ``Poses`` and a ``Decision`` of the run's roster, for :meth:`McapRecorder.warm_up`."""
    from fleet.wire import protocol
    cell = next(iter(d.grid.free_cells()), (0, 0))
    rows = tuple((i, 0.0, 0.0, 0.0, cell[0], cell[1], 0) for i in d.roster)
    poses = protocol.encode(protocol.Poses(0, rows, 0.0))
    dec = protocol.encode(protocol.Decision(0, d.roster[0], cell, 0, 0, 0, False, False, "", "", cell,
                                            (cell,), ((cell[0], cell[1], 0),), ()))
    return [(keys.POSES, poses, 0), (keys.DECISION, dec, 0)]


def robot_params(sc, shield: str) -> dict[str, Any]:
    """The RobotConfig parameters beyond the scenario, so ``fleet resim`` rebuilds the same configs."""
    from fleet.mission.configs import robot_configs
    cfg = next(iter(robot_configs(sc, shield).values()))
    return {f.name: getattr(cfg, f.name) for f in fields(cfg) if f.name in ROBOT_PARAMS}


def run_metadata(sc, shield: str, seed: int, network, source: str, completeness: str = REACH,
                 **extra: Any) -> dict[str, Any]:
    """The ``run`` metadata record (see docs/recording.md); ``extra`` adds or overrides keys.

    ``completeness`` is the rule the robots translate by (docs/semantics.md 3, 3a); ``origin`` the
    cell at metres (0, 0), so that a reader maps recorded poses to cells exactly as the run did.
    """
    if completeness not in COMPLETENESS:
        raise UserError("--completeness", f"expected one of {', '.join(COMPLETENESS)}, got {completeness!r}")
    meta = {"scenario": sc.name, "robots": list(sc.roster), "seed": seed, "shield": shield,
            "completeness": completeness,
            "loss_model": network.describe(), "grid": sc.g, "robot_radius": sc.r_d,
            "position_error": sc.e, "map_rows": sc.grid.rows(), "origin": list(sc.grid.origin),
            "targets": {str(r.robot_id): [list(r.target), r.target_heading] for r in sc.robots},
            "starts": {str(r.robot_id): [list(r.start), r.heading] for r in sc.robots},
            "robot_params": robot_params(sc, shield), "format_version": FORMAT_VERSION,
            "log_time": ("tick * 1e9 ns + the message index in the tick" if source == "fleet sim"
                         else "receive time, ns since the Unix epoch"),
            "versions": versions(), "command_line": " ".join(sys.argv), "source": source,
            "created_wall_clock": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    meta.update(extra)
    return meta


def open_recorder(path: str, sc, args, shield: str, seed: int, network, source: str,
                  completeness: str | None = None) -> McapRecorder:
    """The recorder of ``fleet sim --record``; the completeness rule is ``args.completeness``."""
    rule = completeness or getattr(args, "completeness", None) or REACH
    return McapRecorder(path, run_metadata(sc, shield, seed, network, source, completeness=rule), sc.source)


def default_path(scenario: str, directory: str | Path = "recordings") -> Path:
    """``recordings/<scenario>-<UTC time>.mcap``: the recorder's output when none is given."""
    return Path(directory) / f"{scenario}-{time.strftime('%Y%m%d-%H%M%S', time.gmtime())}.mcap"
