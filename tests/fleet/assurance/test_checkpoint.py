"""Checkpoints of the knowledge-set search (fleet/assurance/checkpoint.py): a search stopped and
resumed reaches the fixpoint of one uninterrupted run, and every file that is not a checkpoint
of this instance, these options and this code is refused with exit 2, before any search."""
from __future__ import annotations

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


def test_check_knowledge_writes_on_interrupt_and_resumes_to_the_same_proof(tmp_path: Path) -> None:
    """Through check_knowledge: interrupted by its progress callback, it writes the checkpoint;
    resumed, the result is the proof of one run (same pair cores, complete, exit 0), and the
    time of both runs is reported."""
    path, told = tmp_path / "tj.ckpt", []
    one = knowledge.check_knowledge(TJ, BETA_REACH)
    asks = iter([False, True])
    stopped = knowledge.check_knowledge(TJ, BETA_REACH, lambda *a: next(asks, True),
                                        ckpt=Checkpointing(path, 3600.0, None, told.append))
    if stopped.complete:   # the whole search fitted between two progress calls: nothing to resume
        pytest.skip("the search finished before its progress callback was asked twice")
    assert stopped.interrupted and path.exists() and told[-1].startswith(f"checkpoint {path}")
    header = checkpoint.read_header(path)
    assert header["pair_cores"] == stopped.states and header["options"]["completeness"] == "reach"
    resumed = knowledge.check_knowledge(TJ, BETA_REACH, ckpt=Checkpointing(None, 3600.0, path, told.append))
    assert told[-1].startswith(f"resumed {path}: {stopped.states} pair cores")
    assert resumed.complete and resumed.exit_status == 0 and resumed.states == one.states == 581
    assert resumed.pair_classes == one.pair_classes
    assert resumed.tables["seconds_all_runs"] >= header["seconds"]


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


ARGS = ["check", "--scenario", "t-junction", "--robots", "3", "--knowledge-sets", "--json"]


def _refused(capsys: pytest.CaptureFixture[str], argv: list[str], flag: str, words: str) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert flag in err and words in err and "Traceback" not in err, err


def test_fleet_check_resumes_a_checkpoint_to_the_proof(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = _written(tmp_path)
    assert main([*ARGS, "--resume", str(path)]) == 0
    out, err = capsys.readouterr()
    line = json.loads(out.splitlines()[0])
    assert line["complete"] is True and line["states"] == 581 and f"resumed {path}: " in err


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
    _refused(capsys, [*ARGS, "--resume", str(cut)], "--resume", "is truncated or corrupt")
    head = data[: data.index(b"\n", len(checkpoint.MAGIC)) + 1]
    evil = tmp_path / "evil.ckpt"
    evil.write_bytes(head + pickle.dumps(print))     # a pickle that builds a function, not the model
    _refused(capsys, [*ARGS, "--resume", str(evil)], "--resume", "refused to build builtins.print")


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


def test_a_capped_search_is_not_resumed(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A search that refused pair cores at --max-states writes no checkpoint (and says why), and a
    header saying so is refused: no resumed run of it could be complete."""
    path = tmp_path / "tj.ckpt"
    assert main([*ARGS, "--max-states", "50", "--checkpoint", str(path), "--checkpoint-every", "0.0001"]) == 1
    assert not path.exists() or not checkpoint.read_header(path)["capped"]
    assert "no checkpoint written" in capsys.readouterr().err
    written = _written(tmp_path)
    data = written.read_bytes()
    end = data.index(b"\n", len(checkpoint.MAGIC))
    header = {**json.loads(data[len(checkpoint.MAGIC):end]), "capped": True, "max_states": 50}
    written.write_bytes(checkpoint.MAGIC + json.dumps(header).encode() + data[end:])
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
