"""Test helpers for the runtime: find leftover processes in ``/proc`` and tap a run's messages.

:func:`alive_pids`, :func:`children_of` and :func:`processes_mentioning` look at ``/proc`` (no
psutil) so a test can prove that no fleet process outlived it; :class:`Tap` is a Zenoh client on a
run's prefix that decodes and keeps every message it hears, and can send ``NetemSet`` queries like
``fleet netem set``; :func:`wait_for_file` waits (inotify, no polling) for a file a run writes,
such as the per-run credentials of the default usrpwd bus.
"""
from __future__ import annotations

import ctypes
import json
import os
import select
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from fleet.runtime.launch import FleetRun, fleet_argv, new_prefix, run_fleet  # noqa: F401 (re-exported for tests)
from fleet.wire import keys, protocol
from fleet.wire.auth import Guard, peek
from fleet.wire.sansio import Out
from robot_agent.packet import PacketError, decode_packet


def _stat(pid: int) -> list[str] | None:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()
    except OSError:
        return None


def is_running(pid: int) -> bool:
    """True when ``pid`` exists and is not a zombie."""
    st = _stat(pid)
    return st is not None and st[0] != "Z"


def alive_pids(pids: Sequence[int]) -> list[int]:
    return [p for p in pids if is_running(p)]


def children_of(pid: int) -> list[int]:
    out = []
    for name in os.listdir("/proc"):
        if name.isdigit():
            st = _stat(int(name))
            if st is not None and int(st[1]) == pid:
                out.append(int(name))
    return out


def processes_mentioning(text: str) -> list[int]:
    """Running processes whose command line contains ``text`` (e.g. a run's prefix or port)."""
    out = []
    me = os.getpid()
    for name in os.listdir("/proc"):
        if not name.isdigit() or int(name) == me:
            continue
        try:
            with open(f"/proc/{name}/cmdline", "rb") as f:
                cmd = f.read().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if text in cmd and is_running(int(name)):
            out.append(int(name))
    return out


IN_CLOSE_WRITE, IN_MOVED_TO, IN_CREATE = 0x8, 0x80, 0x100


def _inotify_watch(fd: int, libc, d: str, watched: set[str]) -> None:
    """Watch ``d`` and every directory under it (the watch first, then the listing: whatever is
    made after the listing is an event)."""
    if d not in watched:
        if libc.inotify_add_watch(fd, os.fsencode(d), IN_CREATE | IN_MOVED_TO | IN_CLOSE_WRITE) < 0:
            return  # gone again (or not a directory): its parent's events say what happened
        watched.add(d)
    try:
        with os.scandir(d) as it:
            subdirs = [e.path for e in it if e.is_dir(follow_symlinks=False)]
    except (FileNotFoundError, NotADirectoryError):
        watched.discard(d)  # removed meanwhile: its parent's events say what happened
        return
    for sub in subdirs:
        _inotify_watch(fd, libc, sub, watched)


def json_file(path: os.PathLike) -> bool:
    """Whether ``path`` holds a whole JSON document (not a file being written)."""
    try:
        with open(path, "rb") as f:
            json.loads(f.read())
    except (OSError, ValueError):
        return False
    return True


def wait_for_file(root: os.PathLike, pattern: str, timeout: float,
                  complete: Callable[[os.PathLike], bool] = json_file) -> os.PathLike:
    """The first file under ``root`` matching ``pattern`` (a ``Path.glob`` pattern, e.g.
    ``fleet-run-*/credentials/cli.json``) for which ``complete`` holds, waiting for the creations
    and writes under ``root`` with inotify (``timeout``: a failure guard, AssertionError)."""
    from pathlib import Path
    libc = ctypes.CDLL(None, use_errno=True)
    fd = libc.inotify_init1(os.O_NONBLOCK | os.O_CLOEXEC)
    if fd < 0:
        raise OSError(ctypes.get_errno(), "inotify_init1")
    watched: set[str] = set()
    deadline = time.monotonic() + timeout
    try:
        while True:
            _inotify_watch(fd, libc, str(root), watched)
            found = [f for f in sorted(Path(root).glob(pattern)) if complete(f)]
            if found:
                return found[0]
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([fd], [], [], left)[0]:
                raise AssertionError(f"no {pattern} under {root} within {timeout:g} s")
            try:
                while os.read(fd, 1 << 16):  # drain: the next look at the tree says what changed
                    pass
            except BlockingIOError:
                pass
    finally:
        os.close(fd)


