"""``fleet bench synthesis``: the conventional composed controller against N AS-Shield controllers.

For N = 1, 2, 3, ... on the paper's map (``paper-n4``'s reconstructed 51-free-cell map; robots:
Table 3 for N <= 4, then seeded random distinct free cells) each measurement runs in a fresh
subprocess, so its seconds and peak memory are clean:

* composed: :func:`fleet.bench.composed.composed_controller` (the ``headings`` model by default, the
  abstraction our robots run; ``--model position`` is the paper's counting model), under a
  time budget (``--budget-s``, an interval timer) and a memory budget (``--budget-mb``, an
  ``RLIMIT_AS`` above the subprocess's address space at start).  Once it exceeds a budget it is
  not run for larger N.
* AS-Shield: N :class:`robot_agent.controller.DijkstraController` tables (the shared per-map move
  graph included).  Counted per robot as :mod:`fleet.bench.states` does: the controller's states
  (its table) and the shield's (the abstraction it checks online), each with the defined
  state-input pairs of Algorithm 1 as transitions.

The AS-Shield column continues with a sparse sequence up to ``--max-n`` robots; beyond the 51
free cells of the paper map it uses ``--large-map`` (default ``empty-32-32`` of the benchmark
maps, 1024 free cells).  Seconds are those of a first, untraced build; peak MB is the peak of
the Python and numpy allocations (``tracemalloc``) of a second build after the caches are
cleared.  ``composed_rss_mb``/``shield_rss_mb`` add the growth of the resident set size during the
first build (the kernel's high-water mark ``VmHWM``, reset through ``/proc/self/clear_refs``;
reused allocator arenas make it undercount small builds).  ``paper_*`` are Fig. 10's formulas
``P(F, N)`` and ``5^N P(F, N)`` on the row's map (:func:`fleet.bench.states.fig10_rows`).
"""
from __future__ import annotations

import argparse
import json
import math
import random
import subprocess
import sys
import time
from pathlib import Path

from fleet.bench.common import map_file, peak_rss_mb, reset_peak, rss_mb, vm_size_bytes
from fleet.bench.states import fig10_rows
from fleet.mission.scenario import load_map_file, load_scenario
from fleet.wire.errors import UserError
from robot_agent.grid import Cell, GridMap

PAPER_SCENARIO = "paper-n4"
SPARSE_N = (1, 2, 3, 4, 5, 10, 20, 50, 100, 200, 500, 1000)
MODELS = ("headings", "position")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("synthesis", help="composed (conventional) vs AS-Shield synthesis: states, seconds, MB")
    p.add_argument("--json", action="store_true", help="print {\"rows\": [...]} as JSON")
    p.add_argument("--budget-s", type=float, default=120.0, help="time budget of one composed synthesis [s]")
    p.add_argument("--budget-mb", type=float, default=4096.0, help="memory budget of one composed synthesis [MB]")
    p.add_argument("--max-n", type=int, default=1000, help="largest fleet of the AS-Shield column")
    p.add_argument("--model", choices=MODELS, default="headings",
                   help="composed model: headings (ours, Eq. 24-26) or position (the paper's counting)")
    p.add_argument("--large-map", default="empty-32-32", help="benchmark map used when N exceeds the paper map")
    p.add_argument("--maps-dir", default=None,
                   help="directory of the MAPF benchmark maps (default: the maps shipped in the package)")
    p.add_argument("--seed", type=int, default=0, help="seed of the random starts and targets beyond Table 3")
    p.set_defaults(func=cmd_synthesis)


def bench_targets(grid: GridMap, n: int, seed: int, base: list[tuple[Cell, Cell, int]]
                  ) -> list[tuple[Cell, Cell, int]]:
    """(start, target, heading) of n robots: ``base`` first, then seeded random distinct free cells."""
    robots = list(base[:n])
    rng = random.Random(f"synthesis:{seed}:{n}")
    used_s = {s for s, _, _ in robots}
    used_t = {t for _, t, _ in robots}
    free = grid.free_cells()
    starts = [c for c in free if c not in used_s]
    targets = [c for c in free if c not in used_t]
    k = n - len(robots)
    if k > min(len(starts), len(targets)):
        raise UserError("--max-n", f"the map has only {len(free)} free cells, {n} robots requested")
    for s, t in zip(rng.sample(starts, k), rng.sample(targets, k)):
        robots.append((s, t, rng.randrange(4)))
    return robots


