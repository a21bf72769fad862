"""fleet.wire.auth: sealed envelopes round-trip, and every tampering, move, replay or stranger is
counted and dropped (hypothesis over payloads, keys, ticks and byte flips)."""
from __future__ import annotations

import random
from dataclasses import replace

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fleet.wire import auth, keys, protocol
from fleet.wire.auth import Gate, Guard, Keyring, Sealer, make_keyrings, owners, peek
from fleet.wire.sansio import Out

NAMES = ["robot-1", "robot-2", "robot-3", "world", "relay", "supervisor", "cli", "recorder"]
SCHEMES = [auth.HMAC, auth.ED25519]


def rings(scheme: str, seed: int = 0) -> dict[str, Keyring]:
    rnd = random.Random(seed)
    return make_keyrings(scheme, NAMES, lambda n: rnd.randbytes(n))


RINGS = {s: rings(s) for s in SCHEMES}
OTHER_RUN = {s: rings(s, seed=1) for s in SCHEMES}
payloads = st.binary(min_size=0, max_size=300)
ticks = st.integers(min_value=0, max_value=10_000)


@pytest.mark.parametrize("scheme", SCHEMES)
@given(payload=payloads, tick=ticks, robot=st.sampled_from([1, 2, 3]))
@settings(max_examples=60, deadline=None)
def test_a_sealed_message_opens_to_its_payload_once(scheme, payload, tick, robot) -> None:
    r = RINGS[scheme]
    key = keys.robot_key(keys.PACKET, robot)
    sealed = Sealer(r[f"robot-{robot}"]).seal(key, payload, tick)
    gate = Gate(r["relay"])
    assert gate.open(key, sealed) == payload
    assert peek(sealed) == payload
    assert gate.open(key, sealed) is None  # the same message again is a replay
    assert gate.tally() == {"replay": 1} and gate.accepted == 1


@pytest.mark.parametrize("scheme", SCHEMES)
@given(payload=payloads, tick=ticks, data=st.data())
@settings(max_examples=60, deadline=None)
def test_any_flipped_byte_is_rejected(scheme, payload, tick, data) -> None:
    r = RINGS[scheme]
    sealed = Sealer(r["world"]).seal(keys.TICK, payload, tick)
    i = data.draw(st.integers(0, len(sealed) - 1))
    bit = data.draw(st.integers(0, 7))
    bad = bytearray(sealed)
    bad[i] ^= 1 << bit
    gate = Gate(r["robot-1"])
    assert gate.open(keys.TICK, bytes(bad)) is None
    assert sum(gate.rejected.values()) == 1
    assert gate.open(keys.TICK, sealed) == payload  # the real one still passes


@pytest.mark.parametrize("scheme", SCHEMES)
@given(payload=payloads, tick=ticks)
@settings(max_examples=40, deadline=None)
def test_a_message_moved_to_another_key_or_run_is_rejected(scheme, payload, tick) -> None:
    r = RINGS[scheme]
    sealed = Sealer(r["robot-2"]).seal("robot/2/packet", payload, tick)
    gate = Gate(r["relay"])
    assert gate.open("robot/1/packet", sealed) is None      # robot 2's packet on robot 1's key
    assert gate.open("robot/2/withheld", sealed) is None    # the right owner, the wrong key: bad tag
    assert gate.tally() == {"bad-mac": 1, "wrong-sender": 1}
    foreign = Sealer(OTHER_RUN[scheme]["robot-2"]).seal("robot/2/packet", payload, tick)
    assert gate.open("robot/2/packet", foreign) is None
    assert gate.tally()["wrong-run"] == 1


@pytest.mark.parametrize("scheme", SCHEMES)
@given(junk=st.binary(max_size=200))
@settings(max_examples=60, deadline=None)
def test_junk_and_bare_messages_are_malformed(scheme, junk) -> None:
    gate = Gate(RINGS[scheme]["world"])
    assert gate.open("robot/1/cmd", junk) is None
    bare = protocol.encode(protocol.Command(0, 1, 1))
    assert gate.open("robot/1/cmd", bare) is None
    assert gate.tally() == {"malformed": 2}


def test_a_forged_tag_with_the_right_run_id_is_bad_mac() -> None:
    """What an attacker who read the run id off the bus can do: a well-formed envelope, no key."""
    r = RINGS[auth.HMAC]
    attacker = Keyring(auth.HMAC, r["world"].run_id, "robot-1", bytes(32), {})
    forged = Sealer(attacker).seal("robot/1/cmd", protocol.encode(protocol.Command(3, 1, 1)), 3)
    gate = Gate(r["world"])
    assert gate.open("robot/1/cmd", forged) is None
    assert gate.tally() == {"bad-mac": 1}


