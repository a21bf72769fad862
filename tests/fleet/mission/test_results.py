"""A run's rules, written once: the exit status, the p99, the end verdict."""
from __future__ import annotations

from fleet.mission.results import SimResult, end_verdict


def test_one_exit_status_and_one_percentile_for_every_report() -> None:
    from fleet.mission.results import exit_status, percentile
    assert [exit_status({"collisions": c, "all_arrived": a}) for c, a in ((0, True), (0, False), (2, True))] == [0, 1, 3]
    xs = list(range(1, 101))
    assert (percentile(xs, 0.99), percentile(xs, 0.5), percentile([7.0], 0.99), percentile([], 0.99)) == (99, 50, 7, None)


def test_the_end_verdict_separates_a_deadlock_from_a_stall() -> None:
    roster = (1, 2)
    for reasons, want in (({1: "occupied", 2: "stale"}, "deadlock"), ({1: "stale", 2: "incomplete"}, "stalled")):
        res = SimResult("s", 2, "beta", 0.0, 0, arrived=[False, False])
        end_verdict(res, {1: 10, 2: 12}, reasons, roster)
        assert (res.deadlock, res.stalled) == (want == "deadlock", want == "stalled")
    moving = SimResult("s", 2, "beta", 0.0, 0, arrived=[False, False])
    end_verdict(moving, {1: 10, 2: 3}, {1: "stale", 2: "stale"}, roster)  # robot 2 moved lately
    assert not moving.deadlock and not moving.stalled
