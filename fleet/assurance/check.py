"""``fleet check``: an exhaustive explicit-state model check of the real ``robot_agent.step.step``.

The joint state of a tiny fleet is every robot's :class:`~robot_agent.step.RobotState` (its reach
memory included), its sensed state, the packets in flight (under ``reach`` with ``max_late`` K: the
packets that arrive 0..K ticks after the next one), the halted robots (``halts``), and an
independent rebuild of every robot's knowledge (:class:`fleet.safety.ledger.Ledger`'s memory) used by the
monitor.  One tick mirrors :meth:`fleet.runtime.sim.FleetSim.step_all`; the adversary resolves every
nondeterminism of the tick:

- (d) halts and rejoins at the start of the tick (``halts``; at most ``max_halts`` per robot);
- (c) every branch of the robots' random draws (the core only compares ``rng.random()`` with
  thresholds, so a scripted generator returning 0.0 or 0.999999 per draw, explored by DFS on the
  number of draws, covers every branch);
- (a) each translation moved or stayed (Eq. 24); a robot that stayed withholds its packet;
- (b) every packet on every directed link delivered, dropped, or (``reach``) late by 1..K ticks.

States are canonical: absolute ticks become ages (``RobotState.tick``/``seq`` dropped, a packet's
tick becomes ``k-1-tick``, capped where the reach set saturates; a halted sender's packets carry
the frozen age of docs/semantics.md 3b).  Every expansion runs in one fixed frame (tick ``BASE``),
so step() results are memoised on their concrete arguments: step is pure, caching is sound.

Safety is checked on every transition by :func:`fleet.safety.monitor.check_tick` with the ``why_not`` of
a :class:`fleet.safety.ledger.Ledger` fed with the adversary's deliveries only.  Liveness: the states
from which no resolution leads to every robot at its goal (backward reachability on the graph).
"""
from __future__ import annotations

import copy
import random
from array import array
import time
import resource
import sys
from contextlib import ExitStack
from dataclasses import dataclass, field, replace
from itertools import permutations, product
from typing import TYPE_CHECKING, Callable, Iterator
from unittest import mock

from fleet.wire import keys, protocol
from fleet.wire.errors import UserError
from fleet.safety.ledger import Distances, Known, Ledger
from fleet.safety.monitor import Violation, check_tick
from fleet.mission.scenario import RobotSpec, Scenario, validate
from fleet.wire.records import decision_message
from fleet.mission.configs import robot_configs
from robot_agent import step as step_mod
from robot_agent.abstraction import intended
from robot_agent.grid import Cell, GridMap, heading_angle
from robot_agent.memory import REACH, STRICT, ReachView, TickNews, virtual_packet
from robot_agent.packet import Packet, encode_packet
from robot_agent.reach import reach_table
from robot_agent.step import ALPHA, BETA, RobotState, StepResult, step

if TYPE_CHECKING:  # pragma: no cover
    from fleet.assurance.quotient import Quotient

# A search's progress callback: (states, frontier, depth), every half second; a true result asks
# the search to stop (it ends incomplete and ``interrupted``: ``fleet check`` on SIGINT/SIGTERM).
Progress = Callable[[int, int, int], "bool | None"]
BASE = 1_000_000          # the tick of the frame every canonical state is expanded in
LOW, HIGH = 0.0, 0.999999  # the scripted draws: below / above every threshold in (0, 1)
TIMEOUT = -1.0             # merge_timers: a script's first entry when the merged yield timer expires
DROP = -1                  # a link fate: the packet is lost (else the late offset 0..K)

# ---------------------------------------------------------------------------------------------
# the built-in suite of tiny maps (rows top first) with one placement per robot count
# ---------------------------------------------------------------------------------------------

SUITE_MAPS: dict[str, tuple[str, ...]] = {
    "2x2": ("..", ".."),
    "2x3": ("...", "..."),
    "3x3-centre": ("...", ".@.", "..."),
    "t-junction": ("...", "@.@", "@.@"),
    "pocket": ("....", "@.@@"),
    "ring": ("....", ".@@.", "...."),
}
# (start, target) cells per robot (x, y with y up); N=2 on every map, N=3 on four
SUITE_PLACEMENTS: dict[tuple[str, int], tuple[tuple[tuple[int, int], tuple[int, int]], ...]] = {
    ("2x2", 2): (((0, 0), (1, 1)), ((1, 1), (0, 0))),
    ("2x3", 2): (((0, 0), (2, 0)), ((2, 0), (0, 0))),
    ("3x3-centre", 2): (((0, 0), (2, 2)), ((2, 2), (0, 0))),
    ("t-junction", 2): (((0, 2), (2, 2)), ((2, 2), (0, 2))),
    ("pocket", 2): (((0, 1), (3, 1)), ((3, 1), (0, 1))),
    ("ring", 2): (((0, 0), (3, 2)), ((3, 2), (0, 0))),
    ("3x3-centre", 3): (((0, 0), (2, 2)), ((2, 2), (0, 0)), ((2, 0), (0, 2))),
    ("2x3", 3): (((0, 0), (2, 0)), ((2, 0), (0, 0)), ((1, 1), (1, 0))),
    ("2x2", 3): (((0, 0), (1, 1)), ((1, 1), (0, 0)), ((1, 0), (0, 1))),  # 3 on 4 cells: a rotation
    # a conga line out of the stem: each robot takes the cell its leader leaves (the goal is reachable)
    ("t-junction", 3): (((1, 2), (2, 2)), ((1, 1), (1, 2)), ((1, 0), (1, 1))),
}
SUITE_SMALL = tuple(k for k in SUITE_PLACEMENTS)
MUTANTS = ("no-commitment", "no-completeness", "no-widening", "ignore-next")


def suite_scenario(name: str, robots: int, headings: tuple[int, ...] | None = None) -> Scenario:
    """The built-in suite instance ``name`` with ``robots`` robots."""
    if name not in SUITE_MAPS:
        raise UserError("--scenario", f"no suite map {name!r} (suite maps: {', '.join(SUITE_MAPS)})")
    if (name, robots) not in SUITE_PLACEMENTS:
        n = sorted(r for m, r in SUITE_PLACEMENTS if m == name)
        raise UserError("--robots", f"suite map {name} has placements for {n} robots, not {robots}")
    grid = GridMap.from_rows(list(SUITE_MAPS[name]))
    pl = SUITE_PLACEMENTS[(name, robots)]
    hs = headings or (0,) * robots
    specs = tuple(RobotSpec(i + 1, s, hs[i], t) for i, (s, t) in enumerate(pl))
    sc = Scenario(f"{name}-n{robots}", grid, specs, source="\n".join(SUITE_MAPS[name]))
    validate(sc, name)
    return sc


def all_placements(grid: GridMap, robots: int, name: str, all_headings: bool = False) -> Iterator[Scenario]:
    """Every assignment of distinct free starts and distinct free targets (headings 0 or all 4)."""
    free = grid.free_cells()
    from robot_agent.controller import DijkstraController
    heads = list(product(range(4), repeat=robots)) if all_headings else [(0,) * robots]
    for starts in permutations(free, robots):
        for targets in permutations(free, robots):
            for hs in heads:
                if any(DijkstraController(grid, t, None).distance((s, h)) < 0
                       for s, t, h in zip(starts, targets, hs)):
                    continue
                specs = tuple(RobotSpec(i + 1, s, h, t) for i, (s, t, h) in enumerate(zip(starts, targets, hs)))
                yield Scenario(f"{name}:{'|'.join(f'{s}>{t}@{h}' for s, t, h in zip(starts, targets, hs))}",
                               grid, specs, source="\n".join(grid.rows()))