def test_ed25519_stops_a_robot_forging_another_hmac_does_not() -> None:
    """The documented difference: robot 1 holds what it needs to check robot 2's packets."""
    for scheme, forgeable in ((auth.HMAC, True), (auth.ED25519, False)):
        r = RINGS[scheme]
        mine = r["robot-1"]
        key_2 = mine.verify["robot-2"]  # HMAC: robot 2's secret; Ed25519: its public key
        forger = Keyring(scheme, mine.run_id, "robot-2", key_2, {})
        forged = Sealer(forger).seal("robot/2/packet", b"p", 0)
        got = Gate(r["robot-3"]).open_packet(forged)
        assert (got is not None) is forgeable, scheme


@pytest.mark.parametrize("scheme", SCHEMES)
def test_inbox_duplicates_pass_flagged_and_counted_apart(scheme) -> None:
    r = RINGS[scheme]
    sealed = Sealer(r["robot-2"]).seal("robot/2/packet", b"pkt", 5)
    gate = Gate(r["robot-1"])
    first, second = gate.open_packet(sealed), gate.open_packet(sealed)
    assert first is not None and not first.duplicate and first.sender == "robot-2" and first.tick == 5
    assert second is not None and second.duplicate and second.payload == b"pkt"
    assert gate.duplicates == 1 and gate.tally() == {}
    on_the_bus = Gate(r["relay"])
    assert on_the_bus.open("robot/2/packet", sealed) == b"pkt"
    assert on_the_bus.open("robot/2/packet", sealed) is None  # on a bus key: a replay
    assert on_the_bus.tally() == {"replay": 1}


@given(st.lists(st.integers(0, 400), min_size=1, max_size=200))
@settings(max_examples=50, deadline=None)
def test_the_freshness_window_is_bounded_and_never_admits_a_repeat(order) -> None:
    r = RINGS[auth.HMAC]
    s = Sealer(r["robot-3"])
    gate = Gate(r["world"], window=16)
    sealed = {t: s.seal("robot/3/packet", b"x", t) for t in sorted(set(order))}
    accepted = []
    for t in order:
        if gate.open("robot/3/packet", sealed[t]) is not None:
            accepted.append(t)
    assert len(accepted) == len(set(accepted))  # never one message twice
    newest = max(order)
    w = gate._win["robot-3"]
    assert all(t >= newest - 2 * 16 for t in w.ticks)  # memory: at most 2 windows of ticks
    assert gate.accepted + sum(gate.rejected.values()) == len(order)
    assert set(gate.rejected) <= {"replay", "stale"}


def test_owners_follow_the_key_table() -> None:
    assert owners("robot/3/packet") == {"robot-3"}
    assert owners("robot/3/cmd") == {"robot-3"}
    assert owners("robot/3/delivered") == {"relay"}
    assert owners("world/tick") == {"world"}
    assert owners("relay/delivery") == {"relay"}
    assert "supervisor" in owners("netem/set") and "cli" in owners("netem/set")
    assert owners("fleet/control") >= {"supervisor", "world"} and "robot-1" not in owners("fleet/control")
    assert owners("robot/x/packet") == frozenset()


def test_hmac_keyrings_hold_only_the_secrets_each_component_checks() -> None:
    r = RINGS[auth.HMAC]
    assert set(r["cli"].verify) == {"relay"}
    assert "cli" not in r["robot-1"].verify and "recorder" not in r["robot-1"].verify
    assert "recorder" in r["world"].verify and "cli" not in r["world"].verify  # the recorder's Flushed
    assert set(RINGS[auth.ED25519]["cli"].verify) == set(NAMES)  # public keys: harmless
    assert len({k.run_id for k in r.values()}) == 1 and r["world"].run_id != OTHER_RUN[auth.HMAC]["world"].run_id


@pytest.mark.parametrize("scheme", SCHEMES + [auth.NONE])
def test_keyrings_round_trip_through_spec_data(scheme) -> None:
    ring = (RINGS[scheme] if scheme != auth.NONE else {"world": auth.NO_AUTH})["world"]
    assert Keyring.from_data(ring.to_data()) == ring
    with pytest.raises(ValueError, match="auth"):
        Keyring.from_data({**auth.Keyring(auth.HMAC, bytes(16), "w", bytes(32), {}).to_data(), "secret": "zz"})
    with pytest.raises(ValueError, match="scheme"):
        Keyring.from_data({"scheme": "rot13"})


