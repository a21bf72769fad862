"""``fleet check``: the exhaustive model check of the real step() on tiny maps (fleet/assurance/check.py).

Exit statuses: 0 no reachable state violates an invariant (every searched instance complete),
1 the search was cut by ``--max-states`` / ``--max-depth`` (nothing found so far, nothing proved),
2 bad input, 3 an invariant can be violated (the shortest trace is printed, and written as MCAP
with ``--counterexample``).  Liveness findings (states that cannot reach every goal) are reported
but do not change the status.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import signal
import sys
import time
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path

from fleet.assurance.check import (
    MUTANTS,
    SUITE_MAPS,
    SUITE_SMALL,
    CheckOptions,
    CheckResult,
    all_placements,
    check,
    format_trace,
    peak_rss_mib,
    suite_scenario,
    write_counterexample,
)
from fleet.assurance import checkpoint, knowledge
from fleet.assurance.pairwise import prove, validate_pairwise
from fleet.mission.scenario import Scenario, load_map_file, load_scenario, resolve_mapf_file
from fleet.wire.errors import UserError
from robot_agent.grid import GridMap


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("check", help="exhaustive model check of the real step() on tiny maps")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--scenario", help="a suite map name (" + ", ".join(SUITE_MAPS) + "), built-in or TOML file")
    g.add_argument("--map", dest="map_file", help="a MAPF .map file (or a suite map name) for --all-placements")
    g.add_argument("--suite", choices=("small",), help="the built-in suite of tiny maps")
    p.add_argument("--robots", type=int, default=None, help="robots: 2 or 3 (suite maps and --map)")
    p.add_argument("--all-placements", action="store_true",
                   help="every assignment of distinct starts and targets on free cells")
    p.add_argument("--all-headings", action="store_true", help="with --all-placements: all 4 start headings")
    p.add_argument("--shield", choices=("alpha", "beta"), default="beta")
    p.add_argument("--completeness", choices=("reach", "strict"), default="reach")
    p.add_argument("--max-late", type=int, default=0, metavar="K", help="reach: packets up to K ticks late")
    p.add_argument("--halts", action="store_true", help="the world may halt any robot at any tick (and rejoin it)")
    p.add_argument("--max-halts", type=int, default=1, metavar="N", help="halts per robot (default 1)")
    p.add_argument("--no-rejoin", action="store_true", help="with --halts: halted robots never rejoin")
    p.add_argument("--mutant", choices=MUTANTS, help="weaken the shield to show the check has teeth")
    p.add_argument("--no-reduce", action="store_true",
                   help="reach: keep the coarser age cap and every packet field (no sound reduction)")
    p.add_argument("--no-lookahead", action="store_true",
                   help="search canonical states, not their one-tick lookahead classes (same verdict)")
    p.add_argument("--max-states", type=int, default=2_000_000, metavar="N",
                   help="state bound per instance; exceeding it ends the search with status 1")
    p.add_argument("--max-depth", type=int, default=None, metavar="D", help="tick bound (status 1 if hit)")
    p.add_argument("--no-liveness", action="store_true",
                   help="safety only: keep no edge arrays and skip the liveness pass (less memory)")
    p.add_argument("--pairwise", action="store_true",
                   help="three robots: prove safety compositionally, per pair of robots (an over-approximation; "
                        "no liveness); two-robot instances keep the exact search")
    p.add_argument("--knowledge-sets", action="store_true",
                   help="three robots: prove safety per pair of robots, with each robot's memories kept as a set "
                        "beside the exact pair of controller states (an over-approximation; no liveness); "
                        "two-robot instances keep the exact search")
    p.add_argument("--merge-timers", action="store_true",
                   help="safety only: one state for a yield timer of 1..yield_hold-1, which may then expire at "
                        "any tick (an over-approximation: a violation found is re-checked exactly)")
    p.add_argument("--checkpoint", metavar="FILE",
                   help="--knowledge-sets: keep the search in FILE (every --checkpoint-every minutes and when "
                        "stopped by Ctrl-C or SIGTERM), to go on later with --resume FILE")
    p.add_argument("--checkpoint-every", type=float, default=None, metavar="MIN",
                   help="minutes between two checkpoints (default 30)")
    p.add_argument("--resume", metavar="FILE",
                   help="--knowledge-sets: go on with the search kept in checkpoint FILE (same instance, "
                        "options and code; --max-states may be raised), keeping it in FILE unless "
                        "--checkpoint names another")
    p.add_argument("--json", action="store_true", help="one JSON object per instance, then a total line")
    p.add_argument("--counterexample", metavar="FILE.mcap", help="write the shortest counterexample as MCAP")
    p.add_argument("--stuck-traces", metavar="DIR",
                   help="write one MCAP recording per liveness finding (stuck situation) into DIR")
    p.add_argument("--progress", action="store_true", help="progress on stderr even when not a TTY")
    p.set_defaults(func=cmd_check)


def _stuck_folder(args: argparse.Namespace) -> None:
    """Refuse ``--stuck-traces`` early (before any search) when it cannot be honoured, and create
    the folder."""
    if args.no_liveness or args.pairwise or args.knowledge_sets or args.merge_timers:
        why = ("--no-liveness" if args.no_liveness else "--pairwise" if args.pairwise
               else "--knowledge-sets" if args.knowledge_sets else "--merge-timers")
        raise UserError("--stuck-traces", f"needs the liveness pass, which {why} leaves out")
    if not args.stuck_traces:
        raise UserError("--stuck-traces", "expected a directory, got an empty path")
    folder = Path(args.stuck_traces)
    if folder.exists() and not folder.is_dir():
        raise UserError("--stuck-traces", f"{folder} exists and is not a directory")
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError("--stuck-traces", f"cannot create {folder}: {exc.strerror or exc}") from None


def _instances(args: argparse.Namespace) -> list[Scenario]:
    n = args.robots
    if n is not None and n not in (2, 3):
        raise UserError("--robots", f"expected 2 or 3, got {n}")
    if args.all_headings and not args.all_placements:
        raise UserError("--all-headings", "only valid with --all-placements")
    if args.suite:
        if args.all_placements:
            raise UserError("--all-placements", "not valid with --suite")
        return [suite_scenario(m, r) for m, r in SUITE_SMALL if n is None or r == n]
    if args.map_file or (args.scenario and args.all_placements):
        src = args.map_file or args.scenario
        if src in SUITE_MAPS:
            grid, name = GridMap.from_rows(list(SUITE_MAPS[src])), src
        elif args.map_file:
            path = resolve_mapf_file(src, "--map", ".map")
            grid, name = load_map_file(path), path.stem
        else:
            sc = load_scenario(src)
            grid, name = sc.grid, sc.name
        if not args.all_placements:
            raise UserError("--map", "needs --all-placements (or use --scenario with a suite map)")
        if len(grid.free_cells()) > 12:
            raise UserError("--map", f"{name} has {len(grid.free_cells())} free cells; fleet check is for "
                                     "tiny maps (at most 12)")
        return list(all_placements(grid, n or 2, name, args.all_headings))
    if args.scenario in SUITE_MAPS:
        return [suite_scenario(args.scenario, n or 2)]
    if args.scenario:
        sc = load_scenario(args.scenario)
        if n is not None and n != len(sc.robots):
            raise UserError("--robots", f"{sc.name} has {len(sc.robots)} robots, not {n}")
        if len(sc.robots) > 3:
            raise UserError("--scenario", f"{sc.name} has {len(sc.robots)} robots; fleet check takes 2 or 3")
        return [sc]
    raise UserError("--scenario", "give --scenario NAME|FILE, --map FILE --all-placements, or --suite small")


def _options(args: argparse.Namespace) -> CheckOptions:
    if args.max_late and args.completeness != "reach":
        raise UserError("--max-late", "late packets count only under --completeness reach")
    if args.mutant == "no-completeness" and args.completeness != "strict":
        raise UserError("--mutant", "no-completeness weakens the strict rule: use --completeness strict")
    if args.mutant == "no-widening" and args.completeness != "reach":
        raise UserError("--mutant", "no-widening weakens the reach rule: use --completeness reach")
    opts = CheckOptions(shield=args.shield, completeness=args.completeness, max_late=args.max_late,
                        halts=args.halts, max_halts=args.max_halts, rejoin=not args.no_rejoin,
                        mutant=args.mutant, max_states=args.max_states, max_depth=args.max_depth,
                        reduce=not args.no_reduce, lookahead=not args.no_lookahead,
                        liveness=not args.no_liveness, merge_timers=args.merge_timers)
    opts.validate()
    if args.stuck_traces is not None:
        _stuck_folder(args)
    if args.max_depth is not None and args.max_depth < 1:
        raise UserError("--max-depth", "must be at least 1")
    if args.pairwise and args.knowledge_sets:
        raise UserError("--knowledge-sets", "choose one compositional proof: --pairwise or --knowledge-sets")
    if args.pairwise or args.knowledge_sets:
        flag = "--pairwise" if args.pairwise else "--knowledge-sets"
        (validate_pairwise if args.pairwise else knowledge.validate_knowledge)(opts)
        if args.max_depth is not None:
            raise UserError("--max-depth", f"not supported with {flag} (a fixpoint, not a search by ticks)")
        if args.robots == 2:
            raise UserError("--robots", f"{flag} checks three robots (two robots: the exact search)")
    return opts


class _Progress:
    """The searches' progress callback (fleet.assurance.check.Progress): draws a line on stderr,
    and answers True once a signal asked to stop (:meth:`interrupt`)."""

    def __init__(self, force: bool) -> None:
        self.enabled = force or sys.stderr.isatty()
        self.drawn = False
        self.stop = 0        # the signal number that asked to stop, 0 for none
        self.told = False    # the stop has been reported on stderr

    def __call__(self, states: int, frontier: int, depth: int) -> bool:
        if self.stop:
            self.tell()
            return True
        if self.enabled:
            sys.stderr.write(f"\r  states {states}  frontier {frontier}  depth {depth}  "
                             f"peak {peak_rss_mib():.0f} MiB   ")
            sys.stderr.flush()
            self.drawn = True
        return False

    def interrupt(self, signum: int, _frame: object) -> None:
        """SIGINT/SIGTERM: only set the flag (the search sees it at its next progress call, at
        most half a second apart; :meth:`tell` writes the message outside the handler).  A second
        SIGINT aborts at once (the default handler)."""
        self.stop = signum
        if signum == signal.SIGINT:
            signal.signal(signal.SIGINT, signal.default_int_handler)

    def tell(self) -> None:
        if self.stop and not self.told:
            self.told = True
            name = signal.Signals(self.stop).name
            sys.stderr.write(f"\n  {name}: stopping the search, reporting what it reached"
                             f"{' (Ctrl-C again to abort)' if self.stop == signal.SIGINT else ''}\n")
            sys.stderr.flush()

    def note(self, msg: str) -> None:
        """A line on stderr beside the bar (a checkpoint written or resumed)."""
        sys.stderr.write(("\n" if self.drawn else "") + f"  {msg}\n")
        sys.stderr.flush()
        self.drawn = False

    def close(self) -> None:
        if self.drawn:
            sys.stderr.write("\n")
            self.drawn = False


def _incomplete(r: CheckResult) -> str:
    """The verdict of a search that stopped before its fixpoint: why it stopped."""
    return "INCOMPLETE (interrupted)" if r.interrupted else "INCOMPLETE (bound hit)"


def _line(r: CheckResult) -> str:
    if r.method in ("pairwise", "knowledge sets"):
        return _pairwise_line(r)
    verdict = "VIOLATION" if r.violation else "safe" if r.complete else _incomplete(r)
    live = ("" if not r.complete or r.violation else f"  cannot-reach-goal states {r.stuck_states}"
            if r.liveness else "  liveness not computed")
    kind = " (lookahead classes)" if r.lookahead else ""
    if r.method == "merged timers":
        kind += " (merged yield timers: safety only)"
        if r.abstract_violation:
            verdict = f"INCONCLUSIVE (merged timers found {r.abstract_violation}; the exact search was cut)"
    elif r.abstract_violation:
        over = ("merged-timer" if r.method.startswith("merged") else
                "knowledge-set" if r.method.startswith("knowledge") else "pairwise")
        kind += f" (explicit search after the {over} over-approximation found {r.abstract_violation})"
    return (f"{r.name}: {verdict}  states {r.states}{kind}  transitions {r.transitions}  edges {r.edges}  depth {r.depth}  "
            f"{r.seconds:.2f} s  {r.states_per_s:.0f} states/s  peak {r.peak_mib:.0f} MiB{live}")


SITUATIONS_SHOWN = 10  # text output; --json lists every situation


def _stuck_lines(sc: Scenario, opts: CheckOptions, r: CheckResult) -> list[str]:
    """The liveness finding: the stuck situations (where the robots stand), then the shortest trace."""
    kind = "deadlocked" if opts.shield == "alpha" else "cannot reach all arrived"
    sits = r.stuck_situations
    lines = [f"  {r.stuck_states} states {kind}, in {len(sits)} situation{'s' if len(sits) != 1 else ''} "
             f"(where the robots stand; shortest trace of each):"]
    for x in sits[:SITUATIONS_SHOWN]:
        where = " ".join(f"MR{i}{c}" for i, c in zip(sc.roster, x.cells))
        halted = f" (halted: {', '.join(f'MR{i}' for i in x.halted)})" if x.halted else ""
        lines.append(f"    {where}{halted}: {x.states} states, {x.ticks} ticks")
    if len(sits) > SITUATIONS_SHOWN:
        lines.append(f"    ... and {len(sits) - SITUATIONS_SHOWN} more (--json lists every one)")
    lines.append(f"  shortest trace ({len(r.stuck_trace)} ticks):")
    return lines + format_trace(sc, opts, r.stuck_trace)


def _file_stem(name: str) -> str:
    """An instance name as a portable file name (``--all-placements`` names hold ``: | > ( ),``)."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("_") or "instance"


