"""The locked-down bus: per-component Zenoh identities and the router's access control.

Against a real router process with the ACL ``fleet run`` gives it: a session without (or with
wrong) credentials cannot open; a robot's put on another robot's key, on the world's or the
relay's keys, or a forged liveliness token reaches no subscriber, while its own keys do; the
``cli`` identity works for ``fleet netem show`` and a robot's does not.  A whole ``fleet run``
passes with the lockdown on (the default), over usrpwd and over mutual TLS, with ``fleet sim``'s
results; and one fleet runs across two routers joined over mutual TLS as two sites (two network
namespaces joined by a veth pair where ``ip netns`` works, else two loopback addresses), with
the same results as on one router.  Waits are failure guards, never timing assertions.
"""
from __future__ import annotations

import json
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh
from hypothesis import given
from hypothesis import strategies as st
from tap import alive_pids, fleet_argv, new_prefix, processes_mentioning, run_fleet

from fleet.runtime.credentials import Lockdown, access_control, component_rules, usrpwd_lockdown
from fleet.runtime.supervisor import Supervisor
from fleet.wire import keys
from fleet.wire.zconfig import free_port, make_config

GUARD_S = 30.0
ROBOTS = ["robot-1", "robot-2", "robot-3"]
NAMES = [*ROBOTS, "world", "relay", "supervisor", "cli", "recorder"]


class LockedRouter:
    """A ``fleet.runtime.router`` process with a run's usrpwd identities and ACL."""

    def __init__(self, tmp: Path) -> None:
        self.prefix = new_prefix("lock")
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.sup = Supervisor(log_dir=tmp)
        self.lock: Lockdown = usrpwd_lockdown(tmp, self.prefix, NAMES)
        router = self.sup.start("router", "fleet.runtime.router",
                                ["--listen", self.endpoint, *self.lock.router_args], stdout=-1)
        self.sup.wait_line(router, "listening on", GUARD_S)

    def session(self, name: str | None, password: str | None = None) -> zenoh.Session:
        """A client session as ``name`` (None: no credentials; ``password``: a wrong one)."""
        cred = None
        if name is not None:
            cred = str(self.lock.files[name])
            if password is not None:
                doc = json.loads(Path(cred).read_text())
                doc["usrpwd"]["password"] = password
                cred = str(Path(cred).with_name(f"{name}-wrong.json"))
                Path(cred).write_text(json.dumps(doc))
        return zenoh.open(make_config("client", [self.endpoint], credentials=cred))

    def key(self, rel: str) -> str:
        return keys.full(self.prefix, rel)

    def stop(self) -> None:
        self.sup.stop(list(self.sup.children), clean_s=0.0, grace_s=2.0)


@pytest.fixture
def router(tmp_path: Path) -> Iterator[LockedRouter]:
    r = LockedRouter(tmp_path)
    try:
        yield r
    finally:
        r.stop()
    assert alive_pids(list(r.sup.pids().values())) == []


class Heard:
    """Every sample and liveliness token a session with router access hears under the prefix."""

    def __init__(self, session: zenoh.Session, router: LockedRouter) -> None:
        self.keys: list[str] = []
        self.tokens: list[str] = []
        self.cond = threading.Condition()
        self.subs = [session.declare_subscriber(router.key("**"), lambda s: self._add(self.keys, s)),
                     session.liveliness().declare_subscriber(router.key("alive/*"),
                                                             lambda s: self._add(self.tokens, s),
                                                             history=True)]  # tokens declared before
        # this subscription reached the router are heard too (a race CI lost once)

    def _add(self, into: list[str], sample: zenoh.Sample) -> None:
        with self.cond:
            into.append(str(sample.key_expr))
            self.cond.notify_all()

    def wait(self, pred, timeout: float = GUARD_S) -> bool:
        with self.cond:
            return self.cond.wait_for(lambda: pred(self), timeout)


