"""``fleet check``: the exhaustive model check of the real step() (fleet/assurance/check.py).

Sized by instance, not by wall clock: every search here is on a suite map with at most a few
tens of thousands of states.
"""
from __future__ import annotations

import json
import random
from itertools import product
from unittest import mock

import pytest

from fleet.assurance.check import (
    BASE,
    DROP,
    MUTANTS,
    CheckOptions,
    Joint,
    Model,
    check,
    replay_trace,
    suite_scenario,
    write_counterexample,
)
from fleet.cli import main as cli
from fleet.mission.configs import robot_configs
from fleet.safety.ledger import Ledger
from fleet.safety.monitor import check_tick
from recordings import verify
from recordings.model import load
import robot_agent.step as step_mod
from robot_agent.step import RobotState, step

# ---------------------------------------------------------------------------------------------
# safety of the real shield: no reachable violation
# ---------------------------------------------------------------------------------------------

SAFE = [
    ("2x2", "alpha", "strict", 0, False),
    ("2x2", "alpha", "reach", 0, False),
    ("2x2", "beta", "strict", 0, False),
    ("2x3", "alpha", "reach", 0, False),
    ("t-junction", "beta", "strict", 0, False),
    ("pocket", "alpha", "strict", 0, False),
]


@pytest.mark.parametrize("name,shield,rule,late,halts", SAFE)
def test_no_violation_reachable(name, shield, rule, late, halts):
    r = check(suite_scenario(name, 2), CheckOptions(shield=shield, completeness=rule, max_late=late,
                                                    halts=halts))
    assert r.violation is None
    assert r.complete and r.exit_status == 0
    assert r.states > 1 and r.transitions >= r.states - 1


@pytest.mark.parametrize("rule", ["strict", "reach"])
def test_beta_with_three_robots_on_the_2x2_map_is_safe(rule):
    """N = 3 under beta in CI: three robots on four cells (they must rotate), every packet fate,
    motion outcome and random branch; complete, no violation (counts in docs/assurance.md)."""
    r = check(suite_scenario("2x2", 3), CheckOptions(shield="beta", completeness=rule))
    assert r.complete and r.exit_status == 0 and r.violation is None
    assert (r.states, r.depth) == {"strict": (7453, 7), "reach": (3539, 5)}[rule]


@pytest.mark.parametrize("shield,rule,counts", [
    ("alpha", "strict", (1299, 6, 1, 0)),
    ("alpha", "reach", (19646, 7, 1800, 0)),
    ("beta", "strict", (22546, 11, 420, 5528)),
])
def test_three_robots_in_a_conga_line_on_the_t_junction(shield, rule, counts):
    """N = 3 with a goal every class of alpha can still reach: each robot takes the cell its leader
    leaves, out of the stem.  Complete, no violation; (classes, depth, goal classes, stuck classes)
    pinned.  Beta strict has stuck classes where alpha has none (docs/assurance.md, "Liveness
    findings"): a blind announcement of the leader's own cell holds it, its avoidance backs it into
    the dead-end arm, and no single yield can undo that.  Beta reach (1,363,479 classes) is the
    documented full-suite command, too big for CI."""
    r = check(suite_scenario("t-junction", 3), CheckOptions(shield=shield, completeness=rule))
    assert r.complete and r.exit_status == 0 and r.violation is None
    assert (r.states, r.depth, r.goal_states, r.stuck_states) == counts
    if r.stuck_states:
        outs = replay_trace(r.model.sc, r.model.opts, r.stuck_trace)
        assert not any(o.violations for o in outs)
        assert outs[-1].joint.sensed[1][0] == (0, 2)  # the leader, backed into the dead end


def test_no_violation_with_late_packets():
    r = check(suite_scenario("2x3", 2), CheckOptions(shield="alpha", completeness="reach", max_late=2))
    assert r.violation is None and r.complete
    base = check(suite_scenario("2x3", 2), CheckOptions(shield="alpha", completeness="reach"))
    assert r.states > base.states  # the in-flight packets are part of the state


def test_no_violation_with_halts():
    r = check(suite_scenario("2x3", 2), CheckOptions(shield="alpha", completeness="reach", halts=True))
    assert r.violation is None and r.complete
    base = check(suite_scenario("2x3", 2), CheckOptions(shield="alpha", completeness="reach"))
    assert r.states > base.states


