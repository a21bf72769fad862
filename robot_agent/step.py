"""The five-step loop of Section IV as one pure function (DESIGN.md section 3).

``step(cfg, state, inbox, sensed, rng, news)`` runs one tick k of one robot:

1. receive: ``inbox`` holds the packets the others sent at step 5 of tick k-1.  Under the
   ``strict`` completeness rule (the paper's) it is the assembled inbox, and a translation needs
   a packet from every other robot.  Under ``reach`` (the default, docs/semantics.md section 3a)
   it is whatever was delivered this tick, of any tick <= k-1, late ones included: the packets
   update the robot's per-peer memory (:mod:`robot_agent.memory`), the world's ``news`` names
   halted and rejoined robots (section 3b), and the barrier's ``P u P'`` is widened to the
   reach sets ``R_j(k)``;
2. choose the input: the controller's D(x^) (Eq. 28), or the avoidance trajectory, filtered by the
   shield (Eq. 19): a translation passes only with a complete inbox, into the cell announced at
   tick k-1 (commitment), and when it is in U^B (Eq. 14) for B^alpha (Eq. 32) or B^beta (Eq. 36);
   otherwise shield alpha applies ``E`` (Eq. 34-35) and shield beta ``E`` or its avoidance
   trajectory (Eq. 38-39, Algorithm 3);
3. the returned ``applied`` input is what the motors execute;
4. the returned state is the successor the robot reaches when the motion succeeds;
5. the returned packet is what it broadcasts, announcing the next cell it will enter if nothing
   changes (never a cell occupied or blocked by another robot).

``sensed`` is the state the robot senses at the start of tick k.  It resolves the nondeterminism
of the previous translation (Eq. 24: moved or stayed); the core trusts it.  Nothing here reads a
clock, a socket or global randomness: the tick's ``rng`` is passed in (see :mod:`robot_agent.rng`).
"""
from __future__ import annotations

import random
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, replace
from functools import lru_cache

from robot_agent.abstraction import Input, State, intended
from robot_agent.avoidance import avoidance_trajectory, trajectory_cells, trajectory_input
from robot_agent.barrier import Others, safe_inputs
from robot_agent.controller import DijkstraController
from robot_agent.grid import Cell, GridMap
from robot_agent.memory import (
    COMPLETENESS,
    NO_NEWS,
    REACH,
    STRICT,
    PlanKnowledge,
    ReachView,
    TickNews,
    reach_view,
    update_memory,
)
from robot_agent.packet import Packet, assemble_inbox

ALPHA = "alpha"
BETA = "beta"


@lru_cache(maxsize=4096)
def controller_for(grid: GridMap, target: Cell, target_heading: int | None) -> DijkstraController:
    """The D table of one target, shared by every robot and run with that map and target."""
    return DijkstraController(grid, target, target_heading)


@dataclass(frozen=True)
class RobotConfig:
    """What one robot knows before it starts: itself, the fleet, the map, its goal, the shield."""

    robot_id: int
    roster: tuple[int, ...]
    grid: GridMap
    target: Cell
    target_heading: int | None = None
    shield: str = BETA
    r_d: float = 0.0704
    e: float = 0.02
    patience: int = 3          # held ticks (complete inbox) before a possible deadlock
    trigger_prob: float = 0.5  # random triggering of Algorithm 3 (Sec. IV-C)
    accept_prob: float = 0.1   # Algorithm 3's rand() % 10 == 0
    yield_hold: int = 30       # max ticks a yielding goal-parked robot waits aside
    completeness: str = REACH  # 'reach' (docs/semantics.md 3a) or 'strict' (the paper's, section 3)
    starts: tuple[tuple[int, Cell], ...] = ()  # every robot's start cell (the virtual packets)

    def __post_init__(self) -> None:
        if not self.r_d > 0 or self.e < 0:
            raise ValueError(f"robot radius must be > 0 and position error >= 0 (r_d={self.r_d}, e={self.e})")
        if self.shield not in (ALPHA, BETA):
            raise ValueError(f"shield must be {ALPHA!r} or {BETA!r}, got {self.shield!r}")
        if self.completeness not in COMPLETENESS:
            raise ValueError(f"completeness must be 'reach' or 'strict', got {self.completeness!r}")

    @property
    def start_cells(self) -> dict[int, Cell]:
        return dict(self.starts)

    @property
    def controller(self) -> DijkstraController:
        return controller_for(self.grid, self.target, self.target_heading)

    @property
    def others(self) -> frozenset[int]:
        return frozenset(self.roster) - {self.robot_id}


