"""Start ``fleet`` subcommands as subprocesses and read their ``--json`` summary.

:func:`run_fleet` is what ``fleet bench runtime`` and the runtime tests use to run a whole fleet;
:func:`new_prefix` makes the per-run key prefix that keeps runs on one router apart.
:func:`world_summary`, :func:`fallback_summary`, :func:`annotate` and :func:`run_status` make
``fleet run``'s summary and exit status whatever ended the run (docs/reliability.md).
"""
from __future__ import annotations

import json
import secrets
import signal
import subprocess
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any


def fleet_argv(*args: str) -> list[str]:
    return [sys.executable, "-m", "fleet", *args]


def new_prefix(tag: str = "test") -> str:
    return f"asf/{tag}{secrets.token_hex(4)}"


@dataclass
class FleetRun:
    returncode: int
    summary: dict | None
    stdout: str
    stderr: str


def run_fleet(args: Sequence[str], timeout: float = 300.0) -> FleetRun:
    """Run ``fleet ARGS`` to completion; ``summary`` is the last stdout line parsed as JSON."""
    p = subprocess.run(fleet_argv(*args), capture_output=True, text=True, timeout=timeout)
    summary = None
    lines = [ln for ln in p.stdout.splitlines() if ln.strip()]
    if lines:
        try:
            summary = json.loads(lines[-1])
        except ValueError:
            summary = None
    return FleetRun(p.returncode, summary, p.stdout, p.stderr)


# --- the summary of a run that did not end by itself (docs/reliability.md) -------------------
OUTSIDE_STOP = "stopped"  # the end of a run stopped from outside (SIGINT/SIGTERM of fleet run)


def world_summary(out_path: Path | None) -> dict | None:
    """The summary the world process printed (its ``--json`` stdout), if it got that far: when
    the router died the world's summary never crossed the bus, but the world still printed it."""
    if out_path is None:
        return None
    try:
        lines = [ln for ln in out_path.read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return None
    for line in reversed(lines):
        try:
            s = json.loads(line)
        except ValueError:
            continue
        if isinstance(s, dict) and "arrived" in s:
            return s
    return None


def fallback_summary(scenario: str, robots: int, shield: str, completeness: str, drop: float,
                     seed: int, status: Any | None, violations: int) -> dict:
    """A summary when no component could give one (the world died): what the supervisor saw,
    from the world's last ``Status`` and the violation ``Event``s it heard; ``partial`` says so."""
    tick = status.tick if status is not None else 0
    arrived = status.arrived if status is not None else 0
    return {"scenario": scenario, "robots": robots, "shield": shield, "completeness": completeness,
            "drop": drop, "seed": seed, "ticks": tick, "arrived": [False] * robots,
            "arrived_count": arrived, "all_arrived": False, "collisions": violations,
            "violations": [], "deadlock": False, "stalled": False, "full_knowledge": None,
            "shield_overrides": status.overrides if status is not None else 0,
            "avoidance_trajectories": 0, "packets_sent": 0,
            "packets_dropped": status.dropped if status is not None else 0, "packets_late": 0,
            "halted": {}, "makespan": None, "sum_of_costs": None, "min_distance_m": None,
            "end": "aborted", "partial": True}


def annotate(summary: dict, faults: Sequence[Any], restarts: dict[str, int], fatal: Any | None,
             caught: int) -> dict:
    """Name what happened: every fault, the restarts, the culprit of an abort, an outside stop."""
    summary["faults"] = [f.as_dict() for f in faults]
    summary["restarts"] = dict(restarts)
    summary["culprit"] = fatal.component if fatal is not None else None
    summary["stopped_by"] = signal.Signals(caught).name if caught else None
    if fatal is not None:
        summary["end"] = f"aborted: {fatal.text()}: {fatal.why}"
    elif caught and not summary.get("end", "").startswith("aborted"):
        summary["end"] = OUTSIDE_STOP
    return summary


def run_status(summary: dict, caught: int) -> int:
    """``fleet run``'s exit status: 3 an invariant was violated (whatever else happened), 128 +
    the signal after an outside stop, 1 an aborted run (a fatal fault) or not every robot home,
    0 every robot arrived (2, bad input, never gets this far)."""
    if summary.get("collisions"):
        return 3
    if caught:
        return 128 + caught
    if summary.get("end", "").startswith("aborted"):
        return 1
    return 0 if summary.get("all_arrived") else 1