# --- the measurements (run in a subprocess) -------------------------------------------------------

def _load_grid(spec: dict) -> GridMap:
    return load_scenario(spec["scenario"]).grid if "scenario" in spec else load_map_file(Path(spec["file"]))


def measure_composed(grid: GridMap, targets: list[tuple[Cell, int | None]], model: str) -> dict:
    """Build and synthesise the composed controller; counts and seconds."""
    from fleet.bench.composed import composed_controller
    t0 = time.perf_counter()
    comp = composed_controller(grid, targets, model)
    secs = time.perf_counter() - t0
    s = comp.stats()
    return {"states": s["states"], "transitions": s["transitions"], "defined": s["defined"],
            "safe": s["safe"], "edges": s["edges"], "domain": s["domain"], "seconds": secs}


def measure_shield(grid: GridMap, targets: list[tuple[Cell, int | None]]) -> dict:
    """Build the N Dijkstra tables (Eq. 28) of the AS-Shield robots; counts as bench_states'."""
    from robot_agent.controller import DijkstraController, move_graph
    t0 = time.perf_counter()
    ctls = [DijkstraController(grid, c, h) for c, h in targets]
    secs = time.perf_counter() - t0
    states, fwd, _ = move_graph(grid)
    pairs = {s: len(fwd[s]) + 1 for s in states}  # E + the defined rotations/translations
    shield_pairs = sum(pairs.values())
    st = tr = 0
    for ctl in ctls:
        st += len(ctl.dist) + len(states)           # controller table + shield's state space
        tr += sum(pairs[s] for s in ctl.dist) + shield_pairs
    return {"states": st, "transitions": tr, "seconds": secs}


def child_main() -> None:
    """Subprocess entry: read a JSON spec on stdin, enforce the budgets, print a JSON result."""
    import resource
    import signal
    spec = json.loads(sys.stdin.read())
    grid = _load_grid(spec["map"])
    targets = [((t[0], t[1]), t[2]) for t in spec["targets"]]
    import numpy  # noqa: F401  - imported before the baseline so it is not counted

    import fleet.bench.composed  # noqa: F401
    import robot_agent.controller  # noqa: F401
    if spec.get("budget_mb"):
        limit = vm_size_bytes() + int(spec["budget_mb"] * 2 ** 20)
        resource.setrlimit(resource.RLIMIT_AS, (limit, resource.getrlimit(resource.RLIMIT_AS)[1]))
    if spec.get("budget_s"):
        def _alarm(*_a):
            raise TimeoutError
        signal.signal(signal.SIGALRM, _alarm)
        signal.setitimer(signal.ITIMER_REAL, float(spec["budget_s"]))
    def build() -> dict:
        if spec["kind"] == "composed":
            return measure_composed(grid, targets, spec["model"])
        return measure_shield(grid, targets)

    reset_peak()
    base = rss_mb()
    t0 = time.perf_counter()
    try:
        out = build()  # the timed pass
        out["status"] = "ok"
    except MemoryError:
        out = {"status": "memory budget", "seconds": time.perf_counter() - t0}
    except TimeoutError:
        out = {"status": "time budget", "seconds": time.perf_counter() - t0}
    signal.setitimer(signal.ITIMER_REAL, 0)
    out["rss_mb"] = max(0.0, peak_rss_mb() - base)
    out["peak_mb"] = out["rss_mb"]
    if out["status"] == "ok":  # the traced pass: Python and numpy allocations, caches cleared
        import gc
        import tracemalloc

        from robot_agent.controller import move_graph
        move_graph.cache_clear()
        gc.collect()
        if spec.get("budget_s"):
            signal.setitimer(signal.ITIMER_REAL, 2 * out["seconds"] + 10)
        tracemalloc.start()
        try:
            build()
            out["peak_mb"] = tracemalloc.get_traced_memory()[1] / 2 ** 20
        except (MemoryError, TimeoutError):  # pragma: no cover - keep the resident-size figure
            pass
        tracemalloc.stop()
        signal.setitimer(signal.ITIMER_REAL, 0)
    sys.stdout.write(json.dumps(out))


