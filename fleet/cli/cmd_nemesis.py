"""``fleet nemesis``: a seeded schedule of faults and an attacker against one ``fleet run``.

It runs ``fleet run --world kinematic --completeness reach --restart on-failure --record`` on a
fleet of ``--robots`` robots on ``--map`` (by default each with a target far from its start,
``--mission far``), kills, freezes and stops its components at world
ticks and puts forged, replayed, wrong-sender, wrong-typed and oversized messages on the bus
(``fleet.runtime.nemesis``), then prints what it did and what the fleet counted.  The attacker is
an insider holding robot K's identity on a locked-down bus (mutual TLS), or with ``--open-bus`` a
stranger that only the payload authentication stops.  Exit 0 only with 0 violations, no recording
tick lost beyond the recorder's own restarts, every attack message counted as rejected by every
receiver, no unexplained death and every robot not stopped for good home; 3 on a violation.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

from fleet.cli.progress import Progress
from fleet.runtime.nemesis import Nemesis, Options, Report
from fleet.wire.errors import UserError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("nemesis", help="faults and an attacker against a fleet run, Jepsen style")
    p.add_argument("--robots", type=int, default=16, metavar="N", help="robots (default 16)")
    p.add_argument("--map", default="random-32-32-20.map", help="the map (default random-32-32-20.map)")
    p.add_argument("--mission", choices=("far", "random"), default="far",
                   help="far: every robot's target far from its start, so the mission outlasts the schedule "
                        "(default); random: fleet run's random starts and targets")
    p.add_argument("--seed", type=int, default=0, help="the schedule's and the fleet's seed (default 0)")
    p.add_argument("--faults", type=int, default=6, metavar="K", help="faults to inject (default 6)")
    p.add_argument("--attacks", type=int, default=200, metavar="M", help="attack messages (default 200)")
    p.add_argument("--open-bus", action="store_true",
                   help="a stranger on an open bus (default: an insider with a robot's identity, mutual TLS)")
    p.add_argument("--halt-after", type=int, default=3, metavar="H", help="fleet run --halt-after (default 3)")
    p.add_argument("--restart-window", type=float, default=60.0, metavar="T",
                   help="fleet run --restart-window, also the world's wait for a rejoin (default 60)")
    p.add_argument("--workdir", metavar="DIR", help="keep the recording, logs and certificates here")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--progress", action="store_true", help="show the progress bar even when not a TTY")
    p.set_defaults(func=cmd_nemesis)


def validate(args: argparse.Namespace) -> Options:
    if not 2 <= args.robots <= 256:
        raise UserError("--robots", f"must be 2..256, got {args.robots}")
    for opt, v in (("--faults", args.faults), ("--attacks", args.attacks)):
        if v < 0:
            raise UserError(opt, f"must be at least 0, got {v}")
    if args.halt_after < 1:
        raise UserError("--halt-after", f"must be at least 1, got {args.halt_after}")
    if not args.restart_window > 0:
        raise UserError("--restart-window", f"must be positive, got {args.restart_window}")
    if args.workdir and not Path(args.workdir).is_dir():
        raise UserError("--workdir", f"{args.workdir}: no such directory")
    return Options(robots=args.robots, seed=args.seed, faults=args.faults, attacks=args.attacks,
                   open_bus=args.open_bus, map_name=args.map, mission=args.mission, halt_after=args.halt_after,
                   restart_window=args.restart_window)


def cmd_nemesis(args: argparse.Namespace) -> int:
    opts = validate(args)
    bar = Progress(opts.max_ticks, opts.robots, force=args.progress and not args.json)
    with tempfile.TemporaryDirectory(prefix="fleet-nemesis-") as tmp:
        wd = Path(args.workdir).resolve() if args.workdir else Path(tmp)
        try:
            report = Nemesis(opts, wd, on_status=lambda s: bar.update(s.tick, s.arrived, s.dropped,
                                                                        s.overrides)).run()
        finally:
            bar.close()
    show(report, args.json)
    if report.violations:
        return 3
    return 0 if report.ok else 1


def show(report: Report, as_json: bool) -> None:
    d = report.as_dict()
    if as_json:
        print(json.dumps(d))
        return
    print(f"nemesis: {d['robots']} robots, seed {d['seed']}, bus {d['bus']}, attacker {d['attacker']}")
    print(f"  faults injected {sum(d['faults'].values())} of {d['faults_planned']}: "
          + ", ".join(f"{k} {n}" for k, n in sorted(d["faults"].items())))
    for f in d["injected"]:
        print(f"    {f['kind']} {f['target']} (pid {f['pid']}) at tick {f['tick']}: detected "
              + ("never" if f["detected_tick"] is None else f"at tick {f['detected_tick']} "
                 f"({f['ticks_to_detect']} ticks)"))
    print(f"  attacks tried {d['attacks_total']}: " + ", ".join(f"{k} {n}" for k, n in sorted(d["attacks"].items()))
          + (f"; {d['denied_by_acl']} dropped by the router's ACL" if d["attacker"] != "stranger" else ""))
    print("  rejected " + ", ".join(f"{k} {n}" for k, n in d["rejected_total"].items()))
    for name, t in sorted(d["rejected"].items()):
        print(f"    {name}: " + (", ".join(f"{k} {n}" for k, n in t.items()) or "-"))
    print(f"  restarts {d['restarts']}; stopped for good {d['stopped_for_good'] or '-'}")
    print(f"  ticks {d['ticks']}, recorded in {d['segments']} segments: lost in recorder restarts "
          f"{d['ticks_lost_in_restarts']}, lost beyond them {len(d['ticks_lost_beyond'])}; fleet verify "
          f"status {d['verify_status']}")
    print(f"  violations {d['violations']}; arrived {d['arrived']}/{d['robots']}; ended: {d['end']}")
    for m in d["mismatches"]:
        print(f"  tally mismatch: {m}")
    for u in d["undone"]:
        print(f"  not done before the run ended: {u}")
    for f in d["unexplained_faults"]:
        print(f"  unexplained death: {f}")
    print(f"  verdict: {'ok' if d['ok'] else 'FAILED'}", file=sys.stdout)
