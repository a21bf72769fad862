"""Start ``fleet`` subcommands as subprocesses and read their ``--json`` summary.

:func:`run_fleet` is what ``fleet bench runtime`` and the runtime tests use to run a whole fleet;
:func:`new_prefix` makes the per-run key prefix that keeps runs on one router apart.
"""
from __future__ import annotations

import json
import secrets
import subprocess
import sys
from collections.abc import Sequence
from dataclasses import dataclass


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
