"""The shields and the five-step loop on hand cases (Eq. 19, 34-35, 38-39, Algorithm 3, DESIGN 3-4)."""
from __future__ import annotations

import random
from dataclasses import replace

from hypothesis import given, settings
from hypothesis import strategies as st

from robot_agent.abstraction import Input
from robot_agent.grid import GridMap
from robot_agent.packet import Packet
from robot_agent.step import ALPHA, BETA, RobotConfig, RobotState, step, strict_reads


class Always(random.Random):
    """An RNG whose every draw is 0: random triggering always fires, Algorithm 3 always accepts."""

    def random(self) -> float:
        return 0.0


class Never(random.Random):
    def random(self) -> float:
        return 0.999999


CORRIDOR = GridMap.from_rows(["......"])           # 6 x 1
ROOM = GridMap.from_rows(["......", "......", "......"])  # 6 x 3


def cfg(grid: GridMap, me: int, target, shield: str = BETA, roster=(1, 2), **kw) -> RobotConfig:
    kw.setdefault("completeness", "strict")
    return RobotConfig(me, roster, grid, target, None, shield, **kw)


def pkt(sender: int, tick: int, cell, nxt=None, blocked=(), path=(), waiting=False) -> Packet:
    return Packet(sender, tick, tick, cell, 0, nxt or cell, tuple(blocked), tuple(path), waiting, False)


def test_tick0_nobody_translates_and_next_cell_is_announced() -> None:
    c = cfg(CORRIDOR, 1, (5, 0))
    r = step(c, RobotState.initial((0, 0), 0), {}, ((0, 0), 0), Never())
    assert r.controller_input is Input.FWD and r.applied is Input.STAY
    assert r.dropout and r.reason == "incomplete" and r.overridden
    assert r.packet.next_cell == (1, 0) and r.packet.cell == (0, 0) and r.packet.tick == 0


def test_translation_passes_with_complete_inbox_and_commitment() -> None:
    c = cfg(CORRIDOR, 1, (5, 0))
    st = RobotState(tick=1, cell=(0, 0), heading=0, announced=(1, 0))
    r = step(c, st, {2: pkt(2, 0, (4, 0))}, st.state, Never())
    assert r.applied is Input.FWD and not r.overridden and r.state.cell == (1, 0)
    assert r.packet.cell == (1, 0) and r.packet.next_cell == (2, 0)


def test_missing_packet_blocks_translation_but_not_rotation() -> None:
    c = cfg(ROOM, 1, (0, 2), roster=(1, 2, 3))
    st = RobotState(tick=3, cell=(0, 0), heading=1, announced=(0, 1))
    r = step(c, st, {2: pkt(2, 2, (5, 2))}, st.state, Never())
    assert r.applied is Input.STAY and r.reason == "incomplete" and r.dropout
    st2 = RobotState(tick=3, cell=(0, 0), heading=0, announced=(0, 0))  # must rotate first
    r2 = step(c, st2, {2: pkt(2, 2, (5, 2))}, st2.state, Never())
    assert r2.applied in (Input.LEFT, Input.RIGHT) and r2.dropout


def test_commitment_holds_an_unannounced_translation() -> None:
    c = cfg(CORRIDOR, 1, (5, 0))
    st = RobotState(tick=4, cell=(0, 0), heading=0, announced=(0, 0))
    r = step(c, st, {2: pkt(2, 3, (5, 0))}, st.state, Never())
    assert r.applied is Input.STAY and r.reason == "commitment"
    assert r.packet.next_cell == (1, 0)  # announced now, may enter next tick


def test_shield_alpha_replaces_unsafe_translation_with_stay() -> None:
    """Eq. 34-35: the other robot announced the cell I want: I hold (and so does it: Sec. V-B)."""
    c = cfg(CORRIDOR, 1, (5, 0), shield=ALPHA)
    st = RobotState(tick=4, cell=(1, 0), heading=0, announced=(2, 0))
    r = step(c, st, {2: pkt(2, 3, (3, 0), nxt=(2, 0))}, st.state, Always())
    assert r.controller_input is Input.FWD and r.applied is Input.STAY and r.reason == "occupied"
    assert r.packet.next_cell == (2, 0)  # announced cells of others are not excluded: head-on wait
    assert r.packet.blocked == () and r.event == ""  # alpha never generates avoidance trajectories


