"""The pairwise knowledge sets of ``fleet check --knowledge-sets`` (fleet/assurance/knowledge.py).

Its soundness theorem says: every reachable state's pair projections (the two robots' cores with
their memories) are in the fixpoint, and every violating joint transition is a violating pair
transition.  Both are tested against the exact canonical state graph on instances small enough
to enumerate (the largest, 2x2-n3 beta reach, has 228,161 canonical states).
"""
from __future__ import annotations

import json
from contextlib import ExitStack
from dataclasses import replace
from itertools import combinations

import pytest

import fleet.assurance.knowledge as knowledge_mod
from fleet.assurance.check import (
    HIGH,
    M32,
    CheckOptions,
    Model,
    ScriptedRandom,
    mutant_patches,
    replay_trace,
    suite_scenario,
)
from fleet.assurance.knowledge import PAIRS, KnowledgeSets, check_knowledge, prove
from fleet.assurance.quotient import Quotient
from fleet.cli import main as cli
from robot_agent.memory import update_memory
from robot_agent.step import step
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
    for (a, b), cores in ks.held().items():
        for (xa, xb), (ka, kb, _depth) in cores.items():
            index.setdefault((a, b, xa[:2], xb[:2]), []).append((xa[2], xb[2], {ks.knows.items[k] for k in ka},
                                                                 {ks.knows.items[k] for k in kb}))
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
            self.cores[pair][key][3:] = [0, 0, 0]  # forget what was expanded: every expansion from scratch
            return super().expand(pair, key)

    opts = CheckOptions(shield=shield, completeness=rule, liveness=False)
    inc = KnowledgeSets(Quotient(Model(suite_scenario(name, 3), opts)))
    inc.run()
    full = Full(Quotient(Model(suite_scenario(name, 3), opts)))
    full.run()

    assert _named(inc) == _named(full) and inc.knowledge() == full.knowledge() == knowledge
    assert inc.transitions < full.transitions


@pytest.mark.parametrize("name,rule", [("t-junction", "strict"), ("2x2", "strict"), ("t-junction", "reach")])
def test_third_packets_by_what_receivers_read_reach_the_same_fixpoint(name, rule):
    """KnowledgeSets.read_class: expanding one third packet of each class (packets that differ
    only in heading and arrived flag) instead of every one gives the same fixpoint, content for
    content, with less work under strict (under reach the model erases both already)."""
    opts = CheckOptions(shield="beta", completeness=rule, liveness=False)
    by_class = KnowledgeSets(Quotient(Model(suite_scenario(name, 3), opts)))
    by_class.by_class = True
    by_class.run()
    every = KnowledgeSets(Quotient(Model(suite_scenario(name, 3), opts)))
    every.by_class = False
    every.run()
    assert by_class.complete and every.complete
    assert _named(by_class) == _named(every) and by_class.knowledge() == every.knowledge()
    if rule == "strict":
        assert by_class.transitions < every.transitions and len(set(by_class._rep.values())) < len(by_class._rep)
    else:
        assert by_class.transitions == every.transitions


def test_under_reach_third_packets_are_not_merged_by_class():
    """Under reach a delivered packet goes into the receiver's memory, and with --no-reduce its
    heading and arrived flag with it: expanding one packet of a class would drop the memories of
    the others (2x2-n3 beta reach --no-reduce: 334 knowledge instead of 346, found by review)."""
    opts = CheckOptions(shield="beta", completeness="reach", reduce=False, liveness=False)
    ks = KnowledgeSets(Quotient(Model(suite_scenario("2x2", 3), opts)))
    ks.run()
    assert not ks.by_class and ks.complete and ks.knowledge() == 346


def _named(ks: KnowledgeSets) -> dict:
    """The fixpoint by content (ids differ between runs): states, memories, monitor rows."""
    rows = ks.q._rows.items
    return {p: {(ks.states.items[xa[0]], xa[1:], ks.states.items[xb[0]], xb[1:]):
                (frozenset((ks.memories.items[m], rows[r]) for m, r in map(ks.knows.items.__getitem__, ka)),
                 frozenset((ks.memories.items[m], rows[r]) for m, r in map(ks.knows.items.__getitem__, kb)))
                for (xa, xb), (ka, kb, _d) in c.items()} for p, c in ks.held().items()}


@pytest.mark.parametrize("name,shield,knowledge", [("2x2", "beta", 280), ("3x3-centre", "alpha", 3238),
                                                   ("t-junction", "beta", 16421)])
