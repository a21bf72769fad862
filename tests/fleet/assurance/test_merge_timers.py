"""The merged yield timers of ``fleet check --merge-timers`` (fleet/assurance/check.py, Model._branches).

The merge is sound because (1) ``step()`` reads a yielding robot's ``aside_ticks`` only against
``yield_hold``, so timers 1..h-2 give the same results up to the successor's timer, and (2)
then every canonical state the exact search reaches, with its timer merged, is reached by the
merged search.  Both are tested on a T-junction placement where a goal-parked robot yields into
the stem and waits out its timer (exact: 32,769 classes, depth 80;
merged: 13,753, depth 25).  Sized by instance.
"""
from __future__ import annotations

import json
from collections import deque
from contextlib import ExitStack
from dataclasses import replace

import pytest

import fleet.assurance.check as check_mod
from fleet.assurance.check import (MUTANTS, SUITE_MAPS, TIMEOUT, CheckOptions, Model, check, mutant_patches,
                                   replay_trace, suite_scenario)
from fleet.assurance.quotient import M32
from fleet.cli import main as cli
from fleet.mission.scenario import RobotSpec, Scenario
from robot_agent.grid import GridMap
from robot_agent.memory import NO_NEWS
from robot_agent.step import RobotState

# MR2 is parked at its goal on the junction (1, 2); MR1 must pass it from (0, 2) to (2, 2)
YIELD_T = Scenario("t-yield", GridMap.from_rows(list(SUITE_MAPS["t-junction"])),
                   (RobotSpec(1, (0, 2), 0, (2, 2)), RobotSpec(2, (1, 2), 0, (1, 2))))


def merged(st: RobotState | None) -> RobotState | None:
    return replace(st, aside_ticks=1) if st is not None and st.yielding and st.aside_ticks >= 1 else st


def canonical_states(model: Model) -> set[int]:
    """Every canonical state the (unquotiented) model reaches: plain BFS over Model.groups."""
    key0 = model.canon(model.initial())
    seen, work = {key0}, deque([key0])
    while work:
        key = work.popleft()
        for base, plist, *_rest in model.groups(key):
            for p in plist:
                if base | p not in seen:
                    seen.add(base | p)
                    work.append(base | p)
    return seen


def content(model: Model, key: int) -> tuple:
    """A canonical state's content, independent of the model's table ids, with timers merged."""
    robots = tuple((merged(model._rs.items[(key >> model._sh_r[i]) & M32]),
                    model._sdec[(key >> model._sh_s[i]) & model._smask]) for i in model.roster)
    flight = tuple((off, r, model._pk.items[pid])
                   for off, r, pid in (model._pe.items[e] for e in model._pn.items[key & M32]))
    lm_id, *misc = model._misc.items[(key >> 32) & M32]
    return robots, flight, model._lm.items[lm_id], tuple(map(str, misc))


@pytest.mark.parametrize("rule", ["strict", "reach"])
def test_a_yield_timer_is_read_only_against_yield_hold(rule, monkeypatch):
    """Premise (1): every step() input of a yielding robot with timer 1 that the merged search
    runs gives, for every timer 1..h-2, the same results, once the successor's timer is merged."""
    calls = []
    draws = Model._draws

    def spy(self, i, st, got, sensed, news):
        if st.yielding and st.aside_ticks == 1:
            calls.append((self, i, st, tuple(got), sensed, news))
        return draws(self, i, st, got, sensed, news)

    monkeypatch.setattr(Model, "_draws", spy)
    check(YIELD_T, CheckOptions(shield="beta", completeness=rule, liveness=False, merge_timers=True))
    monkeypatch.undo()
    assert len(calls) > 20  # the instance does make robots wait out a yield

    def results(model, i, st, got, sensed, news):
        return [(s, replace(r, state=merged(r.state))) for s, r in model._draws(i, st, list(got), sensed, news)]

    hold = calls[0][0].cfgs[2].yield_hold
    expired = 0
    for model, i, st, got, sensed, news in calls[:60]:
        ref = results(model, i, st, got, sensed, news)
        for a in range(2, hold - 1):
            assert results(model, i, replace(st, aside_ticks=a), got, sensed, news) == ref, (st, a)
        last = model._draws(i, replace(st, aside_ticks=hold - 1), list(got), sensed, news)
        expired += any(not r.state.yielding for _s, r in last)
    assert expired  # timer h-1 expires: the second branch set of Model._branches is not empty


@pytest.mark.parametrize("rule", ["strict", "reach"])
def test_every_exactly_reached_state_is_reached_with_merged_timers(rule):
    """(2): the canonical states of the exact search, timers merged, are among the merged search's."""
    exact = Model(YIELD_T, CheckOptions(shield="beta", completeness=rule, lookahead=False))
    over = Model(YIELD_T, CheckOptions(shield="beta", completeness=rule, lookahead=False, merge_timers=True))
    states = canonical_states(exact)
    img = {content(exact, k) for k in states}
    have = {content(over, k) for k in canonical_states(over)}
    assert img <= have
    # measured: under strict the merge adds no state here, it only merges; under reach an early
    # expiry (the over-approximation) reaches states the exact search does not
    assert (img == have) == (rule == "strict")
    assert len(states) > 2 * len(have)  # and it does merge (30 timer values into 2)
    assert any(rs is not None and rs.yielding and rs.aside_ticks > 1 for rs in exact._rs.items)