def test_beta_reach_small_is_safe_and_live():
    r = check(suite_scenario("2x2", 2), CheckOptions(shield="beta", completeness="strict"))
    assert r.violation is None and r.complete
    assert r.stuck_states == 0 and r.goal_states > 0


def test_alpha_deadlocks_are_counted_with_a_trace():
    r = check(suite_scenario("2x3", 2), CheckOptions(shield="alpha", completeness="strict"))
    assert r.violation is None and r.complete
    assert r.stuck_states > 0  # the head-on deadlock of Sec. V-B
    assert r.stuck_trace is not None
    outs = replay_trace(r.model.sc, r.model.opts, r.stuck_trace)
    assert not any(o.violations for o in outs)


# ---------------------------------------------------------------------------------------------
# exact counts, and a brute-force enumeration that shares nothing with the search
# ---------------------------------------------------------------------------------------------

def test_exact_count_2x2_alpha_strict():
    r = check(suite_scenario("2x2", 2), CheckOptions(shield="alpha", completeness="strict", lookahead=False))
    assert (r.states, r.transitions, r.depth) == (528, 2517, 8)


def test_exact_count_2x2_beta_strict():
    """Beta's random branches with equal results are expanded once, but each is still counted."""
    r = check(suite_scenario("2x2", 2), CheckOptions(shield="beta", completeness="strict", lookahead=False))
    assert (r.states, r.transitions, r.depth) == (4158, 28480, 11)
    assert r.edges == 21856 < r.transitions  # distinct (state, successor) pairs


def test_beta_liveness_counts_on_pocket():
    """The vectorised backward search agrees with the earlier per-state one (same counts)."""
    r = check(suite_scenario("pocket", 2), CheckOptions(shield="beta", completeness="strict", lookahead=False))
    assert r.complete and r.violation is None
    assert (r.states, r.transitions, r.goal_states, r.stuck_states) == (6616, 44240, 128, 492)
    outs = replay_trace(r.model.sc, r.model.opts, r.stuck_trace)
    assert not any(o.violations for o in outs)


@pytest.mark.parametrize("rule,bound", [("strict", 10000), ("reach", 5000)])
def test_beta_on_2x3_bounded(rule, bound):
    """CI-sized beta check on 2x3 (the complete searches, about a million states and more, are
    measured in docs/assurance.md): nothing reachable within the bound, status 1."""
    r = check(suite_scenario("2x3", 2), CheckOptions(shield="beta", completeness=rule, max_states=bound))
    assert r.violation is None and not r.complete and r.exit_status == 1
    assert r.states == bound and r.transitions > r.edges >= bound - 1


def _brute_force(sc, depth: int) -> set:
    """Every concrete joint state of alpha/strict within ``depth`` ticks, by plain nested loops
    (absolute ticks, no canonical forms, no memo), mirroring FleetSim.step_all."""
    cfgs = robot_configs(sc, "alpha", "strict")
    roster = sc.roster
    layer = [Joint(0, {r.robot_id: RobotState.initial(r.start, r.heading) for r in sc.robots},
                   {r.robot_id: (r.start, r.heading) for r in sc.robots}, [], {})]
    seen = list(layer)
    for _ in range(depth):
        nxt = []
        for j in layer:
            got = {i: [p for at, r, p in j.pending if r == i and at == j.k] for i in roster}
            res = {i: step(cfgs[i], j.robots[i], got[i], j.sensed[i], random.Random(0)) for i in roster}
            movers = [i for i in roster if res[i].state.cell != j.sensed[i][0]]
            for stay in product((False, True), repeat=len(movers)):
                stayed = {i for i, s in zip(movers, stay) if s}
                after = {i: (j.sensed[i] if i in stayed else res[i].state.state) for i in roster}
                sent = [i for i in roster if after[i] == res[i].state.state]
                links = [(s, r) for s in sent for r in roster if r != s]
                for fate in product((True, False), repeat=len(links)):
                    pend = [(j.k + 1, r, res[s].packet) for (s, r), ok in zip(links, fate) if ok]
                    nxt.append(Joint(j.k + 1, {i: res[i].state for i in roster}, after, pend, {}))
        layer = nxt
        seen.extend(nxt)
    return seen