def test_memoising_on_the_knowledge_after_the_deliveries_changes_nothing_but_the_work(name, shield, knowledge):
    """KnowledgeSets._absorbed (reach): the fixpoint, content for content, is the one of the plain
    memo on (knowledge, delivery), with fewer parts computed and fewer step() calls."""
    opts = CheckOptions(shield=shield, completeness="reach", liveness=False)
    runs = {}
    for absorb in (True, False):
        ks = KnowledgeSets(Quotient(Model(suite_scenario(name, 3), opts)), absorb=absorb)
        ks.audit_first = ks.audit_every = 0  # the work alone (the audit recomputes merges: tests below)
        ks.run()
        assert ks.complete and ks.violation is None and ks.absorb == absorb and ks.audited == 0
        runs[absorb] = ks
    fast, plain = runs[True], runs[False]
    assert _named(fast) == _named(plain) and fast.knowledge() == plain.knowledge() == knowledge
    assert fast.transitions == plain.transitions and fast.expansions == plain.expansions
    assert fast.merges > 0 and fast.parts_computed < plain.parts_computed == len(plain.q._pmemo)
    assert fast.m.step_calls < plain.m.step_calls


def _audit_all(name: str, shield: str, mutant: str | None = None, max_states: int | None = None) -> KnowledgeSets:
    """The fixpoint under reach with every merge of the memo recomputed without it."""
    opts = CheckOptions(shield=shield, completeness="reach", mutant=mutant, liveness=False)
    with ExitStack() as stack:
        for p in mutant_patches(mutant):
            stack.enter_context(p)
        ks = KnowledgeSets(Quotient(Model(suite_scenario(name, 3), opts)), max_states)
        ks.audit_every = 1
        ks.run()
    return ks


@pytest.mark.parametrize("name,shield,mutant,max_states,merges", [
    ("2x2", "beta", None, None, 237), ("t-junction", "beta", None, None, 23561),
    ("3x3-centre", "alpha", None, None, 5007), ("3x3-centre", "beta", None, 600, 40930),
    ("2x3", "beta", None, 600, 41849), ("t-junction", "beta", "no-widening", None, 64),
    ("2x2", "beta", "ignore-next", None, 237)])
def test_every_merge_of_the_memo_is_the_plain_computation(name, shield, mutant, max_states, merges):
    """The lemma of KnowledgeSets._absorbed where it is used: every (knowledge, delivery) whose part
    the memo takes from another knowledge when it is first met at a core (at every core it meets),
    recomputed from its own knowledge with the real (or mutant) step() and the monitor, gives the
    same part (outcomes, verdicts, monitor row).  The
    instances include 3x3-centre-n3 and 2x3-n3 beta reach (the first 600 pair cores: trajectories,
    yields, blocked sets)."""
    ks = _audit_all(name, shield, mutant, max_states)
    assert ks.audited == ks.merges == merges


def test_a_merge_is_audited_at_every_core_it_is_made_at(monkeypatch):
    """A (knowledge, delivery) met again at another core of its robot may take its part there from
    another knowledge: that reuse is a merge too, counted and audited (it once went unaudited).
    On T-junction-n3 beta reach, merges of one (knowledge, delivery) at two or more cores occur,
    each is recomputed equal, and no (robot, core, knowledge, delivery) is merged twice."""
    seen: list[tuple] = []
    real = KnowledgeSets._merged

    def record(self, n, x, know, got, p):
        seen.append((n, x[0], x[1], know, got))
        real(self, n, x, know, got, p)
    monkeypatch.setattr(KnowledgeSets, "_merged", record)
    ks = _audit_all("t-junction", "beta")
    assert ks.complete and ks.audited == ks.merges == len(seen) == len(set(seen))
    cores: dict[tuple, set] = {}
    for n, sid, scode, know, got in seen:
        cores.setdefault((n, know, got), set()).add((sid, scode))
    again = sum(len(c) - 1 for c in cores.values())
    assert again > 1000, again


