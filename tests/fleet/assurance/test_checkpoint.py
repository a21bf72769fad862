"""Checkpoints of the knowledge-set search (fleet/assurance/checkpoint.py): a search stopped and
resumed reaches the fixpoint of one uninterrupted run, and every file that is not a checkpoint
of this instance, these options and this code is refused with exit 2, before any search."""
from __future__ import annotations

import hashlib
import json
import pickle
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from fleet.assurance import checkpoint, knowledge
from fleet.assurance.check import CheckOptions, Model, suite_scenario
from fleet.assurance.checkpoint import Checkpointing
from fleet.assurance.knowledge import KnowledgeSets
from fleet.assurance.quotient import Quotient
from fleet.cli.main import main
from fleet.wire.errors import UserError
from tests.fleet.assurance.test_interrupt import _default_sigint, _started

BETA_REACH = CheckOptions(shield="beta", completeness="reach", liveness=False)
TJ = suite_scenario("t-junction", 3)


class Stop(Exception):
    """Raised by a pause hook: the search stops between two expansions, as a killed process would."""


def _fresh(opts: CheckOptions = BETA_REACH) -> KnowledgeSets:
    return KnowledgeSets(Quotient(Model(TJ, opts)))


@pytest.mark.parametrize("at", [1, 40, 300])
def test_a_resumed_search_reaches_the_fixpoint_of_one_run(tmp_path: Path, at: int) -> None:
    """T-junction-n3 beta reach (581 pair cores): stopped after ``at`` expansions, written,
    loaded and run on, it has the pair cores and knowledge sets of the search that never stopped."""
    whole = _fresh()
    whole.run()
    path = tmp_path / "tj.ckpt"

    def pause(ks: KnowledgeSets) -> None:
        if ks.expansions == at:
            checkpoint.save(path, {"pair_cores": ks.count}, ks)
            raise Stop
    first = _fresh()
    with pytest.raises(Stop):
        first.run(pause=pause, every=0.0)
    assert first.work and first.expansions == at   # stopped short of the fixpoint
    _header, resumed = checkpoint.load(path, {"pair_cores": first.count})
    assert isinstance(resumed, KnowledgeSets) and resumed.expansions == at and resumed.started
    resumed.run()
    assert resumed.complete and resumed.violation is None and not resumed.work
    assert resumed.held() == whole.held() and resumed.count == whole.count == 581
    assert resumed.knowledge() == whole.knowledge()
    assert (resumed.merges, resumed.audited, resumed.parts_computed) == (whole.merges, whole.audited,
                                                                        whole.parts_computed)


class Clock:
    """A clock for knowledge.time: one second per reading, so the search's progress callback
    (every half second) and its checkpoints come at every expansion, whatever the machine."""

    def __init__(self) -> None:
        self.t = 0.0

    def perf_counter(self) -> float:
        self.t += 1.0
        return self.t

    def strftime(self, fmt: str) -> str:
        return "2026-01-01T00:00:00+0000"


def test_check_knowledge_writes_on_interrupt_and_resumes_to_the_same_proof(tmp_path: Path, monkeypatch) -> None:
    """Through check_knowledge: checkpoints written between expansions (periodic) and when its
    progress callback interrupts it; resumed, the result is the proof of one run (same pair
    cores, complete, exit 0), and the time of both runs is reported."""
    one = knowledge.check_knowledge(TJ, BETA_REACH)
    monkeypatch.setattr(knowledge, "time", Clock())
    monkeypatch.setattr(checkpoint, "time", Clock())
    path, told, calls = tmp_path / "tj.ckpt", [], []

    def asks(*_a) -> bool:
        calls.append(1)
        return len(calls) >= 30
    stopped = knowledge.check_knowledge(TJ, BETA_REACH, asks, ckpt=Checkpointing(path, 5.0, None, told.append))
    assert stopped.interrupted and not stopped.complete and len(calls) == 30
    written = [m for m in told if m.startswith(f"checkpoint {path}")]
    assert len(written) >= 3 and written[-1].startswith(f"checkpoint {path}: {stopped.states} pair cores")
    header = checkpoint.read_header(path)
    assert header["pair_cores"] == stopped.states and header["options"]["completeness"] == "reach"
    assert header["expansions"] == stopped.edges and header["capped"] is False
    resumed = knowledge.check_knowledge(TJ, BETA_REACH, ckpt=Checkpointing(None, 5.0, path, told.append))
    assert told[-1].startswith(f"resumed {path}: {stopped.states} pair cores")
    assert resumed.complete and resumed.exit_status == 0 and resumed.states == one.states == 581
    assert resumed.pair_classes == one.pair_classes and resumed.transitions == one.transitions
    assert resumed.tables["seconds_all_runs"] >= header["seconds"] > 0
    with pytest.raises(UserError, match="another absorb"):   # the memo is part of what is pinned
        knowledge.check_knowledge(TJ, BETA_REACH, absorb=False, ckpt=Checkpointing(None, 5.0, path))