def test_brute_force_agrees_with_the_search():
    sc = suite_scenario("2x2", 2)
    depth = 4
    concrete = _brute_force(sc, depth)
    model = Model(sc, CheckOptions(shield="alpha", completeness="strict"))
    brute = {model.canon(j) for j in concrete}
    r = check(sc, CheckOptions(shield="alpha", completeness="strict", max_depth=depth, liveness=False,
                               lookahead=False))
    assert not r.complete  # the depth bound cut the search
    assert r.states == len(brute)
    assert len(concrete) > len(brute)  # the canonical forms do merge states


# ---------------------------------------------------------------------------------------------
# canonical forms: one canonical form, identical futures
# ---------------------------------------------------------------------------------------------

def _concrete_layers(model: Model, depth: int, cap: int = 4000):
    """Concrete states (absolute ticks) by breadth-first expansion through model.successors."""
    layer, out = [model.initial()], []
    for _ in range(depth):
        out.extend(layer)
        nxt = []
        for j in layer:
            nxt.extend(o.joint for o in model.successors(j))
        random.Random(len(nxt)).shuffle(nxt)
        layer = nxt[:cap]
    out.extend(layer)
    return out


@pytest.mark.parametrize("rule,late,halts,shield", [("reach", 1, False, "beta"), ("reach", 0, True, "alpha"),
                                                    ("strict", 0, False, "beta")])
def test_equal_canonical_forms_have_identical_futures(rule, late, halts, shield):
    sc = suite_scenario("2x2", 2)
    model = Model(sc, CheckOptions(shield=shield, completeness=rule, max_late=late, halts=halts))
    groups: dict[tuple, list[Joint]] = {}
    for j in _concrete_layers(model, 5):
        groups.setdefault(model.canon(j), []).append(j)
    pairs = 0
    for key, js in groups.items():
        ticks = {j.k for j in js}
        if len(ticks) < 2:
            continue
        a = min(js, key=lambda j: j.k)
        b = max(js, key=lambda j: j.k)
        out_a = list(model.successors(a))
        sa = {(o.choice, model.canon(o.joint)) for o in out_a}
        sb = {(o.choice, model.canon(o.joint)) for o in model.successors(b)}
        assert sa == sb, f"ticks {a.k} and {b.k}"
        # the search's frame (tick BASE) and factored fast path give the same successors, the
        # same violations, and (counting the random branches each deduplicated outcome stands
        # for) the same number of resolutions
        fast = list(model.successor_keys(model.decanon(key)))
        assert {k2 for _c, k2, _v, _g, _m in fast} == {k2 for _c, k2 in sa}
        assert {(ch, k2) for ch, k2, _v, _g, _m in fast} <= sa
        assert sum(m for *_x, m in fast) == len(out_a)
        viol = {(o.choice, model.canon(o.joint)): bool(o.violations) for o in out_a}
        assert all(viol[(ch, k2)] == bool(v) for ch, k2, v, _g, _m in fast)
        pairs += 1
    assert pairs >= 5


def test_canonical_round_trip():
    sc = suite_scenario("2x2", 2)
    model = Model(sc, CheckOptions(shield="beta", completeness="reach", max_late=1))
    for j in _concrete_layers(model, 3, cap=300):
        key = model.canon(j)
        assert model.canon(model.decanon(key)) == key
        assert model.canon(model.decanon(key, k=BASE + 17)) == key


# ---------------------------------------------------------------------------------------------
# mutants: the checker has teeth; counterexamples replay and are flagged by fleet verify
# ---------------------------------------------------------------------------------------------

MUTANT_RUNS = [
    ("no-commitment", "2x2", "strict"),
    ("no-commitment", "2x2", "reach"),
    ("no-completeness", "2x3", "strict"),
    ("no-widening", "2x3", "reach"),
    ("ignore-next", "2x3", "strict"),
    ("ignore-next", "2x3", "reach"),
]


