"""The recorder process: every message of a running fleet, off Zenoh, into one MCAP file.

``python -m recordings record --connect EP --prefix P [--out FILE.mcap] [scenario options]``
(also ``fleet record``; ``fleet run --record FILE`` starts it).  It subscribes to ``<P>/**`` and
writes each sample exactly as received on the channel of its key pattern, ``log_time`` = receive
time (ns since the Unix epoch); the tick is inside every message.  The scenario options are those
of ``fleet run`` and only fill the ``run`` metadata (and the Foxglove map), so tools can rebuild the
run without the scenario file.

Zenoh delivers samples on its own threads; they are queued and written by the main thread only.
Every ``world/tick`` closes the previous tick's chunk and flushes it to the OS (``--fsync`` also to
the disk), and so does a quiet spell of ``IDLE_FLUSH_S`` (``recordings.node``): a SIGKILL loses at
most the tick in progress.  After each tick's flush it puts ``Flushed(tick)`` on
``recorder/flushed``: ``fleet run --record`` holds the fleet while the recorder lags by more than
``--record-lag`` ticks, which bounds what a killed recorder loses (docs/reliability.md).
SIGTERM or SIGINT, or a ``fleet/control`` stop message (after a short grace for late samples such
as the summary), end the recording cleanly: a complete, indexed file, then the Zenoh
session is closed.  The liveliness token ``<P>/alive/recorder`` tells the supervisor it is
subscribed.

Every decision above is made by the sans-IO :class:`recordings.node.RecorderNode`; this module is
only its Zenoh driver (the subscription in, the writer's calls out, the clocks, the signals).
"""
from __future__ import annotations

import argparse
import queue
import signal
import sys
import time
from collections.abc import Callable
from types import FrameType

from fleet.wire import keys
from fleet.wire.auth import NO_AUTH, Keyring
from fleet.wire.errors import UserError
from fleet.mission.options import add_scenario_args, network_from_args, scenario_from_args
from recordings.node import (LISTENING, Close, Effect, Event, FlushTick, Out, Received, RecorderNode, Shutdown,
                             Signal, Wake, Write, extra_metadata)
from recordings.writer import COMPRESSIONS, McapRecorder, default_path, run_metadata

DEFAULT_PREFIX = "fleet"
POLL_S = 0.05  # the longest wait for a sample before the node gets a Wake
WAKE = Wake()


def add_record_args(p: argparse.ArgumentParser) -> None:
    z = p.add_argument_group("zenoh")
    z.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="router endpoint, e.g. tcp/127.0.0.1:7447 (repeatable)")
    z.add_argument("--listen", action="append", default=[], metavar="ENDPOINT", help="endpoint to listen on")
    z.add_argument("--mode", choices=("client", "peer"), default="client")
    z.add_argument("--zenoh-config", metavar="FILE.json5", help="a Zenoh config file (endpoints apply on top)")
    z.add_argument("--credentials", metavar="FILE.json", help="the recorder's Zenoh identity (usrpwd or TLS)")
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


def zenoh_session(mode: str, connect: list[str], listen: list[str], config_file: str | None,
                  credentials: str | None = None):
    """A Zenoh session (``fleet.wire.zconfig``); a session that cannot open is bad input (exit 2)."""
    from fleet.wire.zconfig import open_session
    try:
        return open_session(mode, connect, listen, config_file, credentials)
    except UserError:
        raise
    except Exception as exc:  # zenoh raises ZError for unreachable endpoints and bad configs
        raise UserError("--connect", f"cannot open a Zenoh session: {exc}") from None


