"""A compositional safety proof for three robots: the pairwise over-approximation (docs/assurance.md).

The explicit search (:func:`fleet.assurance.check.check`) stores joint classes
``(P_1, P_2, P_3)`` (quotient.py: robot i's *part* ``P_i`` is its sensed state, last announcement,
distinct outcomes of this tick's ``step()``, the monitor's verdicts and its rebuilt memory of i).
At N = 3 under beta ``reach`` the classes are products of the robots' memories of each other, and
their number grows 3-6x a tick past 45 M.  Safety, though, is pairwise: every check of
:func:`fleet.safety.monitor.check_tick` is about one mover (its verdict, its announcement) or
about two robots (one cell, a swap, an occupied or announced cell).  So it suffices to know, for
every pair {a, b}, a set ``Pi_ab`` of part pairs that contains the projection of every reachable
class, and to check every transition of those pairs.

*The abstraction.*  ``Pi_ab`` is closed under the pair tick: from ``(P_a, P_b)`` the third robot k
sends one packet q (or nothing) that it can send from some part ``P_k`` compatible with both
(``(P_a, P_k)`` in ``Pi_ak`` and ``(P_b, P_k)`` in ``Pi_bk``); the pair's successors are the
parts of a and b for every outcome of theirs, every moved/stayed bit of their translations and
every fate of the four links into a and b (the packets of b and k to a, of a and k to b), computed by
the same memoised ``Quotient._part`` as the explicit search.

*Theorem (soundness).*  If the fixpoint has no violating pair transition, no reachable joint
transition violates an invariant.  *Proof.*  By induction on the BFS depth every reachable class
``(P_1, P_2, P_3)`` has all three pair projections in the ``Pi``: the initial class's are added
first; for a transition ``c -> c'`` choosing outcomes, stayed bits and link fates, the parts of
a and b in ``c'`` are ``_part`` of their chosen outcomes with the packets delivered to them, which
are b's (resp. a's) packet and k's packet q, and q is sendable from ``P_k`` with
``(P_a, P_k)``, ``(P_b, P_k)`` in the ``Pi`` (induction hypothesis), so the expansion of
``(P_a, P_b)`` with q and the same choices yields ``(P'_a, P'_b)``.  A violation of ``c -> c'``
is a violation of one mover or of two robots; its restriction to that pair (with the mover's
verdict, read from its own part) is a violation of that pair's expansion.  QED.

It is an over-approximation: a violation found here may be spurious (the third robot's packets
are less correlated than in the fleet).  Measured, it adds nothing on the instances whose exact
search completes in the tests: each pair set is exactly the projection of the reachable classes.  ``fleet check --pairwise`` then runs the explicit search,
which either finds the real shortest counterexample (exit 3) or does not (exit 1, inconclusive).
Liveness is not computed (an over-approximation cannot show that a goal stays reachable).
Supported: three robots, ``--max-late 0``, no ``--halts`` (the quotient's own limits).
"""
from __future__ import annotations

import time
from collections import deque
from contextlib import ExitStack
from dataclasses import dataclass, replace
from typing import Callable

from fleet.assurance.check import (BASE, CheckOptions, CheckResult, Model, Progress, check, mutant_patches,
                                   peak_rss_mib, recheck_exactly)
from fleet.assurance.quotient import M32, WHY, Part, Quotient
from fleet.mission.scenario import Scenario
from fleet.safety.monitor import Violation, check_tick
from fleet.wire.errors import UserError

NONE = -1  # "the third robot's packet reaches neither": stayed, did not send, or lost on both links


@dataclass
class AbstractViolation:
    """A violating pair transition of the over-approximation (may be spurious)."""

    pair: tuple[int, int]          # robot ids
    violation: Violation
    depth: int                     # the pair class's discovery depth (ticks from the start)
    what: str = "pair class"       # what the proof's sets hold ("pair core": knowledge.py)

    def __str__(self) -> str:
        a, b = self.pair
        v = self.violation
        return (f"MR{a}-MR{b} (a {self.what} of depth {self.depth}): {v.kind}, robots "
                f"{', '.join(f'MR{r}' for r in v.robots)} at {', '.join(map(str, v.cells))}")


