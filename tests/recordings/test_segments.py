"""Recordings in segments: a killed writer's file is readable, and ``fleet verify`` across a gap.

- The writer loses at most the tick in progress: a child process writing ticks is SIGKILLed right
  after it reported tick 3 flushed (a line on a pipe, no timing), and every flushed tick reads back
  from the file it left (no summary, no footer).
- ``fleet verify`` over segments (``run.mcap``, ``run.1.mcap``), made here by cutting the ticks
  ``a..b`` out of a real ``fleet sim --record`` file, as a recorder restart does: the gap is
  reported, nothing lost is a violation, and (hypothesis, over every gap) it is sound against the
  verdict on the whole file: every finding is one of the whole file's, and every finding of the
  whole file is found again unless its data were lost or the check is counted not checkable.
"""
from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import fleet.runtime.sim as fleet_sim
from fleet.wire import keys
from recordings.model import load, message_tick
from recordings.reader import scan, scan_file, segment_path
from recordings.recover import write_contents
from recordings.verify import (KINDS, REACH_SET, Gap, format_report, recorder_gaps, report_json,
                               verify)
from tests.recordings.test_verify_rules import careless_step, record

OCCUPIED = KINDS[0]


# --- a killed writer --------------------------------------------------------------------------

WRITER = """
import sys
from fleet.wire import keys, protocol
from recordings.model import load
from recordings.writer import McapRecorder
src = load(sys.argv[1])
w = McapRecorder(sys.argv[2], src.meta, "", flush_every_tick=False)
w.warm_up()
tick = None
for m in src.contents.messages:
    if m.topic.startswith("foxglove/"):
        continue
    if m.topic == keys.TICK:
        if tick is not None:
            w.end_tick()
            print(f"flushed {tick}", flush=True)
        tick = protocol.decode(m.data).tick
    w.write(m.topic, m.data, m.log_time)
print("done", flush=True)
sys.stdin.read()  # held open until the parent kills it
"""


def test_a_sigkilled_writer_loses_at_most_the_tick_in_progress(reach_rec, tmp_path) -> None:
    out = tmp_path / "killed.mcap"
    p = subprocess.Popen([sys.executable, "-c", WRITER, str(reach_rec), str(out)], stdin=subprocess.PIPE,
                         stdout=subprocess.PIPE, text=True, cwd=Path(__file__).parents[2])
    try:
        for line in p.stdout:
            if line.strip() == "flushed 3":
                os.kill(p.pid, signal.SIGKILL)
                break
        else:
            raise AssertionError("the writer never flushed tick 3")
    finally:
        p.kill()
        p.communicate()
    c = scan_file(out)
    assert not c.complete and c.stop_reason.startswith("truncated")
    ticks = {message_tick(m.topic, m.data) for m in c.messages if m.topic == keys.TICK}
    assert {0, 1, 2, 3} <= ticks
    raw = [(m.topic, m.data) for m in scan(reach_rec).messages if not m.topic.startswith("foxglove/")]
    tick4 = next(n for n, (t, d) in enumerate(raw) if t == keys.TICK and message_tick(t, d) == 4)
    got = [(m.topic, m.data) for m in c.messages if not m.topic.startswith("foxglove/")]
    assert got[:tick4] == raw[:tick4]  # everything before Tick(4), byte for byte, in order
    rec = load(out, allow_truncated=True)
    assert {0, 1, 2, 3} <= set(rec.ticks)


# --- segments with a gap ------------------------------------------------------------------------

def split(src: Path, out: Path, a: int, b: int, truncate: int = 0) -> Path:
    """``out`` and ``out.1``: the recording ``src`` without the messages of ticks ``a..b``, the
    earlier ticks in segment 0 (cut ``truncate`` bytes short, as a killed recorder leaves it), the
    later ones in segment 1, each with the run metadata, as ``fleet run --restart`` leaves them."""
    whole = scan(src)
    parts: tuple[list, list] = ([], [])
    late = False
    for m in whole.messages:
        t = message_tick(m.topic, m.data)
        if t is not None and a <= t <= b:
            late = True
            continue
        late = late or (t is not None and t > b)
        parts[t > b if t is not None else late].append(m)
    for n, msgs in enumerate(parts):
        write_contents(dataclasses.replace(whole, messages=msgs), segment_path(out, n))
    if truncate:
        data = out.read_bytes()
        out.write_bytes(data[:len(data) - truncate])
    return out


@pytest.fixture(scope="module")
def reach_rec(tmp_path_factory) -> Path:
    path, res = record(tmp_path_factory.mktemp("seg") / "reach.mcap", completeness="reach", drop=0.3)
    assert not res.violations and res.all_arrived
    return path