def _cli_guard(prefix: str) -> Guard:
    """The cli identity of the run under ``prefix`` as ``fleet netem set`` finds it."""
    import time

    from fleet.cli.cmd_netem import spec_for
    from fleet.mission.spec import load_spec
    spec = spec_for(prefix)
    return Guard(load_spec(spec).keyring, seq0=time.time_ns()) if spec else Guard()


# Every Tap whose session is open: conftest closes what a failing test left open, because an
# unclosed Zenoh session keeps the pytest process alive after the last test.
OPEN_TAPS: set["Tap"] = set()


@dataclass(eq=False)
class Tap:
    """A Zenoh client on ``prefix`` that keeps every decoded message (``(rel_key, msg)``)."""

    endpoint: str
    prefix: str
    messages: list[tuple[str, Any]] = field(default_factory=list)
    credentials: str | None = None  # a locked-down run: e.g. the ``cli`` identity of fleet certs

    def __post_init__(self) -> None:
        import zenoh

        from fleet.wire.zconfig import make_config
        self.cond = threading.Condition()
        conf = make_config("client", [self.endpoint], credentials=self.credentials)
        conf.insert_json5("connect/timeout_ms", "20000")  # the router may still be starting
        self.session = zenoh.open(conf)
        OPEN_TAPS.add(self)
        n = len(self.prefix) + 1
        self.sub = self.session.declare_subscriber(keys.full(self.prefix, "**"),
                                                   lambda s: self._on(str(s.key_expr)[n:], s.payload.to_bytes()))
        self.alive: set[str] = set()
        m = len(keys.full(self.prefix, "alive/"))
        self.live = self.session.liveliness().declare_subscriber(
            keys.full(self.prefix, keys.ALIVE), lambda s: self._alive(str(s.key_expr)[m:], s.kind), history=True)

    def _alive(self, name: str, kind) -> None:
        import zenoh
        with self.cond:
            (self.alive.add if kind == zenoh.SampleKind.PUT else self.alive.discard)(name)
            self.cond.notify_all()

    def _on(self, rel: str, data: bytes) -> None:
        data = peek(data) or data  # an authenticated run: the sealed payload (a tap only looks)
        try:
            msg: Any = decode_packet(data) if rel.endswith("/packet") else protocol.decode(data)
        except (PacketError, protocol.MessageError):
            msg = data
        with self.cond:
            self.messages.append((rel, msg))
            self.cond.notify_all()

    def of(self, kind: type, key: str | None = None) -> list[Any]:
        with self.cond:
            return [m for k, m in self.messages if isinstance(m, kind) and (key is None or k == key)]

    def wait_for(self, pred, timeout: float) -> bool:
        """Wait until ``pred(self)`` holds (a failure guard, not a timing assertion)."""
        with self.cond:
            return self.cond.wait_for(lambda: pred(self), timeout)

    def last_tick(self) -> int:
        ticks = self.of(protocol.Tick)
        return ticks[-1].tick if ticks else -1

    def netem_set(self, link: str = "", clear: bool = False, **spec: Any) -> protocol.NetemState:
        """What ``fleet netem set`` does: a NetemSet query; returns the relay's acknowledgement."""
        msg = protocol.NetemSet(link, spec, clear)
        guard = _cli_guard(self.prefix)  # an authenticated run: sealed as the cli identity
        payload = guard.seal([Out(keys.NETEM_SET, protocol.encode(msg))], 0)[0].payload
        for reply in self.session.get(keys.full(self.prefix, keys.NETEM_SET),
                                      payload=payload, timeout=5.0):
            if reply.ok is not None:
                data = reply.ok.payload.to_bytes()
                return protocol.decode(peek(data) or data)
            raise RuntimeError(reply.err.payload.to_bytes().decode())
        raise RuntimeError("no relay answered")

    def put(self, rel: str, payload: bytes) -> None:
        self.session.put(keys.full(self.prefix, rel), payload)

    def close(self) -> None:
        if self not in OPEN_TAPS:
            return
        OPEN_TAPS.discard(self)
        self.live.undeclare()
        self.sub.undeclare()
        self.session.close()
