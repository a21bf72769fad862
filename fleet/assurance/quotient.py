"""The one-tick lookahead quotient of ``fleet check``'s canonical states (docs/assurance.md).

The tick from a canonical state reads the state only through, per robot i: its sensed state, the
cell it announced at the previous tick, its distinct outcomes of ``step()`` this tick (successor
``RobotState`` and packet, with their multiplicities), the monitor's verdict on each cell one of
those outcomes enters, and the monitor's rebuilt memory of i after this tick's deliveries; plus
the packets still in flight after this tick's deliveries.  A *class* is that tuple.  Two states
with one class have the same successors (the same classes, resolution by resolution, with the
same violations), because :meth:`Quotient.groups` computes the successors from the class alone.
So searching classes instead of states is exact: same verdict, same depth, same liveness, and
the class graph is the quotient of the state graph (tested in tests/fleet/assurance).

What merges: a memory entry about to be overwritten by a delivered packet, an incomplete strict
inbox whose partial knowledge changes nothing the robot does, a wait streak that this tick
resets, a trajectory this tick discards, a monitor verdict on a cell nobody can enter, ...
whatever the robot's own ``step()`` shows to make no difference.  The quotient is semantic: it
is computed from the results of the real (or, under ``--mutant``, the patched) ``step()``, so it
needs no argument about the robot's code.  Not used with ``--halts`` (the next tick's news, and
so the step results, are chosen only at the start of that tick).

Traces are re-derived concretely: from the initial joint state, the first resolution (in the
unfactored expansion order) whose successor has the next class on the path.
"""
from __future__ import annotations

import copy
from itertools import product
from typing import TYPE_CHECKING, Iterator, NamedTuple

from fleet.safety.ledger import Known
from fleet.safety.monitor import check_tick
from robot_agent.grid import Cell
from robot_agent.memory import NO_NEWS

if TYPE_CHECKING:  # pragma: no cover
    from fleet.assurance.check import Choice, Joint, Model

M32 = (1 << 32) - 1
# the monitor's verdict on a cell, by kind (fleet.safety.monitor._kind reads only the prefix)
WHY = ("", "incomplete", "blocked", "in the reach set")


def _why_code(why: str) -> int:
    if not why:
        return 0
    if why.startswith("incomplete"):
        return 1
    return 2 if why.startswith("blocked") else 3


class Out(NamedTuple):
    """One distinct outcome of one robot's step: the parts of a successor it determines."""

    mult: int          # random branches with this result
    rid: int           # canonical successor RobotState (next frame)
    scode: int         # sensed-state code if the motion happens
    pid: int           # canonical packet (next frame)
    moved: bool        # a translation: the adversary may make it fail
    sends: bool        # the packet goes out when the motion happens
    cell: tuple        # the cell entered if it happens


class Part(NamedTuple):
    """Robot i's share of a class."""

    scode: int                    # sensed state at the start of the tick
    cell: tuple                   # its cell
    announced: tuple | None       # the cell announced at the previous tick
    outs: tuple[Out, ...]         # its distinct outcomes this tick
    why: tuple[tuple[tuple, int], ...]  # the monitor's verdict code on every cell an outcome enters
    row: int                      # the monitor's memory of i after the deliveries (next frame)


