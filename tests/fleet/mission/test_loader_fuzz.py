"""Fuzzing every mission file loader through the CLI: bad input is exit 2 and one line, never a
traceback.

``fleet sim --map FILE [--scen FILE]``, ``fleet sim --scenario FILE.toml`` and ``--spec FILE``
are fed binary, non-UTF-8, non-finite (``inf``, ``nan``, ``1e999``), deeply nested, oversized
and arbitrary text.  Before the loaders were hardened a binary map or TOML gave a
UnicodeDecodeError traceback, ``grid = inf`` was accepted and crashed ``fleet run`` later, and a
9 MB map took more than 5 GB.
"""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fleet.cli.main import main
from fleet.mission.scenario import MAPS_DIR, MAX_MAP_CELLS, max_file_bytes
from fleet.mission.spec import RunSpec, write_spec
from fleet.mission.scenario import load_scenario
import cli

FUZZ = settings(max_examples=60, deadline=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
GOOD_MAP = "type octile\nheight 3\nwidth 4\nmap\n....\n.@..\n....\n"
GOOD_TOML = """name = "t"
grid = 0.2
map = '''
....
.@..
'''
[[robots]]
start_cell = [0, 0]
target_cell = [3, 1]
heading = 0
"""


def run_cli(argv: list[str], capsys: pytest.CaptureFixture) -> tuple[int, str]:
    return cli.run_cli(main, argv, capsys)


def assert_one_line_exit_2(code: int, err: str, where: str) -> None:
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(("fleet: error: ", "fleet sim: error: ")), err
    assert "Traceback" not in err and where in lines[0], err


def sim(tmp: Path, name: str, data: bytes | str, *extra: str) -> list[str]:
    f = tmp / name
    f.write_bytes(data if isinstance(data, bytes) else data.encode())
    return ["sim", *extra, str(f), "--max-ticks", "1"]


# --- maps ---------------------------------------------------------------------------------

@pytest.mark.parametrize("data, why", [
    (b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR", "binary"),
    ("type octile\nheight 2\nwidth 2\nmap\n\xe9\xe9\n..\n".encode("latin-1"), "not UTF-8"),
    (b"type octile\nheight inf\nwidth 2\nmap\n..\n..\n", "height"),
    (b"type octile\nheight 0\nwidth 0\nmap\n", "positive"),
    (b"type octile\nheight 2000\nwidth 2000\nmap\n" + b"." * 10, "--max-map-cells"),
    (b"type octile\nheight 2\nwidth 2\nmap\n.x\n..\n", "unknown character"),
    (b"", "no 'map' line"),
])
def test_a_bad_map_file_is_exit_2_and_one_line(tmp_path: Path, capsys, data: bytes, why: str) -> None:
    f = tmp_path / "bad.map"
    f.write_bytes(data)
    code, err = run_cli(["sim", "--map", str(f), "--max-ticks", "1"], capsys)
    assert_one_line_exit_2(code, err, str(f))
    assert why in err


def test_a_map_larger_than_the_limit_is_refused_before_it_is_read(tmp_path: Path, capsys) -> None:
    """A 9 MB map is refused by its size alone; --max-map-cells raises the limit."""
    f = tmp_path / "huge.map"
    side = 3000
    f.write_bytes(b"type octile\nheight %d\nwidth %d\nmap\n" % (side, side) + (b"." * side + b"\n") * side)
    assert f.stat().st_size > max_file_bytes(MAX_MAP_CELLS)
    code, err = run_cli(["sim", "--map", str(f), "--max-ticks", "1"], capsys)
    assert_one_line_exit_2(code, err, str(f))
    assert "larger than the limit" in err and "--max-map-cells" in err
    small = tmp_path / "small.map"
    small.write_bytes(b"type octile\nheight 40\nwidth 40\nmap\n" + (b"." * 40 + b"\n") * 40)
    code, err = run_cli(["sim", "--map", str(small), "--max-map-cells", "1000", "--max-ticks", "1"], capsys)
    assert_one_line_exit_2(code, err, str(small))
    assert "1600 cells" in err
    code, _ = run_cli(["sim", "--map", str(small), "--robots", "2", "--max-map-cells", "1600",
                       "--max-ticks", "1"], capsys)
    assert code in (0, 1)  # loaded: it ran (one tick)


def test_max_map_cells_must_be_positive(capsys) -> None:
    code, err = run_cli(["sim", "--max-map-cells", "0"], capsys)
    assert_one_line_exit_2(code, err, "--max-map-cells")


@FUZZ
@given(st.binary(max_size=300))
def test_arbitrary_map_bytes_are_exit_2_or_a_run(tmp_path: Path, capsys, data: bytes) -> None:
    code, err = run_cli(["sim", "--map", str(_write(tmp_path, "f.map", data)), "--max-ticks", "1"], capsys)
    _exit_2_or_run(code, err)


MAP_TEXT = st.builds(lambda h, w, rows: f"type octile\nheight {h}\nwidth {w}\nmap\n" + "\n".join(rows),
                     st.sampled_from(["2", "3", "-1", "inf", "nan", "1e3", "x", "99999999999"]),
                     st.sampled_from(["2", "3", "0", "inf", "1.5"]),
                     st.lists(st.text(alphabet=".@TGx\t é", max_size=4), max_size=4))


@FUZZ
@given(MAP_TEXT)
def test_arbitrary_map_text_is_exit_2_or_a_run(tmp_path: Path, capsys, text: str) -> None:
    code, err = run_cli(["sim", "--map", str(_write(tmp_path, "t.map", text.encode())), "--robots", "1",
                         "--max-ticks", "1"], capsys)
    _exit_2_or_run(code, err)


# --- .scen ----------------------------------------------------------------------------------

SCEN_LINE = st.lists(st.sampled_from(["0", "x.map", "4", "3", "1", "2", "-1", "inf", "nan", "1e9", "é", ""]),
                     min_size=0, max_size=10).map("\t".join)


@FUZZ
@given(st.one_of(st.binary(max_size=200),
                 st.lists(SCEN_LINE, max_size=4).map(lambda ls: ("version 1\n" + "\n".join(ls)).encode())))
def test_arbitrary_scen_files_are_exit_2_or_a_run(tmp_path: Path, capsys, data: bytes) -> None:
    m = _write(tmp_path, "g.map", GOOD_MAP.encode())
    s = _write(tmp_path, "g.scen", data)
    code, err = run_cli(["sim", "--map", str(m), "--scen", str(s), "--robots", "1", "--max-ticks", "1"], capsys)
    _exit_2_or_run(code, err)


def test_a_binary_scen_file_is_exit_2_and_one_line(tmp_path: Path, capsys) -> None:
    m = _write(tmp_path, "g.map", GOOD_MAP.encode())
    s = _write(tmp_path, "g.scen", b"version 1\n\x00\x01\x02")
    code, err = run_cli(["sim", "--map", str(m), "--scen", str(s), "--robots", "1"], capsys)
    assert_one_line_exit_2(code, err, str(s))
    assert "binary" in err


# --- TOML scenarios -------------------------------------------------------------------------

@pytest.mark.parametrize("edit, why", [
    (lambda t: t.replace("grid = 0.2", "grid = inf"), "grid"),
    (lambda t: t.replace("grid = 0.2", "grid = nan"), "grid"),
    (lambda t: t.replace("grid = 0.2", "robot_radius = -inf"), "robot_radius"),
    (lambda t: t.replace("grid = 0.2", "position_error = nan"), "position_error"),
    (lambda t: t.replace("heading = 0", "heading = inf"), "heading"),
    (lambda t: t.replace("heading = 0", "heading = nan"), "heading"),
    (lambda t: t.replace("start_cell = [0, 0]", "start = [inf, 0.0]"), "start"),
    (lambda t: t.replace("start_cell = [0, 0]", "start_cell = [nan, 0]"), "start_cell"),
    (lambda t: t.replace("start_cell = [0, 0]", "start = [1e300, 0.0]"), "start"),
    (lambda t: t.replace('name = "t"', "x = " + "[" * 5000 + "]" * 5000), "nested"),
    (lambda t: t.replace('name = "t"', 'name = "\x00"'), "binary"),
])
def test_a_bad_toml_scenario_is_exit_2_and_one_line(tmp_path: Path, capsys, edit, why: str) -> None:
    args = sim(tmp_path, "s.toml", edit(GOOD_TOML), "--scenario")
    code, err = run_cli(args, capsys)
    assert_one_line_exit_2(code, err, "s.toml")
    assert why in err


def test_a_non_utf8_toml_scenario_is_exit_2_and_one_line(tmp_path: Path, capsys) -> None:
    args = sim(tmp_path, "s.toml", GOOD_TOML.encode().replace(b'"t"', b'"\xff\xfe"'), "--scenario")
    code, err = run_cli(args, capsys)
    assert_one_line_exit_2(code, err, "s.toml")
    assert "not UTF-8" in err


def test_a_good_toml_scenario_still_runs(tmp_path: Path, capsys) -> None:
    code, _ = run_cli(sim(tmp_path, "s.toml", GOOD_TOML, "--scenario"), capsys)
    assert code in (0, 1)


TOML_VALUE = st.sampled_from(["inf", "-inf", "nan", "1e999", "0", "-1", '"x"', "true", "[1, 2]", "[inf, 0]",
                              "{a = 1}", "1979-05-27", "[[1]]", "0.2", "90"])
TOML_KEY = st.sampled_from(["grid", "robot_radius", "position_error", "map_file", "name"])
ROBOT_KEY = st.sampled_from(["start", "start_cell", "target", "target_cell", "heading", "target_heading"])


@FUZZ
@given(st.lists(st.tuples(TOML_KEY, TOML_VALUE), max_size=3, unique_by=lambda kv: kv[0]),
       st.lists(st.tuples(ROBOT_KEY, TOML_VALUE), max_size=3, unique_by=lambda kv: kv[0]))
def test_arbitrary_toml_values_are_exit_2_or_a_run(tmp_path: Path, capsys, top: list, robot: list) -> None:
    lines = [f"{k} = {v}" for k, v in top if k != "grid"] + ["map = '''\n....\n.@..\n'''"]
    lines += [f"grid = {v}" for k, v in top if k == "grid"]
    given_keys = {k for k, _ in robot}
    lines += ["[[robots]]"] + [f"{k} = {v}" for k, v in robot]
    lines += [d for k, d in (("start", "start_cell = [0, 0]"), ("target", "target_cell = [3, 1]"))
              if not given_keys & {k, f"{k}_cell"}]
    code, err = run_cli(sim(tmp_path, "f.toml", "\n".join(lines), "--scenario"), capsys)
    _exit_2_or_run(code, err)


@FUZZ
@given(st.binary(max_size=200))
def test_arbitrary_toml_bytes_are_exit_2(tmp_path: Path, capsys, data: bytes) -> None:
    code, err = run_cli(sim(tmp_path, "b.toml", data, "--scenario"), capsys)
    _exit_2_or_run(code, err)


# --- the run spec -----------------------------------------------------------------------------

def _spec_text(tmp: Path) -> str:
    return write_spec(RunSpec(load_scenario("paper-n3"), "beta", "reach", 0), tmp / "good.json").read_text()


@pytest.mark.parametrize("edit, why", [
    (lambda t: t.replace('"tick_s": 1.0', '"tick_s": NaN'), "not a finite number"),
    (lambda t: t.replace('"tick_s": 1.0', '"tick_s": 1e999'), "not finite"),
    (lambda t: t.replace('"r_d": 0.0704', '"r_d": Infinity'), "not a finite number"),
    (lambda t: json.dumps({**json.loads(t), "network": {"default": "x"}}), "bad run spec"),
    (lambda t: "[" * 100_000 + "]" * 100_000, "nested too deeply"),
    (lambda t: t.replace('"seed": 0', '"seed": "zero"'), "run spec"),
])
def test_a_bad_run_spec_is_exit_2_and_one_line(tmp_path: Path, capsys, edit, why: str) -> None:
    text = _spec_text(tmp_path)
    f = tmp_path / "bad.json"
    f.write_text(edit(text))
    assert f.read_text() != text
    code, err = run_cli(["sim", "--spec", str(f), "--max-ticks", "1"], capsys)
    assert_one_line_exit_2(code, err, str(f))
    assert why in err


@FUZZ
@given(st.data())
def test_a_run_spec_with_one_field_replaced_is_exit_2_or_a_run(tmp_path: Path, capsys, data) -> None:
    doc = json.loads(_spec_text(tmp_path))
    target = data.draw(st.sampled_from([doc, doc["scenario"], doc["scenario"]["grid"], doc["network"],
                                        doc["scenario"]["robots"][0]]))
    key = data.draw(st.sampled_from(sorted(target)))
    target[key] = data.draw(st.one_of(st.none(), st.booleans(), st.integers(), st.floats(allow_nan=False),
                                      st.text(max_size=5), st.lists(st.integers(), max_size=3),
                                      st.dictionaries(st.text(max_size=3), st.integers(), max_size=2)))
    f = _write(tmp_path, "fuzz.json", json.dumps(doc).encode())
    code, err = run_cli(["sim", "--spec", str(f), "--max-ticks", "1"], capsys)
    _exit_2_or_run(code, err)


# --- the processes themselves -------------------------------------------------------------

@pytest.mark.parametrize("option, name, data", [
    ("--map", "bin.map", b"\x00\xff" * 100),
    ("--scenario", "bin.toml", b"\xff\xfe\x00g\x00r\x00i\x00d"),
])
def test_the_fleet_process_prints_no_traceback(tmp_path: Path, option: str, name: str, data: bytes) -> None:
    f = _write(tmp_path, name, data)
    out = subprocess.run([sys.executable, "-m", "fleet.cli.main", "sim", option, str(f)],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1 and str(f) in out.stderr


def test_the_shipped_maps_are_within_the_default_limit() -> None:
    for p in MAPS_DIR.glob("*.map"):
        assert p.stat().st_size <= max_file_bytes(MAX_MAP_CELLS), p


# --- helpers ----------------------------------------------------------------------------------

def _write(tmp: Path, name: str, data: bytes) -> Path:
    f = tmp / name
    f.write_bytes(data)
    return f


def _exit_2_or_run(code: int, err: str) -> None:
    """Bad input: exit 2 with one line; good input: the run's own status (0, 1 or 3)."""
    assert "Traceback" not in err
    if code == 2:
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith(("fleet: error: ", "fleet sim: error: ")), err
    else:
        assert code in (0, 1, 3), (code, err)
