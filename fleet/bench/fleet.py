"""``fleet bench fleet``: the in-process simulation over a matrix of maps, fleet sizes and drop rates.

Every run is :class:`fleet.runtime.sim.FleetSim` with shield beta (the same pure ``step()`` as the robot
processes).  Per cell of the matrix (map, robots, drop rate), over the seeds:

* success rate (every robot arrived), robots arrived, invariant violations, deadlocks;
* makespan and sum of costs against their lower bounds: per robot the shortest path in the
  abstraction, rotations included, others ignored (:func:`robot_agent.controller.shortest_lengths`);
  a run's ratios are ``makespan / max_i LB_i`` and ``SoC / sum_i LB_i`` (successful runs only);
* ticks, and the decision latency per robot-tick (median and p99 of ``time.perf_counter`` around
  every ``step()`` call, measured here by passing a timed ``step`` to ``FleetSim``, not in the core), and the
  same for the thread's CPU time (``time.thread_time``): on a shared machine a step that is
  preempted takes a scheduler quantum (4 ms at 250 Hz) of wall time, which dominates the wall p99
  as soon as the cores are oversubscribed; the CPU-time p99 does not see it.

Starts and targets come from the map's ``.scen`` file where there is one (its first N agents, the
same for every seed: the seed then drives loss and the shield's randomness) or from
:func:`fleet.mission.scenario.random_robots` with the run's seed.

A run ends when every robot arrived, at its tick budget (``--max-ticks``, default
:func:`fleet.mission.results.default_max_ticks` capped at ``--max-ticks-cap``), or when no robot has changed
cell for ``--stall-ticks`` ticks (reported as stalled: a deadlock at drop 0, or the completeness
contract starving every robot: with drop p a robot sees a complete inbox with probability
``(1-p)^(N-1)``).

The D tables are built before the run starts (as a robot process does before its first tick)
and then frozen out of the garbage collector's generations (``gc.freeze``), so the latency
percentiles measure decisions rather than the collector walking 64 tables.
"""
from __future__ import annotations

import argparse
import gc
import json
import math
import multiprocessing as mp
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fleet.bench.common import map_file
from fleet.mission.results import percentile
from fleet.mission.scenario import Scenario, from_mapf, random_robots, validate
from fleet.wire.errors import UserError

MAPS = ("random-32-32-20", "empty-32-32", "arena", "warehouse")
SCEN = {"random-32-32-20": "random-32-32-20-random-1.scen"}
SIZES = (8, 16, 32, 64)
DROPS = (0.0, 0.1, 0.3, 0.5)
SEEDS = 10
RULES = ("reach", "strict")
QUICK = {"maps": ("random-32-32-20", "warehouse"), "sizes": (8,), "drops": (0.0, 0.1), "seeds": 3}
WAREHOUSE = {"shelf_rows": 10, "shelf_cols": 6, "shelf_len": 4}  # 33 x 33, 481 free cells


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("fleet", help="fleet sim over maps x fleet sizes x drop rates x seeds")
    p.add_argument("--json", action="store_true", help="print the results as JSON")
    p.add_argument("--out", metavar="DIR", help="write fleet.json, fleet.md and fleet.png to DIR")
    p.add_argument("--quick", action="store_true",
                   help="CI-sized matrix: 8 robots, random-32-32-20 and warehouse, drop 0 and 0.1, 3 seeds")
    p.add_argument("--maps", help=f"comma-separated maps (default {','.join(MAPS)})")
    p.add_argument("--sizes", help=f"comma-separated fleet sizes (default {','.join(map(str, SIZES))})")
    p.add_argument("--drops", help=f"comma-separated drop rates (default {','.join(map(str, DROPS))})")
    p.add_argument("--seeds", type=int, default=None, help=f"seeds 0..S-1 per cell (default {SEEDS})")
    p.add_argument("--completeness", default=None,
                   help="comma-separated completeness rules to compare (default reach,strict)")
    p.add_argument("--auth", default=None,
                   help="comma-separated authentication schemes to compare (none, hmac, ed25519; default none)")
    p.add_argument("--max-ticks", type=int, default=None, help="tick budget of every run (overrides the cap)")
    p.add_argument("--max-ticks-cap", type=int, default=4000, help="cap on the default tick budget")
    p.add_argument("--stall-ticks", type=int, default=300,
                   help="stop a run when no robot changed cell for this many ticks (0: never)")
    p.add_argument("--workers", type=int, default=2, help="parallel processes (1: in this process)")
    p.add_argument("--maps-dir", default=None,
                   help="directory of the MAPF benchmark maps (default: the maps shipped in the package)")
    p.set_defaults(func=cmd_fleet)