def test_announcement_never_names_an_occupied_or_blocked_cell() -> None:
    c = cfg(CORRIDOR, 1, (5, 0))
    st = RobotState(tick=4, cell=(1, 0), heading=0, announced=(1, 0))
    r = step(c, st, {2: pkt(2, 3, (2, 0))}, st.state, Never())
    assert r.packet.next_cell == (1, 0)
    r = step(c, st, {2: pkt(2, 3, (4, 0), blocked=[(2, 0), (3, 0)])}, st.state, Never())
    assert r.packet.next_cell == (1, 0) and r.reason == "commitment"


def test_beta_generates_and_blocks_an_avoidance_trajectory_after_patience() -> None:
    """Sec. IV-C: held for `patience` ticks with a complete inbox -> Algorithm 3 -> block its cells."""
    c = cfg(ROOM, 1, (5, 1), patience=2)
    other = pkt(2, 0, (2, 1), nxt=(1, 1), path=[(2, 1), (1, 1), (0, 1)])
    st = RobotState(tick=1, cell=(1, 1), heading=0, announced=(2, 1))
    r1 = step(c, st, {2: other}, st.state, Always())
    assert r1.applied is Input.STAY and r1.reason == "occupied" and r1.event == ""
    other2 = pkt(2, 1, (2, 1), nxt=(1, 1), path=[(2, 1), (1, 1), (0, 1)])
    r2 = step(c, r1.state, {2: other2}, r1.state.state, Always())
    assert r2.event == "avoidance"
    traj = r2.state.trajectory
    assert traj[0][0] == (1, 1) and traj[-1][0] not in {(2, 1), (1, 1), (0, 1)}  # not on T
    assert set(r2.packet.blocked) == {s[0] for s in traj}
    assert (2, 1) not in r2.packet.blocked  # Algorithm 2 excludes P and P'
    # follow it: cells are released once left, and D resumes at the temporal destination
    st3 = r2.state
    for k in range(3, 12):
        r = step(c, st3, {2: pkt(2, k - 1, (2, 1), nxt=(2, 1))}, st3.state, Never())
        if r.state.cell != st3.cell:
            assert st3.cell not in r.packet.blocked
        st3 = r.state
        if not st3.trajectory:
            break
    assert not st3.trajectory and r.packet.blocked == ()


def test_section_vc_discard_when_a_trajectory_cell_is_blocked_by_another_robot() -> None:
    """Eq. 39, second case: a cell of my avoidance trajectory is blocked by another robot: discard, hold."""
    c = cfg(ROOM, 1, (5, 2))
    traj = (((1, 0), 0), ((2, 0), 0), ((3, 0), 0))
    st = RobotState(tick=7, cell=(1, 0), heading=0, announced=(2, 0), trajectory=traj)
    other = pkt(2, 6, (3, 1), blocked=[(3, 1), (3, 0)])  # robot 2 blocks (3, 0), on my trajectory
    r = step(c, st, {2: other}, st.state, Never())
    assert r.event == "discard" and r.applied is Input.STAY
    assert r.state.trajectory == () and r.packet.blocked == ()
    # without the conflict the same state follows its trajectory
    r_ok = step(c, st, {2: pkt(2, 6, (3, 2))}, st.state, Never())
    assert r_ok.applied is Input.FWD and r_ok.state.cell == (2, 0) and set(r_ok.packet.blocked) == {(2, 0), (3, 0)}


def test_goal_parked_robot_yields_to_a_waiting_robot_on_its_path() -> None:
    """DESIGN 4: a robot parked at its goal on another robot's only path steps aside."""
    c = cfg(ROOM, 1, (2, 1), patience=1)
    st = RobotState(tick=5, cell=(2, 1), heading=0, announced=(2, 1))
    waiting = pkt(2, 4, (1, 1), nxt=(1, 1), path=[(1, 1), (2, 1), (3, 1), (4, 1)], waiting=True)
    r = step(c, st, {2: waiting}, st.state, Always())
    assert r.event == "yield" and r.state.yielding
    assert r.state.trajectory[-1][0] not in {(1, 1), (2, 1), (3, 1), (4, 1)}
    # nobody waiting on my cell: I stay parked
    r2 = step(c, st, {2: pkt(2, 4, (0, 0), path=[(0, 0), (0, 1)])}, st.state, Always())
    assert r2.event == "" and r2.applied is Input.STAY and not r2.overridden


