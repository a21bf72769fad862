"""``fleet bench check``: the JSON of one tiny instance, the agreement checks, bad --instances."""
from __future__ import annotations

import json

import pytest

from fleet.bench.check import (
    BASELINE,
    COMPOSITIONAL,
    VARIANTS,
    Instance,
    disagreements,
    parse_instances,
)
from fleet.cli.main import main

COUNTS = ("states", "transitions", "edges", "depth")


def test_json_of_one_tiny_instance(capsys) -> None:
    assert main(["bench", "check", "--instances", "2x2:2:alpha:strict", "--repeat", "1", "--json"]) == 0
    out = capsys.readouterr()
    doc = json.loads(out.out)
    assert doc["repeat"] == 1 and doc["errors"] == [] and doc["baseline"] == BASELINE
    assert "Python" in doc["machine"] and doc["command"].startswith("fleet bench check --instances 2x2:2:alpha:strict")
    (row,) = doc["instances"]
    assert (row["instance"], row["shield"], row["completeness"], row["agree"]) == ("2x2-n2", "alpha", "strict", True)
    v = row["variants"]
    assert set(v) == {"lookahead", "unfactored", "canonical"}  # pairwise, knowledge: three robots only
    assert set(VARIANTS) == set(v) | {"pairwise", "knowledge", "knowledge-plain"} == set(v) | set(COMPOSITIONAL)
    assert all(v["lookahead"][k] == v["unfactored"][k] for k in COUNTS)
    assert (v["lookahead"]["states"], v["canonical"]["states"]) == (191, 528)  # pinned in tests/fleet/assurance
    for x in v.values():
        assert x["complete"] and x["verdict"] == "safe" and x["exit_status"] == 0
        assert x["speedup"] > 0 and x["states_per_s"] > 0 and len(x["seconds_all"]) == 1
    assert v[BASELINE]["speedup"] == 1.0
    assert out.err.count("\n") == len(v)  # one progress line per finished run


def test_table_and_machine_line(capsys) -> None:
    assert main(["bench", "check", "--instances", "2x3:2:alpha:reach", "--repeat", "1"]) == 0
    out = capsys.readouterr().out
    assert out.count("| 2x3-n2 | alpha | reach |") == len(VARIANTS) - len(COMPOSITIONAL)  # two robots
    assert "Command: `fleet bench check --instances 2x3:2:alpha:reach --repeat 1" in out and "Python" in out


def test_three_robots_add_the_pairwise_proof(capsys) -> None:
    assert main(["bench", "check", "--instances", "t-junction:3:alpha:reach", "--repeat", "1", "--json"]) == 0
    (row,) = json.loads(capsys.readouterr().out)["instances"]
    v = row["variants"]
    assert set(v) == set(VARIANTS) and row["agree"]
    assert v["pairwise"]["states"] == 1446 + 1318 + 1220 and v["pairwise"]["verdict"] == "safe (no liveness)"
    assert v["lookahead"]["states"] == 19_646 and v["pairwise"]["speedup"] > 0
    assert v["knowledge"]["states"] == 14 + 13 + 15 and v["knowledge"]["verdict"] == "safe (no liveness)"
    assert all(v["knowledge-plain"][k] == v["knowledge"][k] for k in COUNTS)
    assert v["knowledge"]["step_calls"] < v["knowledge-plain"]["step_calls"]  # the memo after the deliveries


def test_a_pairwise_proof_of_a_violated_instance_is_an_error() -> None:
    inst = Instance("2x2", 3, "beta", "reach")
    viol = _run(violation="collision", trace_ticks=4, exit_status=3, complete=False)
    runs = {"lookahead": [viol], "unfactored": [viol], "canonical": [viol],
            "pairwise": [_run(stuck_states=None)]}
    assert any("verdicts differ" in e for e in disagreements(inst, runs))
    runs["pairwise"] = [_run(abstract_violation="MR1-MR2", complete=False, exit_status=1)]
    assert disagreements(inst, runs) == []


def _run(**kw) -> dict:
    r = {"states": 10, "transitions": 40, "edges": 30, "depth": 3, "seconds": 0.1, "peak_mib": None,
         "complete": True, "violation": None, "trace_ticks": None, "goal_states": 1, "stuck_states": 0,
         "step_calls": 5, "exit_status": 0}
    return {**r, **kw}


def test_disagreements_are_reported() -> None:
    inst = Instance("2x2", 2, "beta", "reach")
    same = {"lookahead": [_run()], "unfactored": [_run()], "canonical": [_run(states=30)]}
    assert disagreements(inst, same) == []
    (e,) = disagreements(inst, {**same, "unfactored": [_run(edges=31)]})
    assert "lookahead and unfactored differ" in e and "edges 30 vs 31" in e
    viol = _run(violation="collision", trace_ticks=4, exit_status=3, complete=False)
    assert any("verdicts differ" in e for e in disagreements(inst, {**same, "canonical": [viol]}))
    assert any("liveness differs" in e for e in disagreements(inst, {**same, "canonical": [_run(stuck_states=2)]}))
    cut = _run(states=5, complete=False, exit_status=1)  # a cut search is not compared count by count
    assert disagreements(inst, {**same, "unfactored": [cut]}) == []
    knows = {**same, "knowledge": [_run(stuck_states=None)], "knowledge-plain": [_run(stuck_states=None, depth=4)]}
    (e,) = disagreements(Instance("2x2", 3, "beta", "reach"), knows)
    assert "knowledge and knowledge-plain differ" in e and "depth 3 vs 4" in e


@pytest.mark.parametrize("spec, field", [
    ("nowhere:2:beta:reach", "map"),
    ("2x2:4:beta:reach", "robots"),
    ("2x2:x:beta:reach", "robots"),
    ("pocket:3:beta:strict", "robots"),
    ("2x2:2:gamma:reach", "shield"),
    ("2x2:2:beta:lazy", "rule"),
    ("2x2:2:beta", "NAME:N:SHIELD:RULE"),
    (",", "no instance"),
])
def test_bad_instances_exit_2_naming_the_field(spec, field, capsys) -> None:
    assert main(["bench", "check", "--instances", spec, "--repeat", "1"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--instances" in err and field in err and "Traceback" not in err


@pytest.mark.parametrize("args, option", [(["--repeat", "0"], "--repeat"), (["--max-states", "0"], "--max-states")])
def test_bad_options_exit_2_naming_the_option(args, option, capsys) -> None:
    assert main(["bench", "check", "--instances", "2x2:2:alpha:strict", *args]) == 2
    err = capsys.readouterr().err
    assert option in err and "Traceback" not in err


def test_parse_instances() -> None:
    assert parse_instances(" 2x2:3:beta:strict, ring:2:alpha:reach ") == [
        Instance("2x2", 3, "beta", "strict"), Instance("ring", 2, "alpha", "reach")]
    assert parse_instances("2x2:3:beta:strict")[0].label == "2x2-n3 beta strict"


def test_the_factored_switch_reaches_the_quotient() -> None:
    from fleet.assurance.check import CheckOptions, Model, suite_scenario
    from fleet.assurance.quotient import Quotient
    sc = suite_scenario("2x2", 2)
    assert Quotient(Model(sc, CheckOptions()))._factored
    assert not Quotient(Model(sc, CheckOptions(factored=False)))._factored
    assert not Quotient(Model(sc, CheckOptions(max_late=1)))._factored  # late packets: never factored
