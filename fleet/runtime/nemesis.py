"""A Jepsen-style nemesis for ``fleet run``: seeded faults and an attacker on the bus, then a verdict.

What: :func:`plan` turns a seed into a schedule (``random.Random(seed)``) of faults and attack
bursts, each at a world tick: SIGKILL of a robot, the relay, the recorder or the router (``fleet
run --restart on-failure`` restarts it), SIGSTOP of a robot until the world lists it halted (then
SIGCONT: it asks to rejoin), and SIGTERM of a robot (a clean stop, which ``on-failure`` does not
restart, as OTP's transient children: halted for good).  The world is never touched: it is the one
fatal component by design.  Each burst is one kind of attack message on one key: ``forged`` (this
run's id, the key's owner, a made-up MAC key), ``unsigned`` (a bare message), ``replay`` (a sealed
message heard earlier in this run), ``previous-run`` (one heard in an earlier run), ``wrong-sender``
(sealed as a component that does not own the key), ``wrong-typed`` (fields of the wrong types,
bare or sealed) and ``oversized`` (9 MiB, over every decoder's limit).

:class:`Nemesis` runs one ``fleet run --world kinematic --completeness reach --restart on-failure
--record`` with an observer (the ``cli`` identity: the world waits for its token, ``--wait-for
cli``, so it sees every tick) and an attacker session.  The attacker either holds robot K's Zenoh
identity (``insider``: a compromised robot on a locked-down bus, mutual TLS with certificates of
``fleet certs``; the router's ACL confines it to ``robot/K/*``) or is a stranger on ``--open-bus``
(only the payload authentication stops it).  Steps run in tick order and one at a time: after a
kill the nemesis waits for the component's liveliness token to come back, so every attack message
lands on a live receiver, and the expected tally of each receiver is exact: per reason, the
messages put on the keys it subscribes to since its last incarnation started (a replay of a
message sent before that incarnation is only an allowance: it never saw the original).

The verdict (:class:`Report`): faults per kind, attacks per kind, rejected counts per reason,
restarts, ticks lost in the recording beyond the recorder's restarts, ticks to detect each fault
(kill or freeze of a robot -> the tick it is halted from; relay, recorder, router -> the tick the
supervisor noticed), violations, arrivals.  Every wait is on a tick, a token or a process, with a
guard timeout; nothing is timed by the wall clock.
"""
from __future__ import annotations

import json
import os
import random
import secrets
import signal
import subprocess
import threading
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import zenoh

from fleet.runtime.launch import fleet_argv, new_prefix, run_fleet
from fleet.wire import auth, keys, protocol
from fleet.wire.zconfig import PUT_LOCKSTEP, free_port, make_config
from recordings.reader import scan_file, segments
from robot_agent.packet import Packet, encode_packet

GUARD_S = 180.0            # failure guards only: the machine is shared and slow
FAULTS = ("kill", "freeze", "term")
ATTACKS = ("forged", "unsigned", "replay", "previous-run", "wrong-sender", "wrong-typed", "oversized")
SERVICES = ("relay", "recorder", "router")
OVERSIZED_BYTES = 9 << 20  # over protocol.MAX_MESSAGE_BYTES (8 MiB) and the packet limit (1 MiB)
OBSERVER = "cli"           # the observer's identity and token (the world waits for it)
PREVIOUS_SCENARIO = "paper-n3"  # the earlier run whose messages are replayed (robots 1..3)


# --- the schedule (pure) ------------------------------------------------------------------------

@dataclass(frozen=True)
class FaultStep:
    """At world tick ``tick``: ``kind`` (kill | freeze | term) of component ``target``."""

    tick: int
    kind: str
    target: str


@dataclass(frozen=True)
class AttackStep:
    """At world tick ``tick``: ``count`` attack messages of ``kind`` on the relative ``key``."""

    tick: int
    kind: str
    key: str
    count: int


Step = FaultStep | AttackStep


def own_keys(robot: int) -> list[str]:
    """The keys robot ``robot`` may put on that a receiver checks (its ACL lets it put there)."""
    return [keys.robot_key(k, robot) for k in (keys.PACKET, keys.COMMAND, keys.REJOIN, keys.WITHHELD)]


def attack_keys(robots: Sequence[int]) -> list[str]:
    """Every key the attacker aims at: each robot's keys and inbox, the world's, the relay's, control."""
    out = [k for r in robots for k in (*own_keys(r), keys.robot_key(keys.DELIVERED, r))]
    return out + [keys.TICK, keys.POSES, keys.MISSED, keys.DELIVERY, keys.CONTROL, keys.NETEM_SET]