def _written(tmp_path: Path, opts: CheckOptions = BETA_REACH) -> Path:
    """A checkpoint of T-junction-n3 after 10 expansions, with the header check_knowledge writes."""
    path = tmp_path / "tj.ckpt"
    ks = _fresh(opts)

    def pause(k: KnowledgeSets) -> None:
        if k.expansions == 10:
            header = {"method": "knowledge sets", "digest": checkpoint.code_digest(),
                      "instance": checkpoint.instance_of(TJ), "options": checkpoint.options_of(opts),
                      "absorb": True, "seconds": 1.0, "capped": False}
            checkpoint.save(path, header, k)
            raise Stop
    with pytest.raises(Stop):
        ks.run(pause=pause, every=0.0)
    return path


def _sealed(header: bytes, body: bytes, magic: bytes = checkpoint.MAGIC) -> bytes:
    """A checkpoint file from a header line and a pickle, with the checksum the loader checks."""
    return magic + header + body + hashlib.sha256(header + body).digest()


def _parts(path: Path) -> tuple[bytes, bytes]:
    """The header line and the pickle of a checkpoint file."""
    data = path.read_bytes()
    end = data.index(b"\n", len(checkpoint.MAGIC)) + 1
    return data[len(checkpoint.MAGIC):end], data[end:-checkpoint.SEAL]


ARGS = ["check", "--scenario", "t-junction", "--robots", "3", "--knowledge-sets", "--json"]


def _refused(capsys: pytest.CaptureFixture[str], argv: list[str], flag: str, words: str) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert flag in err and words in err and "Traceback" not in err, err


@pytest.mark.parametrize("merged, rule", [(False, "reach"), (True, "reach"), (True, "strict")])
def test_fleet_check_resumes_a_checkpoint_to_the_proof(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                       merged: bool, rule: str) -> None:
    """``--resume F`` alone: the proof of one run (with and without --merge-timers, under both
    rules), and F is kept as the checkpoint (it is not overwritten by a finished search)."""
    flags = [*(["--merge-timers"] if merged else []), "--completeness", rule]
    assert main([*ARGS, *flags]) == 0
    one = json.loads(capsys.readouterr().out.splitlines()[0])
    path = _written(tmp_path, CheckOptions(shield="beta", completeness=rule, liveness=False, merge_timers=merged))
    before = path.read_bytes()
    assert main([*ARGS, *flags, "--resume", str(path)]) == 0
    out, err = capsys.readouterr()
    line = json.loads(out.splitlines()[0])
    assert line["complete"] is True and line["states"] == one["states"] and f"resumed {path}: " in err
    assert line["pair_classes"] == one["pair_classes"] and path.read_bytes() == before


def test_a_checkpoint_of_other_options_or_code_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    path = _written(tmp_path)
    _refused(capsys, [*ARGS, "--completeness", "strict", "--resume", str(path)], "--resume",
             "another options: completeness 'reach' (now 'strict')")
    _refused(capsys, ["check", "--scenario", "2x2", "--robots", "3", "--knowledge-sets", "--resume", str(path)],
             "--resume", "another instance")
    monkeypatch.setattr(checkpoint, "code_digest", lambda: "0" * 64)
    _refused(capsys, [*ARGS, "--resume", str(path)], "--resume", "other code")