@dataclass(frozen=True)
class RobotState:
    """The controller-and-shield state carried from tick to tick (step 4)."""

    tick: int
    cell: Cell
    heading: int
    announced: Cell | None = None            # the next cell announced at tick - 1
    trajectory: tuple[State, ...] = ()       # remaining avoidance trajectory, from the current state
    wait_streak: int = 0                     # consecutive held ticks with a complete inbox
    yielding: bool = False                   # a goal-parked robot stepping aside (DESIGN.md 4)
    aside_ticks: int = 0
    seq: int = 0
    memory: tuple[tuple[int, Packet], ...] = ()  # reach: the newest packet of every other robot

    @property
    def state(self) -> State:
        return (self.cell, self.heading)

    @property
    def blocked(self) -> frozenset[Cell]:
        """B^i: the cells of the remaining avoidance trajectory (released once left)."""
        return trajectory_cells(self.trajectory)

    @staticmethod
    def initial(cell: Cell, heading: int) -> "RobotState":
        return RobotState(tick=0, cell=cell, heading=heading)


@dataclass(frozen=True)
class StepResult:
    """The outputs of one tick: the input to drive, the packet to send, the next state."""

    controller_input: Input
    applied: Input
    overridden: bool
    dropout: bool
    reason: str                       # why a wanted translation was held ('' if none)
    event: str                        # 'avoidance', 'yield', 'discard', 'replan' or ''
    packet: Packet
    state: RobotState
    trajectory: tuple[State, ...] = field(default=())
    inbox: Mapping[int, Packet] = field(default_factory=dict)   # the packets accepted this tick
    rejected: tuple[tuple[int | None, str], ...] = ()         # (sender, reason) of the others
    full_knowledge: bool = True       # every other robot's packet of tick k-1 was held

    @property
    def stale(self) -> bool:
        """Held only by stale reach sets: waiting for news, not deadlocked."""
        return self.reason == "stale"


def knowledge(inbox: Mapping[int, Packet]) -> Others:
    """P^, P^', B^ and T^ from the received packets."""
    ps = inbox.values()
    return Others(current=frozenset(p.cell for p in ps), next=frozenset(p.next_cell for p in ps),
                  blocked=frozenset(c for p in ps for c in p.blocked),
                  paths=frozenset(c for p in ps for c in p.path))


def _resync(traj: tuple[State, ...], me: State) -> tuple[State, ...]:
    """Drop the trajectory states already passed; () when the robot is no longer on it."""
    for i, s in enumerate(traj):
        if s == me:
            return traj[i:]
    return ()


def _aside_needed(cfg: RobotConfig, info: Others | PlanKnowledge, paths_known: bool) -> bool:
    """Whether a yielding goal-parked robot still waits aside (docs/semantics.md 4): its goal is on
    another robot's path T_j, or some T_j is unknown.  ``paths_known``: reach keeps every robot's
    last known path; strict knows only this tick's packets, and a lost one is no word that the
    way is clear.  (``fleet check`` found the yielder that took one lost packet for a clear way:
    back towards its goal from a dead end, it and the robot it had made way for announced the
    one cell between them for ever; docs/assurance.md, "Liveness findings".)"""
    return cfg.target in info.paths or not paths_known


def _wanted(cfg: RobotConfig, st: RobotState, me: State, info: Others, paths_known: bool = True) -> Input:
    """The input the robot wants before the translation check: trajectory, aside-hold or D."""
    if st.trajectory:
        return trajectory_input(st.trajectory)
    if st.yielding and _aside_needed(cfg, info, paths_known) and st.aside_ticks < cfg.yield_hold:
        return Input.STAY
    return cfg.controller.input(me)


