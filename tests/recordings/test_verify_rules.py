"""``fleet verify`` recomputes the completeness rule (docs/semantics.md 3, 3a, 3b) from the packets and
their per-link fates, never from the robots' own ``Decision.inbox``; ``fleet resim`` re-drives the
robots with exactly what they received.

Every recording here is a real ``fleet sim --record`` run, made in the test with
:class:`fleet.runtime.sim.FleetSim` and :func:`recordings.writer.open_recorder`, then tampered with.
"""
from __future__ import annotations

import argparse
import dataclasses

import pytest

import fleet.runtime.sim as fleet_sim
from fleet.wire import keys, protocol
from fleet.safety.ledger import Distances
from fleet.mission.scenario import load_scenario
from fleet.mission.results import Fault
from fleet.runtime.sim import FleetSim
from netem.loss import LinkSpec, LossNetwork
from recordings.model import load
from recordings.reader import scan
from recordings.recover import write_contents
from recordings.resim import resim
from recordings.verify import (ANNOUNCED_BY_OTHER, ANNOUNCED_OTHERS_CELL, BLOCKED, INCOMPLETE, REACH_SET,
                               verify)
from recordings.writer import open_recorder
from robot_agent.memory import NO_NEWS, REACH, update_memory, virtual_packet
from robot_agent.packet import decode_packet, encode_packet


def record(path, scenario="paper-n4", shield="beta", completeness="strict", drop=0.2, seed=0, max_ticks=200,
           delay=0.0, jitter=0.0, halts=(), rejoins=()):
    """A ``fleet sim --record`` run; returns (path, SimResult)."""
    sc = load_scenario(scenario)
    net = LossNetwork(seed, LinkSpec(drop, None, delay, jitter), deadline_s=1.0)
    rec = open_recorder(str(path), sc, argparse.Namespace(completeness=completeness), shield=shield, seed=seed,
                        network=net, source="fleet sim")
    sim = FleetSim(sc, shield, net, seed, sink=rec.sink, completeness=completeness, halts=halts, rejoins=rejoins)
    try:
        res = sim.run(max_ticks)
    finally:
        rec.close()
    return path, res


@pytest.fixture(scope="module")
def strict_rec(tmp_path_factory):
    path, res = record(tmp_path_factory.mktemp("rules") / "strict.mcap", completeness="strict")
    assert not res.violations
    return path


@pytest.fixture(scope="module")
def reach_rec(tmp_path_factory):
    path, res = record(tmp_path_factory.mktemp("rules") / "reach.mcap", completeness="reach", drop=0.3)
    assert not res.violations
    return path


def rewrite(src, dst, change):
    """Copy ``src`` to ``dst`` with ``change(topic, decoded) -> bytes | None`` on every raw message
    (packets decoded with the packet codec, the rest with fleet.wire.protocol)."""
    c = scan(src)
    out = []
    for m in c.messages:
        if m.topic.startswith("foxglove/"):
            out.append(m)
            continue
        msg = decode_packet(m.data) if m.topic == keys.PACKET else protocol.decode(m.data)
        data = change(m.topic, msg)
        out.append(m if data is None else dataclasses.replace(m, data=data))
    c.messages = out
    write_contents(c, dst)
    return dst


def change_rows(tick, fn):
    """A ``rewrite`` change applying ``fn(rows) -> rows`` to the Delivery of ``tick``."""
    def change(topic, msg):
        if topic == keys.DELIVERY and msg.tick == tick:
            return protocol.encode(dataclasses.replace(msg, links=tuple(fn(list(msg.links)))))
        return None
    return change


def change_packet(tick, sender, **fields):
    def change(topic, msg):
        if topic == keys.PACKET and (msg.tick, msg.sender) == (tick, sender):
            return encode_packet(dataclasses.replace(msg, **fields))
        return None
    return change


def translations(rec):
    """(k, robot, before, after) of every translation in the decision view, by tick."""
    out = []
    ticks = sorted(rec.decisions)
    final = {i: c for i, (c, _) in rec.final_cells().items()}
    for k in ticks:
        before = rec.decision_cells(k)
        after = rec.decision_cells(k + 1) or (final if k == ticks[-1] else {})
        out += [(k, i, before[i], after[i]) for i in sorted(before) if i in after and after[i] != before[i]]
    return out


