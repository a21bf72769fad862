"""The conventional method [31] of the paper's Sec. V-A: all N robots composed into one system.

Used only by benchmarks and tests, as the baseline the AS-Shields are measured against (Fig. 10).

Two single-robot models are composed (:func:`local_model`):

* ``position``: the paper's counting model.  A state is a free cell; five inputs ``E, +x, -x, +y,
  -y``.  This is what Fig. 10 counts: ``51!/(51-N)!`` joint states and ``5^N`` joint inputs each.
* ``headings``: the abstraction our robots actually run (Eq. 24-26, Algorithm 1): a state is
  ``(cell, heading)`` and the inputs are :class:`robot_agent.abstraction.Input` (``E, T+, T-, R+,
  R-``); ``P(F, N) * 4^N`` joint states.

Both keep the nondeterminism of Eq. 24: a translation has the successors {moved, stayed}.

The composed system (:func:`compose`), vectorised with numpy (joint states are mixed-radix
integers ``sum_i l_i * L^(N-1-i)`` of the local states ``l_i``, successors are table look-ups on
whole arrays, one joint input at a time):

* joint states: N-tuples of local states in pairwise distinct cells;
* examined transitions: every (joint state, joint input) pair, ``5^N`` per state (the paper's
  "each state has five transitions because |U| = 5");
* defined pairs: every robot's input defined by Algorithm 1 (``N! e_N(w)`` for ``headings``, the
  formula of :mod:`fleet.bench.states`);
* safe pairs: the symbolic barrier removes the unsafe ones.  A joint translation is kept only if
  *every* combination of moved/stayed outcomes is safe: no two robots in one cell and no two
  robots swapping.  Collisions are pairwise and the outcomes of different robots combine freely,
  so this is exactly: for every pair i, j the sets of cells i and j may occupy after the step are
  disjoint (``moved_i != cur_j``, ``moved_j != cur_i``, ``moved_i != moved_j``), which excludes
  swaps too;
* successor edges: one per outcome combination of a safe pair (``2^k`` for k translating robots).

The joint controller (:func:`synthesise`) is a reachability fixed point on the composed system:
``W_0`` = the joint goal states and ``W_{k+1} = W_k u {x : exists u, r(x, u) subset of W_k u {x},
r(x, u) != {x}}``.  The self-loop ``x`` is the all-stayed outcome (every translating robot saw a
dropout); tolerating it is the assumption the single-robot Dijkstra controller of Eq. 28 also
makes (dropouts are not permanent), so from any state of the domain every outcome is safe and
either retries or lands in a strictly lower layer.  It is computed backwards layer by layer with
a counter per pair of its outcomes not yet won (linear in the number of edges), the lowest joint
input winning ties.
"""
from __future__ import annotations

import random
import time
from dataclasses import dataclass, field
from itertools import combinations

import numpy as np

from robot_agent.abstraction import INPUTS, successors
from robot_agent.grid import HEADINGS, Cell, GridMap

MODELS = ("position", "headings")
N_INPUTS = 5
_POSITION_STEPS: tuple[Cell, ...] = ((0, 0), (1, 0), (-1, 0), (0, 1), (0, -1))  # E, +x, -x, +y, -y


@dataclass(frozen=True)
class LocalModel:
    """One robot's finite abstraction as arrays (Eq. 24-26 under Algorithm 1)."""

    name: str
    cells: tuple[Cell, ...]          # free cells, index = cell id
    cell_of: np.ndarray              # (L,) cell id of every local state
    succ: np.ndarray                 # (L, 5) the 'moved' successor of every input, -1 if NULL
    translation: np.ndarray          # (5,) True for the nondeterministic inputs
    states: tuple[tuple, ...]        # local state -> (cell,) or (cell, heading)

    @property
    def size(self) -> int:
        return len(self.cell_of)

    def local(self, cell: Cell, heading: int | None = None) -> int:
        """The local state index of a cell (and heading for the ``headings`` model)."""
        c = self.cells.index(cell)
        return c if self.name == "position" else 4 * c + (heading or 0)

    def goal_locals(self, cell: Cell, heading: int | None = None) -> tuple[int, ...]:
        """Local goal states: the target cell, with one heading or all four when it is free."""
        c = self.cells.index(cell)
        if self.name == "position":
            return (c,)
        return (4 * c + heading,) if heading is not None else tuple(4 * c + h for h in HEADINGS)


