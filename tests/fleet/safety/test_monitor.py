"""The online invariant monitor detects each kind of violation, and a broken shield exits 3."""
from __future__ import annotations

from dataclasses import replace

import robot_agent.node
from fleet.cli.main import main
from fleet.safety.monitor import check_tick
from robot_agent.abstraction import intended
from robot_agent.packet import Packet


def kinds(**kw) -> list[str]:
    base = dict(tick=4, before={1: (0, 0), 2: (2, 0)}, after={1: (0, 0), 2: (2, 0)},
                announced={1: (0, 0), 2: (2, 0)}, complete={1: True, 2: True}, sent_prev={})
    base.update(kw)
    return [v.kind for v in check_tick(**base)]


def test_clean_tick_has_no_violation() -> None:
    assert kinds(after={1: (1, 0), 2: (2, 0)}, announced={1: (1, 0), 2: (2, 0)}) == []


def test_each_violation_kind() -> None:
    assert "two robots in one cell" in kinds(after={1: (1, 0), 2: (1, 0)}, announced={1: (1, 0), 2: (1, 0)})
    assert "swap" in kinds(before={1: (0, 0), 2: (1, 0)}, after={1: (1, 0), 2: (0, 0)},
                           announced={1: (1, 0), 2: (0, 0)})
    assert kinds(after={1: (1, 0), 2: (2, 0)}, announced={1: (1, 0), 2: (2, 0)},
                 complete={1: False, 2: True}) == ["translation with an incomplete inbox"]
    assert kinds(after={1: (1, 0), 2: (2, 0)}) == ["entered a cell it had not announced"]
    blocked = {2: Packet(2, 3, 3, (2, 0), 0, (2, 0), ((1, 0), (2, 0)))}
    assert kinds(after={1: (1, 0), 2: (2, 0)}, announced={1: (1, 0), 2: (2, 0)},
                 sent_prev=blocked) == ["entered a cell blocked by another robot"]


def test_a_shield_that_lets_everything_through_is_caught_and_exits_3(monkeypatch, capsys) -> None:
    real_step = robot_agent.node.step  # fleet sim drives the robot node cores

    def reckless(cfg, state, inbox, sensed, rng, *news):
        res = real_step(cfg, state, inbox, sensed, rng, *news)
        u = res.controller_input
        if u.is_translation and cfg.grid.is_free(intended(sensed, u)[0]):
            nxt = intended(sensed, u)
            return replace(res, applied=u, state=replace(res.state, cell=nxt[0], heading=nxt[1]))
        return res

    monkeypatch.setattr(robot_agent.node, "step", reckless)
    assert main(["sim", "--scenario", "paper-n3", "--max-ticks", "60"]) == 3
    assert "VIOLATION" in capsys.readouterr().out


def no_widening(monkeypatch) -> None:
    """A shield that checks only the last known cells: every memory entry is treated as fresh."""
    import robot_agent.step as core
    from robot_agent.memory import Peer, ReachView
    real = core.reach_view

    def last_known_only(grid, others, tick, memory, starts, news=None):
        view = real(grid, others, tick, memory, starts, *(() if news is None else (news,)))
        return ReachView(grid, tuple(Peer(p.robot, p.packet, 0, p.halted) for p in view.peers))

    monkeypatch.setattr(core, "reach_view", last_known_only)


def test_a_shield_that_skips_the_widening_is_caught_by_the_online_monitor(monkeypatch) -> None:
    """Under reach with heavy loss, checking only {cell, next} of stale packets lets robots enter
    cells another robot may occupy; the ledger's independent reach sets flag it."""
    from fleet.mission.scenario import load_scenario
    from fleet.runtime.sim import FleetSim
    from netem.loss import LinkSpec, LossNetwork
    sc = load_scenario("warehouse-large")
    honest = [FleetSim(sc, "beta", LossNetwork(s, LinkSpec(drop=0.6)), s).run(300) for s in range(3)]
    assert all(r.violations == [] for r in honest)
    no_widening(monkeypatch)
    found = []
    for s in range(3):
        res = FleetSim(sc, "beta", LossNetwork(s, LinkSpec(drop=0.6)), s).run(300)
        found += res.violations
    assert any(v.kind == "entered a cell in another robot's reach set" for v in found), found[:3]