def test_the_knowledge_after_the_deliveries_is_what_update_memory_and_the_ledger_make():
    """KnowledgeSets._absorbed, entry by entry: for every (knowledge, delivery) of the T-junction-n3
    beta reach fixpoint, its result is exactly the canonical form of the robot's memory after
    robot_agent.memory.update_memory and of the monitor's row after Ledger.begin (so the memo
    key is neither coarser nor finer than the state step() and the monitor go on from)."""
    from fleet.assurance.check import BASE
    ks = _fixpoint("t-junction", "beta", "reach")
    m, q = ks.m, ks.q
    checked = 0
    for k, after in ks._absorb_memo.items():
        know, got = k >> 32, k & M32
        mid, row = ks.knows.items[know]
        packets = [m._concrete_packet(pid, BASE) for pid in q._gots.items[got]]
        mem = tuple((s, replace(p, tick=BASE - 1 - p.tick)) for s, p in ks.memories.items[mid])
        for n, i in enumerate(m.roster):  # the receiver: not a sender of the delivery, holding no entry of itself
            if any(p.sender == i for p in packets) or any(s == i for s, _p in mem):
                continue
            cfg = m.cfgs[i]
            new = update_memory(cfg.others, cfg.start_cells, BASE, mem, packets)[0]
            want_mem = tuple((s, replace(p, tick=BASE - 1 - p.tick)) for s, p in new)
            led = q._ledger(i, row, packets)
            want_row = m._clrow(led.mem[i], BASE, {})
            if set(dict(q._rows.items[row])) == set(dict(want_row)):
                assert ks._afters.items[after] == (want_mem, want_row)
                checked += 1
    assert checked > 1000


def test_the_audit_stops_a_run_whose_step_reads_an_overwritten_entry(monkeypatch):
    """A step() that reads an entry its delivery overwrites (here: it flags its packet as waiting by
    the parity of the ages it held before the deliveries) breaks the memo's lemma; the audit of the
    merged parts recomputes them and refuses to go on.  The real step() passes the audit."""
    import robot_agent.step as step_mod
    real = step_mod.step
    opts = CheckOptions(shield="beta", completeness="reach", liveness=False)
    ok = KnowledgeSets(Quotient(Model(suite_scenario("2x2", 3), opts)))
    ok.run()
    assert ok.complete and ok.audited == min(ok.merges, knowledge_mod.AUDIT_FIRST) + max(
        0, ok.merges - knowledge_mod.AUDIT_FIRST) // knowledge_mod.AUDIT_EVERY and ok.audited > 0

    def reads_old(cfg, state, inbox, sensed, rng, news=step_mod.NO_NEWS):
        res = real(cfg, state, inbox, sensed, rng, news)
        odd = sum(state.tick - 1 - p.tick for _s, p in state.memory) % 2 == 1
        return replace(res, packet=replace(res.packet, waiting=odd))
    monkeypatch.setattr("fleet.assurance.check.step", reads_old)
    bad = KnowledgeSets(Quotient(Model(suite_scenario("2x2", 3), opts)))
    with pytest.raises(RuntimeError, match="reads a memory entry that a delivery overwrites"):
        bad.run()
    plain = KnowledgeSets(Quotient(Model(suite_scenario("2x2", 3), opts)), absorb=False)
    plain.run()
    assert plain.complete and plain.knowledge() != ok.knowledge()


def test_the_audit_stops_a_run_whose_monitor_reads_an_overwritten_entry(monkeypatch):
    """The monitor's half of the lemma: a Ledger that keeps the blocked cells of the entry a
    delivery overwrites (``| old.blocked``) gives merged parts other verdicts and rows; the
    audit catches it on T-junction-n3 beta reach, where the memo alone would say proved."""
    from fleet.safety.ledger import Known, Ledger

    def absorb_keeping(self, i, k, got):
        for p in got:
            old = self.mem[i].get(p.sender)
            if old is not None and p.sender != i and p.tick <= k - 1 and p.tick > old.tick:
                self.mem[i][p.sender] = Known(p.tick, tuple(p.cell), tuple(p.next_cell),
                                              frozenset(tuple(c) for c in p.blocked) | old.blocked, True)
    monkeypatch.setattr(Ledger, "_absorb", absorb_keeping)
    with pytest.raises(RuntimeError, match="reads a memory entry that a delivery overwrites"):
        _audit_all("t-junction", "beta")


def test_under_strict_nothing_is_memoised_on_the_knowledge_after_the_deliveries():
    """Strict robots read the inbox itself (its completeness), so the shortcut is off."""
    ks = KnowledgeSets(Quotient(Model(suite_scenario("2x2", 3), CheckOptions(shield="beta", completeness="strict",
                                                                              liveness=False))))
    ks.run()
    assert not ks.absorb and not ks._absorb_memo and ks.parts_computed == len(ks.q._pmemo)


