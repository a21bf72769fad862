"""``fleet bench runtime``: the multi-process runtime's speed next to ``fleet sim``, same scenarios.

For each fleet size N (default 3, 4, 10, 20: paper-n3, paper-n4, warehouse-large, and the first 20
agents of random-32-32-20's ``.scen``) and each world (kinematic, physics) it runs ``fleet run
--json`` in lock-step (router, world, relay and N robot processes on this machine) and reads from
the world's summary:

* ticks per second, from the world's tick 0 to the end of the run (process start-up excluded);
* decision latency per tick: from the world publishing ``Tick(k)`` to the last robot's
  ``Command(k)`` arriving (two Zenoh hops through the router, the robots' inbox assembly and
  ``step()``), median and p99 over the ticks;
* the real-time factor, simulated seconds per wall second (ticks of ``--tick-s`` = 1 s).

In the same run, ``fleet sim`` (:class:`fleet.runtime.sim.FleetSim`, one process) on the same scenario
gives its ticks per second and its decision latency per tick (the N ``step()`` calls of a tick,
timed by passing a timed ``step`` to ``FleetSim``), and the world library alone executes the simulation's
commands in-process (``world alone``: the ceiling the world puts on the runtime).  Each cell is
the median over ``--repeat`` runs.
Every cell is measured once per ``--auth`` scheme (default ``none,hmac``), in the same table:
``fleet run --auth S`` (every message sealed and checked, docs/security.md) and ``fleet sim --auth
S`` (each packet sealed once, every copy opened per receiver).
Nothing here is asserted; ``docs/performance.md`` keeps a table with the command and machine.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

from fleet.bench.common import machine, maps_dir
from fleet.runtime.launch import new_prefix, run_fleet
from fleet.wire import protocol
from fleet.wire.auth import SCHEMES
from fleet.wire.errors import UserError

SIZES = (3, 4, 10, 20)
WORLDS = ("kinematic", "physics")


def scenario_args(n: int, maps: str | None) -> list[str]:
    """The scenario options of fleet size ``n``."""
    if n == 3:
        return ["--scenario", "paper-n3"]
    if n == 4:
        return ["--scenario", "paper-n4"]
    if n == 10:
        return ["--scenario", "warehouse-large"]
    d = maps_dir(maps)
    return ["--map", str(d / "random-32-32-20.map"), "--scen", str(d / "random-32-32-20-random-1.scen"),
            "--robots", str(n)]


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("runtime", help="fleet run (processes over Zenoh) vs fleet sim: ticks/s, latency")
    p.add_argument("--sizes", default=",".join(map(str, SIZES)), help="fleet sizes (3, 4, 10, up to 32)")
    p.add_argument("--worlds", default=",".join(WORLDS), help="kinematic,physics")
    p.add_argument("--repeat", type=int, default=3, help="runs per cell (the median is reported)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--completeness", choices=("reach", "strict"), default="reach",
                   help="the completeness rule of every run (default reach, docs/semantics.md 3a)")
    p.add_argument("--maps-dir",
                   help="directory of the MAPF benchmark maps (default: the maps shipped in the package)")
    p.add_argument("--auth", default="none,hmac",
                   help="comma-separated authentication schemes to compare (none, hmac, ed25519)")
    p.add_argument("--out", metavar="FILE.md", help="also write the Markdown table to FILE.md")
    p.add_argument("--json", action="store_true", help="print the rows as JSON")
    p.add_argument("--foxglove", action="store_true",
                   help="next to each cell, the same runs with fleet run --foxglove (the live view serving)")
    p.set_defaults(func=cmd_bench_runtime)


def sim_row(args: list[str], seed: int, auth: str = "none") -> dict:
    """``fleet sim`` on the same scenario: ticks/s and the per-tick time of all decisions."""
    import fleet.runtime.sim as sim_mod
    from fleet.mission.options import add_scenario_args, network_from_args, scenario_from_args
    from fleet.mission.results import default_max_ticks, percentile
    p = argparse.ArgumentParser()
    add_scenario_args(p)
    a = p.parse_args([*args, "--seed", str(seed)])
    sc = scenario_from_args(a)
    per_tick: list[float] = []
    acc = [0.0]
    from robot_agent.step import step as real_step

    def timed(*xs, **kw):
        t = time.perf_counter()
        try:
            return real_step(*xs, **kw)
        finally:
            acc[0] += time.perf_counter() - t

    def on_tick(_s) -> None:
        per_tick.append(acc[0])
        acc[0] = 0.0

    commands: dict[int, dict[int, int]] = {}

    def sink(key: str, payload: bytes, tick: int) -> None:  # keep the commands for world_alone
        if key.endswith("/cmd"):
            c = protocol.decode(payload)
            commands.setdefault(c.tick, {})[c.robot] = c.input

    t0 = time.perf_counter()
    res = sim_mod.FleetSim(sc, a.shield, network_from_args(a, sc, deadline_s=1.0), a.seed, sink=sink,
                           completeness=a.completeness, step_fn=timed, auth=auth).run(
        default_max_ticks(sc), on_tick=on_tick)
    wall = time.perf_counter() - t0
    return {"ticks": res.ticks, "ticks_per_s": res.ticks / wall,
            "latency_median_ms": 1e3 * statistics.median(per_tick),
            "latency_p99_ms": 1e3 * percentile(per_tick, 0.99),
            "all_arrived": res.all_arrived, "collisions": len(res.violations),
            "scenario": sc, "commands": commands}


def world_alone(kind: str, sc, commands: dict[int, dict[int, int]]) -> float:
    """Ticks/s of the world library alone, executing the simulation's commands in-process."""
    from robot_agent.abstraction import Input
    from world_sim.model import make_world
    world = make_world(kind, sc.grid, {r.robot_id: (r.start, r.heading) for r in sc.robots}, sc.r_d, sc.e)
    try:
        t0 = time.perf_counter()
        for k in sorted(commands):
            world.execute({i: Input(u) for i, u in commands[k].items()})
        return len(commands) / (time.perf_counter() - t0)
    finally:
        world.close()