def test_none_passes_every_payload_unchanged() -> None:
    g = Guard()
    assert g.open("robot/1/cmd", b"anything") == b"anything"
    assert g.seal([Out("world/tick", b"t")], 0) == [Out("world/tick", b"t")] and g.report(0) == []


def test_a_guard_reports_its_tally_once_a_tick_when_it_changed() -> None:
    r = RINGS[auth.HMAC]
    g = Guard(r["robot-1"], report_key="robot/1/rejected")
    assert g.report(0) == []
    g.open("fleet/control", b"forged")
    g.open("fleet/control", b"forged")
    (out,) = g.report(0)
    assert out.key == "robot/1/rejected"
    msg = protocol.decode(out.payload)
    assert msg == protocol.Rejected("robot-1", 0, {"malformed": 2}, 0)
    g.open("fleet/control", b"forged")
    assert g.report(0) == []          # once a tick
    assert len(g.report(1)) == 1      # the next tick, with the new count
    assert g.report(2) == []          # nothing changed
    sealed = g.seal([out], 0)[0].payload
    assert Gate(r["world"]).open("robot/1/rejected", sealed) == out.payload


@given(secret=st.binary(min_size=0, max_size=100), msg=st.binary(max_size=300))
@settings(max_examples=100, deadline=None)
def test_the_fast_hmac_is_hmac_sha256(secret, msg) -> None:
    import hmac
    assert auth.hmac_sha256(secret)(msg) == hmac.digest(secret, msg, "sha256")


# --- the shared verification cache (fleet sim: one tag check per sealed packet) ---------------

ROBOTS = ["robot-1", "robot-2", "robot-3"]


def robot_gates(scheme: str, shared: bool) -> dict[str, Gate]:
    r = RINGS[scheme]
    return auth.shared_gates({n: r[n] for n in ROBOTS}) if shared else {n: Gate(r[n]) for n in ROBOTS}


def outcome(got: auth.Opened | None) -> tuple | None:
    return None if got is None else tuple(got)


@pytest.mark.parametrize("scheme", SCHEMES)
def test_gates_share_one_cache_and_check_each_tag_once(scheme) -> None:
    gates = robot_gates(scheme, shared=True)
    assert len({id(g._cache) for g in gates.values()}) == 1  # the robots' rings: the same material
    sealed = Sealer(RINGS[scheme]["robot-2"]).seal("robot/2/packet", b"pkt", 4)
    got = [gates[n].open_packet(sealed) for n in ROBOTS]
    assert all(o is not None and o.payload == b"pkt" and not o.duplicate for o in got)
    assert sum(g.verified for g in gates.values()) == 1 and all(g.accepted == 1 for g in gates.values())


@pytest.mark.parametrize("scheme", SCHEMES)
@given(payload=payloads, tick=ticks, data=st.data())
@settings(max_examples=40, deadline=None)
def test_a_tampered_copy_of_cached_bytes_is_still_rejected(scheme, payload, tick, data) -> None:
    gates = robot_gates(scheme, shared=True)
    sealed = Sealer(RINGS[scheme]["robot-2"]).seal("robot/2/packet", payload, tick)
    assert gates["robot-1"].open_packet(sealed) is not None  # now in the shared cache
    i = data.draw(st.integers(0, len(sealed) - 1))
    bad = bytearray(sealed)
    bad[i] ^= 1 << data.draw(st.integers(0, 7))
    g3 = gates["robot-3"]
    assert g3.open_packet(bytes(bad)) is None and sum(g3.rejected.values()) == 1
    assert bytes(bad) not in g3._cache.entries  # checked in full (no hit), and failures are never kept
    got = g3.open_packet(sealed)                 # the authentic bytes: a hit, accepted once
    assert got is not None and got.payload == payload and not got.duplicate and g3.accepted == 1


