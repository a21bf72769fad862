"""The liveness report by situation: the stuck states grouped by where the robots stand, one
shortest trace each (fleet/assurance/check.py ``_situations``, ``fleet check --stuck-traces``)."""
from __future__ import annotations

import json

import fleet.assurance.check as check_mod
from fleet.assurance.check import CheckOptions, check, replay_trace, suite_scenario
from fleet.cli import main as cli
from recordings import verify
from recordings.model import load

T3 = ("t-junction", 3)
T3_STRICT = CheckOptions(shield="beta", completeness="strict")
# beta strict strands the leader MR1 in the dead-end arm (0, 2) (docs/assurance.md): 5,528 classes
T3_SITUATIONS = [(((0, 2), (1, 1), (1, 0)), 1838, 5), (((0, 2), (1, 2), (1, 0)), 2250, 6),
                 (((0, 2), (1, 2), (1, 1)), 1440, 7)]


def _final_cells(sc, opts, trace):
    outs = replay_trace(sc, opts, trace)
    assert not any(o.violations for o in outs)
    return tuple(outs[-1].joint.sensed[i][0] for i in sc.roster)


def test_stuck_states_are_grouped_by_where_the_robots_stand_with_a_trace_each():
    sc = suite_scenario(*T3)
    r = check(sc, T3_STRICT)
    assert r.complete and r.violation is None and r.stuck_states == 5528
    assert [(x.cells, x.states, x.ticks) for x in r.stuck_situations] == T3_SITUATIONS
    assert sum(x.states for x in r.stuck_situations) == r.stuck_states
    for x in r.stuck_situations:  # each trace ends where its situation says, in x.ticks ticks
        assert len(x.trace) == x.ticks
        assert _final_cells(sc, T3_STRICT, x.trace) == x.cells
    assert r.stuck_trace == r.stuck_situations[0].trace  # the shallowest situation comes first


def test_the_situations_of_the_classes_are_those_of_the_canonical_states():
    """The lookahead quotient is exact, so grouping its classes or the canonical states gives the
    same situations with the same shortest trace lengths (the counts differ: classes merge states)."""
    sc = suite_scenario("pocket", 2)
    rows = {}
    for lookahead in (True, False):
        r = check(sc, CheckOptions(shield="beta", completeness="strict", lookahead=lookahead))
        assert r.complete and r.stuck_states and sum(x.states for x in r.stuck_situations) == r.stuck_states
        rows[lookahead] = [(x.cells, x.ticks) for x in r.stuck_situations]
        for x in r.stuck_situations:
            assert _final_cells(sc, r.model.opts, x.trace) == x.cells
    assert rows[True] == rows[False] and len(rows[True]) > 1
    assert check(sc, CheckOptions(shield="beta", completeness="strict", lookahead=False)).stuck_states == 492


def test_no_stuck_state_no_situation():
    r = check(suite_scenario("2x2", 2), CheckOptions(shield="beta", completeness="strict"))
    assert r.stuck_states == 0 and r.stuck_situations == [] and r.summary()["stuck_situations"] == []
    safe_only = check(suite_scenario("2x2", 2), CheckOptions(shield="beta", completeness="strict", liveness=False))
    assert safe_only.summary()["stuck_situations"] is None  # not computed, unlike "none"


def test_halted_robots_are_part_of_the_situation():
    """Under --halts a situation is where the robots stand and which are halted (a halted robot
    never arrives, so the same cells with other halted sets are other findings)."""
    sc = suite_scenario("2x3", 2)
    opts = CheckOptions(shield="alpha", completeness="reach", halts=True)
    r = check(sc, opts)
    assert r.complete and r.stuck_states == 3102 and sum(x.states for x in r.stuck_situations) == 3102
    at_start = [x for x in r.stuck_situations if x.cells == ((0, 0), (2, 0))]
    assert [(x.halted, x.states, x.ticks) for x in at_start] == [
        ((), 1065, 0), ((2,), 145, 1), ((1,), 145, 1), ((1, 2), 39, 1)]
    assert len({(x.cells, x.halted) for x in r.stuck_situations}) == len(r.stuck_situations) == 12
    for x in r.stuck_situations:
        outs = replay_trace(sc, opts, x.trace)
        end = outs[-1].joint if outs else r.model.initial()
        assert tuple(sorted(end.halted)) == x.halted
        assert tuple(end.sensed[i][0] for i in sc.roster) == x.cells


