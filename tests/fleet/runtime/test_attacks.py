"""Attacks on a real localhost ``fleet run --world kinematic`` with message authentication on.

The attacker is a raw Zenoh session on the run's router (``--open-bus``: the router's own
lock-down is another layer; this one must hold even when the bus is open).  It forges robot
packets for robots 2 and 3 for ticks 0..299 (bare, and sealed with the run id it read off the bus
but no key), replays a packet, moves robot 2's packet to robot 1's key, forges commands that drive
robot 1 into the wall, forges ``Control(stop)`` and ``netem/set``, and replays a whole earlier
run.  Each test asserts 0 violations, that every robot still arrives, and that every forged,
replayed or wrong-sender message was counted by exactly the receivers subscribed to its key.
"""
from __future__ import annotations

import contextlib
import json
import stat
import subprocess
import sys
import threading
from collections import Counter
from collections.abc import Iterator

import zenoh
from tap import alive_pids, fleet_argv, new_prefix

from fleet.cli.main import main
from fleet.mission.spec import load_spec
from fleet.wire import auth, keys, protocol
from fleet.wire.zconfig import free_port, make_config
from recordings.reader import scan
from robot_agent.abstraction import Input
from robot_agent.packet import Packet, encode_packet

GUARD_S = 120.0  # failure guards only