def local_model(grid: GridMap, name: str) -> LocalModel:
    """The single-robot abstraction of ``grid`` as a :class:`LocalModel` (``position``/``headings``)."""
    cells = tuple(grid.free_cells())
    cid = {c: i for i, c in enumerate(cells)}
    if name == "position":
        succ = np.full((len(cells), N_INPUTS), -1, dtype=np.int64)
        for i, (x, y) in enumerate(cells):
            for u, (dx, dy) in enumerate(_POSITION_STEPS):
                t = (x + dx, y + dy)
                if grid.is_free(t):
                    succ[i, u] = cid[t]
        return LocalModel(name, cells, np.arange(len(cells)), succ,
                          np.array([False, True, True, True, True]), tuple((c,) for c in cells))
    if name != "headings":
        raise ValueError(f"unknown model {name!r} (expected one of {MODELS})")
    states = [(c, h) for c in cells for h in HEADINGS]
    sid = {s: i for i, s in enumerate(states)}
    succ = np.full((len(states), N_INPUTS), -1, dtype=np.int64)
    for i, s in enumerate(states):
        for u in INPUTS:
            moved = [t for t in successors(grid, s, u) if t != s or not u.is_translation]
            if moved:
                succ[i, int(u)] = sid[moved[0]]
    trans = np.array([u.is_translation for u in INPUTS])
    return LocalModel(name, cells, np.repeat(np.arange(len(cells)), 4), succ, trans, tuple(states))


@dataclass
class Composed:
    """The composed system and, after :func:`synthesise`, its joint controller."""

    model: LocalModel
    n: int
    state_ids: np.ndarray            # (S,) sorted joint ids of the joint states
    locals: np.ndarray               # (S, N) local state of every robot
    examined: int                    # (state, joint input) pairs considered: S * 5^N
    defined: int                     # pairs whose every robot input is defined
    pair_src: np.ndarray             # (P,) safe pairs: source state index
    pair_u: np.ndarray               # (P,) safe pairs: joint input
    edge_pair: np.ndarray            # (E',) non-self successor edges: pair index
    edge_out: np.ndarray             # (E',) non-self successor edges: target state index
    edges: int                       # all successor edges of the safe pairs (self-loops included)
    build_seconds: float = 0.0
    rank: np.ndarray | None = None   # (S,) layer of the fixed point, -1 outside the domain
    policy: np.ndarray | None = None  # (S,) joint input of the controller, -1 outside the domain
    synth_seconds: float = 0.0
    goal: tuple[tuple[int, ...], ...] = field(default=())

    @property
    def states(self) -> int:
        return len(self.state_ids)

    @property
    def safe(self) -> int:
        return len(self.pair_src)

    @property
    def domain(self) -> int:
        return int((self.rank >= 0).sum()) if self.rank is not None else 0

    def joint_id(self, locals_: tuple[int, ...]) -> int:
        v = 0
        for l in locals_:
            v = v * self.model.size + int(l)
        return v

    def index(self, locals_: tuple[int, ...]) -> int:
        """State index of a joint local state (ValueError if it is not a joint state)."""
        jid = self.joint_id(locals_)
        k = int(np.searchsorted(self.state_ids, jid))
        if k >= len(self.state_ids) or self.state_ids[k] != jid:
            raise ValueError(f"{locals_} is not a joint state (two robots in one cell?)")
        return k

    def inputs(self, locals_: tuple[int, ...]) -> tuple[int, ...] | None:
        """The controller's joint input as one input per robot; None outside its domain."""
        if self.policy is None:
            raise RuntimeError("synthesise() first")
        u = int(self.policy[self.index(locals_)])
        return None if u < 0 else input_digits(u, self.n)

    def stats(self) -> dict:
        return {"model": self.model.name, "n": self.n, "states": self.states,
                "transitions": self.examined, "defined": self.defined, "safe": self.safe,
                "edges": self.edges, "domain": self.domain, "build_seconds": self.build_seconds,
                "synth_seconds": self.synth_seconds}