def run_row(args: list[str], world: str, seed: int, extra: tuple[str, ...] = ()) -> dict:
    r = run_fleet(["run", *args, "--world", world, "--seed", str(seed), "--prefix", new_prefix("bench"), "--json",
                   *extra], timeout=1800)
    if r.summary is None:
        raise UserError("fleet run", f"no summary (exit {r.returncode}): {r.stderr.strip()[-400:]}")
    s = r.summary
    return {"ticks": s["ticks"], "ticks_per_s": s["ticks_per_s"],
            "latency_median_ms": s["decision_latency_ms"]["median"],
            "latency_p99_ms": s["decision_latency_ms"]["p99"],
            "realtime_factor": s["sim_time_s"] / (s["ticks"] / s["ticks_per_s"]) if s["ticks_per_s"] else None,
            "all_arrived": s["all_arrived"], "collisions": s["collisions"],
            "min_distance_m": s["min_distance_m"]}


def _foxglove_row(plain: dict, sargs: list[str], world: str, args: argparse.Namespace) -> dict:
    """The cell of ``plain`` again with ``fleet run --foxglove`` (no client connected: the live view
    derives and logs every frame; the SDK drops them); ``foxglove_cost`` is the tick-rate loss."""
    from fleet.wire.zconfig import free_port
    run = _median([run_row(sargs, world, args.seed, ("--foxglove", f"127.0.0.1:{free_port()}"))
                   for _ in range(args.repeat)])
    run["world_alone_ticks_per_s"] = plain["run"]["world_alone_ticks_per_s"]
    run["foxglove_cost"] = 1 - run["ticks_per_s"] / plain["run"]["ticks_per_s"]
    print(f"N={plain['n']} {world} + foxglove: {run['ticks_per_s']:.0f} ticks/s "
          f"({100 * run['foxglove_cost']:+.1f} % slower)", file=sys.stderr)
    return {**plain, "world": f"{world} + foxglove", "run": run}


