"""``fleet spec``: write the run specs that the components of a multi-machine fleet start from.

``fleet spec --scenario paper-n4 --drop 0.1 --connect tcp/ROUTER:7448 --prefix asf/site1 --out
run.json`` writes ``run.json`` (:mod:`fleet.mission.spec`: scenario, rule, loss model, seed,
endpoints; no keys) and, as ``fleet run`` does for its children, one 0600 spec per component with
its own keys (:func:`fleet.wire.auth.make_keyrings`, ``--auth``, default ``hmac``):
``run.world.json``, ``run.relay.json``, ``run.robot-3.json``, ``run.cli.json`` (``fleet netem
set``), ``run.recorder.json``, ``run.foxglove.json``.  Copy each to its machine only and start the
component with it (``fleet world --spec run.world.json``, ``fleet robot --spec run.robot-3.json
--id 3``...).  A component started from the keyless ``run.json`` in an authenticated run seals
nothing, so every other component rejects what it puts: it cannot move a robot.
"""
from __future__ import annotations

import argparse
import secrets
from dataclasses import replace
from pathlib import Path

from fleet.mission.options import add_scenario_args, network_from_args, scenario_from_args
from fleet.mission.spec import RunSpec, write_spec
from fleet.wire.auth import CLI, DEFAULT_SCHEME, FOXGLOVE, RECORDER, RELAY, SCHEMES, WORLD, make_keyrings, robot_name
from fleet.wire.bus import check_prefix
from fleet.wire.errors import UserError
from fleet.wire.zconfig import check_endpoint


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("spec", help="write the run specs of components started by hand (multi-machine)")
    add_scenario_args(p)
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", required=True,
                   help="the router endpoint every component connects to (repeatable)")
    p.add_argument("--prefix", required=True, help="the run's key prefix, e.g. asf/site1")
    p.add_argument("--realtime", action="store_true", help="ticks follow the wall clock")
    p.add_argument("--tick-s", type=float, default=1.0, metavar="S", help="tick length (default 1 s)")
    p.add_argument("--zenoh-config", metavar="FILE.json5", help="a Zenoh config file for every component")
    p.add_argument("--auth", choices=SCHEMES, default=DEFAULT_SCHEME,
                   help=f"end-to-end message authentication, as fleet run (default {DEFAULT_SCHEME}): "
                        "one spec with its own keys per component; none writes only --out")
    p.add_argument("--out", required=True, metavar="FILE.json",
                   help="where to write the run spec; the per-component specs go next to it")
    p.set_defaults(func=cmd_spec)


def components(spec: RunSpec) -> list[str]:
    """The identities of a hand-started run: the robots, world, relay, ``cli`` (``fleet netem``),
    recorder and live view (no supervisor: nobody supervises components started by hand)."""
    return [robot_name(r.robot_id) for r in spec.scenario.robots] + [WORLD, RELAY, CLI, RECORDER, FOXGLOVE]


def component_path(out: Path, name: str) -> Path:
    """``run.json`` -> ``run.robot-3.json``: where component ``name``'s own spec is written."""
    return out.with_name(f"{out.stem}.{name}{out.suffix or '.json'}")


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
    rings = make_keyrings(args.auth, components(spec), secrets.token_bytes)  # one run id, per-run keys
    for name, ring in rings.items():
        if ring.enabled:
            print(write_spec(replace(spec, keyring=ring), component_path(out, name)))
    return 0