def input_digits(u: int, n: int) -> tuple[int, ...]:
    """Joint input id -> per-robot inputs (robot 0 most significant, base 5)."""
    out = []
    for _ in range(n):
        u, d = divmod(u, N_INPUTS)
        out.append(d)
    return tuple(reversed(out))


def _joint_states(model: LocalModel, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(sorted joint ids, (S, N) locals) of the N-tuples in pairwise distinct cells."""
    size = model.size
    ids = np.arange(size ** n, dtype=np.int64)
    loc = np.empty((ids.size, n), dtype=np.int64)
    rest = ids.copy()
    for i in range(n - 1, -1, -1):
        rest, loc[:, i] = np.divmod(rest, size)
    cells = model.cell_of[loc]
    ok = np.ones(ids.size, dtype=bool)
    for i, j in combinations(range(n), 2):
        ok &= cells[:, i] != cells[:, j]
    return ids[ok], loc[ok]


def compose(grid: GridMap, n: int, model: str = "headings") -> Composed:
    """Build the composed system of ``n`` robots on ``grid`` and eliminate its unsafe pairs."""
    if n < 1:
        raise ValueError("n must be at least 1")
    t0 = time.perf_counter()
    lm = local_model(grid, model)
    ids, loc = _joint_states(lm, n)
    cur = lm.cell_of[loc]
    weights = np.array([lm.size ** (n - 1 - i) for i in range(n)], dtype=np.int64)
    idx_t = np.int32 if ids.size * N_INPUTS ** n < 2 ** 31 else np.int64  # state and pair indices
    defined = 0
    srcs: list[np.ndarray] = []
    us: list[np.ndarray] = []
    e_pair: list[np.ndarray] = []
    e_out: list[np.ndarray] = []
    edges = pairs = 0
    for uj in range(N_INPUTS ** n):
        ud = input_digits(uj, n)
        nxt = np.stack([lm.succ[loc[:, i], ud[i]] for i in range(n)], axis=1)
        ok = (nxt >= 0).all(axis=1)
        defined += int(ok.sum())
        if not ok.any():
            continue
        mov = lm.cell_of[np.where(nxt >= 0, nxt, 0)]
        for i, j in combinations(range(n), 2):
            ok &= (mov[:, i] != cur[:, j]) & (mov[:, j] != cur[:, i]) & (mov[:, i] != mov[:, j])
        src = np.flatnonzero(ok)
        if src.size == 0:
            continue
        srcs.append(src.astype(idx_t))
        us.append(np.full(src.size, uj, dtype=np.int16 if n <= 6 else np.int64))
        pidx = np.arange(pairs, pairs + src.size, dtype=np.int64).astype(idx_t)
        pairs += src.size
        trans = [i for i in range(n) if lm.translation[ud[i]]]
        nx, lc = nxt[src], loc[src]
        stays_put = all(ud[i] == 0 for i in range(n) if i not in trans)
        for mask in range(1 << len(trans)):
            edges += src.size
            moved = {trans[b] for b in range(len(trans)) if mask >> b & 1}
            if stays_put and not moved:
                continue  # the all-stayed outcome is the source itself (the self-loop)
            cols = [nx[:, i] if (i in moved or i not in trans) else lc[:, i] for i in range(n)]
            jid = np.stack(cols, axis=1) @ weights
            e_out.append(np.searchsorted(ids, jid).astype(idx_t))
            e_pair.append(pidx)
    cat = (lambda xs, dt: np.concatenate(xs) if xs else np.empty(0, dtype=dt))
    comp = Composed(lm, n, ids, loc, ids.size * N_INPUTS ** n, defined, cat(srcs, idx_t),
                    cat(us, np.int16), cat(e_pair, idx_t), cat(e_out, idx_t), edges)
    comp.build_seconds = time.perf_counter() - t0
    return comp


def _ranges(starts: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Concatenation of ``arange(s, s + l)`` for every (s, l), vectorised."""
    total = int(lengths.sum())
    if total == 0:
        return np.empty(0, dtype=np.int64)
    ends = np.cumsum(lengths)
    out = np.ones(total, dtype=np.int64)
    nz = lengths > 0
    s, e, l = starts[nz], ends[nz], lengths[nz]
    out[0] = s[0]
    out[e[:-1]] = s[1:] - (s[:-1] + l[:-1] - 1)
    return np.cumsum(out)


def synthesise(comp: Composed, goals: list[tuple[int, ...]]) -> Composed:
    """The reachability fixed point of the module docstring; ``goals[i]``: robot i's local goals."""
    t0 = time.perf_counter()
    if len(goals) != comp.n:
        raise ValueError(f"{comp.n} robots need {comp.n} goal sets, got {len(goals)}")
    s_count = comp.states
    is_goal = np.ones(s_count, dtype=bool)
    for i, g in enumerate(goals):
        is_goal &= np.isin(comp.locals[:, i], np.asarray(g))
    rank = np.full(s_count, -1, dtype=np.int64)
    policy = np.full(s_count, -1, dtype=np.int64)
    rank[is_goal] = 0
    policy[is_goal] = 0
    count = np.bincount(comp.edge_pair, minlength=comp.safe)  # outcomes not yet won, per pair
    order = np.argsort(comp.edge_out, kind="stable")
    by_out = comp.edge_pair[order]
    offsets = np.zeros(s_count + 1, dtype=np.int64)
    np.cumsum(np.bincount(comp.edge_out, minlength=s_count), out=offsets[1:])
    del order
    frontier = np.flatnonzero(is_goal)
    layer = 0
    while frontier.size:
        hit = by_out[_ranges(offsets[frontier], offsets[frontier + 1] - offsets[frontier])]
        if hit.size == 0:
            break
        p, c = np.unique(hit, return_counts=True)
        count[p] -= c
        won = p[count[p] == 0]
        src = comp.pair_src[won]
        keep = rank[src] < 0
        won, src = won[keep], src[keep]
        if src.size == 0:
            break
        o = np.lexsort((comp.pair_u[won], src))
        src_s, won_s = src[o], won[o]
        first = np.ones(src_s.size, dtype=bool)
        first[1:] = src_s[1:] != src_s[:-1]
        layer += 1
        frontier = src_s[first]
        rank[frontier] = layer
        policy[frontier] = comp.pair_u[won_s[first]]
    comp.rank, comp.policy, comp.goal = rank, policy, tuple(tuple(g) for g in goals)
    comp.synth_seconds = time.perf_counter() - t0
    return comp


def composed_controller(grid: GridMap, targets: list[tuple[Cell, int | None]],
                        model: str = "headings") -> Composed:
    """Compose ``len(targets)`` robots on ``grid`` and synthesise the joint controller."""
    comp = compose(grid, len(targets), model)
    return synthesise(comp, [comp.model.goal_locals(c, h) for c, h in targets])


@dataclass
class Rollout:
    """A closed-loop run of the joint controller (see :func:`rollout`)."""

    ticks: int
    arrived: bool
    collisions: int
    swaps: int
    cells: list[tuple[Cell, ...]]


def rollout(comp: Composed, start: tuple[int, ...], rng: random.Random, p_stay: float = 0.0,
            max_ticks: int = 10_000) -> Rollout:
    """Run the joint controller from ``start`` (local states); each translation stays with ``p_stay``.

    Checks the invariants independently of the synthesis: no two robots in one cell, no swap.
    """
    lm, cur = comp.model, tuple(start)
    trace = [tuple(lm.cells[lm.cell_of[l]] for l in cur)]
    collisions = swaps = 0
    for tick in range(max_ticks):
        k = comp.index(cur)
        if comp.rank[k] == 0:
            return Rollout(tick, True, collisions, swaps, trace)
        u = comp.inputs(cur)
        if u is None:
            return Rollout(tick, False, collisions, swaps, trace)
        nxt = []
        for l, ui in zip(cur, u):
            t = int(lm.succ[l, ui])
            if lm.translation[ui] and rng.random() < p_stay:
                t = l
            nxt.append(t)
        before = [int(lm.cell_of[l]) for l in cur]
        after = [int(lm.cell_of[l]) for l in nxt]
        collisions += len(after) - len(set(after))
        swaps += sum(1 for i, j in combinations(range(comp.n), 2)
                     if after[i] == before[j] and after[j] == before[i] and after[i] != before[i])
        cur = tuple(nxt)
        trace.append(tuple(lm.cells[c] for c in after))
        if collisions:
            return Rollout(tick + 1, False, collisions, swaps, trace)
    return Rollout(max_ticks, False, collisions, swaps, trace)