class Quotient:
    """Classes of a :class:`fleet.assurance.check.Model`'s canonical states, and their tick.

    A class is one int: the id of the in-flight multiset left after the tick's deliveries (next
    frame, bits 0-31), then per robot the id of its :class:`Part` (32 bits each).
    """

    def __init__(self, model: Model) -> None:
        from fleet.assurance.check import _Table
        self.m = model
        self.roster = model.roster
        self._sh = [32 * (n + 1) for n in range(len(self.roster))]
        self._parts = _Table()
        self._rows = _Table(((),))       # canonical monitor memory rows (one robot)
        self._gots = _Table(((),))       # delivered packet ids to one robot
        self._pmemo: dict[tuple, int] = {}
        self._smemo: dict[int, tuple[tuple[int, ...], int]] = {}   # multiset id -> split
        self._splits: dict[tuple, tuple] = {}                        # interned splits
        self._fmemo: dict[tuple, tuple] = {}                         # link fates -> splits
        self._goal = {i: model.cfgs[i].controller for i in self.roster}  # objects, not bound methods: checkpoints
        self._dmemo: dict[tuple, tuple] = {}                         # sent packets -> deliveries
        self._empty = model._multiset(())                            # nothing left in flight
        # the factored deliveries (nothing late); CheckOptions(factored=False) joins every link-fate
        # combination instead: the same successors (fleet bench check times both)
        self._factored = model.opts.max_late == 0 and model.opts.factored

    # ----- classes -----
    def class_of(self, ckey: int) -> int:
        """The class of canonical state ``ckey`` (halted robots are not supported here)."""
        m = self.m
        lm_id = m._misc.items[(ckey >> 32) & M32][0]
        lm = m._lm.items[lm_id]
        rows = [self._rows.add(lm[n]) if lm else 0 for n in range(len(self.roster))]
        rids = [(ckey >> m._sh_r[i]) & M32 for i in self.roster]
        scodes = [(ckey >> m._sh_s[i]) & m._smask for i in self.roster]
        return self._compose(rids, scodes, ckey & M32, rows)

    def class_of_joint(self, j: Joint) -> int:
        return self.class_of(self.m.canon(j))

    def _compose(self, rids, scodes, ms: int, rows) -> int:
        hit = self._smemo.get(ms)
        if hit is None:
            hit = self._smemo[ms] = self._split(self.m._pn.items[ms])
        return self._join(rids, scodes, hit, rows)

    def _join(self, rids, scodes, split: tuple[tuple[int, ...], int], rows) -> int:
        """The class of the state with these robot states, sensed codes, monitor rows and
        in-flight entries (``split``: delivered per robot, multiset left)."""
        gots, key = split
        pmemo = self._pmemo
        for n in range(len(rids)):
            pk = (n, rids[n], scodes[n], gots[n], rows[n])
            p = pmemo.get(pk)
            if p is None:
                p = pmemo[pk] = self._part(n, rids[n], scodes[n], gots[n], rows[n])
            key |= p << self._sh[n]
        return key

    def _split(self, entries) -> tuple[tuple[int, ...], int]:
        """In-flight entries (canonical order): per robot the packets delivered this tick
        (interned), and the multiset left in flight, in the next frame; interned."""
        from fleet.assurance.check import BASE
        m = self.m
        got: dict[int, list[int]] = {i: [] for i in self.roster}
        rest = []
        for e in entries:
            off, r, pid = m._pe.items[e]
            if off == 0:
                got[r].append(pid)
            else:
                p = m._cpacket(m._concrete_packet(pid, BASE), BASE + 1, {})
                rest.append(m._entry(off - 1, r, m._pk.add(p)))
        out = (tuple(self._gots.add(tuple(got[i])) for i in self.roster), m._multiset(rest))
        return self._splits.setdefault(out, out)

    def _fates(self, rest: tuple[int, ...], sent: tuple[tuple[int, int], ...]) -> tuple:
        """Per link-fate combination (the order of Model._fates) the split of the in-flight
        entries it leaves: no multiset of the successor is built, only what its class reads."""
        fk = (rest, sent)
        hit = self._fmemo.get(fk)
        if hit is not None:
            return hit
        m = self.m
        links = [(s, pid, r) for s, pid in sent for r in self.roster if r != s]
        order = m._pe_order.__getitem__
        out = []
        for fs in product(m.fate_values, repeat=len(links)):
            entries = list(rest)
            for (_s, pid, r), f in zip(links, fs):
                if f >= 0:
                    entries.append(m._entry(f, r, pid))
            out.append(self._split(sorted(entries, key=order)))
        hit = self._fmemo[fk] = tuple(out)
        return hit

    def _deliveries(self, sent: tuple[tuple[int, int], ...]) -> tuple[tuple[int, ...], ...]:
        """With nothing late (``--max-late 0``) and nothing left in flight: per robot the
        interned deliveries it can get this tick, one per subset of the packets sent to it (the
        order of :meth:`_split`). Links into different robots are independent, so the splits of
        :meth:`_fates` are exactly the product of these, one per link-fate combination."""
        hit = self._dmemo.get(sent)
        if hit is not None:
            return hit
        m = self.m
        order = m._pe_order.__getitem__
        per = []
        for r in self.roster:
            mine = [pid for s, pid in sent if s != r]
            gots = []
            for keep in product((False, True), repeat=len(mine)):
                es = sorted((m._entry(0, r, pid) for pid, k in zip(mine, keep) if k), key=order)
                gots.append(self._gots.add(tuple(m._pe.items[e][2] for e in es)))
            per.append(tuple(gots))
        hit = self._dmemo[sent] = tuple(per)
        return hit

    def _product(self, rids, scodes, gots_per, rows) -> list[int]:
        """The successor classes of one (outcome per robot, stayed set): the product over the
        robots of their parts, one per delivery (the factored form of ``_fates`` + ``_join``)."""
        pmemo, acc = self._pmemo, [self._empty]
        for n in range(len(rids)):
            sh, lst = self._sh[n], []
            for g in gots_per[n]:
                pk = (n, rids[n], scodes[n], g, rows[n])
                p = pmemo.get(pk)
                if p is None:
                    p = pmemo[pk] = self._part(n, rids[n], scodes[n], g, rows[n])
                lst.append(p << sh)
            acc = [a | b for a in acc for b in lst] if len(lst) > 1 else [a | lst[0] for a in acc]
        return acc

    def _part(self, n: int, rid: int, scode: int, gid: int, row: int, outs: tuple[Out, ...] | None = None) -> int:
        """Robot ``roster[n]``'s part: its step's outcomes and the monitor's verdicts (search frame).
        ``outs``: the outcomes of :meth:`step_outs` for these arguments, when the caller has them."""
        from fleet.assurance.check import BASE
        m, i = self.m, self.roster[n]
        st = m._concrete_state(rid, BASE)
        sensed = m._sdec[scode]
        packets = self.packets(gid)
        if outs is None:
            outs = self.step_outs(n, rid, scode, gid)
        led = self._ledger(i, row, packets)
        why = tuple((c, _why_code(led.why_not(i, c))) for c in sorted({o.cell for o in outs if o.moved}))
        post = self._rows.add(m._clrow(led.mem[i], BASE + 1, {})) if m.reach else 0
        return self._parts.add(Part(scode, sensed[0], st.announced, tuple(outs), why, post))

    def packets(self, gid: int) -> tuple:
        """The concrete packets (search frame) of delivery ``gid``."""
        from fleet.assurance.check import BASE
        return tuple(self.m._concrete_packet(pid, BASE) for pid in self._gots.items[gid])

    def step_outs(self, n: int, rid: int, scode: int, gid: int) -> tuple[Out, ...]:
        """Robot ``roster[n]``'s distinct outcomes of the real step() over every random branch,
        from robot state ``rid`` sensing ``scode`` with delivery ``gid`` (search frame)."""
        from fleet.assurance.check import BASE
        m, i = self.m, self.roster[n]
        st, packets = m._concrete_state(rid, BASE), self.packets(gid)
        outs = m._outcomes(i, rid, m._got.add(packets), st, packets, m._sdec[scode], NO_NEWS, m._news.add(NO_NEWS),
                           {}, BASE + 1, False)
        return tuple(Out(o[0], o[2] >> m._sh_r[i], o[3] >> m._sh_s[i], o[4], o[5], o[7], o[6][0]) for o in outs)

    def _ledger(self, i: int, row: int, packets):
        """The monitor's Ledger of this tick for robot i alone (as Model._begin builds it)."""
        from fleet.assurance.check import BASE
        m, k = self.m, BASE
        led = copy.copy(m._ledger)
        led.halted, led.tick = {}, k
        led.copies = {r: {} for r in self.roster}
        dummy = {s: Known(k - 2 - m.kcap, m.starts[s], m.starts[s], frozenset(), False) for s in self.roster}
        led.mem = {r: {s: kn for s, kn in dummy.items() if s != r} for r in self.roster}
        if m.reach:
            led.mem[i] = {s: Known(k - 1 - a, c, nx, frozenset(b), real)
                          for s, (a, c, nx, b, real) in self._rows.items[row]}
        led.begin(k, {i: list(packets)} if packets else {}, {}, ())
        return led

    # ----- the tick -----
    def groups(self, key: int) -> Iterator[tuple]:
        """Like :meth:`fleet.assurance.check.Model.groups`, from a class: per (outcome per robot,
        stayed set) ``(0, successor classes, mult, violations, at goal, None)``, one successor
        per link-fate combination."""
        from fleet.assurance.check import BASE
        m, roster = self.m, self.roster
        parts = [self._parts.items[(key >> sh) & M32] for sh in self._sh]
        rest = m._pn.items[key & M32]
        rows = [p.row for p in parts]
        before = {i: p.cell for i, p in zip(roster, parts)}
        announced = {i: p.announced for i, p in zip(roster, parts)}
        whys = [dict(p.why) for p in parts]
        sdec, goal = m._sdec, self._goal
        nr = len(roster)
        factored = self._factored and not rest  # nothing late: the fates factor per receiver
        vmemo: dict[tuple, list] = {}
        for picks in product(*(p.outs for p in parts)):
            mult = 1
            for o in picks:
                mult *= o.mult
            movers = [n for n in range(nr) if picks[n].moved]
            for bits in product((False, True), repeat=len(movers)):
                stayed = {movers[x] for x in range(len(movers)) if bits[x]}
                rids, scodes, sent = [], [], []
                for n in range(nr):
                    o = picks[n]
                    rids.append(o.rid)
                    if n in stayed:
                        scodes.append(parts[n].scode)
                    else:
                        scodes.append(o.scode)
                        if o.sends:
                            sent.append((roster[n], o.pid))
                cells = tuple(sdec[s][0] for s in scodes)
                viols = vmemo.get(cells)
                if viols is None:
                    why = {i: WHY[whys[n][c]] for n, (i, c) in enumerate(zip(roster, cells)) if c != before[i]}
                    viols = vmemo[cells] = check_tick(BASE, before, dict(zip(roster, cells)), announced, {}, {}, why)
                at_goal = all(goal[i].at_goal(sdec[s]) for i, s in zip(roster, scodes))
                if factored:
                    succ = self._product(rids, scodes, self._deliveries(tuple(sent)), rows)
                else:
                    succ = [self._join(rids, scodes, sp, rows) for sp in self._fates(rest, tuple(sent))]
                yield 0, succ, mult, viols, at_goal, None

    def cells(self, key: int) -> tuple[Cell, ...]:
        """Where the robots of class ``key`` stand, in roster order."""
        return tuple(self._parts.items[(key >> sh) & M32].cell for sh in self._sh)

    def at_goal(self, key: int) -> bool:
        return all(self._goal[i].at_goal(self.m._sdec[self._parts.items[(key >> sh) & M32].scode])
                   for i, sh in zip(self.roster, self._sh))

    # ----- traces -----
    def trace(self, path: list[int], violation: bool) -> list[Choice]:
        """The adversary's choices along a path of classes from the initial one, re-derived on
        concrete states (absolute ticks); with ``violation``, one more tick that violates."""
        m = self.m
        j = m.initial()
        out: list[Choice] = []
        for target in path[1:]:
            for o in m.successors(j):
                if self.class_of_joint(o.joint) == target:
                    out.append(o.choice)
                    j = o.joint
                    break
            else:  # pragma: no cover - a class's successors are its members' successors
                raise ValueError("trace: no concrete resolution reaches the next class")
        if violation:
            for o in m.successors(j):
                if o.violations:
                    out.append(o.choice)
                    break
            else:  # pragma: no cover
                raise ValueError("trace: no concrete resolution violates")
        return out

    def table_sizes(self) -> dict[str, int]:
        return {"parts": len(self._parts), "rows": len(self._rows), "part_memo": len(self._pmemo),
                "splits": len(self._splits), "fate_memo": len(self._fmemo)}


__all__ = ["Quotient", "Part", "Out"]
