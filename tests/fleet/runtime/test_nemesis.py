"""The nemesis (fleet.runtime.nemesis), small: 6 robots, 3 faults, a few dozen attack messages.

Two real ``fleet run --world kinematic --completeness reach --restart on-failure --record`` runs
under a seeded schedule: once with the attacker holding robot K's identity on the locked-down bus
(mutual TLS; the router's ACL confines it to robot K's keys), once as a stranger on ``--open-bus``
(only the payload authentication stops it); both replay messages of one earlier run.  Each must
end with 0 violations, every robot not stopped for good home, every attack message counted by
every receiver of its key exactly under its reason (a replay as ``replay`` where the receiver took
the original, as ``stale`` where it was restarted after it; one accepted as fresh fails), no death the nemesis did not cause, no recording tick lost
beyond the recorder's restarts, a recording ``fleet verify`` accepts, and no process left.  The
schedule itself is checked as a pure function with hypothesis.
"""
from __future__ import annotations

from collections import Counter

import pytest
from hypothesis import given
from hypothesis import strategies as st
from tap import processes_mentioning

from fleet.runtime.nemesis import (BACK_TICKS, SERVICES, AttackStep, FaultStep, Heard, Ledger, Nemesis, Options,
                                   attack_keys, capture_previous_run, plan, receivers_of)
from fleet.wire import auth, keys

ROBOTS = list(range(1, 7))


@given(st.integers(0, 2**32), st.integers(0, 8), st.integers(0, 80), st.sampled_from([None, 1, 2, 3]))
def test_the_schedule_is_seeded_and_never_touches_the_world(seed: int, faults: int, attacks: int, insider) -> None:
    steps = plan(seed, ROBOTS, faults, attacks, insider)
    assert steps == plan(seed, ROBOTS, faults, attacks, insider)
    fs = [s for s in steps if isinstance(s, FaultStep)]
    assert all(f.target in SERVICES or f.target in {f"robot-{r}" for r in ROBOTS} for f in fs)
    assert all(f.kind == "kill" or f.target.startswith("robot-") for f in fs)  # only robots freeze or stop
    kills = Counter(f.target for f in fs if f.kind == "kill")
    assert max(kills.values(), default=0) <= 2  # under the restart limit (3 in the window)
    stopped = [i for i, f in enumerate(fs) if f.kind == "term"]
    assert all(f.target != fs[i].target for i in stopped for f in fs[i + 1:])  # nothing after a stop
    bursts = [s for s in steps if isinstance(s, AttackStep)]
    assert sum(b.count for b in bursts) == attacks and len(fs) == faults
    assert all(b.count <= 2 for b in bursts if b.kind == "oversized")
    assert all(1 <= f.tick <= 2 for f in fs) and all(0 <= b.tick <= 1 for b in bursts)
    if faults >= 6:   # every kind of fault at least once
        assert {(f.kind, f.target.split("-")[0]) for f in fs} == {
            ("kill", "robot"), ("kill", "relay"), ("kill", "recorder"), ("kill", "router"), ("freeze", "robot"),
            ("term", "robot")}
    assert all(b.key in attack_keys(ROBOTS) for b in bursts)
    assert all(keys.topic_of("", b.key) in (keys.PACKET, keys.COMMAND, keys.DELIVERY)
               for b in bursts if b.kind == "oversized")  # no robot hears 9 MiB messages


def test_a_ledger_is_exact_and_bounds_only_the_last_ticks_and_a_recorder_predecessor() -> None:
    led = Ledger()
    assert receivers_of("robot/2/packet", ROBOTS) == ("relay", "world", "recorder")
    led.add({"relay": "bad-mac", "world": "bad-mac"})
    assert led.check("relay", {"bad-mac": 1}) is None
    assert led.check("relay", {}) == "relay: bad-mac counted 0, expected 1"
    assert led.check("relay", {"bad-mac": 1, "replay": 1}) is not None   # a replay it was not sent
    led.add({"relay": "replay", "world": "stale"})   # one replay: the relay took the original, not the world
    assert led.check("relay", {"bad-mac": 1}) == "relay: replay counted 0, expected 1"  # accepted: a failure
    assert led.check("world", {"bad-mac": 1, "stale": 1}) is None
    led.add({"relay": "malformed"}, late=True)      # fired in the last ticks: it may not have been counted
    assert led.check("relay", {"bad-mac": 1, "replay": 1}) is None
    assert led.check("relay", {"bad-mac": 1, "replay": 1, "malformed": 1}) is None
    led.past["recorder"] = Counter({"wrong-run": 2})  # what a killed recorder's incarnations were sent
    assert led.check("recorder", {"wrong-run": 1}) is None and led.check("recorder", {"wrong-run": 3}) is not None


