"""``fleet verify`` detects each docs/semantics.md section 3 invariant on a hand-made tiny recording.

Convention (docs/recording.md): a finding about a move is reported at the tick *during* which the
move happened (from the start of tick k to the start of tick k+1); pose findings at the tick of the
``world/poses`` message.
"""
from __future__ import annotations

from recordings.model import load
from recordings.verify import verify


def _first(path):
    report = verify(load(path))
    assert not report.ok
    return report.first, report


def test_the_valid_tiny_run_passes(tmp_path, tiny, fleet):
    r = fleet("verify", tiny.write(tmp_path / "ok.mcap"))
    assert r.rc == 0, r.out
    assert "OK" in r.out
    assert "2 translations" in r.out


def test_two_robots_in_one_cell(tmp_path, tiny, fleet):
    t = tiny
    t.cells[2] = {1: (1, 1), 2: (3, 1), 3: (4, 2)}  # MR2 drives west too, both announced (2,1)
    t.cells[3] = {1: (2, 1), 2: (2, 1), 3: (4, 2)}
    path = t.write(tmp_path / "cell.mcap")
    first, _ = _first(path)
    assert (first.tick, first.kind, first.robots, first.cells) == (2, "two robots in one cell", (1, 2), ((2, 1),))
    r = fleet("verify", path)
    assert r.rc == 3
    assert "tick 2: two robots in one cell: MR1, MR2 at (2, 1)" in r.out


def test_swap(tmp_path, tiny):
    t = tiny
    t.cells[2] = {1: (1, 1), 2: (2, 1), 3: (4, 2)}
    t.cells[3] = {1: (2, 1), 2: (1, 1), 3: (4, 2)}
    t.cells[1] = {1: (0, 1), 2: (3, 1), 3: (4, 2)}
    t.cells[0] = {1: (0, 1), 2: (3, 1), 3: (4, 2)}
    first, report = _first(t.write(tmp_path / "swap.mcap"))
    assert (first.tick, first.kind, first.robots) == (2, "swap", (1, 2))
    assert set(first.cells) == {(1, 1), (2, 1)}
    # MR1 enters MR2's cell: also inside MR2's rebuilt reach set (its cell and announced next cell)
    assert {f.kind for f in report.findings} == {"swap", "entered a cell in another robot's reach set"}


def test_translation_with_an_incomplete_inbox(tmp_path, tiny):
    t = tiny
    t.missing[(1, 1)] = {3}
    first, report = _first(t.write(tmp_path / "inbox.mcap"))
    assert (first.tick, first.kind, first.robots, first.cells) == (
        1, "translation with an incomplete inbox", (1,), ((1, 1),))
    assert "MR3" in first.detail
    assert {f.kind for f in report.findings} == {"translation with an incomplete inbox"}


def test_entered_a_cell_it_had_not_announced(tmp_path, tiny):
    t = tiny
    t.announce[(0, 1)] = (0, 1)  # MR1 announced staying at tick 0, then moved during tick 1
    first, report = _first(t.write(tmp_path / "announce.mcap"))
    assert (first.tick, first.kind, first.robots, first.cells) == (
        1, "entered a cell it had not announced", (1,), ((1, 1),))
    assert {f.kind for f in report.findings} == {"entered a cell it had not announced"}


def test_moving_at_tick_zero_is_unannounced_and_incomplete(tmp_path, tiny):
    t = tiny
    t.cells[1] = {1: (1, 1), 2: (4, 1), 3: (4, 2)}  # MR1 moves during tick 0
    t.cells[2] = {1: (1, 1), 2: (4, 1), 3: (4, 2)}
    first, report = _first(t.write(tmp_path / "tick0.mcap"))
    kinds = {f.kind for f in report.findings if f.tick == 0}
    assert first.tick == 0
    assert kinds == {"translation with an incomplete inbox", "entered a cell it had not announced"}


def test_entered_a_cell_blocked_by_another_robot(tmp_path, tiny):
    t = tiny
    t.blocked[(0, 3)] = ((1, 1), (4, 2))  # MR3's packet of tick 0 blocks (1,1)
    first, report = _first(t.write(tmp_path / "blocked.mcap"))
    assert (first.tick, first.kind, first.robots, first.cells) == (
        1, "entered a cell blocked by another robot", (1, 3), ((1, 1),))
    assert {f.kind for f in report.findings} == {"entered a cell blocked by another robot"}


def test_blocked_cells_of_an_older_packet_are_not_in_force(tmp_path, tiny):
    t = tiny
    t.blocked[(1, 3)] = ((1, 1),)  # sent at tick 1: in force during tick 2, when MR1 leaves (1,1)
    assert verify(load(t.write(tmp_path / "old.mcap"))).ok


def test_centre_distance_below_two_radii(tmp_path, tiny, fleet):
    t = tiny
    t.cells = [{1: (1, 1), 2: (2, 1), 3: (4, 2)}] * 3
    t.pose[(1, 1)] = (-0.16, 0.0, 0.0)   # cell (1,1) centre is (-0.2, 0.0)
    t.pose[(1, 2)] = (-0.04, 0.0, 0.0)   # cell (2,1) centre is (0.0, 0.0): 0.12 m apart
    path = t.write(tmp_path / "dist.mcap")
    first, report = _first(path)
    assert (first.tick, first.kind, first.robots, first.cells) == (
        1, "centre distance below 2 r_d", (1, 2), ((1, 1), (2, 1)))
    assert {f.kind for f in report.findings} == {"centre distance below 2 r_d"}
    assert abs(report.min_distance - 0.12) < 1e-9
    assert fleet("verify", path).rc == 3


def test_pose_outside_relation_r(tmp_path, tiny):
    t = tiny
    t.pose[(2, 3)] = (0.4, 0.2, 0.05)  # MR3's cell (4,2): position fine, heading 0.05 rad off
    first, report = _first(t.write(tmp_path / "r.mcap"))
    assert (first.tick, first.kind, first.robots, first.cells) == (2, "pose outside relation R", (3,), ((4, 2),))
    t.pose[(2, 3)] = (0.4 + 0.11, 0.2, 0.0)  # 0.11 m > g/2 off the centre
    first, _ = _first(t.write(tmp_path / "r2.mcap"))
    assert (first.tick, first.kind) == (2, "pose outside relation R")