def test_rng_controls_random_triggering() -> None:
    c = cfg(ROOM, 1, (5, 1), patience=1)
    other = pkt(2, 0, (2, 1), nxt=(1, 1))
    st = RobotState(tick=1, cell=(1, 1), heading=0, announced=(2, 1))
    assert step(c, st, {2: other}, st.state, Never()).event == ""
    assert step(c, st, {2: other}, st.state, Always()).event == "avoidance"


# ----- the lemma of strict_reads: step() reads a strict inbox only through it -----
_CELLS = [(x, y) for x in range(3) for y in range(2)]
_SMALL = GridMap.from_rows(["...", "..."])


@st.composite
def _packet(draw, sender: int) -> Packet:
    cells = st.sampled_from(_CELLS)
    return Packet(sender, 4, draw(st.integers(0, 9)), draw(cells), draw(st.integers(0, 3)), draw(cells),
                  tuple(sorted(draw(st.sets(cells, max_size=3)))), tuple(draw(st.lists(cells, max_size=4))),
                  draw(st.booleans()), draw(st.booleans()))


def _disguised(p: Packet, sender: int, heading: int, arrived: bool, seq: int) -> Packet:
    """Packet p's content said by another sender, with the fields step() does not read changed."""
    return replace(p, sender=sender, heading=heading, arrived=arrived, seq=seq)


@settings(max_examples=300, deadline=None)
@given(p2=_packet(2), p3=_packet(3), present=st.sampled_from(["both", "2", "3", "none"]),
       cell=st.sampled_from(_CELLS), heading=st.integers(0, 3), announced=st.sampled_from([None, *_CELLS]),
       streak=st.integers(0, 3), yielding=st.booleans(), target=st.sampled_from(_CELLS),
       shield=st.sampled_from([ALPHA, BETA]), seed=st.integers(0, 3), unread=st.tuples(st.integers(0, 3),
                                                                                        st.booleans(), st.integers(0, 9)))
def test_two_strict_inboxes_with_equal_reads_give_equal_steps(p2, p3, present, cell, heading, announced, streak,
                                                              yielding, target, shield, seed, unread) -> None:
    """robot_agent.step.strict_reads: an inbox whose packets swap senders (both present) or change
    the fields step() does not read (heading, arrived, seq) has equal reads, and step() gives the
    same result but for the accepted packets, under every random draw."""
    c = cfg(_SMALL, 1, target, shield=shield, roster=(1, 2, 3), patience=1)
    state = RobotState(tick=5, cell=cell, heading=heading, announced=announced, wait_streak=streak,
                       yielding=yielding)
    one = {2: p2, 3: p3} if present == "both" else {int(present): {"2": p2, "3": p3}[present]} if present != "none" else {}
    if present == "both":   # the same contents, each said by the other robot
        two = {2: _disguised(p3, 2, *unread), 3: _disguised(p2, 3, *unread)}
    else:
        two = {s: _disguised(p, s, *unread) for s, p in one.items()}
    assert strict_reads(c, state, one) == strict_reads(c, state, two)
    for rng in (Always(), Never(), random.Random(seed)):
        state_rng = rng.getstate() if type(rng) is random.Random else None
        a = step(c, state, one, (cell, heading), rng)
        if state_rng is not None:
            rng.setstate(state_rng)
        b = step(c, state, two, (cell, heading), rng)
        assert replace(a, inbox={}, rejected=()) == replace(b, inbox={}, rejected=())


def test_strict_reads_tell_inboxes_apart_where_step_differs() -> None:
    """The reads are not constant: an inbox that names another robot's cell, or leaves one out,
    has other reads (and here another step)."""
    c = cfg(_SMALL, 1, (2, 0), roster=(1, 2, 3))
    state = RobotState(tick=5, cell=(0, 0), heading=0, announced=(1, 0))
    free = {2: pkt(2, 4, (2, 1)), 3: pkt(3, 4, (0, 1))}
    held = {2: pkt(2, 4, (1, 0)), 3: pkt(3, 4, (0, 1))}
    assert strict_reads(c, state, free) != strict_reads(c, state, held) != strict_reads(c, state, {2: free[2]})
    assert step(c, state, free, state.state, Never()).applied is not step(c, state, held, state.state, Never()).applied