@dataclass(frozen=True)
class Job:
    map: str
    robots: int
    drop: float
    seed: int
    max_ticks: int | None
    max_ticks_cap: int
    stall_ticks: int
    maps_dir: str | None
    completeness: str = "reach"
    auth: str = "none"


def _csv(text: str | None, default: tuple, conv, name: str) -> tuple:
    if text is None:
        return default
    try:
        vals = tuple(conv(v.strip()) for v in text.split(",") if v.strip())
    except ValueError:
        raise UserError(name, f"expected a comma-separated list, got {text!r}") from None
    if not vals:
        raise UserError(name, "must not be empty")
    return vals


def rules_from_args(args: argparse.Namespace) -> tuple[str, ...]:
    """The completeness rules of the matrix (``--completeness``); UserError on an unknown one."""
    rules = _csv(getattr(args, "completeness", None), RULES, str, "--completeness")
    for r in rules:
        if r not in RULES:
            raise UserError("--completeness", f"unknown rule {r!r} (choose from {', '.join(RULES)})")
    return rules


def auths_from_args(args: argparse.Namespace) -> tuple[str, ...]:
    """The authentication schemes of the matrix (``--auth``); UserError on an unknown one."""
    from fleet.wire.auth import SCHEMES
    schemes = _csv(getattr(args, "auth", None), ("none",), str, "--auth")
    for a in schemes:
        if a not in SCHEMES:
            raise UserError("--auth", f"unknown scheme {a!r} (choose from {', '.join(SCHEMES)})")
    return schemes


def matrix_from_args(args: argparse.Namespace) -> tuple[tuple[str, ...], tuple[int, ...], tuple[float, ...], int]:
    """(maps, sizes, drops, seeds) of the run; UserError naming the bad option."""
    base = QUICK if args.quick else {"maps": MAPS, "sizes": SIZES, "drops": DROPS, "seeds": SEEDS}
    maps = _csv(args.maps, base["maps"], str, "--maps")
    for m in maps:
        if m not in MAPS:
            raise UserError("--maps", f"unknown map {m!r} (choose from {', '.join(MAPS)})")
    sizes = _csv(args.sizes, base["sizes"], int, "--sizes")
    if any(n < 1 for n in sizes):
        raise UserError("--sizes", "fleet sizes must be at least 1")
    drops = _csv(args.drops, base["drops"], float, "--drops")
    if any(not 0.0 <= d <= 1.0 for d in drops):
        raise UserError("--drops", "drop rates must be probabilities in [0, 1]")
    seeds = base["seeds"] if args.seeds is None else args.seeds
    if seeds < 1:
        raise UserError("--seeds", "must be at least 1")
    if args.max_ticks is not None and args.max_ticks < 1:
        raise UserError("--max-ticks", "must be at least 1")
    if args.max_ticks_cap < 1:
        raise UserError("--max-ticks-cap", "must be at least 1")
    if args.stall_ticks < 0:
        raise UserError("--stall-ticks", "must be >= 0")
    if args.workers < 1:
        raise UserError("--workers", "must be at least 1")
    return maps, sizes, drops, seeds