def _pick_fault(rng: random.Random, robots: Sequence[int], kills: Counter, gone: set[str]) -> FaultStep | None:
    """One fault: a robot (kill 1/2, freeze 1/3, term 1/6) or a service (kill); at most two kills
    of a component (the restart limit is 3 in the window) and nothing for a robot stopped for good."""
    for _ in range(20):
        if rng.random() < 0.6:
            target = f"robot-{rng.choice(list(robots))}"
            kind = rng.choices(FAULTS, weights=(3, 2, 1))[0]
        else:
            target, kind = rng.choice(SERVICES), "kill"
        if target in gone or (kind == "kill" and kills[target] >= 2):
            continue
        kills[target] += kind == "kill"
        if kind == "term":
            gone.add(target)
        return FaultStep(0, kind, target)
    return None


def _attack_key(rng: random.Random, kind: str, robots: Sequence[int], insider: int | None,
                previous: Sequence[int]) -> str:
    """A key for a burst of ``kind``: an insider aims at its own keys 3 times in 4 (the ACL drops
    the rest); replays need keys with traffic, oversized ones keys no robot subscribes to."""
    mine = insider is not None and rng.random() < 0.75
    pool = [insider] if mine else list(robots)
    if kind == "previous-run":
        pool = [insider] if mine else list(previous)
    r = rng.choice(pool)
    if kind in ("replay", "previous-run"):
        return rng.choice([keys.robot_key(keys.PACKET, r), keys.robot_key(keys.COMMAND, r)]
                          + ([] if mine else [keys.TICK, keys.POSES, keys.DELIVERY]))
    if kind == "oversized":
        return rng.choice([keys.robot_key(keys.PACKET, r), keys.robot_key(keys.COMMAND, r)]
                          + ([] if mine else [keys.DELIVERY]))
    return rng.choice(own_keys(r) if mine else attack_keys([r]))


def plan(seed: int, robots: Sequence[int], faults: int, attacks: int, horizon: int,
         insider: int | None = None, previous: Sequence[int] = (1, 2, 3)) -> list[Step]:
    """The schedule of ``faults`` faults and about ``attacks`` attack messages (bursts of 4-12;
    at most 2 oversized ones a burst) at ticks in ``[2, horizon]``, sorted by tick."""
    rng = random.Random(seed)
    steps: list[Step] = []
    kills: Counter = Counter()
    gone: set[str] = set()
    for _ in range(faults):
        f = _pick_fault(rng, robots, kills, gone)
        if f is not None:
            steps.append(FaultStep(rng.randint(3, max(3, horizon)), f.kind, f.target))
    left = attacks
    while left > 0:
        kind = rng.choice(ATTACKS)
        n = min(left, 2 if kind == "oversized" else rng.randint(4, 12))
        steps.append(AttackStep(rng.randint(2, max(2, horizon)), kind,
                                _attack_key(rng, kind, robots, insider, previous), n))
        left -= n
    return sorted(steps, key=lambda s: (s.tick, isinstance(s, FaultStep)))


# --- who hears what (the subscriptions of world_sim.node, netem.node, robot_agent.node, recorder) --

ROBOTS, OWNER = "<robots>", "<owner>"
HEARD_BY: dict[str, tuple[str, ...]] = {  # besides the recorder, which opens everything
    keys.PACKET: ("relay", "world"), keys.COMMAND: ("world",), keys.REJOIN: ("world",),
    keys.WITHHELD: ("relay",), keys.DELIVERED: (OWNER,), keys.TICK: ("relay", ROBOTS), keys.POSES: (ROBOTS,),
    keys.MISSED: ("relay",), keys.DELIVERY: ("world",), keys.CONTROL: ("relay", "world", ROBOTS),
    keys.NETEM_SET: ("relay",)}


def receivers_of(key: str, robots: Sequence[int]) -> tuple[str, ...]:
    """The components whose gate opens a message put on the relative ``key``."""
    topic = keys.topic_of("", key)
    out: list[str] = []
    for r in HEARD_BY[topic]:
        if r == ROBOTS:
            out += [f"robot-{i}" for i in robots]
        else:
            out.append(f"robot-{key.split('/')[1]}" if r == OWNER else r)
    return (*out, keys.RECORDER)


def attackable(heard: dict[str, Any]) -> dict[str, Any]:
    """The part of ``heard`` on keys :data:`HEARD_BY` knows (what a replay may target)."""
    return {k: v for k, v in heard.items() if keys.topic_of("", k) in HEARD_BY}


