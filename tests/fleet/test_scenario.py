"""Scenario parsing, MAPF import and validation errors that name the field."""
from __future__ import annotations

from pathlib import Path

import pytest

from fleet.errors import UserError
from fleet.scenario import builtin_names, from_mapf, load_scenario, parse_scenario

MAPS = Path(__file__).resolve().parents[2].parent / "shared" / "maps"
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


@pytest.mark.skipif(not MAPS.exists(), reason="shared maps not present")
def test_mapf_map_and_scen_import() -> None:
    sc = from_mapf(str(MAPS / "random-32-32-20.map"), str(MAPS / "random-32-32-20-random-1.scen"), 4)
    assert (sc.grid.width, sc.grid.height) == (32, 32)
    # first agent of the .scen: start (x=5, y=16 from the top) goal (31, 24)
    assert sc.robots[0].start == (5, 31 - 16) and sc.robots[0].target == (31, 31 - 24)
    with pytest.raises(UserError, match="--robots"):
        from_mapf(str(MAPS / "8x8.map"), None, 65)
    with pytest.raises(UserError, match="no such|cannot read"):
        from_mapf(str(MAPS / "missing.map"), None, 2)