def _write_stuck(folder: Path, sc: Scenario, opts: CheckOptions, r: CheckResult) -> int:
    """One MCAP recording per traced stuck situation, ``<instance>-stuck-NN.mcap`` in ``folder``
    (an earlier run's files of this instance are replaced); returns how many were written."""
    stem = _file_stem(sc.name)
    for old in folder.glob(f"{stem}-stuck-*.mcap"):
        old.unlink()
    n = 0
    for n, x in enumerate((x for x in r.stuck_situations if x.trace is not None), 1):
        write_counterexample(str(folder / f"{stem}-stuck-{n:02d}.mcap"), sc, opts, x.trace,
                             {**r.summary(), "stuck_cells": x.where(sc.roster)})
    return n


def _pairwise_line(r: CheckResult) -> str:
    """The line of a compositional proof (``--pairwise`` or ``--knowledge-sets``)."""
    ks = r.method == "knowledge sets"
    if r.abstract_violation:
        verdict = (f"INCONCLUSIVE (a violating pair transition, {r.abstract_violation}, not reached exactly"
                   f"{': the explicit search was interrupted' if r.interrupted else ''})")
    else:
        verdict = ("safe (pairwise knowledge sets)" if ks else "safe (pairwise proof)") if r.complete \
            else _incomplete(r)
    pairs = "  ".join(f"{k} {v}" for k, v in (r.pair_classes or {}).items())
    sizes = (f"pair cores {r.states} ({pairs})  knowledge {r.tables.get('knowledge', 0)}  "
             f"part inputs {r.tables.get('part_inputs', 0)}" if ks else
             f"pair classes {r.states} ({pairs})  parts {r.tables.get('parts', 0)}")
    return (f"{r.name}: {verdict}  {sizes}  "
            f"expansions {r.edges}  transitions {r.transitions}  depth {r.depth}  {r.seconds:.2f} s  "
            f"peak {r.peak_mib:.0f} MiB  liveness not computed ({'--knowledge-sets' if ks else '--pairwise'}"
            f"{', merged yield timers' if r.merged_timers else ''})")