def owner_of(key: str) -> str:
    """The component that rightfully seals a message on ``key`` (a forger claims to be it)."""
    topic = keys.topic_of("", key)
    if topic == keys.DELIVERED or key.startswith("relay/"):
        return auth.RELAY
    if topic.startswith("robot/"):
        return f"robot-{key.split('/')[1]}"
    return {keys.CONTROL: auth.SUPERVISOR, keys.NETEM_SET: auth.CLI}.get(key, auth.WORLD)


# --- attack messages (pure, given what was heard) -----------------------------------------------

@dataclass(frozen=True)
class Shot:
    """One attack message: where, what, the reason every receiver must count it under, and for a
    replay when its original was heard (a receiver started after that never saw it)."""

    kind: str
    key: str
    payload: bytes
    reason: str
    original_at: float | None = None


def plausible(key: str, tick: int) -> bytes:
    """A message that would do harm if obeyed: a packet claiming a cell, a command forward, a
    stop, a 100 % loss setting, a tick; the message type the key carries."""
    topic = keys.topic_of("", key)
    robot = int(key.split("/")[1]) if topic.startswith("robot/") else 1
    if topic == keys.PACKET:
        return encode_packet(Packet(robot, tick, tick, (1, 1), 0, (1, 2)))
    msg: Any = {keys.COMMAND: protocol.Command(tick, robot, 1), keys.REJOIN: protocol.Rejoin(robot, tick),
                keys.WITHHELD: protocol.Withheld(tick, robot), keys.TICK: protocol.Tick(tick),
                keys.DELIVERED: protocol.Inbox(tick, robot, ()), keys.MISSED: protocol.Missed(tick, (robot,)),
                keys.DELIVERY: protocol.Delivery(tick, ()), keys.NETEM_SET: protocol.NetemSet("", {"drop": 1.0}),
                keys.POSES: protocol.Poses(tick, ())}.get(topic, protocol.Control("stop"))
    return protocol.encode(msg)


def wrong_typed(key: str) -> bytes:
    """The message type of ``key`` with fields of the wrong types (the issue's ``tick: "x"``)."""
    topic = keys.topic_of("", key)
    if topic == keys.PACKET:
        return msgpack.packb({"v": 1, "sender": "1", "tick": "x", "cell": "nowhere"})
    name = {keys.COMMAND: "Command", keys.TICK: "Tick", keys.CONTROL: "Control"}.get(topic, "Tick")
    return msgpack.packb({"v": 1, "type": name, "tick": "x", "robot": [], "command": 7, "input": None})


def forger(run_id: bytes, name: str, rng: random.Random) -> auth.Sealer:
    """A well-formed sealer of this run for ``name`` under a key the attacker made up."""
    return auth.Sealer(auth.Keyring(auth.HMAC, run_id, name, rng.randbytes(32), {}), seq0=rng.randrange(1 << 40))


def other_sender(key: str, robots: Sequence[int]) -> str:
    """A component that may not put on ``key``: another robot for a robot key, else a robot."""
    own = owner_of(key)
    return next(f"robot-{r}" for r in (*robots, 10**6) if f"robot-{r}" != own)


def make_shots(step: AttackStep, tick: int, run_id: bytes, heard: dict[str, tuple[bytes, float]],
               previous: dict[str, bytes], robots: Sequence[int], rng: random.Random) -> list[Shot]:
    """The ``step.count`` messages of one burst; a replay of a key nothing was heard on yet
    replays the newest message heard on any key instead (so is a previous-run one)."""
    k, out = step.key, []
    heard, previous = attackable(heard), attackable(previous)
    for i in range(step.count):
        if step.kind == "forged":
            out.append(Shot("forged", k, forger(run_id, owner_of(k), rng).seal(k, plausible(k, tick + i), tick + i),
                            "bad-mac"))
        elif step.kind == "unsigned":
            out.append(Shot("unsigned", k, plausible(k, tick + i), "malformed"))
        elif step.kind == "wrong-sender":
            out.append(Shot("wrong-sender", k, forger(run_id, other_sender(k, robots), rng)
                            .seal(k, plausible(k, tick + i), tick + i), "wrong-sender"))
        elif step.kind == "wrong-typed":
            bad = wrong_typed(k)
            sealed = i % 2 == 1
            out.append(Shot("wrong-typed", k, forger(run_id, owner_of(k), rng).seal(k, bad, tick) if sealed else bad,
                            "bad-mac" if sealed else "malformed"))
        elif step.kind == "oversized":
            blob = rng.randbytes(OVERSIZED_BYTES)
            sealed = i % 2 == 1
            out.append(Shot("oversized", k, forger(run_id, owner_of(k), rng).seal(k, blob, tick) if sealed else blob,
                            "bad-mac" if sealed else "malformed"))
        else:
            out.append(_replay(step.kind, k, heard, previous))
    return out