# ---------------------------------------------------------------------------------------------
# options, scripted randomness, mutants
# ---------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class CheckOptions:
    shield: str = BETA
    completeness: str = REACH
    max_late: int = 0
    halts: bool = False
    max_halts: int = 1
    rejoin: bool = True
    mutant: str | None = None
    max_states: int = 2_000_000
    max_depth: int | None = None
    liveness: bool = True
    stop_at_violation: bool = True
    reduce: bool = True           # reach: the union age cap and dead packet fields (docs/assurance.md)
    lookahead: bool = True        # search the one-tick lookahead classes (quotient.py; not with halts)
    factored: bool = True         # lookahead: the factored deliveries (Quotient._deliveries; same graph)
    merge_timers: bool = False    # safety only: one state for a yield timer of 1..yield_hold-1 (an over-approximation)

    @property
    def quotient(self) -> bool:
        """Whether the search runs on lookahead classes (exact; not defined with halts)."""
        return self.lookahead and not self.halts

    def validate(self) -> None:
        if self.shield not in (ALPHA, BETA):
            raise UserError("--shield", f"expected alpha or beta, got {self.shield!r}")
        if self.completeness not in (REACH, STRICT):
            raise UserError("--completeness", f"expected reach or strict, got {self.completeness!r}")
        if self.max_late < 0:
            raise UserError("--max-late", f"must be >= 0, got {self.max_late}")
        if self.max_late and self.completeness != REACH:
            raise UserError("--max-late", "late packets count only under --completeness reach "
                                          "(strict treats a late packet as lost)")
        if self.mutant is not None and self.mutant not in MUTANTS:
            raise UserError("--mutant", f"expected one of {', '.join(MUTANTS)}, got {self.mutant!r}")
        if self.max_states < 1:
            raise UserError("--max-states", f"must be at least 1, got {self.max_states}")
        if self.max_halts < 1:
            raise UserError("--max-halts", f"must be at least 1, got {self.max_halts}")


class ScriptedRandom(random.Random):
    """``random()`` answers from ``script`` (0.0 / 0.999999), then LOW; records every draw."""

    def __init__(self, script: tuple[float, ...] = ()) -> None:
        super().__init__(0)
        self.script = script
        self.drawn: list[float] = []

    def random(self) -> float:  # noqa: D401 - the only draw the core makes
        n = len(self.drawn)
        v = self.script[n] if n < len(self.script) else LOW
        self.drawn.append(v)
        return v


def mutant_patches(name: str | None) -> list:
    """``unittest.mock.patch`` objects that weaken the shield inside robot_agent.step (checker only)."""
    if name is None:
        return []
    orig_check, orig_view, orig_know = step_mod._check, step_mod.reach_view, step_mod.knowledge
    if name == "no-commitment":
        def check(cfg, st, me, u, know):
            if u.is_translation:
                t = intended(me, u)[0]
                if cfg.grid.is_free(t):
                    st = replace(st, announced=t)  # any free cell, not only the announced one
            return orig_check(cfg, st, me, u, know)
        return [mock.patch.object(step_mod, "_check", check)]
    if name == "no-completeness":
        def check(cfg, st, me, u, know):
            return orig_check(cfg, st, me, u, replace(know, complete=True))
        return [mock.patch.object(step_mod, "_check", check)]
    if name == "no-widening":
        def view(*a, **kw):
            v = orig_view(*a, **kw)
            return ReachView(v.grid, tuple(replace(p, age=0) for p in v.peers))
        return [mock.patch.object(step_mod, "reach_view", view)]
    if name == "ignore-next":
        def know(inbox):
            return replace(orig_know(inbox), next=frozenset())

        def view(*a, **kw):
            v = orig_view(*a, **kw)
            return ReachView(v.grid, tuple(p if p.packet is None else
                                           replace(p, packet=replace(p.packet, next_cell=p.packet.cell))
                                           for p in v.peers))
        return [mock.patch.object(step_mod, "knowledge", know), mock.patch.object(step_mod, "reach_view", view)]
    raise UserError("--mutant", f"expected one of {', '.join(MUTANTS)}, got {name!r}")


# ---------------------------------------------------------------------------------------------
# the joint state (concrete, in some frame) and one tick
# ---------------------------------------------------------------------------------------------

@dataclass
class Joint:
    """A concrete joint state at the start of tick ``k``."""

    k: int
    robots: dict[int, RobotState | None]          # None: halted (its controller is dead)
    sensed: dict[int, tuple]                       # the world's truth: (cell, heading)
    pending: list[tuple[int, int, Packet]]         # (arrival tick, receiver, packet)
    lmem: dict[int, dict[int, Known]]              # the monitor's rebuild (reach; live robots)
    halted: dict[int, int] = field(default_factory=dict)   # robot -> k_h
    used: dict[int, int] = field(default_factory=dict)     # halts used per robot
    kc: int = 0                                    # min(ticks since start, cap) (halts only)
    hcap: dict[int, int] = field(default_factory=dict)     # halted robot -> min(absolute k_h, cap)


@dataclass(frozen=True)
class Choice:
    """Everything the adversary chose in one tick (frame-independent, so a trace replays)."""

    halt: tuple[int, ...] = ()
    rejoin: tuple[int, ...] = ()
    scripts: tuple[tuple[int, tuple[float, ...]], ...] = ()
    stayed: tuple[int, ...] = ()                   # translations that did not happen
    fates: tuple[tuple[int, int, int], ...] = ()   # (sender, receiver, DROP or late offset)

    def describe(self) -> str:
        parts = []
        if self.halt:
            parts.append("halt " + ",".join(f"MR{i}" for i in self.halt))
        if self.rejoin:
            parts.append("rejoin " + ",".join(f"MR{i}" for i in self.rejoin))
        draws = [f"MR{i}:{''.join('L' if v < 0.5 else 'H' for v in s)}" for i, s in self.scripts if s]
        if draws:
            parts.append("draws " + " ".join(draws))
        if self.stayed:
            parts.append("stayed " + ",".join(f"MR{i}" for i in self.stayed))
        lost = [f"{s}->{r}" for s, r, f in self.fates if f == DROP]
        late = [f"{s}->{r}+{f}" for s, r, f in self.fates if f > 0]
        if lost:
            parts.append("lost " + " ".join(lost))
        if late:
            parts.append("late " + " ".join(late))
        return "; ".join(parts) or "all delivered"


@dataclass
class Outcome:
    choice: Choice
    joint: Joint
    violations: list[Violation]
    results: dict[int, StepResult]
    arrivals: dict[int, list[Packet]]
    news: TickNews
    sent: dict[int, Packet]


class _Table:
    """Hash-consing: every distinct object once, named by a small int (its index)."""

    __slots__ = ("ids", "items")

    def __init__(self, first: tuple = ()) -> None:
        self.ids: dict = {}
        self.items: list = []
        for x in first:
            self.add(x)

    def add(self, x) -> int:
        i = self.ids.get(x)
        if i is None:
            i = self.ids[x] = len(self.items)
            if i > M32:
                raise OverflowError("fleet check: more than 2**32 distinct parts of one kind")
            self.items.append(x)
        return i

    def __len__(self) -> int:
        return len(self.items)


M32 = (1 << 32) - 1


class _LazyLmem:
    """A canonical monitor memory, rebuilt as ``{robot: {sender: Known}}`` on demand."""

    __slots__ = ("k", "lm_id", "model")

    def __init__(self, model: Model, lm_id: int, k: int) -> None:
        self.model, self.lm_id, self.k = model, lm_id, k

    def build(self) -> dict[int, dict[int, Known]]:
        m, k = self.model, self.k
        lm: dict[int, dict[int, Known]] = {}
        if m.reach:
            for i, row in zip(m.roster, m._lm.items[self.lm_id]):
                if row is not None:
                    lm[i] = {s: Known(k - 1 - a, c, n, frozenset(b), real) for s, (a, c, n, b, real) in row}
        return lm


