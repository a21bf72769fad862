"""The pure core imports no I/O library and uses no clock or global randomness."""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "robot_agent"
NOT_CORE = {"__init__", "__main__", "process"}  # the robot process is the core's I/O driver
CORE = sorted(p.stem for p in ROOT.glob("*.py") if p.stem not in NOT_CORE)
FORBIDDEN_MODULES = {"zenoh", "pybullet", "pybullet_data", "mcap", "time", "socket", "threading",
                     "asyncio", "os", "subprocess", "signal", "datetime", "numpy.random", "secrets"}


def _imports(tree: ast.AST) -> set[str]:
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            out.add(node.module)
    return out


@pytest.mark.parametrize("name", CORE)
def test_core_module_imports_no_io(name: str) -> None:
    tree = ast.parse((ROOT / f"{name}.py").read_text())
    bad = {m for m in _imports(tree) if m.split(".")[0] in FORBIDDEN_MODULES or m in FORBIDDEN_MODULES}
    assert not bad, f"robot_agent/{name}.py imports I/O or clock modules: {sorted(bad)}"


@pytest.mark.parametrize("name", CORE)
def test_core_module_uses_no_global_random(name: str) -> None:
    """Only ``random.Random`` (an injected, seeded instance) may be used, never random.random()."""
    tree = ast.parse((ROOT / f"{name}.py").read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id == "random":
            assert node.attr == "Random", f"robot_agent/{name}.py uses global random.{node.attr}"
        if isinstance(node, ast.ImportFrom) and node.module == "random":
            assert all(a.name == "Random" for a in node.names), f"{name}.py imports from random"


def test_core_loads_without_io_modules() -> None:
    """Importing the core in a fresh interpreter pulls in none of the I/O libraries."""
    import subprocess
    import sys
    code = ("import sys; import robot_agent.step, robot_agent.packet, robot_agent.rng; "
            "bad = [m for m in ('zenoh', 'pybullet', 'mcap') if m in sys.modules]; print(bad)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
