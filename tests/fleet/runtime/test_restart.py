"""Supervision on a real localhost ``fleet run --world kinematic --completeness reach`` (paper-n3).

A :class:`tap.Tap` on the run's prefix triggers every fault on what it observes (the world's
``Tick`` number, a robot listed halted), never on elapsed time; the timeouts are failure guards.
- SIGKILL of a robot mid-run with ``--restart on-failure``: it rejoins (docs/semantics.md 3b),
  every robot arrives, 0 violations, the restart is counted;
- the same without restarts: the world halts it, 0 violations, and the others go on exactly as in
  ``fleet sim`` with the same fault (``--freeze`` where the tap last heard it, halted then);
- SIGSTOP of a robot: halted within H ticks of its first missed command (ticks, not seconds);
  after SIGCONT it asks to rejoin by itself and the fleet arrives;
- SIGKILL of the recorder with restarts: the recording goes on in ``run.1.mcap``, ``fleet
  info``/``fleet verify`` read the segments as one, the first segment keeps every tick before the
  one in progress, and verify reports the ticks lost as a gap, not as a violation;
- SIGKILL of the world: the summary is still printed, naming the world, and the robots hold;
- back-pressure (``--record-lag L``): a recorder frozen and then killed loses at most L + 1 ticks;
- SIGKILL of the relay between its ``Inbox`` messages and its ``Delivery`` (frozen once its
  delivery of tick u-1 is out, a robot handed a partial inbox of tick u as the relay would, then
  killed): the world counts tick u's knowledge unknown, 0 violations;
- SIGKILL of the router on the locked-down bus (usrpwd, fleet run's default, and mutual TLS; the
  tap as ``cli``): restarted with the same credentials and ACL, every robot arrives.
No process outlives a test.
"""
from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess

import pytest
import time

from tap import Tap, alive_pids, children_of, fleet_argv, new_prefix, processes_mentioning, wait_for_file

from fleet.runtime.pki import CertPlan, component_names, make_certs
from fleet.wire import keys, protocol
from fleet.wire.zconfig import free_port
from recordings.model import load
from robot_agent.packet import Packet, encode_packet

GUARD_S = 120.0
H = 3
MAX_TICKS = "5000"  # lock-step ticks run on while a robot boots: the budget is not the test
LAG = 2  # fleet run's default --record-lag


def start(tmp, prefix: str, endpoint: str, *args: str, bus: tuple[str, ...] = ("--open-bus",)) -> subprocess.Popen:
    env = dict(os.environ, TMPDIR=str(tmp))
    return subprocess.Popen(fleet_argv("run", "--scenario", "paper-n3", "--world", "kinematic",
                                       "--completeness", "reach", "--listen", endpoint, "--prefix", prefix,
                                       *bus, "--json", "--halt-after", str(H),
                                       "--max-ticks", MAX_TICKS, *args),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)


def finish(p: subprocess.Popen) -> tuple[int, dict | None, str]:
    out, err = p.communicate(timeout=GUARD_S)
    lines = [ln for ln in out.splitlines() if ln.strip()]
    return p.returncode, (json.loads(lines[-1]) if lines else None), err


def child(p: subprocess.Popen, needle: str) -> int:
    """The pid of the fleet's child whose command line contains ``needle``."""
    seen = []
    for k in children_of(p.pid):
        with open(f"/proc/{k}/cmdline", "rb") as f:
            cmd = f.read().replace(b"\0", b" ").decode() + " "
        if needle in cmd:
            return k
        seen.append(cmd[:120])
    raise AssertionError(f"no child with {needle!r} among {seen}")


BUSES = ("open", "usrpwd", "tls")


