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

The file: a magic line, one line of JSON (the header: readable with ``head -2``), a pickle, and
a SHA-256 of the header line and the pickle (the last 32 bytes), checked before anything is
unpickled: a damaged file is refused, never resumed to a smaller "proof".  After loading, the
search's own scenario and options are compared with this run's too.  The file is written to
``FILE.tmp`` and renamed, so a crash while writing keeps the previous one.  A pickle can run code
when loaded, so a checkpoint is trusted like a script: only your own files (the checksum detects
damage, not a forger).  As a second line of defence the loader builds only the exact classes a
search holds (:data:`CLASSES`), looked up in modules already imported, never importing one.
Files of format 1 (no checksum, written by the first version) are still read, with a warning.
"""
from __future__ import annotations

import ast
import gc
import hashlib
import importlib
import sys
import io
import json
import os
import pickle
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

from fleet.mission.scenario import Scenario
from fleet.wire.errors import UserError

MAGIC = b"as-shield-fleet checkpoint 2\n"
MAGIC_1 = b"as-shield-fleet checkpoint 1\n"   # format 1: no checksum (read with a warning)
SEAL = 32                                     # bytes of the SHA-256 trailer
# the packages the fixpoint is a function of (their source is hashed into every header)
SOURCES = ("robot_agent", "fleet/assurance", "fleet/safety", "fleet/mission")
# the classes a knowledge-set search holds (module, qualified name): nothing else is built
CLASSES = frozenset({
    ("collections", "deque"),
    ("fleet.assurance.check", "CheckOptions"), ("fleet.assurance.check", "Model"), ("fleet.assurance.check", "_Table"),
    ("fleet.assurance.knowledge", "KnowledgeSets"), ("fleet.assurance.quotient", "Out"),
    ("fleet.assurance.quotient", "Part"), ("fleet.assurance.quotient", "Quotient"),
    ("fleet.mission.scenario", "RobotSpec"), ("fleet.mission.scenario", "Scenario"),
    ("fleet.safety.ledger", "Distances"), ("fleet.safety.ledger", "Known"), ("fleet.safety.ledger", "Ledger"),
    ("robot_agent.abstraction", "Input"), ("robot_agent.controller", "DijkstraController"),
    ("robot_agent.grid", "GridMap"), ("robot_agent.memory", "TickNews"), ("robot_agent.packet", "Packet"),
    ("robot_agent.step", "RobotConfig"), ("robot_agent.step", "RobotState")})


def code_digest() -> str:
    """SHA-256 over the path and code of every ``.py`` file of :data:`SOURCES` (sorted) but this
    one; the code is the syntax tree without docstrings, so comments, docstrings and layout may
    change."""
    h = hashlib.sha256()
    for src in SOURCES:
        folder = Path(importlib.import_module(src.replace("/", ".")).__file__).resolve().parent
        files = sorted(folder.rglob("*.py"))
        if not files:  # pragma: no cover - an installation without the package's source
            raise UserError("--checkpoint", f"no source of {src} under {folder} to pin the checkpoint to")
        for f in files:
            if f == Path(__file__).resolve():
                continue  # this file writes and reads checkpoints; the fixpoint is not a function of it
            name = f"{src}/{f.relative_to(folder).as_posix()}"
            h.update(name.encode() + b"\0" + _code(f.read_bytes()).encode() + b"\0")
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
    """Builds only the classes of :data:`CLASSES`, from modules already imported (:func:`load`
    imports the modules of that list first; a module a pickle names is never imported: an import
    may run code), and only the class named, never an attribute path through it."""

    def find_class(self, module: str, name: str):
        mod = sys.modules.get(module)
        obj = getattr(mod, name, None) if (module, name) in CLASSES and mod is not None else None
        if isinstance(obj, type) and (obj.__module__, obj.__qualname__) == (module, name):
            return obj
        raise pickle.UnpicklingError(f"refused to build {module}.{name} (not a class of the model)")


class _Sealed(io.RawIOBase):
    """A file writer that hashes what it writes (the checkpoint's trailer)."""

    def __init__(self, f: io.BufferedWriter) -> None:
        self.f, self.h = f, hashlib.sha256()

    def writable(self) -> bool:
        return True

    def write(self, b) -> int:
        self.h.update(b)
        return self.f.write(b)


def save(path: Path, header: Mapping, obj: object) -> int:
    """Write ``obj`` with ``header`` to ``path`` atomically, sealed; returns the bytes written.
    Any failure leaves ``path`` as it was (and no ``.tmp``) and is a UserError naming the file."""
    tmp = path.with_name(path.name + ".tmp")
    enabled = gc.isenabled()
    gc.disable()  # pickling allocates nothing the collector could free; it only slows it down
    try:
        with open(tmp, "wb") as f:
            f.write(MAGIC)
            sealed = _Sealed(f)
            sealed.write(json.dumps(dict(header), sort_keys=True).encode() + b"\n")
            pickle.dump(obj, sealed, protocol=5)
            f.write(sealed.h.digest())
            f.flush()
            os.fsync(f.fileno())
            size = f.tell()
        os.replace(tmp, path)
    except BaseException as exc:
        tmp.unlink(missing_ok=True)
        if isinstance(exc, OSError):
            raise UserError("--checkpoint", f"cannot write {path}: {exc.strerror or exc}") from None
        if isinstance(exc, Exception):
            raise UserError("--checkpoint", f"cannot write {path} ({type(exc).__name__}: {exc})") from None
        raise  # KeyboardInterrupt, SystemExit: the previous checkpoint is kept
    finally:
        if enabled:
            gc.enable()
    return size


def read_header(path: Path) -> dict:
    """The header of checkpoint ``path`` (a UserError naming the file if it is not one)."""
    with _open(path) as f:
        return _header(f, path)[0]


def load(path: Path, expect: Mapping, warn: Callable[[str], None] = lambda _m: None) -> tuple[dict, object]:
    """The header and search object of checkpoint ``path``, after checking that every key of
    ``expect`` (digest, instance, options, method) is what the header says and that the file is
    whole (its SHA-256 trailer); ``warn`` is told when a format-1 file has no trailer to check."""
    with _open(path) as f:
        header, version = _header(f, path)
        for key, want in expect.items():
            if header.get(key) != want:
                raise UserError("--resume", f"{path} was written for {_differs(key, header.get(key), want)}; "
                                            "start afresh (without --resume) or resume with what it was written for")
        if header.get("capped"):
            raise UserError("--resume", f"{path} stopped at --max-states {header.get('max_states')}: the pair "
                                        "cores it refused are not in its worklist, so no resumed search could be "
                                        "complete; start afresh with a larger --max-states")
        if version == 2:
            _check_seal(f, path)
        else:
            warn(f"{path} is of format 1 (no checksum): its integrity is not checked")
        for module in sorted({m for m, _name in CLASSES}):
            importlib.import_module(module)  # our own list, imported by us: the pickle names none
        enabled = gc.isenabled()
        gc.disable()  # 10^7 containers: the collector's passes would dominate the load
        try:
            obj = _Unpickler(f).load()
        except Exception as exc:  # noqa: BLE001 - any failure of a damaged or foreign pickle is the file's
            raise UserError("--resume", f"{path} is truncated or corrupt ({type(exc).__name__}: {exc})") from None
        finally:
            if enabled:
                gc.enable()
    return header, obj


def _check_seal(f: io.BufferedReader, path: Path) -> None:
    """The SHA-256 of the header line and the pickle against the trailer; ``f`` is left at the pickle."""
    start = len(MAGIC)
    f.seek(0, os.SEEK_END)
    end = f.tell() - SEAL
    if end <= start:
        raise UserError("--resume", f"{path} is truncated or corrupt (shorter than its checksum)")
    f.seek(start)
    h, left = hashlib.sha256(), end - start
    while left:
        chunk = f.read(min(left, 1 << 22))
        if not chunk:  # pragma: no cover - the file shrank while read
            raise UserError("--resume", f"{path} is truncated or corrupt (shorter than it was)")
        h.update(chunk)
        left -= len(chunk)
    if f.read(SEAL) != h.digest():
        raise UserError("--resume", f"{path} is truncated or corrupt (its checksum does not match)")
    f.seek(start)
    f.readline()  # the header line again: the pickle follows


def _open(path: Path) -> io.BufferedReader:
    try:
        return open(path, "rb")
    except FileNotFoundError:
        raise UserError("--resume", f"{path}: no such file") from None
    except OSError as exc:
        raise UserError("--resume", f"cannot read {path}: {exc.strerror or exc}") from None


def _header(f: io.BufferedReader, path: Path) -> tuple[dict, int]:
    """The header of an open checkpoint and its format (1 or 2); ``f`` is left after the header."""
    magic = f.read(len(MAGIC))
    if magic not in (MAGIC, MAGIC_1):
        raise UserError("--resume", f"{path} is not a fleet check checkpoint (no '{MAGIC.decode().strip()}' line)")
    try:
        header = json.loads(f.readline(1 << 20))
    except (ValueError, RecursionError) as exc:
        raise UserError("--resume", f"{path}: its header line is not JSON ({type(exc).__name__})") from None
    if not isinstance(header, dict):
        raise UserError("--resume", f"{path}: its header line is not a JSON object")
    return header, 2 if magic == MAGIC else 1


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
    be a ``cls`` of this scenario and these options) with checkpoints: every ``ckpt.every``
    seconds between two expansions, and when it is interrupted; none once it has refused a pair
    core at its state bound (said why).  A checkpoint that cannot be written is reported and
    the search goes on (a full disk does not end hours of search)."""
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
        ckpt.tell(f"writing checkpoint {ckpt.path} ({ks.count} pair cores, {len(ks.work)} queued)")
        try:
            size = save(ckpt.path, header, ks)
        except UserError as exc:
            ckpt.tell(f"checkpoint not written: {exc.message}; the search goes on")
            return
        ckpt.tell(f"checkpoint {ckpt.path}: {ks.count} pair cores, {len(ks.work)} queued, {size / 2**20:.0f} MiB")

    if ckpt.resume is not None:
        ks = _resumed(ckpt, expect, sc, opts, fresh().absorb, cls)
    else:
        ks = fresh()
    ks.run(progress, keep if ckpt.path is not None else None, ckpt.every)
    if ckpt.path is not None and ks.capped:
        kept = ckpt.path.exists() and ckpt.path != ckpt.resume
        ckpt.tell(f"no checkpoint written at the end: the search refused pair cores at --max-states {ks.max_states}"
                  + (f"; {ckpt.path} keeps the one written before, resume it with a larger --max-states"
                     if kept else ", so it could not be resumed to a proof"))
    elif ks.interrupted:
        keep(ks)
    return ks


def _resumed(ckpt: Checkpointing, expect: dict, sc: Scenario, opts: object, absorb: bool, cls: type) -> Any:
    """The search of ``ckpt.resume``, checked against this run beyond its header: its own scenario
    (but the description and source text), options (but the state bound and liveness) and memo
    (``absorb``: the setting a fresh search of this run has, so the rule of when the memo applies
    stays in KnowledgeSets alone)."""
    header, ks = load(ckpt.resume, expect, ckpt.tell)
    if not isinstance(ks, cls):
        raise UserError("--resume", f"{ckpt.resume} holds no knowledge-set search")
    held = (replace(ks.m.sc, description="", source=""), options_of(ks.m.opts), ks.absorb)
    if held != (replace(sc, description="", source=""), options_of(opts), absorb):
        raise UserError("--resume", f"{ckpt.resume} holds a search of another scenario or options than its "
                                    "header says; start afresh")
    try:
        before = float(header.get("seconds", 0.0))
    except (TypeError, ValueError):
        raise UserError("--resume", f"{ckpt.resume}: its header's seconds is not a number") from None
    ks.max_states, ks.seconds_before = opts.max_states, before
    ckpt.tell(f"resumed {ckpt.resume}: {ks.count} pair cores, {len(ks.work)} queued, {before:.0f} s of search so far")
    return ks


__all__ = ["MAGIC", "Checkpointing", "code_digest", "kept_run", "instance_of", "load", "options_of", "read_header", "save"]