def _replay(kind: str, key: str, heard: dict[str, tuple[bytes, float]], previous: dict[str, bytes]) -> Shot:
    """The newest sealed message heard on ``key`` (this run or the previous one), put again."""
    if kind == "previous-run":
        rel = key if key in previous else max(previous)
        return Shot(kind, rel, previous[rel], "wrong-run")
    rel = key if key in heard else max(heard, key=lambda r: heard[r][1])
    data, at = heard[rel]
    return Shot(kind, rel, data, "replay", at)


# --- the expected tallies ----------------------------------------------------------------------

@dataclass
class Ledger:
    """What each receiver must have counted: ``exact`` per reason, plus an ``allowance`` (replays
    of messages sent before its current incarnation: it may have accepted them as fresh)."""

    exact: dict[str, Counter] = field(default_factory=dict)
    allowance: dict[str, Counter] = field(default_factory=dict)
    past: dict[str, Counter] = field(default_factory=dict)  # what earlier incarnations were sent
    denied: int = 0   # shots the router's ACL must drop (an insider off its own keys)

    def add(self, shot: Shot, receivers: Sequence[str], born: dict[str, float]) -> None:
        for r in receivers:
            maybe = shot.original_at is not None and shot.original_at < born.get(r, 0.0)
            (self.allowance if maybe else self.exact).setdefault(r, Counter())[shot.reason] += 1

    def forget(self, receiver: str) -> None:
        """A new incarnation of ``receiver`` counts from zero."""
        past = self.past.setdefault(receiver, Counter())
        past.update(self.exact.pop(receiver, Counter()))
        past.update(self.allowance.pop(receiver, Counter()))

    def check(self, receiver: str, got: dict[str, int], bound_only: bool = False) -> str | None:
        """None when ``got`` is the exact tally of the current incarnation (within the allowance),
        else what differs.  A receiver whose current incarnation was sent nothing may still show
        its predecessor's last report, and one stopped for good (``bound_only``) may not have
        reported its last tick: those are only bounded by what they were sent."""
        lo, extra = self.exact.get(receiver, Counter()), self.allowance.get(receiver, Counter())
        if bound_only or (not lo and not extra and receiver in self.past):
            lo, extra = Counter(), lo + extra + self.past.get(receiver, Counter())
        for why in sorted(set(lo) | set(extra) | set(got)):
            if not lo[why] <= got.get(why, 0) <= lo[why] + extra[why]:
                return f"{receiver}: {why} counted {got.get(why, 0)}, expected {lo[why]}" + (
                    f"..{lo[why] + extra[why]}" if extra[why] else "")
        return None


# --- the bus sessions ----------------------------------------------------------------------------

class Client:
    """A Zenoh client on the run: it keeps the newest sealed message per key (what an attacker can
    replay), the world's ``Tick``s and ``Status``, and the liveliness tokens (with the time each
    came up); optionally it holds a token itself."""

    def __init__(self, endpoint: str, prefix: str, credentials: str | None, token: str | None = None) -> None:
        conf = make_config("client", [endpoint], credentials=credentials)
        conf.insert_json5("connect/timeout_ms", "30000")  # the router may still be starting
        self.session = zenoh.open(conf)
        self.prefix, self.cond = prefix, threading.Condition()
        self.heard: dict[str, tuple[bytes, float]] = {}
        self.ticks: list[protocol.Tick] = []
        self.status: protocol.Status | None = None
        self.alive: dict[str, float] = {}
        self._pubs: dict[str, zenoh.Publisher] = {}
        n = len(prefix) + 1
        self._subs = [self.session.declare_subscriber(keys.full(prefix, "**"),
                                                      lambda s: self._on(str(s.key_expr)[n:], s.payload.to_bytes())),
                      self.session.liveliness().declare_subscriber(keys.full(prefix, keys.ALIVE), self._alive,
                                                                   history=True)]
        self._token = (self.session.liveliness().declare_token(keys.full(prefix, keys.alive(token)))
                       if token else None)

    def _alive(self, s: zenoh.Sample) -> None:
        name = str(s.key_expr).rsplit("/", 1)[-1]
        with self.cond:
            if s.kind == zenoh.SampleKind.PUT:
                self.alive[name] = time.monotonic()
            else:
                self.alive.pop(name, None)
            self.cond.notify_all()

    def _on(self, rel: str, data: bytes) -> None:
        msg = None
        if rel in (keys.TICK, keys.STATUS):
            try:
                msg = protocol.decode(auth.peek(data) or data)
            except protocol.MessageError:
                pass
        with self.cond:
            if auth.peek(data) is not None:
                self.heard[rel] = (data, time.monotonic())
            if isinstance(msg, protocol.Tick):
                self.ticks.append(msg)
            elif isinstance(msg, protocol.Status):
                self.status = msg
            self.cond.notify_all()

    def wait(self, pred: Callable[[], bool], timeout: float = GUARD_S) -> bool:
        with self.cond:
            return self.cond.wait_for(pred, timeout)

    def last_tick(self) -> int:
        return self.ticks[-1].tick if self.ticks else -1

    def put(self, rel: str, payload: bytes) -> None:
        """Put reliably, blocking rather than dropping (so every receiver gets every shot)."""
        pub = self._pubs.get(rel)
        if pub is None:
            pub = self._pubs[rel] = self.session.declare_publisher(keys.full(self.prefix, rel), **PUT_LOCKSTEP)
        pub.put(payload)

    def close(self) -> None:
        if self._token is not None:
            self._token.undeclare()
        for p in self._pubs.values():
            p.undeclare()
        for s in self._subs:
            s.undeclare()
        self.session.close()


