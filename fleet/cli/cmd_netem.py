"""``fleet netem set|show``: change or show a running fleet's loss settings, live.

``fleet netem set --drop 0.3`` changes every link without an override; ``--link 2:1 --drop 1.0``
cuts one directed link; ``--link 2:1 --clear`` removes that override; ``--clear`` alone restores
a loss-free network.  The relay stages the change, acknowledges it (the reply is printed), and
installs it at the next tick boundary, where it publishes ``NetemState`` (so a recording shows
when it took effect).  Without ``--connect``/``--prefix`` the command talks to the run that
``fleet run`` started last on this machine.
"""
from __future__ import annotations

import argparse
import json

import time

import zenoh

from fleet.mission.options import link_spec, parse_ge
from fleet.wire import keys, protocol
from fleet.wire.bus import add_connection_args, open_bus
from fleet.mission.spec import load_spec
from fleet.wire.auth import Guard
from fleet.wire.errors import UserError
from fleet.wire.sansio import Out
from netem.settings import describe_spec

QUERY_TIMEOUT_S = 5.0
SPEC_HELP = ("the run spec holding the cli identity's keys (fleet run writes spec-cli.json in its log "
             "directory; default: the last fleet run's): the relay obeys only an authenticated change")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("netem", help="change or show a running fleet's packet loss (live)")
    nsub = p.add_subparsers(dest="netem", metavar="ACTION", parser_class=type(p))
    s = nsub.add_parser("set", help="change the loss of every link, or of one link")
    s.add_argument("--link", metavar="S:R", help="one directed link, sender:receiver (e.g. 2:1)")
    s.add_argument("--drop", type=float, help="Bernoulli drop probability")
    s.add_argument("--ge", metavar="P,R,1-H,1-K", help="Gilbert-Elliott loss with netem's parameters")
    s.add_argument("--delay", type=float, help="one-way delay [s]")
    s.add_argument("--jitter", type=float, help="uniform extra delay [s]")
    s.add_argument("--duplicate", type=float, help="duplication probability")
    s.add_argument("--clear", action="store_true", help="remove the link's override (or all loss)")
    s.add_argument("--json", action="store_true", help="print the acknowledged settings as JSON")
    s.add_argument("--spec", metavar="FILE", help=SPEC_HELP)
    add_connection_args(s, required=False)
    s.set_defaults(func=cmd_set)
    w = nsub.add_parser("show", help="print the loss settings in force")
    w.add_argument("--json", action="store_true", help="print the settings as JSON")
    w.add_argument("--spec", metavar="FILE", help=SPEC_HELP)
    add_connection_args(w, required=False)
    w.set_defaults(func=cmd_show)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def _target(args: argparse.Namespace) -> None:
    """Fill --connect/--prefix (and --credentials) from the last ``fleet run`` when not given."""
    if args.connect and args.prefix:
        return
    from fleet.cli.cmd_run import run_file
    try:
        note = json.loads(run_file().read_text())
    except (OSError, ValueError):
        raise UserError("--connect", "no running fleet found: give --connect ENDPOINT and --prefix P "
                        "(fleet run prints them)") from None
    args.connect = args.connect or [note["connect"]]
    args.prefix = args.prefix or note["prefix"]
    args.credentials = args.credentials or note.get("credentials")  # the run's ``cli`` identity
    args.spec = args.spec or note.get("spec")  # the cli identity's message keys (fleet.wire.auth)


def _guard(args: argparse.Namespace) -> Guard:
    """The cli identity of ``--spec`` (none without one); its seqs start at the wall clock in ns,
    so two invocations never reuse a ``(tick, seq)`` the relay has seen."""
    spec = args.spec or spec_for(args.prefix)
    if not spec:
        return Guard()
    return Guard(load_spec(spec).keyring, seq0=time.time_ns())


def spec_for(prefix: str | None) -> str | None:
    """The cli identity's spec that ``fleet run`` noted for the run under ``prefix`` (if any)."""
    from fleet.cli.cmd_run import auth_note
    if not prefix:
        return None
    try:
        return json.loads(auth_note(prefix).read_text()).get("spec")
    except (OSError, ValueError):
        return None


def spec_of(args: argparse.Namespace) -> dict:
    """The fields a ``fleet netem set`` changes, validated as every loss setting is (exit 2)."""
    spec: dict = {}
    for name, field in (("drop", "drop"), ("duplicate", "duplicate"), ("delay", "delay_s"),
                        ("jitter", "jitter_s")):
        v = getattr(args, name)
        if v is not None:
            link_spec(**{field: v})
            spec[field] = v
    if args.ge:
        spec["ge"] = list(parse_ge(args.ge))
    return spec


def _query(args: argparse.Namespace, rel: str, payload: bytes | None) -> protocol.NetemState:
    _target(args)
    guard = _guard(args)
    if payload is not None:
        payload = guard.seal([Out(rel, payload)], 0)[0].payload
    bus = open_bus(args, None)
    try:
        replies = bus.session.get(bus.key(rel), payload=payload, timeout=QUERY_TIMEOUT_S)
        for reply in replies:
            if reply.ok is not None:
                data = guard.open(keys.NETEM_STATE, reply.ok.payload.to_bytes())
                if data is None:
                    raise UserError("--spec", "the relay's reply is not authentic for this run's keys")
                msg = protocol.decode(data)
                if isinstance(msg, protocol.NetemState):
                    return msg
            else:
                raise UserError("netem", reply.err.payload.to_bytes().decode(errors="replace"))
    except zenoh.ZError as exc:
        raise UserError("--connect", str(exc).split(" at ")[0]) from None
    finally:
        bus.close()
    raise UserError("--prefix", f"no relay answered under {args.prefix} within {QUERY_TIMEOUT_S:g} s")


def print_settings(state: protocol.NetemState, as_json: bool, head: str) -> None:
    if as_json:
        print(json.dumps({"tick": state.tick, **state.settings}))
        return
    print(f"{head} (tick {state.tick}):")
    print(f"  default  {describe_spec(state.settings.get('default', {}))}")
    for link, spec in state.settings.get("links", {}).items():
        print(f"  link {link:5s} {describe_spec(spec)}")


def cmd_set(args: argparse.Namespace) -> int:
    spec = spec_of(args)
    if not spec and not args.clear:
        raise UserError("netem set", "nothing to change: give --drop, --ge, --delay, --jitter, "
                        "--duplicate or --clear")
    if spec and args.clear:
        raise UserError("--clear", "give either --clear or new settings, not both")
    msg = protocol.NetemSet(args.link or "", spec, args.clear)
    state = _query(args, keys.NETEM_SET, protocol.encode(msg))
    print_settings(state, args.json, "staged; takes effect at the next tick boundary")
    return 0


def cmd_show(args: argparse.Namespace) -> int:
    print_settings(_query(args, keys.NETEM_STATE, None), args.json, "loss settings in force")
    return 0
