"""``fleet sim`` (the in-process lock-step simulation) and ``fleet scenarios``."""
from __future__ import annotations

import argparse
import json
import sys

from fleet.errors import UserError
from fleet.options import add_scenario_args, network_from_args, scenario_from_args
from fleet.progress import Progress
from fleet.scenario import builtin_names, load_scenario
from fleet.sim import FleetSim, default_max_ticks


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sim", help="simulate a fleet in one process (ideal motion, lossy links)")
    add_scenario_args(p)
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
    net = network_from_args(args, sc)
    max_ticks = args.max_ticks if args.max_ticks is not None else default_max_ticks(sc)
    if max_ticks < 1:
        raise UserError("--max-ticks", "must be at least 1")
    recorder = None
    if args.record:
        from recordings.writer import open_recorder
        recorder = open_recorder(args.record, sc, args, shield=args.shield, seed=args.seed,
                                 network=net, source="fleet sim")
    sim = FleetSim(sc, args.shield, net, args.seed, sink=recorder.sink if recorder else None)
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
    verdict = ("all arrived" if s["all_arrived"] else "DEADLOCK" if s["deadlock"] else "not all arrived")
    print(f"{s['scenario']}: {s['robots']} robots, shield {s['shield']}, drop {s['drop']}, seed {s['seed']}",
          file=out)
    print(f"  {verdict} after {s['ticks']} ticks ({arrived}/{s['robots']} arrived); "
          f"invariant violations: {s['collisions']}", file=out)
    print(f"  makespan {s['makespan']}  sum of costs {s['sum_of_costs']}  shield overrides "
          f"{s['shield_overrides']}  avoidance trajectories {s['avoidance_trajectories']}", file=out)
    print(f"  packets sent {s['packets_sent']}  dropped {s['packets_dropped']}", file=out)
    for v in s.get("violations", []):
        print(f"  VIOLATION {v}", file=out)
