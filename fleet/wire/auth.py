"""End-to-end message authentication: a sealed envelope per message, and the gate that opens it.

What: every message a fleet component puts on the bus can be *sealed* (:class:`Sealer`) into an
envelope ``body || tag`` where ``body`` is the msgpack array ``[AUTH_VERSION, run_id, sender,
tick, seq, payload]`` and ``tag`` is a MAC (HMAC-SHA256, 32 bytes) or a signature (Ed25519, 64
bytes) over ``DOMAIN || relative key || 0 || body``.  The key is in the tag, so a sealed message
cannot be moved to another key; the run id (a random nonce the supervisor makes per run) binds it
to one run; ``(sender, tick, seq)`` makes it unique.  ``payload`` is the already-encoded message
(``fleet.wire.protocol`` or the robot packet), untouched: the relay forwards a robot's sealed
packet as it is, so every robot checks every other robot's packet end to end.

Every receiver holds a :class:`Gate`.  It accepts a message only when it parses, names this run,
comes from a sender allowed on the key it arrived on (``robot/3/...`` from ``robot-3``,
``world/*`` from ``world``, ``relay/delivery`` and ``robot/*/delivered`` from ``relay``,
``netem/set`` from ``supervisor`` or ``cli``, ``fleet/control`` from ``supervisor`` or ``world``:
the table is :data:`fleet.wire.keys.PUTS`, the one the router's ACL is built from), carries a
valid tag, and is fresh: its ``(sender, tick, seq)`` was never seen.  Freshness memory is bounded:
per sender, the ticks within :data:`WINDOW_TICKS` of the newest tick seen from it, each with at
most :data:`MAX_PER_TICK` messages; an older one is ``stale``.  Everything else is counted per
reason (:data:`REASONS`) and dropped, never raised and never logged per message.  An identical
copy of an accepted message (same tag) is a ``replay`` on a bus key, but inside the relay's
``Inbox`` it is what the netem duplication model makes: :meth:`Gate.open_packet` returns it
flagged as a duplicate and counts it apart, and the robot's ``step()`` sees both copies exactly
as without authentication.

Schemes (``--auth``): ``hmac`` (the default, chosen by measurement: docs/security.md), ``ed25519``
and ``none`` (no envelope at all: the messages are the bare payloads of before).  With ``hmac``
the verification keys are the senders' secrets, so any component that checks robot 2's packets
could also forge them: it stops outsiders (no key, a key of another run), not a compromised
robot.  With ``ed25519`` a component holds only its own private key and everyone's public keys,
so one robot cannot forge another's packets either.

Pure: no Zenoh, no clock, no global randomness (key generation takes a byte source).
"""
from __future__ import annotations

import hashlib
from collections import Counter
from hmac import compare_digest as _same
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field, replace
from typing import Any, NamedTuple

import msgpack
from msgpack import unpackb

from fleet.wire import keys, protocol
from fleet.wire.sansio import Out



def hmac_sha256(secret: bytes) -> Callable[[bytes], bytes]:
    """HMAC-SHA256 under ``secret`` (RFC 2104) with the two padded-key SHA-256 states computed
    once: each tag then costs two state copies, about half of ``hmac.digest`` (measured 0.7 vs
    1.4 us a call), the same bytes (tests/fleet/wire/test_auth.py checks them against hmac)."""
    if len(secret) > 64:
        secret = hashlib.sha256(secret).digest()
    inner = hashlib.sha256(bytes(b ^ 0x36 for b in secret.ljust(64, b"\0")))
    outer = hashlib.sha256(bytes(b ^ 0x5C for b in secret.ljust(64, b"\0")))
    i_copy, o_copy = inner.copy, outer.copy

    def mac(msg: bytes) -> bytes:
        a = i_copy()
        a.update(msg)
        b = o_copy()
        b.update(a.digest())
        return b.digest()
    return mac

