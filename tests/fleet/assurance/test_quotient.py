"""The one-tick lookahead quotient (fleet/assurance/quotient.py): exact, tested as a quotient.

Sized by instance: every search here is on a 2x2, 2x3, T-junction or pocket map with at most a
few thousand states.
"""
from __future__ import annotations

import random
from collections import deque
from contextlib import ExitStack

import pytest

from fleet.assurance.check import MUTANTS, CheckOptions, Model, check, mutant_patches, replay_trace, suite_scenario
from fleet.assurance.quotient import Quotient
from fleet.cli import main as cli
from tests.fleet.assurance.test_check import _brute_force


def _graph(space, key0: int, limit: int = 10 ** 6) -> dict[int, set[tuple[int, bool]]]:
    """Every key reachable from ``key0`` in ``space`` (a Model or a Quotient), with its
    successors and whether the resolution violates an invariant."""
    succ: dict[int, set[tuple[int, bool]]] = {}
    todo = deque([key0])
    seen = {key0}
    while todo:
        k = todo.popleft()
        out = succ[k] = set()
        for base, plist, _mult, viols, _goal, _meta in space.groups(k):
            for p in plist:
                out.add((base | p, bool(viols)))
                if base | p not in seen:
                    assert len(seen) < limit, "instance too large for this test"
                    seen.add(base | p)
                    todo.append(base | p)
    return succ


def _stuck(succ: dict[int, set[tuple[int, bool]]], goal) -> set[int]:
    """The keys from which no path reaches a goal key."""
    pred: dict[int, list[int]] = {k: [] for k in succ}
    for k, out in succ.items():
        for t, _v in out:
            pred[t].append(k)
    can = {k for k in succ if goal(k)}
    todo = deque(can)
    while todo:
        for p in pred[todo.popleft()]:
            if p not in can:
                can.add(p)
                todo.append(p)
    return set(succ) - can


INSTANCES = [("2x2", "alpha", "strict", 0), ("2x2", "beta", "strict", 0), ("2x2", "beta", "reach", 0),
             ("pocket", "beta", "strict", 0), ("t-junction", "beta", "reach", 1), ("2x3", "alpha", "reach", 2)]


@pytest.mark.parametrize("name,shield,rule,late", INSTANCES)
def test_classes_are_the_quotient_of_the_states(name, shield, rule, late):
    """On complete instances: the classes reached are exactly the images of the states reached,
    each state's successors map onto its class's successors (with the same violation flags),
    and a state cannot reach the goal exactly when its class cannot."""
    model = Model(suite_scenario(name, 2), CheckOptions(shield=shield, completeness=rule, max_late=late))
    quot = Quotient(model)
    key0 = model.canon(model.initial())
    states = _graph(model, key0)
    classes = _graph(quot, quot.class_of(key0))
    image = {k: quot.class_of(k) for k in states}
    assert set(image.values()) == set(classes)
    assert len(classes) < len(states)  # the quotient merges states
    for k, out in states.items():
        assert {(image[t], v) for t, v in out} == classes[image[k]]
    stuck_s = _stuck(states, lambda k: model.at_goal(model.decanon(k)))
    stuck_c = _stuck(classes, quot.at_goal)
    assert {image[k] for k in stuck_s} == stuck_c
    assert not {image[k] for k in set(states) - stuck_s} & stuck_c


def _concrete(model: Model, depth: int, cap: int):
    """Concrete joint states (absolute ticks) by breadth-first expansion of the unfactored tick."""
    layer, out = [model.initial()], []
    for _ in range(depth):
        out.extend(layer)
        nxt = [o.joint for j in layer for o in model.successors(j)]
        random.Random(len(nxt)).shuffle(nxt)
        layer = nxt[:cap]
    return out + layer


@pytest.mark.parametrize("name,shield,rule,late,mutant", [
    ("2x2", "beta", "reach", 1, None), ("2x2", "beta", "strict", 0, None), ("2x3", "beta", "reach", 0, None),
    ("2x3", "beta", "reach", 0, "no-widening"), ("2x3", "beta", "strict", 0, "ignore-next")])
def test_one_class_identical_futures(name, shield, rule, late, mutant):
    """Concrete states of one class, reached at different ticks and with different canonical
    forms, have the same successor classes with the same violations (resolution by resolution
    of the unfactored tick), the ones the class's own expansion gives; and as many resolutions."""
    model = Model(suite_scenario(name, 2), CheckOptions(shield=shield, completeness=rule, max_late=late,
                                                        mutant=mutant))
    quot = Quotient(model)
    with ExitStack() as stack:
        for p in mutant_patches(mutant):
            stack.enter_context(p)
        groups: dict[int, list] = {}
        for j in _concrete(model, 5, 400):
            groups.setdefault(quot.class_of_joint(j), []).append(j)
        merged = 0
        for cls, js in groups.items():
            expect = set()
            resolutions = 0
            for _b, plist, mult, viols, _g, _m in quot.groups(cls):
                expect |= {(c, bool(viols)) for c in plist}
                resolutions += mult * len(plist)
            for j in js[:3]:
                outs = list(model.successors(j))
                assert {(quot.class_of_joint(o.joint), bool(o.violations)) for o in outs} == expect
                assert len(outs) == resolutions
            merged += len({model.canon(j) for j in js}) > 1
    assert merged >= 5  # distinct canonical states did share a class