def _median(rows: list[dict]) -> dict:
    out = {k: v for k, v in rows[0].items() if k not in ("scenario", "commands")}
    for k, v in out.items():
        if isinstance(v, float):
            out[k] = statistics.median(r[k] for r in rows if r[k] is not None)
    out["all_arrived"] = all(r["all_arrived"] for r in rows)
    out["collisions"] = sum(r["collisions"] for r in rows)
    return out


def table(rows: list[dict]) -> str:
    head = ("| N | scenario | world | auth | ticks | fleet run ticks/s | decision latency median / p99 [ms] "
            "| real-time factor | world alone ticks/s | fleet sim ticks/s | sim decisions median / p99 [ms] "
            "| arrived, violations |\n"
            "|---:|---|---|---|---:|---:|---:|---:|---:|---:|---:|---|\n")
    lines = []
    for r in rows:
        run, sim = r["run"], r["sim"]
        rt = f"{run['realtime_factor']:.0f}x" if run.get("realtime_factor") else "-"
        lines.append(f"| {r['n']} | {r['scenario']} | {r['world']} | {r.get('auth', 'none')} | {run['ticks']} "
                     f"| {run['ticks_per_s']:.0f} "
                     f"| {run['latency_median_ms']:.2f} / {run['latency_p99_ms']:.2f} | {rt} "
                     f"| {run['world_alone_ticks_per_s']:.0f} | {sim['ticks_per_s']:.0f} | {sim['latency_median_ms']:.2f} / {sim['latency_p99_ms']:.2f} "
                     f"| {'all' if run['all_arrived'] else 'NOT all'}, {run['collisions']} |")
    return head + "\n".join(lines) + "\n"


def cmd_bench_runtime(args: argparse.Namespace) -> int:
    try:
        sizes = [int(v) for v in args.sizes.split(",") if v]
    except ValueError:
        raise UserError("--sizes", f"expected comma-separated integers, got {args.sizes!r}") from None
    worlds = [w for w in args.worlds.split(",") if w]
    for w in worlds:
        if w not in WORLDS:
            raise UserError("--worlds", f"unknown world {w!r} (expected kinematic, physics)")
    for n in sizes:
        if n not in (3, 4, 10) and not 1 <= n <= 32:
            raise UserError("--sizes", f"{n}: use 3, 4, 10 or up to 32 (random-32-32-20's agents)")
    if args.repeat < 1:
        raise UserError("--repeat", "must be at least 1")
    schemes = [a for a in args.auth.split(",") if a]
    for a in schemes:
        if a not in SCHEMES:
            raise UserError("--auth", f"unknown scheme {a!r} (expected {', '.join(SCHEMES)})")
    rows = []
    for n, auth in [(n, a) for n in sizes for a in schemes]:  # auth on and off, side by side
        sargs = [*scenario_args(n, args.maps_dir), "--completeness", args.completeness]
        sims = [sim_row(sargs, args.seed, auth) for _ in range(args.repeat)]
        sim = _median(sims)
        for w in worlds:
            run = _median([run_row(sargs, w, args.seed, ("--auth", auth)) for _ in range(args.repeat)])
            run["world_alone_ticks_per_s"] = statistics.median(
                world_alone(w, sims[0]["scenario"], sims[0]["commands"]) for _ in range(args.repeat))
            name = sargs[1] if sargs[0] == "--scenario" else Path(sargs[1]).stem
            rows.append({"n": n, "scenario": name, "world": w, "auth": auth, "run": run, "sim": sim})
            print(f"N={n} {w} auth {auth}: {run['ticks_per_s']:.0f} ticks/s, latency {run['latency_median_ms']:.2f} ms "
                  f"(sim {sim['ticks_per_s']:.0f} ticks/s)", file=sys.stderr)
            if args.foxglove:
                rows.append(_foxglove_row(rows[-1], sargs, w, args))
    md = table(rows)
    cmd = "fleet bench runtime " + " ".join(a for a in sys.argv[3:]) if sys.argv[1:3] == ["bench", "runtime"] \
        else "fleet bench runtime"
    text = f"{md}\nCommand: `{cmd.strip()}`; machine: {machine()}.\n"
    if args.out:
        Path(args.out).write_text(text)
    print(json.dumps(rows, indent=1) if args.json else text)
    return 0
