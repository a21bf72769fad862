"""``fleet bench check``: the model checker's three searches side by side, on suite instances.

For each instance (``--instances NAME:N:SHIELD:RULE,...``, suite maps of
:data:`fleet.assurance.check.SUITE_MAPS`; default :data:`INSTANCES`) it runs, in this process,
:func:`fleet.assurance.check.check` once per variant and repeat, interleaved (every repeat runs every
variant once; the order is rotated by one each repeat, so no variant is always the first to touch
the per-map caches):

* ``lookahead``: the default search, lookahead classes with the factored deliveries;
* ``unfactored``: the same classes with the factored deliveries off (``CheckOptions(factored=False)``:
  every link-fate combination is joined; the same graph);
* ``canonical``: the canonical-state search (``CheckOptions(lookahead=False)``), the baseline;
* ``pairwise`` (three-robot instances only): the compositional proof of
  :func:`fleet.assurance.pairwise.check_pairwise` (its states are pair classes; safety only);
* ``knowledge`` (three-robot instances only): the pairwise knowledge sets of
  :func:`fleet.assurance.knowledge.check_knowledge` (its states are pair cores; safety only);
* ``knowledge-plain`` (three-robot instances only): the same fixpoint without the memo on the
  knowledge after the deliveries (reach) or on what step() reads of them (strict)
  (``absorb=False``): step() once per knowledge and delivery.

Per instance and variant: states (classes for the lookahead variants), transitions, edges, depth,
seconds (the checker's own wall time, :attr:`CheckResult.seconds`: the search, not the liveness
pass; best of ``--repeat``), states/s (at the best seconds), peak MiB (the process's resident
high-water mark ``VmHWM`` during the run, reset before it through ``/proc/self/clear_refs``, so it
includes the interpreter and whatever earlier runs left resident: meaningful for the larger
instances only; the largest over the repeats; ``null`` where the kernel cannot reset it), and
``speedup``: the baseline's best seconds over the variant's, measured in the same run (for a
search cut by ``--max-states`` that compares as many classes as states, not the same work).

Checks (each failure is an error line on stderr and exit 1: it means a bug in the checker): the
variants agree on the verdict (safe / violation / cut by ``--max-states``; when every variant is
complete, also on whether some state cannot reach the goal, and a violation's shortest trace has
one length), and the two lookahead variants, when both complete, agree exactly on states,
transitions, edges, depth, goal and stuck counts (and so do the two knowledge-set variants).  The compositional proofs must never say safe where a
search finds a violation (its verdict "proved" counts as safe; a violating pair transition, as
inconclusive).  Exit 3 when they agree that a violation is reachable, else 0.  Nothing here
asserts a speed.
"""
from __future__ import annotations

import argparse
import gc
import json
import os
import sys
import time
from dataclasses import dataclass
from functools import partial

from fleet.assurance.check import (
    SUITE_MAPS,
    SUITE_PLACEMENTS,
    CheckOptions,
    check,
    suite_scenario,
)
from fleet.assurance.knowledge import check_knowledge
from fleet.assurance.pairwise import check_pairwise
from fleet.bench.common import machine, peak_rss_mb, reset_peak
from fleet.wire.errors import UserError

INSTANCES = "2x2:2:beta:reach,pocket:2:beta:strict,3x3-centre:2:beta:strict,2x2:3:beta:strict"
# variant -> the CheckOptions fields it sets; the last one is the baseline
VARIANTS: dict[str, dict] = {
    "lookahead": {},
    "unfactored": {"factored": False},
    "canonical": {"lookahead": False},
    "pairwise": {},
    "knowledge": {},
    "knowledge-plain": {},
}
BASELINE = "canonical"
COMPOSITIONAL = {"pairwise": check_pairwise, "knowledge": check_knowledge,  # three-robot instances only
                 "knowledge-plain": partial(check_knowledge, absorb=False)}
EXACT = ("states", "transitions", "edges", "depth", "goal_states", "stuck_states")


@dataclass(frozen=True)
class Instance:
    map: str
    robots: int
    shield: str
    completeness: str

    @property
    def name(self) -> str:
        return f"{self.map}-n{self.robots}"

    @property
    def label(self) -> str:
        return f"{self.name} {self.shield} {self.completeness}"

    @property
    def spec(self) -> str:
        return f"{self.map}:{self.robots}:{self.shield}:{self.completeness}"