class Model:
    """One instance (scenario + options): canonical forms, the tick, the monitor.

    A canonical state is one int: the id of its in-flight packet multiset (bits 0-31), the id of
    its (monitor memory, halted, halts used, capped tick) part (bits 32-63), then per robot the
    code of its sensed state and the id of its canonical RobotState (0: halted).  The parts are
    hash-consed in ``_Table``s, so equal canonical forms are equal ints.
    """

    def __init__(self, sc: Scenario, opts: CheckOptions) -> None:
        opts.validate()
        self.sc, self.opts = sc, opts
        self.roster = sc.roster
        self.grid = sc.grid
        self.reach = opts.completeness == REACH
        self.cfgs = robot_configs(sc, opts.shield, opts.completeness)
        self.starts = {r.robot_id: r.start for r in sc.robots}
        rt = reach_table(sc.grid)
        self.sat = {c: rt.saturation(c) for c in sc.grid.free_cells()}
        self.cap_min = max(1, opts.max_late + 1)
        self.kcap = max([self.cap_min, *self.sat.values()]) + 1
        self.dist = Distances(sc.grid)
        self._capm: dict[tuple, int] = {}
        self._dead = self.reach and opts.reduce
        self._lmemo: dict[tuple, tuple] = {}   # the monitor's Ledger of one tick (see _begin)
        self._wcells = [(i, c) for i in self.roster for c in sorted(tuple(x) for x in sc.grid.free_cells())]
        self._wix = {ic: n for n, ic in enumerate(self._wcells)}
        self._why_s: dict[str, str] = {}
        self._got = _Table(((),))       # interned deliveries to one robot (concrete, search frame)
        self._news = _Table()           # interned TickNews
        self.memo: dict[tuple, list[tuple[tuple[float, ...], StepResult]]] = {}
        self.step_calls = 0
        self.memo_hits = 0
        self._ledger = Ledger(sc.grid, self.roster, self.starts, opts.completeness, opts.shield == BETA)
        self._ledger.dist = self.dist
        # hash-consed parts of the canonical states
        self._rs = _Table((None,))      # canonical RobotStates (id 0: halted)
        self._pk = _Table()             # canonical packets
        self._pe = _Table()             # in-flight entries (offset, receiver, packet id)
        self._pe_order: list[tuple] = []  # their sort keys (offset, receiver, sender, age, id)
        self._pn = _Table(((),))        # in-flight multisets: entry ids in canonical order
        self._lm = _Table(((),))        # the monitor's rebuilt memories (reach)
        self._misc = _Table()           # (memory id, halted, halts used, capped tick)
        cells = sorted(tuple(c) for c in sc.grid.free_cells())
        self._sdec = [(c, h) for c in cells for h in range(4)]
        self._scode = {s: n for n, s in enumerate(self._sdec)}
        sbits = max(1, (len(self._sdec) - 1).bit_length())
        self._smask = (1 << sbits) - 1
        self._sh_s = {i: 64 + n * (sbits + 32) for n, i in enumerate(self.roster)}
        self._sh_r = {i: self._sh_s[i] + sbits for i in self.roster}
        # memos of the fast path (step is pure; everything below is a function of its key)
        self._omemo: dict[tuple, list[tuple]] = {}   # one robot's distinct outcomes of one tick
        self._fmemo: dict[tuple, tuple[list[int], list[tuple]]] = {}  # link fates -> multisets
        self._rconc: dict[tuple[int, int], RobotState] = {}
        self._pconc: dict[tuple[int, int], Packet] = {}

    # ----- canonical forms -----
    def _cap(self, cell, nxt) -> int:
        """The age cap of a packet at ``cell``/``nxt``: from this age on nothing that reads the
        age can tell it from any larger one (see :meth:`_union_saturation`), and no packet still
        in flight (late by at most K) can be as old (``cap_min = max(1, K + 1)``)."""
        ck = (cell, nxt)
        c = self._capm.get(ck)
        if c is None:
            c = self._capm[ck] = max(self.cap_min, self._union_saturation(tuple(cell), tuple(nxt)))
        return c

    def _union_saturation(self, cell, nxt) -> int:
        """The smallest age ``a`` from which ``Ball(cell, a) u Ball(nxt, a)`` no longer grows:
        the largest distance from the nearer of the two cells to any cell reachable from either.
        Both the robot (robot_agent.memory: ``within``/``ball`` of cell and next, ``age == 0``)
        and the Ledger (``in_reach``, ``tick == k-1``) read an age only through that union and
        through ``age == 0``, so two ages at or above it (and >= 1) are indistinguishable."""
        if not self.opts.reduce:
            return max(self.sat.get(cell, 0), self.sat.get(nxt, 0))
        far = set(self.dist.ball(cell, 10 ** 6)) | set(self.dist.ball(nxt, 10 ** 6))
        return max((min(self.dist(cell, x), self.dist(nxt, x)) for x in far), default=0)

    def _age(self, tick: int, k: int, kh: int | None, cell, nxt) -> int:
        a = (k - 1 - tick) if kh is None else max(0, kh - 1 - tick)
        return min(a, self._cap(cell, nxt))

    def _cpacket(self, p: Packet, k: int, halted: dict[int, int]) -> Packet:
        age = self._age(p.tick, k, halted.get(p.sender), p.cell, p.next_cell)
        if self._dead:
            # reach: no receiver reads a packet's heading or arrived flag, and its waiting flag
            # only while it is fresh (age 0; ages never fall): erased, they merge equal futures
            return replace(p, tick=age, seq=0 if p.seq >= 0 else -1, heading=0, arrived=False,
                           waiting=p.waiting and age == 0)
        return replace(p, tick=age, seq=0 if p.seq >= 0 else -1)

    def _rid(self, st: RobotState | None, k: int, halted: dict[int, int]) -> int:
        if st is None:
            return 0
        if self.opts.merge_timers and st.yielding and st.aside_ticks >= 1:
            st = replace(st, aside_ticks=1)  # the merged yield timer (see _branches)
        mem = tuple((s, self._cpacket(p, k, halted)) for s, p in st.memory)
        return self._rs.add(replace(st, tick=0, seq=0, memory=mem))

    def _entry(self, off: int, r: int, pid: int) -> int:
        n = len(self._pe)
        e = self._pe.add((off, r, pid))
        if e == n:
            p = self._pk.items[pid]
            self._pe_order.append((off, r, p.sender, p.tick, pid))
        return e

    def _multiset(self, entries) -> int:
        return self._pn.add(tuple(sorted(entries, key=self._pe_order.__getitem__)))

    def _clmem(self, lm: dict[int, dict[int, Known]], k: int, halted: dict[int, int]) -> int:
        if not self.reach:
            return 0
        rows = []
        for i in self.roster:
            m = lm.get(i)
            rows.append(None if m is None else self._clrow(m, k, halted))
        return self._lm.add(tuple(rows))

    def _clrow(self, m: dict[int, Known], k: int, halted: dict[int, int]) -> tuple:
        """One robot's rebuilt memory, canonical at tick ``k`` (ages, capped)."""
        return tuple((s, (self._age(kn.tick, k, halted.get(s), kn.cell, kn.next_cell), kn.cell,
                          kn.next_cell, tuple(sorted(kn.blocked)), kn.real))
                     for s, kn in sorted(m.items()))

    def _misc_id(self, lm_id: int, hcap: dict[int, int], halted, used: dict[int, int], kc: int) -> int:
        halted_c = tuple(sorted((i, min(hcap.get(i, 0), self.kcap)) for i in halted))
        used_c = tuple(used.get(i, 0) for i in self.roster) if self.opts.halts else ()
        kc_c = min(kc, self.kcap) if self.opts.halts else 0
        return self._misc.add((lm_id, halted_c, used_c, kc_c))

    def canon(self, j: Joint) -> int:
        """The canonical form of ``j`` (an int; equal forms have identical futures)."""
        k, h = j.k, j.halted
        pend = [self._entry(at - k, r, self._pk.add(self._cpacket(p, k, h))) for at, r, p in j.pending]
        key = (self._misc_id(self._clmem(j.lmem, k, h), j.hcap, h, j.used, j.kc) << 32) | self._multiset(pend)
        for i in self.roster:
            key |= (self._rid(j.robots[i], k, h) << self._sh_r[i]) | (self._scode[j.sensed[i]] << self._sh_s[i])
        return key

    def _concrete_state(self, rid: int, k: int) -> RobotState | None:
        if rid == 0:
            return None
        st = self._rconc.get((rid, k))
        if st is None:
            c = self._rs.items[rid]
            st = self._rconc[(rid, k)] = replace(c, tick=k, memory=tuple((s, replace(p, tick=k - 1 - p.tick))
                                                                          for s, p in c.memory))
        return st

    def _concrete_packet(self, pid: int, k: int) -> Packet:
        p = self._pconc.get((pid, k))
        if p is None:
            c = self._pk.items[pid]
            p = self._pconc[(pid, k)] = replace(c, tick=k - 1 - c.tick)
        return p

    def decanon(self, key: int, k: int = BASE, lazy: bool = False) -> Joint:
        """A concrete joint state with canonical form ``key``, at tick ``k`` (``lazy``: its
        monitor memory is rebuilt only when first needed, see :meth:`_groups`)."""
        lm_id, halted, used, kc = self._misc.items[(key >> 32) & M32]
        robots = {i: self._concrete_state((key >> self._sh_r[i]) & M32, k) for i in self.roster}
        sensed = {i: self._sdec[(key >> self._sh_s[i]) & self._smask] for i in self.roster}
        pending = []
        for e in self._pn.items[key & M32]:
            off, r, pid = self._pe.items[e]
            pending.append((k + off, r, self._concrete_packet(pid, k)))
        lm = _LazyLmem(self, lm_id, k)
        if not lazy:
            lm = lm.build()
        return Joint(k, robots, sensed, pending, lm, {i: k for i, _ in halted},
                     dict(zip(self.roster, used)) if used else {}, kc, dict(halted))

    def initial(self) -> Joint:
        robots = {}
        for r in self.sc.robots:
            st = RobotState.initial(r.start, r.heading)
            robots[r.robot_id] = st
        j0 = Joint(0, robots, {r.robot_id: (r.start, r.heading) for r in self.sc.robots}, [], {})
        if self.reach:
            for i in self.roster:
                robots[i] = replace(robots[i], memory=self._virtual_memory(i, j0))
                j0.lmem[i] = self._start_knowledge(i, j0)
        return j0

    def _start_ticks(self, i: int, j: Joint, halted: dict[int, int], hcap: dict[int, int]) -> dict[int, int]:
        """The frame ticks of the virtual start packets of an empty memory at tick ``j.k``.

        Their true tick is -1: the age is the absolute tick (``kc``), or for a halted sender the
        frozen age ``k_h`` (``hcap``), both capped where the reach set saturates.
        """
        out = {}
        for s in self.roster:
            if s != i:
                c = self.starts[s]
                if s in halted:  # frozen age max(0, k_h - 1 - tick) in this frame's k_h
                    out[s] = halted[s] - 1 - min(hcap.get(s, 0), self._cap(c, c))
                else:
                    out[s] = j.k - 1 - min(j.kc, self._cap(c, c))
        return out

    def _virtual_memory(self, i: int, j: Joint, halted: dict[int, int] | None = None,
                        hcap: dict[int, int] | None = None) -> tuple:
        """An empty memory, materialised: the virtual start packets (tick -1)."""
        t = self._start_ticks(i, j, halted or {}, hcap or {})
        return tuple((s, virtual_packet(s, t[s], self.starts[s])) for s in sorted(t))

    def _start_knowledge(self, i: int, j: Joint, halted: dict[int, int] | None = None,
                         hcap: dict[int, int] | None = None) -> dict[int, Known]:
        t = self._start_ticks(i, j, halted or {}, hcap or {})
        return {s: Known(t[s], self.starts[s], self.starts[s], frozenset(), False) for s in t}

    def cells(self, key: int) -> tuple[Cell, ...]:
        """Where the robots of canonical state ``key`` stand, in roster order."""
        return tuple(self._sdec[(key >> self._sh_s[i]) & self._smask][0] for i in self.roster)

    def halted(self, key: int) -> tuple[int, ...]:
        """The robots halted in canonical state ``key`` (ids, sorted)."""
        return tuple(i for i, _age in self._misc.items[(key >> 32) & M32][1])

    def at_goal(self, j: Joint) -> bool:
        return not j.halted and all(self.cfgs[i].controller.at_goal(j.sensed[i]) for i in self.roster)

    # ----- one tick -----
    def _branches(self, i: int, st: RobotState, got: list[Packet], sensed, news: TickNews
                  ) -> list[tuple[tuple[float, ...], StepResult]]:
        """Every branch of robot i's draws, (script, result), in DFS order on the number of draws.

        With ``merge_timers`` a yielding robot's timer of 1 stands for every value 1..h-1 (h =
        ``yield_hold``), and its branches are the union of theirs: those of timer 1 (the yield
        goes on; the timer becomes 2..h-1, merged to 1 again) and, with script prefix
        ``TIMEOUT``, those of timer h-1 (it expires).  ``step()`` reads ``aside_ticks`` only as
        ``aside_ticks < h`` (robot_agent.step._wanted: true for every value held) and
        ``aside_ticks + 1 >= h`` (_resync_state), so timers 1..h-2 behave like 1.  The merged
        model over-approximates the robot (a timer may expire one tick after the yield began):
        safety only, docs/assurance.md "Merged yield timers"."""
        out = self._draws(i, st, got, sensed, news)
        hold = self.cfgs[i].yield_hold
        if self.opts.merge_timers and st.yielding and st.aside_ticks == 1 and hold > 2:
            out += [((TIMEOUT,) + s, r) for s, r in self._draws(i, replace(st, aside_ticks=hold - 1), got, sensed, news)]
        return out

    def _draws(self, i: int, st: RobotState, got: list[Packet], sensed, news: TickNews
               ) -> list[tuple[tuple[float, ...], StepResult]]:
        out, stack, seen = [], [()], set()
        while stack:
            script = stack.pop()
            rng = ScriptedRandom(script)
            self.step_calls += 1
            res = step(self.cfgs[i], st, got, sensed, rng, news)
            drawn = tuple(rng.drawn)
            for pos in range(len(script), len(drawn)):
                stack.append(drawn[:pos] + (HIGH,))
            if drawn not in seen:
                seen.add(drawn)
                out.append((drawn, res))
        return out

    def _steps(self, i: int, st: RobotState, got: list[Packet], sensed, news: TickNews
               ) -> list[tuple[tuple[float, ...], StepResult]]:
        """:meth:`_branches`, memoised (step is pure): the replay path, which needs the results."""
        key = (i, st, tuple(got), sensed, news)
        hit = self.memo.get(key)
        if hit is not None:
            self.memo_hits += 1
            return hit
        out = self.memo[key] = self._branches(i, st, got, sensed, news)
        return out

    def _begin(self, j: Joint, halt: tuple[int, ...], rejoin: tuple[int, ...], summary: bool = False):
        """Start of tick k: the news, the rejoined controllers, the arrivals, the monitor's ledger.

        ``summary`` (the search's fast path, see :meth:`_groups`): instead of the Ledger, return
        ``(why_not of every (robot, free cell) in _wcells order, misc id of the successors)``."""
        k = j.k
        robots, halted, used = dict(j.robots), dict(j.halted), dict(j.used)
        lmem = {i: dict(m) for i, m in j.lmem.items()}
        hcap = dict(j.hcap)
        pending = list(j.pending)
        for i in halt:
            halted[i] = k
            hcap[i] = min(j.kc, self.kcap)
            used[i] = used.get(i, 0) + 1
            robots[i] = None
            lmem.pop(i, None)
        rejoined = []
        for i in rejoin:
            del halted[i]
            hcap.pop(i, None)
            cell, heading = j.sensed[i]
            st = replace(RobotState.initial(cell, heading), tick=k)
            if self.reach:
                st = replace(st, memory=self._virtual_memory(i, j, halted, hcap))
                lmem[i] = self._start_knowledge(i, j, halted, hcap)
            robots[i] = st
            rejoined.append((i, k, cell))
            # the rejoined robot's packets still in flight predate its halt: a no-op for every
            # memory (older than the rejoin's virtual packet), so they are dropped here
            pending = [(at, r, p) for at, r, p in pending if p.sender != i]
        news = TickNews(tuple(sorted(halted.items())), tuple(rejoined))
        arrivals: dict[int, list[Packet]] = {}
        rest = []
        for at, r, p in pending:
            if at == k:
                arrivals.setdefault(r, []).append(p)
            else:
                rest.append((at, r, p))
        led = copy.copy(self._ledger)  # whatever else the Ledger holds (map, starts) is shared
        led.halted, led.tick = {}, k
        led.copies = {i: {} for i in self.roster}
        dummy = {s: Known(k - 2 - self.kcap, self.starts[s], self.starts[s], frozenset(), False)
                 for s in self.roster}
        led.mem = {i: ({s: kn for s, kn in dummy.items() if s != i} if (not self.reach or i not in lmem)
                       else dict(lmem[i])) for i in self.roster}
        live_arrivals = {i: ps for i, ps in arrivals.items() if robots[i] is not None}
        # the rejoin rule of docs/semantics.md 3b is applied here rather than by Ledger.begin, whose
        # reset of the rejoined robot's own knowledge uses absolute tick -1 (not this frame's)
        led.begin(k, live_arrivals, halted, ())
        for r, k_r, cell in rejoined:
            for i in self.roster:
                if i != r and robots[i] is not None and led.mem[i][r].tick <= k_r - 1:
                    led.mem[i][r] = Known(k_r - 1, cell, cell, frozenset(), False)
        if summary:
            live = [i for i in self.roster if robots[i] is not None]
            new_lmem = {i: led.mem[i] for i in live} if self.reach else {}
            misc = self._misc_id(self._clmem(new_lmem, k + 1, halted), hcap, halted, used, j.kc + 1)
            why = tuple(self._why_s.setdefault(w, w) for w in (led.why_not(i, c) for i, c in self._wcells))
            led = (why, misc)
        return robots, halted, used, rest, news, arrivals, led, hcap

    def successors(self, j: Joint) -> Iterator[Outcome]:
        """Every resolution of the tick from ``j`` (concrete successors, absolute ticks)."""
        for halt, rejoin in self._halt_combos(j):
            yield from self._resolve(j, halt, rejoin)

    def _halt_combos(self, j: Joint):
        opts = self.opts
        halt_opts = []
        for i in self.roster:
            if not opts.halts:
                halt_opts.append([((), ())])
            elif i in j.halted:
                halt_opts.append([((), ())] + ([((), (i,))] if opts.rejoin else []))
            elif j.used.get(i, 0) < opts.max_halts:
                halt_opts.append([((), ()), ((i,), ())])
            else:
                halt_opts.append([((), ())])
        for combo in product(*halt_opts):
            yield tuple(i for h, _ in combo for i in h), tuple(i for _, r in combo for i in r)

    def _resolve(self, j: Joint, halt, rejoin, fixed: Choice | None = None):
        """Every resolution of the tick after the halts/rejoins, as Outcome objects (the replay
        path: every random branch separately, absolute ticks, nothing canonical)."""
        k = j.k
        robots, halted, used, rest, news, arrivals, led, hcap = self._begin(j, halt, rejoin)
        live = [i for i in self.roster if robots[i] is not None]
        branches = []
        for i in live:
            opts_i = self._steps(i, robots[i], arrivals.get(i, []), j.sensed[i], news)
            if fixed is not None:
                want = dict(fixed.scripts).get(i, ())
                opts_i = [o for o in opts_i if o[0] == want][:1]
                if not opts_i:
                    raise ValueError(f"trace replay: MR{i} has no branch {want}")
            branches.append(opts_i)
        rej = set(rejoin)
        before = {i: j.sensed[i][0] for i in self.roster}
        announced = {i: (robots[i].announced if robots[i] is not None else None) for i in self.roster}
        k1 = k + 1
        new_lmem = {i: led.mem[i] for i in live} if self.reach else {}
        fate_vals = [DROP] + list(range(self.opts.max_late + 1))
        for picks in product(*branches):
            results = {i: r for i, (_, r) in zip(live, picks)}
            scripts = tuple((i, s) for i, (s, _) in zip(live, picks))
            movers = [i for i in live if i not in rej and results[i].state.cell != j.sensed[i][0]]
            stay_sets = ([tuple(fixed.stayed)] if fixed is not None else
                         [tuple(i for i, s in zip(movers, bits) if s)
                          for bits in product((False, True), repeat=len(movers))])
            for stayed in stay_sets:
                after_states = {}
                for i in self.roster:
                    if i in results and i not in rej and i not in stayed:
                        after_states[i] = results[i].state.state
                    else:
                        after_states[i] = j.sensed[i]
                after = {i: s[0] for i, s in after_states.items()}
                why = {i: led.why_not(i, after[i]) for i in self.roster if after[i] != before[i]}
                viols = check_tick(k, before, after, announced, {}, {}, why)
                sent = {i: r.packet for i, r in results.items() if after_states[i] == r.state.state}
                links = [(s, r) for s in self.roster if s in sent for r in self.roster if r != s]
                fate_sets = ([fixed.fates] if fixed is not None else
                             [tuple((s, r, f) for (s, r), f in zip(links, fs))
                              for fs in product(fate_vals, repeat=len(links))])
                for fates in fate_sets:
                    ch = Choice(halt, rejoin, scripts, tuple(stayed), tuple(fates))
                    pend = list(rest)
                    for s, r, f in fates:
                        if f != DROP:
                            pend.append((k1 + f, r, sent[s]))
                    new_robots = {i: (results[i].state if i in results else None) for i in self.roster}
                    nxt = Joint(k1, new_robots, after_states, pend, new_lmem, dict(halted), dict(used),
                                j.kc + 1, dict(hcap))
                    yield Outcome(ch, nxt, viols, results, arrivals, news, sent)

    # ----- the search's fast path: factored, deduplicated, on canonical ids -----
    def _outcomes(self, i: int, st_key, got_id: int, st: RobotState, got: tuple, sensed, news: TickNews,
                  news_id: int, halted: dict[int, int], k1: int, rejoined: bool) -> list[tuple]:
        """Robot i's distinct outcomes of one tick, memoised across states (step is pure).

        Random branches whose results agree on the successor's canonical robot state and packet
        (the only parts of a result the joint successor, the monitor and the trace depend on:
        the cell, heading and announcement are in the state) are one outcome, with their count
        ``mult`` and the first script (DFS order) as its representative.  Each outcome is
        ``(mult, script, robot bits, moved-state bits, packet id, moved, after, sends)``.
        """
        mk = (i, st_key, got_id, sensed, news_id, k1)  # got and news interned (news names the halted)
        hit = self._omemo.get(mk)
        if hit is not None:
            self.memo_hits += 1
            return hit
        groups: dict[tuple, list] = {}
        sh_r, sh_s = self._sh_r[i], self._sh_s[i]
        for script, res in self._branches(i, st, list(got), sensed, news):
            rid = self._rid(res.state, k1, halted)
            pid = self._pk.add(self._cpacket(res.packet, k1, halted))
            g = groups.get((rid, pid))
            if g is not None:
                g[0] += 1
                continue
            nxt = res.state.state
            if rejoined:  # moves only from k_r + 1; its packet goes out only if it stays put
                after, moved, sends = sensed, False, nxt == sensed
            else:
                after, moved, sends = nxt, res.state.cell != sensed[0], True
            groups[(rid, pid)] = [1, script, rid << sh_r, self._scode[after] << sh_s, pid, moved, after, sends]
        out = self._omemo[mk] = [tuple(g) for g in groups.values()]
        return out

    def _fates(self, rest: tuple[int, ...], sent: tuple[tuple[int, int], ...]) -> tuple[tuple[int, ...], tuple]:
        """Every fate of every link of the sent packets: (multiset ids in product order, the links
        ``(sender, receiver)``); :func:`fate_tuple` names the fates of one combination."""
        fk = (rest, sent)
        hit = self._fmemo.get(fk)
        if hit is not None:
            return hit
        links = [(s, pid, r) for s, pid in sent for r in self.roster if r != s]
        plist = []
        for fs in product(self.fate_values, repeat=len(links)):
            entries = list(rest)
            for (s, pid, r), f in zip(links, fs):
                if f != DROP:
                    entries.append(self._entry(f, r, pid))
            plist.append(self._multiset(entries))
        hit = self._fmemo[fk] = (tuple(plist), tuple((s, r) for s, _p, r in links))
        return hit

    @property
    def fate_values(self) -> list[int]:
        return [DROP] + list(range(self.opts.max_late + 1))

    def fate_tuple(self, links: tuple, index: int) -> tuple[tuple[int, int, int], ...]:
        """The fates ``(sender, receiver, fate)`` of combination ``index`` of :meth:`_fates`
        (``itertools.product`` order: the last link varies fastest)."""
        vals = self.fate_values
        out = []
        for s, r in reversed(links):
            index, f = divmod(index, len(vals))
            out.append((s, r, vals[f]))
        return tuple(reversed(out))

    def groups(self, key: int):
        """The resolutions of the tick from canonical state ``key``, grouped: one group per
        (halts, distinct outcome per live robot, stayed set), yielding
        ``(base, multisets, mult, violations, at goal, meta)``: the successors are
        ``base | m`` for ``m`` in ``multisets`` (one per link-fate combination), each standing
        for ``mult`` resolutions (the random branches with equal results)."""
        j = self.decanon(key, lazy=True)
        rids = {i: (key >> self._sh_r[i]) & M32 for i in self.roster}
        for halt, rejoin in self._halt_combos(j):
            yield from self._groups(j, key, rids, halt, rejoin)

    def _groups(self, j: Joint, key: int, rids: dict[int, int], halt, rejoin):
        k = j.k
        k1 = k + 1
        lkey = ((key >> 32) & M32, key & M32, halt, tuple((i, j.sensed[i]) for i in rejoin), k)
        roster = self.roster
        ent = self._lmemo.get(lkey)
        if ent is None:
            # Everything of the tick's start is a pure function of lkey: the ids of the state's
            # monitor memory, halted set, halts used and capped tick (misc) and of its in-flight
            # multiset, the halts/rejoins with the rejoin cells, and the frame.  Computed once:
            # the ledger's verdicts, the successors' misc id, the halted/rejoined controllers,
            # the news, each robot's delivered packets (interned), the entries still in flight.
            if isinstance(j.lmem, _LazyLmem):
                j.lmem = j.lmem.build()
            robots, halted, _used, rest, news, arrivals, (why_tab, misc), _hcap = self._begin(j, halt, rejoin, True)
            over = tuple((i, robots[i]) for i in halt + rejoin)
            got_ids = tuple(self._got.add(tuple(arrivals.get(i, ()))) for i in roster)
            rest_e = tuple(self._entry(at - k1, r, self._pk.add(self._cpacket(p, k1, halted))) for at, r, p in rest)
            ent = self._lmemo[lkey] = (why_tab, misc, over, halted, news, self._news.add(news), got_ids, rest_e)
        why_tab, misc, over, halted, news, news_id, got_ids, rest_e = ent
        robots = j.robots
        if over:
            robots = dict(robots)
            robots.update(over)
        wix = self._wix
        live = [i for i in roster if robots[i] is not None]
        rej = set(rejoin)
        outs = []
        got_items = self._got.items
        for n, i in enumerate(roster):
            if robots[i] is None:
                continue
            stk = ("rejoined", robots[i]) if i in rej else rids[i]
            outs.append(self._outcomes(i, stk, got_ids[n], robots[i], got_items[got_ids[n]], j.sensed[i], news,
                                       news_id, halted, k1, i in rej))
        fixed = misc << 32
        sensed = j.sensed
        for i in roster:
            if robots[i] is None:
                fixed |= self._scode[sensed[i]] << self._sh_s[i]
        before = {i: sensed[i][0] for i in roster}
        announced = {i: (robots[i].announced if robots[i] is not None else None) for i in roster}
        stay_bits = {i: self._scode[sensed[i]] << self._sh_s[i] for i in live}
        goal = {i: self.cfgs[i].controller.at_goal for i in roster}
        halted_now = [i for i in roster if robots[i] is None]
        any_halted = bool(halted)
        vmemo: dict[tuple, list[Violation]] = {}
        n_live = len(live)
        for picks in product(*outs):
            mult, base = 1, fixed
            for o in picks:
                mult *= o[0]
                base |= o[2]
            movers = [n for n in range(n_live) if picks[n][5]]
            for bits in product((False, True), repeat=len(movers)):
                stayed = {movers[m] for m in range(len(movers)) if bits[m]}
                b = base
                sent = []
                after = {}
                for n in range(n_live):
                    i, o = live[n], picks[n]
                    if n in stayed:
                        b |= stay_bits[i]
                        after[i] = sensed[i]
                    else:
                        b |= o[3]
                        after[i] = o[6]
                        if o[7]:
                            sent.append((i, o[4]))
                for i in halted_now:
                    after[i] = sensed[i]
                cells = tuple(after[i][0] for i in roster)
                viols = vmemo.get(cells)
                if viols is None:
                    why = {}
                    for i, c in zip(roster, cells):
                        if c != before[i]:
                            why[i] = why_tab[wix[(i, c)]]
                    viols = vmemo[cells] = check_tick(k, before, dict(zip(roster, cells)), announced, {}, {}, why)
                at_goal = not any_halted and all(goal[i](after[i]) for i in roster)
                plist, links = self._fates(rest_e, tuple(sent))
                yield b, plist, mult, viols, at_goal, (halt, rejoin, live, picks, movers, stayed, links)

    def choice_of(self, meta, index: int) -> Choice:
        """The adversary's choice of fate combination ``index`` of a group."""
        halt, rejoin, live, picks, movers, stayed, links = meta
        return Choice(halt, rejoin, tuple((i, o[1]) for i, o in zip(live, picks)),
                      tuple(live[n] for n in movers if n in stayed), self.fate_tuple(links, index))

    def successor_keys(self, j: Joint):
        """``(choice, successor key, violations, at goal, mult)`` per distinct resolution of the
        canonical form of ``j`` (expanded in the search frame): the search's fast path."""
        for base, plist, mult, viols, at_goal, meta in self.groups(self.canon(j)):
            for n, p in enumerate(plist):
                yield self.choice_of(meta, n), base | p, viols, at_goal, mult

    def choice_to(self, key: int, target: int) -> Choice:
        """The first choice (in expansion order) that leads from ``key`` to ``target``."""
        for base, plist, _m, _v, _g, meta in self.groups(key):
            for n, p in enumerate(plist):
                if base | p == target:
                    return self.choice_of(meta, n)
        raise ValueError("trace: no transition to the recorded successor")  # pragma: no cover

    def apply(self, j: Joint, ch: Choice) -> Outcome:
        """The one successor of ``j`` under the adversary's choice ``ch`` (trace replay)."""
        for out in self._resolve(j, ch.halt, ch.rejoin, fixed=ch):
            return out
        raise ValueError("trace replay: no successor")  # pragma: no cover

    def table_sizes(self) -> dict[str, int]:
        return {"robot_states": len(self._rs), "packets": len(self._pk), "in_flight": len(self._pn),
                "monitor_memories": len(self._lm), "outcome_memo": len(self._omemo)}