@pytest.mark.parametrize("mutant,name,rule", MUTANT_RUNS)
def test_mutant_yields_counterexample(mutant, name, rule, tmp_path):
    sc = suite_scenario(name, 2)
    opts = CheckOptions(shield="beta", completeness=rule, mutant=mutant)
    r = check(sc, opts)
    assert r.violation is not None and r.exit_status == 3
    assert r.violation.tick == len(r.violation_trace) - 1  # absolute ticks, shortest trace
    # the trace replays from tick 0 to the same violation, with an independent Ledger check
    outs = replay_trace(sc, opts, r.violation_trace)
    assert outs[-1].violations and not any(o.violations for o in outs[:-1])
    path = tmp_path / "cx.mcap"
    write_counterexample(str(path), sc, opts, r.violation_trace, r.summary())
    rec = load(path)
    report = verify.verify(rec)
    assert not report.ok
    kinds = {f.kind for f in report.findings}
    assert kinds & {"two robots in one cell", "swap", "entered a cell it had not announced",
                    "translation with an incomplete inbox", "entered a cell blocked by another robot",
                    "entered a cell in another robot's reach set", "centre distance below 2 r_d"}


def test_every_mutant_is_covered():
    assert {m for m, _, _ in MUTANT_RUNS} == set(MUTANTS)


def test_ledger_flags_the_no_widening_trace():
    """The reach-set breach itself (not only its collision) is caught by fleet.safety.ledger."""
    sc = suite_scenario("2x3", 2)
    opts = CheckOptions(shield="beta", completeness="reach", mutant="no-widening")
    r = check(sc, opts)
    outs = replay_trace(sc, opts, r.violation_trace)
    kinds = {v.kind for v in outs[-1].violations}
    assert "entered a cell in another robot's reach set" in kinds


def test_mutant_patches_are_undone():
    import robot_agent.step as s
    before = (s._check, s.reach_view, s.knowledge)
    check(suite_scenario("2x3", 2), CheckOptions(completeness="reach", mutant="ignore-next"))
    assert (s._check, s.reach_view, s.knowledge) == before


@pytest.mark.parametrize("rule", ["reach", "strict"])
def test_the_rejoin_announcement_has_no_mutant(rule):
    """docs/assurance.md "Mutants": with ``step._rejoin_announcement`` left out (a rejoined
    controller announces its planned next cell instead of its own, as before the rule) the halts
    search is still safe, on a graph of its own (the patch is live): the rule is not a safety rule
    under this model, so it has no ``--mutant``.  Should this ever find a violation, add one."""
    sc = suite_scenario("2x2", 2)
    opts = CheckOptions(shield="alpha", completeness=rule, halts=True)
    real = check(sc, opts)
    with mock.patch.object(step_mod, "_rejoin_announcement", lambda cfg, new, news: new):
        blind = check(sc, opts)
    assert real.exit_status == 0 and real.violation is None and real.complete
    assert blind.exit_status == 0 and blind.violation is None and blind.complete, \
        "without the rule a violation is reachable: it is a safety rule now, give it a --mutant"
    assert blind.states != real.states, "the patch did not take effect"


# ---------------------------------------------------------------------------------------------
# the CLI
# ---------------------------------------------------------------------------------------------

def test_cli_safe_exit_0(capsys):
    assert cli.main(["check", "--scenario", "2x2", "--shield", "alpha", "--completeness", "strict",
                     "--no-lookahead"]) == 0
    out = capsys.readouterr().out
    assert "2x2-n2: safe  states 528  transitions 2517" in out


def test_cli_json(capsys):
    assert cli.main(["check", "--scenario", "2x2", "--shield", "alpha", "--completeness", "strict", "--json",
                     "--no-lookahead"]) == 0
    lines = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    assert lines[0]["states"] == 528 and lines[-1]["total"]["exit"] == 0
    for key in ("transitions", "depth", "seconds", "peak_mib", "states_per_s"):
        assert key in lines[0]


def test_cli_no_liveness_is_the_same_safety_search_without_the_edges(capsys):
    """--no-liveness (safety only, for big searches): the same graph counted, no edge arrays kept,
    and liveness reported as not computed rather than as 0 stuck states."""
    argv = ["check", "--scenario", "t-junction", "--robots", "3", "--shield", "beta", "--completeness", "strict",
            "--json"]
    assert cli.main(argv) == 0
    full = json.loads(capsys.readouterr().out.splitlines()[0])
    assert cli.main([*argv, "--no-liveness"]) == 0
    lines = capsys.readouterr().out.splitlines()
    safe, total = json.loads(lines[0]), json.loads(lines[1])["total"]
    keys = ("states", "transitions", "edges", "depth", "goal_states", "complete", "violation")
    assert {k: safe[k] for k in keys} == {k: full[k] for k in keys}
    assert full["stuck_states"] == 5528 and safe["stuck_states"] is None and total["stuck_states"] is None