def scenario(name: str, robots: int, seed: int, maps_dir: str | None = None) -> Scenario:
    """The scenario of one run: a benchmark map (+ .scen) or the generated warehouse."""
    if name == "warehouse":
        from fleet.mission.warehouse import warehouse
        grid = warehouse(**WAREHOUSE)
        sc = Scenario("warehouse", grid, random_robots(grid, robots, seed),
                      source=f"fleet.mission.warehouse.warehouse({WAREHOUSE})")
        validate(sc, "warehouse")
        return sc
    path = map_file(name, maps_dir)
    scen = path.parent / SCEN[name] if name in SCEN else None
    if scen is not None and not scen.is_file():
        raise UserError(str(scen), "benchmark scenario file not found")
    return from_mapf(str(path), str(scen) if scen else None, robots, seed)


# --- one run (in a worker process) ----------------------------------------------------------------

class _Stall(Exception):
    pass


_LAT: list[float] = []
_CPU: list[float] = []


def timed_step(step_fn):
    """``step_fn`` timed: wall time into ``_LAT``, the thread's CPU time into ``_CPU``."""
    perf, cpu = time.perf_counter, time.thread_time

    def timed(*a):
        c, t = cpu(), perf()
        r = step_fn(*a)
        _LAT.append(perf() - t)
        _CPU.append(cpu() - c)
        return r
    return timed


def run_job(job: Job) -> dict:
    """Simulate one (map, robots, drop, seed); the per-run record of the matrix."""
    from fleet.mission.results import default_max_ticks, end_verdict
    from fleet.runtime.sim import FleetSim
    from netem.loss import LinkSpec, LossNetwork
    from robot_agent.controller import shortest_lengths
    from robot_agent.step import step
    sc = scenario(job.map, job.robots, job.seed, job.maps_dir)
    lb = shortest_lengths(sc.grid, [(r.start, r.heading) for r in sc.robots],
                          [(r.target, r.target_heading) for r in sc.robots])
    max_ticks = job.max_ticks or min(default_max_ticks(sc), job.max_ticks_cap)
    _LAT.clear()
    _CPU.clear()
    stalled = False
    sim = FleetSim(sc, "beta", LossNetwork(job.seed, LinkSpec(job.drop)), job.seed,
                   completeness=job.completeness, step_fn=timed_step(step), auth=job.auth)
    for cfg in sim.cfgs.values():  # the D tables are built before the robots start (Eq. 28)
        cfg.controller
    gc.collect()
    gc.freeze()  # the long-lived tables leave the collector's generations: no multi-ms pauses

    def on_tick(s: FleetSim) -> None:
        if job.stall_ticks and min(s.still.values()) >= job.stall_ticks:
            raise _Stall

    t0, c0 = time.perf_counter(), time.process_time()
    try:
        res = sim.run(max_ticks, on_tick=on_tick)
    except _Stall:
        stalled = True
        res = sim.result
        res.arrived = [res.arrival_tick[i] is not None for i in sc.roster]
        end_verdict(res, sim.still, sim.last_reason, sc.roster)
    wall, cpu_s = time.perf_counter() - t0, time.process_time() - c0
    gc.unfreeze()
    lat = np.asarray(_LAT, dtype=np.float64)
    cpu = np.asarray(_CPU, dtype=np.float64)
    ok = res.all_arrived
    return {"map": job.map, "robots": job.robots, "drop": job.drop, "seed": job.seed,
            "completeness": job.completeness, "auth": job.auth, "cpu_seconds": cpu_s, "full_knowledge": res.full_knowledge,
            "ticks": res.ticks, "max_ticks": max_ticks, "all_arrived": ok, "arrived": sum(res.arrived),
            "violations": len(res.violations), "violation_examples": [str(v) for v in res.violations[:3]],
            "deadlock": bool(res.deadlock) and not ok, "stalled": (stalled or res.stalled) and not ok,
            "budget_exhausted": not ok and not stalled and res.ticks >= max_ticks,
            "makespan": res.makespan, "sum_of_costs": res.sum_of_costs,
            "lb_makespan": max(lb), "lb_sum_of_costs": sum(lb),
            "makespan_ratio": res.makespan / max(lb) if ok and max(lb) > 0 else None,
            "soc_ratio": res.sum_of_costs / sum(lb) if ok and sum(lb) > 0 else None,
            "avoidance_trajectories": res.avoidance_trajectories, "shield_overrides": res.shield_overrides,
            "wall_seconds": wall, "latency": lat, "cpu": cpu}