@pytest.mark.parametrize("scheme", SCHEMES)
def test_a_replay_to_a_receiver_that_saw_it_is_still_refused(scheme) -> None:
    """A cache hit runs the receiver's own freshness window: the same bytes again are only the
    flagged duplicate (never a second accept), a forged reuse of the seq is a replay, an old one
    stale, exactly as an uncached gate decides."""
    r = RINGS[scheme]
    gates = robot_gates(scheme, shared=True)
    g1, g3 = gates["robot-1"], gates["robot-3"]
    s2 = Sealer(r["robot-2"], seq0=100)
    sealed = s2.seal("robot/2/packet", b"a", 5)
    reuse = Sealer(r["robot-2"], seq0=100).seal("robot/2/packet", b"b", 5)  # same (sender, tick, seq)
    assert not g1.open_packet(sealed).duplicate and not g3.open_packet(sealed).duplicate
    again = g3.open_packet(sealed)
    assert again is not None and again.duplicate and g3.accepted == 1 and g3.duplicates == 1
    assert g1.open_packet(reuse) is None and g1.tally() == {"replay": 1}
    assert g3.open_packet(reuse) is None and g3.tally() == {"replay": 1}  # a hit: refused all the same
    assert g3.verified == 0 and g1.verified == 2
    for t in range(6, 6 + auth.WINDOW_TICKS + 2):
        g3.open_packet(s2.seal("robot/2/packet", b"x", t))
    assert g3.open_packet(sealed) is None and g3.tally()["stale"] == 1


