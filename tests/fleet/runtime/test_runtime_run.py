"""``fleet run``: the multi-process fleet over Zenoh on localhost (slow: real processes).

Every test checks that no process of its run is left afterwards (PIDs from the summary, and
any process naming the run's prefix, looked up in /proc).  Timeouts are failure guards only.
"""
from __future__ import annotations

import argparse

import pytest
from tap import alive_pids, new_prefix, processes_mentioning, run_fleet

from fleet.mission.options import add_scenario_args, network_from_args, scenario_from_args
from fleet.mission.results import default_max_ticks
from fleet.mission.scenario import MAPS_DIR as MAPS
from fleet.mission.scenario import load_scenario
from fleet.runtime.sim import FleetSim

R_D = load_scenario("paper-n3").r_d


def fleet_run(*args: str, expect: int | None = None) -> dict:
    prefix = new_prefix("run")
    r = run_fleet(["run", *args, "--prefix", prefix, "--json"])
    assert r.summary is not None, f"no summary (exit {r.returncode}):\n{r.stderr}"
    if expect is not None:
        assert r.returncode == expect, r.stderr
    assert_no_leftovers(r.summary, prefix)
    return r.summary


def assert_no_leftovers(summary: dict, prefix: str) -> None:
    assert alive_pids(list(summary["pids"].values())) == []
    assert processes_mentioning(prefix) == []


def sim_result(*args: str):
    """``fleet sim`` with the same options (its ``--tick-s`` 1 s is the relay's deadline)."""
    p = argparse.ArgumentParser()
    add_scenario_args(p)
    a = p.parse_args(list(args))
    sc = scenario_from_args(a)
    return FleetSim(sc, a.shield, network_from_args(a, sc, deadline_s=1.0), a.seed,
                    completeness=a.completeness).run(default_max_ticks(sc))


@pytest.mark.parametrize("scenario", ["paper-n3", "paper-n4"])
@pytest.mark.parametrize("drop", ["0", "0.2"])
def test_physics_beta_every_robot_arrives_safely(scenario: str, drop: str) -> None:
    s = fleet_run("--scenario", scenario, "--shield", "beta", "--drop", drop, "--world", "physics",
                  expect=0)
    n = int(scenario[-1])
    assert s["world"] == "physics" and s["robots"] == n
    assert s["all_arrived"] and s["arrived"] == [True] * n
    assert s["collisions"] == 0 and s["violations"] == []
    assert s["min_distance_m"] >= 2 * R_D
    assert set(s["pids"]) == {"router", "world", "relay", *(f"robot-{i}" for i in range(1, n + 1))}
    if drop != "0":
        assert s["packets_dropped"] > 0


def test_alpha_reproduces_the_section_vb_deadlock() -> None:
    s = fleet_run("--scenario", "paper-n3", "--shield", "alpha", expect=1)
    assert s["deadlock"] and not s["all_arrived"] and s["arrived"] == [True, False, False]
    assert s["collisions"] == 0
    final = s["final"]
    assert final["2"]["cell"] == [5, 4] and final["3"]["cell"] == [5, 2]
    assert final["2"]["next_cell"] == [5, 3] and final["3"]["next_cell"] == [5, 3]


@pytest.mark.parametrize("args", [
    ("--scenario", "paper-n3", "--drop", "0.3", "--completeness", "reach"),
    ("--scenario", "paper-n3", "--drop", "0.3", "--completeness", "strict"),
    ("--scenario", "paper-n4", "--drop", "0.2", "--seed", "3"),
    ("--scenario", "paper-n4", "--ge", "0.1,0.3,0.9,0.0", "--duplicate", "0.1", "--seed", "7",
     "--completeness", "strict"),
    ("--scenario", "paper-n3", "--shield", "alpha"),
], ids=["n3-drop0.3-reach", "n3-drop0.3-strict", "n4-drop0.2", "n4-ge-dup-strict", "n3-alpha"])
def test_kinematic_lockstep_gives_the_cell_trajectories_of_fleet_sim(args) -> None:
    s = fleet_run(*args, "--world", "kinematic")
    assert_same_run_as_fleet_sim(s, sim_result(*args))


def assert_same_run_as_fleet_sim(s: dict, ref) -> None:
    """Same cell paths, overrides, packet fates and end verdict as ``fleet sim``."""
    assert {int(i): [tuple(c) for c in p] for i, p in s["paths"].items()} == ref.paths
    ref_summary = ref.summary()
    for k in ("ticks", "arrived", "deadlock", "stalled", "completeness", "full_knowledge",
              "shield_overrides", "avoidance_trajectories", "packets_sent", "packets_dropped",
              "packets_late", "makespan", "sum_of_costs", "collisions"):
        assert s[k] == ref_summary[k], k


def test_late_packets_under_reach_arrive_at_a_later_tick_as_in_fleet_sim() -> None:
    """--delay 0.8 --jitter 0.4 with 1 s ticks: about half the packets miss their tick; under
    reach the relay keeps them for a later inbox (none is lost) and the run is fleet sim's."""
    args = ("--scenario", "paper-n3", "--delay", "0.8", "--jitter", "0.4", "--completeness", "reach")
    s = fleet_run(*args, "--world", "kinematic", expect=0)
    assert 0.3 < s["packets_late"] / s["packets_sent"] < 0.7
    assert s["packets_dropped"] == 0 and s["full_knowledge"] < 1
    assert_same_run_as_fleet_sim(s, sim_result(*args))


def test_a_link_cut_from_the_start_keeps_robot_1_in_place() -> None:
    """The paper's completeness contract (under reach robot 1 may move on 2's growing reach set)."""
    s = fleet_run("--scenario", "paper-n3", "--world", "kinematic", "--link", "2:1=1.0",
                  "--completeness", "strict", "--max-ticks", "60", expect=1)
    start = load_scenario("paper-n3").robots[0].start
    assert s["paths"]["1"] == [list(start)]
    assert s["collisions"] == 0 and s["ticks"] == 60
    assert s["packets_dropped"] >= 60  # every 2 -> 1 packet


def test_no_arguments_means_fleet_run_of_the_default_scenario(monkeypatch) -> None:
    import fleet.cli.cmd_run
    from fleet.cli.main import main
    seen = []
    monkeypatch.setattr(fleet.cli.cmd_run, "cmd_run", lambda a: seen.append(a) or 0)
    assert main([]) == 0
    assert seen and seen[0].command == "run" and seen[0].scenario is None
    assert seen[0].world == "physics" and not seen[0].realtime


def test_32_robot_processes_on_random_32_32_20_complete_safely() -> None:
    """Issue 5: the multi-process runtime at scale, same cells as fleet sim (kinematic, lock-step)."""
    args = ("--map", str(MAPS / "random-32-32-20.map"), "--scen", str(MAPS / "random-32-32-20-random-1.scen"),
            "--robots", "32")
    s = fleet_run(*args, "--world", "kinematic")
    assert s["collisions"] == 0 and s["robots"] == 32 and len(s["pids"]) >= 34
    ref = sim_result(*args)
    assert s["all_arrived"] == ref.all_arrived and s["ticks"] == ref.ticks
    assert {int(k): [tuple(c) for c in v] for k, v in s["paths"].items()} == ref.paths