AUTH_VERSION = 1
DOMAIN = b"asf-auth-v1\x00"
NONE, HMAC, ED25519 = "none", "hmac", "ed25519"
SCHEMES = (NONE, HMAC, ED25519)
DEFAULT_SCHEME = HMAC          # by measurement (docs/security.md): Ed25519 verification is ~50x dearer
TAG_BYTES = {HMAC: 32, ED25519: 64}
RUN_ID_BYTES = 16
WINDOW_TICKS = 64              # freshness memory: ticks kept per sender behind its newest
MAX_PER_TICK = 1 << 15         # messages one sender may put in one tick (the relay's realtime inboxes)
SUPERVISOR, WORLD, RELAY, RECORDER, CLI, FOXGLOVE = "supervisor", "world", "relay", keys.RECORDER, "cli", "foxglove"
SYNC_SLACK_TICKS = 2          # a clocked gate takes clocked senders' envelopes from its first world tick minus this
UNCLOCKED = frozenset((SUPERVISOR, CLI, FOXGLOVE))  # they seal commands with no tick of the run (cli: 0)
REASONS = ("malformed", "wrong-run", "wrong-sender", "unknown-sender", "bad-mac", "replay", "stale",
           "flood")


def robot_name(robot: int) -> str:
    """The component name of robot ``robot``: ``robot-3`` (its liveliness token, its key owner)."""
    return f"robot-{robot}"


def robot_of(name: str) -> int | None:
    """``robot-3`` -> 3; None for any other component."""
    return keys.robot_id_of(name)


# --- who may put on a key ------------------------------------------------------------------

def _matches(pattern: str, key: str) -> bool:
    p, k = pattern.split("/"), key.split("/")
    return len(p) == len(k) and all(a == "*" or a == b for a, b in zip(p, k))


_OWNERS: dict[str, frozenset[str]] = {}
MAX_OWNER_KEYS = 1 << 16  # a fleet has about 10 keys per robot


def owners(key: str) -> frozenset[str]:
    """The components allowed to put on the relative ``key`` (:data:`fleet.wire.keys.PUTS`)."""
    got = _OWNERS.get(key)
    if got is None:
        out = {c for c, pats in keys.PUTS.items() if any(_matches(p, key) for p in pats)}
        parts = key.split("/")
        rid = keys.robot_of_key(key)
        if rid is not None:
            if f"robot/*/{parts[2]}" != keys.DELIVERED:  # every robot key but its inbox is its own
                out.add(robot_name(rid))
        elif len(parts) == 2 and parts[0] in (WORLD, RELAY):  # world/* and relay/*
            out.add(parts[0])
        got = frozenset(out)
        if got and len(_OWNERS) < MAX_OWNER_KEYS:  # only keys someone may put on, and boundedly:
            _OWNERS[key] = got                     # attacker-chosen keys never grow the cache
    return got


# --- key material --------------------------------------------------------------------------

def _hex(b: bytes) -> str:
    return b.hex()


@dataclass(frozen=True)
class Keyring:
    """What one component holds for one run: the scheme, the run id, its own name and signing
    key (an HMAC secret or an Ed25519 private seed), and the verification key of each sender it
    checks (HMAC: that sender's secret; Ed25519: its public key)."""

    scheme: str = NONE
    run_id: bytes = b""
    me: str = ""
    secret: bytes = b""
    verify: Mapping[str, bytes] = field(default_factory=dict)

    @property
    def enabled(self) -> bool:
        return self.scheme != NONE

    def to_data(self) -> dict[str, Any]:
        """Plain JSON data for the run spec (hex strings)."""
        return {"scheme": self.scheme, "run_id": _hex(self.run_id), "me": self.me,
                "secret": _hex(self.secret), "verify": {n: _hex(k) for n, k in sorted(self.verify.items())}}

    @staticmethod
    def from_data(d: Any) -> "Keyring":
        """Inverse of :meth:`to_data`; ValueError naming the bad field."""
        if not isinstance(d, dict):
            raise ValueError("auth: expected an object")
        scheme = d.get("scheme")
        if scheme not in SCHEMES:
            raise ValueError(f"auth.scheme: expected one of {', '.join(SCHEMES)}, got {scheme!r}")
        if scheme == NONE:
            return Keyring()
        try:
            ring = Keyring(scheme, bytes.fromhex(d["run_id"]), str(d["me"]), bytes.fromhex(d["secret"]),
                           {str(n): bytes.fromhex(k) for n, k in dict(d["verify"]).items()})
        except KeyError as exc:
            raise ValueError(f"auth.{exc.args[0]} missing") from None
        except (TypeError, ValueError, AttributeError) as exc:
            raise ValueError(f"auth: bad key material ({exc})") from None
        if len(ring.run_id) != RUN_ID_BYTES or len(ring.secret) != 32:
            raise ValueError("auth: run_id must be 16 bytes and secret 32 bytes")
        if any(len(k) != 32 for k in ring.verify.values()):
            raise ValueError("auth.verify: every key must be 32 bytes")
        return ring


