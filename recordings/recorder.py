"""The recorder process: every message of a running fleet, off Zenoh, into one MCAP file.

``python -m recordings record --connect EP --prefix P [--out FILE.mcap] [scenario options]``
(also ``fleet record``; ``fleet run --record FILE`` starts it).  It subscribes to ``<P>/**`` and
writes each sample exactly as received on the channel of its key pattern, ``log_time`` = receive
time (ns since the Unix epoch); the tick is inside every message.  The scenario options are those
of ``fleet run`` and only fill the ``run`` metadata (and the Foxglove map), so tools can rebuild the
run without the scenario file.

Zenoh delivers samples on its own threads; they are queued and written by the main thread only.
Every ``world/tick`` closes the previous tick's chunk and flushes it to the OS (``--fsync`` also to
the disk), and so does a quiet spell of ``IDLE_FLUSH_S``: a SIGKILL loses at most the tick in
progress.  SIGTERM or SIGINT, or a ``fleet/control`` stop message (after a short grace for late
samples such as the summary), end the recording cleanly: a complete, indexed file, then the Zenoh
session is closed.  The liveliness token ``<P>/alive/recorder`` tells the supervisor it is
subscribed.
"""
from __future__ import annotations

import argparse
import queue
import signal
import sys
import time
from types import FrameType

from fleet.wire import keys, protocol
from fleet.wire.errors import UserError
from fleet.mission.options import add_scenario_args, network_from_args, scenario_from_args
from recordings.writer import COMPRESSIONS, McapRecorder, default_path, run_metadata

DEFAULT_PREFIX = "fleet"
IDLE_FLUSH_S = 0.25   # flush a partial tick after this long without samples (realtime runs)
STOP_GRACE_S = 0.5    # after a stop message, keep writing until the fleet has been quiet this long
CONTROL_STOP = "fleet/control stop"


def add_record_args(p: argparse.ArgumentParser) -> None:
    z = p.add_argument_group("zenoh")
    z.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="router endpoint, e.g. tcp/127.0.0.1:7447 (repeatable)")
    z.add_argument("--listen", action="append", default=[], metavar="ENDPOINT", help="endpoint to listen on")
    z.add_argument("--mode", choices=("client", "peer"), default="client")
    z.add_argument("--zenoh-config", metavar="FILE.json5", help="a Zenoh config file (endpoints apply on top)")
    z.add_argument("--prefix", default=DEFAULT_PREFIX, help=f"the run's key prefix (default {DEFAULT_PREFIX})")
    o = p.add_argument_group("output")
    o.add_argument("--out", "-o", metavar="FILE.mcap",
                   help="output file (default recordings/<scenario>-<UTC time>.mcap)")
    o.add_argument("--compression", choices=tuple(COMPRESSIONS), default="zstd", help="chunk compression")
    o.add_argument("--fsync", action="store_true", help="fsync after every tick (survives power loss)")
    o.add_argument("--no-foxglove", action="store_true", help="do not add the derived foxglove/* channels")
    o.add_argument("--source", default="fleet run", help="what produced the messages (metadata 'source')")
    o.add_argument("--command-line", help="the command line to record (default: this process's)")
    o.add_argument("--meta", action="append", default=[], metavar="KEY=VALUE",
                   help="an extra metadata entry (repeatable)")
    add_scenario_args(p)


def _extra_meta(items: list[str]) -> dict[str, str]:
    out = {}
    for it in items:
        k, sep, v = it.partition("=")
        if not sep or not k:
            raise UserError("--meta", f"expected KEY=VALUE, got {it!r}")
        out[k] = v
    return out


def zenoh_session(mode: str, connect: list[str], listen: list[str], config_file: str | None):
    """A Zenoh session (``fleet.wire.zconfig``); a session that cannot open is bad input (exit 2)."""
    from fleet.wire.zconfig import open_session
    try:
        return open_session(mode, connect, listen, config_file)
    except UserError:
        raise
    except Exception as exc:  # zenoh raises ZError for unreachable endpoints and bad configs
        raise UserError("--connect", f"cannot open a Zenoh session: {exc}") from None