def run_child(spec: dict, budget_s: float | None) -> dict:
    """Run one measurement in a fresh interpreter; a crash or kill counts as out of budget."""
    code = "from fleet.bench.synthesis import child_main; child_main()"
    try:
        p = subprocess.run([sys.executable, "-c", code], input=json.dumps(spec), capture_output=True,
                           text=True, timeout=(3 * budget_s + 60) if budget_s else None)
    except subprocess.TimeoutExpired:
        return {"status": "time budget", "seconds": budget_s, "peak_mb": None}
    if p.returncode != 0 or not p.stdout.strip():
        status = "memory budget" if p.returncode in (-9, 137) or "MemoryError" in p.stderr else "failed"
        return {"status": status, "seconds": None, "peak_mb": None,
                "error": p.stderr.strip().splitlines()[-1:] if p.stderr else []}
    return json.loads(p.stdout)


# --- the table ------------------------------------------------------------------------------------

def next_n(n: int, composed_alive: bool, max_n: int) -> int | None:
    """N = 1, 2, 3, ... while the composed method runs, then the sparse SPARSE_N (and ``max_n``)."""
    if composed_alive:
        return n + 1 if n + 1 <= max_n else None
    bigger = [m for m in (*SPARSE_N, max_n) if n < m <= max_n]
    return min(bigger) if bigger else None


def cmd_synthesis(args: argparse.Namespace) -> int:
    if args.max_n < 1:
        raise UserError("--max-n", "must be at least 1")
    if args.budget_s <= 0:
        raise UserError("--budget-s", "must be positive")
    if args.budget_mb <= 0:
        raise UserError("--budget-mb", "must be positive")
    paper = load_scenario(PAPER_SCENARIO)
    paper_grid = paper.grid
    large_path = large_grid = None
    table3 = [(r.start, r.target, r.heading) for r in paper.robots]
    paper_free = len(paper_grid.free_cells())
    fig10 = {r["n"]: r for r in fig10_rows(paper_grid, min(args.max_n, paper_free))}
    if args.max_n >= paper_free:  # fail fast (exit 2) on a missing large map, before any measurement
        large_path = map_file(args.large_map, args.maps_dir)
        large_grid = load_map_file(large_path)
    rows: list[dict] = []
    composed_alive = True
    n: int | None = 1
    while n is not None:
        if n < paper_free:
            grid, map_spec, map_name = paper_grid, {"scenario": PAPER_SCENARIO}, f"{PAPER_SCENARIO} (paper)"
        else:
            if large_grid is None:
                large_path = map_file(args.large_map, args.maps_dir)
                large_grid = load_map_file(large_path)
            grid, map_spec, map_name = large_grid, {"file": str(large_path)}, args.large_map
            composed_alive = False  # the composed method stopped long before
        robots = bench_targets(grid, n, args.seed, table3 if grid is paper_grid else [])
        targets = [[t[0], t[1], None] for _, t, _ in robots]
        free = len(grid.free_cells())
        if grid is paper_grid:
            ps, pt = fig10[n]["paper_states"], fig10[n]["paper_transitions"]
        else:  # the same formulas as fig10_rows, on the large map (its e_N column is not needed)
            ps = math.perm(free, n)
            pt = 5 ** n * ps
        row = {"n": n, "map": map_name, "map_free_cells": free, "model": args.model,
               "paper_states": ps, "paper_transitions": pt,
               "paper_states_log10": round(math.log10(ps), 3), "paper_transitions_log10": round(math.log10(pt), 3),
               "composed_states": None, "composed_transitions": None, "composed_seconds": None,
               "composed_peak_mb": None, "composed_status": "not run"}
        if composed_alive:
            _progress(f"N={n}: composed ({args.model}) ...")
            c = run_child({"kind": "composed", "map": map_spec, "targets": targets, "model": args.model,
                           "budget_s": args.budget_s, "budget_mb": args.budget_mb}, args.budget_s)
            row["composed_status"] = c["status"]
            if c["status"] == "ok":
                row.update({"composed_states": c["states"], "composed_transitions": c["transitions"],
                            "composed_defined": c["defined"], "composed_safe": c["safe"],
                            "composed_edges": c["edges"], "composed_domain": c["domain"],
                            "composed_seconds": round(c["seconds"], 4),
                            "composed_peak_mb": round(c["peak_mb"], 3), "composed_rss_mb": round(c["rss_mb"], 3)})
            else:
                composed_alive = False
                row["composed_spent_seconds"] = c.get("seconds")
        _progress(f"N={n}: AS-Shield ...")
        s = run_child({"kind": "shield", "map": map_spec, "targets": targets}, None)
        if s["status"] != "ok":  # pragma: no cover - the shield tables are small
            raise RuntimeError(f"AS-Shield measurement failed at N={n}: {s}")
        row.update({"shield_states": s["states"], "shield_transitions": s["transitions"],
                    "shield_seconds": round(s["seconds"], 4), "shield_peak_mb": round(s["peak_mb"], 3),
                    "shield_rss_mb": round(s["rss_mb"], 3)})
        if row["composed_states"] is not None:
            row["ratio_states"] = row["composed_states"] / row["shield_states"]
            row["ratio_transitions"] = row["composed_transitions"] / row["shield_transitions"]
            row["ratio_seconds"] = row["composed_seconds"] / max(row["shield_seconds"], 1e-9)
            row["ratio_mb"] = row["composed_peak_mb"] / max(row["shield_peak_mb"], 1e-9)
        rows.append(row)
        n = next_n(n, composed_alive, args.max_n)
    _progress("")
    if args.json:
        print(json.dumps({"budget_s": args.budget_s, "budget_mb": args.budget_mb, "model": args.model,
                          "rows": rows}))
    else:
        print_table(rows, args, sys.stdout)
    return 0