@dataclass
class _Know:
    """What one tick knows of the others, under either completeness rule.

    ``info`` (P, P', B, T) drives planning: the announcement, Algorithm 3, yields and Eq. 39's
    discard.  ``view`` is the reach view (``None`` under ``strict``), which decides translations.
    """

    info: Others | PlanKnowledge
    complete: bool                       # strict: a packet from every other robot for k-1
    view: ReachView | None = None
    waiting_cells: frozenset[Cell] = frozenset()   # on the path of a robot whose fresh packet says it waits

    def informed(self, reason: str) -> bool:
        """Whether a hold may count towards a possible deadlock (strict: complete inbox;
        reach: not held only by stale reach sets)."""
        return self.complete if self.view is None else reason != "stale"

    @property
    def paths_known(self) -> bool:
        """Every other robot's path T_j is known: reach's memory, or a complete strict inbox."""
        return self.view is not None or self.complete

    def announceable(self, c: Cell) -> bool:
        """Step 5 never announces another robot's (last known) cell or a blocked cell."""
        cur = self.info.current if self.view is None else self.view.last_cells
        return c not in cur and c not in self.info.blocked


def _check(cfg: RobotConfig, st: RobotState, me: State, u: Input, know: _Know) -> str:
    """Why translation ``u`` may not be applied this tick ('' when it may).

    Strict: a complete inbox, commitment, and ``u`` in U^B (Eq. 14).  Reach (section 3a):
    commitment, and the entered cell outside every reach set ``R_j(k)`` (and, for beta, outside
    the blocked sets of fresh packets); the robot's own cell is not checked, as no reach set's
    cell can be entered by staying.
    """
    if not u.is_translation:
        return ""
    if know.view is None and not know.complete:
        return "incomplete"
    target = intended(me, u)[0]
    if target != st.announced:
        return "commitment"
    if know.view is not None:
        return know.view.holds(target, cfg.shield == BETA) if cfg.grid.is_free(target) else "occupied"
    info = know.info
    if u not in safe_inputs(cfg.grid, me, info, cfg.r_d, cfg.e, cfg.shield == BETA):
        return "blocked" if target in info.blocked else "occupied"
    return ""


def _announce(cfg: RobotConfig, st: RobotState, know: _Know) -> Cell:
    """Step 5's next cell: where the robot goes next if nothing changes (docs/semantics.md 3)."""
    u = _wanted(cfg, st, st.state, know.info, know.paths_known)
    if u.is_translation:
        t = intended(st.state, u)[0]
        if cfg.grid.is_free(t) and know.announceable(t):
            return t
    return st.cell


def _plan_path(cfg: RobotConfig, st: RobotState) -> tuple[Cell, ...]:
    """T^i: the cells the robot plans to pass, avoidance trajectory first, then D's path."""
    ctl = cfg.controller
    if not st.trajectory:
        return ctl.path_cells(st.state)
    cells = [s[0] for s in st.trajectory]
    tail = ctl.path_cells(st.trajectory[-1])
    out = [c for i, c in enumerate(cells) if i == 0 or c != cells[i - 1]]
    out.extend(tail[1:] if tail and tail[0] == out[-1] else tail)
    return tuple(out)


def _deadlock_suspect(cfg: RobotConfig, st: RobotState, me: State, wanted: Input, reason: str,
                      know: _Know) -> bool:
    """A held translation with informed knowledge, or a goal-parked robot on a waiting robot's path."""
    if not know.informed(reason):
        return False
    if reason:
        return True
    return (wanted is Input.STAY and not st.trajectory and cfg.controller.at_goal(me)
            and me[0] in know.waiting_cells)


def _try_avoid(cfg: RobotConfig, st: RobotState, me: State, info: Others | PlanKnowledge,
               rng: random.Random) -> tuple[State, ...]:
    """Random triggering, then Algorithm 3; () when not triggered or no trajectory was found."""
    if rng.random() >= cfg.trigger_prob:
        return ()
    traj = avoidance_trajectory(cfg.grid, me, info, rng, cfg.accept_prob)
    if traj and trajectory_cells(traj) & info.blocked:
        return ()  # cannot block a cell another robot already blocks
    return traj