class Pairwise:
    """The fixpoint of the pair tick over a :class:`Quotient`'s parts (three robots).

    Per unordered pair (a, b) (roster indices, a < b) the pair classes, each one int
    ``P_a << 32 | P_b``, with their discovery depth and the third packets scheduled for them; per
    (pair, robot, part) the partners' part ids; a FIFO worklist of classes with pending third
    packets, expanded in one batch each.
    """

    MEMO_CAP = 2_000_000  # successor-part sets kept (a cache: cleared when full)

    def __init__(self, quot: Quotient, max_states: int | None = None) -> None:
        if len(quot.roster) != 3:
            raise UserError("--robots", f"--pairwise checks three robots, got {len(quot.roster)}")
        self.q, self.m = quot, quot.m
        self.max_states = max_states
        self.pairs = ((0, 1), (0, 2), (1, 2))
        self.third = {(0, 1): 2, (0, 2): 1, (1, 2): 0}
        self._index = {p: n for n, p in enumerate(self.pairs)}
        # class -> (-1 - its depth, the third packets scheduled for it...): one tuple, no second dict
        self.cls: dict[tuple[int, int], dict[int, tuple[int, ...]]] = {p: {} for p in self.pairs}
        self.pending: dict[tuple[int, int], dict[int, list[int]]] = {p: {} for p in self.pairs}
        # partners[(x, y)][part of x] = the parts of y seen with it in a class of the pair {x, y}
        self.partners: dict[tuple[int, int], dict[int, set[int]]] = {}
        for a, b in self.pairs:
            for x, y in ((a, b), (b, a)):
                self.partners[(x, y)] = {}
        self.work: deque[int] = deque()  # class << 2 | pair index
        self.expansions = self.transitions = 0
        self.complete = True
        self.interrupted = False     # the progress callback asked to stop
        self.violation: AbstractViolation | None = None
        self._pk: dict[int, frozenset[int]] = {}   # part id -> packets it can send (ids)
        self._groups: dict[int, tuple] = {}        # part id -> its moves grouped by packet sent
        self._succ: dict[tuple, frozenset[int]] = {}
        self._got: dict[tuple, int] = {}
        self.count = 0
        self._ints: list[int] = []

    # ----- parts -----
    def _int(self, pid: int) -> int:
        """One int object per part id (the partner sets hold millions of references)."""
        ints = self._ints
        while len(ints) <= pid:
            ints.append(len(ints))
        return ints[pid]

    def part(self, pid: int) -> Part:
        return self.q._parts.items[pid]

    def packets(self, pid: int) -> frozenset[int]:
        """The packets robot's part ``pid`` can send this tick (one per sending outcome)."""
        hit = self._pk.get(pid)
        if hit is None:
            hit = self._pk[pid] = frozenset(o.pid for o in self.part(pid).outs if o.sends)
        return hit

    def groups(self, pid: int) -> tuple[tuple[int, tuple, int, frozenset], ...]:
        """Part ``pid`` resolved by its robot's own choices (outcome; moved or stayed), grouped
        by the packet sent (NONE: none, e.g. a failed translation withholds it): per group the
        packet, the (successor RobotState id, sensed code) pairs, their multiplicity and the
        end cells (memoised per part)."""
        hit = self._groups.get(pid)
        if hit is None:
            p, by = self.part(pid), {}
            for o in p.outs:
                moves = [(o.pid if o.sends else NONE, o.rid, o.scode, o.cell)]
                if o.moved:  # the adversary makes it fail: it stays and withholds its packet
                    moves.append((NONE, o.rid, p.scode, p.cell))
                for x, rid, scode, cell in moves:
                    g = by.setdefault(x, [set(), 0, set()])
                    g[0].add((rid, scode))
                    g[1] += o.mult
                    g[2].add(cell)
            hit = self._groups[pid] = tuple((x, tuple(sorted(g[0])), g[1], frozenset(g[2]))
                                            for x, g in sorted(by.items()))
        return hit

    # ----- the sets -----
    def add(self, pair: tuple[int, int], pa: int, pb: int, depth: int) -> None:
        """Add pair class (pa, pb) of ``pair``: schedule its expansions (nothing from the third
        robot k, and each packet of every k part seen with both pa and pb), and those of the
        classes of the other two pairs that it makes compatible with a new third part."""
        key = pa << 32 | pb
        cl = self.cls[pair]
        if key in cl:
            return
        if self.max_states is not None and self.count >= self.max_states:
            self.complete = False
            return
        cl[key] = (-1 - depth,)
        self.count += 1
        self.pending[pair][key] = [NONE]  # first: the class's violations are checked with it
        self.work.append(key << 2 | self._index[pair])
        a, b = pair
        k = self.third[pair]
        mine = self.partners[(b, k)].get(pb, ())
        for pk in self.partners[(a, k)].get(pa, ()):
            if pk in mine:
                for q in self.packets(pk):
                    self._schedule(pair, key, q)
        self._link(a, pa, b, pb)
        self._link(b, pb, a, pa)

    def _link(self, x: int, px: int, y: int, py: int) -> None:
        """Record that y's part py is seen with x's part px: for every class (px, pz) of the pair
        {x, z} whose z part is seen with py too, py's packets are third packets of that class."""
        self.partners[(x, y)].setdefault(px, set()).add(self._int(py))
        sends = self.packets(py)
        if not sends:
            return
        z = 3 - x - y
        pair = (x, z) if x < z else (z, x)
        zy = self.partners[(z, y)]
        for pz in self.partners[(x, z)].get(px, ()):
            if py in zy.get(pz, ()):
                key = px << 32 | pz if x < z else pz << 32 | px
                for q in sends:
                    self._schedule(pair, key, q)

    def _schedule(self, pair: tuple[int, int], key: int, q: int) -> None:
        cl = self.cls[pair]
        done = cl[key]
        if q in done:  # q >= 0 > the depth entry
            return
        cl[key] = done + (q,)
        pend = self.pending[pair]
        lst = pend.get(key)
        if lst is None:
            pend[key] = [q]
            self.work.append(key << 2 | self._index[pair])
        else:
            lst.append(q)

    def depth(self, pair: tuple[int, int], key: int) -> int:
        """The tick at which pair class ``key`` was first found (its discovery depth)."""
        return -1 - self.cls[pair][key][0]

    # ----- the pair tick -----
    def _got_id(self, r: int, pids: tuple[int, ...]) -> int:
        """The interned delivery of packets ``pids`` to robot index ``r`` (in Quotient._deliveries'
        canonical order: by sender)."""
        gk = (r, pids)
        hit = self._got.get(gk)
        if hit is None:
            m, rid = self.m, self.m.roster[r]
            es = sorted((m._entry(0, rid, pid) for pid in pids), key=m._pe_order.__getitem__)
            hit = self._got[gk] = self.q._gots.add(tuple(m._pe.items[e][2] for e in es))
        return hit

    def succ(self, r: int, pid: int, moves: tuple, partner: int, q: int) -> frozenset[int]:
        """Robot index r's successor parts from part ``pid`` by ``moves`` (one packet group), when
        its partner sent ``partner`` and the third robot ``q`` (NONE: nothing): over the
        deliveries of a subset of {partner} when q is NONE, else of the subsets containing q."""
        sk = (r, pid, moves, partner, q)
        hit = self._succ.get(sk)
        if hit is not None:
            return hit
        if q == NONE:
            sets = [()] + ([(partner,)] if partner != NONE else [])
        else:
            sets = [(q,)] + ([(partner, q)] if partner != NONE else [])
        row = self.part(pid).row
        pm, qt = self.q._pmemo, self.q
        out = set()
        for pids in sets:
            g = self._got_id(r, pids)
            for rid, scode in moves:
                pk = (r, rid, scode, g, row)
                p = pm.get(pk)
                if p is None:
                    p = pm[pk] = qt._part(r, rid, scode, g, row)
                out.add(p)
        if len(self._succ) >= self.MEMO_CAP:
            self._succ.clear()
        hit = self._succ[sk] = frozenset(out)
        return hit

    def expand(self, pair: tuple[int, int], key: int, qs: list[int]) -> list[Violation]:
        """Every resolution of pair class ``key`` with each third packet in ``qs`` (NONE: none
        arrives): successors added, the pair's violations returned (the first one found).

        A robot's successor part depends on its own move and on the packets delivered to it
        (a subset of its partner's packet and q), so the moves are grouped by the packet they
        send: per (packet of a, packet of b) the successors are A x B, A = a's parts for the
        deliveries without q (A0) or with q (Aq), likewise B; NONE adds A0 x B0, a packet q the
        rest, Aq x (B0 | Bq) and A0 x Bq.  The violations depend on the end cells only, so they
        are checked once per class, in its NONE expansion (always its first batch).
        """
        a, b = pair
        pa, pb = key >> 32, key & M32
        ga, gb = self.groups(pa), self.groups(pb)
        if NONE in qs:
            viols = self._violations(pair, pa, pb, ga, gb)
            if viols:
                return viols
        depth = self.depth(pair, key) + 1
        add = self.add
        for xa, ma, mult_a, _ca in ga:
            for xb, mb, mult_b, _cb in gb:
                a0 = self.succ(a, pa, ma, xb, NONE)
                b0 = self.succ(b, pb, mb, xa, NONE)
                fa, fb = 2 if xb != NONE else 1, 2 if xa != NONE else 1
                for q in qs:
                    if q == NONE:
                        self.transitions += mult_a * mult_b * fa * fb
                        for sa in a0:
                            for sb in b0:
                                add(pair, sa, sb, depth)
                        continue
                    self.transitions += mult_a * mult_b * 4 * fa * fb
                    aq = self.succ(a, pa, ma, xb, q)
                    bq = self.succ(b, pb, mb, xa, q)
                    for sa in aq:
                        for sb in b0:
                            add(pair, sa, sb, depth)
                        for sb in bq:
                            add(pair, sa, sb, depth)
                    for sa in a0:
                        for sb in bq:
                            add(pair, sa, sb, depth)
        return []

    def _violations(self, pair, pa: int, pb: int, ga, gb) -> list[Violation]:
        """The pair's violations over every combination of the two robots' end cells."""
        ids = (self.m.roster[pair[0]], self.m.roster[pair[1]])
        parts = (self.part(pa), self.part(pb))
        before = {ids[0]: parts[0].cell, ids[1]: parts[1].cell}
        announced = {ids[0]: parts[0].announced, ids[1]: parts[1].announced}
        whys = (dict(parts[0].why), dict(parts[1].why))
        for ca in set().union(*(g[3] for g in ga)):
            for cb in set().union(*(g[3] for g in gb)):
                cells = (ca, cb)
                why = {i: WHY[whys[n][c]] for n, (i, c) in enumerate(zip(ids, cells)) if c != before[i]}
                viols = check_tick(BASE, before, dict(zip(ids, cells)), announced, {}, {}, why)
                if viols:
                    return viols
        return []

    def run(self, key0: int, progress: Progress | None = None) -> None:
        """The fixpoint from the initial class ``key0`` (stops at the first violation).

        Depths are discovery depths: a class first found through a third packet scheduled late
        can have a shorter path, so a depth is an upper bound on the tick it is first reached."""
        if key0 & M32 != self.q._empty:  # pragma: no cover - --max-late 0: nothing left in flight
            raise ValueError("pairwise: packets left in flight in the initial class")
        parts0 = [(key0 >> sh) & M32 for sh in self.q._sh]
        for pair in self.pairs:
            self.add(pair, parts0[pair[0]], parts0[pair[1]], 0)
        last = 0.0
        while self.work:
            t = self.work.popleft()
            pair, key = self.pairs[t & 3], t >> 2
            qs = self.pending[pair].pop(key)
            self.expansions += len(qs)
            viols = self.expand(pair, key, qs)
            if viols:
                ids = (self.m.roster[pair[0]], self.m.roster[pair[1]])
                self.violation = AbstractViolation(ids, viols[0], self.depth(pair, key))
                self.complete = False
                return
            if progress is not None and time.perf_counter() - last > 0.5:
                last = time.perf_counter()
                if progress(self.count, len(self.work), self.depth(pair, key)):
                    self.complete, self.interrupted = False, True
                    return


