"""Recordings of ``fleet sim --record``: verify, resim, tampering, determinism, info, bad input."""
from __future__ import annotations

import dataclasses
import os

import pytest
from mcap.writer import Writer

from fleet.wire import keys, protocol
from recordings.model import decode_meta, load
from recordings.reader import RawMessage, scan
from recordings.recover import write_contents


@pytest.mark.parametrize("which", ["n4_beta", "n3_alpha"])
def test_a_recorded_sim_passes_verify_and_resim(which, request, fleet):
    path = request.getfixturevalue(which)
    v = fleet("verify", path)
    assert v.rc == 0, v.out
    assert "OK" in v.out
    r = fleet("resim", path, "--json")
    assert r.rc == 0, r.out
    j = r.json()
    rec = load(path)
    assert j["ok"] and j["steps"] == sum(len(p) for p in rec.decisions.values()) > 0


def test_the_alpha_recording_shows_the_deadlock(n3_alpha, fleet):
    j = fleet("info", n3_alpha, "--json").json()
    assert j["shield"] == "alpha" and not j["all_arrived"]
    assert j["summary"]["deadlock"] is True
    assert j["shield_overrides"] > 0


def _rewrite(src, dst, change):
    """Copy ``src`` to ``dst`` with ``change(RawMessage) -> bytes | None`` applied to every message."""
    c = scan(src)
    c.messages = [dataclasses.replace(m, data=change(m) or m.data) for m in c.messages]
    write_contents(c, dst)
    return dst


def _decision(m: RawMessage):
    return protocol.decode(m.data) if m.topic == keys.DECISION else None


def _pick_shared_cell(rec):
    """A tick k+1 and two robots a, b whose cells differ at the start of k+1 (both recorded)."""
    for k1 in sorted(rec.decisions)[5:]:
        cells = rec.decision_cells(k1)
        if len(cells) >= 2 and k1 - 1 in rec.decisions:
            a, b = sorted(cells)[:2]
            return k1, a, b, cells[b]
    raise AssertionError("no suitable tick")


def test_a_decision_cell_altered_to_another_robots_cell_fails_verify_at_that_tick(n4_beta, tmp_path, fleet):
    rec = load(n4_beta)
    k1, a, b, cell = _pick_shared_cell(rec)

    def change(m):
        d = _decision(m)
        if d is not None and (d.tick, d.robot) == (k1, a):
            return protocol.encode(dataclasses.replace(d, cell=cell))
        return None

    bad = _rewrite(n4_beta, tmp_path / "shared.mcap", change)
    r = fleet("verify", bad, "--json")
    assert r.rc == 3
    first = r.json()["first"]
    # the state at the start of k1 is the outcome of tick k1 - 1
    assert (first["tick"], first["kind"], first["robots"], first["cells"]) == (
        k1 - 1, "two robots in one cell", sorted([a, b]), [list(cell)])
    assert first["view"] == "robot/*/decision"
    text = fleet("verify", bad)
    assert text.rc == 3 and f"tick {k1 - 1}: two robots in one cell" in text.out


def test_a_pose_cell_altered_to_another_robots_cell_fails_verify_at_that_tick(n4_beta, tmp_path, fleet):
    rec = load(n4_beta)
    k1, a, b, cell = _pick_shared_cell(rec)
    x, y = rec.grid.centre(cell)

    def change(m):
        if m.topic != keys.POSES:
            return None
        p = protocol.decode(m.data)
        if p.tick != k1:
            return None
        rows = tuple((r[0], x, y, r[3], cell[0], cell[1], r[6]) if r[0] == a else r for r in p.poses)
        return protocol.encode(dataclasses.replace(p, poses=rows))

    r = fleet("verify", _rewrite(n4_beta, tmp_path / "pose.mcap", change), "--json")
    assert r.rc == 3
    first = r.json()["first"]
    assert (first["tick"], first["kind"], first["robots"], first["view"]) == (
        k1 - 1, "two robots in one cell", sorted([a, b]), "world/poses")


