"""The ``reach`` completeness rule: per-peer memory, reach sets and the widened barrier.

docs/semantics.md section 3a.  Robot i keeps, for every other robot j, the newest packet pi_j it
has received for any tick <= k-1.  Before j's first packet, pi_j is the *virtual packet* of tick
-1 at j's start cell (everyone is at its start at tick 0 and nobody translates then).  With the
age ``a_j = (k-1) - tick(pi_j)``, ``R_j(k) = Ball(cell(pi_j), a_j) u Ball(next(pi_j), a_j)``
holds j's cell at the start and at the end of tick k, whatever packets were lost, late or
reordered.  Robot i may translate into c only if c is its announced cell and ``c`` lies in no
``R_j(k)`` (and, under shield beta, in no blocked set of a *fresh* ``pi_j``, ``a_j = 0``).

Section 3b: while the world's ``Tick(k)`` lists j as halted since ``k_h``, ``R_j`` is frozen at
``R_j(k_h)``; when it names j as rejoined at ``k_r`` in cell c, pi_j becomes the virtual packet of
tick ``k_r - 1`` at c.

Conflicting packets (two different packets of one sender for one tick) make the sender unheard
for that tick; an identical duplicate is harmless.  Everything here is pure: the received packets
and the tick's news come in as arguments.
"""
from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from functools import cached_property

from robot_agent.grid import Cell, GridMap
from robot_agent.packet import Packet, PacketError, decode_packet
from robot_agent.reach import reach_table

STRICT = "strict"
REACH = "reach"
COMPLETENESS = (REACH, STRICT)

Memory = tuple[tuple[int, Packet], ...]  # (sender, newest packet), sorted by sender


@dataclass(frozen=True)
class TickNews:
    """What the world's ``Tick(k)`` says about robots that stopped talking (section 3b)."""

    halted: tuple[tuple[int, int], ...] = ()            # (robot, k_h): does not move from k_h on
    rejoined: tuple[tuple[int, int, Cell], ...] = ()    # (robot, k_r, cell): rejoined at k_r in cell


NO_NEWS = TickNews()


def virtual_packet(sender: int, tick: int, cell: Cell) -> Packet:
    """The packet a robot is known to stand behind without having sent it: cell = next = ``cell``."""
    return Packet(sender=sender, tick=tick, seq=-1, cell=cell, heading=0, next_cell=cell)


def _decode(item: Packet | bytes) -> Packet:
    return decode_packet(item) if isinstance(item, (bytes, bytearray)) else item


def _group(others: frozenset[int], tick: int, received: Iterable[Packet | bytes],
           rejected: list[tuple[int | None, str]]) -> dict[int, Packet]:
    """The newest unconflicted packet of tick <= ``tick - 1`` per sender in one delivery."""
    by: dict[tuple[int, int], Packet | None] = {}
    for item in received:
        try:
            p = _decode(item)
        except PacketError as exc:
            rejected.append((None, f"malformed: {exc}"))
            continue
        if p.sender not in others:
            rejected.append((p.sender, "unknown sender"))
        elif p.tick > tick - 1:
            rejected.append((p.sender, f"future: tick {p.tick}, now {tick}"))
        else:
            key = (p.sender, p.tick)
            if key in by and by[key] != p:
                if by[key] is not None:
                    rejected.append((p.sender, f"conflict: two packets for tick {p.tick}"))
                by[key] = None  # unheard for that tick
            elif key not in by:
                by[key] = p
    newest: dict[int, Packet] = {}
    for (s, _t), p in by.items():
        if p is not None and (s not in newest or p.tick > newest[s].tick):
            newest[s] = p
    return newest


def update_memory(cfg_others: frozenset[int], starts: Mapping[int, Cell], tick: int, memory: Memory,
                  received: Iterable[Packet | bytes], news: TickNews = NO_NEWS
                  ) -> tuple[Memory, dict[int, Packet], tuple[tuple[int | None, str], ...]]:
    """Step 1 under ``reach``: (new memory, the packets that updated it, rejections).

    Newest by tick wins; a packet for the tick already held that differs from it is a conflict
    and leaves the memory as it was; a rejoin (section 3b) replaces pi_j by the virtual packet of
    tick ``k_r - 1`` at the rejoin cell.
    """
    rejected: list[tuple[int | None, str]] = []
    mem = dict(memory)
    accepted: dict[int, Packet] = {}
    for s, p in _group(cfg_others, tick, received, rejected).items():
        old = mem.get(s) or _virtual_start(s, starts)
        if old is None or p.tick > old.tick:
            mem[s] = accepted[s] = p
        elif p.tick == old.tick and p != old and old.seq >= 0:
            rejected.append((s, f"conflict: differs from the held packet of tick {p.tick}"))
    for j, k_r, cell in news.rejoined:
        if j in cfg_others and k_r <= tick:
            old = mem.get(j)
            if old is None or old.tick <= k_r - 1:
                mem[j] = virtual_packet(j, k_r - 1, cell)
    return tuple(sorted(mem.items())), accepted, tuple(rejected)


