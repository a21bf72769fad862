"""Bad input to ``fleet run`` and the components: exit 2, the field named, no traceback, and no
process started."""
from __future__ import annotations

import subprocess
import sys

import pytest
from tap import fleet_argv, new_prefix, processes_mentioning


def run(argv: list[str]) -> subprocess.CompletedProcess:
    return subprocess.run(argv, capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("args, field", [
    (["run", "--scenario", "no-such-scenario"], "--scenario"),
    (["run", "--drop", "1.5"], "--drop"),
    (["run", "--drop", "-0.1"], "--drop"),
    (["run", "--listen", "not-an-endpoint"], "--listen"),
    (["run", "--connect", "tcp/127.0.0.1"], "--connect"),
    (["run", "--link", "2:9=1.0", "--scenario", "paper-n3"], "--link"),
    (["run", "--tick-s", "0"], "--tick-s"),
    (["run", "--max-ticks", "0"], "--max-ticks"),
    (["run", "--prefix", "bad prefix"], "--prefix"),
    (["netem", "set", "--drop", "2", "--connect", "tcp/127.0.0.1:1", "--prefix", "x"], "--drop"),
    (["netem", "set", "--connect", "tcp/127.0.0.1:1", "--prefix", "x"], "nothing to change"),
    (["router"], "--listen"),
    (["router", "--listen", "nowhere"], "--listen"),
], ids=lambda v: v if isinstance(v, str) else " ".join(v))
def test_fleet_bad_input_exits_2_naming_the_field(args: list[str], field: str) -> None:
    prefix = new_prefix("bad")
    argv = fleet_argv(*args)
    if args[0] == "run":
        argv += ["--prefix", prefix] if "--prefix" not in args else []
    r = run(argv)
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert field in r.stderr and "Traceback" not in r.stderr
    assert processes_mentioning(prefix) == []


@pytest.mark.parametrize("module, args, field", [
    ("robot_agent", ["--id", "1", "--connect", "bogus", "--prefix", "x"], "--connect"),
    ("robot_agent", ["--id", "9", "--connect", "tcp/127.0.0.1:1", "--prefix", "x"], "--id"),
    ("robot_agent", ["--id", "1", "--connect", "tcp/127.0.0.1:1", "--prefix", "x",
                     "--connect-timeout", "0"], "--connect"),
    ("netem", ["--connect", "tcp/127.0.0.1:1", "--prefix", "x", "--drop", "7"], "--drop"),
    ("netem", ["--connect", "tcp/127.0.0.1:1", "--prefix", "x", "--scenario", "nope"], "--scenario"),
    ("world_sim", ["--connect", "tcp/127.0.0.1:1", "--prefix", "x y"], "--prefix"),
], ids=lambda v: v if isinstance(v, str) else " ".join(v))
def test_component_bad_input_exits_2_naming_the_field(module: str, args: list[str], field: str) -> None:
    r = run([sys.executable, "-m", module, *args])
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert field in r.stderr and "Traceback" not in r.stderr