def test_a_translation_without_announcement_fails_verify_at_that_tick(n4_beta, tmp_path, fleet):
    rec = load(n4_beta)
    occupied = {}
    choice = None
    for k in sorted(rec.decisions)[3:-1]:
        for i, d in sorted(rec.decisions[k].items()):
            nxt = rec.decisions.get(k + 1, {}).get(i)
            if nxt is None or tuple(nxt.cell) != tuple(d.cell) or d.dropout:
                continue  # want a robot that stayed during tick k with a complete inbox
            occupied = set(rec.decision_cells(k).values()) | set(rec.decision_cells(k + 1).values())
            blocked = {tuple(c) for p, _ in rec.packets.get(k - 1, {}).values() for c in p.blocked}
            announced = tuple(rec.packets[k - 1][i][0].next_cell)
            for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
                c = (d.cell[0] + dx, d.cell[1] + dy)
                if rec.grid.is_free(c) and c not in occupied and c not in blocked and c != announced:
                    choice = (k, i, c)
                    break
            if choice:
                break
        if choice:
            break
    assert choice, "no robot that stayed put next to a free cell"
    k, i, cell = choice

    def change(m):
        d = _decision(m)
        if d is not None and (d.tick, d.robot) == (k + 1, i):
            return protocol.encode(dataclasses.replace(d, cell=cell))
        return None

    r = fleet("verify", _rewrite(n4_beta, tmp_path / "unannounced.mcap", change), "--json")
    assert r.rc == 3
    first = r.json()["first"]
    assert (first["tick"], first["kind"], first["robots"], first["cells"]) == (
        k, "entered a cell it had not announced", [i], [list(cell)])


def test_resim_reports_a_divergence(n4_beta, tmp_path, fleet):
    rec = load(n4_beta)
    k = sorted(rec.decisions)[7]

    def change(m):
        d = _decision(m)
        if d is not None and (d.tick, d.robot) == (k, 2):
            return protocol.encode(dataclasses.replace(d, applied=(d.applied + 1) % 5))
        return None

    r = fleet("resim", _rewrite(n4_beta, tmp_path / "diverged.mcap", change))
    assert r.rc == 1
    assert f"DIVERGED at tick {k}: MR2 applied" in r.out


def test_same_seed_records_identical_message_streams(tmp_path, sim_record):
    args = ("--scenario", "paper-n4", "--shield", "beta", "--drop", "0.3", "--seed", "7")
    a = scan(sim_record(tmp_path / "a.mcap", *args))
    b = scan(sim_record(tmp_path / "b.mcap", *args))
    triples = [(m.topic, m.log_time, m.data) for m in a.messages]
    assert triples == [(m.topic, m.log_time, m.data) for m in b.messages]
    assert {m.topic for m in a.messages} >= {keys.TICK, keys.POSES, keys.DECISION, keys.PACKET, keys.COMMAND,
                                             keys.DELIVERY, keys.SUMMARY, "foxglove/robots", "foxglove/shield"}
    ma, mb = (decode_meta(dict(c.metadata[0].metadata)) for c in (a, b))
    assert {k for k in ma.keys() | mb.keys() if ma.get(k) != mb.get(k)} <= {"created_wall_clock", "command_line"}
    assert [x.data for x in a.attachments] == [x.data for x in b.attachments]


