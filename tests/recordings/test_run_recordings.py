"""Recordings of the multi-process runtime (``fleet run --record``, which starts the recorder
process): they pass ``fleet verify`` and ``fleet resim`` like simulation recordings, and the
second reader agrees with ``fleet info``."""
from __future__ import annotations

import importlib.util
import json
import subprocess
import sys

import pytest

from recordings.model import load

pytestmark = pytest.mark.skipif(importlib.util.find_spec("fleet.cli.cmd_run") is None,
                                reason="the multi-process runtime (fleet run) is not installed")


def fleet_run(out, *args: str) -> dict:
    r = subprocess.run([sys.executable, "-m", "fleet", "run", *args, "--record", str(out), "--json"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode in (0, 1), r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("args", [
    ("--scenario", "paper-n4", "--world", "kinematic", "--drop", "0.2"),
    ("--scenario", "paper-n3", "--shield", "beta", "--drop", "0.2"),  # physics world: real poses
], ids=["n4-kinematic-drop0.2", "n3-physics-drop0.2"])
def test_a_recorded_run_passes_verify_and_resim(args, tmp_path, fleet):
    out = tmp_path / "run.mcap"
    summary = fleet_run(out, *args)
    v = fleet("verify", out, "--json")
    assert v.rc == 0, v.out
    r = fleet("resim", out)
    assert r.rc == 0, r.out
    j = fleet("info", out, "--json").json()
    rec = load(out)
    assert j["complete"] and j["source"] == "fleet run"
    assert j["ticks"] == summary["ticks"] and j["all_arrived"] == summary["all_arrived"]
    assert j["packets_dropped"] == summary["packets_dropped"]
    assert j["shield_overrides"] == summary["shield_overrides"]
    assert v.json()["translations"] == sum(len(p) - 1 for p in rec.paths().values())