def _checkpointing(args: argparse.Namespace, instances: list[Scenario], bar: "_Progress"
                   ) -> checkpoint.Checkpointing | None:
    """``--checkpoint``/``--resume``, checked before any search: one three-robot instance under
    ``--knowledge-sets``, a checkpoint file that can be written (tried now, not after hours) and
    that holds no earlier search unless it is the one resumed.  ``--resume F`` alone keeps
    checkpointing into F."""
    if args.checkpoint is None and args.resume is None:
        if args.checkpoint_every is not None:
            raise UserError("--checkpoint-every", "only with --checkpoint FILE or --resume FILE")
        return None
    for flag, value in (("--checkpoint", args.checkpoint), ("--resume", args.resume)):
        if value is not None and not value.strip():
            raise UserError(flag, "expected a file name, got an empty one")
    flag = "--checkpoint" if args.checkpoint is not None else "--resume"
    if not args.knowledge_sets:
        raise UserError(flag, "only the --knowledge-sets search keeps checkpoints")
    if len(instances) != 1 or len(instances[0].robots) != 3:
        raise UserError(flag, "checkpoints one three-robot instance (--scenario NAME --robots 3), not a suite")
    every = 30.0 if args.checkpoint_every is None else args.checkpoint_every
    if not every > 0:
        raise UserError("--checkpoint-every", f"expected minutes > 0, got {args.checkpoint_every}")
    resume = Path(args.resume) if args.resume is not None else None
    if resume is not None:
        checkpoint.read_header(resume)  # a missing or foreign file is refused before the model is built
    path = Path(args.checkpoint) if args.checkpoint is not None else resume
    if path.is_dir():
        raise UserError("--checkpoint", f"{path} is a directory; give a file name")
    if path.exists() and (resume is None or path.resolve() != resume.resolve()):
        raise UserError("--checkpoint", f"{path} exists (an earlier search?): go on with it by --resume {path}, "
                                        "or remove it to start afresh")
    probe = path.with_name(f"{path.name}.probe{os.getpid()}")
    try:
        probe.open("xb").close()
        probe.unlink()
    except OSError as exc:
        raise UserError("--checkpoint", f"cannot write {probe}: {exc.strerror or exc}") from None
    return checkpoint.Checkpointing(path, 60.0 * every, resume, bar.note)