NO_AUTH = Keyring()


def _verified_by(name: str, names: Iterable[str]) -> list[str]:
    """Whose messages ``name`` checks (HMAC hands out only these secrets)."""
    names = list(names)
    robots = [n for n in names if robot_of(n) is not None]
    if robot_of(name) is not None:  # foxglove: its Control on fleet/control is not a forgery
        return robots + [n for n in (WORLD, RELAY, SUPERVISOR, FOXGLOVE) if n in names]
    need = {RELAY: robots + [WORLD, SUPERVISOR, CLI, FOXGLOVE], WORLD: robots + [RELAY, SUPERVISOR, FOXGLOVE, RECORDER],
            SUPERVISOR: robots + [WORLD, RELAY], CLI: [RELAY]}  # the supervisor: the robots' final tallies
    return [n for n in need.get(name, names) if n in names]


def _public(seed: bytes) -> bytes:
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
    from cryptography.hazmat.primitives.serialization import Encoding, PublicFormat
    return Ed25519PrivateKey.from_private_bytes(seed).public_key().public_bytes(Encoding.Raw, PublicFormat.Raw)


def make_keyrings(scheme: str, names: Iterable[str], random_bytes: Callable[[int], bytes]) -> dict[str, Keyring]:
    """One run's key material: a fresh run id and, per component, its own keyring.

    ``random_bytes(n)`` is the supervisor's randomness (``secrets.token_bytes``).  Under
    ``ed25519`` everyone gets every public key; under ``hmac`` a component gets only the secrets of
    the senders it checks (still enough to forge them: the documented limit of a shared key).
    """
    if scheme not in SCHEMES:
        raise ValueError(f"unknown auth scheme {scheme!r}")
    names = list(dict.fromkeys(names))
    if scheme == NONE:
        return {n: NO_AUTH for n in names}
    run_id = random_bytes(RUN_ID_BYTES)
    secrets_ = {n: random_bytes(32) for n in names}
    vkeys = {n: (_public(s) if scheme == ED25519 else s) for n, s in secrets_.items()}
    out = {}
    for n in names:
        checks = names if scheme == ED25519 else _verified_by(n, names)
        out[n] = Keyring(scheme, run_id, n, secrets_[n], {c: vkeys[c] for c in checks})
    return out


# --- sealing -------------------------------------------------------------------------------

def _signed(key: str, body: bytes) -> bytes:
    return b"".join((DOMAIN, key.encode(), b"\x00", body))


class Sealer:
    """Seals one component's messages; ``seq`` counts from ``seq0`` (a restarted process passes a
    fresh random start so it never reuses an earlier incarnation's ``(tick, seq)``)."""

    def __init__(self, ring: Keyring, seq0: int = 0) -> None:
        self.ring, self.seq = ring, seq0
        self._sign: Callable[[bytes], bytes] | None = None
        if ring.scheme == HMAC:
            self._sign = hmac_sha256(ring.secret)
        elif ring.scheme == ED25519:
            from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
            self._sign = Ed25519PrivateKey.from_private_bytes(ring.secret).sign

    def seal(self, key: str, payload: bytes, tick: int) -> bytes:
        """The envelope of ``payload`` put on the relative ``key`` for ``tick`` (none: the payload)."""
        if self._sign is None:
            return payload
        self.seq += 1
        body = msgpack.packb([AUTH_VERSION, self.ring.run_id, self.ring.me, tick, self.seq, payload],
                             use_bin_type=True)
        return body + self._sign(_signed(key, body))


# --- opening -------------------------------------------------------------------------------

class Opened(NamedTuple):
    """An accepted envelope: who sent it, for which tick, its payload; ``duplicate`` when it is an
    identical copy of one accepted before (only :meth:`Gate.open_packet` returns those)."""

    sender: str
    tick: int
    seq: int
    payload: bytes
    duplicate: bool = False


