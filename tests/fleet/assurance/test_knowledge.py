"""The pairwise knowledge sets of ``fleet check --knowledge-sets`` (fleet/assurance/knowledge.py).

Its soundness theorem says: every reachable state's pair projections (the two robots' cores with
their memories) are in the fixpoint, and every violating joint transition is a violating pair
transition.  Both are tested against the exact canonical state graph on instances small enough
to enumerate (the largest, 2x2-n3 beta reach, has 228,161 canonical states).
"""
from __future__ import annotations

import json
from contextlib import ExitStack

import pytest

import fleet.assurance.knowledge as knowledge_mod
from fleet.assurance.check import (
    M32,
    CheckOptions,
    Model,
    mutant_patches,
    replay_trace,
    suite_scenario,
)
from fleet.assurance.knowledge import PAIRS, KnowledgeSets, check_knowledge, prove
from fleet.assurance.quotient import Quotient
from fleet.cli import main as cli
from tests.fleet.assurance.test_pairwise import MUTANT_CASES, _exact_violates


def _fixpoint(name: str, shield: str, rule: str, mutant: str | None = None) -> KnowledgeSets:
    opts = CheckOptions(shield=shield, completeness=rule, mutant=mutant, liveness=False)
    with ExitStack() as stack:
        for p in mutant_patches(mutant):
            stack.enter_context(p)
        ks = KnowledgeSets(Quotient(Model(suite_scenario(name, 3), opts)))
        ks.run()
    return ks


def _canonical_states(m: Model) -> set[int]:
    """Every reachable canonical state (the search without the lookahead quotient), by DFS."""
    k0 = m.canon(m.initial())
    seen, todo = {k0}, [k0]
    while todo:
        for base, plist, *_ in m.groups(todo.pop()):
            for p in plist:
                if base | p not in seen:
                    seen.add(base | p)
                    todo.append(base | p)
    return seen


EXACT = [("2x2", "alpha", "strict"), ("t-junction", "alpha", "strict"), ("3x3-centre", "alpha", "strict"),
         ("2x3", "alpha", "reach"), ("2x2", "beta", "reach")]


@pytest.mark.parametrize("name,shield,rule", EXACT)
def test_the_knowledge_sets_are_exactly_the_projections_of_the_reachable_states(name, shield, rule):
    """Containment (the theorem's invariant), state by state: for every reachable canonical state
    and pair, one pair core matches both robots' states, sensed states and packets in flight (a
    packet lost on every link is not seen: then any) and holds both robots' memory and monitor
    row.  And, measured, equality: the over-approximation adds no pair core and no memory."""
    ks = _fixpoint(name, shield, rule)
    assert ks.complete and ks.violation is None
    m, q = ks.m, ks.q
    index: dict[tuple, list] = {}
    for (a, b), cores in ks.cores.items():
        for (xa, xb), (ka, kb, _depth) in cores.items():
            index.setdefault((a, b, xa[:2], xb[:2]), []).append((xa[2], xb[2], ka, kb))
    exact: dict[tuple, tuple[set, set]] = {}
    for key in _canonical_states(m):
        sent = {}
        for e in m._pn.items[key & M32]:  # in flight: sent at the previous tick, delivered now
            pid = m._pe.items[e][2]
            sent[m._pk.items[pid].sender] = pid
        lm = m._lm.items[m._misc.items[(key >> 32) & M32][0]]
        robots = []
        for n, i in enumerate(m.roster):
            sid, mid = ks.split((key >> m._sh_r[i]) & M32)
            robots.append(((sid, (key >> m._sh_s[i]) & m._smask), sent.get(i), (mid, q._rows.add(lm[n]) if lm else 0)))
        for a, b in PAIRS:
            (sa, pa, ka), (sb, pb, kb) = robots[a], robots[b]
            assert any(pa in (None, qa) and pb in (None, qb) and ka in ka_set and kb in kb_set
                       for qa, qb, ka_set, kb_set in index.get((a, b, sa, sb), ())), (a, b)
            e = exact.setdefault((a, b, sa, sb), (set(), set()))
            e[0].add(ka)
            e[1].add(kb)
    # measured precision: nothing more than the projections (memories and monitor rows)
    abstract = {k: (set().union(*(v[2] for v in vs)), set().union(*(v[3] for v in vs))) for k, vs in index.items()}
    assert abstract == exact


def test_under_strict_every_pair_core_holds_one_knowledge_per_robot():
    """Strict robots keep no memory: the knowledge sets are singletons and the fixpoint is the
    exact projection (T-junction, three robots, beta)."""
    r = check_knowledge(suite_scenario("t-junction", 3), CheckOptions(shield="beta", completeness="strict",
                                                                     liveness=False))
    assert r.complete and r.abstract_violation is None
    assert r.pair_classes == {"MR1-MR2": 782, "MR1-MR3": 890, "MR2-MR3": 940}
    assert r.tables["knowledge"] == 2 * r.states == 2 * 2612


def test_t_junction_beta_reach_counts():
    r = check_knowledge(suite_scenario("t-junction", 3), CheckOptions(shield="beta", completeness="reach",
                                                                     liveness=False))
    assert r.complete and r.abstract_violation is None and r.method == "knowledge sets"
    assert r.pair_classes == {"MR1-MR2": 60, "MR1-MR3": 27, "MR2-MR3": 494}
    assert r.tables["knowledge"] == 16421 and r.depth == 10