class Run:
    """One fleet run with a tap; on exit nothing of it is left running.  ``bus``: ``open``
    (``--open-bus``, the tap's token ``alive/tap``), or locked down with the tap as ``cli`` (its
    token ``alive/cli``): ``usrpwd``, fleet run's default, with the per-run credentials it writes
    under its temporary directory (in TMPDIR, which :func:`start` sets to ``tmp``), or ``tls``,
    with the certificates of ``fleet certs``.  ``tap``: the tap's class; ``hold``: the tap's token
    (which tick 0 waits for) is declared only by :meth:`go`, so a test can prepare on a fleet that
    is up but not ticking (a lock-step run of paper-n3 takes well under a second)."""

    def __init__(self, tmp, *args: str, bus: str = "open", tap: type = Tap, hold: bool = False) -> None:
        assert bus in BUSES, bus
        self.prefix = new_prefix("restart")
        self.ep = f"{'tls' if bus == 'tls' else 'tcp'}/127.0.0.1:{free_port()}"
        me, flags, cred = "cli", (), None
        if bus == "open":
            me, flags = "tap", ("--open-bus",)
        elif bus == "tls":
            make_certs(tmp / "certs", CertPlan(("router",), component_names(3)))
            flags, cred = ("--tls-dir", str(tmp / "certs")), str(tmp / "certs" / "cli.json")
        self.p = start(tmp, self.prefix, self.ep, "--wait-for", me, *args, bus=flags)
        self.pids: list[int] = []
        try:
            if bus == "usrpwd":  # the supervisor's Supervisor.log_dir: mkdtemp(prefix="fleet-run-")
                cred = str(wait_for_file(tmp, "fleet-run-*/credentials/cli.json", GUARD_S))
            self.tap = tap(self.ep, self.prefix, credentials=cred)  # tick 0 waits for its token: it sees every tick
            self.me, self.token = me, None
            if not hold:
                self.go()
        except BaseException:
            self.p.kill()
            self.p.communicate(timeout=GUARD_S)
            raise

    def go(self) -> None:
        """Declare the tap's token: the fleet starts tick 0."""
        self.token = self.tap.session.liveliness().declare_token(keys.full(self.prefix, keys.alive(self.me)))

    def at_tick(self, k: int) -> None:
        assert self.tap.wait_for(lambda t: t.last_tick() >= k, GUARD_S), "the fleet never got there"
        self.pids = children_of(self.p.pid)

    def halted(self, robot: int) -> list[tuple[int, int]]:
        """(tick of the Tick, k_h) of every Tick that lists ``robot`` halted."""
        return [(m.tick, kh) for m in self.tap.of(protocol.Tick) for r, kh in m.halted if r == robot]

    def __enter__(self) -> "Run":
        return self

    def __exit__(self, *exc) -> None:
        if self.token is not None:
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
    assert [r for r, _ in s["rejoins"]] == [2] and [h[0] for h in s["halts"]] in ([2], []), s
    assert s["culprit"] is None and s["stopped_by"] is None


def the_same_fault_in_fleet_sim(run: Run, k_h: int) -> dict:
    """The world's summary of ``fleet sim``'s run of paper-n3 (same options as :func:`start`) with
    robot 2 frozen where the tap last heard it and halted at ``k_h``: after its command of tick c
    when that command's packet never came, else before the tick after its last packet (or
    Withheld)."""
    import argparse

    from fleet.mission.options import add_scenario_args, network_from_args, scenario_from_args
    from fleet.mission.results import Fault, Freeze
    from fleet.runtime.inmemory import InMemoryFleet
    last = max((m.tick for m in run.tap.of(Packet) if m.sender == 2), default=-1)
    last = max([last] + [m.tick for m in run.tap.of(protocol.Withheld) if m.robot == 2])
    cmd = max((m.tick for m in run.tap.of(protocol.Command) if m.robot == 2), default=-1)
    freeze = Freeze(2, cmd, after_command=True) if cmd > last else Freeze(2, last + 1)
    p = argparse.ArgumentParser()
    add_scenario_args(p)
    a = p.parse_args(["--scenario", "paper-n3", "--completeness", "reach", "--max-ticks", MAX_TICKS])
    sc = scenario_from_args(a)
    fleet = InMemoryFleet(sc, a.shield, a.completeness, a.seed, network_from_args(a, sc, deadline_s=1.0),
                          max_ticks=a.max_ticks, halts=(Fault(2, k_h),), freezes=(freeze,))
    return fleet.run() | {"freeze": freeze, "last_packet": last}