def matched(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """A publisher on ``key`` once the router has told it a subscriber matches (no sleeping)."""
    pub = session.declare_publisher(key)
    ready = threading.Event()
    listener = pub.declare_matching_listener(lambda status: status.matching and ready.set())
    if pub.matching_status.matching:
        ready.set()
    assert ready.wait(GUARD_S), f"no subscriber matched {key}"
    listener.undeclare()
    return pub


@pytest.mark.parametrize("who", [None, "wrong password"])
def test_a_session_without_valid_credentials_cannot_connect(router: LockedRouter, who) -> None:
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        router.session(None if who is None else "robot-1", password=None if who is None else "guess")
    ok = router.session("robot-1")  # the same router admits the real identity
    try:
        assert len(ok.info.routers_zid()) == 1
    finally:
        ok.close()


FORGED = {"robot-1": ["robot/2/packet", "robot/2/cmd", "robot/1/delivered", "world/tick", "world/poses",
                      "relay/delivery", "fleet/control", "netem/set", "netem/state", "fleet/summary"],
          "cli": ["world/tick", "robot/1/cmd", "fleet/control"],
          "relay": ["robot/1/packet", "world/tick"],
          "world": ["robot/2/cmd", "robot/1/delivered"]}
OWN = {"robot-1": "robot/1/packet", "cli": "netem/set", "relay": "robot/2/delivered", "world": "world/tick"}


@pytest.mark.parametrize("name", sorted(FORGED))
def test_a_component_puts_only_on_its_own_keys(router: LockedRouter, name: str) -> None:
    """Forged puts first, then one on an own key: samples of one session arrive in order, so once
    the own key is heard every forged put had its chance, and none reached the subscriber."""
    watcher, sender = router.session("supervisor"), router.session(name)
    try:
        heard = Heard(watcher, router)
        for rel in FORGED[name]:
            matched(sender, router.key(rel)).put(b"forged")
        matched(sender, router.key(OWN[name])).put(b"own")
        assert heard.wait(lambda h: router.key(OWN[name]) in h.keys), "its own key never arrived"
        assert heard.keys == [router.key(OWN[name])]
    finally:
        sender.close()
        watcher.close()


def test_a_robot_cannot_declare_another_components_liveliness_token(router: LockedRouter) -> None:
    """Forged tokens first, then its own: once its own is heard, the forged ones had their turn."""
    watcher, robot = router.session("world"), router.session("robot-1")
    try:
        heard = Heard(watcher, router)
        tokens = [robot.liveliness().declare_token(router.key(keys.alive(n))) for n in ("robot-2", "relay")]
        tokens.append(robot.liveliness().declare_token(router.key(keys.alive("robot-1"))))
        assert heard.wait(lambda h: router.key("alive/robot-1") in h.tokens)
        assert set(heard.tokens) == {router.key("alive/robot-1")}  # no forged one (history may repeat it)
        for t in tokens:
            t.undeclare()
    finally:
        robot.close()
        watcher.close()


def test_netem_cli_needs_the_cli_identity(router: LockedRouter) -> None:
    """``fleet netem show`` against a locked-down relay: the ``cli`` identity is answered; without
    credentials it cannot connect (exit 2, one line); a robot's identity may not ask."""
    relay = router.sup.start("relay", "netem", ["--scenario", "paper-n3", "--connect", router.endpoint,
                                                "--prefix", router.prefix, *router.lock.args_for("relay")])
    watcher = router.session("cli")
    try:
        heard = Heard(watcher, router)
        assert heard.wait(lambda h: router.key("alive/relay") in h.tokens), relay.tail()
    finally:
        watcher.close()
    conn = ["--connect", router.endpoint, "--prefix", router.prefix]
    show = run_cli("netem", "show", "--json", *conn, "--credentials", str(router.lock.files["cli"]))
    assert show.returncode == 0, show.stderr
    assert json.loads(show.stdout)["default"]["drop"] == 0.0
    bare = run_cli("netem", "set", "--drop", "0.3", *conn, "--connect-timeout", "0")
    assert bare.returncode == 2 and "cannot reach a Zenoh router" in bare.stderr
    assert "Traceback" not in bare.stderr and len(bare.stderr.strip().splitlines()) == 1
    robot = run_cli("netem", "set", "--drop", "0.3", *conn, "--credentials", str(router.lock.files["robot-1"]))
    assert robot.returncode == 2 and "no relay answered" in robot.stderr
    again = run_cli("netem", "show", "--json", *conn, "--credentials", str(router.lock.files["cli"]))
    assert json.loads(again.stdout)["default"]["drop"] == 0.0  # the robot's change never arrived


def run_cli(*args: str):
    import subprocess
    return subprocess.run(fleet_argv(*args), capture_output=True, text=True, timeout=120)


@given(st.integers(1, 500), st.integers(1, 500), st.sampled_from(keys.robot_puts() + keys.NOT_BY_ROBOTS))
def test_no_robot_rule_names_another_robots_key(me: int, other: int, pattern: str) -> None:
    """The ACL's invariant: robot ``me`` is allowed no key of robot ``other`` (nor the relay's)."""
    allowed = {k for r in component_rules("asf/x", f"robot-{me}") for k in r["key_exprs"]}
    key = keys.full("asf/x", keys.robot_key(pattern, other))
    assert (key in allowed) == (other == me and pattern not in keys.NOT_BY_ROBOTS)
    assert all("*" not in k for k in allowed)  # concrete keys: nothing a wildcard could widen


def test_the_acl_denies_by_default_and_names_every_subject() -> None:
    acl = access_control("asf/x", [])
    assert acl["enabled"] and acl["default_permission"] == "deny"
    lock_rules = {r["id"] for r in access_control("asf/x", [])["rules"]}
    assert lock_rules == {"read", "forward"}  # nothing may be put without a subject's own rule


# --- whole fleets -----------------------------------------------------------------------------
RUN = ["--scenario", "paper-n3", "--drop", "0.2", "--seed", "5"]
COMPARED = ("arrived", "ticks", "sum_of_costs", "packets_dropped", "shield_overrides")


def sim_result() -> dict:
    """``fleet sim`` with RUN's options (its ``--tick-s`` 1 s is the relay's deadline)."""
    import argparse

    from fleet.mission.options import add_scenario_args, network_from_args, scenario_from_args
    from fleet.mission.results import default_max_ticks
    from fleet.runtime.sim import FleetSim
    p = argparse.ArgumentParser()
    add_scenario_args(p)
    a = p.parse_args(RUN)
    sc = scenario_from_args(a)
    res = FleetSim(sc, a.shield, network_from_args(a, sc, deadline_s=1.0), a.seed,
                   completeness=a.completeness).run(default_max_ticks(sc))
    return {k: res.summary()[k] for k in COMPARED}


def make_test_certs(out: Path, routers: tuple[str, ...] = ("router",), sans: tuple[str, ...] = ()) -> Path:
    from fleet.runtime.pki import DEFAULT_SANS, CertPlan, component_names, make_certs
    make_certs(out, CertPlan(routers, component_names(3), (*DEFAULT_SANS, *sans)))
    return out


def verify(mcap: Path) -> None:
    r = run_cli("verify", str(mcap))
    assert r.returncode == 0, r.stdout + r.stderr


@pytest.mark.parametrize("bus", ["usrpwd", "tls"])
def test_a_whole_fleet_runs_on_the_locked_down_bus(bus: str, tmp_path: Path) -> None:
    prefix, mcap = new_prefix("lockrun"), tmp_path / "run.mcap"
    tls = ["--tls-dir", str(make_test_certs(tmp_path / "certs"))] if bus == "tls" else []
    r = run_fleet(["run", *RUN, "--world", "kinematic", "--prefix", prefix, "--json", "--record", str(mcap), *tls])
    assert r.returncode == 0 and r.summary is not None, r.stderr
    s = r.summary
    assert s["bus"] == bus and s["collisions"] == 0
    assert {k: s[k] for k in COMPARED} == sim_result()
    assert set(s["pids"]) == {"router", "recorder", "world", "relay", *ROBOTS}
    verify(mcap)
    assert alive_pids(list(s["pids"].values())) == [] and processes_mentioning(prefix) == []


# --- two sites joined over mutual TLS ---------------------------------------------------------
class Sites:
    """Two sites, A (the robots) and B (the world, the relay, the recorder): their routers'
    addresses and the argv prefix that runs a process at each (``ip netns exec NS`` or nothing)."""

    def __init__(self, addr_a: str, addr_b: str, run_a: list[str], run_b: list[str]) -> None:
        self.addr = {"a": addr_a, "b": addr_b}
        self.run = {"a": run_a, "b": run_b}


def _ip(*args: str) -> int:
    import subprocess
    return subprocess.run(["ip", *args], capture_output=True, timeout=30).returncode


def _netns_sites(tag: str) -> Iterator[Sites]:
    import secrets
    a, b = f"asf{tag}a", f"asf{tag}b"
    net = f"10.{100 + secrets.randbelow(100)}.{secrets.randbelow(250)}"
    try:
        steps = [("netns", "add", a), ("netns", "add", b),
                 ("link", "add", f"{a}v", "type", "veth", "peer", "name", f"{b}v"),
                 ("link", "set", f"{a}v", "netns", a), ("link", "set", f"{b}v", "netns", b),
                 ("-n", a, "addr", "add", f"{net}.1/24", "dev", f"{a}v"),
                 ("-n", b, "addr", "add", f"{net}.2/24", "dev", f"{b}v"),
                 *[("-n", ns, "link", "set", dev, "up") for ns in (a, b) for dev in ("lo", f"{ns}v")]]
        for step in steps:
            if _ip(*step) != 0:
                pytest.skip(f"ip netns is not available here (ip {' '.join(step)} failed)")
        yield Sites(f"{net}.1", f"{net}.2", ["ip", "netns", "exec", a], ["ip", "netns", "exec", b])
    finally:
        for ns in (a, b):
            _ip("netns", "del", ns)  # removes the veth pair with it


@pytest.fixture(params=["netns", "loopback"])
def sites(request) -> Iterator[Sites]:
    if request.param == "loopback":
        yield Sites("127.0.0.1", "127.0.0.2", [], [])
        return
    import secrets
    yield from _netns_sites(secrets.token_hex(2))


class Fleet:
    """Processes started at a site, each a ``fleet.runtime.lifeline`` child in its own process
    group (the supervisor's bookkeeping: stop, grace, SIGKILL, process-group kill)."""

    def __init__(self, tmp: Path, sites: Sites) -> None:
        self.sup, self.sites, self.tmp = Supervisor(log_dir=tmp), sites, tmp

    def start(self, site: str, name: str, module: str, args: list[str], stdout: int | None = None):
        import os
        import subprocess
        import sys

        from fleet.runtime.supervisor import Child
        from fleet.wire.bus import PARENT_ENV
        argv = [*self.sites.run[site], sys.executable, "-m", "fleet.runtime.lifeline", module, *args]
        log = self.tmp / f"{name}.log"
        env = dict(os.environ, **{PARENT_ENV: str(os.getpid()), "PYTHONUNBUFFERED": "1"})
        with open(log, "wb") as err:
            p = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=stdout, stderr=err, env=env,
                                 start_new_session=True, close_fds=True)
        child = self.sup.children[name] = Child(name, argv, p, log)
        return child

    def stop(self) -> None:
        self.sup.stop(list(self.sup.children), clean_s=0.0, grace_s=2.0)