def _resync_state(cfg: RobotConfig, state: RobotState, me: State, info: Others | PlanKnowledge,
                  paths_known: bool = True) -> tuple[RobotState, str]:
    """Step 1's bookkeeping: adopt the sensed state, release passed trajectory cells, Eq. 39's discard.

    A sensed state other than the predicted one means the motion did not happen and the packet of
    tick k-1 was withheld, so nothing was announced: commitment forbids any translation now.
    """
    announced = state.announced if me == state.state else None
    st = replace(state, cell=me[0], heading=me[1], announced=announced,
                 trajectory=_resync(state.trajectory, me))
    event = ""
    if len(st.trajectory) == 1:
        st = replace(st, trajectory=())  # temporal destination reached: resume D
    if st.trajectory and st.blocked & info.blocked:
        st, event = replace(st, trajectory=()), "discard"  # Eq. 39, second case: hold
    if st.yielding and not st.trajectory:
        st = replace(st, aside_ticks=st.aside_ticks + 1)
        if not _aside_needed(cfg, info, paths_known) or st.aside_ticks >= cfg.yield_hold:
            st = replace(st, yielding=False, aside_ticks=0)
    return st, event


def _wait_streak(cfg: RobotConfig, st: RobotState, suspect: bool, informed: bool, event: str) -> int:
    """Consecutive held ticks with informed knowledge (uninformed ticks neither count nor reset)."""
    if event == "discard":
        return cfg.patience - 1  # Sec. IV-C: another trajectory is generated at the next time step
    if suspect:
        return min(st.wait_streak + 1, cfg.patience)
    return st.wait_streak if not informed else 0


def _deadlock_avoidance(cfg: RobotConfig, st: RobotState, me: State, info: Others | PlanKnowledge,
                        wanted: Input, reason: str, rng: random.Random) -> tuple[RobotState, str, Input]:
    """Shield beta on a possible deadlock (informed knowledge, ``patience`` held ticks).

    Stuck on its own trajectory: drop it and replan at the next tick.  Otherwise random
    triggering and Algorithm 3; a goal-parked robot's trajectory is a yield (docs/semantics.md 4).
    """
    if st.trajectory:
        return replace(st, trajectory=(), wait_streak=cfg.patience - 1), "replan", Input.STAY
    traj = _try_avoid(cfg, st, me, info, rng)
    if not traj:
        return st, "", wanted
    parked = not reason
    st = replace(st, trajectory=traj, wait_streak=0, yielding=st.yielding or parked, aside_ticks=0)
    return st, "yield" if parked else "avoidance", trajectory_input(traj)


def _advance(cfg: RobotConfig, st: RobotState, me: State, applied: Input, know: _Know) -> RobotState:
    """Step 4: the successor state if the motion succeeds, trajectory cells released once left."""
    nxt = intended(me, applied)
    traj = st.trajectory
    if len(traj) > 1 and traj[1] == nxt:
        traj = traj[1:]
    if len(traj) == 1:
        traj = ()
    new = replace(st, tick=st.tick + 1, cell=nxt[0], heading=nxt[1], trajectory=traj, seq=st.seq + 1)
    return replace(new, announced=_announce(cfg, new, know))


def _rejoin_announcement(cfg: RobotConfig, new: RobotState, news: TickNews) -> RobotState:
    """Step 5 in the rejoin tick k_r (docs/semantics.md 3b): a rejoined robot announces its own cell.

    Why: a controller that this tick's ``news`` names as rejoined starts with an empty memory, so
    it hardly knows where the others are (before a packet of j arrives, pi_j is the virtual packet
    at j's start cell, and :meth:`_Know.announceable` tests only the cells it holds); a planned
    next cell would be announced blind.  Announcing the cell it stands in (cell = next) commits it
    to no translation at k_r + 1; it plans once fresh packets are in.  Safety does not rest on
    this: under ``reach`` every other robot holds the rejoin's virtual packet of tick k_r - 1 at
    this cell, whose reach set at k_r + 1 already covers every neighbour; under ``strict`` no one
    translates without this robot's packet of k_r; and its own translation at k_r + 1 still passes
    the shield's check (docs/assurance.md, "Mutants": why ``fleet check`` has no mutant of it).
    Every other robot's state is returned unchanged.
    """
    if any(j == cfg.robot_id for j, _, _ in news.rejoined):
        return replace(new, announced=new.cell)
    return new


Received = Mapping[int, Packet] | Iterable[Packet | bytes]


def _waiting_cells(fresh: Mapping[int, Packet]) -> frozenset[Cell]:
    """The cells on the path of every robot whose packet of tick k-1 says it waits: a goal-parked
    robot on one of them may be in its way (``_deadlock_suspect``)."""
    return frozenset(c for p in fresh.values() if p.waiting for c in p.path)