def test_without_restart_a_killed_robot_is_halted_and_the_others_go_on(tmp_path) -> None:
    """Robot 2 dies early (frozen at the first Tick the tap sees, then killed).  The world halts
    it at k_h, by its vanished token or by H missed commands, whichever it saw first, and the
    others go on exactly as in ``fleet sim`` with the same fault (robot 2 frozen where the tap
    last heard it, halted at k_h).  With its packet of tick k_h - 1 out (frozen age 0, docs/
    semantics.md 3b) paper-n3 leaves 1 and 3 a way round; an older last packet freezes a larger
    reach set, which can wall robot 3 off for good (safely): ``fleet sim --freeze 2@1`` shows it,
    and a loaded machine can make the world notice the kill only by the missed commands."""
    with Run(tmp_path) as run:
        run.at_tick(1)
        pid = child(run.p, "--id 2 ")
        os.kill(pid, signal.SIGSTOP)
        os.kill(pid, signal.SIGKILL)
        rc, s, err = finish(run.p)
    assert s is not None, err
    assert s["collisions"] == 0 and "2" in s["halted"] and s["rejoins"] == []
    k_h = s["halted"]["2"]
    assert [(f["component"], f["action"]) for f in s["faults"]] == [("robot-2", "halted")]
    assert "robot-2" in err and "signal 9" in err and "Traceback" not in err
    ref = the_same_fault_in_fleet_sim(run, k_h)
    assert ref["halted"] == {"2": k_h} and ref["collisions"] == 0
    same = {k: s[k] for k in ("arrived", "paths")}  # fleet sim's scheduled halts tick to max-ticks
    assert same == {k: ref[k] for k in same}, (
        f"robot 2 halted at {k_h}, {ref['freeze']}: fleet run gave {json.dumps(same)[:2000]}, fleet sim "
        f"{json.dumps({k: ref[k] for k in same})[:2000]}")
    if ref["last_packet"] == k_h - 1:  # frozen age 0: paper-n3 leaves the others a way round
        assert rc == 1 and s["end"] == "others arrived" and s["arrived"] == [True, False, True], s


def test_a_frozen_robot_is_halted_within_h_ticks_and_rejoins_when_it_thaws(tmp_path) -> None:
    with Run(tmp_path) as run:
        run.at_tick(3)
        pid = child(run.p, "--id 2 ")
        os.kill(pid, signal.SIGSTOP)
        try:
            assert run.tap.wait_for(lambda t: run.halted(2), GUARD_S)
            [(first, k_h)] = run.halted(2)[:1]
            # its last command before the freeze, read while it is still frozen (the tap may lag
            # the robot by a tick, so not the tap's last Tick at the SIGSTOP; what it sent before
            # the freeze was out H ticks ago, and nothing can come before SIGCONT)
            last_cmd = max(m.tick for m in run.tap.of(protocol.Command) if m.robot == 2)
        finally:
            os.kill(pid, signal.SIGCONT)
        rc, s, err = finish(run.p)
    assert first == k_h and k_h <= last_cmd + 1 + H  # noticed within H ticks, not at the lease
    assert rc == 0 and s["all_arrived"] and s["collisions"] == 0, err
    # whichever the world saw first: H missed commands, or the frozen session's token gone
    assert s["halts"][0][:2] == [2, k_h]
    assert s["halts"][0][2] in (f"{H} commands missed in a row", "liveliness token gone")
    if s["halts"][0][2].endswith("missed in a row"):  # missed from the tick after its last command
        assert k_h == last_cmd + 1 + H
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
    assert gap["last"] - gap["first"] + 1 <= LAG + 1 and s["recorder"]["lag"] == LAG, (gap, s["recorder"])


def test_a_killed_world_ends_the_run_with_a_summary_naming_it(tmp_path) -> None:
    with Run(tmp_path, "--restart", "on-failure") as run:
        run.at_tick(3)
        os.kill(child(run.p, "world_sim"), signal.SIGKILL)
        rc, s, err = finish(run.p)
    assert rc == 1 and s is not None, err
    assert s["culprit"] == "world" and s["end"].startswith("aborted: world (pid")
    assert "every robot holds" in s["end"] and s["partial"] and s["ticks"] >= 3
    assert s["restarts"] == {} and "culprit: world" in err


@pytest.mark.parametrize("component, needle", [("relay", "lifeline netem "), ("router", "fleet.runtime.router")])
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


def flushed(t: Tap) -> int:
    """The newest tick the recorder acknowledged on the bus (-1: none yet)."""
    return max((m.tick for m in t.of(protocol.Flushed)), default=-1)