def row(rec, tick, sender, receiver):
    for r in rec.deliveries.get(tick, ()):
        if (r[0], r[1]) == (sender, receiver):
            return r
    return None


def stays(rec, k, j):
    a, b = rec.decision_cells(k), rec.decision_cells(k + 1)
    return j in a and j in b and a[j] == b[j]


def has(report, tick, kind, robot):
    return any(f.tick == tick and f.kind == kind and f.robots[0] == robot for f in report.findings)


# --- untampered recordings -------------------------------------------------------------------

def test_untampered_recordings_pass_verify_and_resim(strict_rec, reach_rec, fleet):
    for path, rule in ((strict_rec, "strict"), (reach_rec, "reach")):
        rec = load(path)
        assert rec.completeness == rule and rec.meta["origin"] == list(rec.grid.origin)
        report = verify(rec)
        assert report.ok, report.first
        assert report.translations > 0 and report.completeness == rule
        assert report.knowledge == "relay/delivery"
        r = resim(rec)
        assert r.ok, r.divergence
        assert any(d.received for per in rec.decisions.values() for d in per.values())
        j = fleet("info", path, "--json").json()
        assert j["completeness"] == rule and j["completeness_recorded"]
        assert f"Completeness:      {rule}" in fleet("info", path).out
        assert f"completeness rule {rule}" in fleet("verify", path).out


def test_late_packets_pass_verify_and_resim(tmp_path):
    """--delay/--jitter under reach: 5-column rows, copies arriving at tick + 1 + late."""
    path, res = record(tmp_path / "late.mcap", completeness="reach", drop=0.1, delay=0.6, jitter=1.5)
    assert res.packets_late > 0 and not res.violations
    rec = load(path)
    assert any(r[3] == "late" and r[2] > 0 and r[4] > 0 for rows in rec.deliveries.values() for r in rows)
    assert verify(rec).ok, verify(rec).first
    assert resim(rec).ok, resim(rec).divergence


def test_halts_and_rejoins_pass_verify_and_resim(tmp_path):
    """Tick.halted/rejoined drive the rebuilt memories; a rejoined robot restarts with an empty one."""
    path, res = record(tmp_path / "halt.mcap", completeness="reach", drop=0.1,
                       halts=(Fault(2, 8),), rejoins=(Fault(2, 20),))
    assert not res.violations
    rec = load(path)
    assert any(t.halted for t in rec.tick_messages.values()) and any(t.rejoined for t in rec.tick_messages.values())
    report = verify(rec)
    assert report.ok, report.first
    assert resim(rec).ok, resim(rec).divergence


def test_verify_does_not_trust_the_decision_inbox(strict_rec, tmp_path):
    """An emptied Decision.inbox changes nothing: knowledge comes from the packets' fates."""
    def change(topic, msg):
        if topic == keys.DECISION:
            return protocol.encode(dataclasses.replace(msg, inbox=(), received=()))
        return None
    assert verify(load(rewrite(strict_rec, tmp_path / "noinbox.mcap", change))).ok


def test_four_column_delivery_rows_and_no_completeness_read_as_before(strict_rec, tmp_path):
    """A recording made before this change: 4-column rows (late 0), no 'completeness' (strict)."""
    def change(topic, msg):
        if topic == keys.DELIVERY:
            return protocol.encode(dataclasses.replace(msg, links=tuple(tuple(r[:4]) for r in msg.links)))
        return None
    path = rewrite(strict_rec, tmp_path / "old.mcap", change)
    c = scan(path)
    run = c.metadata[0]
    c.metadata[0] = dataclasses.replace(run, metadata={k: v for k, v in run.metadata.items()
                                                       if k not in ("completeness", "origin")})
    write_contents(c, tmp_path / "old2.mcap")
    rec = load(tmp_path / "old2.mcap")
    assert rec.completeness == "strict" and all(len(r) == 5 for rows in rec.deliveries.values() for r in rows)
    assert verify(rec).ok
    assert resim(rec).ok, resim(rec).divergence