# ---------------------------------------------------------------------------------------------
# the search
# ---------------------------------------------------------------------------------------------

@dataclass
class CheckResult:
    name: str
    robots: int
    shield: str
    completeness: str
    max_late: int
    halts: bool
    mutant: str | None
    states: int = 0
    transitions: int = 0             # resolutions (every random branch, motion outcome, fate)
    edges: int = 0                   # distinct (state, successor) pairs
    depth: int = 0
    seconds: float = 0.0
    peak_mib: float = 0.0
    step_calls: int = 0
    memo_hits: int = 0
    complete: bool = True            # False: --max-states or --max-depth cut the search
    interrupted: bool = False        # the progress callback asked to stop (fleet check: a signal)
    violation: Violation | None = None
    violation_trace: list[Choice] = field(default_factory=list)
    goal_states: int = 0
    stuck_states: int = 0            # states from which no resolution reaches every goal
    liveness: bool = True            # False: not computed (CheckOptions.liveness off, --no-liveness)
    stuck_trace: list[Choice] = field(default_factory=list)
    stuck_situations: list[Stuck] = field(default_factory=list)  # grouped by where the robots stand
    model: Model | None = None
    lookahead: bool = False          # the states counted are lookahead classes (quotient.py)
    tables: dict[str, int] = field(default_factory=dict)
    method: str = "explicit"         # "pairwise": the compositional proof of pairwise.py
    pair_classes: dict[str, int] | None = None   # pairwise: classes per pair of robots
    abstract_violation: str | None = None        # pairwise: a violating pair transition found
    merged_timers: bool = False      # the model merged the yield timers (CheckOptions.merge_timers)

    @property
    def states_per_s(self) -> float:
        return self.states / self.seconds if self.seconds > 0 else float("inf")

    @property
    def exit_status(self) -> int:
        return 3 if self.violation else (0 if self.complete else 1)

    def summary(self) -> dict:
        return {"instance": self.name, "robots": self.robots, "shield": self.shield,
                "completeness": self.completeness, "max_late": self.max_late, "halts": self.halts,
                "mutant": self.mutant, "lookahead": self.lookahead, "states": self.states, "transitions": self.transitions,
                "edges": self.edges, "depth": self.depth, "seconds": round(self.seconds, 3),
                "peak_mib": round(self.peak_mib, 1),
                "states_per_s": round(self.states_per_s, 1) if self.seconds else None,
                "step_calls": self.step_calls, "memo_hits": self.memo_hits, "complete": self.complete,
                "violation": str(self.violation) if self.violation else None,
                "trace_ticks": len(self.violation_trace) if self.violation else None,
                "goal_states": self.goal_states, "stuck_states": self.stuck_states if self.liveness else None,
                "stuck_trace_ticks": len(self.stuck_trace) if self.stuck_states else None,
                "stuck_situations": [x.summary(self.model.roster if self.model else ()) for x in self.stuck_situations]
                if self.liveness else None,
                "method": self.method, "pair_classes": self.pair_classes,
                "abstract_violation": self.abstract_violation, "merged_timers": self.merged_timers,
                "interrupted": self.interrupted}


