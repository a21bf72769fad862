"""``fleet sim`` (the in-process lock-step simulation) and ``fleet scenarios``."""
from __future__ import annotations

import argparse
import json
import sys

from fleet.errors import UserError
from fleet.options import (add_scenario_args, check_faults, network_from_args, parse_faults,
                           scenario_from_args)
from fleet.progress import Progress
from fleet.scenario import builtin_names, load_scenario
from fleet.sim import FleetSim, default_max_ticks


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sim", help="simulate a fleet in one process (ideal motion, lossy links)")
    add_scenario_args(p)
    p.add_argument("--tick-s", type=float, default=1.0, metavar="S",
                   help="tick length: a packet delayed longer misses the next tick (default 1 s, as fleet run)")
    p.add_argument("--halt", action="append", default=[], metavar="ID@TICK",
                   help="the world halts robot ID from TICK on: its controller is dead (repeatable)")
    p.add_argument("--rejoin", action="append", default=[], metavar="ID@TICK",
                   help="a new controller of a halted robot rejoins at TICK (repeatable)")
    p.add_argument("--json", action="store_true", help="print one JSON summary object")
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
    check_faults(halts, rejoins)
    max_ticks = args.max_ticks if args.max_ticks is not None else default_max_ticks(sc)
    if max_ticks < 1:
        raise UserError("--max-ticks", "must be at least 1")
    recorder = None
    if args.record:
        from recordings.writer import open_recorder
        recorder = open_recorder(args.record, sc, args, shield=args.shield, seed=args.seed,
                                 network=net, source="fleet sim")
    sim = FleetSim(sc, args.shield, net, args.seed, sink=recorder.sink if recorder else None,
                   completeness=args.completeness, halts=halts, rejoins=rejoins)
    bar = Progress(max_ticks, len(sc.robots), force=args.progress and not args.json)

    def tick(s: FleetSim) -> None:
        r = s.result
        bar.update(s.tick, sum(t is not None for t in r.arrival_tick.values()), r.packets_dropped,
                   r.shield_overrides)

    try:
        res = sim.run(max_ticks, on_tick=tick)
    finally:
        bar.close()
        if recorder:
            recorder.close()
    summary = res.summary()
    if args.record:
        summary["record"] = args.record
    if args.json:
        print(json.dumps(summary))
    else:
        print_summary(summary, sys.stdout)
    return res.exit_status


def print_summary(s: dict, out) -> None:
    arrived = sum(s["arrived"])
    verdict = ("all arrived" if s["all_arrived"] else "DEADLOCK" if s["deadlock"]
               else "STALLED (waiting for news)" if s.get("stalled") else "not all arrived")
    print(f"{s['scenario']}: {s['robots']} robots, shield {s['shield']}, "
          f"completeness {s.get('completeness', 'strict')}, drop {s['drop']}, seed {s['seed']}", file=out)
    print(f"  {verdict} after {s['ticks']} ticks ({arrived}/{s['robots']} arrived); "
          f"invariant violations: {s['collisions']}", file=out)
    print(f"  makespan {s['makespan']}  sum of costs {s['sum_of_costs']}  shield overrides "
          f"{s['shield_overrides']}  avoidance trajectories {s['avoidance_trajectories']}", file=out)
    late = f"  late {s['packets_late']}" if s.get("packets_late") else ""
    full = s.get("full_knowledge")
    know = f"  full knowledge {100 * full:.1f} % of robot-ticks" if full is not None else ""
    print(f"  packets sent {s['packets_sent']}  dropped {s['packets_dropped']}{late}{know}", file=out)
    if s.get("halted"):
        print("  halted: " + ", ".join(f"MR{i} since tick {k}" for i, k in s["halted"].items()), file=out)
    for v in s.get("violations", []):
        print(f"  VIOLATION {v}", file=out)