def test_a_lagging_recorder_holds_the_fleet_and_a_kill_loses_at_most_lag_plus_one_ticks(tmp_path) -> None:
    """The recorder frozen at tick 3: the world goes on only up to its last acknowledgement + L
    (then it holds the next tick), and the kill that follows loses at most L + 1 ticks."""
    out = tmp_path / "run.mcap"
    with Run(tmp_path, "--restart", "on-failure", "--record", str(out), "--record-lag", str(LAG)) as run:
        run.at_tick(3)
        pid = child(run.p, "recordings record")
        os.kill(pid, signal.SIGSTOP)
        try:  # the fleet reaches the end of tick (acknowledged + L), the last one it may start
            assert run.tap.wait_for(lambda t: any(d.tick >= flushed(t) + LAG for d in t.of(protocol.Delivery)),
                                    GUARD_S)
        finally:
            os.kill(pid, signal.SIGKILL)
        rc, s, err = finish(run.p)
    assert rc == 0 and s["all_arrived"] and s["restarts"] == {"recorder": 1}, err
    assert s["recorder"]["lag"] == LAG and not s["recorder"]["gave_up"], s["recorder"]
    verify = subprocess.run(fleet_argv("verify", str(out), "--json"), capture_output=True, text=True,
                            timeout=GUARD_S)
    v = json.loads(verify.stdout)
    assert verify.returncode == 0 and v["ok"], verify.stdout
    [gap] = v["gaps"]
    assert gap["why"] == "recorder restart" and gap["last"] - gap["first"] + 1 <= LAG + 1, gap
    assert set(range(gap["first"])) | set(range(gap["last"] + 1, s["ticks"])) <= set(load(out).ticks), v


def stopped(pid: int) -> bool:
    """Whether ``pid`` is in the stopped state (``T`` in /proc/PID/stat)."""
    with open(f"/proc/{pid}/stat") as f:
        return f.read().rsplit(")", 1)[1].split()[0] == "T"


def wait_stopped(pid: int, guard: float = 10.0) -> bool:
    end = time.monotonic() + guard
    while not stopped(pid) and time.monotonic() < end:
        time.sleep(0.01)  # polling /proc for the signal to land (a failure guard, not a readiness wait)
    return stopped(pid)


def packets_of(t: Tap, tick: int) -> dict[int, Packet]:
    return {p.sender: p for p in t.of(Packet) if p.tick == tick}


class FreezingTap(Tap):
    """A tap that SIGSTOPs processes from the Zenoh callback the moment a message it waits for
    arrives (a main-thread reaction could come ticks too late: a lock-step tick takes ~5 ms)."""

    victims: tuple[int, ...] = ()
    trigger: object = None  # (rel, message) -> bool

    def _on(self, rel: str, data: bytes) -> None:
        super()._on(rel, data)
        trigger, victims = self.trigger, self.victims
        if trigger is not None and victims and trigger(rel, self.messages[-1][1]):
            for v in victims:
                os.kill(v, signal.SIGSTOP)
            self.trigger = None


def caught_up(tap: Tap, other: Tap, n: int) -> None:
    """Wait until ``tap`` has heard what the router forwarded before now: a marker put by another
    session goes through the router after it (a loaded tap lags the fleet by ticks)."""
    marker = f"sync {n}".encode()
    other.put("tap/sync", marker)
    assert tap.wait_for(lambda t: any(k == "tap/sync" and m == marker for k, m in t.messages), GUARD_S)