class Recorder:
    """The Zenoh driver of one :class:`recordings.node.RecorderNode`: it only moves bytes.

    The subscription enqueues ``Received`` events stamped with their receive time; the main
    thread hands each to the node with the monotonic clock (or a ``Wake`` when none came within
    the wait) and carries out the effects on the writer.  :meth:`run` returns when the node stops
    listening; :meth:`finish` hands it the samples that arrived meanwhile and closes the file.
    """

    def __init__(self, writer: McapRecorder, prefix: str, keyring: Keyring = NO_AUTH,
                 put: Callable[[str, bytes], None] | None = None) -> None:
        """``put(relative key, payload)``: the node's acknowledgements (``Flushed``) go out through
        it, each after the flush it acknowledges; None: the node acknowledges nothing."""
        self.put = put
        self.writer = writer
        self.node = RecorderNode(prefix, keyring, acknowledge=put is not None, seq0=time.time_ns())
        self.samples: queue.SimpleQueue[Received] = queue.SimpleQueue()
        self.signalled = ""  # set by the signal handler, handed to the node by the main loop

    @property
    def stop_reason(self) -> str:
        return self.node.stop_reason

    def on_sample(self, sample) -> None:  # zenoh thread: the receive time is the log time
        self.samples.put(Received(str(sample.key_expr), sample.payload.to_bytes(), time.time_ns()))

    def request_stop(self, reason: str) -> None:  # signal handler: the loop tells the node
        self.signalled = self.signalled or reason

    def run(self) -> None:
        """Feed samples to the node until it stops listening (a signal or a stop message)."""
        told = False
        while self.node.phase in LISTENING:
            if self.signalled and not told:
                told = True
                self._apply(self.node.handle(Signal(self.signalled), time.monotonic()))
            try:
                event: Event = self.samples.get(timeout=self._timeout())
            except queue.Empty:
                event = WAKE
            self._apply(self.node.handle(event, time.monotonic()))

    def finish(self) -> None:
        """After unsubscribing: write the samples that arrived meanwhile, then close the file."""
        while True:
            try:
                event = self.samples.get_nowait()
            except queue.Empty:
                break
            self._apply(self.node.handle(event, time.monotonic()))
        self._apply(self.node.handle(Shutdown(), time.monotonic()))

    def _timeout(self) -> float:
        due = self.node.next_deadline()
        return POLL_S if due is None else max(0.0, min(POLL_S, due - time.monotonic()))

    def _apply(self, effects: list[Effect]) -> None:
        for e in effects:
            if isinstance(e, Write):
                self.writer.write(e.topic, e.payload, e.log_time_ns, e.publish_time_ns)
            elif isinstance(e, FlushTick):
                self.writer.end_tick()
            elif isinstance(e, Close):
                self.writer.close()
            elif isinstance(e, Out) and self.put is not None:
                self.put(e.key, e.payload)


def cmd_record(args: argparse.Namespace) -> int:
    sc = scenario_from_args(args)
    net = network_from_args(args, sc)
    extra = extra_metadata(args.meta, args.prefix, args.command_line)
    out = args.out or str(default_path(sc.name))
    meta = run_metadata(sc, args.shield, args.seed, net, args.source,
                        completeness=getattr(args, "completeness", "reach"), **extra)
    session = zenoh_session(args.mode, args.connect, args.listen, args.zenoh_config,
                            getattr(args, "credentials", None))
    writer: McapRecorder | None = None
    old = {}
    try:
        # the node decides every tick's flush (FlushTick), so the writer does not flush by itself
        writer = McapRecorder(out, meta, sc.source, compression=args.compression,
                              foxglove_channels=not args.no_foxglove, flush_every_tick=False, fsync=args.fsync)
        from fleet.wire.zconfig import PUT_LOCKSTEP
        pubs = {k: session.declare_publisher(keys.full(args.prefix, k), **PUT_LOCKSTEP) for k in (keys.RECORDER_FLUSHED,)}
        rec = Recorder(writer, args.prefix, getattr(args, "keyring", NO_AUTH), lambda k, b: pubs[k].put(b))

        def on_signal(signum: int, _frame: FrameType | None) -> None:
            rec.request_stop(signal.Signals(signum).name)

        old = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
        writer.warm_up()  # live only once every per-message path has run: no slow first tick
        sub = session.declare_subscriber(rec.node.subscription(), rec.on_sample)
        token = session.liveliness().declare_token(rec.node.token())
        print(f"recorder: recording {args.prefix}/** to {out}", file=sys.stderr, flush=True)
        rec.run()
        token.undeclare()
        sub.undeclare()
        rec.finish()  # the samples that arrived while undeclaring, then Close
    finally:
        if writer is not None:
            writer.close()
        session.close()
        for s, h in old.items():
            signal.signal(s, h)
    print(rec.node.report(out), file=sys.stderr, flush=True)
    return 0
