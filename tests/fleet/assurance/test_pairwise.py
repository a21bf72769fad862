"""The pairwise proof of ``fleet check --pairwise`` (fleet/assurance/pairwise.py).

Its soundness theorem says: every reachable class's three pair projections are in the pair sets,
and every violating joint transition is a violating pair transition.  Both are tested against the
exact class search on instances it completes.  Sized by instance (at most ~25,000 classes).
"""
from __future__ import annotations

import functools
from contextlib import ExitStack

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fleet.assurance.check import MUTANTS, CheckOptions, Model, check, mutant_patches, suite_scenario
from fleet.assurance.pairwise import Pairwise, check_pairwise, prove
from fleet.assurance.quotient import M32, WHY, Quotient
from fleet.safety.monitor import check_tick
from fleet.cli import main as cli
from fleet.wire.errors import UserError
from tests.fleet.assurance.test_quotient import _graph


def _both(name: str, shield: str, rule: str, mutant: str | None = None):
    """The exact class graph and the pairwise fixpoint over one Quotient (shared part ids)."""
    opts = CheckOptions(shield=shield, completeness=rule, mutant=mutant)
    with ExitStack() as stack:
        for p in mutant_patches(mutant):
            stack.enter_context(p)
        model = Model(suite_scenario(name, 3), opts)
        quot = Quotient(model)
        key0 = quot.class_of(model.canon(model.initial()))
        graph = _graph(quot, key0, limit=30_000)
        pw = Pairwise(quot)
        pw.run(key0)
    return quot, graph, pw


CONTAINED = [("2x2", "alpha", "strict"), ("2x2", "beta", "reach"), ("2x2", "beta", "strict"),
             ("t-junction", "alpha", "reach"), ("t-junction", "beta", "strict"), ("2x3", "alpha", "reach"),
             ("3x3-centre", "alpha", "strict")]


@pytest.mark.parametrize("name,shield,rule", CONTAINED)
def test_every_reachable_class_projects_into_the_pair_sets(name, shield, rule):
    quot, graph, pw = _both(name, shield, rule)
    assert pw.violation is None and pw.complete
    assert not any(v for out in graph.values() for _t, v in out)  # the exact verdict agrees
    missing = 0
    for key in graph:
        parts = [(key >> sh) & M32 for sh in quot._sh]
        for a, b in pw.pairs:
            missing += (parts[a] << 32 | parts[b]) not in pw.cls[(a, b)]
    assert missing == 0
    # measured precision: on these instances the over-approximation adds no pair class at all
    # (each pair set is exactly the projection of the reachable classes); a regression here means
    # the third robot's packets are drawn from parts that are not jointly compatible
    for a, b in pw.pairs:
        proj = {((k >> quot._sh[a]) & M32) << 32 | ((k >> quot._sh[b]) & M32) for k in graph}
        assert proj == set(pw.cls[(a, b)])


@functools.lru_cache(maxsize=None)
def _exact_violates(name: str, shield: str, rule: str, mutant: str) -> bool:
    r = check(suite_scenario(name, 3), CheckOptions(shield=shield, completeness=rule, mutant=mutant,
                                                    liveness=False, max_states=200_000))
    return r.violation is not None


MUTANT_CASES = [(mu, name, "strict" if mu == "no-completeness" else "reach")
                for mu in MUTANTS for name in ("2x2", "t-junction", "3x3-centre")]


@pytest.mark.parametrize("mutant,name,rule", MUTANT_CASES)
def test_every_exact_mutant_violation_is_a_pair_violation(mutant, name, rule):
    """Soundness, the other half: where the exact search finds a counterexample, the pairwise
    fixpoint reports a violating pair transition (it never proves a violated instance safe)."""
    if not _exact_violates(name, "beta", rule, mutant):
        pytest.skip(f"{mutant} has no violation on {name}-n3 beta {rule}")
    r = check_pairwise(suite_scenario(name, 3), CheckOptions(shield="beta", completeness=rule, mutant=mutant))
    assert r.abstract_violation is not None and not r.complete


def test_the_mutants_that_the_pairwise_proof_catches_at_n3():
    """Exact listing: which mutants the exact search refutes on the N = 3 maps (beta), so the test
    above is not vacuous (each case there either runs or is listed as skipped here)."""
    refuted = {(mu, name) for mu, name, rule in MUTANT_CASES if _exact_violates(name, "beta", rule, mu)}
    assert refuted == {(mu, name) for mu in ("no-commitment", "no-completeness", "no-widening")
                       for name in ("2x2", "t-junction", "3x3-centre")} | {("ignore-next", "t-junction"),
                                                                            ("ignore-next", "3x3-centre")}


def test_pair_class_counts():
    """Exact counts of the fixpoint (FIFO order does not change the least fixpoint)."""
    r = check_pairwise(suite_scenario("2x2", 3), CheckOptions(shield="alpha", completeness="strict"))
    assert r.pair_classes == {"MR1-MR2": 337, "MR1-MR3": 257, "MR2-MR3": 337}
    assert r.complete and r.abstract_violation is None and not r.liveness
    r = check_pairwise(suite_scenario("t-junction", 3), CheckOptions(shield="alpha", completeness="reach"))
    assert r.pair_classes == {"MR1-MR2": 1446, "MR1-MR3": 1318, "MR2-MR3": 1220}