def _strict_fixpoint_audited(name: str, mutant: str | None = None) -> KnowledgeSets:
    opts = CheckOptions(shield="beta", completeness="strict", mutant=mutant, liveness=False)
    with ExitStack() as stack:
        for p in mutant_patches(mutant):
            stack.enter_context(p)
        ks = KnowledgeSets(Quotient(Model(suite_scenario(name, 3), opts)))
        ks.audit_first, ks.audit_every = 10**9, 1   # recompute every reuse of the memo on the reads
        ks.run()
    return ks


@pytest.mark.parametrize("name,mutant", [("t-junction", None), ("2x2", None), ("t-junction", "ignore-next"),
                                         ("2x3", "no-commitment")])
def test_under_strict_every_reuse_of_the_reads_memo_is_the_plain_step(name, mutant):
    """The lemma of robot_agent.step.strict_reads where it is used: every delivery whose step()
    outcomes the memo takes from another delivery with equal reads, recomputed from its own
    packets with the real (or mutant) step(), gives the same outcomes; and the memo is used (most
    deliveries share their reads with another)."""
    ks = _strict_fixpoint_audited(name, mutant)
    assert ks.complete if mutant is None else (ks.complete or ks.violation is not None)
    assert ks.shared > 0 and ks.shared_audited == ks.shared
    assert len(ks._reads_memo) + ks.shared == ks.parts_computed


def test_the_reads_audit_stops_a_run_whose_step_reads_more_than_strict_reads_says(monkeypatch):
    """The audit has teeth: with reads that leave out the others' next cells P', two deliveries
    that differ in P' share a memo entry, and the recomputation finds step() reading P'."""
    real = knowledge_mod.strict_reads

    def without_next(cfg, state, received):
        info, complete, waiting = real(cfg, state, received)
        return replace(info, next=frozenset()), complete, waiting
    monkeypatch.setattr(knowledge_mod, "strict_reads", without_next)
    with pytest.raises(RuntimeError, match="reads more of its strict inbox"):
        _strict_fixpoint_audited("t-junction")


def _concrete_states(m: Model, limit: int) -> list:
    """Reachable concrete joint states, breadth first, one per canonical state, up to ``limit``."""
    j0 = m.initial()
    seen, out, frontier = {m.canon(j0)}, [j0], [j0]
    while frontier and len(out) < limit:
        nxt = []
        for j in frontier:
            for o in m.successors(j):
                c = m.canon(o.joint)
                if c not in seen and len(out) < limit:
                    seen.add(c)
                    out.append(o.joint)
                    nxt.append(o.joint)
        frontier = nxt
    return out


@pytest.mark.parametrize("shield,mutant", [("beta", None), ("alpha", None), ("beta", "no-widening"),
                                           ("beta", "ignore-next")])
def test_under_reach_step_reads_its_delivery_only_through_its_memory(shield, mutant):
    """The lemma behind KnowledgeSets._absorbed, on the real (or mutant) step(): from reachable
    states of 3x3-centre-n3 under reach, for every robot, every subset of the packets due to it
    and several draw scripts, step() on the delivery equals step() on no delivery from the state
    whose memory already absorbed it (update_memory), in everything but the ``inbox`` and
    ``rejected`` it reports."""
    opts = CheckOptions(shield=shield, completeness="reach", mutant=mutant, liveness=False)
    with ExitStack() as stack:
        for p in mutant_patches(mutant):
            stack.enter_context(p)
        m = Model(suite_scenario("3x3-centre", 3), opts)
        compared = 0
        for j in _concrete_states(m, 300):
            for i in m.roster:
                due = [p for at, r, p in j.pending if at == j.k and r == i]
                cfg, st = m.cfgs[i], j.robots[i]
                for n in range(len(due) + 1):
                    for got in combinations(due, n):
                        after = replace(st, memory=update_memory(cfg.others, cfg.start_cells, st.tick, st.memory,
                                                                 got)[0])
                        for script in ((), (HIGH,), (HIGH, HIGH), (0.0, HIGH, HIGH)):
                            a = step(cfg, st, list(got), j.sensed[i], ScriptedRandom(script))
                            b = step(cfg, after, [], j.sensed[i], ScriptedRandom(script))
                            assert replace(a, inbox={}, rejected=()) == replace(b, inbox={}, rejected=())
                            compared += 1
    assert compared > 3000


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

    def spurious(sc, opts, progress=None, **kw):
        r = real(sc, opts, progress, **kw)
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