# --- aggregation and output -----------------------------------------------------------------------

def _mean(xs: list) -> float | None:
    xs = [x for x in xs if x is not None]
    return float(sum(xs) / len(xs)) if xs else None


def _median(xs: list) -> float | None:
    xs = sorted(x for x in xs if x is not None)
    return float(np.median(xs)) if xs else None


def lossless_ratios(runs: list[dict]) -> None:
    """Per successful run, its makespan over the lossless run's of the same map, N, seed and rule."""
    base = {(r["map"], r["robots"], r["seed"], r["completeness"], r["auth"]): r["makespan"]
            for r in runs if r["drop"] == 0.0}
    for r in runs:
        b = base.get((r["map"], r["robots"], r["seed"], r["completeness"], r["auth"]))
        r["lossless_ratio"] = r["makespan"] / b if r["makespan"] is not None and b else None


def aggregate(runs: list[dict]) -> list[dict]:
    """One record per (map, robots, drop, completeness) over its seeds."""
    lossless_ratios(runs)
    cells: dict[tuple, list[dict]] = {}
    for r in runs:
        cells.setdefault((r["map"], r["robots"], r["drop"], r["completeness"], r["auth"]), []).append(r)
    lossless = {(m, n, c, a): _median([r["makespan"] for r in rs])
                for (m, n, d, c, a), rs in cells.items() if d == 0.0}
    out = []
    for (m, n, d, rule, auth), rs in sorted(cells.items(), key=lambda kv: (MAPS.index(kv[0][0]), kv[0][1],
                                                                           RULES.index(kv[0][3]), kv[0][2],
                                                                           kv[0][4])):
        med = _median([r["makespan"] for r in rs])
        base = lossless.get((m, n, rule, auth))
        lat = np.concatenate([r["latency"] for r in rs]) if rs else np.empty(0)
        cpu = np.concatenate([r["cpu"] for r in rs]) if rs else np.empty(0)
        robot_ticks = sum(r["ticks"] * r["robots"] for r in rs)
        out.append({
            "map": m, "robots": n, "drop": d, "completeness": rule, "auth": auth, "seeds": len(rs),
            "makespan_median": med, "lossless_makespan_median": base,
            "makespan_vs_lossless": med / base if med is not None and base else None,
            "full_knowledge": _mean([r["full_knowledge"] for r in rs]),
            "success_rate": sum(r["all_arrived"] for r in rs) / len(rs),
            "robots_arrived": _mean([r["arrived"] for r in rs]),
            "arrived_fraction": _mean([r["arrived"] / r["robots"] for r in rs]),
            "violations": sum(r["violations"] for r in rs),
            "deadlocks": sum(r["deadlock"] for r in rs),
            "stalled": sum(r["stalled"] for r in rs),
            "budget_exhausted": sum(r["budget_exhausted"] for r in rs),
            "ticks": _mean([r["ticks"] for r in rs]), "max_ticks": max(r["max_ticks"] for r in rs),
            "makespan": _mean([r["makespan"] for r in rs]), "lb_makespan": _mean([r["lb_makespan"] for r in rs]),
            "makespan_ratio": _mean([r["makespan_ratio"] for r in rs]),
            "sum_of_costs": _mean([r["sum_of_costs"] for r in rs]),
            "lb_sum_of_costs": _mean([r["lb_sum_of_costs"] for r in rs]),
            "soc_ratio": _mean([r["soc_ratio"] for r in rs]),
            "avoidance_trajectories": _mean([r["avoidance_trajectories"] for r in rs]),
            "latency_median_ms": float(np.median(lat) * 1e3) if lat.size else None,
            "latency_p99_ms": 1e3 * percentile(lat, 0.99) if lat.size else None,
            "latency_samples": int(lat.size),
            "cpu_median_ms": float(np.median(cpu) * 1e3) if cpu.size else None,
            "cpu_p99_ms": 1e3 * percentile(cpu, 0.99) if cpu.size else None,
            "robot_ticks_per_s": robot_ticks / max(1e-9, sum(r["wall_seconds"] for r in rs)),
            "ticks_per_cpu_s": sum(r["ticks"] for r in rs) / max(1e-9, sum(r["cpu_seconds"] for r in rs)),
            "violation_examples": [v for r in rs for v in r["violation_examples"]][:3],
        })
    return out