def test_without_delivery_rows_verify_falls_back_to_the_robots_account(strict_rec, tmp_path):
    c = scan(strict_rec)
    c.messages = [m for m in c.messages if m.topic != keys.DELIVERY]
    write_contents(c, tmp_path / "nodeliv.mcap")
    report = verify(load(tmp_path / "nodeliv.mcap"))
    assert report.ok and "robots' own account" in report.knowledge


# --- strict: tampered packet fates ----------------------------------------------------------

def _strict_target(rec):
    """A translation (k, i, c) and another robot j whose packet of k-1 reached i exactly once."""
    for k, i, _b, c in translations(rec):
        for j in rec.roster:
            r = row(rec, k - 1, j, i)
            if j != i and r is not None and r[2] == 1:
                return k, i, c, j
    raise AssertionError("no translation")


@pytest.mark.parametrize("how", ["lost", "deleted", "duplicated"])
def test_strict_a_tampered_delivery_before_a_translation_is_an_incomplete_inbox(how, strict_rec, tmp_path, fleet):
    rec = load(strict_rec)
    assert verify(rec).ok
    k, i, c, j = _strict_target(rec)

    def fn(rows):
        out = []
        for r in rows:
            if (r[0], r[1]) == (j, i):
                if how == "deleted":
                    continue
                r = (j, i, 0, "loss", 0) if how == "lost" else (j, i, 2, "", 0)
            out.append(r)
        return out

    bad = rewrite(strict_rec, tmp_path / f"{how}.mcap", change_rows(k - 1, fn))
    report = verify(load(bad))
    f = next(f for f in report.findings if (f.tick, f.kind, f.robots) == (k, INCOMPLETE, (i,)))
    assert f.cells == (c,) and f"MR{j} x{2 if how == 'duplicated' else 0}" in f.detail
    assert report.first.tick == k and report.first.kind == INCOMPLETE
    r = fleet("verify", bad, "--json")
    assert r.rc == 3 and INCOMPLETE in r.json()["kinds"]


@pytest.mark.parametrize("second", ["same", "blind"])
def test_a_delivery_recorded_twice_counts_once(second, strict_rec, tmp_path):
    """A relay that outlived its router re-sends a delivery the world lost (Missed RELAY_GONE), and
    a restarted one may close a tick its predecessor closed: the recorder may hold two Delivery
    messages of one tick.  The first counts (as for the world), the second is a duplicate:
    no copy is counted twice and no translation after it becomes an incomplete inbox."""
    rec = load(strict_rec)
    k, _i, _c, _j = _strict_target(rec)
    c = scan(strict_rec)
    n = next(x for x, m in enumerate(c.messages)
             if m.topic == keys.DELIVERY and protocol.decode(m.data).tick == k - 1)
    first = protocol.decode(c.messages[n].data)
    copy = first if second == "same" else dataclasses.replace(
        first, links=tuple((r[0], r[1], 0, protocol.RELAY_GONE, 0) for r in first.links))
    c.messages.insert(n + 1, dataclasses.replace(c.messages[n], data=protocol.encode(copy)))
    out = tmp_path / f"twice-{second}.mcap"
    write_contents(c, out)
    twice = load(out)
    assert twice.deliveries[k - 1] == rec.deliveries[k - 1]
    assert twice.duplicates.get(keys.DELIVERY) == 1
    assert verify(twice).ok and verify(twice).findings == verify(rec).findings


# --- either rule: tampered announcements ----------------------------------------------------

def _entered_announced_target(rec):
    """A translation (k, i, c) and a robot j that stayed put elsewhere during tick k."""
    for k, i, _b, c in translations(rec):
        for j in rec.roster:
            if j != i and stays(rec, k, j) and rec.decision_cells(k)[j] != c and j in rec.packets.get(k - 1, {}):
                return k, i, c, j
    raise AssertionError("no translation next to a robot that stayed")


