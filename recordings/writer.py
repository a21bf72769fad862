"""MCAP writer shared by ``fleet sim --record`` and the recorder process.

One channel per key pattern (``fleet.keys``), message encoding ``msgpack``, the payload exactly as
it was sent on the wire.  ``log_time`` is the receive time for live recordings; the in-process
simulation has no clock and logs tick ``k`` at ``k * TICK_NS`` so same-seed runs give identical
files.  Metadata record ``run`` holds scenario, seed, shield, loss model, package versions and
the command line; the scenario source is attached as ``scenario.toml``.
"""
from __future__ import annotations

import json
import sys
import time
from importlib import metadata as pkg_metadata
from pathlib import Path
from typing import Any

from mcap.writer import CompressionType, Writer

from fleet import keys
from fleet.errors import UserError

TICK_NS = 1_000_000_000
ENCODING = "msgpack"
PROFILE = "as-shield-fleet"


def versions() -> dict[str, str]:
    out = {}
    for pkg in ("as-shield-fleet", "eclipse-zenoh", "pybullet", "msgpack", "mcap", "numpy"):
        try:
            out[pkg] = pkg_metadata.version(pkg)
        except pkg_metadata.PackageNotFoundError:
            out[pkg] = "not installed"
    return out


class McapRecorder:
    """Writes wire messages to an MCAP file, one channel per key pattern."""

    def __init__(self, path: str | Path, run_meta: dict[str, Any], scenario_source: str = "",
                 chunk_size: int = 64 * 1024) -> None:
        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fh = open(self.path, "wb")
        except OSError as exc:
            raise UserError(str(path), f"cannot write recording: {exc.strerror}") from None
        self._w = Writer(self._fh, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._w.start(profile=PROFILE, library=f"as-shield-fleet {versions()['as-shield-fleet']}")
        self._channels: dict[str, int] = {}
        self._seq: dict[int, int] = {}
        self._w.add_metadata("run", {k: v if isinstance(v, str) else json.dumps(v) for k, v in run_meta.items()})
        if scenario_source:
            now = time.time_ns()
            self._w.add_attachment(now, now, "scenario.toml", "application/toml", scenario_source.encode())
        self.count = 0
        self.closed = False

    def channel(self, topic: str, encoding: str = ENCODING, schema_id: int = 0) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            cid = self._channels[topic] = self._w.register_channel(topic, encoding, schema_id)
        return cid

    def write(self, topic: str, payload: bytes, log_time_ns: int, publish_time_ns: int | None = None) -> None:
        cid = self.channel(topic)
        seq = self._seq.get(cid, 0)
        self._seq[cid] = seq + 1
        self._w.add_message(cid, log_time_ns, payload, publish_time_ns if publish_time_ns is not None else log_time_ns, seq)
        self.count += 1

    def sink(self, key: str, payload: bytes, tick: int) -> None:
        """The ``fleet.sim`` sink: relative key, payload, tick (logged at ``tick * TICK_NS``)."""
        self.write(keys.topic_of("", key), payload, tick * TICK_NS)

    def close(self) -> None:
        if not self.closed:
            self._w.finish()
            self._fh.close()
            self.closed = True


def run_metadata(sc, shield: str, seed: int, network, source: str) -> dict[str, Any]:
    return {"scenario": sc.name, "robots": list(sc.roster), "seed": seed, "shield": shield,
            "loss_model": network.describe(), "grid": sc.g, "robot_radius": sc.r_d,
            "position_error": sc.e, "map_rows": sc.grid.rows(),
            "targets": {str(r.robot_id): [list(r.target), r.target_heading] for r in sc.robots},
            "starts": {str(r.robot_id): [list(r.start), r.heading] for r in sc.robots},
            "versions": versions(), "command_line": " ".join(sys.argv), "source": source,
            "created_wall_clock": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}


def open_recorder(path: str, sc, args, shield: str, seed: int, network, source: str) -> McapRecorder:
    return McapRecorder(path, run_metadata(sc, shield, seed, network, source), sc.source)