def test_a_replay_is_expected_as_replay_or_stale_only_where_the_fate_is_certain(tmp_path) -> None:
    """A receiver up since the start took every original (replay); one restarted after a kill at
    tick 40 counts an original sealed before tick 40 - slack - 1 as stale (its gate's floor), one
    heard BACK_TICKS after its new token as replay; anything in between, or heard while it was
    frozen or the router down, is uncertain and never chosen."""
    nem = Nemesis(Options(robots=6), tmp_path)
    nem.deaths["relay"], nem.ups["relay"] = (100.0, 40), (110.0, 41)
    nem.blind.append(("robot-3", 200.0, 210.0))
    h = lambda at, tick, sealed: Heard(b"", at, tick, sealed)  # noqa: E731
    assert nem._fate("world", h(50.0, 20, 20)) == "replay"
    assert nem._fate("relay", h(50.0, 20, 20)) == "stale"
    assert nem._fate("relay", h(99.0, 39, 39 - auth.SYNC_SLACK_TICKS)) is None    # near the kill: at the floor
    assert nem._fate("relay", h(111.0, 41 + BACK_TICKS, 43)) == "replay"
    assert nem._fate("relay", h(111.0, 41, 41)) is None                          # it may not have heard the world yet
    assert nem._fate("robot-3", h(205.0, 60, 60)) is None and nem._fate("robot-2", h(205.0, 60, 60)) == "replay"


@pytest.fixture(scope="module")
def previous(tmp_path_factory) -> dict[str, bytes]:
    got = capture_previous_run(tmp_path_factory.mktemp("previous"))
    assert keys.TICK in got and "robot/1/packet" in got  # a whole earlier run's worth
    return got


@pytest.mark.parametrize("open_bus", [False, True], ids=["insider-tls", "stranger-open-bus"])
def test_a_seeded_nemesis_finds_no_violation_and_every_attack_counted(tmp_path, previous, open_bus) -> None:
    opts = Options(robots=6, seed=29, faults=3, attacks=40, open_bus=open_bus, restart_window=20.0,
                   run_timeout=900.0, mission="random")   # seed 29: freeze robot-3, kill robot-3, kill the relay
    nem = Nemesis(opts, tmp_path, previous)
    r = nem.run()
    d = r.as_dict()
    assert r.summary is not None, r.stderr
    assert r.violations == 0, r.summary["violations"]
    assert [(f.kind, f.target) for f in r.injected] == [("freeze", "robot-3"), ("kill", "robot-3"),
                                                        ("kill", "relay")], d
    assert d["attacks_total"] == 40, d
    assert r.mismatches() == [], (r.mismatches(), d["rejected"])
    sent = sum(sum(c.values()) for c in r.ledger.exact.values())
    assert sent >= 40 // 2  # most shots reached a receiver and were checked exactly
    assert r.unexplained() == [], r.unexplained()       # no node died of a message
    assert r.unarrived() == [] and r.summary["collisions"] == 0
    assert all(f.detected is not None and f.detected >= f.tick for f in r.injected if f.kind != "term")
    assert r.gaps["beyond"] == [] and r.verified[0] == 0, r.verified
    assert (d["denied_by_acl"] > 0) == (not open_bus)   # only an insider is stopped at the router
    assert r.ok
    assert processes_mentioning(nem.prefix) == []


@pytest.mark.parametrize("seed", [1, 2])
def test_the_far_mission_is_a_valid_scenario_whose_robots_all_drive_far(tmp_path, seed) -> None:
    from fleet.mission.scenario import from_mapf, largest_component
    from fleet.runtime.nemesis import _distances, far_scen
    path = tmp_path / "far.scen"
    path.write_text(far_scen("random-32-32-20.map", 16, seed))
    assert far_scen("random-32-32-20.map", 16, seed) == path.read_text()   # seeded
    sc = from_mapf("random-32-32-20.map", str(path), 16)                    # validated as fleet run loads it
    comp = largest_component(sc.grid)
    for r in sc.robots:
        dist = _distances(r.start, comp)
        assert dist[r.target] >= 0.8 * max(dist.values())