@pytest.fixture(scope="module")
def strict_rec(tmp_path_factory) -> Path:
    path, res = record(tmp_path_factory.mktemp("seg") / "strict.mcap", completeness="strict", drop=0.2)
    assert not res.violations
    return path


@pytest.fixture(scope="module")
def careless_rec(tmp_path_factory) -> Path:
    """A reach run whose shield ignores the ages: real violations, and verify finds them."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(fleet_sim, "step", careless_step(fleet_sim.step))
        for seed in range(8):
            path, res = record(tmp_path_factory.mktemp("seg") / f"careless-{seed}.mcap", scenario="paper-n4",
                               completeness="reach", drop=0.5, seed=seed, max_ticks=150)
            if len(verify(load(path)).findings) >= 3:
                return path
    raise AssertionError("no seed made the careless shield enter reach sets")


def test_a_gap_is_reported_and_what_it_lost_is_no_violation(reach_rec, tmp_path, fleet) -> None:
    whole = verify(load(reach_rec))
    assert whole.ok
    seg = split(reach_rec, tmp_path / "run.mcap", 10, 12, truncate=7)
    assert (tmp_path / "run.1.mcap").is_file() and not scan_file(seg).complete
    rec = load(seg)
    report = verify(rec)
    assert report.ok, format_report(rec, report)
    assert report.gaps == [Gap(10, 12)] and sum(report.unchecked.values()) > 0
    text = fleet("verify", seg)
    assert text.rc == 0 and "recording gap: ticks 10..12, recorder restart" in text.out, text.out
    assert "not checkable" in text.out
    j = fleet("verify", seg, "--json").json()
    assert j["ok"] and j["gaps"][0]["first"] == 10 and j["gaps"][0]["last"] == 12 and j["not_checkable"]
    assert report.ticks == whole.ticks - 3


def test_a_gap_at_the_start_and_a_single_file_has_none(reach_rec, tmp_path) -> None:
    assert recorder_gaps(load(reach_rec)) == []  # a missing message in one file is never excused
    report = verify(load(split(reach_rec, tmp_path / "run.mcap", 0, 4)))
    assert report.ok and report.gaps == [Gap(0, 4)]


def _key(f) -> tuple:
    return (f.kind, f.robots, f.cells, f.view)


def _excused(f, a: int, b: int, report) -> bool:
    """A finding of the whole file that the segments cannot show: its data were lost, or the
    check needing them is counted not checkable."""
    moves = f.view in ("robot/*/decision", "world/poses") and f.kind not in KINDS[5:7]
    lost = a - 1 <= f.tick <= b if moves else a <= f.tick <= b
    return lost or (f.tick, f.kind, f.robots[0]) in report.unchecked_at


@pytest.mark.parametrize("which", ["reach", "strict", "careless"])
@settings(max_examples=12, deadline=None)
@given(data=st.data())
def test_verify_across_a_gap_is_sound(which, reach_rec, strict_rec, careless_rec, tmp_path_factory, data) -> None:
    src = {"reach": reach_rec, "strict": strict_rec, "careless": careless_rec}[which]
    whole_rec = load(src)
    last = max(whole_rec.ticks)
    a = data.draw(st.integers(1, last - 4), label="first lost tick")
    b = data.draw(st.integers(a, min(a + 6, last - 3)), label="last lost tick")
    whole = verify(whole_rec)
    seg = verify(load(split(src, tmp_path_factory.mktemp("g") / "run.mcap", a, b)))
    assert seg.gaps == [Gap(a, b)]
    found = {(f.tick, *_key(f)) for f in whole.findings}
    for f in seg.findings:  # nothing false: the first state after the gap is the tick before's
        assert (f.tick, *_key(f)) in found or (f.kind == OCCUPIED and (f.tick - 1, *_key(f)) in found), f
    again = {(f.tick, *_key(f)) for f in seg.findings}
    for f in whole.findings:  # nothing passed that was not checked
        assert (f.tick, *_key(f)) in again or _excused(f, a, b, seg), f
    if which == "careless":
        assert any(f.kind == REACH_SET for f in whole.findings)


def test_a_violation_after_the_gap_is_still_found(careless_rec, tmp_path) -> None:
    """A gap well before a careless move leaves the knowledge it needs certain again."""
    whole = verify(load(careless_rec))
    f = max((f for f in whole.findings if f.kind == REACH_SET), key=lambda f: f.tick)
    seg = verify(load(split(careless_rec, tmp_path / "run.mcap", 1, 2)))
    assert any(_key(g) == _key(f) and g.tick == f.tick for g in seg.findings), [str(g) for g in seg.findings]
    assert report_json(load(tmp_path / "run.mcap"), seg)["ok"] is False