@pytest.mark.parametrize("rule", ["strict", "reach"])
def test_entering_a_cell_another_robot_announced(rule, strict_rec, reach_rec, tmp_path):
    src = strict_rec if rule == "strict" else reach_rec
    rec = load(src)
    k, i, c, j = _entered_announced_target(rec)
    bad = rewrite(src, tmp_path / "ann.mcap", change_packet(k - 1, j, next_cell=c))
    report = verify(load(bad))
    assert any((f.tick, f.kind, f.robots) == (k, ANNOUNCED_BY_OTHER, (i, j)) for f in report.findings), \
        report.findings
    # the announced cell is in j's rebuilt reach set, for every robot that held j's packet
    if row(rec, k - 1, j, i)[2] == 1:
        assert has(report, k, REACH_SET, i)


def _announce_target(rec):
    """(k, i, cell of j): i stays during tick k+1 and held j's packet of k-1 (one copy, on time)."""
    for k in sorted(rec.packets):
        for i, (p, _) in sorted(rec.packets[k].items()):
            if not stays(rec, k + 1, i) or tuple(p.next_cell) != tuple(p.cell):
                continue
            for j, (q, _) in sorted(rec.packets.get(k - 1, {}).items()):
                r = row(rec, k - 1, j, i)
                if j != i and r is not None and r[2] == 1 and r[4] == 0 and tuple(q.cell) != tuple(p.cell):
                    return k, i, j, tuple(q.cell)
    raise AssertionError("no robot that stayed")


@pytest.mark.parametrize("rule", ["strict", "reach"])
def test_announcing_another_robots_cell(rule, strict_rec, reach_rec, tmp_path, fleet):
    src = strict_rec if rule == "strict" else reach_rec
    k, i, j, cell = _announce_target(load(src))
    bad = rewrite(src, tmp_path / "own.mcap", change_packet(k, i, next_cell=cell))
    report = verify(load(bad))
    f = next(f for f in report.findings if f.tick == k and f.kind == ANNOUNCED_OTHERS_CELL)
    assert f.robots[0] == i and j in f.robots[1:] and f.cells == (cell,)
    assert f.view == "robot/*/packet"
    assert fleet("verify", bad).rc == 3


# --- reach: tampered packet fates -----------------------------------------------------------

def _reach_target(rec):
    """A translation (k, i, c), a robot j and the first tick t0 such that, without the rows
    j -> i of ticks t0..k-1, c falls inside j's reach set rebuilt for i at tick k."""
    dist = Distances(rec.grid)
    starts = {r: c for r, (c, _) in rec.starts.items()}
    for k, i, _b, c in translations(rec):
        for j in rec.roster:
            if j == i:
                continue
            for t0 in range(k - 1, -1, -1):   # the fewest rows first
                known = [(t, rec.packets[t][j][0]) for t in range(t0)
                         if j in rec.packets.get(t, {}) and (row(rec, t, j, i) or (0, 0, 0))[2] > 0
                         and t + 1 + row(rec, t, j, i)[4] <= k]
                t, p = max(known, key=lambda x: x[0]) if known else (-1, virtual_packet(j, -1, starts[j]))
                age = k - 1 - t
                if dist(tuple(p.cell), c) <= age or dist(tuple(p.next_cell), c) <= age:
                    return k, i, c, j, t0
    raise AssertionError("no translation whose cell a staler memory would forbid")


@pytest.mark.parametrize("how", ["lost", "deleted"])
def test_reach_removing_the_rows_that_made_a_packet_fresh_puts_the_cell_in_a_reach_set(how, reach_rec, tmp_path):
    rec = load(reach_rec)
    assert verify(rec).ok
    k, i, c, j, t0 = _reach_target(rec)

    def fn(rows):
        return [r if (r[0], r[1]) != (j, i) else (j, i, 0, "loss", 0) for r in rows if how == "lost"
                or (r[0], r[1]) != (j, i)]

    change_all = [change_rows(t, fn) for t in range(t0, k)]

    def change(topic, msg):
        for ch in change_all:
            data = ch(topic, msg)
            if data is not None:
                return data
        return None

    report = verify(load(rewrite(reach_rec, tmp_path / f"{how}.mcap", change)))
    f = next(f for f in report.findings if (f.tick, f.kind, f.robots[0]) == (k, REACH_SET, i))
    assert f.cells == (c,) and "reach set of MR" in f.detail
    assert not any(f.kind == INCOMPLETE for f in report.findings)  # not the strict rule