def parse_instances(text: str) -> list[Instance]:
    """``NAME:N:SHIELD:RULE,...``; a UserError naming ``--instances`` and the bad field."""
    out = []
    for item in (s.strip() for s in text.split(",")):
        if not item:
            continue
        fields = item.split(":")
        if len(fields) != 4:
            raise UserError("--instances", f"{item!r}: expected NAME:N:SHIELD:RULE, e.g. 2x2:2:beta:reach")
        name, n, shield, rule = fields
        if name not in SUITE_MAPS:
            raise UserError("--instances", f"{item!r}: map {name!r} is not a suite map "
                                           f"({', '.join(SUITE_MAPS)})")
        if n not in ("2", "3"):
            raise UserError("--instances", f"{item!r}: robots must be 2 or 3, got {n!r}")
        if (name, int(n)) not in SUITE_PLACEMENTS:
            have = sorted(r for m, r in SUITE_PLACEMENTS if m == name)
            raise UserError("--instances", f"{item!r}: robots: map {name} has placements for {have} robots, not {n}")
        if shield not in ("alpha", "beta"):
            raise UserError("--instances", f"{item!r}: shield must be alpha or beta, got {shield!r}")
        if rule not in ("reach", "strict"):
            raise UserError("--instances", f"{item!r}: rule must be reach or strict, got {rule!r}")
        out.append(Instance(name, int(n), shield, rule))
    if not out:
        raise UserError("--instances", "no instance given (expected NAME:N:SHIELD:RULE,...)")
    return out


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("check", help="fleet check's searches: lookahead, unfactored, canonical states, pairwise, "
                                     "knowledge sets")
    p.add_argument("--instances", default=INSTANCES, metavar="NAME:N:SHIELD:RULE,...",
                   help=f"suite instances (default {INSTANCES})")
    p.add_argument("--repeat", type=int, default=3, help="runs per instance and variant (the best is reported)")
    p.add_argument("--max-states", type=int, default=2_000_000, metavar="N",
                   help="state bound of every search (a cut search is reported as cut)")
    p.add_argument("--json", action="store_true", help="print the results as JSON")
    p.set_defaults(func=cmd_bench_check)


def run_once(inst: Instance, variant: str, max_states: int, live=None) -> dict:
    """One search of ``inst`` under ``variant``; its counts, seconds, verdict and peak."""
    sc = suite_scenario(inst.map, inst.robots)
    opts = CheckOptions(shield=inst.shield, completeness=inst.completeness, max_states=max_states,
                        **VARIANTS[variant])
    gc.collect()
    has_peak = reset_peak()
    res = COMPOSITIONAL.get(variant, check)(sc, opts, progress=live)
    peak = round(peak_rss_mb(), 1) if has_peak else None
    s = res.summary()
    secs = res.seconds  # unrounded: a tiny search takes well under a millisecond
    res.model = None  # drop the tables before the next run
    del res
    return {"states": s["states"], "transitions": s["transitions"], "edges": s["edges"], "depth": s["depth"],
            "seconds": secs, "peak_mib": peak, "complete": s["complete"],
            "violation": s["violation"], "trace_ticks": s["trace_ticks"],
            "goal_states": s["goal_states"], "stuck_states": s["stuck_states"], "step_calls": s["step_calls"],
            "abstract_violation": s["abstract_violation"],
            "exit_status": 3 if s["violation"] else (0 if s["complete"] else 1)}


def verdict(r: dict) -> str:
    if r.get("abstract_violation"):
        return "a violating pair transition (inconclusive)"
    if r["violation"]:
        return f"violation ({r['trace_ticks']} ticks)"
    if not r["complete"]:
        return f"cut at {r['states']:,} states"
    if r["stuck_states"] is None:
        return "safe (no liveness)"
    return f"safe, {r['stuck_states']:,} cannot reach goal" if r["stuck_states"] else "safe"


def summarise(runs: dict[str, list[dict]]) -> dict[str, dict]:
    """Per variant: the first run's counts, the best seconds, states/s, the largest peak, speedup."""
    out = {}
    for v, rs in runs.items():
        best = min(r["seconds"] for r in rs)
        peaks = [r["peak_mib"] for r in rs if r["peak_mib"] is not None]
        out[v] = {**{k: x for k, x in rs[0].items() if k not in ("seconds", "peak_mib")},
                  "seconds": round(best, 6), "seconds_all": [round(r["seconds"], 6) for r in rs],
                  "states_per_s": round(rs[0]["states"] / best, 1) if best > 0 else None,
                  "peak_mib": max(peaks) if peaks else None, "verdict": verdict(rs[0])}
    base = min(r["seconds"] for r in runs[BASELINE])
    for v, x in out.items():
        best = min(r["seconds"] for r in runs[v])
        x["speedup"] = round(base / best, 3) if best > 0 and base > 0 else None
    return out


def disagreements(inst: Instance, runs: dict[str, list[dict]]) -> list[str]:
    """What the variants (over every repeat) disagree on; empty when they agree."""
    errs = []
    flat = [(v, r) for v, rs in runs.items() for r in rs]
    for v, rs in runs.items():  # a complete search is deterministic: its repeats count the same
        for r in rs[1:]:
            if r["complete"] and rs[0]["complete"] and any(r[k] != rs[0][k] for k in EXACT):
                errs.append(f"{inst.label}: {v} counts differ between repeats")
                break
    statuses = {r["exit_status"] for _, r in flat}
    if 0 in statuses and 3 in statuses:
        errs.append(f"{inst.label}: verdicts differ: " + ", ".join(f"{v} {verdict(rs[0])}" for v, rs in runs.items()))
    if statuses == {3} and len({r["trace_ticks"] for _, r in flat}) > 1:
        errs.append(f"{inst.label}: shortest violation traces differ: "
                    + ", ".join(f"{v} {rs[0]['trace_ticks']} ticks" for v, rs in runs.items()))
    if statuses == {0} and len({r["stuck_states"] > 0 for _, r in flat if r["stuck_states"] is not None}) > 1:
        errs.append(f"{inst.label}: liveness differs: " + ", ".join(f"{v} {verdict(rs[0])}" for v, rs in runs.items()))
    for one, two in (("lookahead", "unfactored"), ("knowledge", "knowledge-plain")):
        if one not in runs or two not in runs:
            continue
        a, b = runs[one][0], runs[two][0]
        if a["complete"] and b["complete"]:
            diff = [f"{k} {a[k]} vs {b[k]}" for k in EXACT if a[k] != b[k]]
            if diff:
                errs.append(f"{inst.label}: {one} and {two} differ: " + ", ".join(diff))
    return errs