# --- the fleet's processes -----------------------------------------------------------------------

NEEDLES = {"relay": " netem ", "recorder": " recordings record", "router": "fleet.runtime.router",
           "world": " world_sim "}


def child_pid(parent: int, component: str) -> int | None:
    """The pid of ``fleet run``'s child running ``component`` (``/proc``: its command line)."""
    needle = NEEDLES.get(component) or f" --id {component.split('-', 1)[1]} "
    for name in os.listdir("/proc"):
        if not name.isdigit():
            continue
        try:
            with open(f"/proc/{name}/stat") as f:
                st = f.read().rsplit(")", 1)[1].split()
            with open(f"/proc/{name}/cmdline", "rb") as f:
                cmd = " " + f.read().replace(b"\0", b" ").decode(errors="replace") + " "
        except OSError:
            continue
        if int(st[1]) == parent and st[0] != "Z" and "fleet.runtime.lifeline" in cmd and needle in cmd:
            return int(name)
    return None


def make_certs(out: Path, robots: int) -> Path:
    """A CA and every component's certificate (``fleet certs``), for the locked-down bus."""
    r = run_fleet(["certs", str(out), "--robots", str(robots)], timeout=GUARD_S)
    if r.returncode != 0:
        raise RuntimeError(f"fleet certs failed: {r.stderr.strip()}")
    return out


def sim_horizon(map_name: str, robots: int, seed: int) -> int:
    """The makespan ``fleet sim`` gives the same fleet: faults and attacks go in its first 60 %."""
    r = run_fleet(["sim", "--map", map_name, "--robots", str(robots), "--seed", str(seed), "--json"],
                  timeout=GUARD_S)
    if r.summary is None:
        raise RuntimeError(f"fleet sim failed: {r.stderr.strip()}")
    return max(6, int(0.6 * (r.summary.get("makespan") or r.summary["ticks"])))


def capture_previous_run(workdir: Path) -> dict[str, bytes]:
    """A whole earlier run (``paper-n3``, open bus) as an attacker hears it: the newest sealed
    message per key, to replay into the run under attack (each is ``wrong-run`` there)."""
    prefix, ep = new_prefix("previous"), f"tcp/127.0.0.1:{free_port()}"
    p = subprocess.Popen(fleet_argv("run", "--scenario", PREVIOUS_SCENARIO, "--world", "kinematic", "--open-bus",
                                    "--listen", ep, "--prefix", prefix, "--json", "--wait-for", OBSERVER),
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=_env(workdir))
    spy = None
    try:
        spy = Client(ep, prefix, None, token=OBSERVER)
        p.wait(timeout=GUARD_S)
        with spy.cond:
            return {k: d for k, (d, _) in spy.heard.items() if keys.topic_of("", k).startswith(("robot/", "world/"))}
    finally:
        if spy is not None:
            spy.close()
        _reap(p)


def _env(workdir: Path) -> dict[str, str]:
    """``fleet run``'s environment: its log directory and run note inside ``workdir``."""
    return dict(os.environ, TMPDIR=str(workdir), FLEET_RUN_FILE=str(workdir / "current-run.json"))


def _reap(p: subprocess.Popen) -> None:
    if p.poll() is None:
        p.kill()
        p.wait(timeout=GUARD_S)


# --- one nemesis run -----------------------------------------------------------------------------