@dataclass(frozen=True)
class Stuck:
    """One liveness finding: the stuck states in which the robots stand on ``cells`` (roster
    order) with ``halted`` halted, and a shortest trace into one of them (``None`` beyond
    ``STUCK_TRACES`` situations)."""

    cells: tuple[Cell, ...]
    halted: tuple[int, ...]
    states: int
    ticks: int                        # the BFS depth of the shallowest: its shortest trace's length
    trace: list[Choice] | None

    def where(self, roster: tuple[int, ...]) -> dict[str, list[int]]:
        return {f"MR{i}": list(c) for i, c in zip(roster, self.cells)}

    def summary(self, roster: tuple[int, ...]) -> dict[str, object]:
        return {"cells": self.where(roster), "halted": [f"MR{i}" for i in self.halted], "states": self.states,
                "trace_ticks": self.ticks, "traced": self.trace is not None}


STUCK_TRACES = 50  # situations that get a trace (each is re-derived tick by tick on concrete states)


def peak_rss_mib() -> float:
    """The process's peak resident set size (getrusage: KiB on Linux, bytes on macOS)."""
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return rss / (2 ** 20 if sys.platform == "darwin" else 2 ** 10)


def _path(parent, sid: int) -> list[int]:
    """The state ids on the BFS tree from the initial state to ``sid``."""
    path = [sid]
    while parent[sid] >= 0:
        sid = parent[sid]
        path.append(sid)
    return path[::-1]


