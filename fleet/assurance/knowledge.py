"""Pairwise knowledge sets: ``fleet check --knowledge-sets``, a compositional safety proof for three
robots whose robots' memories are kept as sets (docs/assurance.md, "Pairwise knowledge sets").

The explicit search stores joint classes; at N = 3 under beta ``reach`` they are products of the
robots' memories of each other (each lost link varies one independently), and their number grows
3-6x a tick past 45 M on 3x3-centre.  ``--pairwise`` (pairwise.py) splits the classes into pairs
of parts, but a part still carries its robot's memory, so the pairs multiply memories too.

*The abstraction.*  Split robot r's share of a tick-start state into its *core*
``x_r = (controller state without memory, sensed state, packet sent at the previous tick or
NONE)`` and its *knowledge* ``m_r = (memory, the monitor's rebuilt memory row of r)``.  Per
unordered pair {a, b} keep a set of pair cores ``(x_a, x_b)``, and per pair core the two sets of
knowledge ``K_a``, ``K_b`` that a and b can hold there.  The third robot k enters through its
packet q: ``sent(x_k)`` for any ``x_k`` seen with both (``(x_a, x_k)`` a pair core of {a, k} and
``(x_b, x_k)`` one of {b, k}), or nothing.  The pair tick: for each such q, every knowledge of a
in ``K_a`` and of b in ``K_b``, every delivery to a (a subset of b's packet and q) and to b, every
outcome of their ``step()`` (``Quotient._part``, memoised, the same as the explicit search), and
every moved/stayed bit; each successor pair core gets the successors' knowledge.

*Theorem (soundness).*  If the fixpoint is complete and no pair transition violates an
invariant, no reachable joint transition does.  *Proof.*  Invariant: for every reachable state
``(x_1, x_2, x_3, m_1, m_2, m_3)`` and pair {a, b}, ``(x_a, x_b)`` is a pair core with ``m_a`` in
``K_a`` and ``m_b`` in ``K_b``.  It holds initially (the initial state's projections are added
first).  A joint transition chooses per robot its deliveries, its outcome of ``step()`` and its
moved bit.  Robot r's outcome is a function of ``(x_r, m_r)`` and its delivery (``_part``'s
arguments); a's delivery is a subset of b's packet and k's packet ``q = sent(x_k)``, and q is
among the pair core's third packets because ``(x_a, x_k)`` and ``(x_b, x_k)`` are pair cores (the
invariant).  So the expansion of ``(x_a, x_b)`` with q and the same choices yields the
successors' ``(x'_a, x'_b)`` and adds ``m'_a``, ``m'_b``.  A violation of a joint transition is one
of a mover or of two robots (``test_every_invariant_is_about_one_mover_or_two_robots``), and
every quantity it reads (cells, announcements, a mover's verdict from its own part) is the same
in that pair's transition.  QED.

An over-approximation: knowledge of a and b is decorrelated from the third robot's actual state
and from each other's across pair cores, so a violation found here may be spurious;
:func:`prove` then runs the explicit search (exit 3 with the real shortest counterexample, or
its verdict, else exit 1, never 0).  Measured on every instance whose canonical states the tests
enumerate, the pair cores and knowledge sets are exactly the projections of the reachable
states.  Liveness is not computed.  Supported: three robots, ``--max-late 0``, no ``--halts``
(the quotient's own limits); with ``--merge-timers`` it runs on the merged model.
"""
from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from dataclasses import fields, replace

from fleet.assurance import checkpoint
from fleet.assurance.check import (
    BASE,
    M32,
    CheckOptions,
    CheckResult,
    Progress,
    _Table,
    peak_rss_mib,
)
from fleet.assurance.pairwise import (
    AbstractViolation,
    decide,
    run_compositional,
    validate_pairwise,
)
from fleet.assurance.quotient import WHY, Quotient
from fleet.mission.scenario import Scenario
from fleet.safety.monitor import Violation, check_tick
from fleet.wire.errors import UserError
from robot_agent.step import strict_reads

NONE = -1      # no packet: nothing sent at the previous tick (or withheld after a failed move)
PAIRS = ((0, 1), (0, 2), (1, 2))
_MISS = object()
AUDIT_FIRST = 256   # merged parts re-checked against the plain computation (KnowledgeSets._merged),
AUDIT_EVERY = 256   # then one in this many
RESOLVED_MAX = 1 << 20  # the outcome sets KnowledgeSets._resolve keeps before it starts afresh
ABSORB_MAX = 1 << 22    # the (knowledge, delivery) -> knowledge after kept (_resolve_one): 3 GB uncapped
                        # at 460,665 pair cores of 2x3-n3 beta reach (29.5 M entries)
