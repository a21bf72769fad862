"""The ``fleet sim`` / ``fleet scenarios`` / ``fleet bench states`` command line: output and exit codes."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from fleet.cli.main import main
from fleet.mission.scenario import MAPS_DIR as MAPS


def fleet(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "fleet", *args], capture_output=True, text=True, timeout=300)


def test_sim_json_beta_all_arrive(capsys) -> None:
    assert main(["sim", "--scenario", "paper-n4", "--drop", "0.1", "--seed", "2", "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["all_arrived"] and s["collisions"] == 0 and s["robots"] == 4 and s["drop"] == 0.1


def test_sim_json_reports_the_rule_knowledge_and_halts(capsys) -> None:
    assert main(["sim", "--drop", "0.3", "--halt", "4@5", "--rejoin", "4@30", "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["completeness"] == "reach" and s["all_arrived"] and not s["stalled"] and not s["deadlock"]
    assert 0.0 < s["full_knowledge"] < 1.0 and s["halted"] == {}
    assert main(["sim", "--completeness", "strict", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["completeness"] == "strict"


def test_sim_freeze_is_halted_by_the_missed_commands(capsys) -> None:
    """--freeze 4@5: robot 4's controller stops dead before its step of tick 5; the world halts it
    after H = 3 missed commands (5, 6, 7), at tick 8, and the run goes on to --max-ticks."""
    assert main(["sim", "--freeze", "4@5", "--max-ticks", "80", "--json"]) == 1
    s = json.loads(capsys.readouterr().out)
    assert s["halted"] == {"4": 8} and s["collisions"] == 0 and s["ticks"] == 80
    assert main(["sim", "--freeze", "4@5", "--rejoin", "4@12", "--json"]) == 0  # restarted after its halt
    s = json.loads(capsys.readouterr().out)
    assert s["all_arrived"] and s["halted"] == {} and s["collisions"] == 0


def test_sim_alpha_deadlock_exits_1(capsys) -> None:
    assert main(["sim", "--scenario", "paper-n3", "--shield", "alpha", "--json"]) == 1
    s = json.loads(capsys.readouterr().out)
    assert s["deadlock"] and s["arrived"] == [True, False, False]


def test_max_ticks_exits_1(capsys) -> None:
    assert main(["sim", "--scenario", "paper-n4", "--max-ticks", "5", "--json"]) == 1
    assert json.loads(capsys.readouterr().out)["ticks"] == 5


@pytest.mark.parametrize("args, field", [
    (["sim", "--scenario", "nope"], "--scenario"),
    (["sim", "--drop", "1.5"], "--drop"),
    (["sim", "--ge", "0.1,0.2"], "--ge"),
    (["sim", "--link", "2-1=1"], "--link"),
    (["sim", "--link", "9:1=1.0"], "--link"),
    (["sim", "--max-ticks", "0"], "--max-ticks"),
    (["sim", "--halt", "2"], "--halt"),
    (["sim", "--halt", "9@3"], "--halt"),
    (["sim", "--halt", "2@3", "--halt", "2@5"], "--halt"),
    (["sim", "--rejoin", "2@5"], "--rejoin"),
    (["sim", "--halt", "2@5", "--rejoin", "2@5"], "--rejoin"),
    (["sim", "--freeze", "2"], "--freeze"),
    (["sim", "--freeze", "9@3"], "--freeze"),
    (["sim", "--freeze", "2@3", "--freeze", "2@7"], "--freeze"),
    (["sim", "--halt", "2@3", "--freeze", "2@5"], "--freeze"),
    (["sim", "--freeze", "2@5", "--rejoin", "2@8"], "--rejoin"),  # halted at 8 only
    (["sim", "--tick-s", "0"], "--tick-s"),
    (["sim", "--delay", "inf"], "--delay"),
    (["sim", "--jitter", "nan"], "--jitter"),
    (["sim", "--duplicate", "nan"], "--duplicate"),
    (["sim", "--robots", "3"], "--robots"),
    (["sim", "--map", "/nonexistent.map"], "/nonexistent.map"),
    (["bench", "states", "--max-n", "0"], "--max-n"),
])
def test_bad_input_exits_2_naming_the_field(args, field: str, capsys) -> None:
    assert main(args) == 2
    err = capsys.readouterr().err
    assert field in err and "Traceback" not in err


def test_bad_scenario_file_subprocess_no_traceback(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('map = """\n...\n"""\n[[robots]]\nstart_cell = [0, 0]\ntarget_cell = [0, 0]\n'
                   '[[robots]]\nstart_cell = [0, 0]\ntarget_cell = [2, 0]\n')
    r = fleet("sim", "--scenario", str(bad))
    assert r.returncode == 2 and "robots[1].start" in r.stderr and "Traceback" not in r.stderr
    r = fleet("sim", "--bogus-flag")
    assert r.returncode == 2 and "Traceback" not in r.stderr


def test_sim_from_mapf_files(capsys) -> None:
    code = main(["sim", "--map", str(MAPS / "random-32-32-20.map"), "--scen",
                 str(MAPS / "random-32-32-20-random-1.scen"), "--robots", "6", "--json"])
    s = json.loads(capsys.readouterr().out)
    assert s["collisions"] == 0 and s["robots"] == 6 and code in (0, 1)


def test_scenarios_lists_builtins(capsys) -> None:
    assert main(["scenarios"]) == 0
    out = capsys.readouterr().out
    assert "paper-n3" in out and "51 free cells" in out and "narrow-passage" in out


def test_bench_states_matches_fig10(capsys) -> None:
    assert main(["bench", "states", "--json", "--max-n", "3"]) == 0
    rows = json.loads(capsys.readouterr().out)["rows"]
    assert [(r["paper_states"], r["paper_transitions"]) for r in rows] == [(51, 255), (2550, 63750),
                                                                          (124950, 15618750)]
    assert [(r["paper_shield_states"], r["paper_shield_transitions"]) for r in rows] == [(102, 510), (204, 1020),
                                                                                      (306, 1530)]
    assert rows[0]["composed_states"] == 204 and rows[1]["composed_states"] == 204 * 200