def _trace(model: Model, keys_: list[int], parent, sid: int, quotient=None, violation: bool = False
           ) -> list[Choice]:
    """The choices along the BFS tree from the initial state to ``sid`` (re-derived by expanding
    each parent again, so the search stores no choice per state); with ``violation`` one more
    tick, the first violating resolution from ``sid``."""
    path = _path(parent, sid)
    if quotient is not None:
        return quotient.trace([keys_[c] for c in path], violation)
    out = [model.choice_to(keys_[a], keys_[b]) for a, b in zip(path, path[1:])]
    if violation:
        out.append(next(model.choice_of(meta, 0) for _b, _p, _m, viols, _g, meta in model.groups(keys_[sid])
                        if viols))
    return out


def check(sc: Scenario, opts: CheckOptions, progress: Progress | None = None
          ) -> CheckResult:
    """Breadth-first exhaustive search of ``sc`` under ``opts`` (shortest traces).

    States are numbered in BFS order (so the queue is the range of ids, and depth is monotone
    in the id); per state the search keeps its canonical key (an int), its parent and depth in
    int arrays, whether it is a goal state, and its distinct successors in one flat int array.

    With ``merge_timers`` (``--merge-timers``) the search runs on the merged yield timers
    (:meth:`Model._branches`), safety only; a violation found there may be spurious, so the
    exact search (same bounds) decides: its result with the real shortest counterexample, or
    its verdict if it completes; otherwise the merged result, inconclusive (exit 1, never 0).
    """
    res = _search(sc, opts, progress)
    if not (opts.merge_timers and res.violation is not None):
        return res
    return recheck_exactly(res, lambda: _search(sc, replace(opts, merge_timers=False, liveness=False), progress),
                           "merged timers, then explicit", f"{res.violation} (merged timers)")