def _live(label: str):
    """In-place progress of one long search on a terminal (None elsewhere)."""
    if not sys.stderr.isatty():
        return None

    def show(states: int, frontier: int, depth: int) -> None:
        sys.stderr.write(f"\r\033[K  {label}: {states:,} states, frontier {frontier:,}, depth {depth}")
        sys.stderr.flush()
    return show


def command(args: argparse.Namespace) -> str:
    cmd = f"fleet bench check --instances {args.instances} --repeat {args.repeat} --max-states {args.max_states}"
    return cmd + (" --json" if args.json else "")


def _load() -> float | None:
    try:
        return round(os.getloadavg()[0], 2)
    except OSError:  # pragma: no cover - not available
        return None


def cmd_bench_check(args: argparse.Namespace) -> int:
    insts = parse_instances(args.instances)
    if args.repeat < 1:
        raise UserError("--repeat", "must be at least 1")
    if args.max_states < 1:
        raise UserError("--max-states", "must be at least 1")
    load0 = _load()
    t0 = time.perf_counter()
    variants = {i.label: [v for v in VARIANTS if v not in COMPOSITIONAL or i.robots == 3] for i in insts}
    total, done = sum(len(v) for v in variants.values()) * args.repeat, 0
    rows, errors = [], []
    pre = "\r\033[K" if sys.stderr.isatty() else ""  # clears the in-place line of _live
    for inst in insts:
        names = variants[inst.label]
        runs: dict[str, list[dict]] = {v: [] for v in names}
        for rep in range(args.repeat):
            for v in names[rep % len(names):] + names[:rep % len(names)]:  # interleaved, rotated
                r = run_once(inst, v, args.max_states, _live(f"{inst.label} {v}"))
                runs[v].append(r)
                done += 1
                rate = f"{r['states'] / r['seconds']:,.0f} states/s" if r["seconds"] > 0 else "-"
                sys.stderr.write(f"{pre}[{done}/{total}] "
                                 f"{time.perf_counter() - t0:.0f}s  {inst.label} {v} (repeat {rep + 1}): "
                                 f"{r['states']:,} states, {r['transitions']:,} transitions in "
                                 f"{r['seconds']:.2f} s ({rate}), {verdict(r)}\n")
                sys.stderr.flush()
        errs = disagreements(inst, runs)
        errors += errs
        rows.append({"instance": inst.name, "map": inst.map, "robots": inst.robots, "shield": inst.shield,
                     "completeness": inst.completeness, "agree": not errs, "variants": summarise(runs)})
    doc = {"command": command(args), "machine": machine(), "load_average": load0,
           "repeat": args.repeat, "max_states": args.max_states, "baseline": BASELINE,
           "wall_seconds": round(time.perf_counter() - t0, 1), "instances": rows, "errors": errors}
    if args.json:
        print(json.dumps(doc, indent=1))
    else:
        print(table(rows, args.repeat), end="")
        print(f"\nCommand: `{doc['command']}`; machine: {doc['machine']}; load average {load0} at the start; "
              f"{doc['wall_seconds']} s wall.")
    for e in errors:
        print(f"fleet bench check: error: {e}", file=sys.stderr)
    if errors:
        return 1
    return 3 if any(r["variants"][BASELINE]["violation"] for r in rows) else 0


def table(rows: list[dict], repeat: int) -> str:
    """The rows as a Markdown table, one line per instance and variant."""
    head = (f"| instance | shield | rule | variant | states | transitions | edges | depth | s (best of {repeat}) "
            f"| states/s | peak MiB | speed vs {BASELINE} | verdict |\n"
            "|---|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---|\n")
    lines = []
    for r in rows:
        for v, x in r["variants"].items():
            rate = f"{x['states_per_s']:,.0f}" if x["states_per_s"] else "-"
            peak = f"{x['peak_mib']:.0f}" if x["peak_mib"] is not None else "-"
            speed = f"{x['speedup']:.2f}x" if x["speedup"] else "-"
            lines.append(f"| {r['instance']} | {r['shield']} | {r['completeness']} | {v} | {x['states']:,} "
                         f"| {x['transitions']:,} | {x['edges']:,} | {x['depth']} | {x['seconds']:.3f} | {rate} "
                         f"| {peak} | {speed} | {x['verdict']} |")
    return head + "\n".join(lines) + "\n"