class _Entry(NamedTuple):
    """An envelope that parsed and whose tag verified: everything but the freshness check."""

    run_id: bytes
    sender: str
    tick: int
    seq: int
    tag16: bytes    # the tag's first half: tells an identical copy from a forged reuse of a seq
    opened: Opened  # what a gate returns once the envelope is found fresh (immutable, shareable)


def _parse(body: bytes) -> list | None:
    """``[version, run_id, sender, tick, seq, payload]`` with the right types, else None."""
    try:
        m = unpackb(body, raw=False, use_list=True)
    except Exception:  # msgpack raises several unrelated types on garbage
        return None
    if (type(m) is list and len(m) == 6 and m[0] == AUTH_VERSION and type(m[1]) is bytes
            and type(m[2]) is str and type(m[3]) is int and type(m[4]) is int and type(m[5]) is bytes):
        return m
    return None


def material(ring: Keyring) -> tuple:
    """What decides whether an envelope verifies: the scheme, the run id and every verification
    key.  Gates with equal material give every envelope the same parse and tag verdict."""
    return (ring.scheme, ring.run_id, tuple(sorted(ring.verify.items())))


class VerifyCache:
    """Inbox packets already verified, shared by the gates of one process that hold the same key
    :func:`material` (``fleet sim``: every robot's gate opens the same sealed bytes).

    It maps the exact sealed bytes to their :class:`_Entry`.  Only successes are kept, so junk
    and forgeries are checked in full every time and cannot fill it with verdicts; a tampered copy
    is other bytes, a miss.  It holds no freshness state: each gate still checks the run id, the
    sender and its own window on every hit (the proof is in docs/security.md).  Bounded: at most
    ``max_entries`` envelopes and ``max_bytes`` of them, the oldest evicted first.
    """

    def __init__(self, ring: Keyring, max_entries: int = 4096, max_bytes: int = 4 << 20) -> None:
        self.material = material(ring)
        self.max_entries, self.max_bytes = max_entries, max_bytes
        self.entries: dict[bytes, _Entry] = {}
        self.size = 0  # bytes held

    def put(self, data: bytes, entry: _Entry) -> None:
        """Remember that ``data`` verified as ``entry`` (an envelope over 1/16 of the bound is not kept)."""
        n, e = len(data), self.entries
        if n > self.max_bytes >> 4 or data in e:
            return
        while e and (len(e) >= self.max_entries or self.size + n > self.max_bytes):
            old = next(iter(e))
            del e[old]
            self.size -= len(old)
        e[data] = entry
        self.size += n


class _Window:
    """One sender's freshness memory: the newest tick, and per tick the seqs seen (with a tag
    prefix, to tell an identical copy from a forged reuse) as a ``seq -> tag`` dict; with a
    shared cache, the one cached :class:`_Entry` while a tick has one message (no allocation on
    the hot path; the entry is the cache's, so no payload is copied).
    Ticks older than ``newest - window`` are dropped every ``window`` ticks, so at most
    ``2 * window`` ticks are ever held."""

    __slots__ = ("newest", "swept", "ticks")

    def __init__(self, tick: int) -> None:
        self.newest = self.swept = tick
        self.ticks: dict[int, _Entry | dict[int, bytes]] = {}

    def advance(self, tick: int, window: int) -> None:
        self.newest = tick
        if tick - self.swept >= window:
            bound = tick - window
            self.ticks = {t: s for t, s in self.ticks.items() if t >= bound}
            self.swept = tick


Verifier = Callable[[bytes, bytes], bool]  # (signed bytes, tag) -> authentic


def _verifiers(ring: Keyring) -> dict[str, Verifier] | None:
    """Per sender, the check of a tag under its verification key (None: the ``none`` scheme)."""
    if ring.scheme == HMAC:
        def hmac_check(mac: Callable[[bytes], bytes]) -> Verifier:
            return lambda msg, tag: _same(mac(msg), tag)
        return {n: hmac_check(hmac_sha256(k)) for n, k in ring.verify.items()}
    if ring.scheme == ED25519:
        from cryptography.exceptions import InvalidSignature
        from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

        def ed_check(pub: Ed25519PublicKey) -> Verifier:
            def check(msg: bytes, tag: bytes) -> bool:
                try:
                    pub.verify(tag, msg)
                except InvalidSignature:
                    return False
                return True
            return check
        return {n: ed_check(Ed25519PublicKey.from_public_bytes(k)) for n, k in ring.verify.items()}
    return None