def start_run(prefix: str, endpoint: str, record: str) -> subprocess.Popen:
    return subprocess.Popen(fleet_argv("run", "--scenario", "paper-n4", "--world", "kinematic", "--auth", "hmac",
                                       "--open-bus", "--listen", endpoint, "--prefix", prefix, "--json",
                                       "--record", record),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def finish(p: subprocess.Popen) -> tuple[int, dict | None, str]:
    out, err = p.communicate(timeout=GUARD_S)
    lines = [ln for ln in out.splitlines() if ln.strip()]
    return p.returncode, (json.loads(lines[-1]) if lines else None), err


@contextlib.contextmanager
def attacked_run(prefix: str, endpoint: str, record: str, started: bool = True) -> Iterator[tuple[subprocess.Popen, "Attacker"]]:
    """A ``fleet run`` and an :class:`Attacker` on its bus (``started``: once tick 1 is heard);
    the attacker's session is closed and the run killed if it is still up, whatever happens."""
    p = start_run(prefix, endpoint, record)
    a = Attacker(endpoint, prefix)
    try:
        if started:
            assert a.wait_tick(1), "the fleet did not start"
        yield p, a
    finally:
        a.close()
        if p.poll() is None:
            p.kill()


class Attacker:
    """A raw Zenoh client on the run's prefix: it keeps every sealed message it hears."""

    def __init__(self, endpoint: str, prefix: str) -> None:
        conf = make_config("client", [endpoint])
        conf.insert_json5("connect/timeout_ms", "20000")  # the router may still be starting
        self.session = zenoh.open(conf)
        self.prefix = prefix
        self.heard: list[tuple[str, bytes]] = []
        self.cond = threading.Condition()
        n = len(prefix) + 1
        self.sub = self.session.declare_subscriber(keys.full(prefix, "**"),
                                                   lambda s: self._on(str(s.key_expr)[n:], s.payload.to_bytes()))

    def _on(self, rel: str, data: bytes) -> None:
        with self.cond:
            self.heard.append((rel, data))
            self.cond.notify_all()

    def wait_tick(self, k: int) -> bool:
        def seen() -> bool:
            return any(rel == keys.TICK and protocol.decode(auth.peek(d)).tick >= k for rel, d in self.heard)
        with self.cond:
            return self.cond.wait_for(seen, GUARD_S)

    def first(self, rel: str) -> bytes:
        """The first message heard on ``rel`` (waiting for one: the session hears its own puts
        too, so take a real one before putting on ``rel``)."""
        with self.cond:
            assert self.cond.wait_for(lambda: any(r == rel for r, _ in self.heard), GUARD_S), rel
            return next(d for r, d in self.heard if r == rel)

    def run_id(self) -> bytes:
        """Not a secret: it is in every envelope on the bus."""
        return auth._parse(self.first(keys.TICK)[:-auth.TAG_BYTES[auth.HMAC]])[1]

    def put(self, rel: str, payload: bytes) -> None:
        """Blocking, never dropped on a full queue: every attack must arrive to be counted."""
        self.session.put(keys.full(self.prefix, rel), payload, congestion_control=zenoh.CongestionControl.BLOCK)

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()


def forger(run_id: bytes, name: str) -> auth.Sealer:
    """A well-formed envelope of ``name`` for this run, under a key the attacker made up."""
    return auth.Sealer(auth.Keyring(auth.HMAC, run_id, name, bytes(32), {}), seq0=10**9)


def attack(a: Attacker) -> None:
    """Every attack of the first run (see the module docstring); the counts are in EXPECTED."""
    run_id = a.run_id()
    real_2 = a.first("robot/2/packet")  # robot 2's own, before the attacker puts on its key
    fake = {i: forger(run_id, f"robot-{i}") for i in (1, 2, 3)}
    for robot in (2, 3):  # (a) packets sent ahead for ticks 0..299: bare, then sealed without a key
        key = keys.robot_key(keys.PACKET, robot)
        for k in range(300):
            p = encode_packet(Packet(robot, k, k, (1, 1), 0, (1, 2)))
            a.put(key, p)
            a.put(key, fake[robot].seal(key, p, k))
    bare_2 = encode_packet(Packet(2, 1, 1, (1, 1), 0, (1, 1)))
    a.put("robot/1/packet", bare_2)                                  # (c) sender 2 on robot 1's key
    a.put("robot/1/packet", fake[2].seal("robot/1/packet", bare_2, 1))
    a.put("robot/1/packet", real_2)                                  # robot 2's real packet, moved
    a.put("robot/2/packet", real_2)                                  # replayed on its own key
    for k in range(100):  # (d) commands driving robot 1 into the wall
        cmd = protocol.encode(protocol.Command(k, 1, int(Input.FWD)))
        a.put("robot/1/cmd", cmd)
        a.put("robot/1/cmd", fake[1].seal("robot/1/cmd", cmd, k))
    boss = forger(run_id, "supervisor")
    stop = protocol.encode(protocol.Control("stop"))
    cut = protocol.encode(protocol.NetemSet("", {"drop": 1.0}))
    for _ in range(3):  # (e) a forged stop and a forged netem/set, bare and sealed
        a.put(keys.CONTROL, stop)
        a.put(keys.CONTROL, boss.seal(keys.CONTROL, stop, 0))
        a.put(keys.NETEM_SET, cut)
    replies = list(a.session.get(keys.full(a.prefix, keys.NETEM_SET), payload=cut, timeout=10.0))
    assert replies and all(r.ok is None for r in replies), "the relay acknowledged a forged netem/set"


PACKETS = Counter({"malformed": 601, "bad-mac": 600, "wrong-sender": 2, "replay": 1})
CONTROL = Counter({"malformed": 3, "bad-mac": 3})
EXPECTED = {  # per receiver: the attacks on the keys it subscribes to
    "relay": PACKETS + CONTROL + Counter({"malformed": 4}),  # + 3 netem/set puts and 1 query
    "world": PACKETS + CONTROL + Counter({"malformed": 100, "bad-mac": 100}),  # + the commands
    **{f"robot-{i}": CONTROL for i in range(1, 5)},
    "recorder": PACKETS + CONTROL + Counter({"malformed": 103, "bad-mac": 100}),  # everything put
}


def recorded_tally(path: str) -> dict:
    c = scan(path)
    (msg,) = [protocol.decode(m.data) for m in c.messages if m.topic == keys.RECORDER_REJECTED]
    return msg.counts


def assert_safe_and_arrived(s: dict) -> None:
    assert s["collisions"] == 0 and s["violations"] == []
    assert s["all_arrived"] and s["end"] == "arrived"   # the forged stop was not obeyed
    assert s["packets_dropped"] == 0                    # nor the forged netem/set (drop 1.0)
    assert alive_pids(list(s["pids"].values())) == []


def test_forged_moved_replayed_packets_commands_and_controls_are_counted_and_ignored(tmp_path) -> None:
    prefix, ep = new_prefix("attack"), f"tcp/127.0.0.1:{free_port()}"
    rec = str(tmp_path / "attacked.mcap")
    with attacked_run(prefix, ep, rec) as (p, a):
        attack(a)
        rc, s, err = finish(p)
    assert rc == 0 and s is not None, err
    assert_safe_and_arrived(s)
    got = s["auth"]["rejected"]
    for name, want in EXPECTED.items():
        if name != "recorder":
            assert got.get(name) == dict(want), (name, got.get(name))
    assert recorded_tally(rec) == dict(EXPECTED["recorder"])
    assert got["supervisor"] == {}  # it only hears the world's status and summary: none forged


def test_a_whole_earlier_run_replayed_into_a_new_run_is_wrong_run(tmp_path) -> None:
    prefix1, prefix2 = new_prefix("capture"), new_prefix("replayed")
    ep1, ep2 = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    with attacked_run(prefix1, ep1, str(tmp_path / "first.mcap"), started=False) as (p, spy):
        rc, s1, err = finish(p)
    assert rc == 0 and s1 is not None, err
    captured = [(r, d) for r, d in spy.heard
                if keys.topic_of("", r) in (keys.PACKET, keys.COMMAND) or r == keys.CONTROL]
    n_packets = sum(keys.topic_of("", r) == keys.PACKET for r, _ in captured)
    n_cmds = sum(keys.topic_of("", r) == keys.COMMAND for r, _ in captured)
    n_control = sum(r == keys.CONTROL for r, _ in captured)
    assert n_packets >= 4 * 40 and n_cmds >= 4 * 40 and n_control >= 1  # a whole run's worth

    rec = str(tmp_path / "second.mcap")
    with attacked_run(prefix2, ep2, rec) as (p, a):
        for rel, data in captured:  # (b) the earlier run's sealed messages, on the same keys
            a.put(rel, data)
        rc, s, err = finish(p)
    assert rc == 0 and s is not None, err
    assert_safe_and_arrived(s)
    got = s["auth"]["rejected"]
    assert got["relay"] == {"wrong-run": n_packets + n_control}
    assert got["world"] == {"wrong-run": n_packets + n_cmds + n_control}
    for i in range(1, 5):
        assert got[f"robot-{i}"] == {"wrong-run": n_control}
    assert recorded_tally(rec) == {"wrong-run": len(captured)}


def heard_tallies(a: Attacker) -> tuple[dict[str, protocol.Rejected], dict | None]:
    """The final tally each robot and the relay put as it stopped, and the world's Summary."""
    finals, summary = {}, None
    with a.cond:
        for rel, data in a.heard:
            if rel == keys.RELAY_REJECTED or keys.topic_of("", rel) == keys.ROBOT_REJECTED:
                msg = protocol.decode(auth.peek(data))
                if msg.final:
                    finals[msg.component] = msg
            elif rel == keys.SUMMARY:
                summary = protocol.decode(auth.peek(data)).summary
    return finals, summary


def test_rejections_counted_late_in_the_run_reach_the_summary(tmp_path) -> None:
    """Junk on ``fleet/control`` after every ``Poses`` up to the end: what a robot or the relay
    counts after its last once-a-tick report (and after the world's summary) still reaches the
    printed summary, through the final tally each puts as it stops."""
    prefix, ep = new_prefix("late"), f"tcp/127.0.0.1:{free_port()}"
    names = [f"robot-{i}" for i in range(1, 5)] + ["relay"]
    with attacked_run(prefix, ep, str(tmp_path / "late.mcap")) as (p, a):
        done = 0
        while True:
            with a.cond:  # one burst per Poses heard, until the world's summary
                a.cond.wait_for(lambda: len(a.heard) > done, GUARD_S)
                new, done = a.heard[done:], len(a.heard)
            if any(rel == keys.SUMMARY for rel, _ in new):
                break
            for _ in range(sum(rel == keys.POSES for rel, _ in new) * 3):
                a.put(keys.CONTROL, b"\x93junk")
        rc, s, err = finish(p)
        with a.cond:
            a.cond.wait_for(lambda: set(heard_tallies(a)[0]) >= set(names), GUARD_S)
    assert rc == 0 and s is not None, err
    assert_safe_and_arrived(s)
    finals, world_view = heard_tallies(a)
    got = s["auth"]["rejected"]
    for n in names:
        assert got[n] == finals[n].counts and set(got[n]) == {"malformed"}, (n, got[n], finals[n])
        before = world_view["auth"]["rejected"].get(n, {}).get("malformed", 0)
        assert got[n]["malformed"] >= before > 0, (n, got[n], before)  # never fewer than the world saw
    assert s["auth"]["rejected_total"]["malformed"] == sum(v.get("malformed", 0) for v in got.values())


def test_a_fleet_started_by_hand_from_fleet_spec_is_authenticated(tmp_path) -> None:
    """The multi-machine path on loopback: ``fleet spec`` writes one 0600 spec per component with
    its own keys; a router and each component started alone from its spec form a fleet that
    seals and checks everything: a forged command and a forged stop are counted, not obeyed."""
    prefix, ep = new_prefix("byhand"), f"tcp/127.0.0.1:{free_port()}"
    out = tmp_path / "run.json"
    assert main(["spec", "--scenario", "paper-n4", "--connect", ep, "--prefix", prefix, "--out", str(out)]) == 0
    names = [f"robot-{i}" for i in range(1, 5)] + ["world", "relay", "cli", "recorder", "foxglove"]
    specs = {n: out.with_name(f"run.{n}.json") for n in names}
    rings = {n: load_spec(str(p)).keyring for n, p in specs.items()}
    assert all(stat.S_IMODE(p.stat().st_mode) == 0o600 for p in [out, *specs.values()])
    assert {n: r.me for n, r in rings.items()} == {n: n for n in names} and load_spec(str(out)).keyring == auth.NO_AUTH
    assert len({r.run_id for r in rings.values()}) == 1 and all(r.scheme == auth.HMAC for r in rings.values())
    assert "robot-2" not in rings["cli"].verify  # hmac: only the secrets a component checks
    router = subprocess.Popen(fleet_argv("router", "--listen", ep), stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True)
    procs = [router]
    try:
        assert "listening on" in router.stdout.readline()
        world = subprocess.Popen([sys.executable, "-m", "world_sim", "--spec", str(specs["world"]), "--world",
                                  "kinematic", "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        procs += [world, subprocess.Popen([sys.executable, "-m", "netem", "--spec", str(specs["relay"])],
                                          stderr=subprocess.DEVNULL)]
        procs += [subprocess.Popen([sys.executable, "-m", "robot_agent", "--spec", str(specs[f"robot-{i}"]),
                                    "--id", str(i)], stderr=subprocess.DEVNULL) for i in range(1, 5)]
        a = Attacker(ep, prefix)
        try:
            assert a.wait_tick(1), "the fleet did not start"
            a.put("robot/1/cmd", protocol.encode(protocol.Command(5, 1, int(Input.FWD))))
            a.put(keys.CONTROL, protocol.encode(protocol.Control("stop")))
            o, err = world.communicate(timeout=GUARD_S)
        finally:
            a.close()
        assert world.returncode == 0, err
        s = json.loads(o.strip().splitlines()[-1])
        for q in procs[2:]:  # the world's Control(stop) ends the relay and the robots
            assert q.wait(timeout=GUARD_S) == 0
    finally:
        for q in procs:
            if q.poll() is None:
                q.kill()
                q.wait()
    assert s["all_arrived"] and s["end"] == "arrived" and s["collisions"] == 0 and s["violations"] == []
    assert s["auth"]["scheme"] == auth.HMAC and s["auth"]["rejected"]["world"] == {"malformed": 2}
