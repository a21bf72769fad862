"""Checkpoints of a long proof: ``fleet check --knowledge-sets --checkpoint FILE`` and ``--resume FILE``.

A knowledge-set fixpoint on 2x3-n3 runs for hours, longer than a machine stays up or a session
lasts.  A checkpoint is the whole search object (:class:`fleet.assurance.knowledge.KnowledgeSets`
with its quotient and model: the pair cores, the knowledge sets, the worklist, every memo), written
between two expansions, so a resumed search goes on exactly where the first one stopped, and
its fixpoint is the one an uninterrupted run reaches (tests/fleet/assurance/test_checkpoint.py).

*Why a resumed proof is a proof.*  The fixpoint is a function of the instance, the options and
the code of the model (robot_agent's ``step()``, the monitor, the checker).  The header pins all
three: the instance (map, robots, starts, targets), every option but ``--max-states`` (and
liveness, never computed here), and a SHA-256 of the code of those packages (:func:`code_digest`:
their syntax trees, so a comment or docstring may change).  Resuming with any of them
changed is refused (exit 2), and so is a checkpoint whose search refused a pair core at
``--max-states`` (that core is not in the worklist, so no resumed run could be complete).

The file: a magic line, one line of JSON (the header: readable with ``head -2``), then a pickle.
It is written to ``FILE.tmp`` and renamed, so a crash while writing keeps the previous one.  A
pickle can run code when loaded, so a checkpoint is trusted like a script: only your own files.
As a second line of defence the loader builds nothing but the classes of the model's own
packages and a few builtin containers (:class:`_Unpickler`); anything else is refused.
"""
from __future__ import annotations

import ast
import gc
import hashlib
import io
import json
import os
import pickle
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from fleet.mission.scenario import Scenario
from fleet.wire.errors import UserError

MAGIC = b"as-shield-fleet checkpoint 1\n"
ROOT = Path(__file__).resolve().parents[2]
# the packages the fixpoint is a function of (their source is hashed into every header)
SOURCES = ("robot_agent", "fleet/assurance", "fleet/safety", "fleet/mission")
ALLOWED_MODULES = tuple(s.replace("/", ".") for s in SOURCES)
ALLOWED_BUILTINS = {("collections", "deque"), ("builtins", "set"), ("builtins", "frozenset")}


def code_digest() -> str:
    """SHA-256 over the path and code of every ``.py`` file of :data:`SOURCES` (sorted) but this
    one; the code is the syntax tree without docstrings, so comments, docstrings and layout may
    change."""
    h = hashlib.sha256()
    for src in SOURCES:
        for f in sorted((ROOT / src).rglob("*.py")):
            if f.resolve() == Path(__file__).resolve():
                continue  # this file writes and reads checkpoints; the fixpoint is not a function of it
            h.update(f.relative_to(ROOT).as_posix().encode() + b"\0" + _code(f.read_bytes()).encode() + b"\0")
    return h.hexdigest()


def _code(source: bytes) -> str:
    """The syntax tree of ``source`` without docstrings, as text (what the interpreter runs)."""
    tree = ast.parse(source)
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            body = node.body
            if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant) \
                    and isinstance(body[0].value.value, str):
                node.body = body[1:] or [ast.Pass()]
    return ast.dump(tree)


def instance_of(sc: Scenario) -> dict:
    """What names an instance in a header: its map rows and every robot's id, start, heading, target."""
    return {"name": sc.name, "map": list(sc.grid.rows()), "r_d": sc.r_d, "e": sc.e,
            "robots": [[r.robot_id, list(r.start), r.heading, list(r.target), r.target_heading]
                       for r in sc.robots]}


def options_of(opts: object) -> dict:
    """The options that fix the fixpoint: every field of CheckOptions but the state bound and
    ``liveness`` (a compositional proof computes no liveness either way)."""
    d = asdict(opts)
    d.pop("max_states", None)
    d.pop("liveness", None)
    return d


class _Unpickler(pickle.Unpickler):
    """Builds only classes of :data:`ALLOWED_MODULES` and the containers of :data:`ALLOWED_BUILTINS`."""

    def find_class(self, module: str, name: str):
        if (module, name) in ALLOWED_BUILTINS or any(module == m or module.startswith(m + ".")
                                                      for m in ALLOWED_MODULES):
            obj = super().find_class(module, name)
            if isinstance(obj, type):
                return obj
        raise pickle.UnpicklingError(f"refused to build {module}.{name} (not a class of the model)")


def save(path: Path, header: Mapping, obj: object) -> int:
    """Write ``obj`` with ``header`` to ``path`` atomically; returns the bytes written."""
    tmp = path.with_name(path.name + ".tmp")
    enabled = gc.isenabled()
    gc.disable()  # pickling allocates nothing the collector could free; it only slows it down
    try:
        with open(tmp, "wb") as f:
            f.write(MAGIC)
            f.write(json.dumps(dict(header), sort_keys=True).encode() + b"\n")
            pickle.dump(obj, f, protocol=5)
            f.flush()
            os.fsync(f.fileno())
            size = f.tell()
        os.replace(tmp, path)
    except OSError as exc:
        raise UserError("--checkpoint", f"cannot write {path}: {exc.strerror or exc}") from None
    finally:
        if enabled:
            gc.enable()
    return size