@pytest.mark.parametrize("scheme", SCHEMES)
@given(order=st.lists(st.tuples(st.sampled_from(ROBOTS), st.integers(0, 11), st.booleans()), max_size=60))
@settings(max_examples=40, deadline=None)
def test_shared_gates_decide_exactly_as_private_ones(scheme, order) -> None:
    """Any interleaving of receivers, authentic copies, forged seq reuses and tampered copies: the
    same result per message and the same tallies with and without the cache."""
    r = RINGS[scheme]
    msgs = []
    for i in range(4):
        s, forger = Sealer(r["robot-2"], seq0=i), Sealer(r["robot-2"], seq0=i)
        real = s.seal("robot/2/packet", b"r%d" % i, i // 2 * 40)
        msgs += [real, forger.seal("robot/2/packet", b"f", i // 2 * 40), real[:-1] + bytes([real[-1] ^ 1])]
    shared, private = robot_gates(scheme, True), robot_gates(scheme, False)
    for who, m, via_bus in order:
        if via_bus:  # the receiver's bus keys (no cache): the same checks, a copy is a replay
            assert shared[who].open("robot/2/packet", msgs[m]) == private[who].open("robot/2/packet", msgs[m])
        else:
            assert outcome(shared[who].open_packet(msgs[m])) == outcome(private[who].open_packet(msgs[m]))
    for n in ROBOTS:
        assert shared[n].tally() == private[n].tally() and shared[n].accepted == private[n].accepted
        assert shared[n].duplicates == private[n].duplicates


def test_a_cache_is_shared_only_by_the_same_key_material_and_is_bounded() -> None:
    r = RINGS[auth.HMAC]
    cache = auth.VerifyCache(r["robot-1"], max_entries=8, max_bytes=1 << 12)
    with pytest.raises(ValueError, match="same key material"):
        Gate(OTHER_RUN[auth.HMAC]["robot-1"], cache=cache)       # another run's keys
    with pytest.raises(ValueError, match="same key material"):
        Gate(r["world"], cache=cache)                             # other senders' keys
    g = Gate(r["robot-1"], cache=cache)
    s = Sealer(r["robot-2"])
    for t in range(50):
        assert g.open_packet(s.seal("robot/2/packet", b"p" * 100, t)) is not None
        assert len(cache.entries) <= 8 and cache.size <= 1 << 12
    assert cache.size == sum(map(len, cache.entries)) and len(cache.entries) == 8
    g.open_packet(s.seal("robot/2/packet", b"q" * 300, 51))  # over 1/16 of the bound: not kept
    assert len(cache.entries) == 8 and cache.size == sum(map(len, cache.entries))


# --- the final tally and the supervisor's collection ------------------------------------------

def test_the_final_report_carries_what_came_after_the_last_report() -> None:
    r = RINGS[auth.HMAC]
    g = Guard(r["robot-1"], report_key="robot/1/rejected")
    g.open("fleet/control", b"junk")
    (first,) = g.report(7)
    g.open("fleet/control", b"junk")  # later in the same tick: no report until the next tick
    assert g.report(7) == []
    (last,) = g.final_report(7)
    assert protocol.decode(first.payload).counts == {"malformed": 1}
    assert protocol.decode(last.payload) == protocol.Rejected("robot-1", 7, {"malformed": 2}, 0, final=True)
    assert len(Guard(r["robot-2"], report_key="robot/2/rejected").final_report(0)) == 1  # even when empty
    assert Guard().final_report(0) == [] and Guard(r["world"]).final_report(0) == []   # none / no key


def rej(name: str, counts: dict, dups: int = 0, final: bool = False) -> protocol.Rejected:
    return protocol.Rejected(name, 0, counts, dups, final)


def test_tallies_keep_the_newest_and_add_up_restarted_incarnations() -> None:
    t = auth.Tallies()
    t.add(rej("robot-1", {"malformed": 2}))
    t.add(rej("robot-1", {"malformed": 3, "bad-mac": 1}, 1))
    t.add(rej("relay", {"replay": 4}, final=True))
    assert t.counts() == {"robot-1": {"bad-mac": 1, "malformed": 3}, "relay": {"replay": 4}}
    assert t.finals == {"relay"} and t.duplicates() == {"robot-1": 1, "relay": 0}
    t.add(rej("robot-1", {"malformed": 3, "bad-mac": 1}, 1, final=True))   # robot 1 stops
    t.add(rej("robot-1", {"stale": 1}))                                     # and restarts
    assert t.counts()["robot-1"] == {"bad-mac": 1, "malformed": 3, "stale": 1} and "robot-1" not in t.finals
    t.add(rej("robot-1", {"stale": 2}))
    t.add(rej("robot-1", {"wrong-run": 1}))   # a count went down: killed and restarted (no final)
    assert t.counts()["robot-1"] == {"bad-mac": 1, "malformed": 3, "stale": 2, "wrong-run": 1}
    assert t.duplicates()["robot-1"] == 1


def test_the_relay_world_and_robots_check_the_live_view_and_the_supervisor_the_robots() -> None:
    names = NAMES + ["foxglove"]
    r = make_keyrings(auth.HMAC, names, random.Random(2).randbytes)
    for n in ("relay", "world", "robot-1"):
        assert "foxglove" in r[n].verify, n
    assert {"robot-1", "robot-2", "robot-3", "world", "relay"} <= set(r["supervisor"].verify)
    assert "foxglove" in owners(keys.CONTROL) and "foxglove" in owners(keys.NETEM_SET)
    control = Sealer(r["foxglove"]).seal(keys.CONTROL, protocol.encode(protocol.Control("pause")), 3)
    for n in ("relay", "world", "robot-1"):
        assert Gate(r[n]).open(keys.CONTROL, control) is not None, n


def _sealed(ring: Keyring, key: str, tick: int, seq0: int = 0) -> bytes:
    return Sealer(ring, seq0).seal(key, b"m", tick)


@given(first=st.integers(0, 500), ticks=st.lists(st.integers(0, 600), max_size=30),
       cmd_tick=st.integers(0, 600))
@settings(max_examples=80, deadline=None)
def test_a_clocked_gate_takes_nothing_older_than_its_first_world_tick(first, ticks, cmd_tick) -> None:
    """A (re)started receiver never saw what came before it: from each clocked sender it takes
    only envelopes sealed at or after its first world tick minus the slack (so a replay of an
    earlier one is ``stale``, never fresh), and nothing of theirs before it heard the world; the
    unclocked supervisor's commands pass as before."""
    r = RINGS[auth.HMAC]
    g = Gate(r["relay"], clocked=True)
    assert g.open("robot/2/withheld", _sealed(r["robot-2"], "robot/2/withheld", first)) is None
    assert g.rejected == {} and g.unsynced == 1   # dropped, not a rejection: the tick it joined in
    assert g.open("world/tick", _sealed(r["world"], "world/tick", first)) == b"m"
    assert g.floor == first - auth.SYNC_SLACK_TICKS and g.clock == first
    for i, t in enumerate(ticks):
        got = g.open("robot/2/withheld", _sealed(r["robot-2"], "robot/2/withheld", t, seq0=i))
        assert (got is not None) == (t >= first - auth.SYNC_SLACK_TICKS and max(ticks[:i + 1]) - t <= auth.WINDOW_TICKS)
    assert g.open("fleet/control", _sealed(r["supervisor"], "fleet/control", cmd_tick)) == b"m"
    unclocked = Gate(r["relay"])   # a gate that is not clocked (the world's, the supervisor's) is unchanged
    assert unclocked.open("robot/2/withheld", _sealed(r["robot-2"], "robot/2/withheld", 0)) == b"m"


def test_a_restarted_guard_seals_with_the_world_tick_and_reports_only_after_hearing_it() -> None:
    """A restarted relay counts from tick 0; its tally must not look stale to the world, which
    holds the first incarnation's envelopes of tick 100."""
    r = RINGS[auth.HMAC]
    world = Gate(r["world"])
    assert world.open("relay/delivery", _sealed(r["relay"], "relay/delivery", 100)) == b"m"
    relay = Guard(r["relay"], seq0=1 << 40, report_key=keys.RELAY_REJECTED, clocked=True)
    relay.open("netem/set", b"junk")
    assert relay.report(0) == []                                  # it does not know the run's tick
    assert relay.open("world/tick", _sealed(r["world"], "world/tick", 101)) == b"m"
    (out,) = relay.seal(relay.report(0), 0)
    assert world.open_envelope(keys.RELAY_REJECTED, out.payload).tick == 101
    assert protocol.decode(world.open(keys.RELAY_REJECTED, relay.seal(relay.final_report(0), 0)[0].payload)).counts \
        == {"malformed": 1}
    assert world.rejected == {}


def test_tallies_tell_a_restarted_incarnation_by_its_seq_even_when_every_count_grew() -> None:
    t = auth.Tallies()
    t.add(rej("relay", {"replay": 1}), seq=1000)
    t.add(rej("relay", {"replay": 2}), seq=1050)            # the same process, 50 messages later
    assert t.counts()["relay"] == {"replay": 2}
    t.add(rej("relay", {"replay": 7}), seq=(1 << 39) + 3)    # a new process: a fresh random seq0
    assert t.counts()["relay"] == {"replay": 9}
    t.add(rej("relay", {"replay": 8}), seq=(1 << 39) + 9)
    t.add(rej("relay", {"replay": 1}), seq=5)               # seqs below: another new one
    assert t.counts()["relay"] == {"replay": 11}


@pytest.mark.parametrize("rid", ["²", "٣", "0003", "1" * 5000, " 3", "3 ", "-1", ""])
def test_a_key_with_a_non_canonical_robot_id_has_no_owner_and_raises_nothing(rid: str) -> None:
    """``str.isdigit`` accepts '²' and 5000-digit strings, on which ``int()`` raises: a put on
    ``robot/²/cmd`` must be refused as unowned (wrong-sender), never raise out of a node."""
    from fleet.wire import keys
    assert keys.canonical_id(rid) is None
    assert all(not o.startswith("robot-") for o in owners(f"robot/{rid}/cmd"))
    assert keys.robot_id_of(f"robot-{rid}") is None


def test_attacker_chosen_keys_do_not_grow_the_owner_cache() -> None:
    from fleet.wire import auth
    before = len(auth._OWNERS)
    for i in range(2000):
        owners(f"junk/{i}/x")
    assert len(auth._OWNERS) == before


def test_tallies_tell_incarnations_by_name_not_by_a_seq_jump() -> None:
    """A tally names its process (the seal start): a quiet relay whose seq ran far between two
    reports is still the same process, counted once; a new name is a restart, even with counts
    that all grew and a seq just above the last."""
    t = auth.Tallies()
    same = lambda counts: replace(rej("relay", counts), incarnation=77)
    t.add(same({"replay": 1}), seq=1000)
    t.add(same({"replay": 2}), seq=1000 + (1 << 30))   # far past SEQ_SPAN: no restart guessed
    assert t.counts()["relay"] == {"replay": 2}
    t.add(replace(rej("relay", {"replay": 5}), incarnation=78), seq=1000 + (1 << 30) + 1)
    assert t.counts()["relay"] == {"replay": 7}


def test_a_guard_names_its_incarnation_in_every_tally() -> None:
    ring = make_keyrings(auth.HMAC, NAMES, random.Random(3).randbytes)["robot-1"]
    g = auth.Guard(ring, seq0=12345, report_key="robot/1/rejected")
    g.gate.count("malformed")
    for out in (g.report(0), g.final_report(1)):
        [(_, payload)] = out
        assert protocol.decode(payload).incarnation == 12345


def test_one_process_tally_never_goes_down() -> None:
    """Within one incarnation counts only grow: a lower tally (out of order) keeps the maximum."""
    t = auth.Tallies()
    same = lambda counts, dups=0: replace(rej("relay", counts, dups), incarnation=5)
    t.add(same({"replay": 4, "bad-mac": 1}, 2))
    t.add(same({"replay": 3, "stale": 1}, 1))
    assert t.counts()["relay"] == {"bad-mac": 1, "replay": 4, "stale": 1} and t.duplicates()["relay"] == 2