def _virtual_start(j: int, starts: Mapping[int, Cell]) -> Packet | None:
    c = starts.get(j)
    return None if c is None else virtual_packet(j, -1, c)


@dataclass(frozen=True)
class Peer:
    """Robot i's knowledge of one other robot j at tick k."""

    robot: int
    packet: Packet | None   # pi_j (None: j's start is unknown, so j may be anywhere)
    age: int                # a_j; for a halted robot, the frozen age at k_h
    halted: bool = False

    @property
    def fresh(self) -> bool:
        """pi_j is of tick k-1, or j is halted (its reach set no longer grows)."""
        return self.packet is not None and (self.age == 0 or self.halted)


class ReachView:
    """Everything the widened barrier and Algorithm 3 need from robot i's memory at tick k."""

    def __init__(self, grid: GridMap, peers: tuple[Peer, ...]) -> None:
        self.grid = grid
        self.peers = peers
        self._t = reach_table(grid)

    @property
    def full(self) -> bool:
        """Full knowledge: every other robot's packet of tick k-1 is held (or it is halted)."""
        return all(p.fresh for p in self.peers)

    def holds(self, c: Cell, beta: bool) -> str:
        """Why a translation into ``c`` is refused ('' when allowed): the check of section 3a.

        ``occupied``: c is in the reach set of a robot known exactly (fresh or halted);
        ``blocked``: c is in the blocked set of a fresh packet (shield beta);
        ``stale``: c is only in the reach set of a robot whose news is old (waiting for news).
        """
        within, stale = self._t.within, False
        for p in self.peers:
            pk = p.packet
            if pk is None:
                stale = True
                continue
            if within(pk.cell, p.age, c) or within(pk.next_cell, p.age, c):
                if p.fresh:
                    return "occupied"
                stale = True
        if beta and c in self.fresh_blocked:
            return "blocked"
        return "stale" if stale else ""

    @cached_property
    def fresh_blocked(self) -> frozenset[Cell]:
        return frozenset(c for p in self.peers if p.packet is not None and p.age == 0 and not p.halted
                         for c in p.packet.blocked)

    @cached_property
    def union(self) -> frozenset[Cell]:
        """``u_j R_j(k)``: P u P' widened (Algorithm 3's excluded and candidate-free cells)."""
        ball, out = self._t.ball, set()
        for p in self.peers:
            if p.packet is None:
                return frozenset(self.grid.free_cells())
            out |= ball(p.packet.cell, p.age)
            out |= ball(p.packet.next_cell, p.age)
        return frozenset(out)

    @cached_property
    def last_cells(self) -> frozenset[Cell]:
        """The last known cell of every other robot (step 5 never announces one of them)."""
        return frozenset(p.packet.cell for p in self.peers if p.packet is not None)

    @cached_property
    def fresh_packets(self) -> dict[int, Packet]:
        return {p.robot: p.packet for p in self.peers if p.packet is not None and p.age == 0 and not p.halted}


class PlanKnowledge:
    """The :class:`robot_agent.barrier.Others` interface for planning under ``reach``.

    P u P' is widened to the reach sets; B and T are the last known blocked sets and paths of
    every robot (section 3a: "stale robots contribute R_j to P u P' and their last known B_j and
    T_j").  Sets are built on first use only: most ticks never need them.
    """

    def __init__(self, view: ReachView) -> None:
        self._view = view
        self.next: frozenset[Cell] = frozenset()

    @cached_property
    def current(self) -> frozenset[Cell]:
        return self._view.union

    @cached_property
    def blocked(self) -> frozenset[Cell]:
        return frozenset(c for p in self._view.peers if p.packet is not None for c in p.packet.blocked)

    @cached_property
    def paths(self) -> frozenset[Cell]:
        return frozenset(c for p in self._view.peers if p.packet is not None for c in p.packet.path)

    def unsafe(self, beta: bool) -> frozenset[Cell]:
        return self.current | self.blocked if beta else self.current


def reach_view(grid: GridMap, others: frozenset[int], tick: int, memory: Memory,
               starts: Mapping[int, Cell], news: TickNews = NO_NEWS) -> ReachView:
    """Robot i's :class:`ReachView` at tick ``tick`` from its memory and the tick's news."""
    mem = dict(memory)
    halted = dict(news.halted)
    peers = []
    for j in sorted(others):
        p = mem.get(j) or _virtual_start(j, starts)
        if p is None:
            peers.append(Peer(j, None, 0))
            continue
        if j in halted:
            peers.append(Peer(j, p, max(0, (halted[j] - 1) - p.tick), True))
        else:
            peers.append(Peer(j, p, (tick - 1) - p.tick))
    return ReachView(grid, tuple(peers))