Core = tuple[int, int, int]     # (controller state id without memory, sensed code, packet id or NONE)
Know = int                      # id of (memory id, monitor row id) in KnowledgeSets.knows
Bits = int                      # a set of knowledge of one robot and controller state (KnowledgeSets.bit)
Key = tuple                     # one outcome as the pair tick reads it (see KnowledgeSets._outs)


def _successors(o: Key, x: Core) -> tuple[Core, ...]:
    """The successor cores of one outcome ``o`` of core x: it moved (its packet goes out if it
    sends), and, if it translates, it stayed instead (the same sensed state, its packet withheld)."""
    moved = (o[0], o[1], o[2] if o[4] else NONE)
    return (moved, (o[0], x[1], NONE)) if o[3] else (moved,)


class KnowledgeSets:
    """The fixpoint of the pair tick over pair cores with knowledge sets (three robots).

    ``cores[pair][(x_a, x_b)] = [K_a, K_b, depth, K_a expanded, K_b expanded, third packets
    expanded]``; ``partners[(r, s)][x_r]`` the cores of s seen
    with ``x_r`` (the third packets come from there); a FIFO worklist of pair cores to expand
    again (their knowledge grew, or a new third packet may have appeared).

    A knowledge set is a bit set (one int): the knowledge robot index n holds beside controller
    state s is numbered per (n, s) in order of discovery (:meth:`bit`), so ``K_a`` is a set of
    numbers of (a, x_a's state) and a union, difference or subset test is one integer operation.
    Frozensets of global ids took 10-20x the memory (about 8 KB for 120 knowledge).
    """

    def __init__(self, quot: Quotient, max_states: int | None = None, absorb: bool = True) -> None:
        """``absorb``: under ``reach``, memoise the outcomes on the knowledge after the
        deliveries (:meth:`_absorbed`), under ``strict`` step() on what it reads of them
        (:meth:`_strict_outs`); the fixpoint is the same, the work is less."""
        if len(quot.roster) != 3:
            raise UserError("--robots", f"--knowledge-sets checks three robots, got {len(quot.roster)}")
        self.q, self.m = quot, quot.m
        self.max_states = max_states
        self.cores: dict[tuple[int, int], dict[tuple[Core, Core], list]] = {p: {} for p in PAIRS}
        self.partners: dict[tuple[int, int], dict[Core, set[Core]]] = {
            (r, s): {} for r in range(3) for s in range(3) if r != s}
        self._by_side: dict[tuple, set[tuple[Core, Core]]] = {}   # (pair, side, core) -> pair cores
        self.work: deque[tuple[tuple[int, int], tuple[Core, Core]]] = deque()
        self._queued: set = set()
        self.states = _Table()       # controller states without memory
        self.memories = _Table()
        self.knows = _Table()        # knowledge: (memory id, monitor row id), named by one int
        self._index: dict[tuple[int, int], dict[Know, int]] = {}   # (n, state) -> knowledge -> its bit
        self._numbered: dict[tuple[int, int], list[Know]] = {}    # (n, state) -> the knowledge by bit
        self._split_memo: dict[int, tuple[int, int]] = {}
        self._join_memo: dict[tuple[int, int], int] = {}
        self._outs_memo: dict[tuple[int, int], list[tuple[Key, Bits]]] = {}
        self._resolved: dict[tuple, dict[Key, Bits]] = {}   # see _resolve
        # the memo after the deliveries (see _absorbed, _resolve): (knowledge, delivery) -> the
        # knowledge after the deliveries, and per (robot, core) that knowledge -> its part
        self.absorb = absorb and quot.m.reach
        self.on_reads = absorb and not quot.m.reach   # under strict: step() memoised on its reads (_strict_outs)
        self._absorb_memo: dict[int, int | None] = {}   # (know << 32) | delivery -> after
        self._afters = _Table()   # knowledge after the deliveries: (memory, monitor row)
        self._after_part: dict[tuple, dict[int, int]] = {}   # (n, core) -> after -> part
        self._met: dict[tuple, Bits] = {}   # (n, state, sensed, delivery) -> the knowledge met there
        # under strict, step()'s outcomes memoised on what it reads of the delivery (_strict_outs)
        self._reads = _Table()
        self._reads_memo: dict[tuple[int, int, int, int], tuple] = {}
        self.shared = self.shared_audited = 0
        # third packets by what a receiver reads of them (read_class): strict only, as under reach
        # the delivered packet goes into the memory (with --no-reduce its heading and arrived flag too)
        self.by_class = not quot.m.reach
        self._rep: dict[int, int] = {}
        self._class_rep: dict = {}
        self.parts_computed = 0
        # the audit of merged parts (_merged): the first ones, then a sample through the run
        self.audit_first, self.audit_every = AUDIT_FIRST, AUDIT_EVERY
        self.merges = self.audited = 0
        self._viol_memo: dict[tuple, dict[tuple, list[Violation]]] = {}   # see expand
        self.expansions = self.transitions = self.count = 0
        self.complete = True
        self.interrupted = False     # the progress callback asked to stop
        self.capped = False          # a pair core was refused at max_states
        self.started = False         # the initial state's pair cores are in (run goes on from here)
        self.seconds_before = 0.0    # the search's time in earlier runs (resumed from a checkpoint)
        self.violation: AbstractViolation | None = None

    # ----- robot states: core and knowledge -----
    def split(self, rid: int) -> tuple[int, int]:
        """A canonical RobotState id as (its state without memory, its memory), interned."""
        hit = self._split_memo.get(rid)
        if hit is None:
            st = self.m._rs.items[rid]
            hit = self._split_memo[rid] = (self.states.add(replace(st, memory=())), self.memories.add(st.memory))
        return hit

    def join(self, sid: int, mid: int) -> int:
        """The inverse of :meth:`split` (canonical forms are per field, so joining is exact)."""
        k = (sid, mid)
        hit = self._join_memo.get(k)
        if hit is None:
            hit = self._join_memo[k] = self.m._rs.add(replace(self.states.items[sid], memory=self.memories.items[mid]))
        return hit

    # ----- knowledge sets as bits -----
    def bit(self, n: int, sid: int, know: Know) -> Bits:
        """The one-element knowledge set {know} of robot index n beside controller state ``sid``."""
        index = self._index.get((n, sid))
        if index is None:
            index = self._index[(n, sid)] = {}
            self._numbered[(n, sid)] = []
        b = index.get(know)
        if b is None:
            b = index[know] = len(index)
            self._numbered[(n, sid)].append(know)
        return 1 << b

    def members(self, n: int, sid: int, bits: Bits) -> tuple[Know, ...]:
        """The knowledge in set ``bits`` of robot index n beside controller state ``sid``."""
        numbered, out = self._numbered.get((n, sid), ()), []
        while bits:
            low = bits & -bits
            out.append(numbered[low.bit_length() - 1])
            bits ^= low
        return tuple(out)

    def held(self) -> dict[tuple[int, int], dict[tuple[Core, Core], tuple[frozenset, frozenset, int]]]:
        """``cores`` with the knowledge sets as frozensets of knowledge ids (for reading)."""
        return {(a, b): {(xa, xb): (frozenset(self.members(a, xa[0], ka)), frozenset(self.members(b, xb[0], kb)), d)
                         for (xa, xb), (ka, kb, d, *_expanded) in c.items()} for (a, b), c in self.cores.items()}

    def _outs(self, n: int, x: Core, know: Know, got: int) -> list[tuple[Key, Bits]]:
        """Robot index n's outcomes from core x with knowledge ``know`` and delivery ``got``: per
        outcome (successor state id, sensed code if it moves, packet, moved, sends, cell entered,
        the monitor's verdict code on it) and the successor knowledge.  The plain memo, on the
        knowledge before the deliveries; under ``reach`` :meth:`_resolve` memoises on the
        knowledge after them wherever :meth:`_absorbed` applies."""
        pmemo = self.q._pmemo
        pk = self._part_args(n, x, know, got)
        p = pmemo.get(pk)
        if p is None:
            p = pmemo[pk] = self._compute(n, x, know, got)
        return self._outs_of(n, p)

    def _part_args(self, n: int, x: Core, know: Know, got: int) -> tuple[int, int, int, int, int]:
        """The arguments of ``Quotient._part`` (and the key of its plain memo) for robot index n
        at core x with knowledge ``know`` and delivery ``got``."""
        mid, row = self.knows.items[know]
        return n, self.join(x[0], mid), x[1], got, row

    def _merged(self, n: int, x: Core, know: Know, got: int, p: int) -> None:
        """A (knowledge, delivery) seen for the first time whose knowledge after the deliveries
        already has part ``p``, computed from another knowledge: the memo's one step of trust.
        The first ``audit_first`` of them and every ``audit_every``-th one after are audited."""
        self.merges += 1
        every = self.audit_every
        if self.merges <= self.audit_first or (every and self.merges % every == 0):
            self._audit(n, x, know, got, p)

    def _audit(self, n: int, x: Core, know: Know, got: int, p: int) -> None:
        """Recompute a merged part from the knowledge before the deliveries, the real step() and
        the monitor (the whole part: outcomes, verdicts, row); stop if it differs."""
        self.audited += 1
        plain = self.q._part(*self._part_args(n, x, know, got))
        if plain != p:
            raise RuntimeError(
                f"--knowledge-sets: robot MR{self.m.roster[n]}'s step() or the monitor reads a memory entry that "
                "a delivery overwrites (the lemma of KnowledgeSets._absorbed fails), so its memo is unsound "
                "here; KnowledgeSets(absorb=False) computes without it")

    def _compute(self, n: int, x: Core, know: Know, got: int) -> int:
        """The part of robot index n from core x, knowledge ``know`` and delivery ``got``: the
        real step() over every random branch and the monitor's verdicts (Quotient._part); under
        ``strict`` the step() outcomes come from :meth:`_strict_outs`."""
        self.parts_computed += 1
        args = self._part_args(n, x, know, got)
        outs = self._strict_outs(*args[:4]) if self.on_reads else None
        p = self.q._part(*args, outs=outs)
        self.m._omemo.clear()   # the model's caches of one step(): never hit again here, the parts are
        self.m._rconc.clear()   # memoised above them (measured: 0 hits, 40 % of the memory at 2,000 pair cores)
        return p

    def _strict_outs(self, n: int, rid: int, scode: int, got: int) -> tuple:
        """Under ``strict``: robot index n's step() outcomes from robot state ``rid`` sensing
        ``scode`` with delivery ``got``, memoised on what step() reads of the delivery
        (:func:`robot_agent.step.strict_reads`: P, P', B, T, completeness and the cells on
        waiting robots' paths), not on the delivery itself.

        Sound by the lemma of ``strict_reads`` (deliveries with equal reads give equal results
        but for the accepted and rejected packets, which the search does not read); the
        monitor's verdicts, which read the packets one by one, are still computed per delivery
        (Quotient._part).  Measured on 2x3-n3 beta strict at 590,779 pair cores: 3,942,658
        deliveries met by a robot state, 880,273 distinct reads.  Audited like the merges of
        the reach memo: the first ``audit_first`` reuses and one in ``audit_every`` after are
        recomputed from the delivery, and a difference stops the run."""
        m = self.m
        st = m._concrete_state(rid, BASE)
        info, complete, waiting = strict_reads(m.cfgs[m.roster[n]], st, self.q.packets(got))
        reads = self._reads.add((*(getattr(info, f.name) for f in fields(info)), complete, waiting))
        key = (n, rid, scode, reads)
        outs = self._reads_memo.get(key)
        if outs is None:
            outs = self._reads_memo[key] = self.q.step_outs(n, rid, scode, got)
            return outs
        self.shared += 1
        every = self.audit_every
        if self.shared <= self.audit_first or (every and self.shared % every == 0):
            self.shared_audited += 1
            if self.q.step_outs(n, rid, scode, got) != outs:
                raise RuntimeError(
                    f"--knowledge-sets: robot MR{m.roster[n]}'s step() reads more of its strict inbox than "
                    "robot_agent.step.strict_reads says (two deliveries with equal reads gave different outcomes), "
                    "so the memo on the reads is unsound here")
        return outs

    def _absorbed(self, know: Know, got: int) -> int | None:
        """The knowledge after delivery ``got``: (memory, monitor row), interned apart from the
        tables of held knowledge (an id of ``_afters``); None where the shortcut below does not apply.

        *Lemma.*  Under ``reach`` step() reads its delivery only through
        :func:`robot_agent.memory.update_memory` (``receive``; ``accepted`` and ``rejected``
        leave the tick's state and packet untouched), and the monitor only through
        ``Ledger._absorb`` (its ``why_not`` reads the memory row, never the copies, under
        ``reach``).  With nothing late every delivered packet is of tick k-1 (age 0 here), one
        per sender, and newer than anything held (held ages are >= 1 at a tick's start), so
        both replace the sender's entry by the delivered packet, and neither reads the entry
        replaced.  Hence a robot's part is a function of its core and this knowledge after the
        deliveries (which determines the delivery: its age-0 entries), and knowledge that
        differs only in entries a delivery overwrites leads to one computation, not one each.
        Anything else (an age-0 entry already held, two packets of one sender; neither occurs
        with nothing late) returns None: the plain memo.  Tested: this is the canonical form of
        update_memory's and the Ledger's result, every merge of several instances and mutants
        recomputed without it, the fixpoints identical (tests/fleet/assurance/test_knowledge.py);
        and every run recomputes a sample of the parts it merges (:meth:`_merged`)."""
        q, m = self.q, self.m
        pks = [m._pk.items[pid] for pid in q._gots.items[got]]
        if any(p.tick != 0 for p in pks) or len({p.sender for p in pks}) != len(pks):
            return None
        mid, rid = self.knows.items[know]
        mem = dict(self.memories.items[mid])
        row = dict(q._rows.items[rid])
        for p in pks:
            if (p.sender in mem and mem[p.sender].tick == 0) or (p.sender in row and row[p.sender][0] == 0):
                return None
            mem[p.sender] = p
            row[p.sender] = (0, p.cell, p.next_cell, tuple(sorted(p.blocked)), True)
        return self._afters.add((tuple(sorted(mem.items())), tuple(sorted(row.items()))))

    def _outs_of(self, n: int, p: int) -> list[tuple[Key, Bits]]:
        """Part ``p``'s outcomes (of robot index n) as the pair tick reads them, with the successor
        knowledge as a one-element set."""
        q = self.q
        hit = self._outs_memo.get((n, p))
        if hit is None:
            part = q._parts.items[p]
            why = dict(part.why)
            hit = []
            for o in part.outs:
                sid, mid = self.split(o.rid)
                verdict = why.get(o.cell, 0) if o.moved else 0
                nk = self.knows.add((mid, part.row))
                hit.append(((sid, o.scode, o.pid, o.moved, o.sends, o.cell, verdict), self.bit(n, sid, nk)))
            self._outs_memo[(n, p)] = hit
        return hit

    # ----- the sets -----
    def _queue(self, pair: tuple[int, int], key: tuple[Core, Core]) -> None:
        t = (pair, key)
        if t not in self._queued:
            self._queued.add(t)
            self.work.append(t)

    def add(self, pair: tuple[int, int], xa: Core, xb: Core, ka: Bits, kb: Bits, depth: int) -> None:
        """Add knowledge to pair core (xa, xb) of ``pair`` (creating it); queue what changed."""
        key = (xa, xb)
        ent = self.cores[pair].get(key)
        if ent is None:
            if self.max_states is not None and self.count >= self.max_states:
                self.complete = False
                self.capped = True   # a core refused: no later run of this search can be complete
                return
            ent = self.cores[pair][key] = [0, 0, depth, 0, 0, 0]   # held, depth, expanded (see expand)
            self.count += 1
            self._link(pair, xa, xb)
        if ka & ~ent[0] or kb & ~ent[1]:
            ent[0] |= ka
            ent[1] |= kb
            self._queue(pair, key)

    def _link(self, pair: tuple[int, int], xa: Core, xb: Core) -> None:
        """Record a new pair core: xb is now a possible third robot for the pair cores of {a, c}
        holding xa (and xa for those of {b, c} holding xb).  Queue those it gives a new third
        packet: the ones whose c-side core is seen with it too (:meth:`third_packets`), and whose
        expansions have not had its packet's class yet (knowledge they gained is queued by
        :meth:`add`)."""
        a, b = pair
        key = (xa, xb)
        self.partners[(a, b)].setdefault(xa, set()).add(xb)
        self.partners[(b, a)].setdefault(xb, set()).add(xa)
        self._by_side.setdefault((pair, 0, xa), set()).add(key)
        self._by_side.setdefault((pair, 1, xb), set()).add(key)
        c = 3 - a - b
        for r, xr, o, other in ((a, xa, b, xb), (b, xb, a, xa)):
            if other[2] == NONE:
                continue  # it sends nothing: no new third packet
            qbit = 1 << (self.read_class(other[2]) + 1)
            pp, side = ((r, c), 0) if r < c else ((c, r), 1)
            with_c = self.partners[(o, c)].get(other, ())
            held = self.cores[pp]
            for k2 in self._by_side.get((pp, side, xr), ()):
                if k2[1 - side] in with_c and not held[k2][5] & qbit:
                    self._queue(pp, k2)

    def third_packets(self, pair: tuple[int, int], key: tuple[Core, Core]) -> list[int]:
        """NONE and the packet of every core of the third robot seen with both sides, one of
        each class of packets that differ only in what no receiver reads (:meth:`read_class`)."""
        a, b = pair
        k = 3 - a - b
        xa, xb = key
        with_a, with_b = self.partners[(a, k)].get(xa, set()), self.partners[(b, k)].get(xb, set())
        if len(with_b) < len(with_a):
            with_a, with_b = with_b, with_a
        cls = self.read_class
        qs = {cls(xk[2]) for xk in with_a if xk[2] != NONE and xk in with_b}
        return [NONE, *sorted(qs)]

    def read_class(self, pid: int) -> int:
        """The packet that stands for packet ``pid`` as a third robot's: the first one met that
        differs from it at most in its heading and arrived flag (``pid`` itself with
        ``by_class`` off, as under ``reach``).

        Why it is sound under ``strict``: a delivered packet's heading and arrived flag are read
        neither by step() (robot_agent.step.strict_reads: P, P', B, T, completeness and the
        waiting robots' paths) nor by the monitor (``Ledger._absorb`` keeps sender, tick, cell,
        next cell and blocked set), and a strict robot keeps no memory, so a delivery with the
        stand-in gives the same part, hence the same pair transitions, as one with ``pid``.  The
        third robot's own core keeps its packet.  Not under ``reach``: there the packet goes into
        the receiver's memory, and with ``--no-reduce`` its heading and arrived flag with it
        (the model's reduction erases both, so with it the classes are single packets anyway;
        a review found the first version dropping memories under ``--no-reduce``: tested).  Measured on 2x3-n3
        beta strict (590,779 pair cores): 719 packets in 337 classes, 25.4 third packets a pair
        core in 12.3 classes."""
        rep = self._rep.get(pid)
        if rep is None:
            if not self.by_class:
                return pid
            p = self.m._pk.items[pid]
            rep = self._rep[pid] = self._class_rep.setdefault(replace(p, heading=0, arrived=False), pid)
        return rep

    # ----- the pair tick -----
    def expand(self, pair: tuple[int, int], key: tuple[Core, Core]) -> list[Violation]:
        """Every resolution of pair core ``key`` with its knowledge and third packets that was not
        expanded before; the successors added, the first violation returned.

        Incremental: the pair core's entry keeps the knowledge of each side expanded and the
        third packets expanded (a bit per packet id).  A new third packet is resolved with all the
        knowledge held; an old one only if a side's knowledge grew, and then only the outcome pairs
        that gained something (:meth:`_gained_pairs`), against the outcomes of the knowledge
        expanded before.  Those are resolved again rather than kept per pair core and third
        packet (they took 15 KB a pair core, 70 % of the memory, on 2x3-n3 beta strict);
        ``_resolve``'s memo serves most of them."""
        a, b = pair
        k = 3 - a - b
        roster, sdec = self.m.roster, self.m._sdec
        xa, xb = key
        ent = self.cores[pair][key]
        ka, kb, depth, qdone, ka0, kb0 = ent[0], ent[1], ent[2], ent[5], ent[3], ent[4]
        new_a, new_b = ka & ~ka0, kb & ~kb0
        ent[3], ent[4] = ka, kb
        ia, ib = roster[a], roster[b]
        before = {ia: sdec[xa[1]][0], ib: sdec[xb[1]][0]}
        announced = {ia: self.states.items[xa[0]].announced, ib: self.states.items[xb[0]].announced}
        vmemo = self._viol_memo.setdefault((pair, xa[1], xb[1], announced[ia], announced[ib]), {})
        for q in self.third_packets(pair, key):
            qbit = 1 << (q + 1)   # NONE is bit 0
            old = qdone & qbit
            if old and not (new_a or new_b):
                continue
            qdone |= qbit
            ent[5] = qdone
            sent = tuple((roster[n], pid) for n, pid in sorted(((a, xa[2]), (b, xb[2]), (k, q))) if pid != NONE)
            dels = self.q._deliveries(sent)
            ra = self._resolve(a, xa, ka, dels[a])
            rb = self._resolve(b, xb, kb, dels[b])
            if not old:
                pairs = [(oa, ob, ra[oa], rb[ob]) for oa in ra for ob in rb]
            else:
                pairs = self._gained_pairs(ra, rb, self._resolve(a, xa, ka0, dels[a]) if new_a else ra,
                                           self._resolve(b, xb, kb0, dels[b]) if new_b else rb)
            sa, sb = {}, {}
            for oa, ob, ga, gb in pairs:
                nas = sa.get(oa) or sa.setdefault(oa, _successors(oa, xa))
                nbs = sb.get(ob) or sb.setdefault(ob, _successors(ob, xb))
                for na in nas:
                    for nb in nbs:
                        self.transitions += 1
                        vk = (na[1], nb[1], oa[6], ob[6])
                        viols = vmemo.get(vk)
                        if viols is None:
                            viols = vmemo[vk] = self._violations(before, announced, (ia, ib), (na, nb), (oa, ob))
                        if viols:
                            return viols
                        self.add(pair, na, nb, ga, gb, depth + 1)
        return []

    @staticmethod
    def _gained_pairs(ra: dict[Key, Bits], rb: dict[Key, Bits], ra0: dict[Key, Bits], rb0: dict[Key, Bits]
                      ) -> list[tuple[Key, Key, Bits, Bits]]:
        """The outcome pairs of a third packet expanded before, now that the knowledge grew: ``ra``
        and ``rb`` the outcomes (with the successor knowledge reaching each) of all the knowledge
        held, ``ra0``, ``rb0`` those of the knowledge expanded before.  Each pair with something
        gained on either side, once, with what it adds: all of both outcomes' successor knowledge
        if either outcome is new, else what each gained."""
        da = {o: g for o, ks in ra.items() if (g := ks & ~ra0.get(o, 0))}
        db = {o: g for o, ks in rb.items() if (g := ks & ~rb0.get(o, 0))}
        out = []
        for oa, ga in da.items():
            new_a = oa not in ra0
            for ob, kb in rb.items():
                out.append((oa, ob, ra[oa], kb) if new_a or ob not in rb0 else (oa, ob, ga, db.get(ob, 0)))
        for ob, gb in db.items():
            new_b = ob not in rb0
            for oa, ka in ra.items():
                if oa not in da:
                    out.append((oa, ob, ka, rb[ob]) if new_b else (oa, ob, 0, gb))
        return out

    def _resolve(self, n: int, x: Core, ks: Bits, gots: tuple[int, ...]) -> dict[Key, Bits]:
        """Robot index n's outcomes over its knowledge set ``ks`` and deliveries, each with the
        set of successor knowledge that reaches it (a new dict).

        Memoised per (robot, controller state, sensed code, knowledge set, delivery): the outcomes
        do not read the packet x sent, and the same set meets the same delivery again in other
        pair cores and third packets (55 % of the calls, 45 % of their iterations, on
        3x3-centre-n3 beta reach at 3,000 pair cores).  A hit's (knowledge, delivery) were all met
        at this core before (``_met``), so a hit makes no merge of its own.  The memo is dropped
        whole when it holds ``RESOLVED_MAX`` sets (it is only a cache)."""
        out: dict[Key, Bits] = {}
        get = out.get
        memo = self._resolved
        for g in gots:
            mk = (n, x[0], x[1], g, ks)
            one = memo.get(mk)
            if one is None:
                if len(memo) >= RESOLVED_MAX:
                    memo.clear()
                one = memo[mk] = self._resolve_one(n, x, ks, g)
            if not out:
                out.update(one)
                continue
            for key, nk in one.items():
                out[key] = get(key, 0) | nk
        return out

    def _resolve_one(self, n: int, x: Core, ks: Bits, g: int) -> dict[Key, Bits]:
        """Robot index n's outcomes from core x over its knowledge set ``ks`` with delivery g.

        Under ``reach`` (``absorb``) a (knowledge, delivery) first met *at this core* whose
        knowledge after the deliveries already has a part here, computed from another knowledge,
        is a merge (:meth:`_merged`, audited by sample); ``_met`` holds, per (robot, controller
        state, sensed code, delivery), the knowledge met there as a bit set, so a merge is counted
        at every core it is made at, not only at the first core its (knowledge, delivery) meets."""
        out: dict[Key, Bits] = {}
        get = out.get
        if not self.absorb:
            for know in self.members(n, x[0], ks):
                for key, nk in self._outs(n, x, know, g):
                    out[key] = get(key, 0) | nk
            return out
        # the hot loop of the fixpoint: (knowledge, delivery) -> the knowledge after it (_absorbed)
        # -> the part; knowledge that one delivery leaves alike has one set of outcomes
        memo, parts = self._absorb_memo, self._after_part.setdefault((n, x[0], x[1]), {})
        mk = (n, x[0], x[1], g)
        met = self._met.get(mk, 0)
        self._met[mk] = met | ks
        numbered = self._numbered[(n, x[0])]
        afters = set()
        bits = ks
        while bits:
            low = bits & -bits
            bits ^= low
            fresh = not met & low  # first met here: a reuse of another knowledge's part is a merge
            know = numbered[low.bit_length() - 1]
            k = (know << 32) | g
            after = memo.get(k, _MISS)
            if after is _MISS:
                if len(memo) >= ABSORB_MAX:
                    memo.clear()   # only a cache: the knowledge after is interned in _afters
                after = memo[k] = self._absorbed(know, g)
            if after is None:
                outs = self._outs(n, x, know, g)
            elif after in afters:
                if fresh:
                    self._merged(n, x, know, g, parts[after])
                continue
            else:
                afters.add(after)
                p = parts.get(after)
                if p is None:
                    p = parts[after] = self._compute(n, x, know, g)
                elif fresh:
                    self._merged(n, x, know, g, p)
                outs = self._outs_of(n, p)
            for key, nk in outs:
                out[key] = get(key, 0) | nk
        return out

    def _violations(self, before, announced, ids, new, outs) -> list[Violation]:
        """The monitor's violations of one pair transition (memoised in ``expand`` on the pair,
        the cells before and after, the announcements and the movers' verdicts: all it reads)."""
        after = {ids[0]: self.m._sdec[new[0][1]][0], ids[1]: self.m._sdec[new[1][1]][0]}
        why = {i: WHY[o[6]] for i, o in zip(ids, outs) if after[i] != before[i]}
        return check_tick(BASE, before, after, announced, {}, {}, why)

    def run(self, progress: Progress | None = None, pause: Callable[["KnowledgeSets"], None] | None = None,
            every: float = 0.0) -> None:
        """The fixpoint from the initial state (stops at the first violation), or from where an
        earlier run stopped (a search resumed from a checkpoint goes on with its worklist).
        ``pause(self)`` is called between two expansions every ``every`` seconds (a checkpoint).
        Depths are discovery depths (upper bounds on the tick a pair core is first reached)."""
        if not self.started:
            self._seed()
            self.started = True
        self.complete, self.interrupted = not self.capped, False
        last = paused = time.perf_counter()
        while self.work:
            t = self.work.popleft()
            self._queued.discard(t)
            pair, key = t
            self.expansions += 1
            viols = self.expand(pair, key)
            if viols:
                ids = (self.m.roster[pair[0]], self.m.roster[pair[1]])
                self.violation = AbstractViolation(ids, viols[0], self.cores[pair][key][2], "pair core")
                self.complete = False
                return
            now = time.perf_counter()
            if progress is not None and now - last > 0.5:
                last = now
                if progress(self.count, len(self.work), self.cores[pair][key][2]):
                    self.complete, self.interrupted = False, True
                    return
            if pause is not None and now - paused > every:
                pause(self)
                paused = time.perf_counter()

    def _seed(self) -> None:
        """The initial state's projections: one pair core per pair, with its knowledge."""
        m, q = self.m, self.q
        ck = m.canon(m.initial())
        if ck & M32 != m._multiset(()):  # pragma: no cover - nothing is in flight at tick 0
            raise ValueError("knowledge sets: packets in flight in the initial state")
        lm = m._lm.items[m._misc.items[(ck >> 32) & M32][0]]
        xs, ks = [], []
        for n, i in enumerate(m.roster):
            sid, mid = self.split((ck >> m._sh_r[i]) & M32)
            xs.append((sid, (ck >> m._sh_s[i]) & m._smask, NONE))
            ks.append(self.bit(n, sid, self.knows.add((mid, q._rows.add(lm[n]) if lm else 0))))
        for a, b in PAIRS:
            self.add((a, b), xs[a], xs[b], ks[a], ks[b], 0)

    def knowledge(self) -> int:
        """The knowledge held in all pair cores (both sides)."""
        return sum(e[0].bit_count() + e[1].bit_count() for c in self.cores.values() for e in c.values())


