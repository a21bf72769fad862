"""Supervision on a real localhost ``fleet run --world kinematic --completeness reach`` (paper-n3).

A :class:`tap.Tap` on the run's prefix triggers every fault on what it observes (the world's
``Tick`` number, a robot listed halted), never on elapsed time; the timeouts are failure guards.
- SIGKILL of a robot mid-run with ``--restart on-failure``: it rejoins (docs/semantics.md 3b),
  every robot arrives, 0 violations, the restart is counted;
- the same without restarts: the world halts it and the others go on, 0 violations;
- SIGSTOP of a robot: halted within H ticks of its first missed command (ticks, not seconds);
  after SIGCONT it asks to rejoin by itself and the fleet arrives;
- SIGKILL of the recorder with restarts: the recording goes on in ``run.1.mcap``, ``fleet
  info``/``fleet verify`` read the segments as one, the first segment keeps every tick before the
  one in progress, and verify reports the ticks lost as a gap, not as a violation;
- SIGKILL of the world: the summary is still printed, naming the world, and the robots hold.
No process outlives a test.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess

import pytest
from tap import Tap, alive_pids, children_of, fleet_argv, new_prefix, processes_mentioning

from fleet.wire import keys, protocol
from fleet.wire.zconfig import free_port
from recordings.model import load

GUARD_S = 120.0
H = 3
MAX_TICKS = "5000"  # lock-step ticks run on while a robot boots: the budget is not the test


def start(tmp, prefix: str, endpoint: str, *args: str) -> subprocess.Popen:
    env = dict(os.environ, TMPDIR=str(tmp))
    return subprocess.Popen(fleet_argv("run", "--scenario", "paper-n3", "--world", "kinematic",
                                       "--completeness", "reach", "--listen", endpoint, "--prefix", prefix,
                                       "--open-bus", "--json", "--halt-after", str(H),
                                       "--max-ticks", MAX_TICKS, *args),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)


def finish(p: subprocess.Popen) -> tuple[int, dict | None, str]:
    out, err = p.communicate(timeout=GUARD_S)
    lines = [ln for ln in out.splitlines() if ln.strip()]
    return p.returncode, (json.loads(lines[-1]) if lines else None), err


def child(p: subprocess.Popen, needle: str) -> int:
    """The pid of the fleet's child whose command line contains ``needle``."""
    for k in children_of(p.pid):
        with open(f"/proc/{k}/cmdline", "rb") as f:
            if needle in f.read().replace(b"\0", b" ").decode() + " ":
                return k
    raise AssertionError(f"no child with {needle!r}")


class Run:
    """One fleet run with a tap; on exit nothing of it is left running."""

    def __init__(self, tmp, *args: str) -> None:
        self.prefix, self.ep = new_prefix("restart"), f"tcp/127.0.0.1:{free_port()}"
        self.p = start(tmp, self.prefix, self.ep, "--wait-for", "tap", *args)
        self.tap = Tap(self.ep, self.prefix)  # tick 0 waits for its token: it sees every tick
        self.token = self.tap.session.liveliness().declare_token(keys.full(self.prefix, keys.alive("tap")))
        self.pids: list[int] = []

    def at_tick(self, k: int) -> None:
        assert self.tap.wait_for(lambda t: t.last_tick() >= k, GUARD_S), "the fleet never got there"
        self.pids = children_of(self.p.pid)

    def halted(self, robot: int) -> list[tuple[int, int]]:
        """(tick of the Tick, k_h) of every Tick that lists ``robot`` halted."""
        return [(m.tick, kh) for m in self.tap.of(protocol.Tick) for r, kh in m.halted if r == robot]

    def __enter__(self) -> "Run":
        return self

    def __exit__(self, *exc) -> None:
        self.token.undeclare()
        self.tap.close()
        if self.p.poll() is None:
            self.p.kill()
            self.p.communicate(timeout=GUARD_S)
        assert alive_pids(self.pids) == [] and processes_mentioning(self.prefix) == []


def test_a_killed_robot_restarts_rejoins_and_every_robot_arrives(tmp_path) -> None:
    with Run(tmp_path, "--restart", "on-failure") as run:
        run.at_tick(3)
        os.kill(child(run.p, "--id 2 "), signal.SIGKILL)
        rc, s, err = finish(run.p)
    assert rc == 0 and s is not None, err
    assert s["all_arrived"] and s["collisions"] == 0 and s["end"] == "arrived"
    assert s["restarts"] == {"robot-2": 1} and [f["action"] for f in s["faults"]] == ["restarted"]
    assert [r for r, _ in s["rejoins"]] == [2] and [h[0] for h in s["halts"]] in ([2], [])
    assert s["culprit"] is None and s["stopped_by"] is None


