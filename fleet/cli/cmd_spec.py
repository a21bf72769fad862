"""``fleet spec``: write the run spec that every component of a multi-machine fleet starts from.

``fleet spec --scenario paper-n4 --drop 0.1 --connect tcp/ROUTER:7448 --prefix asf/site1 --out
run.json`` writes one JSON document (:mod:`fleet.mission.spec`); each host then starts its
component with ``--spec run.json`` (``fleet world --spec run.json``, ``fleet robot --spec run.json
--id 3``...), so every process runs the same scenario, rule, loss model and seed.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from fleet.mission.options import add_scenario_args, network_from_args, scenario_from_args
from fleet.mission.spec import RunSpec, write_spec
from fleet.wire.bus import check_prefix
from fleet.wire.errors import UserError
from fleet.wire.zconfig import check_endpoint


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("spec", help="write a run spec for components started by hand (multi-machine)")
    add_scenario_args(p)
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", required=True,
                   help="the router endpoint every component connects to (repeatable)")
    p.add_argument("--prefix", required=True, help="the run's key prefix, e.g. asf/site1")
    p.add_argument("--realtime", action="store_true", help="ticks follow the wall clock")
    p.add_argument("--tick-s", type=float, default=1.0, metavar="S", help="tick length (default 1 s)")
    p.add_argument("--zenoh-config", metavar="FILE.json5", help="a Zenoh config file for every component")
    p.add_argument("--out", required=True, metavar="FILE.json", help="where to write the spec")
    p.set_defaults(func=cmd_spec)


def cmd_spec(args: argparse.Namespace) -> int:
    sc = scenario_from_args(args)
    net = network_from_args(args, sc)
    for ep in args.connect:
        check_endpoint(ep, "--connect")
    if not args.tick_s > 0:
        raise UserError("--tick-s", f"must be positive, got {args.tick_s}")
    out = Path(args.out)
    if not out.parent.exists():
        raise UserError("--out", f"{out.parent}: no such directory")
    spec = RunSpec(sc, args.shield, args.completeness, args.seed, net.describe(), args.max_ticks,
                   args.realtime, args.tick_s, tuple(args.connect), check_prefix(args.prefix),
                   args.zenoh_config)
    print(write_spec(spec, out))
    return 0