class Gate:
    """One receiver's check of every sealed message (module docstring); counts what it drops.

    ``rejected`` counts per reason, ``duplicates`` the identical copies :meth:`open_packet` let
    through, ``accepted`` the rest, ``verified`` the tags it checked itself (a hit of a shared
    :class:`VerifyCache` checks none).  With the ``none`` scheme every payload passes unchanged.
    """

    def __init__(self, ring: Keyring, window: int = WINDOW_TICKS, max_per_tick: int = MAX_PER_TICK,
                 cache: VerifyCache | None = None, clocked: bool = False) -> None:
        """``clocked``: a component that may (re)start mid-run (a robot, the relay, the recorder)
        and so has no memory of what came before it: it takes an envelope of the world, a robot,
        the relay or the recorder only if sealed at or after ``floor``, its first world tick minus
        :data:`SYNC_SLACK_TICKS` (else ``stale``; before that first world envelope, none of
        theirs, counted apart as ``unsynced``).
        A replay of a message sent before it started is then ``stale``, never fresh
        (docs/security.md, "Restarted receivers")."""
        if cache is not None and cache.material != material(ring):
            raise ValueError("a VerifyCache is shared only by gates of the same key material")
        self.ring, self.window, self.max_per_tick = ring, window, max_per_tick
        self.rejected: Counter[str] = Counter()
        self.duplicates = self.accepted = self.verified = 0
        self.changed = False                     # counts changed since the last report
        self._tag = TAG_BYTES.get(ring.scheme, 0)
        self._verify = _verifiers(ring)
        self._cache = cache if self._verify is not None else None
        self._entries = self._cache.entries if self._cache is not None else None
        self._inbox_senders = frozenset(n for n in ring.verify if robot_of(n) is not None)  # whose packets it opens
        self._win: dict[str, _Window] = {}
        self._run_id = ring.run_id
        self._prefixes: dict[str, bytes] = {}                 # key -> what the tag covers first
        self._inbox_prefix: dict[str, bytes | None] = {}      # sender -> its packet key's prefix
        self.clocked = clocked
        self.clock = -1                   # the newest tick of an accepted world envelope (-1: none yet)
        self.floor: int | None = None     # clocked: the oldest tick taken from a clocked sender
        self.unsynced = 0                 # clocked: envelopes dropped before the first world envelope

    @property
    def enabled(self) -> bool:
        return self._verify is not None

    def count(self, reason: str) -> None:
        """Count one rejection the caller decided (e.g. a packet naming another sender)."""
        self.rejected[reason] += 1
        self.changed = True

    def open(self, key: str, data: bytes) -> bytes | None:
        """The payload of ``data`` received on the relative ``key``, or None (counted)."""
        if self._verify is None:
            return data
        got = self._open(key, data)
        return None if got is None else got.payload

    def open_envelope(self, key: str, data: bytes) -> Opened | None:
        """As :meth:`open`, with the sender, tick and seq (under ``none`` they are unknown)."""
        if self._verify is None:
            return Opened("", 0, 0, data)
        return self._open(key, data)

    def open_packet(self, data: bytes) -> Opened | None:
        """A robot packet inside an ``Inbox``: its own key is ``robot/<sender>/packet``, and an
        identical copy is the relay's duplication, returned flagged and counted apart.

        The hot path of a run (every robot opens every other robot's packet): with a shared
        :class:`VerifyCache`, bytes another gate verified skip the parse and the tag check, and
        only the per-receiver checks run (run id, sender, freshness), in the same order.
        """
        if self._verify is None:
            return Opened("", 0, 0, data)
        if type(data) is not bytes:
            data = bytes(data) if isinstance(data, (bytearray, memoryview)) else b""
        entries = self._entries
        entry = entries.get(data) if entries is not None else None
        if entry is None:
            entry = self._verified(None, data)
            if entry is None:
                return None
            if entries is not None:
                self._cache.put(data, entry)  # type: ignore[union-attr]
            return self._fresh(entry, True)
        run_id, sender, tick, _, _, opened = entry
        if run_id != self._run_id or sender not in self._inbox_senders:  # this receiver's run and senders
            return self._refuse(entry)
        w = self._win.get(sender)
        if w is not None and tick > w.newest and tick - w.swept < self.window:
            w.newest = tick  # the common case, a sender's next tick: no tick above newest is held
            w.ticks[tick] = entry
            self.accepted += 1
            return opened
        return self._fresh(entry, True)

    def _refuse(self, e: _Entry) -> None:
        """Count why a cached (verified) packet is not for this gate, in :meth:`_verified`'s order."""
        if e.run_id != self._run_id:
            self.count("wrong-run")
        elif self._prefix_of(None, e.sender) is None:
            self.count("wrong-sender")
        else:
            self.count("unknown-sender")

    def _open(self, key: str, data: bytes) -> Opened | None:
        """A message on a bus key: verified, then fresh (an identical copy is a replay)."""
        if type(data) is not bytes:
            data = bytes(data) if isinstance(data, (bytearray, memoryview)) else b""
        entry = self._verified(key, data)
        got = None if entry is None else self._fresh(entry, False)
        if got is not None and got.sender == WORLD and got.tick > self.clock:
            self.clock = got.tick
        return got

    def _unvouched(self, sender: str, tick: int) -> bool:
        """Clocked: whether an envelope of ``sender`` sealed at ``tick`` predates what this
        incarnation can vouch for (the first world envelope sets the floor), counted: ``stale``
        below the floor; before the floor, ``unsynced`` apart from the rejections (it is the
        traffic of the tick the component joined in, such as the relay's inbox for a robot
        restarted between Poses and Tick, not an attack)."""
        if sender in UNCLOCKED:
            return False
        if self.floor is None:
            if sender != WORLD:
                self.unsynced += 1
                return True
            self.floor = tick - SYNC_SLACK_TICKS
        if tick < self.floor:
            self.count("stale")
            return True
        return False

    def _verified(self, key: str | None, data: bytes) -> _Entry | None:
        """Parse, then run id, sender (``key`` None: a packet inside an Inbox), tag; None counted."""
        n = self._tag
        if len(data) <= n:
            self.count("malformed")
            return None
        body = data[:-n]
        m = _parse(body)
        if m is None:
            self.count("malformed")
            return None
        _, run_id, sender, tick, seq, payload = m
        if run_id != self._run_id:
            self.count("wrong-run")
            return None
        prefix = self._prefix_of(key, sender)
        if prefix is None:
            self.count("wrong-sender")
            return None
        check = self._verify.get(sender)  # type: ignore[union-attr]  # None only under `none`
        if check is None:
            self.count("unknown-sender")
            return None
        tag = data[-n:]
        self.verified += 1
        if not check(prefix + body, tag):
            self.count("bad-mac")
            return None
        return _Entry(run_id, sender, tick, seq, tag[:16], Opened(sender, tick, seq, payload))

    def _prefix_of(self, key: str | None, sender: str) -> bytes | None:
        """What the tag covers before the body: DOMAIN, the key, a 0 (None: the sender does not
        own the key).  ``key`` None: a packet in an Inbox, sealed for ``robot/<sender>/packet``."""
        if key is None:
            got = self._inbox_prefix.get(sender, b"")
            if got == b"":
                rid = robot_of(sender)
                got = None if rid is None else self._key_prefix(keys.robot_key(keys.PACKET, rid))
                if len(self._inbox_prefix) < MAX_OWNER_KEYS:  # senders are attacker-chosen: bounded
                    self._inbox_prefix[sender] = got
            return got
        if sender not in owners(key):
            return None
        return self._key_prefix(key)

    def _key_prefix(self, key: str) -> bytes:
        got = self._prefixes.get(key)
        if got is None:
            got = DOMAIN + key.encode() + b"\x00"
            if len(self._prefixes) < MAX_OWNER_KEYS:  # keys are attacker-chosen: bounded
                self._prefixes[key] = got
        return got

    def _fresh(self, e: _Entry, dup_ok: bool) -> Opened | None:
        """The freshness window: ``(sender, tick, seq)`` never seen, ``tick`` not too old."""
        sender, tick, seq = e.sender, e.tick, e.seq
        if self.clocked and self._unvouched(sender, tick):
            return None
        w = self._win.get(sender)
        if w is None:
            w = self._win[sender] = _Window(tick)
        elif tick > w.newest:
            w.advance(tick, self.window)
        elif tick < w.newest - self.window:
            self.count("stale")
            return None
        seqs = w.ticks.get(tick)
        if seqs is None:  # the first of this sender and tick: a shared cache's entry stands for it
            w.ticks[tick] = e if self._entries is not None else {seq: e.tag16}  # (else no payload kept)
            self.accepted += 1
            return e.opened
        if type(seqs) is not dict:  # a second one: from now on a seq -> tag map
            seqs = w.ticks[tick] = {seqs.seq: seqs.tag16}
        old = seqs.get(seq)
        if old is not None:
            if dup_ok and old == e.tag16:
                self.duplicates += 1
                self.changed = True
                return e.opened._replace(duplicate=True)
            self.count("replay")
            return None
        if len(seqs) >= self.max_per_tick:
            self.count("flood")
            return None
        seqs[seq] = e.tag16
        self.accepted += 1
        return e.opened

    def tally(self) -> dict[str, int]:
        """The rejections so far, per reason (only the reasons that happened)."""
        return dict(sorted(self.rejected.items()))