def test_without_restart_a_killed_robot_is_halted_and_the_others_go_on(tmp_path) -> None:
    """Robot 2 dies early (frozen at the first Tick the tap sees, so the fleet can be at most a
    tick ahead, then killed): fleet sim with ``--halt 2@K`` for K <= 5 brings 1 and 3 home."""
    with Run(tmp_path) as run:
        run.at_tick(1)
        pid = child(run.p, "--id 2 ")
        os.kill(pid, signal.SIGSTOP)
        os.kill(pid, signal.SIGKILL)
        rc, s, err = finish(run.p)
    assert rc == 1 and s is not None, err
    assert s["collisions"] == 0 and "2" in s["halted"] and s["rejoins"] == []
    assert s["halted"]["2"] <= 5, s["halts"]  # the precondition of the map allowing the others
    assert [(f["component"], f["action"]) for f in s["faults"]] == [("robot-2", "halted")]
    assert "robot-2" in err and "signal 9" in err and "Traceback" not in err
    others = [a for i, a in zip((1, 2, 3), s["arrived"]) if i != 2]
    assert s["end"] == "others arrived" and all(others)  # paper-n3 leaves them a way round


def test_a_frozen_robot_is_halted_within_h_ticks_and_rejoins_when_it_thaws(tmp_path) -> None:
    with Run(tmp_path) as run:
        run.at_tick(3)
        pid = child(run.p, "--id 2 ")
        os.kill(pid, signal.SIGSTOP)
        frozen_at = run.tap.last_tick()  # its last command is for this tick at the latest
        try:
            assert run.tap.wait_for(lambda t: run.halted(2), GUARD_S)
        finally:
            os.kill(pid, signal.SIGCONT)
        [(first, k_h)] = run.halted(2)[:1]
        rc, s, err = finish(run.p)
    assert first == k_h and k_h <= frozen_at + 1 + H  # noticed within H ticks, not at the lease
    assert rc == 0 and s["all_arrived"] and s["collisions"] == 0, err
    # whichever the world saw first: H missed commands, or the frozen session's token gone
    assert s["halts"][0][:2] == [2, k_h]
    assert s["halts"][0][2] in (f"{H} commands missed in a row", "liveliness token gone")
    assert [r for r, _ in s["rejoins"]] == [2]  # it asked by itself once it saw itself halted


def test_a_restarted_recorder_continues_in_a_segment_read_as_one(tmp_path) -> None:
    out = tmp_path / "run.mcap"
    with Run(tmp_path, "--restart", "on-failure", "--record", str(out)) as run:
        run.at_tick(3)
        os.kill(child(run.p, "recordings record"), signal.SIGKILL)
        rc, s, err = finish(run.p)
    assert rc == 0 and s["all_arrived"] and s["restarts"] == {"recorder": 1}, err
    assert (tmp_path / "run.1.mcap").is_file() and not (tmp_path / "run.2.mcap").exists()
    info = subprocess.run(fleet_argv("info", str(out), "--json"), capture_output=True, text=True,
                          timeout=GUARD_S)
    assert info.returncode == 0, info.stderr
    i = json.loads(info.stdout)
    assert [g["file"] for g in i["segments"]] == [str(out), str(tmp_path / "run.1.mcap")]
    assert i["complete"] and i["summary"]["all_arrived"] and i["last_tick"] == s["ticks"] - 1
    verify = subprocess.run(fleet_argv("verify", str(out), "--json"), capture_output=True, text=True,
                            timeout=GUARD_S)
    v = json.loads(verify.stdout)
    assert verify.returncode == 0 and v["ok"] and v["ticks"] == i["ticks"] > 30, verify.stdout
    # the ticks lost in the restart are one gap, not a violation; the first segment is readable
    # (the recorder is warm before it is live) and both keep every tick outside the gap
    [gap] = v["gaps"]
    assert gap["why"] == "recorder restart" and 1 <= gap["first"] <= gap["last"] < s["ticks"] - 1, v
    assert set(range(gap["first"])) | set(range(gap["last"] + 1, s["ticks"])) <= set(load(out).ticks), v


def test_a_killed_world_ends_the_run_with_a_summary_naming_it(tmp_path) -> None:
    with Run(tmp_path, "--restart", "on-failure") as run:
        run.at_tick(3)
        os.kill(child(run.p, "world_sim"), signal.SIGKILL)
        rc, s, err = finish(run.p)
    assert rc == 1 and s is not None, err
    assert s["culprit"] == "world" and s["end"].startswith("aborted: world (pid")
    assert "every robot holds" in s["end"] and s["partial"] and s["ticks"] >= 3
    assert s["restarts"] == {} and "culprit: world" in err


@pytest.mark.parametrize("component, needle", [("relay", "-m netem"), ("router", "fleet.runtime.router")])
def test_a_killed_relay_or_router_restarts_and_every_robot_arrives(component, needle, tmp_path) -> None:
    """SIGKILL mid-run with restarts: the supervisor brings it back (the router on the same
    endpoint with the same lock-down arguments), the components carry on, 0 violations."""
    with Run(tmp_path, "--restart", "on-failure") as run:
        run.at_tick(3)
        os.kill(child(run.p, needle), signal.SIGKILL)
        rc, s, err = finish(run.p)
    assert rc == 0 and s is not None, err
    assert s["all_arrived"] and s["collisions"] == 0 and s["end"] == "arrived", s
    assert s["restarts"] == {component: 1} and [f["action"] for f in s["faults"]] == ["restarted"], s
    assert s["culprit"] is None and "Traceback" not in err
