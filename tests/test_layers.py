"""The layering of docs/architecture.md holds, checked by import-linter (contracts in pyproject.toml).

The second test shows the contract has teeth: in a copy of the tree where the world process
imports a CLI module, ``lint-imports`` fails and names the offending import.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("fleet", "robot_agent", "world_sim", "netem", "recordings")


def lint(cwd: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(cwd))
    code = "import sys; from importlinter.cli import lint_imports_command; sys.exit(lint_imports_command())"
    return subprocess.run([sys.executable, "-c", code], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=300)


def test_the_import_contracts_are_kept() -> None:
    r = lint(ROOT)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "3 kept, 0 broken" in r.stdout


def test_a_node_importing_a_cli_module_breaks_the_layers(tmp_path: Path) -> None:
    for pkg in PACKAGES:
        shutil.copytree(ROOT / pkg, tmp_path / pkg, ignore=shutil.ignore_patterns("__pycache__", "*.mcap"),
                        symlinks=True)
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    node = tmp_path / "world_sim" / "process.py"
    node.write_text(node.read_text() + "\nimport fleet.cli.cmd_sim  # a node reaching into the CLI\n")
    r = lint(tmp_path)
    assert r.returncode != 0
    assert "BROKEN" in r.stdout and "world_sim.process -> fleet.cli.cmd_sim" in r.stdout, r.stdout
