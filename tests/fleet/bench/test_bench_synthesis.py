"""``fleet bench synthesis``: the JSON rows, the AS-Shield counts, bad options."""
from __future__ import annotations

import json

import pytest

from fleet.bench.states import fig10_rows
from fleet.bench.synthesis import bench_targets, measure_shield, next_n
from fleet.cli.main import main
from fleet.mission.scenario import load_scenario

KEYS = {"n", "paper_states", "paper_transitions", "composed_states", "composed_transitions", "composed_seconds",
        "composed_peak_mb", "shield_states", "shield_transitions", "shield_seconds", "shield_peak_mb"}


def test_json_rows_for_small_n(capsys) -> None:
    assert main(["bench", "synthesis", "--json", "--max-n", "2", "--model", "position"]) == 0
    rows = json.loads(capsys.readouterr().out)["rows"]
    assert [r["n"] for r in rows] == [1, 2]
    for r in rows:
        assert KEYS <= r.keys()
        assert r["composed_status"] == "ok"
        assert (r["composed_states"], r["composed_transitions"]) == (r["paper_states"], r["paper_transitions"])
        assert r["composed_seconds"] >= 0 and r["composed_peak_mb"] >= 0


def test_over_budget_gives_nulls_and_stops_the_composed_column(capsys) -> None:
    assert main(["bench", "synthesis", "--json", "--max-n", "4", "--budget-mb", "8"]) == 0
    rows = json.loads(capsys.readouterr().out)["rows"]
    assert rows[0]["composed_status"] == "ok"  # N = 1: 204 states
    assert rows[1]["composed_status"] == "memory budget" and rows[1]["composed_states"] is None
    assert [r["n"] for r in rows] == [1, 2, 3, 4]  # then the sparse sequence
    assert all(r["composed_status"] == "not run" and r["composed_seconds"] is None for r in rows[2:])
    assert all(r["shield_states"] > 0 for r in rows)


def test_shield_counts_are_bench_states_shield_columns() -> None:
    sc = load_scenario("paper-n4")
    for n in (1, 3, 10):
        robots = bench_targets(sc.grid, n, 0, [(r.start, r.target, r.heading) for r in sc.robots])
        assert len({t for _, t, _ in robots}) == n and robots[:min(n, 4)] == [
            (r.start, r.target, r.heading) for r in sc.robots[:n]]
        m = measure_shield(sc.grid, [(t, None) for _, t, _ in robots])
        row = fig10_rows(sc.grid, n)[-1]
        assert (m["states"], m["transitions"]) == (row["shield_states"], row["shield_transitions"])


def test_n_sequence() -> None:
    assert next_n(3, True, 1000) == 4
    assert next_n(3, False, 1000) == 4 and next_n(5, False, 1000) == 10
    assert next_n(500, False, 1000) == 1000 and next_n(1000, False, 1000) is None
    assert next_n(20, False, 30) == 30


@pytest.mark.parametrize("args, option", [
    (["--max-n", "0"], "--max-n"),
    (["--budget-s", "0"], "--budget-s"),
    (["--budget-mb", "-1"], "--budget-mb"),
    (["--max-n", "60", "--maps-dir", "{missing}"], "--maps-dir"),
])
def test_bad_options_exit_2_naming_the_option(args, option, capsys, tmp_path) -> None:
    args = [a.format(missing=tmp_path / "no-such-dir") for a in args]
    assert main(["bench", "synthesis", *args]) == 2
    err = capsys.readouterr().err
    assert option in err and "Traceback" not in err