def test_beta_reach_on_the_t_junction_is_proved_pairwise():
    """The N = 3 beta reach instance whose exact search (1,363,479 classes) is too big for CI:
    proved here from 102,054 pair classes."""
    r = check_pairwise(suite_scenario("t-junction", 3), CheckOptions(shield="beta", completeness="reach"))
    assert r.complete and r.abstract_violation is None and r.exit_status == 0
    assert r.pair_classes == {"MR1-MR2": 33096, "MR1-MR3": 30880, "MR2-MR3": 38078}
    assert r.depth == 12


def test_prove_returns_the_real_counterexample_of_a_mutant():
    r = prove(suite_scenario("3x3-centre", 3), CheckOptions(mutant="no-widening"))
    assert r.method == "pairwise, then explicit" and r.abstract_violation
    assert r.violation is not None and r.violation_trace and r.exit_status == 3


def test_an_unrefuted_abstract_violation_is_inconclusive(monkeypatch):
    """A violating pair transition the exact search does not reach within its bound: exit 1,
    never 0 (the proof failed) and never 3 (no real counterexample)."""
    import fleet.assurance.pairwise as pw_mod
    real = pw_mod.check_pairwise

    def spurious(sc, opts, progress=None):
        r = real(sc, opts, progress)
        r.abstract_violation, r.complete = "MR1-MR2 (planted)", False
        return r
    monkeypatch.setattr(pw_mod, "check_pairwise", spurious)
    r = prove(suite_scenario("t-junction", 3), CheckOptions(shield="beta", completeness="reach", max_states=500))
    assert r.method == "pairwise" and r.exit_status == 1 and r.violation is None
    # the exact search completes: its verdict (safe) replaces the failed proof
    r = prove(suite_scenario("2x2", 3), CheckOptions(shield="alpha", completeness="strict"))
    assert r.method == "pairwise, then explicit" and r.exit_status == 0 and r.complete


def test_pairwise_limits_are_user_errors():
    with pytest.raises(UserError, match="three robots"):
        check_pairwise(suite_scenario("2x2", 2), CheckOptions())
    with pytest.raises(UserError, match="--max-late"):
        check_pairwise(suite_scenario("2x2", 3), CheckOptions(max_late=1))
    with pytest.raises(UserError, match="--halts"):
        check_pairwise(suite_scenario("2x2", 3), CheckOptions(halts=True))


def test_pairwise_max_states_cuts_the_fixpoint():
    r = check_pairwise(suite_scenario("t-junction", 3), CheckOptions(shield="beta", max_states=1000))
    assert r.states == 1000 and not r.complete and r.exit_status == 1


def test_cli_pairwise(capsys, tmp_path):
    assert cli.main(["check", "--scenario", "t-junction", "--robots", "3", "--shield", "alpha", "--pairwise"]) == 0
    out = capsys.readouterr().out
    assert "safe (pairwise proof)" in out and "MR1-MR2 1446" in out and "proved pairwise: 1" in out
    cx = tmp_path / "cx.mcap"
    assert cli.main(["check", "--scenario", "2x2", "--robots", "3", "--mutant", "no-widening", "--pairwise",
                "--counterexample", str(cx)]) == 3
    assert cx.stat().st_size > 0
    assert cli.main(["verify", str(cx)]) == 3
    for bad, field in ((["--max-late", "1"], "--max-late"), (["--halts"], "--halts"),
                       (["--max-depth", "3"], "--max-depth")):
        assert cli.main(["check", "--scenario", "2x2", "--robots", "3", "--pairwise", *bad]) == 2
        assert field in capsys.readouterr().err
    assert cli.main(["check", "--scenario", "2x2", "--robots", "2", "--pairwise"]) == 2
    assert "three robots" in capsys.readouterr().err


CELLS = [(x, y) for x in range(3) for y in range(2)]
_cell = st.sampled_from(CELLS)


@settings(max_examples=400, deadline=None)
@given(before=st.lists(_cell, min_size=3, max_size=3, unique=True), after=st.lists(_cell, min_size=3, max_size=3),
       announced=st.lists(st.none() | _cell, min_size=3, max_size=3),
       why=st.lists(st.sampled_from(WHY), min_size=3, max_size=3))
def test_every_invariant_is_about_one_mover_or_two_robots(before, after, announced, why):
    """The theorem's premise: a joint tick violates an invariant iff its restriction to some pair
    of robots does (each mover's verdict and announcement travel with it)."""
    ids = (1, 2, 3)
    b, a = dict(zip(ids, before)), dict(zip(ids, after))
    ann, w = dict(zip(ids, announced)), {i: x for i, x in zip(ids, why) if a[i] != b[i]}
    full = check_tick(5, b, a, ann, {}, {}, w)
    pairs = []
    for p in ((1, 2), (1, 3), (2, 3)):
        sub = lambda d: {i: d[i] for i in p if i in d}  # noqa: E731
        pairs += check_tick(5, sub(b), sub(a), sub(ann), {}, {}, sub(w))
    assert bool(full) == bool(pairs)
    for v in full:  # each joint violation is one of a pair (three in one cell: two of them)
        assert any(pv.kind == v.kind and set(pv.robots) <= set(v.robots) and pv.cells == v.cells
                   for pv in pairs), v
    for pv in pairs:  # and a pair sees nothing the fleet does not
        assert any(v.kind == pv.kind and set(pv.robots) <= set(v.robots) and pv.cells == v.cells
                   for v in full), pv