@pytest.mark.parametrize("name,shield,rule,knowledge", [("2x2", "beta", "reach", 280),
                                                         ("3x3-centre", "alpha", "reach", 3238)])
def test_the_incremental_expansion_reaches_the_same_fixpoint_as_expanding_everything_again(name, shield, rule,
                                                                                            knowledge):
    class Full(KnowledgeSets):
        def expand(self, pair, key):
            self._done.pop((pair, key), None)  # forget what was expanded: every expansion from scratch
            return super().expand(pair, key)

    opts = CheckOptions(shield=shield, completeness=rule, liveness=False)
    inc = KnowledgeSets(Quotient(Model(suite_scenario(name, 3), opts)))
    inc.run()
    full = Full(Quotient(Model(suite_scenario(name, 3), opts)))
    full.run()

    def named(ks):  # ids differ between the runs: compare contents (states, memories, monitor rows)
        rows = ks.q._rows.items
        return {p: {(ks.states.items[xa[0]], xa[1:], ks.states.items[xb[0]], xb[1:]):
                    (frozenset((ks.memories.items[m], rows[r]) for m, r in ka),
                     frozenset((ks.memories.items[m], rows[r]) for m, r in kb))
                    for (xa, xb), (ka, kb, _d) in c.items()} for p, c in ks.cores.items()}
    assert named(inc) == named(full) and inc.knowledge() == full.knowledge() == knowledge
    assert inc.transitions < full.transitions


def test_split_and_join_are_inverse():
    ks = _fixpoint("2x3", "alpha", "reach")
    rids = range(1, len(ks.m._rs))
    assert len(rids) > 50 and all(ks.join(*ks.split(rid)) == rid for rid in rids)


@pytest.mark.parametrize("mutant,name,rule", MUTANT_CASES)
def test_every_mutant_is_found_exactly_where_the_explicit_search_finds_it(mutant, name, rule):
    """Teeth and precision: the knowledge sets have a violating pair transition iff the explicit
    search has a violation, and ``prove`` then returns the real counterexample, which replays."""
    opts = CheckOptions(shield="beta", completeness=rule, mutant=mutant, liveness=False)
    sc = suite_scenario(name, 3)
    r = prove(sc, opts)
    exact = _exact_violates(name, "beta", rule, mutant)
    assert (r.abstract_violation is not None) == exact
    if exact:
        assert r.violation is not None and r.exit_status == 3 and r.method == "knowledge sets, then explicit"
        outs = replay_trace(sc, opts, r.violation_trace)
        assert outs[-1].violations and not any(o.violations for o in outs[:-1])
    else:
        assert r.complete and r.exit_status == 0


def test_a_violation_the_explicit_search_cannot_confirm_is_inconclusive(monkeypatch):
    real = knowledge_mod.check_knowledge

    def spurious(sc, opts, progress=None):
        r = real(sc, opts, progress)
        r.abstract_violation, r.complete = "MR1-MR2 (a pair core of depth 3): made up", False
        return r

    monkeypatch.setattr(knowledge_mod, "check_knowledge", spurious)
    opts = CheckOptions(shield="alpha", completeness="reach", liveness=False, max_states=50)
    r = prove(suite_scenario("t-junction", 3), opts)
    assert r.exit_status == 1 and r.violation is None and r.abstract_violation


def test_cli_line_json_and_refusals(capsys):
    base = ["check", "--scenario", "t-junction", "--robots", "3", "--shield", "beta", "--completeness", "reach"]
    assert cli.main([*base, "--knowledge-sets"]) == 0
    out = capsys.readouterr().out
    assert ("t-junction-n3: safe (pairwise knowledge sets)  pair cores 581 (MR1-MR2 60  MR1-MR3 27  MR2-MR3 494)"
            "  knowledge 16421") in out and "liveness not computed (--knowledge-sets)" in out
    assert "proved pairwise: 1" in out
    assert cli.main([*base, "--knowledge-sets", "--json"]) == 0
    row = json.loads(capsys.readouterr().out.splitlines()[0])
    assert row["method"] == "knowledge sets" and row["stuck_states"] is None and row["complete"]
    for extra, field in ((["--pairwise"], "--knowledge-sets"), (["--max-depth", "3"], "--max-depth"),
                         (["--completeness", "reach", "--max-late", "1"], "--max-late"),
                         (["--halts"], "--halts"), (["--stuck-traces", "x"], "--stuck-traces")):
        assert cli.main([*base, "--knowledge-sets", *extra]) == 2
        assert f"fleet: error: {field}:" in capsys.readouterr().err
    assert cli.main(["check", "--scenario", "2x2", "--robots", "2", "--knowledge-sets"]) == 2
    assert "--knowledge-sets checks three robots" in capsys.readouterr().err


def test_two_robot_instances_of_a_suite_keep_the_exact_search(capsys):
    assert cli.main(["check", "--scenario", "2x2", "--shield", "alpha", "--completeness", "strict",
                     "--knowledge-sets", "--json"]) == 0
    row = json.loads(capsys.readouterr().out.splitlines()[0])
    assert row["method"] == "explicit" and row["states"] == 191
