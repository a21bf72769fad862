"""Child-process management for ``fleet run``: start, watch, and stop every fleet component.

What: :class:`Supervisor` starts each component as ``python -m MODULE ...`` in its own session
(process group), through :mod:`fleet.runtime.lifeline` with ``FLEET_PARENT_PID`` set, so the child asks
the kernel for SIGTERM when the supervisor dies (``PR_SET_PDEATHSIG``), stderr to a
per-run log file, and names every child.  It reports a crashed child by name with the tail of its
log, and :meth:`Supervisor.stop` ends the named children within a bound: wait for a clean exit,
then SIGTERM to each process group, a grace period, then SIGKILL.

Why: no fleet process may outlive the supervisor, whether it ends normally, by Ctrl-C, by
SIGTERM or by SIGKILL.
"""
from __future__ import annotations

import os
import select
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from fleet.wire.bus import PARENT_ENV


@dataclass
class Child:
    name: str
    argv: list[str]
    popen: subprocess.Popen
    log_path: Path
    expected_exit: bool = False

    @property
    def pid(self) -> int:
        return self.popen.pid

    def tail(self, lines: int = 8) -> str:
        try:
            text = self.log_path.read_text(errors="replace").strip().splitlines()
        except OSError:
            return ""
        return "\n".join(text[-lines:])


class ChildFailed(Exception):
    """A child exited (or never came up); the message names it."""

    def __init__(self, child: Child | None, message: str) -> None:
        super().__init__(message)
        self.child = child


@dataclass
class Supervisor:
    """The set of children of one run (see the module docstring)."""

    children: dict[str, Child] = field(default_factory=dict)
    log_dir: Path = field(default_factory=lambda: Path(tempfile.mkdtemp(prefix="fleet-run-")))
    keep_logs: bool = False

    def start(self, name: str, module: str, args: list[str], stdout: int | None = subprocess.DEVNULL
              ) -> Child:
        argv = [sys.executable, "-m", "fleet.runtime.lifeline", module, *args]
        log_path = self.log_dir / f"{name}.log"
        env = dict(os.environ, **{PARENT_ENV: str(os.getpid()), "PYTHONUNBUFFERED": "1"})
        with open(log_path, "wb") as err:
            p = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=stdout, stderr=err, env=env,
                                 start_new_session=True, close_fds=True)
        child = self.children[name] = Child(name, argv, p, log_path)
        return child

    def pids(self) -> dict[str, int]:
        return {name: c.pid for name, c in self.children.items()}

    def wait_line(self, child: Child, needle: str, timeout: float, cancelled=lambda: False) -> str:
        """Wait (select, no sleeping) for a stdout line of ``child`` containing ``needle``."""
        assert child.popen.stdout is not None
        fd = child.popen.stdout.fileno()
        deadline = time.monotonic() + timeout
        buf = b""
        while time.monotonic() < deadline:
            r, _, _ = select.select([fd], [], [], max(0.0, min(0.2, deadline - time.monotonic())))
            if r:
                chunk = os.read(fd, 4096)
                if not chunk:
                    break
                buf += chunk
                for line in buf.decode(errors="replace").splitlines():
                    if needle in line:
                        return line
            if child.popen.poll() is not None:
                break
            if cancelled():
                raise ChildFailed(child, "interrupted while starting")
        self.check_crashed()
        raise ChildFailed(child, f"{child.name} (pid {child.pid}) did not come up within {timeout:g} s"
                          + _tail_text(child))

    def check_crashed(self, failures_only: bool = False) -> None:
        """Raise ChildFailed for the first child that exited when it was not expected to
        (``failures_only``: that exited with a non-zero status or by a signal)."""
        for c in self.children.values():
            rc = c.popen.poll()
            if rc is not None and not c.expected_exit and not (failures_only and rc == 0):
                how = f"was killed by signal {-rc}" if rc < 0 else f"exited with status {rc}"
                raise ChildFailed(c, f"{c.name} (pid {c.pid}) {how}" + _tail_text(c))

    def expect_exit(self, names: list[str] | None = None) -> None:
        for name, c in self.children.items():
            if names is None or name in names:
                c.expected_exit = True

    def wait_exit(self, names: list[str], timeout: float) -> list[str]:
        """Wait up to ``timeout`` for the named children to exit; returns those still running."""
        deadline = time.monotonic() + timeout
        left = [n for n in names if n in self.children]
        while left:
            left = [n for n in left if self.children[n].popen.poll() is None]
            if not left or time.monotonic() >= deadline:
                break
            try:
                self.children[left[0]].popen.wait(timeout=min(0.05, max(0.0, deadline - time.monotonic())))
            except subprocess.TimeoutExpired:
                pass
        return left

    def signal(self, names: list[str], sig: int) -> None:
        for n in names:
            c = self.children[n]
            if c.popen.poll() is None:
                try:
                    os.killpg(c.pid, sig)
                except ProcessLookupError:
                    pass

    def stop(self, names: list[str], clean_s: float, grace_s: float) -> None:
        """Let ``names`` exit by themselves for ``clean_s``, then SIGTERM, ``grace_s``, SIGKILL."""
        self.expect_exit(names)
        left = self.wait_exit(names, clean_s)
        if left:
            self.signal(left, signal.SIGTERM)
            left = self.wait_exit(left, grace_s)
        if left:
            self.signal(left, signal.SIGKILL)
            self.wait_exit(left, 0.5)
        for n in names:  # reap, and kill anything left in the child's process group
            c = self.children[n]
            try:
                os.killpg(c.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
            if c.popen.stdout is not None:
                c.popen.stdout.close()

    def cleanup(self) -> None:
        if not self.keep_logs:
            shutil.rmtree(self.log_dir, ignore_errors=True)


def _tail_text(c: Child) -> str:
    t = c.tail()
    return f"; last lines of its log ({c.log_path}):\n{t}" if t else ""