def receive(cfg: RobotConfig, state: RobotState, received: Received, news: TickNews = NO_NEWS
            ) -> tuple[RobotState, _Know, dict[int, Packet], tuple[tuple[int | None, str], ...]]:
    """Step 1: (state with the updated memory, the tick's knowledge, accepted packets, rejections).

    Strict: a mapping is an inbox assembled already; anything else is assembled by
    :func:`robot_agent.packet.assemble_inbox`.  Reach: every packet updates the memory.
    """
    if cfg.completeness == STRICT:
        if isinstance(received, Mapping):
            inbox, rejected = dict(received), ()
        else:
            ib = assemble_inbox(cfg.robot_id, state.tick, cfg.roster, received)
            inbox, rejected = ib.packets, ib.rejected
        info = knowledge({j: p for j, p in inbox.items() if j in cfg.others})
        return state, _Know(info, cfg.others <= inbox.keys(), None, _waiting_cells(inbox)), inbox, rejected
    items = received.values() if isinstance(received, Mapping) else received
    starts = cfg.start_cells
    memory, accepted, rejected = update_memory(cfg.others, starts, state.tick, state.memory, items, news)
    view = reach_view(cfg.grid, cfg.others, state.tick, memory, starts, news)
    know = _Know(PlanKnowledge(view), view.full, view, _waiting_cells(view.fresh_packets))
    return replace(state, memory=memory), know, accepted, rejected


def strict_reads(cfg: RobotConfig, state: RobotState, received: Received) -> tuple[Others, bool, frozenset[Cell]]:
    """What :func:`step` reads of its inbox under ``strict``: (P, P', B, T), whether it is
    complete, and the cells on waiting robots' paths.

    *Lemma.*  step() reads its inbox only through :func:`receive`, and under ``strict`` receive
    leaves the state alone and returns the tick's ``_Know`` built from these three (its ``view``
    is None); the accepted packets and rejections go into the result's ``inbox`` and
    ``rejected`` unread.  So two inboxes with equal reads give results equal but for those two
    fields (tested), and ``fleet check --knowledge-sets`` computes step() once per reads, not
    once per inbox (fleet.assurance.knowledge.KnowledgeSets._compute)."""
    if cfg.completeness != STRICT:
        raise ValueError("strict_reads: the robot runs the reach rule, whose reads are its memory")
    _st, know, _accepted, _rejected = receive(cfg, state, received)
    return know.info, know.complete, know.waiting_cells


def step(cfg: RobotConfig, state: RobotState, inbox: Received, sensed: State,
         rng: random.Random, news: TickNews = NO_NEWS) -> StepResult:
    """One tick of the five-step loop; see the module docstring."""
    me = sensed
    state, know, accepted, rejected = receive(cfg, state, inbox, news)
    info = know.info
    st, event = _resync_state(cfg, state, me, info, know.paths_known)
    wanted = Input.STAY if event == "discard" else _wanted(cfg, st, me, info, know.paths_known)
    reason = _check(cfg, st, me, wanted, know)
    suspect = _deadlock_suspect(cfg, st, me, wanted, reason, know)
    informed = know.informed(reason)
    st = replace(st, wait_streak=_wait_streak(cfg, st, suspect, informed, event))
    if cfg.shield == BETA and informed and not event and st.wait_streak >= cfg.patience:
        st, event, wanted = _deadlock_avoidance(cfg, st, me, info, wanted, reason, rng)
        reason = _check(cfg, st, me, wanted, know)
    applied = Input.STAY if reason else wanted
    new = _rejoin_announcement(cfg, _advance(cfg, st, me, applied, know), news)
    waiting = (bool(reason) and wanted.is_translation) or (bool(new.trajectory) and not new.yielding)
    packet = Packet(sender=cfg.robot_id, tick=state.tick, seq=new.seq, cell=new.cell,
                    heading=new.heading, next_cell=new.announced, blocked=tuple(sorted(new.blocked)),
                    path=_plan_path(cfg, new), waiting=waiting, arrived=cfg.controller.at_goal(new.state))
    u_ctl = cfg.controller.input(me)
    return StepResult(controller_input=u_ctl, applied=applied, overridden=applied != u_ctl,
                      dropout=not know.complete, reason=reason, event=event, packet=packet, state=new,
                      trajectory=st.trajectory, inbox=accepted, rejected=rejected,
                      full_knowledge=know.complete)