@dataclass(frozen=True)
class Options:
    """``fleet nemesis``: the fleet (a random one on ``map_name``), the seed, how many faults and
    attack messages, the bus (``open_bus``: a stranger; else an insider with robot K's identity)."""

    robots: int = 16
    seed: int = 0
    faults: int = 6
    attacks: int = 200
    open_bus: bool = False
    map_name: str = "random-32-32-20.map"
    halt_after: int = 3
    restart_window: float = 60.0
    max_ticks: int = 20000
    run_timeout: float = 3600.0   # a failure guard on the whole fleet run


@dataclass
class Injected:
    """One fault as done: at which world tick, to which pid, and (after) when it was detected."""

    kind: str
    target: str
    pid: int
    tick: int
    detected: int | None = None   # the tick the fault was acted on (halted from, or noticed)

    def as_dict(self) -> dict:
        return {"kind": self.kind, "target": self.target, "pid": self.pid, "tick": self.tick,
                "detected_tick": self.detected,
                "ticks_to_detect": None if self.detected is None else self.detected - self.tick}


class Nemesis:
    """One ``fleet run`` under the schedule (module docstring); :meth:`run` returns the :class:`Report`."""

    def __init__(self, opts: Options, workdir: Path, previous: dict[str, bytes] | None = None,
                 on_status: Callable[[protocol.Status], None] | None = None) -> None:
        self.opts, self.workdir, self.previous, self.on_status = opts, workdir, previous, on_status
        self.robots = list(range(1, opts.robots + 1))
        rng = random.Random(opts.seed)
        self.insider = None if opts.open_bus else rng.choice([r for r in self.robots if r <= 3])
        self.rng = random.Random(rng.random())
        self.ledger = Ledger()
        self.born: dict[str, float] = {}
        self.stopped: set[str] = set()     # robots stopped for good (term)
        self.injected: list[Injected] = []
        self.attacks: Counter = Counter()
        self.record = workdir / "nemesis.mcap"

    def argv(self, endpoint: str, prefix: str, certs: Path | None) -> list[str]:
        o = self.opts
        bus = ["--open-bus"] if certs is None else ["--tls-dir", str(certs)]
        return ["run", "--map", o.map_name, "--robots", str(o.robots), "--seed", str(o.seed), "--world", "kinematic",
                "--completeness", "reach", "--restart", "on-failure", "--restart-window", repr(o.restart_window),
                "--halt-after", str(o.halt_after), "--max-ticks", str(o.max_ticks), "--record", str(self.record),
                "--json", "--listen", endpoint, "--prefix", prefix, "--wait-for", OBSERVER, *bus]

    def run(self) -> "Report":
        o, wd = self.opts, self.workdir
        previous = self.previous if self.previous is not None else capture_previous_run(wd)
        steps = plan(o.seed, self.robots, o.faults, o.attacks, sim_horizon(o.map_name, o.robots, o.seed),
                     self.insider)
        certs = None if o.open_bus else make_certs(wd / "certs", o.robots)
        endpoint = f"{'tcp' if certs is None else 'tls'}/127.0.0.1:{free_port()}"
        prefix = new_prefix("nemesis")
        with open(wd / "fleet-run.out", "w") as out, open(wd / "fleet-run.err", "w") as err:
            p = subprocess.Popen(fleet_argv(*self.argv(endpoint, prefix, certs)), stdout=out, stderr=err,
                                 env=_env(wd))
        self.p, self.prefix = p, prefix
        obs = att = None
        try:
            obs = self.obs = Client(endpoint, prefix, None if certs is None else str(certs / f"{OBSERVER}.json"),
                                    token=OBSERVER)
            att = self.att = Client(endpoint, prefix, None if certs is None
                                    else str(certs / f"robot-{self.insider}.json"))
            self._go(steps, previous)
            p.wait(timeout=o.run_timeout)
        finally:
            for c in (att, obs):
                if c is not None:
                    c.close()
            _reap(p)
        return self._report(steps)

    # -- the schedule, step by step ---------------------------------------------------------------
    def _running(self) -> bool:
        return self.p.poll() is None

    def _until(self, pred: Callable[[], bool], timeout: float = GUARD_S) -> bool:
        """Wait for ``pred`` (on the observer's condition) while the run lasts; False if it ended."""
        deadline = time.monotonic() + timeout
        while self._running() and time.monotonic() < deadline:
            if self.obs.wait(pred, 0.5):
                return True
            if self.on_status and self.obs.status is not None:
                self.on_status(self.obs.status)
        return False

    def _go(self, steps: list[Step], previous: dict[str, bytes]) -> None:
        if not self._until(lambda: self.obs.last_tick() >= 1 and keys.TICK in self.obs.heard):
            return
        self.run_id = auth._parse(self.obs.heard[keys.TICK][0][:-auth.TAG_BYTES[auth.HMAC]])[1]
        for step in steps:
            if not self._until(lambda: self.obs.last_tick() >= step.tick):
                return
            if self.on_status and self.obs.status is not None:
                self.on_status(self.obs.status)
            if isinstance(step, FaultStep):
                self._fault(step)
            else:
                self._attack(step, previous)

    def _attack(self, step: AttackStep, previous: dict[str, bytes]) -> None:
        with self.att.cond:
            heard = dict(self.att.heard)
        if step.kind == "replay" and not attackable(heard) or step.kind == "previous-run" and not attackable(previous):
            return
        allowed = None if self.insider is None else set(keys.puts_of(f"robot-{self.insider}"))
        for shot in make_shots(step, self.obs.last_tick(), self.run_id, heard, previous, self.robots, self.rng):
            self.att.put(shot.key, shot.payload)
            self.attacks[shot.kind] += 1
            if allowed is not None and shot.key not in allowed:
                self.ledger.denied += 1   # the router's ACL drops it: nobody may count it
                continue
            live = [r for r in receivers_of(shot.key, self.robots) if r not in self.stopped]
            self.ledger.add(shot, live, self.born)

    def _fault(self, step: FaultStep) -> None:
        pid = child_pid(self.p.pid, step.target)
        if pid is None:
            return
        f = Injected(step.kind, step.target, pid, self.obs.last_tick())
        t = time.monotonic()
        with self.obs.cond:
            before = set(self.obs.alive)
        self.injected.append(f)
        if step.kind == "kill":
            os.kill(pid, signal.SIGKILL)
            self._after_kill(step.target, t, before, f.tick)
        elif step.kind == "freeze":
            os.kill(pid, signal.SIGSTOP)
            try:
                self._until(lambda: self._halted_from(int(step.target[6:]), f.tick) is not None)
            finally:
                os.kill(pid, signal.SIGCONT)
            self._until(lambda: step.target in self.obs.alive)
        else:
            os.kill(pid, signal.SIGTERM)
            self.stopped.add(step.target)
            self._until(lambda: step.target not in self.obs.alive)

    def _after_kill(self, target: str, t: float, before: set[str], tick: int) -> None:
        """Wait for the restarted component's token (the router: every token and two more ticks),
        so that what follows lands on live receivers; a new incarnation counts from zero."""
        if target == "router":
            self._until(lambda: self.obs.last_tick() >= tick + 2 and before <= set(self.obs.alive))
            return
        if self._until(lambda: self.obs.alive.get(target, 0.0) > t):
            self.born[target] = self.obs.alive[target]
            self.ledger.forget(target)

    def _halted_from(self, robot: int, tick: int) -> int | None:
        """The first ``k_h >= tick`` a ``Tick`` lists ``robot`` halted from (None: not yet)."""
        got = [kh for m in self.obs.ticks for r, kh in m.halted if r == robot and kh >= tick]
        return min(got) if got else None

    def _report(self, steps: list[Step]) -> "Report":
        summary = _last_json(self.workdir / "fleet-run.out")
        faults = (summary or {}).get("faults", [])
        for f in self.injected:
            if f.target.startswith("robot-") and f.kind != "term":
                f.detected = self._halted_from(int(f.target[6:]), f.tick)
            else:
                f.detected = next((x["tick"] for x in faults if x["pid"] == f.pid), None)
        return Report(self.opts, self.insider, steps, self.injected, self.attacks, self.ledger, summary,
                      self.stopped, recorded_tally(self.record), tick_gaps(self.record), verify(self.record),
                      (self.workdir / "fleet-run.err").read_text(errors="replace")[-4000:])