def test_the_code_digest_ignores_docstrings_and_comments_but_not_code() -> None:
    src = b'"""Doc."""\ndef f(x):\n    """Doc."""\n    return x + 1  # a comment\n'
    assert checkpoint._code(src) == checkpoint._code(b"def f(x):\n\n    return x + 1\n")
    assert checkpoint._code(src) != checkpoint._code(b"def f(x):\n    return x + 2\n")
    assert checkpoint._code(b'def f():\n    """Only a docstring."""\n') == checkpoint._code(b"def f():\n    pass\n")
    assert len(checkpoint.code_digest()) == 64


def test_files_that_are_not_checkpoints_are_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _refused(capsys, [*ARGS, "--resume", str(tmp_path / "missing.ckpt")], "--resume", "no such file")
    other = tmp_path / "notes.txt"
    other.write_text("hello\n")
    _refused(capsys, [*ARGS, "--resume", str(other)], "--resume", "is not a fleet check checkpoint")
    path = _written(tmp_path)
    data = path.read_bytes()
    cut = tmp_path / "cut.ckpt"
    cut.write_bytes(data[: len(data) // 2])
    _refused(capsys, [*ARGS, "--resume", str(cut)], "--resume", "is truncated or corrupt (its checksum")
    for at in (len(data) // 3, len(data) - checkpoint.SEAL - 5):   # one byte of the pickle changed
        bad = tmp_path / f"flip{at}.ckpt"
        bad.write_bytes(data[:at] + bytes([data[at] ^ 1]) + data[at + 1:])
        _refused(capsys, [*ARGS, "--resume", str(bad)], "--resume", "its checksum does not match")


@pytest.mark.parametrize("body, name", [
    (pickle.dumps(print), "builtins.print"),                                   # a function, not the model
    (b"\x80\x04\x8c\x15fleet.assurance.check\x8c\x17mock.inspect.attrgetter\x93.",  # a path through a module
     "fleet.assurance.check.mock.inspect.attrgetter"),
    (b"cfleet.assurance.checkpoint\nio\n.", "fleet.assurance.checkpoint.io"),   # a module re-exported
    (b"cfleet.mission.scenario\nPath\n.", "fleet.mission.scenario.Path"),      # a foreign class re-exported
    (b"crobot_agent.__main__\nmain\n.", "robot_agent.__main__.main"),         # an import that runs code
])
def test_a_checkpoint_builds_only_the_model_s_classes(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                      body: bytes, name: str) -> None:
    """Pickles that reach code through the allowed modules are refused, with a valid header and
    checksum, before anything is built or imported."""
    header, _body = _parts(_written(tmp_path))
    evil = tmp_path / "evil.ckpt"
    evil.write_bytes(_sealed(header, body))
    before = set(sys.modules)
    _refused(capsys, [*ARGS, "--resume", str(evil)], "--resume", f"refused to build {name}")
    assert "robot_agent.__main__" not in set(sys.modules) - before


def test_a_format_1_checkpoint_is_read_with_a_warning(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The first version wrote no checksum: such a file still resumes, and the user is told."""
    header, body = _parts(_written(tmp_path))
    old = tmp_path / "v1.ckpt"
    old.write_bytes(checkpoint.MAGIC_1 + header + body)
    assert main([*ARGS, "--resume", str(old)]) == 0
    assert "is of format 1 (no checksum): its integrity is not checked" in capsys.readouterr().err


def test_checkpoint_flags_are_checked_before_any_search(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    base = ["check", "--scenario", "t-junction", "--robots", "3"]
    _refused(capsys, [*base, "--checkpoint", str(tmp_path / "a.ckpt")], "--checkpoint", "only the --knowledge-sets")
    _refused(capsys, ["check", "--suite", "small", "--robots", "3", "--knowledge-sets", "--checkpoint",
                      str(tmp_path / "a.ckpt")], "--checkpoint", "not a suite")
    _refused(capsys, [*base, "--knowledge-sets", "--checkpoint", str(tmp_path / "no" / "a.ckpt")], "--checkpoint",
             "cannot write")
    _refused(capsys, [*base, "--knowledge-sets", "--checkpoint", str(tmp_path)], "--checkpoint", "is a directory")
    _refused(capsys, [*base, "--knowledge-sets", "--checkpoint", str(tmp_path / "a.ckpt"), "--checkpoint-every",
                      "0"], "--checkpoint-every", "expected minutes > 0")
    _refused(capsys, [*base, "--knowledge-sets", "--checkpoint-every", "5"], "--checkpoint-every",
             "only with --checkpoint FILE or --resume FILE")
    _refused(capsys, [*base, "--knowledge-sets", "--resume", ""], "--resume", "expected a file name")
    kept = _written(tmp_path)   # an earlier search's file is never overwritten by a fresh one
    _refused(capsys, [*base, "--knowledge-sets", "--checkpoint", str(kept)], "--checkpoint",
             f"{kept} exists (an earlier search?): go on with it by --resume {kept}")
    assert not list(tmp_path.glob("*.probe*")) and not list(tmp_path.glob("*.tmp"))


def test_a_capped_search_is_not_resumed(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A search that refused pair cores at --max-states writes no checkpoint (and says why), and a
    header saying so is refused: no resumed run of it could be complete."""
    path = tmp_path / "tj.ckpt"
    assert main([*ARGS, "--max-states", "50", "--checkpoint", str(path), "--checkpoint-every", "0.0001"]) == 1
    err = capsys.readouterr().err
    assert "no checkpoint written at the end: the search refused pair cores at --max-states 50" in err
    if path.exists():   # written before the bound was hit: resumable with a larger bound, and said so
        assert not checkpoint.read_header(path)["capped"] and f"{path} keeps the one written before" in err
    written = _written(tmp_path)
    line, body = _parts(written)
    header = {**json.loads(line), "capped": True, "max_states": 50}
    written.write_bytes(_sealed(json.dumps(header).encode() + b"\n", body))
    _refused(capsys, [*ARGS, "--resume", str(written)], "--resume", "stopped at --max-states 50")


def test_sigterm_writes_a_checkpoint_that_resumes(tmp_path: Path) -> None:
    """``fleet check`` stopped by SIGTERM writes its checkpoint (exit 1); a second run resumes it
    (here up to a state bound: exit 1 again, from where the first stopped)."""
    path = tmp_path / "c3.ckpt"
    cmd = [sys.executable, "-m", "fleet", "check", "--scenario", "3x3-centre", "--robots", "3", "--knowledge-sets",
           "--progress", "--json", "--checkpoint", str(path)]
    with subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, preexec_fn=_default_sigint) as p:
        try:
            _started(p)
            p.send_signal(signal.SIGTERM)
            out_b, err_b = p.communicate(timeout=300)
        finally:
            if p.poll() is None:
                p.kill()
    err = err_b.decode()
    assert p.returncode == 1 and "Traceback" not in err and f"checkpoint {path}" in err, err
    first = json.loads(out_b.decode().splitlines()[0])
    header = checkpoint.read_header(path)
    assert header["pair_cores"] == first["states"] > 0 and header["capped"] is False
    bound = first["states"] + 50
    again = subprocess.run([*cmd[:-2], "--resume", str(path), "--max-states", str(bound)], capture_output=True,
                           text=True, timeout=600)
    assert again.returncode == 1 and f"resumed {path}: {first['states']} pair cores" in again.stderr, again.stderr
    assert json.loads(again.stdout.splitlines()[0])["states"] == bound


def test_a_checkpoint_loads_in_a_fresh_interpreter(tmp_path: Path) -> None:
    """checkpoint.load imports the modules of the classes it may build itself: a program that
    imported only fleet.assurance.checkpoint can read a search back."""
    path = _written(tmp_path)
    code = ("import sys; from pathlib import Path; from fleet.assurance import checkpoint as c; "
            "assert 'fleet.assurance.knowledge' not in sys.modules; "
            f"p = Path({str(path)!r}); h = c.read_header(p); "
            "_h, ks = c.load(p, {k: h[k] for k in ('method', 'digest', 'instance', 'options', 'absorb')}); "
            "print(type(ks).__name__, ks.expansions)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0 and out.stdout.split() == ["KnowledgeSets", "10"], out.stderr