def _progress(msg: str) -> None:
    if sys.stderr.isatty():
        sys.stderr.write(f"\r\033[K{msg}")
        sys.stderr.flush()


def big(x: int | float | None) -> str:
    """A count for a table: thousands separators, or mantissa/exponent beyond 10^12."""
    if x is None:
        return "-"
    if isinstance(x, float):
        return f"{x:.3g}"
    if x < 10 ** 12:
        return f"{x:,}"
    s = str(x)
    return f"{s[0]}.{s[1:3]}e{len(s) - 1}"


def _mb(x: float) -> str:
    return f"{x:.2f}" if x < 10 else f"{x:.0f}"


def print_table(rows: list[dict], args: argparse.Namespace, out) -> None:
    """The rows as a Markdown table (also readable on a terminal)."""
    print(f"Synthesis: conventional composed ({args.model} model) vs AS-Shields; budget "
          f"{args.budget_s:g} s / {args.budget_mb:g} MB per composed synthesis", file=out)
    maps = sorted({(r["map"], r["map_free_cells"]) for r in rows}, key=lambda m: m[1])
    print("maps: " + "; ".join(f"{m} ({f} free cells)" for m, f in maps), file=out)
    print(file=out)
    hdr = ["N", "map", "paper states", "paper trans.", "composed states", "composed trans.", "composed s",
           "composed MB", "shield states", "shield trans.", "shield s", "shield MB", "states ratio",
           "trans. ratio", "seconds ratio", "MB ratio"]
    table = []
    for r in rows:
        comp = r["composed_status"]
        cells = [str(r["n"]), r["map"].split(" ")[0], big(r["paper_states"]), big(r["paper_transitions"])]
        if comp == "ok":
            cells += [big(r["composed_states"]), big(r["composed_transitions"]), f"{r['composed_seconds']:.3f}",
                      _mb(r['composed_peak_mb'])]
        elif comp == "not run":
            cells += ["-"] * 4
        else:
            spent = r.get("composed_spent_seconds")
            cells += [f"over {comp}" + (f" after {spent:.0f} s" if spent else ""), "-", "-", "-"]
        cells += [big(r["shield_states"]), big(r["shield_transitions"]), f"{r['shield_seconds']:.4f}",
                  _mb(r['shield_peak_mb'])]
        cells += ([f"{r['ratio_states']:.3g}", f"{r['ratio_transitions']:.3g}", f"{r['ratio_seconds']:.3g}",
                   f"{r['ratio_mb']:.3g}"] if "ratio_states" in r else ["-"] * 4)
        table.append(cells)
    widths = [max(len(h), *(len(c[i]) for c in table)) for i, h in enumerate(hdr)]
    print("| " + " | ".join(h.ljust(w) for h, w in zip(hdr, widths)) + " |", file=out)
    print("|" + "|".join("-" * (w + 1) + ":" for w in widths) + "|", file=out)
    for c in table:
        print("| " + " | ".join(x.rjust(w) for x, w in zip(c, widths)) + " |", file=out)
    print(file=out)
    print("composed trans. = every (joint state, joint input) pair, 5^N per state; shield = N x (controller "
          "table + shield state space), defined state-input pairs as transitions; s = first build, "
          "MB = tracemalloc peak of a second build", file=out)