def _last_json(path: Path) -> dict | None:
    lines = [ln for ln in path.read_text(errors="replace").splitlines() if ln.strip()]
    try:
        return json.loads(lines[-1]) if lines else None
    except ValueError:
        return None


# --- the recording and the verdict ---------------------------------------------------------------

def recorded_tally(path: Path) -> dict[str, int] | None:
    """The recorder's own rejection tally, written last into its last segment (None: not there)."""
    got = None
    for seg in segments(path) if path.exists() else []:
        for m in scan_file(seg).messages:
            if m.topic == keys.RECORDER_REJECTED:
                got = dict(protocol.decode(m.data).counts)
    return got


def tick_gaps(path: Path) -> dict[str, Any]:
    """The world ticks missing from the recording, split into those inside a recorder restart
    (between the last tick of a segment and the first of the next) and the rest."""
    per = []
    for seg in segments(path) if path.exists() else []:
        ticks = sorted({protocol.decode(m.data).tick for m in scan_file(seg).messages if m.topic == keys.TICK})
        per.append(ticks)
    seen = sorted({k for t in per for k in t})
    if not seen:
        return {"segments": len(per), "recorded": 0, "in_restarts": [], "beyond": []}
    gaps = [(a[-1], b[0]) for a, b in zip(per, per[1:]) if a and b]
    missing = sorted(set(range(0, seen[-1] + 1)) - set(seen))
    inside = [k for k in missing if any(lo < k < hi for lo, hi in gaps)]
    return {"segments": len(per), "recorded": len(seen), "last": seen[-1], "in_restarts": inside,
            "beyond": [k for k in missing if k not in inside]}


