"""``fleet run`` while it runs: live loss changes, Ctrl-C/SIGTERM/SIGKILL, a crashed child, and
every component started alone against a router started alone (the multi-machine path).

A :class:`tap.Tap` (tests/tap.py) listens on the run's prefix.  Waits are on observed ticks and
messages with generous timeouts as failure guards; nothing asserts on wall-clock time.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest
from tap import Tap, alive_pids, children_of, fleet_argv, new_prefix, processes_mentioning

from fleet.runtime.pki import CertPlan, component_names, make_certs
from fleet.wire import protocol
from fleet.wire.zconfig import free_port
from robot_agent.abstraction import Input

GUARD_S = 60.0


def start_run(tmp, prefix: str, endpoint: str, *args: str) -> subprocess.Popen:
    # the supervisor keeps its log directory when a child fails or when it is killed: in tmp
    env = dict(os.environ, TMPDIR=str(tmp))
    make_certs(tmp / "certs", CertPlan(("router",), component_names(3)))  # a locked-down bus (mTLS)
    return subprocess.Popen(fleet_argv("run", "--scenario", "paper-n3", "--world", "kinematic",
                                       "--listen", endpoint, "--prefix", prefix, "--json",
                                       "--tls-dir", str(tmp / "certs"), *args),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)


def cli_tap(tmp, endpoint: str, prefix: str) -> Tap:
    """A tap on the locked-down run, as its ``cli`` identity (reads, and netem/set queries)."""
    return Tap(endpoint, prefix, credentials=str(tmp / "certs" / "cli.json"))



def finish(p: subprocess.Popen) -> tuple[int, dict | None, str]:
    out, err = p.communicate(timeout=GUARD_S)
    lines = [ln for ln in out.splitlines() if ln.strip()]
    return p.returncode, (json.loads(lines[-1]) if lines else None), err


def wait_gone(pids: list[int], guard: float = 10.0) -> list[int]:
    """The PIDs still running after the guard (an empty list as soon as all are gone)."""
    end = time.monotonic() + guard
    while alive_pids(pids) and time.monotonic() < end:
        time.sleep(0.05)  # polling /proc for exits; no readiness is waited on here
    return alive_pids(pids)


def cut_2_1(settings: dict) -> bool:
    return settings.get("links", {}).get("2:1", {}).get("drop") == 1.0


def netem_cli(tmp, endpoint: str, prefix: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(fleet_argv("netem", "set", "--connect", endpoint, "--prefix", prefix,
                                     "--credentials", str(tmp / "certs" / "cli.json"), *args),
                          capture_output=True, text=True, timeout=GUARD_S)


def test_live_link_cut_stops_robot_1_translating_while_it_lasts(tmp_path) -> None:
    prefix, ep = new_prefix("live"), f"tls/127.0.0.1:{free_port()}"
    # the paper's completeness contract: a robot missing a packet does not translate
    p = start_run(tmp_path, prefix, ep, "--realtime", "--tick-s", "0.1", "--link", "2:1=1.0", "--max-ticks", "900",
                  "--completeness", "strict")
    tap = cli_tap(tmp_path, ep, prefix)
    try:
        assert tap.wait_for(lambda t: t.last_tick() >= 5, GUARD_S), "the fleet did not start"
        r = netem_cli(tmp_path, ep, prefix, "--link", "2:1", "--clear")  # the start cut is lifted live
        assert r.returncode == 0 and "staged" in r.stdout, r.stderr

        def robot1_moved(t: Tap) -> bool:
            return any(Input(d.applied).is_translation for d in t.of(protocol.Decision, "robot/1/decision"))
        assert tap.wait_for(robot1_moved, GUARD_S), "robot 1 never moved after the cut was lifted"
        ack = tap.netem_set("2:1", drop=1.0)  # the live cut (the query `fleet netem set` sends)
        assert cut_2_1(ack.settings)

        def live_cut(t: Tap) -> list[int]:
            states = t.of(protocol.NetemState)
            cleared = [s.tick for s in states if not cut_2_1(s.settings)]
            return [s.tick for s in states if cleared and cut_2_1(s.settings) and s.tick > cleared[0]]
        assert tap.wait_for(live_cut, GUARD_S)
        k_cut = live_cut(tap)[0]
        assert tap.wait_for(lambda t: t.last_tick() >= k_cut + 12, GUARD_S)
        r = netem_cli(tmp_path, ep, prefix, "--link", "2:1", "--clear")
        assert r.returncode == 0, r.stderr
        rc, s, err = finish(p)
    finally:
        tap.close()
        if p.poll() is None:
            p.kill()
    assert rc == 0 and s is not None, err
    assert s["all_arrived"] and s["collisions"] == 0
    seen = sorted((m.tick, cut_2_1(m.settings)) for m in tap.of(protocol.NetemState))
    # realtime ticks start without waiting for the tap, so it may join after NetemState(0)
    if seen and seen[0][0] == 0:
        assert seen[0][1]  # the cut from the start
    cleared = [t for t, c in seen if not c]
    assert cleared and any(c and t > cleared[0] for t, c in seen)  # lifted, then the live cut
    states = [(-1, True), *seen]  # before any NetemState the tap saw: the --link 2:1=1.0 cut

    def cut_for_packets_of(tick: int) -> bool:
        return [c for t, c in states if t <= tick][-1]
    under_cut = [d for d in tap.of(protocol.Decision, "robot/1/decision")
                 if d.tick > 0 and cut_for_packets_of(d.tick - 1)]
    assert len(under_cut) >= 12
    assert all(not Input(d.applied).is_translation for d in under_cut)
    assert all(d.dropout for d in under_cut)
    assert alive_pids(list(s["pids"].values())) == [] and processes_mentioning(prefix) == []


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_interrupt_stops_every_process(sig: int, tmp_path) -> None:
    prefix, ep = new_prefix("int"), f"tls/127.0.0.1:{free_port()}"
    p = start_run(tmp_path, prefix, ep, "--realtime", "--tick-s", "0.2", "--max-ticks", "900")
    tap = cli_tap(tmp_path, ep, prefix)
    try:
        assert tap.wait_for(lambda t: t.last_tick() >= 2, GUARD_S)
        kids = children_of(p.pid)
        assert len(kids) == 6  # router, world, relay, 3 robots
        p.send_signal(sig)
        rc, s, err = finish(p)
    finally:
        tap.close()
        if p.poll() is None:
            p.kill()
    assert rc == 128 + sig, err
    assert alive_pids(kids) == [] and processes_mentioning(prefix) == []
    assert s is not None and s["end"] == "stopped" and set(s["pids"].values()) == set(kids)


def test_sigkill_of_the_supervisor_takes_the_fleet_down(tmp_path) -> None:
    prefix, ep = new_prefix("kill"), f"tls/127.0.0.1:{free_port()}"
    p = start_run(tmp_path, prefix, ep, "--realtime", "--tick-s", "0.2", "--max-ticks", "900")
    tap = cli_tap(tmp_path, ep, prefix)
    try:
        assert tap.wait_for(lambda t: t.last_tick() >= 2, GUARD_S)
        kids = children_of(p.pid)
        assert len(kids) == 6
        p.kill()
        p.wait(timeout=GUARD_S)
    finally:
        tap.close()
    assert wait_gone(kids) == []  # PR_SET_PDEATHSIG
    assert processes_mentioning(prefix) == []


def test_a_crashed_robot_is_reported_by_name(tmp_path) -> None:
    prefix, ep = new_prefix("crash"), f"tls/127.0.0.1:{free_port()}"
    p = start_run(tmp_path, prefix, ep, "--realtime", "--tick-s", "0.2", "--max-ticks", "900")
    tap = cli_tap(tmp_path, ep, prefix)
    try:
        assert tap.wait_for(lambda t: t.last_tick() >= 2, GUARD_S)
        kids = children_of(p.pid)
        robot2 = [k for k in kids if "--id 2 " in open(f"/proc/{k}/cmdline").read().replace("\0", " ")]
        assert len(robot2) == 1
        os.kill(robot2[0], signal.SIGKILL)
        rc, s, err = finish(p)
    finally:
        tap.close()
        if p.poll() is None:
            p.kill()
    assert rc == 1
    assert "robot-2" in err and "signal 9" in err
    assert "Traceback" not in err
    assert alive_pids(kids) == [] and processes_mentioning(prefix) == []


def test_components_started_alone_form_a_working_fleet(tmp_path) -> None:
    """The multi-machine path on loopback: a router alone, then each component with --connect."""
    prefix, port = new_prefix("alone"), free_port()
    ep = f"tcp/127.0.0.1:{port}"
    router = subprocess.Popen(fleet_argv("router", "--listen", ep), stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True)
    procs: list[subprocess.Popen] = [router]
    try:
        assert "listening on" in router.stdout.readline()
        common = ["--scenario", "paper-n4", "--drop", "0.1", "--seed", "4", "--connect", ep, "--prefix", prefix]
        world = subprocess.Popen([sys.executable, "-m", "world_sim", "--world", "kinematic", "--json", *common],
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        procs.append(world)
        procs.append(subprocess.Popen([sys.executable, "-m", "netem", *common], stderr=subprocess.DEVNULL))
        for i in (1, 2, 3, 4):
            cmd = fleet_argv("robot", "--id", str(i), *common) if i == 1 else \
                [sys.executable, "-m", "robot_agent", "--id", str(i), *common]
            procs.append(subprocess.Popen(cmd, stderr=subprocess.DEVNULL))
        out, err = world.communicate(timeout=GUARD_S * 2)
        assert world.returncode == 0, err
        s = json.loads(out.strip().splitlines()[-1])
        assert s["all_arrived"] and s["collisions"] == 0 and s["packets_dropped"] > 0
        for q in procs[2:]:  # the world's Control(stop) ends the relay and the robots
            assert q.wait(timeout=GUARD_S) == 0
        router.send_signal(signal.SIGTERM)
        assert router.wait(timeout=GUARD_S) == 0
    finally:
        for q in procs:
            if q.poll() is None:
                q.kill()
                q.wait()
    assert processes_mentioning(prefix) == [] and processes_mentioning(ep) == []