def shared_gates(rings: Mapping[str, Keyring]) -> dict[str, Gate]:
    """One gate per component of one process, those of the same key material sharing one
    :class:`VerifyCache` (``fleet sim``: each sealed packet's tag is checked once, not N-1 times)."""
    caches: dict[tuple, VerifyCache] = {}
    out = {}
    for name, ring in rings.items():
        cache = caches.get(material(ring))
        if cache is None:
            cache = caches[material(ring)] = VerifyCache(ring)
        out[name] = Gate(ring, cache=cache)
    return out


class Guard:
    """One node's authentication: seals what it puts, opens what it receives (its :class:`Gate`),
    and reports its tally on ``report_key`` (a ``protocol.Rejected``) at most once per tick, only
    when it changed.  With the ``none`` keyring every method is the identity.

    It seals with at least the newest world tick its gate accepted, so a (re)started node whose
    own tick counter starts at 0 never puts envelopes that look older than the receivers' window;
    a ``clocked`` guard (its gate is clocked) reports nothing before it heard the world: the tally
    waits, counted, for the first report after that."""

    def __init__(self, ring: Keyring = NO_AUTH, seq0: int = 0, report_key: str | None = None,
                 clocked: bool = False) -> None:
        self.ring, self.report_key = ring, report_key
        self.gate, self.sealer = Gate(ring, clocked=clocked), Sealer(ring, seq0)
        self.incarnation = seq0  # random per process: the tallies of a restart are told apart by it
        self._reported: int | None = None

    @property
    def enabled(self) -> bool:
        return self.ring.enabled

    def open(self, key: str, data: bytes) -> bytes | None:
        """The payload received on the relative ``key``, or None when the gate dropped it."""
        return self.gate.open(key, data)

    def seal(self, outs: list[Out], tick: int) -> list[Out]:
        """Every message to put, sealed for its key (unchanged under ``none``)."""
        if not self.ring.enabled:
            return outs
        seal, tick = self.sealer.seal, max(tick, self.gate.clock)
        return [Out(k, seal(k, p, tick)) for k, p in outs]

    def report(self, tick: int) -> list[Out]:
        """The tally as one ``Rejected`` message, when it changed and none went out this tick."""
        g = self.gate
        if not (self.ring.enabled and self.report_key and g.changed and tick != self._reported):
            return []
        if g.clocked and g.clock < 0:  # not before it knows the run's tick (it would look stale)
            return []
        g.changed, self._reported = False, tick
        msg = protocol.Rejected(self.ring.me, tick, g.tally(), g.duplicates, incarnation=self.incarnation)
        return [Out(self.report_key, protocol.encode(msg))]

    def final_report(self, tick: int) -> list[Out]:
        """The whole tally as the process stops, always (flagged ``final``): what it counted after
        its last :meth:`report` reaches the summary, and the supervisor knows it has heard the last."""
        g = self.gate
        if not (self.ring.enabled and self.report_key):
            return []
        g.changed, self._reported = False, tick
        msg = protocol.Rejected(self.ring.me, tick, g.tally(), g.duplicates, final=True,
                                incarnation=self.incarnation)
        return [Out(self.report_key, protocol.encode(msg))]

    def summary(self) -> dict[str, Any]:
        """This node's tally as summary data."""
        return {"rejected": self.gate.tally(), "duplicates": self.gate.duplicates}