MUTANT_RUNS = [("no-commitment", "2x2", "strict"), ("no-completeness", "2x3", "strict"),
               ("no-widening", "2x3", "reach"), ("ignore-next", "2x3", "reach")]


@pytest.mark.parametrize("mutant,name,rule", MUTANT_RUNS)
def test_mutant_counterexamples_are_as_short(mutant, name, rule):
    """The quotient keeps shortest counterexamples shortest (a violating path projects to the
    classes and every class path lifts to concrete states), and its trace replays."""
    sc = suite_scenario(name, 2)
    opts = CheckOptions(shield="beta", completeness=rule, mutant=mutant)
    a = check(sc, opts)
    b = check(sc, CheckOptions(shield="beta", completeness=rule, mutant=mutant, lookahead=False))
    assert a.lookahead and not b.lookahead
    assert a.exit_status == b.exit_status == 3
    assert len(a.violation_trace) == len(b.violation_trace)
    outs = replay_trace(sc, opts, a.violation_trace)
    assert outs[-1].violations and not any(o.violations for o in outs[:-1])


def test_every_mutant_is_searched_with_the_quotient():
    assert {m for m, _n, _r in MUTANT_RUNS} == set(MUTANTS)


def test_brute_force_agrees_with_the_classes():
    """The classes within 4 ticks are the images of the brute-force concrete states (plain nested
    loops, no canonical forms): the class search counts them exactly."""
    sc = suite_scenario("2x2", 2)
    model = Model(sc, CheckOptions(shield="alpha", completeness="strict"))
    quot = Quotient(model)
    image = {quot.class_of_joint(j) for j in _brute_force(sc, 4)}
    r = check(sc, CheckOptions(shield="alpha", completeness="strict", max_depth=4, liveness=False))
    assert r.lookahead and r.states == len(image)


def test_class_counts():
    """Pinned class counts (the canonical-state counts are pinned in test_check.py)."""
    got = {}
    for name, shield, rule in [("2x2", "alpha", "strict"), ("2x2", "beta", "strict"), ("2x2", "alpha", "reach"),
                               ("pocket", "beta", "strict")]:
        r = check(suite_scenario(name, 2), CheckOptions(shield=shield, completeness=rule))
        assert r.complete and r.violation is None and r.lookahead
        got[(name, shield, rule)] = (r.states, r.transitions, r.depth, r.goal_states, r.stuck_states)
    assert got == {("2x2", "alpha", "strict"): (191, 842, 7, 1, 0),
                   ("2x2", "beta", "strict"): (1501, 9244, 10, 60, 0),
                   ("2x2", "alpha", "reach"): (253, 1126, 7, 13, 0),
                   ("pocket", "beta", "strict"): (2750, 16409, 16, 32, 147)}


def test_stuck_trace_from_the_classes_replays():
    sc = suite_scenario("pocket", 2)
    opts = CheckOptions(shield="beta", completeness="strict")
    r = check(sc, opts)
    assert r.stuck_states and r.stuck_trace
    outs = replay_trace(sc, opts, r.stuck_trace)
    assert len(outs) == len(r.stuck_trace) and not any(o.violations for o in outs)


def test_halts_search_states_not_classes():
    r = check(suite_scenario("2x2", 2), CheckOptions(shield="alpha", completeness="reach", halts=True))
    assert not r.lookahead and r.complete and r.violation is None


def test_cli_reports_classes(capsys):
    assert cli.main(["check", "--scenario", "2x2", "--shield", "alpha", "--completeness", "strict"]) == 0
    assert "2x2-n2: safe  states 191 (lookahead classes)  transitions 842" in capsys.readouterr().out


@pytest.mark.parametrize("name,robots,shield,rule,limit", [("2x2", 2, "beta", "reach", None),
                                                          ("pocket", 2, "beta", "strict", None),
                                                          ("2x3", 3, "beta", "strict", 600)])
def test_factored_deliveries_give_the_same_successors(name, robots, shield, rule, limit):
    """The product over the robots of their parts per delivered subset is exactly the join per
    link-fate combination: per class and per (outcome, stayed set) the same successor multiset,
    multiplicity, violations and goal flag (2x3-n3: the first ``limit`` classes, BFS order)."""
    q = Quotient(Model(suite_scenario(name, robots), CheckOptions(shield=shield, completeness=rule)))
    key0 = q.class_of(q.m.canon(q.m.initial()))
    seen, todo = {key0}, deque([key0])
    while todo and (limit is None or len(seen) < limit):
        k = todo.popleft()
        q._factored = False
        plain = [(sorted(pl), m, v, g) for _b, pl, m, v, g, _ in q.groups(k)]
        q._factored = True
        fast = [(sorted(pl), m, v, g) for _b, pl, m, v, g, _ in q.groups(k)]
        assert fast == plain
        for pl, *_ in fast:
            for s in pl:
                if s not in seen:
                    seen.add(s)
                    todo.append(s)
    assert q._dmemo and len(seen) > 100  # the factored path really ran, on more than a few classes