def validate_pairwise(opts: CheckOptions, flag: str = "--pairwise") -> None:
    """The options a compositional proof supports (the quotient's: nothing late, no halts)."""
    if opts.max_late:
        raise UserError("--max-late", f"{flag} supports only --max-late 0")
    if opts.halts:
        raise UserError("--halts", f"not supported with {flag}")


def run_compositional(sc: Scenario, opts: CheckOptions, flag: str, method: str, solve: Callable[[Quotient], object]
                      ) -> tuple[CheckResult, Model, Quotient, object]:
    """Validate a three-robot compositional proof, build its model and quotient under the
    mutant's patches, and run ``solve`` on them; the result has the common fields filled in
    (``seconds`` included), the proof's own are for the caller."""
    if len(sc.robots) != 3:
        raise UserError("--robots", f"{flag} checks three robots, got {len(sc.robots)}")
    validate_pairwise(opts, flag)
    t0 = time.perf_counter()
    with ExitStack() as stack:
        for p in mutant_patches(opts.mutant):
            stack.enter_context(p)
        model = Model(sc, opts)
        quot = Quotient(model)
        out = solve(quot)
    res = CheckResult(sc.name, len(sc.robots), opts.shield, opts.completeness, opts.max_late, opts.halts,
                      opts.mutant, liveness=False, method=method)
    res.merged_timers = opts.merge_timers  # the pair ticks ran on the merged yield timers
    res.seconds = time.perf_counter() - t0
    res.step_calls, res.memo_hits = model.step_calls, model.memo_hits
    return res, model, quot, out


