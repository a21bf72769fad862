"""The five-step loop of Section IV as one pure function (DESIGN.md section 3).

``step(cfg, state, inbox, sensed, rng)`` runs one tick k of one robot:

1. receive: ``inbox`` holds the packets the others sent at step 5 of tick k-1;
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
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from functools import lru_cache

from robot_agent.abstraction import Input, State, intended
from robot_agent.avoidance import avoidance_trajectory, trajectory_cells, trajectory_input
from robot_agent.barrier import Others, safe_inputs
from robot_agent.controller import DijkstraController
from robot_agent.grid import Cell, GridMap
from robot_agent.packet import Packet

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

    def __post_init__(self) -> None:
        if not self.r_d > 0 or self.e < 0:
            raise ValueError(f"robot radius must be > 0 and position error >= 0 (r_d={self.r_d}, e={self.e})")
        if self.shield not in (ALPHA, BETA):
            raise ValueError(f"shield must be {ALPHA!r} or {BETA!r}, got {self.shield!r}")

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


def _wanted(cfg: RobotConfig, st: RobotState, me: State, info: Others) -> Input:
    """The input the robot wants before the translation check: trajectory, aside-hold or D."""
    if st.trajectory:
        return trajectory_input(st.trajectory)
    if st.yielding and cfg.target in info.paths and st.aside_ticks < cfg.yield_hold:
        return Input.STAY
    return cfg.controller.input(me)


def _check(cfg: RobotConfig, st: RobotState, me: State, u: Input, info: Others,
           complete: bool) -> str:
    """Why translation ``u`` may not be applied this tick ('' when it may)."""
    if not u.is_translation:
        return ""
    if not complete:
        return "incomplete"
    target = intended(me, u)[0]
    if target != st.announced:
        return "commitment"
    if u not in safe_inputs(cfg.grid, me, info, cfg.r_d, cfg.e, cfg.shield == BETA):
        return "blocked" if target in info.blocked else "occupied"
    return ""


def _announce(cfg: RobotConfig, st: RobotState, info: Others) -> Cell:
    """Step 5's next cell: where the robot goes next if nothing changes (DESIGN.md section 3)."""
    u = _wanted(cfg, st, st.state, info)
    if u.is_translation:
        t = intended(st.state, u)[0]
        if cfg.grid.is_free(t) and t not in info.current and t not in info.blocked:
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
                      inbox: Mapping[int, Packet], complete: bool) -> bool:
    """A held translation with a complete inbox, or a goal-parked robot on a waiting robot's path."""
    if not complete:
        return False
    if reason:
        return True
    return (wanted is Input.STAY and not st.trajectory and cfg.controller.at_goal(me)
            and any(p.waiting and me[0] in p.path for p in inbox.values()))


def _try_avoid(cfg: RobotConfig, st: RobotState, me: State, info: Others,
               rng: random.Random) -> tuple[State, ...]:
    """Random triggering, then Algorithm 3; () when not triggered or no trajectory was found."""
    if rng.random() >= cfg.trigger_prob:
        return ()
    traj = avoidance_trajectory(cfg.grid, me, info, rng, cfg.accept_prob)
    if traj and trajectory_cells(traj) & info.blocked:
        return ()  # cannot block a cell another robot already blocks
    return traj


def _resync_state(cfg: RobotConfig, state: RobotState, me: State, info: Others) -> tuple[RobotState, str]:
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
        if cfg.target not in info.paths or st.aside_ticks >= cfg.yield_hold:
            st = replace(st, yielding=False, aside_ticks=0)
    return st, event


def _wait_streak(cfg: RobotConfig, st: RobotState, suspect: bool, complete: bool, event: str) -> int:
    """Consecutive held ticks with a complete inbox (ticks with a dropout neither count nor reset)."""
    if event == "discard":
        return cfg.patience - 1  # Sec. IV-C: another trajectory is generated at the next time step
    if suspect:
        return min(st.wait_streak + 1, cfg.patience)
    return st.wait_streak if not complete else 0


def _deadlock_avoidance(cfg: RobotConfig, st: RobotState, me: State, info: Others, wanted: Input,
                        reason: str, rng: random.Random) -> tuple[RobotState, str, Input]:
    """Shield beta on a possible deadlock (complete inbox, ``patience`` held ticks).

    Stuck on its own trajectory: drop it and replan at the next tick.  Otherwise random
    triggering and Algorithm 3; a goal-parked robot's trajectory is a yield (DESIGN.md 4).
    """
    if st.trajectory:
        return replace(st, trajectory=(), wait_streak=cfg.patience - 1), "replan", Input.STAY
    traj = _try_avoid(cfg, st, me, info, rng)
    if not traj:
        return st, "", wanted
    parked = not reason
    st = replace(st, trajectory=traj, wait_streak=0, yielding=st.yielding or parked, aside_ticks=0)
    return st, "yield" if parked else "avoidance", trajectory_input(traj)


def _advance(cfg: RobotConfig, st: RobotState, me: State, applied: Input, info: Others) -> RobotState:
    """Step 4: the successor state if the motion succeeds, trajectory cells released once left."""
    nxt = intended(me, applied)
    traj = st.trajectory
    if len(traj) > 1 and traj[1] == nxt:
        traj = traj[1:]
    if len(traj) == 1:
        traj = ()
    new = replace(st, tick=st.tick + 1, cell=nxt[0], heading=nxt[1], trajectory=traj, seq=st.seq + 1)
    return replace(new, announced=_announce(cfg, new, info))


def step(cfg: RobotConfig, state: RobotState, inbox: Mapping[int, Packet], sensed: State,
         rng: random.Random) -> StepResult:
    """One tick of the five-step loop; see the module docstring."""
    me = sensed
    complete = cfg.others <= inbox.keys()
    info = knowledge({j: p for j, p in inbox.items() if j in cfg.others})
    st, event = _resync_state(cfg, state, me, info)
    wanted = Input.STAY if event == "discard" else _wanted(cfg, st, me, info)
    reason = _check(cfg, st, me, wanted, info, complete)
    suspect = _deadlock_suspect(cfg, st, me, wanted, reason, inbox, complete)
    st = replace(st, wait_streak=_wait_streak(cfg, st, suspect, complete, event))
    if cfg.shield == BETA and complete and not event and st.wait_streak >= cfg.patience:
        st, event, wanted = _deadlock_avoidance(cfg, st, me, info, wanted, reason, rng)
        reason = _check(cfg, st, me, wanted, info, complete)
    applied = Input.STAY if reason else wanted
    new = _advance(cfg, st, me, applied, info)
    waiting = (bool(reason) and wanted.is_translation) or (bool(new.trajectory) and not new.yielding)
    packet = Packet(sender=cfg.robot_id, tick=state.tick, seq=new.seq, cell=new.cell,
                    heading=new.heading, next_cell=new.announced, blocked=tuple(sorted(new.blocked)),
                    path=_plan_path(cfg, new), waiting=waiting, arrived=cfg.controller.at_goal(new.state))
    u_ctl = cfg.controller.input(me)
    return StepResult(controller_input=u_ctl, applied=applied, overridden=applied != u_ctl,
                      dropout=not complete, reason=reason, event=event, packet=packet, state=new,
                      trajectory=st.trajectory)