def test_one_fleet_across_two_routers_joined_over_mutual_tls(sites: Sites, tmp_path: Path) -> None:
    import subprocess

    from fleet.runtime.credentials import tls_lockdown
    certs = make_test_certs(tmp_path / "certs", ("router", "router-a", "router-b"),
                            (f"IP:{sites.addr['a']}", f"IP:{sites.addr['b']}"))
    prefix = new_prefix("sites")
    names = [*ROBOTS, "world", "relay", "recorder", "supervisor", "cli"]
    ep = {s: f"tls/{sites.addr[s]}:{free_port()}" for s in ("a", "b")}
    fleet = Fleet(tmp_path, sites)
    mcap = tmp_path / "two-sites.mcap"
    try:
        for s, other in (("a", []), ("b", ["--connect", ep["a"]])):
            out = tmp_path / f"site-{s}"
            out.mkdir()
            lock = tls_lockdown(certs, out, prefix, names, router=f"router-{s}")
            r = fleet.start(s, f"router-{s}", "fleet.runtime.router",
                            ["--listen", ep[s], *other, *lock.router_args], stdout=subprocess.PIPE)
            fleet.sup.wait_line(r, "listening on", GUARD_S)
        conn = {s: [*RUN, "--connect", ep[s], "--prefix", prefix] for s in ("a", "b")}
        cred = {n: ["--credentials", str(certs / f"{n}.json")] for n in names}
        fleet.start("b", "recorder", "recordings", ["record", *conn["b"], "--out", str(mcap), *cred["recorder"]])
        world = fleet.start("b", "world", "world_sim", [*conn["b"], "--world", "kinematic", "--json",
                                                        "--wait-for", "recorder", *cred["world"]],
                            stdout=subprocess.PIPE)
        fleet.start("b", "relay", "netem", [*conn["b"], *cred["relay"]])
        for i, n in enumerate(ROBOTS, 1):
            fleet.start("a", n, "robot_agent", [*conn["a"], "--id", str(i), *cred[n]])
        out, _ = world.popen.communicate(timeout=GUARD_S * 4)
        assert world.popen.returncode == 0, world.tail(20)
        for n in ("relay", "recorder", *ROBOTS):  # the world's Control(stop) ends every other one
            assert fleet.sup.children[n].popen.wait(timeout=GUARD_S) == 0, fleet.sup.children[n].tail()
    finally:
        fleet.stop()
    s = json.loads(out.strip().splitlines()[-1])
    assert s["collisions"] == 0
    assert {k: s[k] for k in COMPARED} == sim_result()  # what one router gives (tested above)
    verify(mcap)
    assert alive_pids(list(fleet.sup.pids().values())) == [] and processes_mentioning(prefix) == []


def test_the_static_put_tables_agree_with_the_acl() -> None:
    """``keys.PUTS``/``ROBOT_PUTS`` (what fleet.wire.auth checks) are what the ACL allows: a key
    constant named after the tables in keys.py would be missing from them."""
    assert keys.ROBOT_PUTS == keys.robot_puts()
    assert keys.PUTS == {c: keys.puts_of(c) for c in keys.PUTS}
    assert set(keys.all_keys()) <= set(keys.every_put())  # every key has a component that puts it


@pytest.mark.parametrize("extra, field", [
    (["--open-bus", "--tls-dir", "."], "--open-bus"),
    (["--tls-dir", "/nonexistent/certs"], "--tls-dir"),
    (["--tls-dir", "CERTS", "--listen", "tcp/127.0.0.1:7449"], "--listen"),
    (["--tls-dir", "CERTS", "--scenario", "paper-n4"], "robot-4"),
])
def test_bad_lockdown_options_exit_2_with_one_line(tmp_path: Path, extra: list[str], field: str) -> None:
    certs = make_test_certs(tmp_path / "certs")  # robot-1..3 only
    r = run_cli("run", "--world", "kinematic", *[str(certs) if a == "CERTS" else a for a in extra])
    assert r.returncode == 2 and field in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