def recheck_exactly(over: CheckResult, exact_search: Callable[[], CheckResult], method: str, found: str
                    ) -> CheckResult:
    """An over-approximation's result ``over`` found ``found``, which may be spurious: the exact
    search decides.  Its result (named ``method``) when it refutes (exit 3, the real shortest
    counterexample) or completes; otherwise ``over``, inconclusive (exit 1, never 0)."""
    exact = exact_search()
    exact.method, exact.abstract_violation = method, found
    if exact.violation is not None or exact.complete:
        return exact
    over.abstract_violation, over.violation, over.complete = found, None, False
    over.interrupted = over.interrupted or exact.interrupted
    over.seconds += exact.seconds
    over.peak_mib = max(over.peak_mib, exact.peak_mib)
    return over


def _search(sc: Scenario, opts: CheckOptions, progress: Progress | None = None
            ) -> CheckResult:
    """:func:`check`'s breadth-first search, in the model ``opts`` names."""
    model = Model(sc, opts)
    merged = opts.merge_timers  # an over-approximation: no liveness, no concrete traces
    res = CheckResult(sc.name, len(sc.robots), opts.shield, opts.completeness, opts.max_late, opts.halts,
                      opts.mutant, model=model, lookahead=opts.quotient, liveness=opts.liveness and not merged)
    if merged:
        res.method, res.merged_timers = "merged timers", True
    t0 = time.perf_counter()
    max_states, max_depth = opts.max_states, opts.max_depth
    quot = None
    with ExitStack() as stack:
        for p in mutant_patches(opts.mutant):
            stack.enter_context(p)
        init = model.initial()
        key0 = model.canon(init)
        space = model
        if opts.quotient:
            from fleet.assurance.quotient import Quotient
            quot = space = Quotient(model)
            key0 = quot.class_of(key0)
        ids: dict[int, int] = {key0: 0}
        keys_: list[int] = [key0]
        parent, depth = array("i", [-1]), array("i", [0])
        goal = bytearray([model.at_goal(init)])
        succ_off, succ = array("q", [0]), array("i")
        keep_edges, edges = res.liveness, 0  # safety only: the edge arrays are not kept
        transitions = 0
        sid, last = 0, 0.0
        while sid < len(keys_):
            d = depth[sid]
            if max_depth is not None and d >= max_depth:
                if keep_edges:
                    succ_off.append(len(succ))
                res.complete = False
                sid += 1
                continue
            out = set()
            stop = False
            for base, plist, mult, viols, at_goal, meta in space.groups(keys_[sid]):
                transitions += mult * len(plist)
                if viols and res.violation is None:
                    res.violation = replace(viols[0], tick=d) if merged else viols[0]  # merged: no trace
                    res.violation_trace = [] if merged else _trace(model, keys_, parent, sid, quot, violation=True)
                    if opts.stop_at_violation:
                        stop = True
                        break
                for p in plist:
                    kk = base | p
                    nid = ids.get(kk)
                    if nid is None:
                        nid = len(keys_)
                        if nid >= max_states:
                            res.complete = False
                            continue
                        ids[kk] = nid
                        keys_.append(kk)
                        parent.append(sid)
                        depth.append(d + 1)
                        goal.append(at_goal)
                    out.add(nid)
            edges += len(out)
            if keep_edges:
                succ.extend(out)
                succ_off.append(len(succ))
            sid += 1
            if stop:
                res.complete = False
                break
            if progress is not None and time.perf_counter() - last > 0.5:
                last = time.perf_counter()
                if progress(len(keys_), len(keys_) - sid, d):
                    res.complete, res.interrupted = False, True
                    break
    res.seconds = time.perf_counter() - t0
    res.transitions, res.edges = transitions, edges
    res.states, res.depth = len(keys_), max(depth)
    res.step_calls, res.memo_hits = model.step_calls, model.memo_hits
    res.goal_states = sum(goal)
    if res.violation is not None and not merged:  # the search ran in the BASE frame: report absolute ticks
        last_o = replay_trace(sc, opts, res.violation_trace)[-1]
        res.violation = last_o.violations[0] if last_o.violations else res.violation
    if res.liveness and res.violation is None and res.complete:
        with ExitStack() as stack:  # the stuck trace is re-derived with the same step()
            for p in mutant_patches(opts.mutant):
                stack.enter_context(p)
            _liveness(res, model, keys_, succ_off, succ, goal, parent, depth, quot)
    res.tables = {**model.table_sizes(), **(quot.table_sizes() if quot is not None else {})}
    res.peak_mib = peak_rss_mib()  # after the liveness pass, which briefly holds the edge arrays
    return res