def verify(path: Path) -> tuple[int, str]:
    """``fleet verify`` of the recording: its exit status and last lines."""
    if not path.exists():
        return (-1, "no recording")
    r = run_fleet(["verify", str(path)], timeout=GUARD_S)
    return (r.returncode, (r.stdout + r.stderr).strip()[-1500:])


@dataclass
class Report:
    """What one nemesis run did and found (see :meth:`as_dict` for the fields)."""

    opts: Options
    insider: int | None
    steps: list[Step]
    injected: list[Injected]
    attacks: Counter
    ledger: Ledger
    summary: dict | None
    stopped: set[str]
    recorder_tally: dict[str, int] | None
    gaps: dict[str, Any]
    verified: tuple[int, str]
    stderr: str = ""

    def tallies(self) -> dict[str, dict[str, int]]:
        """Every receiver's rejections per reason: the world's summary, plus the recording's."""
        got = dict(((self.summary or {}).get("auth") or {}).get("rejected", {}))
        if self.recorder_tally is not None:
            got[keys.RECORDER] = self.recorder_tally
        return got

    def mismatches(self) -> list[str]:
        """Every receiver whose tally is not what it was sent (and any tally missing)."""
        got, out = self.tallies(), []
        names = [*(f"robot-{r}" for r in range(1, self.opts.robots + 1)), "relay", "world", keys.RECORDER]
        for n in names:
            if n not in got and (self.ledger.exact.get(n) or n == keys.RECORDER):
                out.append(f"{n}: no tally")
                continue
            bad = self.ledger.check(n, got.get(n, {}), bound_only=n in self.stopped)
            if bad:
                out.append(bad)
        if got.get("supervisor"):
            out.append(f"supervisor: counted {got['supervisor']}, was sent nothing")
        return out

    def unexplained(self) -> list[dict]:
        """Deaths the nemesis did not cause (a node that died of a message, or of anything else)."""
        mine = {f.pid for f in self.injected if f.kind == "kill"}
        return [f for f in (self.summary or {}).get("faults", []) if f["pid"] not in mine]

    def unarrived(self) -> list[int]:
        """Robots not home that were not stopped for good."""
        arrived = (self.summary or {}).get("arrived", [])
        return [i + 1 for i, a in enumerate(arrived) if not a and f"robot-{i + 1}" not in self.stopped]

    @property
    def violations(self) -> int:
        return int((self.summary or {}).get("collisions", -1))

    @property
    def ok(self) -> bool:
        return (self.summary is not None and self.violations == 0 and not self.gaps["beyond"]
                and not self.mismatches() and not self.unexplained() and not self.unarrived())

    def as_dict(self) -> dict[str, Any]:
        s = self.summary or {}
        return {"robots": self.opts.robots, "seed": self.opts.seed, "bus": "open" if self.opts.open_bus else "tls",
                "attacker": "stranger" if self.insider is None else f"insider robot-{self.insider}",
                "faults": dict(Counter(f.kind for f in self.injected)), "faults_planned": sum(
                    isinstance(x, FaultStep) for x in self.steps), "injected": [f.as_dict() for f in self.injected],
                "attacks": dict(self.attacks), "attacks_total": sum(self.attacks.values()),
                "denied_by_acl": self.ledger.denied, "rejected": self.tallies(),
                "rejected_total": auth.merge_tallies(self.tallies().values()),
                "restarts": s.get("restarts"), "halts": s.get("halts"), "rejoins": s.get("rejoins"),
                "ticks": s.get("ticks"), "end": s.get("end"), "violations": self.violations,
                "arrived": sum(s.get("arrived", [])), "stopped_for_good": sorted(self.stopped),
                "unarrived": self.unarrived(), "ticks_lost_in_restarts": len(self.gaps["in_restarts"]),
                "ticks_lost_beyond": self.gaps["beyond"], "segments": self.gaps["segments"],
                "verify_status": self.verified[0], "mismatches": self.mismatches(),
                "unexplained_faults": self.unexplained(), "ok": self.ok}