class Recorder:
    """Subscribes to a prefix and writes what arrives; :meth:`run` returns when stopped."""

    def __init__(self, writer: McapRecorder, prefix: str) -> None:
        self.writer, self.prefix = writer, prefix.strip("/")
        self.samples: queue.SimpleQueue[tuple[str, bytes, int]] = queue.SimpleQueue()
        self.stop_requested = False
        self.stop_reason = ""

    def on_sample(self, sample) -> None:  # zenoh thread
        self.samples.put((str(sample.key_expr), sample.payload.to_bytes(), time.time_ns()))

    def request_stop(self, reason: str) -> None:
        if not self.stop_requested:
            self.stop_requested, self.stop_reason = True, reason

    def handle(self, key: str, payload: bytes, recv_ns: int) -> None:
        topic = keys.topic_of(self.prefix, key)  # the subscription is <prefix>/**
        if topic == keys.ALIVE or topic.startswith("foxglove/"):
            return  # foxglove/* is derived by the writer itself (e.g. from a replay being recorded)
        self.writer.write(topic, payload, recv_ns)
        if topic == keys.CONTROL:
            try:
                msg = protocol.decode(payload)
            except protocol.MessageError:
                return
            if isinstance(msg, protocol.Control) and msg.command == "stop":
                self.request_stop(CONTROL_STOP)

    def run(self) -> None:
        """Write samples until a stop: at once for a signal (after what is queued, at most
        ``STOP_GRACE_S`` more), after ``STOP_GRACE_S`` of quiet for a stop message."""
        last = time.monotonic()
        stop_at: float | None = None
        while True:
            now = time.monotonic()
            if self.stop_requested and stop_at is None:
                stop_at = now
            if stop_at is not None and self.stop_reason != CONTROL_STOP and now - stop_at >= STOP_GRACE_S:
                return
            try:
                key, payload, recv_ns = self.samples.get(timeout=0.05)
            except queue.Empty:
                now = time.monotonic()
                if now - last >= IDLE_FLUSH_S:
                    self.writer.end_tick()
                if stop_at is not None and (self.stop_reason != CONTROL_STOP or now - last >= STOP_GRACE_S):
                    return
                continue
            last = time.monotonic()
            self.handle(key, payload, recv_ns)


def cmd_record(args: argparse.Namespace) -> int:
    sc = scenario_from_args(args)
    net = network_from_args(args, sc)
    extra = _extra_meta(args.meta)
    extra["prefix"] = args.prefix
    if args.command_line:
        extra["command_line"] = args.command_line
    out = args.out or str(default_path(sc.name))
    meta = run_metadata(sc, args.shield, args.seed, net, args.source,
                        completeness=getattr(args, "completeness", "reach"), **extra)
    session = zenoh_session(args.mode, args.connect, args.listen, args.zenoh_config)
    writer: McapRecorder | None = None
    old = {}
    try:
        writer = McapRecorder(out, meta, sc.source, compression=args.compression,
                              foxglove_channels=not args.no_foxglove, flush_every_tick=True, fsync=args.fsync)
        rec = Recorder(writer, args.prefix)

        def on_signal(signum: int, _frame: FrameType | None) -> None:
            rec.request_stop(signal.Signals(signum).name)

        old = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
        sub = session.declare_subscriber(keys.full(args.prefix, "**"), rec.on_sample)
        token = session.liveliness().declare_token(keys.full(args.prefix, keys.alive(keys.RECORDER)))
        print(f"recorder: recording {args.prefix}/** to {out}", file=sys.stderr, flush=True)
        rec.run()
        token.undeclare()
        sub.undeclare()
        while True:  # samples that arrived while undeclaring
            try:
                rec.handle(*rec.samples.get_nowait())
            except queue.Empty:
                break
    finally:
        if writer is not None:
            writer.close()
        session.close()
        for s, h in old.items():
            signal.signal(s, h)
    print(f"recorder: {writer.count} messages, {writer.ticks} ticks written to {out} "
          f"(stopped by {rec.stop_reason or 'end'})", file=sys.stderr, flush=True)
    return 0