def test_reach_an_identical_duplicate_is_harmless(reach_rec, tmp_path):
    rec = load(reach_rec)
    k, i, _c, j = _strict_target(rec)
    fn = lambda rows: [(j, i, 2, "", 0) if (r[0], r[1]) == (j, i) else r for r in rows]  # noqa: E731
    assert verify(load(rewrite(reach_rec, tmp_path / "dup.mcap", change_rows(k - 1, fn)))).ok


def test_reach_a_fresh_blocked_set_is_in_force_and_an_unheld_one_is_not(reach_rec, tmp_path):
    rec = load(reach_rec)
    held = unheld = None
    for k, i, _b, c in translations(rec):
        for j, (p, _) in sorted(rec.packets.get(k - 1, {}).items()):
            r = row(rec, k - 1, j, i)
            if j == i or r is None or c in (tuple(p.cell), tuple(p.next_cell)):
                continue
            if held is None and r[2] >= 1 and r[4] == 0:
                held = (k, i, c, j, p)
            if unheld is None and r[2] == 0:
                unheld = (k, i, c, j, p)
    assert held and unheld
    k, i, c, j, p = held
    bad = rewrite(reach_rec, tmp_path / "blocked.mcap", change_packet(k - 1, j, blocked=(*p.blocked, c)))
    report = verify(load(bad))
    assert any((f.tick, f.kind, f.robots) == (k, BLOCKED, (i, j)) for f in report.findings), report.findings
    k, i, c, j, p = unheld
    ok = rewrite(reach_rec, tmp_path / "unheld.mcap", change_packet(k - 1, j, blocked=(*p.blocked, c)))
    assert not any(f.kind == BLOCKED for f in verify(load(ok)).findings)


# --- a shield that skips the widening -------------------------------------------------------

def careless_step(real):
    """Under reach: translate when the entered cell is outside the last known {cell, next} of every
    memory entry, ignoring the ages (every held packet treated as of tick k-1)."""
    def step(cfg, state, received, sensed, rng, news=NO_NEWS):
        if cfg.completeness != REACH:
            return real(cfg, state, received, sensed, rng, news)
        mem, _acc, _rej = update_memory(cfg.others, cfg.start_cells, state.tick, state.memory, received, news)
        full = dict(mem)
        for j, c in cfg.start_cells.items():
            if j != cfg.robot_id:
                full.setdefault(j, virtual_packet(j, -1, c))
        fake = tuple(sorted((j, dataclasses.replace(p, tick=state.tick - 1)) for j, p in full.items()))
        r = real(cfg, dataclasses.replace(state, memory=fake), (), sensed, rng, news)
        return dataclasses.replace(r, state=dataclasses.replace(r.state, memory=mem))
    return step


def test_a_shield_that_ignores_the_ages_is_caught(tmp_path, monkeypatch):
    monkeypatch.setattr(fleet_sim, "step", careless_step(fleet_sim.step))
    for scenario in ("paper-n3", "paper-n4"):
        for seed in range(8):
            path, res = record(tmp_path / f"careless-{scenario}-{seed}.mcap", scenario=scenario,
                               completeness="reach", drop=0.5, seed=seed, max_ticks=150)
            if res.violations:
                break
        else:
            continue
        break
    else:
        raise AssertionError("no seed made the careless shield enter a reach set")
    assert any(v.kind == "entered a cell in another robot's reach set" for v in res.violations)
    report = verify(load(path))
    assert any(f.kind == REACH_SET for f in report.findings)
    first_online = min(v.tick for v in res.violations if v.kind == "entered a cell in another robot's reach set")
    assert any(f.kind == REACH_SET and f.tick == first_online for f in report.findings)