def test_the_merged_search_is_smaller_and_pinned():
    ex = check(YIELD_T, CheckOptions(shield="beta", completeness="strict", liveness=False))
    mt = check(YIELD_T, CheckOptions(shield="beta", completeness="strict", merge_timers=True))
    assert (ex.states, ex.depth, ex.complete, ex.violation) == (32769, 80, True, None)
    assert (mt.states, mt.depth, mt.complete, mt.violation) == (13753, 25, True, None)
    assert mt.method == "merged timers" and mt.liveness is False and mt.exit_status == 0
    assert mt.summary()["stuck_states"] is None  # an over-approximation reports no liveness


def test_without_yields_the_merged_search_is_the_exact_one():
    for rule in ("strict", "reach"):
        a = check(suite_scenario("2x2", 2), CheckOptions(shield="beta", completeness=rule, liveness=False))
        b = check(suite_scenario("2x2", 2), CheckOptions(shield="beta", completeness=rule, merge_timers=True))
        assert (a.states, a.edges, a.transitions, a.depth) == (b.states, b.edges, b.transitions, b.depth)


@pytest.mark.parametrize("mutant", MUTANTS)
def test_every_mutant_is_refuted_through_the_exact_search(mutant):
    """A violation of the merged model is re-checked exactly: the mutants' counterexamples are
    the real shortest ones and replay concretely."""
    rule = "strict" if mutant == "no-completeness" else "reach"
    sc = suite_scenario("3x3-centre", 2)
    opts = CheckOptions(shield="beta", completeness=rule, mutant=mutant, merge_timers=True)
    r = check(sc, opts)
    plain = check(sc, replace(opts, merge_timers=False, liveness=False))
    assert r.violation is not None and r.method == "merged timers, then explicit"
    assert "merged timers" in r.abstract_violation and r.exit_status == 3
    assert len(r.violation_trace) == len(plain.violation_trace) and str(r.violation) == str(plain.violation)
    with ExitStack() as stack:
        for p in mutant_patches(mutant):
            stack.enter_context(p)
        assert replay_trace(sc, replace(opts, merge_timers=False), r.violation_trace)[-1].violations


def test_an_unconfirmed_merged_violation_is_inconclusive(monkeypatch):
    """If the exact search cannot confirm a merged-model violation, the verdict is 1, never 0."""
    real = check_mod._search

    def cut_exact(sc, opts, progress=None):
        res = real(sc, opts, progress)
        if not opts.merge_timers:
            res.violation, res.complete = None, False
        return res

    monkeypatch.setattr(check_mod, "_search", cut_exact)
    r = check(suite_scenario("3x3-centre", 2), CheckOptions(shield="beta", mutant="no-widening", merge_timers=True))
    assert r.violation is None and not r.complete and r.exit_status == 1
    assert r.abstract_violation.startswith("tick ")


def test_cli_merge_timers(capsys, tmp_path):
    assert cli.main(["check", "--scenario", "2x2", "--shield", "beta", "--merge-timers", "--json"]) == 0
    rows = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    assert rows[0]["method"] == "merged timers" and rows[0]["stuck_states"] is None and rows[0]["complete"]
    assert cli.main(["check", "--scenario", "2x2", "--shield", "beta", "--merge-timers"]) == 0
    out = capsys.readouterr().out
    assert "merged yield timers: safety only" in out and "liveness not computed" in out
    cx = tmp_path / "cx.mcap"
    assert cli.main(["check", "--scenario", "3x3-centre", "--merge-timers", "--mutant", "no-widening",
                     "--counterexample", str(cx)]) == 3
    assert "merged-timer over-approximation found tick" in capsys.readouterr().out
    assert cli.main(["verify", str(cx)]) == 3
    assert cli.main(["check", "--scenario", "2x2", "--robots", "3", "--pairwise", "--merge-timers"]) == 0
    assert "liveness not computed (--pairwise, merged yield timers)" in capsys.readouterr().out


def test_timeout_marks_the_expiring_branches():
    """A yielding robot with the merged timer 1: its branches with the TIMEOUT prefix are those of
    timer h-1, and end the yield; the others keep it (a strict robot with no inbox still waits)."""
    model = Model(YIELD_T, CheckOptions(shield="beta", completeness="strict", merge_timers=True))
    st = RobotState(tick=5, cell=(1, 1), heading=3, yielding=True, aside_ticks=1)
    out = model._branches(2, st, [], st.state, NO_NEWS)
    assert {s[:1] == (TIMEOUT,) for s, _r in out} == {True, False}
    assert all(r.state.yielding == (s[:1] != (TIMEOUT,)) for s, r in out)
    exact = Model(YIELD_T, CheckOptions(shield="beta", completeness="strict"))
    assert all(s[:1] != (TIMEOUT,) for s, _r in exact._branches(2, st, [], st.state, NO_NEWS))
