"""The recordings read back by a second, independent MCAP reader: TypeScript ``@mcap/core``.

``npm install @mcap/core fzstd`` (fzstd decompresses the zstd chunks) into a cache directory
(``$FLEET_NODE_CACHE``, default ``~/.cache/as-shield-fleet/node``); the tests are skipped only when
Node.js is missing or npm cannot reach its registry.  The script validates every CRC, reads once
through the indexes and once record by record, and its per-channel counts must equal
``fleet info --json``.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest

HERE = Path(__file__).parent
PACKAGES = ("@mcap/core", "fzstd")


@pytest.fixture(scope="session")
def node_reader() -> Path:
    node, npm = shutil.which("node"), shutil.which("npm")
    if not node or not npm:
        pytest.skip("Node.js/npm are not installed: cannot run the @mcap/core reader")
    cache = Path(os.environ.get("FLEET_NODE_CACHE", Path.home() / ".cache" / "as-shield-fleet" / "node"))
    cache.mkdir(parents=True, exist_ok=True)
    if not all((cache / "node_modules" / p / "package.json").exists() for p in PACKAGES):
        (cache / "package.json").write_text('{"name": "fleet-mcap-check", "private": true, "type": "module"}\n')
        r = subprocess.run([npm, "install", "--no-audit", "--no-fund", "--loglevel", "error", *PACKAGES],
                           cwd=cache, capture_output=True, text=True, timeout=300)
        if r.returncode != 0:
            pytest.skip(f"npm could not install {' '.join(PACKAGES)} (registry unreachable?): "
                        f"{r.stderr.strip()[-300:]}")
    script = cache / "mcap_counts.mjs"
    shutil.copyfile(HERE / "mcap_counts.mjs", script)
    return script


def node_read(script: Path, mcap: Path) -> dict:
    r = subprocess.run(["node", str(script), str(mcap)], cwd=script.parent, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, f"@mcap/core failed on {mcap}: {r.stderr}"
    return json.loads(r.stdout)


def _check(script: Path, path: Path, fleet) -> dict:
    ts = node_read(script, path)
    info = fleet("info", path, "--json").json()
    assert ts["footer"] and ts["done"]
    assert ts["indexed"] == info["channels"]
    assert ts["stream"] == info["channels"]
    assert ts["metadata"] == ["run"] and ts["profile"] == "as-shield-fleet"
    assert sum(ts["indexed"].values()) == info["messages"]
    return ts


def test_a_sim_recording(node_reader, n4_beta, fleet):
    ts = _check(node_reader, n4_beta, fleet)
    assert ["foxglove.SceneUpdate", "jsonschema"] in ts["schemas"]
    assert ["foxglove.FrameTransforms", "jsonschema"] in ts["schemas"]
    assert ts["attachments"] == ["scenario.toml"]


def test_a_recovered_recording(node_reader, n4_beta, tmp_path, fleet):
    cut = tmp_path / "cut.mcap"
    data = n4_beta.read_bytes()
    cut.write_bytes(data[: len(data) * 2 // 3])
    assert fleet("recover", cut, tmp_path / "fixed.mcap").rc == 0
    _check(node_reader, tmp_path / "fixed.mcap", fleet)


def test_a_live_recording(node_reader, live_recording, fleet):
    _check(node_reader, live_recording, fleet)