def test_cli_counterexample_exit_3(tmp_path, capsys):
    path = tmp_path / "cx.mcap"
    rc = cli.main(["check", "--scenario", "2x3", "--mutant", "no-widening", "--counterexample", str(path)])
    assert rc == 3
    out = capsys.readouterr().out
    assert "shortest counterexample" in out and path.exists()
    assert cli.main(["verify", str(path)]) == 3
    assert cli.main(["replay", str(path), "--plot", str(tmp_path / "x.png")]) == 0


def test_cli_max_states_exit_1(capsys):
    assert cli.main(["check", "--scenario", "2x2", "--max-states", "10"]) == 1
    assert "INCOMPLETE" in capsys.readouterr().out


@pytest.mark.parametrize("argv,option", [
    (["--scenario", "2x2", "--robots", "5"], "--robots"),
    (["--scenario", "2x2", "--completeness", "strict", "--max-late", "2"], "--max-late"),
    (["--scenario", "nowhere"], "--scenario"),
    (["--scenario", "2x2", "--max-states", "0"], "--max-states"),
    (["--scenario", "2x2", "--mutant", "no-completeness"], "--mutant"),
])
def test_cli_bad_input_exit_2(argv, option, capsys):
    assert cli.main(["check", *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and option in err[0]


def test_all_placements_on_a_tiny_map():
    from fleet.assurance.check import all_placements
    grid = suite_scenario("2x2", 2).grid
    scs = list(all_placements(grid, 2, "2x2"))
    assert len(scs) == 12 * 12  # 4*3 ordered starts x 4*3 ordered targets, headings 0
    assert len(list(all_placements(grid, 2, "2x2", all_headings=True))) == 144 * 16
    for sc in scs[:4]:
        r = check(sc, CheckOptions(shield="alpha", completeness="strict"))
        assert r.violation is None and r.complete


def test_monitor_is_independent_of_the_robot():
    """The monitor's why_not comes from the Ledger fed with deliveries, not from the robot."""
    led = Ledger(suite_scenario("2x2", 2).grid, (1, 2), {1: (0, 0), 2: (1, 1)}, "strict", False)
    led.begin(1, {}, {})
    assert led.why_not(1, (1, 0)).startswith("incomplete")
    v = check_tick(1, {1: (0, 0), 2: (1, 1)}, {1: (1, 0), 2: (1, 1)}, {1: (1, 0)}, {}, {},
                   {1: led.why_not(1, (1, 0))})
    assert [x.kind for x in v] == ["translation with an incomplete inbox"]
    assert DROP == -1


# ---------------------------------------------------------------------------------------------
# the monitor's memory and the age cap (docs/assurance.md, "Reductions")
# ---------------------------------------------------------------------------------------------

def _keys(model: Model, limit: int) -> list[int]:
    """The canonical states of ``model`` in BFS order (at most ``limit``), via the fast path."""
    key0 = model.canon(model.initial())
    seen, order = {key0}, [key0]
    for key in order:
        for base, plist, *_rest in model.groups(key):
            for p in plist:
                kk = base | p
                if kk not in seen and len(order) < limit:
                    seen.add(kk)
                    order.append(kk)
    return order


@pytest.mark.parametrize("name,shield,late,halts,limit", [("2x3", "beta", 0, False, 4000),
                                                         ("2x2", "beta", 1, False, 3000),
                                                         ("2x2", "alpha", 0, True, 3000)])
def test_monitor_memory_mirrors_the_robot_memory(name, shield, late, halts, limit):
    """In every reached state the monitor's rebuilt memory of robot i is exactly the projection
    of robot i's own memory (newest packet per sender: age, cell, next, blocked, real), and is
    empty exactly when i is halted.  So it is a function of the robot states: keeping it in the
    key multiplies no state (and dropping it would merge none); it is kept, because the monitor
    must stay independent of the robot's own bookkeeping."""
    model = Model(suite_scenario(name, 2), CheckOptions(shield=shield, completeness="reach", max_late=late,
                                                        halts=halts))
    keys = _keys(model, limit)
    assert len(keys) == limit
    halted_seen = False
    for key in keys:
        lm_id = model._misc.items[(key >> 32) & 0xFFFFFFFF][0]
        for i, row in zip(model.roster, model._lm.items[lm_id]):
            st = model._rs.items[(key >> model._sh_r[i]) & 0xFFFFFFFF]
            if st is None:
                assert row is None
                halted_seen = True
                continue
            proj = tuple((s, (p.tick, tuple(p.cell), tuple(p.next_cell), tuple(sorted(tuple(c) for c in p.blocked)),
                              p.seq >= 0)) for s, p in st.memory)
            assert row == proj
    assert halted_seen == halts


@pytest.mark.parametrize("name,shield,late,mutant", [("2x2", "alpha", 0, None), ("pocket", "alpha", 0, None),
                                                    ("2x2", "beta", 1, None), ("2x3", "beta", 0, "no-widening")])
def test_union_age_cap_is_a_quotient(name, shield, late, mutant):
    """The age cap at the saturation of Ball(cell) u Ball(next) (reduce) merges only states the
    coarser cap max(sat(cell), sat(next)) keeps apart: the reduced state set is exactly the
    image of the unreduced one, every merged pair has the same successors (mapped) and the
    same violations, and the verdicts agree."""
    sc = suite_scenario(name, 2)
    mk = lambda u: Model(sc, CheckOptions(shield=shield, completeness="reach", max_late=late, mutant=mutant,
                                          reduce=u))
    fine, coarse = mk(False), mk(True)
    from contextlib import ExitStack

    from fleet.assurance.check import mutant_patches
    with ExitStack() as stack:
        for p in mutant_patches(mutant):
            stack.enter_context(p)
        limit = 6000
        kf = _keys(fine, limit)
        kc = _keys(coarse, limit)
        image = {coarse.canon(fine.decanon(k)) for k in kf}
        if len(kf) < limit:  # complete: the reduced set is exactly the image
            assert image == set(kc)
        assert len(image) <= len(kf)
        for k in kf[:400]:
            img = coarse.canon(fine.decanon(k))
            succ_f = {}
            for base, plist, _m, viols, _g, _meta in fine.groups(k):
                for p in plist:
                    succ_f.setdefault(coarse.canon(fine.decanon(base | p)), set()).add(bool(viols))
            succ_c = {}
            for base, plist, _m, viols, _g, _meta in coarse.groups(img):
                for p in plist:
                    succ_c.setdefault(base | p, set()).add(bool(viols))
            assert succ_f == succ_c
    rf = check(sc, CheckOptions(shield=shield, completeness="reach", max_late=late, mutant=mutant, reduce=False,
                                max_states=limit, liveness=False))
    rc = check(sc, CheckOptions(shield=shield, completeness="reach", max_late=late, mutant=mutant,
                                max_states=limit, liveness=False))
    assert (rf.violation is None) == (rc.violation is None)
    if mutant is None and rf.complete:
        assert rc.complete and rc.states < rf.states and rc.depth <= rf.depth


def test_reach_counts_with_and_without_the_reductions():
    """2x2 alpha reach: the unreduced search explores the graph measured before the reductions
    (2226 states, 11603 transitions, depth 8); the reductions merge it to 951 states."""
    sc = suite_scenario("2x2", 2)
    full = check(sc, CheckOptions(shield="alpha", completeness="reach", reduce=False, lookahead=False))
    red = check(sc, CheckOptions(shield="alpha", completeness="reach", lookahead=False))
    assert (full.states, full.transitions, full.depth) == (2226, 11603, 8)
    assert (red.states, red.transitions, red.depth) == (951, 4832, 8)
    assert full.violation is None and red.violation is None and full.complete and red.complete
    assert full.stuck_states == red.stuck_states == 0


def test_cli_no_reduce(capsys):
    assert cli.main(["check", "--scenario", "2x3", "--shield", "alpha", "--completeness", "reach",
                     "--no-reduce", "--no-lookahead", "--json"]) == 0
    lines = [json.loads(x) for x in capsys.readouterr().out.splitlines() if x.startswith("{")]
    assert lines[0]["states"] == 213
