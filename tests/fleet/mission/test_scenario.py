"""Scenario parsing, MAPF import and validation errors that name the field."""
from __future__ import annotations

from pathlib import Path

import pytest

from fleet.cli.main import main
from fleet.mission.scenario import MAPS_DIR as MAPS
from fleet.mission.scenario import builtin_names, from_mapf, load_scenario, parse_scenario
from fleet.wire.errors import UserError

BASE = '''
name = "t"
map = """
.....
.@...
.....
"""
'''


def robots(*specs: str) -> str:
    return BASE + "".join(f"\n[[robots]]\n{s}\n" for s in specs)


def test_builtins_load_and_include_the_required_ones() -> None:
    names = builtin_names()
    assert {"paper-n3", "paper-n4", "narrow-passage", "warehouse-large"} <= set(names)
    sc = load_scenario("paper-n3")
    assert [r.start for r in sc.robots] == [(8, 2), (1, 6), (9, 5)]
    assert [r.target for r in sc.robots] == [(1, 2), (5, 2), (2, 8)]
    assert load_scenario("paper-n4").robots[3].start == (7, 8)


def test_metres_and_cells() -> None:
    sc = parse_scenario(robots("start = [-0.4, 0.2]\ntarget_cell = [4, 0]\nheading = 90\ntarget_heading = 180"))
    r = sc.robots[0]
    assert r.start == (0, 2) and r.target == (4, 0) and r.heading == 1 and r.target_heading == 2


@pytest.mark.parametrize("spec, where, what", [
    ("start_cell = [1, 1]\ntarget_cell = [4, 0]", "robots[0].start", "obstacle"),
    ("start_cell = [9, 1]\ntarget_cell = [4, 0]", "robots[0].start", "outside"),
    ("start_cell = [0, 0]\ntarget_cell = [1, 1]", "robots[0].target", "obstacle"),
    ("start = [0.1, 0.0]\ntarget_cell = [4, 0]", "robots[0].start", "not a cell centre"),
    ("start_cell = [0, 0]\ntarget_cell = [4, 0]\nheading = 45", "robots[0].heading", "multiple of 90"),
    ("target_cell = [4, 0]", "robots[0].start", "missing"),
])
def test_bad_robot_fields_are_named(spec: str, where: str, what: str) -> None:
    with pytest.raises(UserError) as e:
        parse_scenario(robots(spec))
    assert where in str(e.value) and what in str(e.value)


@pytest.mark.parametrize("key", ["start", "target"])
def test_missing_position_message_names_the_key(key: str) -> None:
    other = "target_cell = [4, 0]" if key == "start" else "start_cell = [0, 0]"
    with pytest.raises(UserError) as e:
        parse_scenario(robots(other))
    msg = str(e.value)
    assert f"robots[0].{key}:" in msg and f"give metres as {key} or cells as {key}_cell" in msg
    assert "{key}" not in msg


def test_shared_start_and_target_are_rejected() -> None:
    with pytest.raises(UserError, match=r"robots\[1\]\.start.*robots\[0\]"):
        parse_scenario(robots("start_cell = [0, 0]\ntarget_cell = [4, 0]", "start_cell = [0, 0]\ntarget_cell = [4, 2]"))
    with pytest.raises(UserError, match=r"robots\[1\]\.target"):
        parse_scenario(robots("start_cell = [0, 0]\ntarget_cell = [4, 0]", "start_cell = [0, 2]\ntarget_cell = [4, 0]"))


def test_unreachable_target() -> None:
    text = 'map = """\n..@..\n"""\n[[robots]]\nstart_cell = [0, 0]\ntarget_cell = [4, 0]\n'
    with pytest.raises(UserError, match=r"robots\[0\]\.target.*unreachable"):
        parse_scenario(text)


def test_grid_must_satisfy_eq31() -> None:
    with pytest.raises(UserError, match=r"grid.*Eq\. 31"):
        parse_scenario("grid = 0.18\n" + robots("start_cell = [0, 0]\ntarget_cell = [4, 0]"))


