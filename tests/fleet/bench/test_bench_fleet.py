"""``fleet bench fleet``: the CI-sized matrix keeps every invariant; bad options exit 2 naming them."""
from __future__ import annotations

import argparse
import json

import pytest

from fleet.bench import fleet as bench_fleet
from fleet.bench.fleet import Job, aggregate, markdown, matrix_from_args, run_matrix
from fleet.cli.main import main


def quick_jobs() -> list[Job]:
    args = argparse.Namespace(quick=True, maps=None, sizes=None, drops=None, seeds=None, max_ticks=None,
                              max_ticks_cap=4000, stall_ticks=300, workers=1)
    maps, sizes, drops, seeds = matrix_from_args(args)
    assert (len(maps), sizes, len(drops), seeds) == (2, (8,), 2, 3)
    return [Job(m, n, d, s, None, 4000, 300, None, c) for m in maps for n in sizes for d in drops
            for s in range(seeds) for c in bench_fleet.RULES]


def test_quick_matrix_has_zero_invariant_violations() -> None:
    runs = run_matrix(quick_jobs(), workers=1, progress=False)
    assert len(runs) == 24
    for r in runs:
        assert r["violations"] == 0, r["violation_examples"]
        assert r["latency"].size == r["cpu"].size == r["ticks"] * r["robots"]  # one sample per robot-tick
        assert r["lb_makespan"] > 0
        if r["all_arrived"]:
            assert r["makespan"] > r["lb_makespan"]  # nobody translates at tick 0
            assert r["sum_of_costs"] >= r["lb_sum_of_costs"]
    cells = aggregate(runs)
    assert len(cells) == 8 and all(c["violations"] == 0 and c["seeds"] == 3 for c in cells)
    assert {c["completeness"] for c in cells} == {"reach", "strict"}
    for c in cells:  # the lossless cell is its own baseline; a lossy one is compared with it
        if c["drop"] == 0.0 and c["makespan_vs_lossless"] is not None:
            assert c["makespan_vs_lossless"] == 1.0
    for r in runs:
        if r["drop"] == 0.0 and r["all_arrived"]:
            assert r["lossless_ratio"] == 1.0
    table = markdown(cells)
    assert table.count("\n") == 2 + len(cells) and "random-32-32-20" in table


def test_cli_writes_json_markdown_and_plot(tmp_path, capsys) -> None:
    assert main(["bench", "fleet", "--maps", "warehouse", "--sizes", "4", "--drops", "0", "--seeds", "1",
                 "--completeness", "reach",
                 "--workers", "1", "--json", "--out", str(tmp_path)]) == 0
    doc = json.loads(capsys.readouterr().out)
    (cell,) = doc["cells"]
    assert cell["map"] == "warehouse" and cell["robots"] == 4 and cell["violations"] == 0
    assert {"success_rate", "makespan_ratio", "soc_ratio", "latency_median_ms", "latency_p99_ms",
            "deadlocks", "ticks", "robots_arrived", "cpu_median_ms", "cpu_p99_ms"} <= cell.keys()
    assert (tmp_path / "fleet.json").exists() and (tmp_path / "fleet.md").exists()
    assert (tmp_path / "fleet.png").read_bytes()[:4] == b"\x89PNG"


@pytest.mark.parametrize("args, option", [
    (["--maps", "nope"], "--maps"),
    (["--sizes", "0"], "--sizes"),
    (["--sizes", "x"], "--sizes"),
    (["--drops", "1.5"], "--drops"),
    (["--seeds", "0"], "--seeds"),
    (["--max-ticks", "0"], "--max-ticks"),
    (["--stall-ticks", "-1"], "--stall-ticks"),
    (["--workers", "0"], "--workers"),
    (["--completeness", "loose"], "--completeness"),
    (["--maps", "empty-32-32", "--maps-dir", "{missing}"], "--maps-dir"),
    (["--maps", "warehouse", "--sizes", "100000"], "--robots"),
])
def test_bad_options_exit_2_naming_the_option(args, option, capsys, tmp_path) -> None:
    args = [a.format(missing=tmp_path / "no-such-dir") for a in args]
    assert main(["bench", "fleet", *args]) == 2
    err = capsys.readouterr().err
    assert option in err and "Traceback" not in err


def test_the_timed_step_is_the_core_step_and_records_one_sample_per_call() -> None:
    from robot_agent.step import step
    bench_fleet._LAT.clear()
    bench_fleet._CPU.clear()
    args = [None] * 5
    calls = []
    timed = bench_fleet.timed_step(lambda *a: calls.append(a) or "r")
    assert timed(*args) == "r" and calls == [tuple(args)]
    assert len(bench_fleet._LAT) == len(bench_fleet._CPU) == 1
    import fleet.runtime.sim as fsim
    assert fsim.step is step  # nothing is monkeypatched