def read_header(path: Path) -> dict:
    """The header of checkpoint ``path`` (a UserError naming the file if it is not one)."""
    with _open(path) as f:
        return _header(f, path)


def load(path: Path, expect: Mapping) -> tuple[dict, object]:
    """The header and search object of checkpoint ``path``, after checking that every key of
    ``expect`` (digest, instance, options, method) is what the header says."""
    with _open(path) as f:
        header = _header(f, path)
        for key, want in expect.items():
            if header.get(key) != want:
                raise UserError("--resume", f"{path} was written for {_differs(key, header.get(key), want)}; "
                                            "start afresh (without --resume) or resume with what it was written for")
        if header.get("capped"):
            raise UserError("--resume", f"{path} stopped at --max-states {header.get('max_states')}: the pair "
                                        "cores it refused are not in its worklist, so no resumed search could be "
                                        "complete; start afresh with a larger --max-states")
        enabled = gc.isenabled()
        gc.disable()  # 10^7 containers: the collector's passes would dominate the load
        try:
            obj = _Unpickler(f).load()
        except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError, ImportError,
                IndexError, KeyError, MemoryError) as exc:
            raise UserError("--resume", f"{path} is truncated or corrupt ({type(exc).__name__}: {exc})") from None
        finally:
            if enabled:
                gc.enable()
    return header, obj


def _open(path: Path) -> io.BufferedReader:
    try:
        return open(path, "rb")
    except FileNotFoundError:
        raise UserError("--resume", f"{path}: no such file") from None
    except OSError as exc:
        raise UserError("--resume", f"cannot read {path}: {exc.strerror or exc}") from None


def _header(f: io.BufferedReader, path: Path) -> dict:
    if f.read(len(MAGIC)) != MAGIC:
        raise UserError("--resume", f"{path} is not a fleet check checkpoint (no '{MAGIC.decode().strip()}' line)")
    try:
        header = json.loads(f.readline())
    except ValueError as exc:
        raise UserError("--resume", f"{path}: its header line is not JSON ({exc})") from None
    if not isinstance(header, dict):
        raise UserError("--resume", f"{path}: its header line is not a JSON object")
    return header


def _differs(key: str, have: object, want: object) -> str:
    """Say what differs between a header's ``key`` and this run's, briefly."""
    if key == "digest":
        return "other code (robot_agent, fleet/assurance, fleet/safety or fleet/mission changed since)"
    if isinstance(have, dict) and isinstance(want, dict):
        diff = [f"{k} {have.get(k)!r} (now {want.get(k)!r})" for k in sorted(set(have) | set(want))
                if have.get(k) != want.get(k)]
        return f"another {key}: " + ", ".join(diff)
    return f"another {key}: {have!r} (now {want!r})"


@dataclass(frozen=True)
class Checkpointing:
    """Where a long knowledge-set search keeps its checkpoints: ``path`` written every ``every``
    seconds and when the search is interrupted; ``resume`` the checkpoint to go on from (it may
    be ``path`` itself); ``tell`` reports each write and resume."""

    path: Path | None = None
    every: float = 1800.0
    resume: Path | None = None
    tell: Callable[[str], None] = lambda _msg: None


def kept_run(ckpt: Checkpointing, sc: Scenario, opts: object, absorb: bool, fresh: Callable[[], Any],
             progress: Callable | None, cls: type) -> Any:
    """Run a knowledge-set search (``fresh()``, or the one resumed from ``ckpt.resume``, which must
    be a ``cls``) with checkpoints: every ``ckpt.every`` seconds between two expansions, and when
    it is interrupted; none once it has refused a pair core at its state bound (said why)."""
    expect = {"method": "knowledge sets", "digest": code_digest(), "instance": instance_of(sc),
              "options": options_of(opts), "absorb": absorb}
    t0 = time.perf_counter()

    def keep(ks: Any) -> None:
        if ckpt.path is None or ks.capped:
            return
        header = {**expect, "pair_cores": ks.count, "queued": len(ks.work), "expansions": ks.expansions,
                  "transitions": ks.transitions, "max_states": ks.max_states, "capped": ks.capped,
                  "seconds": round(ks.seconds_before + time.perf_counter() - t0, 1),
                  "written": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
        size = save(ckpt.path, header, ks)
        ckpt.tell(f"checkpoint {ckpt.path}: {ks.count} pair cores, {len(ks.work)} queued, {size / 2**20:.0f} MiB")

    if ckpt.resume is not None:
        header, ks = load(ckpt.resume, expect)
        if not isinstance(ks, cls):
            raise UserError("--resume", f"{ckpt.resume} holds no knowledge-set search")
        ks.max_states, ks.seconds_before = opts.max_states, float(header.get("seconds", 0.0))
        ckpt.tell(f"resumed {ckpt.resume}: {ks.count} pair cores, {len(ks.work)} queued, "
                  f"{ks.seconds_before:.0f} s of search so far")
    else:
        ks = fresh()
    ks.run(progress, keep if ckpt.path is not None else None, ckpt.every)
    if ckpt.path is not None and ks.capped:
        ckpt.tell(f"no checkpoint written to {ckpt.path}: the search refused pair cores at --max-states "
                  f"{ks.max_states}, so it could not be resumed to a proof")
    elif ks.interrupted:
        keep(ks)
    return ks


__all__ = ["MAGIC", "Checkpointing", "code_digest", "kept_run", "instance_of", "load", "options_of", "read_header", "save"]