def freeze_relay_before_a_delivery(tap: FreezingTap, relay: int, world: int, other: Tap, start) -> int:
    """Stop the relay with tick u undelivered and every Inbox and the Delivery of u - 1 out; u.

    No race with the fleet: the world is frozen first (from the tap's callback, on a Tick), and
    while it is, no robot can send a packet of a tick the world has not executed (it needs that
    tick's Poses).  Caught up on what the world sent (T its last Tick), u is T when Poses(T+1) is
    not out, else T + 1; the relay then delivers u - 1 and cannot deliver u, so it is stopped
    once Delivery(u-1) is heard, and the world thawed: the robots' packets of u reach a relay
    that is frozen."""
    tap.victims, tap.trigger = (world,), lambda rel, m: isinstance(m, protocol.Tick) and m.tick >= 2
    start()  # the fleet starts ticking only now
    assert tap.wait_for(lambda t: t.trigger is None, GUARD_S), "no Tick(2)"
    assert wait_stopped(world)
    caught_up(tap, other, 0)
    last = tap.last_tick()
    u = last + 1 if [m for m in tap.of(protocol.Poses) if m.tick >= last + 1] else last
    assert tap.wait_for(lambda t: any(m.tick == u - 1 for m in t.of(protocol.Delivery)), GUARD_S), "no Delivery(u-1)"
    os.kill(relay, signal.SIGSTOP)
    assert wait_stopped(relay)
    caught_up(tap, other, 1)
    assert not [m for m in tap.of(protocol.Delivery) if m.tick >= u]  # it cannot have delivered u
    os.kill(world, signal.SIGCONT)
    assert tap.wait_for(lambda t: len(packets_of(t, u)) == 3, GUARD_S), "no packets of tick u"
    return u


def test_a_relay_killed_between_its_inboxes_and_its_delivery_leaves_unknown_knowledge(tmp_path) -> None:
    """The relay is frozen with its Delivery(u-1) out and tick u's packets not yet in
    (:func:`freeze_relay_before_a_delivery`: the world is frozen first, so nothing races).  Robot 1 then gets a final Inbox(u) with the others' packets
    of tick u, as a relay dying mid-delivery would hand it over (an open bus without
    authentication lets the tap put it as the relay), and the relay is killed.  Its successor
    closes tick u blind: the world counts tick u's fates unknown, and robot 1's knowledge, which
    no Delivery records, is never taken for a violation."""
    with Run(tmp_path, "--restart", "on-failure", "--auth", "none", tap=FreezingTap, hold=True) as run:
        tap, pid, world, other = run.tap, None, None, Tap(run.ep, run.prefix)
        try:  # the fleet is up and waits for the tap's token: the first freeze is set before tick 0
            assert tap.wait_for(lambda t: {"world", "relay"} <= t.alive, GUARD_S), "the fleet never came up"
            pid = child(run.p, "lifeline netem ")
            world = child(run.p, "lifeline world_sim ")
            u = freeze_relay_before_a_delivery(tap, pid, world, other, run.go)
            ps = packets_of(tap, u)
            inbox = protocol.Inbox(u, 1, tuple(encode_packet(ps[j]) for j in (2, 3)), True)
            tap.put(keys.robot_key(keys.DELIVERED, 1), protocol.encode(inbox))
            assert tap.wait_for(lambda t: any(m.tick == u and m.receiver == 1 for m in t.of(protocol.Inbox)), GUARD_S)
        finally:
            other.close()  # an unclosed Zenoh session keeps the test process alive
            if world is not None:  # a stopped world would keep a pending SIGTERM and outlive the test
                with contextlib.suppress(ProcessLookupError):
                    os.kill(world, signal.SIGCONT)
            if pid is not None:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)
        rc, s, err = finish(run.p)
    assert rc == 0 and s is not None, err
    assert s["all_arrived"] and s["collisions"] == 0 and s["end"] == "arrived", s
    assert s["restarts"] == {"relay": 1} and s["fates_unknown"] == [u], s
    assert s["culprit"] is None and "Traceback" not in err


@pytest.mark.parametrize("bus", ["usrpwd", "tls"])
def test_a_killed_router_on_the_locked_down_bus_restarts_with_its_credentials(bus, tmp_path) -> None:
    """The run's ACL, over usrpwd (fleet run's per-run dictionary) or mutual TLS: the supervisor
    restarts the router with the same arguments (its dictionary or certificate, the ACL), every
    component reconnects with its own identity, all arrive."""
    with Run(tmp_path, "--restart", "on-failure", bus=bus) as run:
        run.at_tick(3)
        os.kill(child(run.p, "fleet.runtime.router"), signal.SIGKILL)
        rc, s, err = finish(run.p)
    assert rc == 0 and s is not None, err
    assert s["bus"] == bus and s["all_arrived"] and s["collisions"] == 0 and s["end"] == "arrived", s
    assert s["restarts"] == {"router": 1} and [f["action"] for f in s["faults"]] == ["restarted"], s
    assert s["culprit"] is None and "Traceback" not in err
