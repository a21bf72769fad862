"""``fleet certs DIR``: a CA and per-component certificates for a fleet on mutual TLS.

It writes into DIR the CA (``ca.pem``; ``ca.key`` stays with whoever makes certificates), one
certificate per router (``--router``, default ``router``; SAN ``DNS:localhost``, ``IP:127.0.0.1``
and every ``--san``) and per component (``robot-1`` .. ``robot-N``, ``world``, ``relay``,
``recorder``, ``supervisor``, ``cli``, ``foxglove``), each with its key (0600) and its credentials file
``NAME.json`` for ``--credentials``, and per router its access control ``NAME-acl.json`` for
``fleet router --acl`` (certificate common names; ``--prefix`` binds it to one run's keys).
``fleet run --tls-dir DIR`` uses the same directory on one machine.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from fleet.runtime.credentials import access_control, tls_subjects, write_private
from fleet.runtime.pki import CA_NAME, DEFAULT_SANS, CertPlan, component_names, make_certs, parse_san
from fleet.wire.bus import check_prefix
from fleet.wire.errors import UserError

MAX_ROBOTS = 4096


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("certs", help="make a CA and per-component certificates for mutual TLS")
    p.add_argument("dir", metavar="DIR", help="the directory to write (created if missing)")
    p.add_argument("--robots", type=int, default=4, metavar="N", help="certificates robot-1..robot-N (default 4)")
    p.add_argument("--router", action="append", metavar="NAME",
                   help="a router's name, one per site (repeatable; default: router)")
    p.add_argument("--san", action="append", default=[], metavar="DNS:HOST|IP:ADDR",
                   help="another name the routers are reached at (repeatable)")
    p.add_argument("--prefix", default="**",
                   help="the run's key prefix the ACLs admit (default **: any run)")
    p.add_argument("--force", action="store_true", help="replace the certificates already in DIR")
    p.set_defaults(func=cmd_certs)


def cmd_certs(args: argparse.Namespace) -> int:
    out = Path(args.dir)
    if not 1 <= args.robots <= MAX_ROBOTS:
        raise UserError("--robots", f"must be between 1 and {MAX_ROBOTS}, got {args.robots}")
    routers = tuple(args.router or ["router"])
    for r in routers:
        if not r.startswith("router") or not r.replace("-", "").isalnum():
            raise UserError("--router", f"{r!r}: a router's name starts with 'router' (e.g. router-site2)")
    if len(set(routers)) != len(routers):
        raise UserError("--router", "the router names must differ")
    for s in args.san:
        parse_san(s)
    prefix = args.prefix if args.prefix == "**" else check_prefix(args.prefix)
    if out.exists() and not out.is_dir():
        raise UserError("dir", f"{out}: not a directory")
    if (out / f"{CA_NAME}.pem").exists() and not args.force:
        raise UserError("dir", f"{out}: already holds a CA (give --force to replace every certificate)")
    components = component_names(args.robots)
    make_certs(out, CertPlan(routers, components, (*DEFAULT_SANS, *args.san)))
    for r in routers:
        peers = [p for p in routers if p != r]
        write_private(out / f"{r}-acl.json", json.dumps(access_control(prefix, tls_subjects([*components, *peers])),
                                                        indent=1))
    print(f"{out}: CA {CA_NAME}.pem; routers {', '.join(routers)}; {len(components)} components "
          f"(robot-1..robot-{args.robots}, world, relay, recorder, supervisor, cli, foxglove); "
          f"keys and credentials 0600")
    return 0