def peek(data: bytes) -> bytes | None:
    """The payload of an envelope, *unverified* (None when ``data`` is no envelope): for taps and
    tools that only look at a run.  A receiver never acts on it: it uses a :class:`Gate`."""
    for n in (TAG_BYTES[HMAC], TAG_BYTES[ED25519]):
        m = _parse(data[:-n]) if len(data) > n else None
        if m is not None:
            return m[5]
    return None


class Tallies:
    """The newest authentication tally of each component, as one listener (the supervisor) hears
    them on ``robot/*/rejected`` and ``relay/rejected``.

    A component's counts only grow within one process; a restarted one starts again from zero.  A
    tally names its process (``incarnation``, its seal start: random in every real process): a new
    one is a restart, the same one never is (and its counts are kept at their maximum).  Without
    it (0: an in-memory core before its first restart), when a tally
    follows a ``final`` one, or any count went down, or its envelope's ``seq`` is not
    a little above the previous one's (a process starts its seqs at a random or clock value, a
    jump no incarnation makes between two of its reports; the nemesis found a restarted relay
    whose counts had all grown past its predecessor's), the earlier incarnation's last tally is
    banked and added: :meth:`counts` is the whole run's.  Pure: the caller opens, decodes and
    checks the sender (the component must own the key).
    """

    SEQ_SPAN = 1 << 24  # at most this many messages between two reports of one incarnation

    def __init__(self) -> None:
        self.seqs: dict[str, int] = {}
        self.newest: dict[str, protocol.Rejected] = {}
        self.banked: dict[str, Counter[str]] = {}
        self.banked_dups: Counter[str] = Counter()
        self.finals: set[str] = set()  # components whose newest tally is final

    def add(self, msg: protocol.Rejected, seq: int | None = None) -> None:
        """Take one tally of ``msg.component`` (``seq``: its envelope's, when sealed)."""
        name, old = msg.component, self.newest.get(msg.component)
        prev = self.seqs.get(name)
        if seq is not None:
            self.seqs[name] = seq
        jumped = seq is not None and prev is not None and not 0 < seq - prev < self.SEQ_SPAN
        if old is None:
            restarted = False
        elif old.incarnation and msg.incarnation:  # a quiet process's seq may jump far: no guess
            restarted = old.incarnation != msg.incarnation
            if not restarted:  # one process's counts only grow: a lower one is out of order
                msg = replace(msg, counts={r: max(n, old.counts.get(r, 0)) for r, n in
                                           {**old.counts, **msg.counts}.items()},
                              duplicates=max(msg.duplicates, old.duplicates))
        else:
            restarted = (old.final or jumped or old.duplicates > msg.duplicates
                         or any(msg.counts.get(r, 0) < n for r, n in old.counts.items()))
        if restarted:
            self.banked.setdefault(name, Counter()).update(old.counts)
            self.banked_dups[name] += old.duplicates
        self.newest[name] = msg
        (self.finals.add if msg.final else self.finals.discard)(name)

    def counts(self) -> dict[str, dict[str, int]]:
        """Per component, its rejections per reason over the run (every incarnation)."""
        out = {}
        for name, msg in self.newest.items():
            total = self.banked.get(name, Counter()) + Counter(msg.counts)
            out[name] = dict(sorted((r, n) for r, n in total.items() if n))
        return out

    def duplicates(self) -> dict[str, int]:
        """Per component, the identical inbox copies it let through over the run."""
        return {n: m.duplicates + self.banked_dups[n] for n, m in self.newest.items()}


def merge_tallies(tallies: Iterable[Mapping[str, int]]) -> dict[str, int]:
    """Per-reason totals over several components' tallies."""
    total: Counter[str] = Counter()
    for t in tallies:
        total.update(t)
    return dict(sorted(total.items()))


__all__ = ["AUTH_VERSION", "CLI", "DEFAULT_SCHEME", "ED25519", "Gate", "HMAC", "Keyring", "MAX_PER_TICK",
           "Guard", "NONE", "NO_AUTH", "Opened", "REASONS", "RECORDER", "RELAY", "SCHEMES", "SUPERVISOR", "Sealer",
           "Tallies", "VerifyCache", "WINDOW_TICKS", "WORLD", "make_keyrings", "material", "merge_tallies", "owners", "peek",
           "robot_name", "robot_of", "shared_gates"]
