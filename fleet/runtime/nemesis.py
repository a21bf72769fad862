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
kill of the relay, the recorder or the router the nemesis waits for its liveliness token to come
back (the world waits too), so every attack message lands on a live receiver, and the expected tally of each receiver is exact: per reason, the
messages put on the keys it subscribes to (the summary's tallies span a component's restarts;
the recorder's, in its last segment, only its last incarnation).  A replay is chosen among the
messages heard so that its fate is certain at every receiver: ``replay`` where the receiver's
incarnation took the original, ``stale`` where it was (re)started after the original's tick (a
restarted gate's floor, ``fleet.wire.auth``); a replay accepted as fresh is a mismatch.  Before
a fault, every burst has landed and the target has reported it; a killed robot boots while the
schedule goes on, and only the bursts it would hear wait for it.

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
from collections import Counter, deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import msgpack
import zenoh

from fleet.mission.scenario import from_mapf, largest_component, load_map_file, resolve_mapf_file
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
LANDED_TICKS = 3           # world ticks after a burst by which every receiver has counted it
BACK_TICKS = 2             # world ticks after a restarted component's token: it has heard the world
HISTORY = 48               # sealed messages kept per key, newest first (what a replay may choose from)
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


FAULT_KINDS = (("kill", "robot"), ("kill", "relay"), ("kill", "recorder"), ("kill", "router"), ("freeze", "robot"),
               ("term", "robot"))


def _every_kind(rng: random.Random, robots: Sequence[int], faults: int, kills: Counter,
                gone: set[str]) -> list[FaultStep]:
    """With at least as many faults as kinds, one of each kind first, in a seeded order (the
    term last of all: the run then waits for that robot's rejoin in vain only at its end)."""
    if faults < len(FAULT_KINDS):
        return []
    kinds = list(FAULT_KINDS[:-1])
    rng.shuffle(kinds)
    out = []
    for kind, what in kinds + [FAULT_KINDS[-1]]:
        target = f"robot-{rng.choice([r for r in robots if f'robot-{r}' not in gone])}" if what == "robot" else what
        kills[target] += kind == "kill"
        if kind == "term":
            gone.add(target)
        out.append(FaultStep(0, kind, target))
    return out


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


def plan(seed: int, robots: Sequence[int], faults: int, attacks: int, insider: int | None = None,
         previous: Sequence[int] = (1, 2, 3)) -> list[Step]:
    """The schedule of ``faults`` faults and about ``attacks`` attack messages (bursts of 4 to
    max(12, attacks / 10); at most 2 oversized ones a burst), shuffled together.  A step's ``tick`` is its gap: a
    fault runs 1 or 2 world ticks after the step before it ended (and only once every burst
    landed), a burst 0 or 1 (so the schedule fits a mission of about 100 ticks, and keeps inside
    the run however fast the ticks go while a robot boots).  With at least six faults, each kind
    comes once (:func:`_every_kind`)."""
    rng = random.Random(seed)
    steps: list[Step] = []
    kills: Counter = Counter()
    gone: set[str] = set()
    every = _every_kind(rng, robots, faults, kills, gone)
    for f in every + [None] * (faults - len(every)):
        f = f or _pick_fault(rng, robots, kills, gone)
        if f is not None:
            steps.append(FaultStep(rng.randint(1, 2), f.kind, f.target))
    in_order = list(steps)
    left = attacks
    while left > 0:
        kind = rng.choice(ATTACKS)
        n = min(left, 2 if kind == "oversized" else rng.randint(4, max(12, attacks // 10)))
        steps.append(AttackStep(rng.randint(0, 1), kind, _attack_key(rng, kind, robots, insider, previous), n))
        left -= n
    rng.shuffle(steps)
    it = iter(in_order)   # the faults keep their order: nothing after a robot's stop
    return [next(it) if isinstance(s, FaultStep) else s for s in steps]


# --- a mission long enough for the schedule (pure, given the map) -------------------------------

def far_scen(map_name: str, robots: int, seed: int, reach: float = 0.8) -> str:
    """A MAPF ``.scen`` text whose robots each drive far: seeded distinct starts in the map's
    largest region, each with a target at least ``reach`` of the way to the free cell farthest
    from its start (4-neighbour moves).  Random targets let 16 robots arrive in 56-72 ticks,
    too soon for six faults; these take about 90-100 (``fleet sim``)."""
    path = resolve_mapf_file(map_name, "--map", ".map")
    grid = load_map_file(path)
    comp = largest_component(grid)
    rng = random.Random(f"nemesis-far:{seed}")
    starts = rng.sample(sorted(comp), robots)
    taken, top = set(starts), grid.height - 1
    lines = ["version 1"]
    for s in starts:
        dist = _distances(s, comp)
        far = max(dist.values())
        t = rng.choice(sorted(c for c, d in dist.items() if d >= reach * far and c not in taken))
        taken.add(t)
        lines.append(f"0\t{path.name}\t{grid.width}\t{grid.height}\t{s[0]}\t{top - s[1]}\t{t[0]}\t{top - t[1]}\t{dist[t]}")
    return "\n".join(lines) + "\n"


def _distances(start: tuple[int, int], free: set[tuple[int, int]]) -> dict[tuple[int, int], int]:
    """Breadth-first 4-neighbour distances from ``start`` over ``free``."""
    dist, todo = {start: 0}, deque([start])
    while todo:
        x, y = c = todo.popleft()
        for n in ((x + 1, y), (x - 1, y), (x, y + 1), (x, y - 1)):
            if n in free and n not in dist:
                dist[n] = dist[c] + 1
                todo.append(n)
    return dist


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
    """One attack message: where, what, and the reason its receivers must count it under (a
    replay: ``replay`` where the receiver took the original, ``stale`` where it started after
    the original's tick, :meth:`Nemesis._replay_pick` decides per receiver)."""

    kind: str
    key: str
    payload: bytes
    reason: str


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
    return Shot(kind, rel, heard[rel][0], "replay")


# --- the expected tallies ----------------------------------------------------------------------

@dataclass
class Ledger:
    """What each receiver must have counted: ``exact`` per reason, plus an ``allowance`` only for
    shots fired in the run's last ticks (a receiver may have stopped before it counted or
    reported them).  A replay is exact too: a receiver that took its original counts ``replay``,
    one (re)started after its tick counts ``stale``; a replay accepted as fresh is a mismatch."""

    exact: dict[str, Counter] = field(default_factory=dict)
    allowance: dict[str, Counter] = field(default_factory=dict)
    past: dict[str, Counter] = field(default_factory=dict)  # what earlier incarnations were sent
    denied: int = 0   # shots the router's ACL must drop (an insider off its own keys)

    def add(self, reasons: dict[str, str], late: bool = False) -> None:
        """One shot: per receiver the reason it must count it under."""
        for r, why in reasons.items():
            (self.allowance if late else self.exact).setdefault(r, Counter())[why] += 1

    def forget(self, receiver: str) -> None:
        """A new incarnation of ``receiver`` counts from zero."""
        past = self.past.setdefault(receiver, Counter())
        past.update(self.exact.pop(receiver, Counter()))
        past.update(self.allowance.pop(receiver, Counter()))

    def check(self, receiver: str, got: dict[str, int], bound_only: bool = False) -> str | None:
        """None when ``got`` is the exact tally (within the allowance of the last ticks), else
        what differs.  The recorder's tally is its last segment's: when that incarnation was sent
        nothing, the recording may end with a predecessor's, only bounded by what those were
        sent (``past``); ``bound_only`` bounds any receiver so."""
        lo, extra = self.exact.get(receiver, Counter()), self.allowance.get(receiver, Counter())
        if bound_only or (not lo and receiver in self.past):
            lo, extra = Counter(), lo + extra + self.past.get(receiver, Counter())
        for why in sorted(set(lo) | set(extra) | set(got)):
            if not lo[why] <= got.get(why, 0) <= lo[why] + extra[why]:
                return f"{receiver}: {why} counted {got.get(why, 0)}, expected {lo[why]}" + (
                    f"..{lo[why] + extra[why]}" if extra[why] else "")
        return None


# --- the bus sessions ----------------------------------------------------------------------------

class Heard(NamedTuple):
    """A sealed message as a client heard it: the bytes, when (monotonic), the newest world tick
    it had heard then, and the tick the envelope was sealed with."""

    data: bytes
    at: float
    tick: int
    sealed: int


def sealed_tick(data: bytes) -> int | None:
    """The tick inside an envelope (unverified: only to choose what to replay)."""
    for n in auth.TAG_BYTES.values():
        m = auth._parse(data[:-n]) if len(data) > n else None
        if m is not None:
            return m[3]
    return None


class Client:
    """A Zenoh client on the run: it keeps the newest sealed messages per key (what an attacker
    can replay, :data:`HISTORY` of them), the world's ``Tick``s (and when each came) and
    ``Status``, the newest authentication tally each robot and the relay put, and the liveliness
    tokens (with the time each came up); optionally it holds a token itself."""

    def __init__(self, endpoint: str, prefix: str, credentials: str | None, token: str | None = None) -> None:
        conf = make_config("client", [endpoint], credentials=credentials)
        conf.insert_json5("connect/timeout_ms", "30000")  # the router may still be starting
        self.session = zenoh.open(conf)
        self.prefix, self.cond = prefix, threading.Condition()
        self.heard: dict[str, tuple[bytes, float]] = {}
        self.history: dict[str, deque[Heard]] = {}
        self.reports: dict[str, dict[str, int]] = {}
        self.tick_at: dict[int, float] = {}
        self._newest = -1
        self.ticks: list[protocol.Tick] = []
        self.status: protocol.Status | None = None
        self.alive: dict[str, float] = {}
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._mine: set[int] = set()   # hashes of what it put: its own shots come back, never replayed
        self.ignore: set[int] = self._mine  # the observer ignores the attacker's shots (forged Ticks)
        self.poses: dict[int, tuple[int, int]] = {}   # robot -> its newest cell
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
        if hash(data) in self.ignore:
            return
        if rel in (keys.TICK, keys.STATUS, keys.POSES, keys.RELAY_REJECTED) or keys.topic_of("", rel) == keys.ROBOT_REJECTED:
            try:
                msg = protocol.decode(auth.peek(data) or data)
            except protocol.MessageError:
                pass
        now, sealed = time.monotonic(), sealed_tick(data)
        with self.cond:
            if sealed is not None and hash(data) not in self._mine:
                self.heard[rel] = (data, now)
                self.history.setdefault(rel, deque(maxlen=HISTORY)).appendleft(
                    Heard(data, now, self.last_tick(), sealed))
            if isinstance(msg, protocol.Tick):
                self.ticks.append(msg)
                self.tick_at.setdefault(msg.tick, now)
                self._newest = max(self._newest, msg.tick)
            elif isinstance(msg, protocol.Poses):
                try:
                    self.poses.update({int(row[0]): (int(row[4]), int(row[5])) for row in msg.poses})
                except (TypeError, ValueError, IndexError):
                    pass
            elif isinstance(msg, protocol.Rejected):
                self.reports[msg.component] = dict(msg.counts)
            elif isinstance(msg, protocol.Status):
                self.status = msg
            self.cond.notify_all()

    def wait(self, pred: Callable[[], bool], timeout: float = GUARD_S) -> bool:
        with self.cond:
            return self.cond.wait_for(pred, timeout)

    def last_tick(self) -> int:
        return self._newest

    def put(self, rel: str, payload: bytes) -> None:
        """Put reliably, blocking rather than dropping (so every receiver gets every shot)."""
        with self.cond:
            self._mine.add(hash(payload))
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


def _signal(pid: int, sig: int) -> None:
    """Signal ``pid`` if it still exists (the run may have ended meanwhile)."""
    try:
        os.kill(pid, sig)
    except ProcessLookupError:
        pass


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
    mission: str = "far"          # far: every target far from its start (far_scen); random: fleet run's
    halt_after: int = 3
    restart_window: float = 60.0
    max_ticks: int = 2000         # a mission takes about 100 ticks; a run stuck past this fails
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
        self.deaths: dict[str, tuple[float, int]] = {}   # receiver -> its newest kill (monotonic, tick)
        self.ups: dict[str, tuple[float, int]] = {}      # receiver -> its newest incarnation's token
        self.blind: list[tuple[str | None, float, float]] = []  # (who, from, to): it may have missed messages
        self.down: set[str] = set()        # robots killed whose new incarnation has not heard the world yet
        self.since: dict[str, int] = {}    # receiver -> the first pending shot of its incarnation
        self.stopped: set[str] = set()     # robots stopped for good (term)
        self.injected: list[Injected] = []
        self.attacks: Counter = Counter()
        self.pending: list[tuple[int, dict[str, str]]] = []  # (tick fired, receiver -> reason), settled at the end
        self.record = workdir / "nemesis.mcap"
        self.bursts: list[dict] = []       # what was fired, for nemesis-bursts.json in the workdir

    def argv(self, endpoint: str, prefix: str, certs: Path | None) -> list[str]:
        o = self.opts
        bus = ["--open-bus"] if certs is None else ["--tls-dir", str(certs)]
        scen: list[str] = []
        if o.mission == "far":
            (self.workdir / "far.scen").write_text(far_scen(o.map_name, o.robots, o.seed))
            scen = ["--scen", str(self.workdir / "far.scen")]
        return ["run", "--map", o.map_name, *scen, "--robots", str(o.robots), "--seed", str(o.seed), "--world", "kinematic",
                "--completeness", "reach", "--restart", "on-failure", "--restart-window", repr(o.restart_window),
                "--halt-after", str(o.halt_after), "--max-ticks", str(o.max_ticks), "--record", str(self.record),
                "--json", "--listen", endpoint, "--prefix", prefix, "--wait-for", OBSERVER, *bus]

    def run(self) -> "Report":
        o, wd = self.opts, self.workdir
        previous = self.previous if self.previous is not None else capture_previous_run(wd)
        steps = plan(o.seed, self.robots, o.faults, o.attacks, self.insider)
        certs = None if o.open_bus else make_certs(wd / "certs", o.robots)
        endpoint = f"{'tcp' if certs is None else 'tls'}/127.0.0.1:{free_port()}"
        prefix = new_prefix("nemesis")
        with open(wd / "fleet-run.out", "w") as out, open(wd / "fleet-run.err", "w") as err:
            p = subprocess.Popen(fleet_argv(*self.argv(endpoint, prefix, certs)), stdout=out, stderr=err,
                                 env=_env(wd))
        self.p, self.prefix = p, prefix
        scen = str(wd / "far.scen") if o.mission == "far" else None
        self.targets = {r.robot_id: r.target for r in from_mapf(o.map_name, scen, o.robots, o.seed).robots}
        obs = att = None
        try:
            obs = self.obs = Client(endpoint, prefix, None if certs is None else str(certs / f"{OBSERVER}.json"),
                                    token=OBSERVER)
            att = self.att = Client(endpoint, prefix, None if certs is None
                                    else str(certs / f"robot-{self.insider}.json"))
            obs.ignore = att._mine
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
        """The steps in order, each ``step.tick`` world ticks after the one before it ended.  A
        robot's kill does not wait for its restart (it takes many ticks): a burst that robot
        would hear waits instead, while the faults and the other bursts go on."""
        if not self._until(lambda: self.obs.last_tick() >= 1 and keys.TICK in self.obs.heard):
            return
        self.run_id = auth._parse(self.obs.heard[keys.TICK][0][:-auth.TAG_BYTES[auth.HMAC]])[1]
        waiting: list[AttackStep] = []
        for step in steps:
            at = self.obs.last_tick() + step.tick
            if not self._until(lambda: self.obs.last_tick() >= at):
                return
            self._refresh_down()
            if isinstance(step, FaultStep):
                self._fault(step)
            elif self._hears_down(step, previous):
                waiting.append(step)
            else:
                self._attack(step, previous)
            waiting = self._fire_ready(waiting, previous)
        while waiting and self._until(lambda: self._refresh_down() or not any(
                self._hears_down(w, previous) for w in waiting)):
            waiting = self._fire_ready(waiting, previous)

    def _fire_ready(self, waiting: list[AttackStep], previous: dict[str, bytes]) -> list[AttackStep]:
        self._refresh_down()
        keep = []
        for step in waiting:
            if self._hears_down(step, previous):
                keep.append(step)
            else:
                self._attack(step, previous)
        return keep

    def _hears_down(self, step: AttackStep, previous: dict[str, bytes]) -> bool:
        """Whether a robot in restart would hear ``step`` (its count would depend on its boot)."""
        key, old = step.key, attackable(previous)
        if step.kind == "previous-run" and old and key not in old:
            key = max(old)   # the key _replay falls back to
        return bool(self.down & set(receivers_of(key, self.robots)))

    def _refresh_down(self) -> bool:
        """Robots whose new incarnation is up and has heard the world are no longer down."""
        with self.obs.cond:
            for r in list(self.down):
                t = self.obs.alive.get(r, 0.0)
                if t > self.deaths[r][0]:
                    up = self.ups.setdefault(r, (t, self.obs.last_tick()))
                    if up[0] < t:
                        up = self.ups[r] = (t, self.obs.last_tick())
                    if self.obs.last_tick() >= up[1] + BACK_TICKS:
                        self.down.discard(r)
        return False

    # -- attacks --------------------------------------------------------------------------------
    def _attack(self, step: AttackStep, previous: dict[str, bytes]) -> None:
        allowed = None if self.insider is None else set(keys.puts_of(f"robot-{self.insider}"))
        live = lambda key: [r for r in receivers_of(key, self.robots) if r not in self.stopped]  # noqa: E731
        reasons: dict[str, str] = {}
        heard: dict[str, tuple[bytes, float]] = {}
        original: dict | None = None
        if step.kind == "replay":
            got = self._replay_pick(step.key, live, allowed)
            if got is None:
                return
            rel, h, reasons = got
            heard = {rel: (h.data, h.at)}
            original = {"key": rel, "heard_tick": h.tick, "sealed_tick": h.sealed}
        elif step.kind == "previous-run" and not attackable(previous):
            return
        shots = make_shots(step, self.obs.last_tick(), self.run_id, heard, previous, self.robots, self.rng)
        for shot in shots:
            self.att.put(shot.key, shot.payload)
            self.attacks[shot.kind] += 1
        fired = self.obs.last_tick()
        self.bursts.append({"tick": fired, "kind": step.kind, "key": step.key, "count": len(shots),
                            "original": original, "reasons": reasons, "down": sorted(self.down)})
        for shot in shots:
            if allowed is not None and shot.key not in allowed:
                self.ledger.denied += 1   # the router's ACL drops it: nobody may count it
                continue
            self.pending.append((fired, {r: reasons.get(r, shot.reason) for r in live(shot.key)}))

    def _replay_pick(self, key: str, live: Callable[[str], list[str]],
                     allowed: set[str] | None) -> tuple[str, Heard, dict[str, str]] | None:
        """The newest message heard on ``key`` (else on another key) whose fate at each receiver
        is certain: ``replay`` where that incarnation took the original, ``stale`` where it was
        (re)started after the original's tick (its gate's floor, fleet.wire.auth)."""
        with self.att.cond:
            history = {k: list(v) for k, v in self.att.history.items() if k in attackable(self.att.history)}
        now = self.obs.last_tick()
        order = [key] + sorted((k for k in history if k != key), key=lambda k: -history[k][0].at)
        for rel in order:
            receivers = [] if allowed is not None and rel not in allowed else live(rel)
            if self.down & set(receivers):
                continue     # a robot booting may or may not hear it
            for h in history.get(rel, []):
                if now - h.sealed > auth.WINDOW_TICKS // 2:
                    break    # older ones may be stale by the window: not certain
                fate = {r: self._fate(r, h) for r in receivers}
                if None not in fate.values():
                    return rel, h, fate  # type: ignore[return-value]
        return None

    def _fate(self, r: str, h: Heard) -> str | None:
        """How receiver ``r``'s current incarnation counts a replay of ``h`` (None: uncertain)."""
        if any(who in (None, r) and t0 <= h.at <= t1 for who, t0, t1 in self.blind):
            return None        # it may never have had the original (frozen, or the router was down)
        death, up = self.deaths.get(r), self.ups.get(r)
        if death is None or up is not None and up[0] > death[0] and h.at > up[0] and h.tick >= up[1] + BACK_TICKS:
            return "replay"    # its incarnation took the original
        if h.at < death[0] and h.sealed < death[1] - auth.SYNC_SLACK_TICKS - 1:
            return "stale"     # below the floor of any incarnation started after the kill
        return None

    def _settle(self, ticks: int) -> None:
        """Into the ledger: the receivers count and report within a tick or two, so a burst fired
        fewer than LANDED_TICKS before the run's end may be missing from the summary (only bounded)."""
        for fired, reasons in self.pending:
            self.ledger.add(reasons, late=fired + LANDED_TICKS > ticks)

    # -- faults ---------------------------------------------------------------------------------
    def _landed(self, target: str) -> None:
        """Before a fault: every burst fired has been counted (LANDED_TICKS), and the target, if it
        reports its tally, has reported what its incarnation was sent (nothing dies uncounted)."""
        last = max((f for f, _ in self.pending), default=-10)
        self._until(lambda: self.obs.last_tick() >= last + LANDED_TICKS and target not in self.down)
        if target == auth.RELAY or target.startswith("robot-"):
            want: Counter = Counter()
            for _, reasons in self.pending[self.since.get(target, 0):]:
                if target in reasons:
                    want[reasons[target]] += 1
            if want:
                self._until(lambda: self.obs.reports.get(target) == dict(want))

    def _parked(self, planned: str) -> str:
        """The robot to stop for good: one parked at its target, once one is (a robot halted for
        good mid-way walled another off from its target: seed 2, 16 robots, a deadlock to
        --max-ticks), else ``planned`` (the run ended first)."""
        def home() -> list[str]:
            got = sorted(f"robot-{r}" for r, c in self.obs.poses.items() if self.targets.get(r) == c)
            return [r for r in got if r not in self.stopped and r not in self.down]
        self._until(lambda: bool(home()))
        with self.obs.cond:
            parked = home()
        return self.rng.choice(parked) if parked else planned

    def _fault(self, step: FaultStep) -> None:
        if step.kind == "term":
            step = FaultStep(step.tick, step.kind, self._parked(step.target))
        self._landed(step.target)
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
                _signal(pid, signal.SIGCONT)
            self._until(lambda: step.target in self.obs.alive)
            back = self.obs.last_tick() + BACK_TICKS
            self._until(lambda: self.obs.last_tick() >= back)
            self.blind.append((step.target, t, time.monotonic()))  # what it was sent meanwhile may be lost
        else:
            os.kill(pid, signal.SIGTERM)
            self.stopped.add(step.target)
            self._until(lambda: step.target not in self.obs.alive)

    def _after_kill(self, target: str, t: float, before: set[str], tick: int) -> None:
        """A new incarnation counts from zero and remembers nothing.  A robot goes on booting
        while the schedule goes on (it is ``down``); the relay and the recorder stall the world
        until they are back, so the nemesis waits for them (and the router: every token)."""
        if target == "router":
            self._until(lambda: self.obs.last_tick() >= tick + BACK_TICKS and before <= set(self.obs.alive))
            start = self.obs.tick_at.get(tick - 1, t)
            self.blind.append((None, start, time.monotonic()))  # messages in flight were lost
            return
        self.deaths[target], self.since[target] = (t, tick), len(self.pending)
        if target.startswith("robot-"):
            self.down.add(target)
            return
        if self._until(lambda: self.obs.alive.get(target, 0.0) > t):
            self.ups[target] = (self.obs.alive[target], self.obs.last_tick())
            if target == keys.RECORDER:  # its tally is its last segment's; the summary's span the run
                self._settle_recorder()
            back = self.obs.last_tick() + BACK_TICKS  # it has heard a Tick: its envelopes carry the run's tick
            self._until(lambda: self.obs.last_tick() >= back)

    def _settle_recorder(self) -> None:
        """A new recorder counts from zero: what its predecessors were sent is only a bound."""
        for _, reasons in self.pending:
            why = reasons.pop(keys.RECORDER, None)
            if why is not None:
                self.ledger.past.setdefault(keys.RECORDER, Counter())[why] += 1

    def _halted_from(self, robot: int, tick: int) -> int | None:
        """The first ``k_h >= tick`` a ``Tick`` lists ``robot`` halted from (None: not yet)."""
        got = [kh for m in self.obs.ticks for r, kh in m.halted if r == robot and kh >= tick]
        return min(got) if got else None

    def _report(self, steps: list[Step]) -> "Report":
        (self.workdir / "nemesis-bursts.json").write_text(json.dumps(
            {"bursts": self.bursts, "deaths": self.deaths, "ups": self.ups, "blind": self.blind}, indent=1))
        summary = _last_json(self.workdir / "fleet-run.out")
        self._settle(int((summary or {}).get("ticks", 0)))
        faults = (summary or {}).get("faults", [])
        for f in self.injected:
            if f.target.startswith("robot-"):  # killed, frozen or stopped: the tick it is halted from
                f.detected = self._halted_from(int(f.target[6:]), f.tick)
            else:
                f.detected = next((x["tick"] for x in faults if x["pid"] == f.pid), None)
        return Report(self.opts, self.insider, steps, self.injected, self.attacks, self.ledger, summary,
                      self.stopped, recorded_tally(self.record),
                      tick_gaps(self.record, int((summary or {}).get("ticks", 0)),
                                [f.tick for f in self.injected if f.target == keys.RECORDER]), verify(self.record),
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


def tick_gaps(path: Path, ticks: int, recorder_kills: Sequence[int] = ()) -> dict[str, Any]:
    """The world ticks ``0..ticks-1`` missing from the recording, split into those inside a
    recorder restart (between the last tick of a segment and the first of the next, or after the
    last segment when the recorder was killed and the run ended before it came back) and the rest."""
    per = []
    for seg in segments(path) if path.exists() else []:
        per.append(sorted({protocol.decode(m.data).tick for m in scan_file(seg).messages if m.topic == keys.TICK}))
    seen = {k for t in per for k in t}
    last = max(seen, default=-1)
    gaps = [(a[-1], b[0]) for a, b in zip(per, per[1:]) if a and b]
    if any(k >= last - 1 for k in recorder_kills):   # killed at the end: it never came back
        gaps.append((last, ticks))
    missing = sorted(set(range(ticks)) - seen)
    inside = [k for k in missing if any(lo < k < hi for lo, hi in gaps)]
    return {"segments": len(per), "recorded": len(seen), "in_restarts": inside,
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
            bad = self.ledger.check(n, got.get(n, {}))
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

    def undone(self) -> list[str]:
        """What the schedule planned and the run ended before (an unexercised schedule fails)."""
        faults = sum(isinstance(x, FaultStep) for x in self.steps)
        attacks = sum(x.count for x in self.steps if isinstance(x, AttackStep))
        out = [f"{faults - len(self.injected)} of {faults} faults"] if len(self.injected) < faults else []
        tried = sum(self.attacks.values())
        return out + ([f"{attacks - tried} of {attacks} attack messages"] if tried < attacks else [])

    @property
    def ok(self) -> bool:
        return (self.summary is not None and self.violations == 0 and not self.gaps["beyond"] and not self.undone()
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
                "unexplained_faults": self.unexplained(), "undone": self.undone(), "ok": self.ok}