def test_info_json_counts_and_losses(n4_beta, fleet):
    j = fleet("info", n4_beta, "--json").json()
    rec = load(n4_beta)
    assert j["channels"] == rec.contents.channel_counts()
    assert j["ticks"] == len(rec.ticks) == j["summary"]["ticks"]
    assert j["robots"] == [1, 2, 3, 4] and j["seed"] == 0 and j["scenario"] == "paper-n4"
    assert j["packets_sent"] == j["summary"]["packets_sent"] and j["packets_dropped"] == j["summary"]["packets_dropped"]
    assert len(j["links"]) == 12
    assert sum(v["offered"] for v in j["links"].values()) == j["packets_sent"]
    assert 0.05 < j["drop_rate"] < 0.35
    assert j["shield_overrides"] == j["summary"]["shield_overrides"]
    assert j["all_arrived"] is True and j["arrived"] == [True] * 4
    text = fleet("info", n4_beta).out
    assert "robot/*/decision" in text and "1:2" in text and "All arrived:       yes" in text


def test_replay_timeline(n4_beta, fleet):
    r = fleet("replay", n4_beta)
    assert r.rc == 0
    lines = r.out.splitlines()
    assert lines[0].startswith("tick    0")
    assert sum(1 for ln in lines if ln.startswith("tick ")) == len(load(n4_beta).ticks)
    assert "OVERRIDE" in r.out and "summary: all_arrived=True" in r.out


def _no_metadata_mcap(path):
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start()
        cid = w.register_channel("x", "json", 0)
        w.add_message(cid, 0, b"{}", 0)
        w.finish()
    return path


@pytest.mark.parametrize("command", ["info", "verify", "resim", "replay"])
def test_bad_input_is_a_clear_message_and_exit_2(command, tmp_path, fleet):
    text = tmp_path / "notes.mcap"
    text.write_text("not an mcap file\n")
    cases = {tmp_path / "missing.mcap": "no such file", text: "not an MCAP file",
             _no_metadata_mcap(tmp_path / "bare.mcap"): "no 'run' metadata", tmp_path: "is a directory"}
    for path, msg in cases.items():
        r = fleet(command, path)
        assert r.rc == 2, (command, path, r.out, r.err)
        assert str(path) in r.err and msg in r.err, r.err
        assert "Traceback" not in r.err


def test_bad_input_to_recover(tmp_path, fleet):
    r = fleet("recover", tmp_path / "missing.mcap", tmp_path / "out.mcap")
    assert r.rc == 2 and "missing.mcap: no such file" in r.err


def test_truncated_file_is_refused_with_the_recover_hint(n4_beta, tmp_path, fleet):
    cut = tmp_path / "cut.mcap"
    data = n4_beta.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    r = fleet("verify", cut)
    assert r.rc == 2 and "truncated" in r.err and "fleet recover" in r.err
    info = fleet("info", cut, "--json")  # info still describes what is readable
    assert info.rc == 0 and info.json()["complete"] is False


@pytest.mark.parametrize("fraction", [0.3, 0.6, 0.9, 0.999])
def test_recover_salvages_every_complete_chunk(fraction, tmp_path, fleet, sim_record):
    args = ("--scenario", "paper-n4", "--drop", "0.2", "--seed", "3")
    full = sim_record(tmp_path / "full.mcap", *args)
    data = full.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * fraction)])
    broken = scan(cut)
    r = fleet("recover", cut, tmp_path / "fixed.mcap", "--json")
    assert r.rc == 0
    fixed = scan(tmp_path / "fixed.mcap")
    assert fixed.complete
    assert r.json()["messages"] == len(fixed.messages) == len(broken.messages) > 0
    whole = scan(full)
    assert [(m.topic, m.log_time, m.data) for m in fixed.messages] == \
        [(m.topic, m.log_time, m.data) for m in whole.messages[: len(fixed.messages)]]
    assert fleet("verify", tmp_path / "fixed.mcap").rc == 0
    assert os.path.getsize(tmp_path / "fixed.mcap") > 0


def test_the_recorders_default_output_is_named_by_scenario_and_time():
    import re

    from recordings.writer import default_path
    p = default_path("paper-n4")
    assert p.parent.name == "recordings"
    assert re.fullmatch(r"paper-n4-\d{8}-\d{6}\.mcap", p.name)