def check_pairwise(sc: Scenario, opts: CheckOptions, progress: Progress | None = None
                   ) -> CheckResult:
    """The pairwise fixpoint of three robots on ``sc`` under ``opts``: ``complete`` and no
    ``abstract_violation`` is a proof that no reachable transition violates an invariant."""
    def solve(quot: Quotient) -> Pairwise:
        pw = Pairwise(quot, opts.max_states)
        pw.run(quot.class_of(quot.m.canon(quot.m.initial())), progress)
        return pw

    res, model, quot, pw = run_compositional(sc, opts, "--pairwise", "pairwise", solve)
    res.pair_classes = {f"MR{model.roster[a]}-MR{model.roster[b]}": len(c) for (a, b), c in pw.cls.items()}
    # transitions: the pair expansions' resolutions (the third robot's multiplicities are not
    # counted, so not comparable with the explicit search's); edges: the expansions
    res.states, res.transitions, res.edges = pw.count, pw.transitions, pw.expansions
    res.depth = max((-1 - t[0] for c in pw.cls.values() for t in c.values()), default=0)
    res.complete, res.interrupted = pw.complete, pw.interrupted
    res.abstract_violation = str(pw.violation) if pw.violation else None
    res.tables = {"parts": len(quot._parts), "expansions": pw.expansions, "part_memo": len(quot._pmemo)}
    res.peak_mib = peak_rss_mib()
    return res


def decide(res: CheckResult, sc: Scenario, opts: CheckOptions, progress: Progress | None
           ) -> CheckResult:
    """A compositional proof's result, decided: as it is when no pair transition violates;
    otherwise the explicit search (safety only, same bounds) decides: its result, with the real
    shortest counterexample, when it finds one; else the proof's result, inconclusive."""
    if res.abstract_violation is None:
        return res
    out = recheck_exactly(res, lambda: check(sc, replace(opts, liveness=False), progress),
                          f"{res.method}, then explicit", res.abstract_violation)
    out.pair_classes = res.pair_classes
    return out


def prove(sc: Scenario, opts: CheckOptions, progress: Progress | None = None
          ) -> CheckResult:
    """``fleet check --pairwise``: the pairwise proof, decided by :func:`decide`."""
    return decide(check_pairwise(sc, opts, progress), sc, opts, progress)


__all__ = ["Pairwise", "AbstractViolation", "check_pairwise", "decide", "prove", "validate_pairwise",
           "run_compositional"]
