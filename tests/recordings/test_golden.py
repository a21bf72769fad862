"""Behaviour is pinned: the same seeds give the same recordings, bit for bit apart from wall-clock
and provenance fields, as the golden files recorded before the architecture redesign.

Regenerate a golden file only for an intended change of behaviour, with the command in GOLDEN.
"""
from __future__ import annotations

from pathlib import Path

import pytest

from fleet.cli.main import main
from recordings.reader import scan

DATA = Path(__file__).resolve().parents[1] / "data"
GOLDEN = {
    "golden-reach.mcap": ["--scenario", "paper-n4", "--drop", "0.2", "--delay", "0.8", "--jitter", "0.4",
                          "--halt", "4@6", "--rejoin", "4@20", "--seed", "3"],
    "golden-strict.mcap": ["--scenario", "paper-n4", "--completeness", "strict", "--drop", "0.2",
                           "--seed", "3"],
}
PROVENANCE = {"versions", "command_line", "created_wall_clock"}  # who/when, not what happened


def _contents(path: Path) -> tuple:
    c = scan(path)
    assert c.complete, c.stop_reason
    msgs = [(m.topic, m.log_time, m.publish_time, m.data) for m in c.messages]
    meta = [(md.name, {k: v for k, v in md.metadata.items() if k not in PROVENANCE}) for md in c.metadata]
    atts = [(a.name, a.data) for a in c.attachments]
    return msgs, meta, atts


@pytest.mark.parametrize("name", sorted(GOLDEN))
def test_a_recording_equals_its_golden_file(name: str, tmp_path, capsys) -> None:
    out = tmp_path / name
    assert main(["sim", *GOLDEN[name], "--record", str(out)]) == 0
    capsys.readouterr()
    got, want = _contents(out), _contents(DATA / name)
    assert len(got[0]) == len(want[0])
    for i, (a, b) in enumerate(zip(got[0], want[0])):
        assert a == b, f"message {i} ({b[0]}, log_time {b[1]}) differs"
    assert got[1:] == want[1:]
