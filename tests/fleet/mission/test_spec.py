"""The run spec: one serialized document stands for every run option, for every component."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fleet.cli.main import main
from fleet.mission.options import network_from_args, scenario_from_args
from fleet.mission.scenario import load_scenario
from fleet.mission.spec import RunSpec, load_spec, parse_spec, write_spec
from fleet.wire.errors import UserError
from netem.loss import LinkSpec, LossNetwork


def a_spec(name: str = "paper-n3", **kw) -> RunSpec:
    net = LossNetwork(7, LinkSpec(drop=0.2, delay_s=0.5, jitter_s=0.7))
    net.set_link(2, 1, LinkSpec(drop=1.0))
    base = dict(shield="alpha", completeness="strict", seed=7, network=net.describe(), max_ticks=99,
                realtime=True, tick_s=0.25, connect=("tcp/127.0.0.1:7501",), prefix="asf/spec1")
    base.update(kw)
    return RunSpec(load_scenario(name), **base)


@settings(max_examples=30, deadline=None)
@given(name=st.sampled_from(["paper-n3", "paper-n4", "narrow-passage", "warehouse-large"]),
       seed=st.integers(0, 2**31), shield=st.sampled_from(["alpha", "beta"]),
       rule=st.sampled_from(["reach", "strict"]), tick=st.floats(0.01, 10))
def test_a_spec_round_trips(name, seed, shield, rule, tick) -> None:
    spec = a_spec(name, seed=seed, shield=shield, completeness=rule, tick_s=tick)
    back = parse_spec(spec.to_json(), "spec")
    assert back == spec
    assert back.scenario.grid.rows() == spec.scenario.grid.rows()
    assert back.network_model().describe() == spec.network_model().describe()


def test_every_component_parser_takes_its_run_from_the_spec(tmp_path) -> None:
    from netem.relay import build_parser as relay_parser
    from robot_agent.process import build_parser as robot_parser
    from world_sim.process import build_parser as world_parser
    spec = a_spec()
    path = str(write_spec(spec, tmp_path / "run-spec.json"))
    assert (tmp_path / "run-spec.json").stat().st_mode & 0o777 == 0o600
    for parser, extra in ((robot_parser, ["--id", "2"]), (relay_parser, []), (world_parser, ["--world", "kinematic"])):
        args = parser().parse_args(["--spec", path, *extra])
        assert scenario_from_args(args) == spec.scenario
        assert (args.shield, args.completeness, args.seed, args.max_ticks) == ("alpha", "strict", 7, 99)
        assert (args.connect, args.prefix, args.realtime, args.tick_s) == (["tcp/127.0.0.1:7501"], "asf/spec1",
                                                                          True, 0.25)
        assert network_from_args(args, spec.scenario).describe() == spec.network_model().describe()


def test_fleet_sim_runs_from_a_spec_as_from_its_options(tmp_path, capsys) -> None:
    spec = RunSpec(load_scenario("paper-n4"), "beta", "reach", 3,
                   LossNetwork(3, LinkSpec(drop=0.2)).describe())
    path = str(write_spec(spec, tmp_path / "s.json"))
    assert main(["sim", "--spec", path, "--json"]) == 0
    from_spec = json.loads(capsys.readouterr().out)
    assert main(["sim", "--scenario", "paper-n4", "--drop", "0.2", "--seed", "3", "--json"]) == 0
    assert from_spec == json.loads(capsys.readouterr().out)


@pytest.mark.parametrize("content, what", [
    (b"\xff\xfe\x00binary", "not UTF-8"),
    (b"{not json", "not a run spec"),
    (b'{"v": 9}', "version"),
    (b'{"v": 1}', "missing"),
])
def test_a_bad_spec_file_is_a_user_error_naming_the_file(tmp_path, content, what) -> None:
    p = tmp_path / "bad.json"
    p.write_bytes(content)
    with pytest.raises(UserError, match=what) as exc:
        load_spec(str(p))
    assert str(p) in str(exc.value)


def test_a_component_given_a_bad_spec_exits_2_without_a_traceback(tmp_path) -> None:
    p = tmp_path / "bad.json"
    p.write_text('{"v": 1, "shield": "beta"}')
    r = subprocess.run([sys.executable, "-m", "robot_agent", "--spec", str(p), "--id", "1"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and str(p) in r.stderr and "Traceback" not in r.stderr


def test_fleet_spec_writes_what_components_read(tmp_path, capsys) -> None:
    out = tmp_path / "run.json"
    assert main(["spec", "--scenario", "paper-n3", "--drop", "0.1", "--link", "2:1=1.0", "--completeness",
                 "strict", "--connect", "tcp/127.0.0.1:7600", "--prefix", "asf/site1", "--out", str(out)]) == 0
    spec = load_spec(str(out))
    assert spec.scenario == load_scenario("paper-n3") and spec.completeness == "strict"
    assert spec.network["links"]["2:1"]["drop"] == 1.0 and spec.network["default"]["drop"] == 0.1
    assert (spec.connect, spec.prefix) == (("tcp/127.0.0.1:7600",), "asf/site1")
    assert main(["spec", "--connect", "nope", "--prefix", "asf/x", "--out", str(out)]) == 2
    assert "--connect" in capsys.readouterr().err


@pytest.mark.parametrize("e", [-1.0, float("inf")])
def test_a_spec_with_a_negative_or_infinite_position_error_is_a_user_error(e: float) -> None:
    """The TOML reader checked ``position_error``; a run spec reached the world with e = -1 and
    raised there (found by the loader fuzz test): the shared validation now checks it."""
    doc = json.loads(a_spec("paper-n3").to_json())
    doc["scenario"]["e"] = e
    with pytest.raises(UserError, match="position_error"):
        parse_spec(json.dumps(doc), "spec")


@pytest.mark.parametrize("bad", [[0], [1, 2, 3], 5, "ab"])
def test_a_spec_whose_grid_origin_is_not_a_pair_is_a_user_error(bad) -> None:
    """Found by the loader fuzz test: ``origin = [0]`` built a grid that raised IndexError in
    the world; an origin is read like a cell, a pair of integers."""
    doc = json.loads(a_spec("paper-n3").to_json())
    doc["scenario"]["grid"]["origin"] = bad
    with pytest.raises(UserError, match="bad scenario"):
        parse_spec(json.dumps(doc), "spec")