@pytest.mark.parametrize("text, where", [
    ("name = ", "malformed TOML"),
    ('name = "x"\n[[robots]]\nstart_cell=[0,0]\ntarget_cell=[1,0]', "map"),
    ('map = """\n..\n.\n"""\n[[robots]]\nstart_cell=[0,0]\ntarget_cell=[1,0]', "map"),
    ('map = """\n.x\n"""\n[[robots]]\nstart_cell=[0,0]\ntarget_cell=[1,0]', "unknown character"),
    (BASE, "robots"),
])
def test_malformed_files(text: str, where: str) -> None:
    with pytest.raises(UserError, match=where):
        parse_scenario(text, "bad.toml")


def test_unknown_scenario_names_the_option() -> None:
    with pytest.raises(UserError, match="--scenario"):
        load_scenario("no-such-scenario")


def test_mapf_map_and_scen_import() -> None:
    sc = from_mapf(str(MAPS / "random-32-32-20.map"), str(MAPS / "random-32-32-20-random-1.scen"), 4)
    assert (sc.grid.width, sc.grid.height) == (32, 32)
    # first agent of the .scen: start (x=5, y=16 from the top) goal (31, 24)
    assert sc.robots[0].start == (5, 31 - 16) and sc.robots[0].target == (31, 31 - 24)
    with pytest.raises(UserError, match="--robots"):
        from_mapf(str(MAPS / "8x8.map"), None, 65)
    with pytest.raises(UserError, match="no such|cannot read"):
        from_mapf(str(MAPS / "missing.map"), None, 2)


def test_shipped_maps_are_package_data() -> None:
    names = {p.name for p in MAPS.iterdir()}
    assert {"8x8.map", "arena.map", "corners.map", "empty-32-32.map", "loop-chain.map", "random-32-32-20.map",
            "random-32-32-20-random-1.scen", "string.map", "tunnel.map", "README.md"} <= names
    assert "Moving AI" in (MAPS / "README.md").read_text()


@pytest.mark.parametrize("map_name, scen_name", [
    ("random-32-32-20.map", "random-32-32-20-random-1.scen"),
    ("random-32-32-20", "random-32-32-20-random-1"),
])
def test_map_and_scen_names_resolve_to_the_shipped_files(map_name: str, scen_name: str, tmp_path: Path,
                                                         monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)  # no such files here: only the shipped ones can match
    sc = from_mapf(map_name, scen_name, 4)
    ref = from_mapf(str(MAPS / "random-32-32-20.map"), str(MAPS / "random-32-32-20-random-1.scen"), 4)
    assert sc.name == "random-32-32-20" and sc.grid == ref.grid and sc.robots == ref.robots
    assert str(MAPS / "random-32-32-20.map") in sc.source and str(MAPS / "random-32-32-20-random-1.scen") in sc.source


def test_an_existing_path_wins_over_a_shipped_name(tmp_path: Path, monkeypatch) -> None:
    (tmp_path / "8x8.map").write_text("height 1\nwidth 3\nmap\n...\n")
    monkeypatch.chdir(tmp_path)
    assert (from_mapf("8x8.map", None, 1).grid.width, from_mapf("8x8", None, 1).grid.width) == (3, 8)


@pytest.mark.parametrize("args, option, missing", [
    (["--map", "no-such-map"], "--map", "no-such-map"),
    (["--map", "no-such-map.map"], "--map", "no-such-map.map"),
    (["--map", "sub/random-32-32-20.map"], "--map", "sub/random-32-32-20.map"),  # a path is not a name
    (["--map", "random-32-32-20-random-1.scen"], "--map", "random-32-32-20-random-1.scen"),  # not a map
    (["--map", "random-32-32-20", "--scen", "no-such.scen"], "--scen", "no-such.scen"),
])
def test_neither_path_nor_shipped_name_exits_2_naming_option_and_file(args: list[str], option: str, missing: str,
                                                                      tmp_path: Path, monkeypatch, capsys) -> None:
    monkeypatch.chdir(tmp_path)
    assert main(["sim", *args, "--robots", "2"]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert err.startswith(f"fleet: error: {option}: {missing}: no such file")
    with pytest.raises(UserError) as e:
        from_mapf(args[1], args[3] if len(args) > 3 else None, 2)
    assert e.value.where == option and missing in e.value.message