def test_situations_beyond_the_cap_are_counted_without_a_trace(monkeypatch):
    monkeypatch.setattr(check_mod, "STUCK_TRACES", 1)
    r = check(suite_scenario(*T3), T3_STRICT)
    assert [(x.cells, x.states, x.ticks) for x in r.stuck_situations] == T3_SITUATIONS
    assert [x.trace is not None for x in r.stuck_situations] == [True, False, False]
    assert [s["traced"] for s in r.summary()["stuck_situations"]] == [True, False, False]


def test_cli_lists_the_situations_and_writes_one_recording_each(tmp_path, capsys):
    argv = ["check", "--scenario", "t-junction", "--robots", "3", "--shield", "beta", "--completeness", "strict"]
    out_dir = tmp_path / "stuck"
    assert cli.main([*argv, "--stuck-traces", str(out_dir)]) == 0
    out = capsys.readouterr().out
    assert "5528 states cannot reach all arrived, in 3 situations" in out
    assert "MR1(0, 2) MR2(1, 1) MR3(1, 0): 1838 states, 5 ticks" in out
    assert f"3 stuck traces written to {out_dir}" in out
    files = sorted(out_dir.glob("*.mcap"))
    assert [f.name for f in files] == [f"t-junction-n3-stuck-0{n}.mcap" for n in (1, 2, 3)]
    for f, (cells, _states, ticks) in zip(files, T3_SITUATIONS):
        rec = load(f)
        assert verify.verify(rec).ok  # a stuck trace is safe: it is a liveness finding
        end = max(rec.poses)  # the poses after the last tick
        assert end == ticks and tuple(rec.pose_cells(end)[i] for i in (1, 2, 3)) == cells
    for f in files:  # a second run replaces the files (and so would drop extra stale ones)
        f.write_bytes(b"stale")
    (out_dir / "t-junction-n3-stuck-09.mcap").write_bytes(b"stale")
    assert cli.main([*argv, "--json", "--stuck-traces", str(out_dir)]) == 0
    lines = capsys.readouterr().out.splitlines()
    row = json.loads(lines[0])  # --json: stdout holds JSON only
    assert json.loads(lines[-1])["total"]["exit"] == 0 and len(lines) == 2
    assert [(s["cells"], s["states"], s["trace_ticks"]) for s in row["stuck_situations"]] == [
        ({f"MR{i}": list(c) for i, c in zip((1, 2, 3), cells)}, n, t) for cells, n, t in T3_SITUATIONS]
    assert sorted(out_dir.glob("*.mcap")) == files and all(verify.verify(load(f)).ok for f in files)


def test_cli_stuck_traces_of_many_instances_get_portable_names_and_one_total_line(tmp_path, capsys):
    out_dir = tmp_path / "all"
    assert cli.main(["check", "--scenario", "2x2", "--all-placements", "--shield", "alpha", "--completeness",
                     "strict", "--stuck-traces", str(out_dir)]) == 0
    out = capsys.readouterr().out
    files = list(out_dir.glob("*.mcap"))
    assert f"{len(files)} stuck traces written to {out_dir}" in out and len(files) > 20
    assert out.count("stuck trace") == 1  # 144 instances: quiet, one total line
    assert all(set(f.name) <= set("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789._-")
               for f in files)


def test_cli_says_when_no_stuck_trace_was_written(tmp_path, capsys):
    out_dir = tmp_path / "none"
    assert cli.main(["check", "--scenario", "2x2", "--shield", "beta", "--completeness", "strict",
                     "--stuck-traces", str(out_dir)]) == 0
    assert "0 stuck traces written" in capsys.readouterr().out and list(out_dir.iterdir()) == []


def test_cli_refuses_stuck_traces_without_liveness_or_into_a_file(tmp_path, capsys):
    base = ["check", "--scenario", "2x2", "--stuck-traces"]
    for extra in (["--no-liveness"], ["--merge-timers"], ["--pairwise", "--robots", "3"]):
        assert cli.main([*base, str(tmp_path / "d"), *extra]) == 2
        err = capsys.readouterr().err
        assert f"--stuck-traces: needs the liveness pass, which {extra[0]} leaves out" in err
    f = tmp_path / "a-file"
    f.write_text("keep me")
    assert cli.main([*base, str(f)]) == 2
    assert "exists and is not a directory" in capsys.readouterr().err and f.read_text() == "keep me"
    assert cli.main([*base, str(f / "sub")]) == 2  # refused before the search, not a traceback after it
    assert f"--stuck-traces: cannot create {f / 'sub'}" in capsys.readouterr().err
    assert cli.main([*base, ""]) == 2
    assert "--stuck-traces: expected a directory, got an empty path" in capsys.readouterr().err
    assert not (tmp_path / "d").exists() and f.read_text() == "keep me"