def _liveness(res: CheckResult, model: Model, keys_, succ_off, succ, goal, parent, depth, quot=None) -> None:
    """States that cannot reach 'every robot at its goal' under any resolution (backward BFS on
    the successor arrays, vectorised)."""
    import numpy as np
    n = len(goal)
    off = np.frombuffer(succ_off, dtype=np.int64)
    dst = np.frombuffer(succ, dtype=np.int32) if len(succ) else np.zeros(0, np.int32)
    src = np.repeat(np.arange(n, dtype=np.int32), np.diff(off))
    order = np.argsort(dst, kind="stable")
    psrc = src[order]
    del src, order
    counts = np.bincount(dst, minlength=n)
    pstart = np.concatenate(([0], np.cumsum(counts)))
    can = np.frombuffer(bytes(goal), dtype=np.uint8).astype(bool)
    frontier = np.flatnonzero(can)
    while frontier.size:
        lens = counts[frontier]
        total = int(lens.sum())
        if not total:
            break
        firsts = np.cumsum(lens) - lens
        idx = np.repeat(pstart[frontier] - firsts, lens) + np.arange(total)
        preds = psrc[idx]
        preds = np.unique(preds[~can[preds]])
        can[preds] = True
        frontier = preds
    stuck = np.flatnonzero(~can)
    res.stuck_states = int(stuck.size)
    if stuck.size:
        res.stuck_situations = _situations(model, keys_, parent, depth, stuck.tolist(), quot)
        res.stuck_trace = res.stuck_situations[0].trace or []


def _situations(model: Model, keys_: list[int], parent: array, depth: array, stuck: list[int],
                quot: Quotient | None = None) -> list[Stuck]:
    """The stuck states grouped by situation (where the robots stand, and which are halted),
    shallowest first, each with its count and a shortest trace (docs/assurance.md, "Liveness").

    States of one situation differ in what the robots know and plan, their headings and the
    packets in flight; one trace each keeps the report readable when thousands of states are
    stuck in a handful of places.  Ids are in BFS order, so a situation's first id is a
    shallowest one and ``depth`` is its trace's length."""
    where = quot.cells if quot is not None else model.cells
    first: dict[tuple, int] = {}
    count: dict[tuple, int] = {}
    for sid in stuck:
        key = keys_[sid]
        c = (where(key), () if quot is not None else model.halted(key))
        if c not in first:
            first[c] = sid
        count[c] = count.get(c, 0) + 1
    out = []
    for n, ((cells, halted), sid) in enumerate(first.items()):
        trace = _trace(model, keys_, parent, sid, quot) if n < STUCK_TRACES else None
        out.append(Stuck(cells, halted, count[(cells, halted)], depth[sid], trace))
    return out


# ---------------------------------------------------------------------------------------------
# traces: text and MCAP
# ---------------------------------------------------------------------------------------------

def replay_trace(sc: Scenario, opts: CheckOptions, trace: list[Choice], sink=None) -> list[Outcome]:
    """Re-run ``trace`` from tick 0 with absolute ticks (emitting to ``sink`` as ``fleet sim`` does)."""
    model = Model(sc, opts)
    outs = []
    with ExitStack() as stack:
        for p in mutant_patches(opts.mutant):
            stack.enter_context(p)
        j = model.initial()
        for ch in trace:
            o = model.apply(j, ch)
            if sink is not None:
                _emit_tick(sc, j, o, sink)
            outs.append(o)
            j = o.joint
        if sink is not None:
            _emit(sink, keys.POSES, _poses(sc, j), j.k)
    return outs


def _emit(sink, key: str, msg, tick: int) -> None:
    sink(key, msg if isinstance(msg, bytes) else protocol.encode(msg), tick)


def _poses(sc: Scenario, j: Joint) -> protocol.Poses:
    rows = []
    for i in sc.roster:
        cell, h = j.sensed[i]
        x, y = sc.grid.centre(cell)
        rows.append((i, x, y, heading_angle(h), cell[0], cell[1], h))
    return protocol.Poses(j.k, tuple(rows))


def _emit_tick(sc: Scenario, j: Joint, o: Outcome, sink) -> None:
    """The messages FleetSim.step_all emits for one tick, from the trace's outcome."""
    k, news = j.k, o.news
    _emit(sink, keys.TICK, protocol.Tick(k, 0.0, news.halted,
                                         tuple((r, kr, c[0], c[1]) for r, kr, c in news.rejoined)), k)
    _emit(sink, keys.POSES, _poses(sc, j), k)
    for i, r in o.results.items():
        got = o.arrivals.get(i, [])
        _emit(sink, keys.robot_key(keys.DECISION, i), decision_message(k, i, j.sensed[i], r, got), k)
        _emit(sink, keys.robot_key(keys.COMMAND, i), protocol.Command(k, i, int(r.applied)), k)
    for v in o.violations:
        _emit(sink, keys.EVENT, protocol.Event(k, v.kind, v.robots, v.cells), k)
    fates = {(s, r): f for s, r, f in o.choice.fates}
    rows = []
    halted_now = set(o.joint.halted)
    for i in sc.roster:
        p = o.sent.get(i)
        if p is not None:
            _emit(sink, keys.robot_key(keys.PACKET, i), encode_packet(p), k)
        for t in sc.roster:
            if t == i:
                continue
            if p is None:
                rows.append((i, t, 0, "halted" if i in halted_now else "withheld", 0))
                continue
            f = fates[(i, t)]
            rows.append((i, t, 0, "loss", 0) if f == DROP else (i, t, 1, "late" if f else "", f))
    _emit(sink, keys.DELIVERY, protocol.Delivery(k, tuple(rows)), k)


def write_counterexample(path: str, sc: Scenario, opts: CheckOptions, trace: list[Choice], summary: dict) -> None:
    """The trace as an MCAP file with the channels of ``fleet sim --record``."""
    import argparse

    from netem.loss import LinkSpec, LossNetwork
    from recordings.writer import open_recorder
    net = LossNetwork(0, LinkSpec())
    rec = open_recorder(path, sc, argparse.Namespace(completeness=opts.completeness), shield=opts.shield, seed=0, network=net,
                        source="fleet sim")
    try:
        outs = replay_trace(sc, opts, trace, sink=rec.sink)
        last = outs[-1].joint.k if outs else 0
        _emit(rec.sink, keys.SUMMARY, protocol.Summary({**summary, "source": "fleet check"}), last)
    finally:
        rec.close()


def format_trace(sc: Scenario, opts: CheckOptions, trace: list[Choice]) -> list[str]:
    lines = []
    outs = replay_trace(sc, opts, trace)
    for n, (ch, o) in enumerate(zip(trace, outs)):
        cells = " ".join(f"MR{i}{tuple(o.joint.sensed[i][0])}" for i in sc.roster)
        acts = " ".join(f"MR{i}:{r.applied.name}{'(' + r.reason + ')' if r.reason else ''}"
                        for i, r in o.results.items())
        lines.append(f"  tick {n}: {acts} | {ch.describe()} -> {cells}")
        for v in o.violations:
            lines.append(f"    VIOLATION {v}")
    return lines


__all__ = ["CheckOptions", "CheckResult", "Model", "Joint", "Choice", "ScriptedRandom", "check",
           "suite_scenario", "all_placements", "replay_trace", "write_counterexample", "format_trace",
           "SUITE_MAPS", "SUITE_PLACEMENTS", "SUITE_SMALL", "MUTANTS", "BASE"]
