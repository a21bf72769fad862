"""``fleet sim`` (the node cores in one process, lock-step, kinematic world) and ``fleet scenarios``."""
from __future__ import annotations

import argparse
import sys

from fleet.cli.progress import Progress
from fleet.mission.options import (
    add_scenario_args,
    check_faults,
    network_from_args,
    parse_faults,
    scenario_from_args,
)
from fleet.mission.results import Freeze, default_max_ticks, exit_status, show_summary
from fleet.mission.scenario import builtin_names, load_scenario
from fleet.runtime.sim import simulate
from fleet.wire.auth import NONE, SCHEMES
from fleet.wire.errors import UserError
from world_sim.node import WorldClock


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sim", help="simulate a fleet in one process: the node cores of fleet run on an in-memory bus")
    add_scenario_args(p)
    p.add_argument("--tick-s", type=float, default=1.0, metavar="S",
                   help="tick length: a packet delayed longer misses the next tick (default 1 s, as fleet run)")
    p.add_argument("--halt", action="append", default=[], metavar="ID@TICK",
                   help="the world halts robot ID from TICK on: its controller is dead (repeatable)")
    p.add_argument("--freeze", action="append", default=[], metavar="ID@TICK",
                   help="robot ID's controller freezes before stepping TICK (as under SIGSTOP): the world "
                        "halts it after 3 missed commands, or at a --halt of it if earlier (repeatable)")
    p.add_argument("--rejoin", action="append", default=[], metavar="ID@TICK",
                   help="a new controller of a halted robot rejoins at TICK (repeatable)")
    p.add_argument("--json", action="store_true", help="print one JSON summary object")
    p.add_argument("--auth", choices=SCHEMES, default=NONE,
                   help="seal and check every message as fleet run does, to measure the cost of its "
                        "authentication (default none: one process has no bus to attack)")
    p.add_argument("--record", metavar="FILE.mcap", help="record the run to MCAP")
    p.add_argument("--progress", action="store_true", help="show the progress bar even when not a TTY")
    p.set_defaults(func=cmd_sim)
    s = sub.add_parser("scenarios", help="list the built-in scenarios")
    s.set_defaults(func=cmd_scenarios)


def cmd_scenarios(args: argparse.Namespace) -> int:
    for name in builtin_names():
        sc = load_scenario(name)
        print(f"{name:18s} {len(sc.robots):3d} robots  {sc.grid.width}x{sc.grid.height} "
              f"({len(sc.grid.free_cells())} free cells)  {sc.description}")
    return 0


def cmd_sim(args: argparse.Namespace) -> int:
    sc = scenario_from_args(args)
    if not args.tick_s > 0:
        raise UserError("--tick-s", f"must be positive, got {args.tick_s}")
    net = network_from_args(args, sc, deadline_s=args.tick_s)
    halts, rejoins = parse_faults(args.halt, "--halt", sc), parse_faults(args.rejoin, "--rejoin", sc)
    freezes = tuple(Freeze(f.robot, f.tick) for f in parse_faults(args.freeze, "--freeze", sc))
    check_faults(halts, rejoins, freezes, WorldClock.halt_after)
    max_ticks = args.max_ticks if args.max_ticks is not None else default_max_ticks(sc)
    if max_ticks < 1:
        raise UserError("--max-ticks", "must be at least 1")
    recorder = None
    if args.record:
        from recordings.writer import open_recorder
        recorder = open_recorder(args.record, sc, args, shield=args.shield, seed=args.seed,
                                 network=net, source="fleet sim")
    bar = Progress(max_ticks, len(sc.robots), force=args.progress and not args.json)
    try:
        summary = simulate(sc, args.shield, net, args.seed, max_ticks, completeness=args.completeness,
                           tick_s=args.tick_s, halts=halts, rejoins=rejoins, freezes=freezes, auth=args.auth,
                           recorder=recorder, on_tick=lambda fleet: bar.update(*fleet.progress()))
    finally:
        bar.close()
        if recorder:
            recorder.close()
    show_summary(summary, args.json, args.record, sys.stdout)
    return exit_status(summary)