def validate_knowledge(opts: CheckOptions) -> None:
    """The options the knowledge sets support (the quotient's: nothing late, no halts)."""
    validate_pairwise(opts, "--knowledge-sets")


def check_knowledge(sc: Scenario, opts: CheckOptions, progress: Progress | None = None,
                    absorb: bool = True, ckpt: checkpoint.Checkpointing | None = None) -> CheckResult:
    """The knowledge-set fixpoint of three robots on ``sc`` under ``opts``: ``complete`` and no
    ``abstract_violation`` is a proof that no reachable transition violates an invariant.
    ``absorb=False``: without the memo on the knowledge after the deliveries (a baseline).
    ``ckpt``: checkpoints to write, or one to resume from (the same fixpoint as one run)."""
    def solve(quot: Quotient) -> KnowledgeSets:
        def fresh() -> KnowledgeSets:
            return KnowledgeSets(quot, opts.max_states, absorb)
        if ckpt is not None:
            return checkpoint.kept_run(ckpt, sc, opts, absorb, fresh, progress, KnowledgeSets)
        ks = fresh()
        ks.run(progress)
        return ks

    res, _model, _quot, ks = run_compositional(sc, opts, "--knowledge-sets", "knowledge sets", solve)
    model, quot = ks.m, ks.q   # a resumed search's own (the fresh ones were not searched)
    res.step_calls, res.memo_hits = model.step_calls, model.memo_hits
    res.pair_classes = {f"MR{model.roster[a]}-MR{model.roster[b]}": len(ks.cores[(a, b)]) for a, b in PAIRS}
    # states: the pair cores; transitions: the pair transitions (not comparable with the explicit
    # search's resolutions); edges: the expansions
    res.states, res.transitions, res.edges = ks.count, ks.transitions, ks.expansions
    res.depth = max((e[2] for c in ks.cores.values() for e in c.values()), default=0)
    res.complete, res.interrupted = ks.complete, ks.interrupted
    res.abstract_violation = str(ks.violation) if ks.violation else None
    res.tables = {"knowledge": ks.knowledge(), "parts": len(quot._parts), "part_inputs": ks.parts_computed,
                  "merged_inputs": ks.merges, "audited": ks.audited,
                  "states_without_memory": len(ks.states), "memories": len(ks.memories),
                  "seconds_all_runs": round(ks.seconds_before + res.seconds, 1)}
    res.peak_mib = peak_rss_mib()
    return res


def prove(sc: Scenario, opts: CheckOptions, progress: Progress | None = None,
          ckpt: checkpoint.Checkpointing | None = None) -> CheckResult:
    """``fleet check --knowledge-sets``: the proof, decided as ``--pairwise``'s
    (:func:`fleet.assurance.pairwise.decide`: a violating pair transition goes to the explicit search)."""
    return decide(check_knowledge(sc, opts, progress, ckpt=ckpt), sc, opts, progress)


__all__ = ["NONE", "AbstractViolation", "KnowledgeSets", "check_knowledge", "prove", "validate_knowledge"]
