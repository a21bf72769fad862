"""Stopping a search: the progress callback asks, the search ends incomplete and says so, and
``fleet check`` turns SIGINT/SIGTERM into that request and still prints what it reached."""
from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import sys

import pytest

from fleet.assurance import knowledge
from fleet.assurance.check import CheckOptions, check, suite_scenario
from fleet.assurance.pairwise import check_pairwise

# searches that run for minutes: the callback (every half second) is called at least once
LONG = suite_scenario("3x3-centre", 3)
BETA_REACH = CheckOptions(shield="beta", completeness="reach")


class Asks:
    """A progress callback that asks to stop at its ``at``-th call."""

    def __init__(self, at: int = 1) -> None:
        self.at, self.calls, self.seen = at, 0, []

    def __call__(self, states: int, frontier: int, depth: int) -> bool:
        self.calls += 1
        self.seen.append(states)
        return self.calls >= self.at


@pytest.mark.parametrize("search", ["explicit", "pairwise", "knowledge sets"])
def test_a_search_stops_when_its_progress_callback_asks(search: str) -> None:
    ask = Asks(at=2)
    run = {"explicit": lambda: check(LONG, BETA_REACH, ask),
           "pairwise": lambda: check_pairwise(LONG, BETA_REACH, ask),
           "knowledge sets": lambda: knowledge.check_knowledge(LONG, BETA_REACH, ask)}[search]
    r = run()
    assert ask.calls == 2                       # it stopped at the request, not before or after
    assert r.interrupted and not r.complete and r.violation is None
    assert r.exit_status == 1                   # inconclusive, never "proved"
    assert r.states >= ask.seen[-1] > 0         # what it reached is reported
    assert r.summary()["interrupted"] is True


def test_a_callback_that_never_asks_leaves_the_result_uninterrupted() -> None:
    r = knowledge.check_knowledge(suite_scenario("t-junction", 3), BETA_REACH, lambda *a: None)
    assert r.complete and not r.interrupted and r.exit_status == 0


def _started(p: subprocess.Popen, timeout: float = 120.0) -> str:
    """Read the child's stderr until its first progress line (the search is running)."""
    seen, fd = b"", p.stderr.fileno()
    while b"states" not in seen:
        ready, _, _ = select.select([fd], [], [], timeout)
        assert ready, f"no progress line from fleet check within {timeout} s: {seen!r}"
        ch = os.read(fd, 1)
        assert ch, f"fleet check ended before its search started: {seen!r}"
        seen += ch
    return seen.decode()


def _default_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_DFL)  # a background job's ignored SIGINT is inherited


@pytest.mark.parametrize("sig, extra", [(signal.SIGINT, ["--knowledge-sets"]), (signal.SIGTERM, [])])
def test_fleet_check_reports_what_it_reached_on_a_signal(sig: signal.Signals, extra: list[str]) -> None:
    cmd = [sys.executable, "-m", "fleet", "check", "--scenario", "3x3-centre", "--robots", "3", "--shield", "beta",
           "--completeness", "reach", "--progress", "--json", *extra]
    with subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, preexec_fn=_default_sigint) as p:
        try:
            _started(p)
            p.send_signal(sig)
            out_b, err_b = p.communicate(timeout=120)
        finally:
            if p.poll() is None:
                p.kill()
    out, err = out_b.decode(), err_b.decode()
    assert p.returncode == 1, err
    assert "Traceback" not in err and f"{sig.name}: stopping the search" in err
    lines = [json.loads(x) for x in out.splitlines()]
    assert lines[0]["interrupted"] is True and lines[0]["complete"] is False and lines[0]["states"] > 0
    assert lines[-1]["total"]["interrupted"] is True and lines[-1]["total"]["exit"] == 1


def test_an_interrupted_suite_never_exits_0(capsys: pytest.CaptureFixture[str]) -> None:
    """A signal that lands where no search polls (an instance shorter than half a second, the
    liveness pass) lets that instance finish; the instances left unchecked make the exit 1."""
    from fleet.cli import cmd_check
    from fleet.cli.main import main

    real = cmd_check._run

    def run_then_signal(sc, opts, args, bar, *rest):
        r = real(sc, opts, args, bar, *rest)
        bar.interrupt(signal.SIGTERM, None)   # as the handler would, between two instances
        return r

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(cmd_check, "_run", run_then_signal)
        status = main(["check", "--suite", "small", "--robots", "2", "--shield", "alpha", "--completeness", "strict",
                       "--json"])
    lines = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    assert len(lines) == 2 and lines[0]["complete"] is True     # the first instance finished: safe
    assert lines[-1]["total"] == {**lines[-1]["total"], "instances": 1, "interrupted": True, "exit": 1}
    assert status == 1