def _f(x, spec: str) -> str:
    return "-" if x is None else format(x, spec)


def markdown(cells: list[dict]) -> str:
    hdr = ["map", "N", "rule", "auth", "drop", "seeds", "success", "arrived", "viol.", "deadl./stalled", "budget out",
           "ticks", "makespan/LB", "SoC/LB", "median makespan vs lossless", "full knowl.", "avoid.",
           "lat. median ms", "lat. p99 ms", "cpu median ms", "cpu p99 ms", "ticks/CPU s"]
    rows = [[c["map"], str(c["robots"]), c["completeness"], c["auth"], f"{c['drop']:g}", str(c["seeds"]),
             f"{c['success_rate']:.0%}",
             f"{c['robots_arrived']:.1f}/{c['robots']}", str(c["violations"]),
             f"{c['deadlocks']}/{c['stalled']}", str(c["budget_exhausted"]), _f(c["ticks"], ".0f"),
             _f(c["makespan_ratio"], ".2f"), _f(c["soc_ratio"], ".2f"), _f(c["makespan_vs_lossless"], ".2f"),
             _f(c["full_knowledge"], ".1%"), _f(c["avoidance_trajectories"], ".1f"),
             _f(c["latency_median_ms"], ".3f"), _f(c["latency_p99_ms"], ".3f"), _f(c["cpu_median_ms"], ".3f"),
             _f(c["cpu_p99_ms"], ".3f"), _f(c["ticks_per_cpu_s"], ".1f")] for c in cells]
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(hdr)]
    lines = ["| " + " | ".join(h.ljust(w) for h, w in zip(hdr, widths)) + " |",
             "|" + "|".join(("-" * (w + 2)) if i == 0 else ("-" * (w + 1) + ":") for i, w in enumerate(widths)) + "|"]
    lines += ["| " + " | ".join(x.ljust(w) if i == 0 else x.rjust(w) for i, (x, w) in enumerate(zip(r, widths))) + " |"
              for r in rows]
    return "\n".join(lines) + "\n"


