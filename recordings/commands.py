"""The recording subcommands of ``fleet`` (and ``python -m recordings``), modelled on ``ros2 bag``.

``record`` (the recorder process), ``info``, ``replay``, ``verify``, ``resim``, ``recover``.
Exit statuses follow ``fleet``: 0 success, 2 bad input (the message names the file or option);
``verify`` exits 3 on a violated safety invariant, ``resim`` 1 on a divergence.
"""
from __future__ import annotations

import argparse
import json
import sys

from fleet.wire.errors import UserError


def register(sub: argparse._SubParsersAction) -> None:
    from recordings.recorder import add_record_args, cmd_record
    p = sub.add_parser("record", help="record a running fleet off Zenoh into an MCAP file")
    add_record_args(p)
    p.set_defaults(func=cmd_record)

    p = sub.add_parser("info", help="what a recording holds: duration, channels, losses, overrides")
    p.add_argument("file", metavar="FILE.mcap")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("replay", help="timeline, figure (--plot), animation (--gif) or Zenoh replay (--publish)")
    p.add_argument("file", metavar="FILE.mcap")
    p.add_argument("--plot", metavar="OUT.png", help="draw the run (paper Fig. 11-13 style)")
    p.add_argument("--gif", metavar="OUT.gif", help="animate the run tick by tick")
    p.add_argument("--size", help="image size WIDTHxHEIGHT in pixels (default 800x800 plot, 480x480 gif)")
    p.add_argument("--fps", type=int, default=5, help="animation frames (ticks) per second")
    p.add_argument("--publish", action="store_true", help="republish the recorded messages on Zenoh")
    p.add_argument("--foxglove", nargs="?", const="127.0.0.1:8765", default=None, metavar="HOST:PORT",
                   help="serve the run to Foxglove with a seekable timeline (default 127.0.0.1:8765)")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", help="router endpoint")
    p.add_argument("--mode", choices=("client", "peer"), default="client")
    p.add_argument("--zenoh-config", metavar="FILE.json5")
    p.add_argument("--prefix", default=None, help="key prefix (default: the recorded one, else 'replay')")
    p.add_argument("--rate", type=float, default=1.0, help="1.0 = recorded speed, 2.0 twice as fast, 0 no pacing")
    p.add_argument("--loop", action="store_true", help="start again at the end (until Ctrl-C)")
    p.add_argument("--from", dest="from_tick", type=int, default=None, metavar="TICK", help="first tick")
    p.add_argument("--to", dest="to_tick", type=int, default=None, metavar="TICK", help="last tick")
    p.add_argument("--topics", action="append", default=[], metavar="PATTERN",
                   help="only channels matching these globs, e.g. 'world/*,robot/*/decision' (repeatable)")
    p.set_defaults(func=cmd_replay)

    p = sub.add_parser("verify", help="check every docs/semantics.md section 3 invariant from a recording alone")
    p.add_argument("file", metavar="FILE.mcap")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_verify)

    p = sub.add_parser("resim", help="re-drive every robot's step() from a recording and compare")
    p.add_argument("file", metavar="FILE.mcap")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_resim)

    p = sub.add_parser("recover", help="salvage a truncated recording into a complete, indexed file")
    p.add_argument("broken", metavar="BROKEN.mcap")
    p.add_argument("fixed", metavar="FIXED.mcap")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_recover)


def cmd_info(args: argparse.Namespace) -> int:
    from recordings import info
    from recordings.model import load
    s = info.summarize(load(args.file, allow_truncated=True))
    print(json.dumps(s) if args.json else info.format_info(s))
    return 0


def cmd_verify(args: argparse.Namespace) -> int:
    from recordings import verify
    from recordings.model import load
    rec = load(args.file)
    report = verify.verify(rec)
    if args.json:
        print(json.dumps(verify.report_json(rec, report)))
    else:
        print(verify.format_report(rec, report))
    return 0 if report.ok else 3


def cmd_resim(args: argparse.Namespace) -> int:
    from recordings import resim
    from recordings.model import load
    rec = load(args.file)
    report = resim.resim(rec)
    if args.json:
        print(json.dumps(resim.report_json(rec, report)))
    else:
        print(resim.format_report(rec, report))
    return 0 if report.ok else 1


def cmd_recover(args: argparse.Namespace) -> int:
    from recordings.recover import recover
    r = recover(args.broken, args.fixed)
    if args.json:
        print(json.dumps({"messages": r.messages, "ticks": r.ticks, "last_tick": r.last_tick,
                          "was_complete": r.was_complete, "stop_reason": r.stop_reason,
                          "bytes_read": r.bytes_read, "bytes_total": r.bytes_total, "out": args.fixed}))
    else:
        print(f"{args.fixed}: {r}")
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    from recordings.model import load
    rec = load(args.file)
    if args.fps < 1:
        raise UserError("--fps", "must be at least 1")
    if args.rate < 0:
        raise UserError("--rate", "must be >= 0")
    did = False
    if args.plot:
        from recordings.plot import parse_size, plot_run
        d = plot_run(rec, args.plot, parse_size(args.size, "--size") if args.size else (800, 800))
        print(f"{args.plot}: {d.size[0]}x{d.size[1]} figure of {len(rec.roster)} robots over {len(rec.ticks)} ticks")
        did = True
    if args.gif:
        from recordings.plot import animate_run, parse_size
        d = animate_run(rec, args.gif, parse_size(args.size, "--size") if args.size else (480, 480), args.fps)
        print(f"{args.gif}: {d.size[0]}x{d.size[1]}, {d.frames} frames at {args.fps} fps")
        did = True
    if args.publish:
        _publish(args, rec)
        did = True
    if args.foxglove:
        _serve_foxglove(args.foxglove, rec)
        did = True
    if not did:
        from recordings.replay import timeline
        for line in timeline(rec):
            print(line)
    return 0


def _serve_foxglove(address: str, rec) -> None:
    """``--foxglove``: serve ``rec`` until Ctrl-C or SIGTERM (they only set the stop flag)."""
    import signal
    import threading
    from recordings.live.ws import parse_address
    host, port = parse_address(address)
    try:
        from recordings.live.playback import serve
    except ImportError:
        raise UserError("--foxglove", "needs the foxglove-sdk package (pip install foxglove-sdk)") from None
    stop = threading.Event()
    old = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        serve(rec, host, port, stop)
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def _publish(args: argparse.Namespace, rec) -> None:
    from recordings.recorder import zenoh_session
    from recordings.replay import publish, select
    topics = [t.strip() for arg in args.topics for t in arg.split(",") if t.strip()]
    msgs = select(rec.contents.messages, args.from_tick, args.to_tick, topics)
    prefix = args.prefix or str(rec.meta.get("prefix", "replay"))
    session = zenoh_session(args.mode, args.connect, [], args.zenoh_config)
    try:
        n = publish(session, prefix, msgs, args.rate, args.loop)
    finally:
        session.close()
    print(f"published {n} messages under {prefix}/", file=sys.stderr)