def _run(sc: Scenario, opts: CheckOptions, args: argparse.Namespace, bar: "_Progress",
         ckpt: checkpoint.Checkpointing | None = None) -> CheckResult:
    try:
        if args.pairwise and len(sc.robots) == 3:
            return prove(sc, opts, progress=bar)
        if args.knowledge_sets and len(sc.robots) == 3:
            return knowledge.prove(sc, opts, progress=bar, ckpt=ckpt)
        return check(sc, opts, progress=bar)
    finally:
        bar.close()


@contextmanager
def _interruptible(bar: _Progress) -> Iterator[None]:
    """SIGINT and SIGTERM set ``bar``'s stop flag while the searches run (main thread only)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    # a signal ignored by whoever started us (a background job's SIGINT) stays ignored
    old = {s: signal.signal(s, bar.interrupt) for s in (signal.SIGINT, signal.SIGTERM)
           if signal.getsignal(s) is not signal.SIG_IGN}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def cmd_check(args: argparse.Namespace) -> int:
    opts = _options(args)
    instances = _instances(args)
    bar = _Progress(args.progress)  # stderr: never mixed into --json's stdout
    ckpt = _checkpointing(args, instances, bar)
    with _interruptible(bar):
        return _check_all(args, opts, instances, bar, ckpt)


def _check_all(args: argparse.Namespace, opts: CheckOptions, instances: list[Scenario], bar: _Progress,
               ckpt: checkpoint.Checkpointing | None = None) -> int:
    """Every instance's search, its line, the total and the files asked for; the exit status."""
    results: list[CheckResult] = []
    t0 = time.perf_counter()
    worst = 0
    first_bad: tuple[Scenario, CheckResult] | None = None
    stuck_files = 0
    quiet = len(instances) > 20 and not args.json
    for sc in instances:
        r = _run(sc, opts, args, bar, ckpt)
        results.append(r)
        worst = max(worst, r.exit_status)
        if r.violation and first_bad is None:
            first_bad = (sc, r)
        if args.json:
            print(json.dumps(r.summary()))
        elif not quiet or r.violation or not r.complete:
            print(_line(r))
            if r.stuck_states and not quiet:
                print("\n".join(_stuck_lines(sc, opts, r)))
        if args.stuck_traces is not None and r.stuck_situations:
            n = _write_stuck(Path(args.stuck_traces), sc, opts, r)
            stuck_files += n
            if not args.json and not quiet:
                print(f"  {n} stuck trace{'s' if n != 1 else ''} written to {args.stuck_traces}")
        if bar.stop:
            bar.tell()
            if len(results) < len(instances):
                worst = max(worst, 1)  # instances left unchecked: never "all safe"
            break  # interrupted: the total says so, the instances not reached are not counted
    total = {"instances": len(results), "states": sum(r.states for r in results),
             "transitions": sum(r.transitions for r in results), "seconds": round(time.perf_counter() - t0, 2),
             "violations": sum(r.violation is not None for r in results),
             "incomplete": sum(not r.complete and r.violation is None for r in results),
             "stuck_instances": sum(r.stuck_states > 0 for r in results),
             "stuck_states": sum(r.stuck_states for r in results),
             "liveness_not_computed": sum(not r.liveness for r in results),
             "pairwise_proofs": sum(r.method in ("pairwise", "knowledge sets") and r.complete for r in results),
             "peak_mib": round(max((r.peak_mib for r in results), default=0.0), 1), "exit": worst,
             "interrupted": bool(bar.stop)}
    if args.no_liveness:
        total["stuck_instances"] = total["stuck_states"] = None
    if args.json:
        print(json.dumps({"total": total}))
    else:
        unknown = total["liveness_not_computed"]
        live = ("liveness not computed" if args.no_liveness
                else f"instances with cannot-reach-goal states {total['stuck_instances']}"
                + (f" (liveness not computed on {unknown})" if unknown else ""))
        if total["pairwise_proofs"]:
            live += f"; proved pairwise: {total['pairwise_proofs']}"
        print(f"total: {total['instances']} instances, {total['states']} states, {total['transitions']} "
              f"transitions, {total['seconds']} s; violations {total['violations']}, incomplete "
              f"{total['incomplete']}, {live}"
              + (f"; interrupted after {len(results)} of {len(instances)} instances" if bar.stop else ""))
    if first_bad is not None:
        sc, r = first_bad
        concrete = replace(opts, merge_timers=False)  # every trace is concrete (merged: the exact re-check's)
        if not args.json:
            print(f"shortest counterexample ({len(r.violation_trace)} ticks) on {sc.name}: {r.violation}")
            print("\n".join(format_trace(sc, concrete, r.violation_trace)))
        if args.counterexample:
            write_counterexample(args.counterexample, sc, concrete, r.violation_trace, r.summary())
            if not args.json:
                print(f"counterexample written to {Path(args.counterexample)}")
    elif args.counterexample and not args.json:
        print("no counterexample: nothing written")
    if args.stuck_traces is not None and not args.json and (quiet or not stuck_files):
        print(f"{stuck_files} stuck trace{'s' if stuck_files != 1 else ''} written to {args.stuck_traces}"
              + ("" if stuck_files else " (no stuck state, or the liveness pass did not run)"))
    return worst