def plot(cells: list[dict], path: Path) -> None:
    """Success rate and makespan ratio against drop rate: one column per map, one line per size."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    maps = [m for m in MAPS if any(c["map"] == m for c in cells)]
    fig, axes = plt.subplots(2, len(maps), figsize=(4 * len(maps), 6.5), squeeze=False, sharex=True)
    for j, m in enumerate(maps):
        for n, rule in sorted({(c["robots"], c["completeness"]) for c in cells if c["map"] == m}):
            cs = sorted((c for c in cells if c["map"] == m and c["robots"] == n and c["completeness"] == rule),
                        key=lambda c: c["drop"])
            xs = [c["drop"] for c in cs]
            style = "-" if rule == "reach" else "--"
            axes[0][j].plot(xs, [c["success_rate"] for c in cs], style, marker="o", label=f"N={n} {rule}")
            ys = [c["makespan_ratio"] if c["makespan_ratio"] is not None else math.nan for c in cs]
            axes[1][j].plot(xs, ys, style, marker="o", label=f"N={n} {rule}")
        axes[0][j].set_title(m)
        axes[0][j].set_ylim(-0.05, 1.05)
        axes[1][j].set_xlabel("drop rate")
    axes[0][0].set_ylabel("success rate (all arrived)")
    axes[1][0].set_ylabel("makespan / lower bound")
    axes[0][-1].legend(loc="best", fontsize="small")
    fig.suptitle("fleet bench fleet: shield beta, fleet sim (solid: reach, dashed: strict)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run_matrix(jobs: list[Job], workers: int, progress: bool = True) -> list[dict]:
    """Run the jobs (largest fleets first), in ``workers`` processes; progress on stderr."""
    jobs = sorted(jobs, key=lambda j: (-j.robots, j.drop, j.map, j.seed))
    runs: list[dict] = []
    t0 = time.perf_counter()

    def note(r: dict) -> None:
        runs.append(r)
        if progress:
            el = time.perf_counter() - t0
            tty = sys.stderr.isatty()
            pre, post = ("\r\033[K", "") if tty else ("", "\n")
            sys.stderr.write(f"{pre}[{len(runs)}/{len(jobs)}] {el:.0f}s  {r['map']} "
                             f"N={r['robots']} {r['completeness']} drop={r['drop']:g} seed={r['seed']}: "
                             f"{'all arrived' if r['all_arrived'] else 'not all'} in {r['ticks']} ticks, "
                             f"{r['violations']} violations{post}")
            sys.stderr.flush()

    if workers == 1:
        for j in jobs:
            note(run_job(j))
    else:
        ctx = mp.get_context("fork" if sys.platform.startswith("linux") else "spawn")
        with ctx.Pool(workers, maxtasksperchild=20) as pool:
            for r in pool.imap_unordered(run_job, jobs):
                note(r)
    if progress and sys.stderr.isatty():
        sys.stderr.write("\n")
    return runs


def cmd_fleet(args: argparse.Namespace) -> int:
    maps, sizes, drops, seeds = matrix_from_args(args)
    rules = rules_from_args(args)
    for m in maps:  # fail fast (exit 2) on missing maps and too-large fleets
        for n in sizes:
            scenario(m, n, 0, args.maps_dir)
    schemes = auths_from_args(args)
    jobs = [Job(m, n, d, s, args.max_ticks, args.max_ticks_cap, args.stall_ticks, args.maps_dir, c, a)
            for m in maps for n in sizes for d in drops for s in range(seeds) for c in rules for a in schemes]
    t0 = time.perf_counter()
    runs = run_matrix(jobs, args.workers, progress=sys.stderr.isatty() or bool(args.out))
    cells = aggregate(runs)
    meta = {"maps": list(maps), "sizes": list(sizes), "drops": list(drops), "seeds": seeds,
            "shield": "beta", "completeness": list(rules), "auth": list(schemes), "max_ticks": args.max_ticks, "max_ticks_cap": args.max_ticks_cap,
            "stall_ticks": args.stall_ticks, "workers": args.workers,
            "wall_seconds": round(time.perf_counter() - t0, 1), "warehouse": WAREHOUSE}
    doc = {"config": meta, "cells": cells,
           "runs": [{k: v for k, v in r.items() if k not in ("latency", "cpu")} for r in runs]}
    md = markdown(cells)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "fleet.json").write_text(json.dumps(doc, indent=1))
        (out / "fleet.md").write_text(md)
        plot(cells, out / "fleet.png")
    if args.json:
        print(json.dumps(doc))
    else:
        print(md, end="")
    return 3 if any(c["violations"] for c in cells) else 0
