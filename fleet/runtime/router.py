"""``fleet router``: a Zenoh session in router mode, the hub every fleet component connects to.

Zenoh ships no router package here, so the router is a Python process holding one router-mode
session (``zenohd``'s routing runs inside the Zenoh library).  The supervisor starts one per run
on ``tcp/127.0.0.1:<free port>``; for a fleet across machines run one alone, e.g.
``fleet router --listen tcp/0.0.0.0:7448``, and point every component at it with ``--connect``.

Lock-down: ``--credentials FILE`` is the router's identity (a usrpwd ``dictionary_file`` of the
users it admits, or its TLS certificate for mutual TLS) and ``--acl FILE`` its access control (a
JSON Zenoh ``access_control`` section; ``fleet run`` and ``fleet certs`` write them, see
``fleet.runtime.credentials``).

Readiness: once the session listens, the router prints one line ``listening on ENDPOINT`` to
stdout (the supervisor waits for that line instead of sleeping).  SIGTERM/SIGINT close it.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import zenoh

from fleet.wire.bus import StopFlag, die_with_parent, run_component, setup_logging
from fleet.wire.errors import UserError
from fleet.wire.zconfig import make_config


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help="endpoint to listen on, e.g. tcp/0.0.0.0:7448 (repeatable; required)")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="another router to join (optional)")
    p.add_argument("--zenoh-config", metavar="FILE.json5", help="a Zenoh config file (JSON5)")
    p.add_argument("--credentials", metavar="FILE.json",
                   help="the router's identity: a usrpwd dictionary or its TLS certificate (fleet certs)")
    p.add_argument("--acl", metavar="FILE.json", help="access control: a Zenoh access_control section (JSON)")
    p.add_argument("--log-level", default="WARNING", choices=("DEBUG", "INFO", "WARNING", "ERROR"))


def run(args: argparse.Namespace) -> int:
    die_with_parent()
    setup_logging(args.log_level, "router")
    if not args.listen:
        raise UserError("--listen", "give the endpoint to listen on, e.g. tcp/0.0.0.0:7448")
    conf = make_config("router", connect=args.connect, listen=args.listen, config_file=args.zenoh_config,
                       credentials=args.credentials)
    conf.insert_json5("connect/timeout_ms", json.dumps(0))
    if args.acl:
        try:
            conf.insert_json5("access_control", json.dumps(load_acl(args.acl)))
        except zenoh.ZError as exc:
            raise UserError("--acl", f"{args.acl}: {str(exc).split(' at ')[0]}") from None
    stop = StopFlag().install()
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as exc:
        raise UserError("--listen", f"cannot listen on {', '.join(args.listen)}: "
                        f"{str(exc).split(' at ')[0]}") from None
    try:
        print(f"listening on {' '.join(args.listen)}", flush=True)
        while not stop.wait(1.0):
            pass
    finally:
        session.close()
    return 0


def load_acl(path: str) -> dict:
    """The ``--acl`` file: a JSON object with ``enabled`` and ``rules`` (UserError otherwise)."""
    try:
        doc = json.loads(Path(path).read_bytes().decode("utf-8"))
    except OSError as exc:
        raise UserError("--acl", f"{path}: {exc.strerror}") from None
    except (UnicodeDecodeError, ValueError):
        raise UserError("--acl", f"{path}: not JSON") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("rules"), list) or "enabled" not in doc:
        raise UserError("--acl", f"{path}: expected a Zenoh access_control object with enabled and rules")
    return doc


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="fleet router", description=__doc__.split("\n\n")[0])
    add_args(p)
    return p


def main(argv: list[str] | None = None) -> int:
    return run_component(lambda: run(build_parser().parse_args(argv)))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
