"""Child-process management for ``fleet run``: start, watch, and stop every fleet component.

What: :class:`Supervisor` starts each component as ``python -m MODULE ...`` in its own session
(process group), through :mod:`fleet.runtime.lifeline` with ``FLEET_PARENT_PID`` set, so the child asks
the kernel for SIGTERM when the supervisor dies (``PR_SET_PDEATHSIG``), stderr to a
per-run log file, and names every child.  It reports a crashed child by name with the tail of its
log, and :meth:`Supervisor.stop` ends the named children within a bound: wait for a clean exit,
then SIGTERM to each process group, a grace period, then SIGKILL.

Why: no fleet process may outlive the supervisor, whether it ends normally, by Ctrl-C, by
SIGTERM or by SIGKILL.

Supervision, as Erlang/OTP does it (docs/reliability.md): :meth:`Supervisor.exits` hands over each
child that died unexpectedly once, and :meth:`Supervisor.on_exit` decides per component what its
death does under the :class:`RestartPolicy`: the world is fatal; a robot, the relay, the recorder
or the router is restarted under ``on-failure`` (a robot with ``--rejoin``, the recorder into the
next numbered segment) at most ``max_restarts`` times in ``window_s`` seconds, past which the run
ends; without restarts a robot's death only halts it, a recorder's ends the recording, and the
relay's or the router's ends the run.  Every death is a :class:`Fault` for the summary.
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
from recordings.reader import segment_path

RESTART_MODES = ("never", "on-failure")
RESTARTED, HALTED, CONTINUED, FATAL = "restarted", "halted", "recording ended", "fatal"


@dataclass(frozen=True)
class RestartPolicy:
    """``fleet run --restart MODE --max-restarts R --restart-window T``."""

    mode: str = "never"
    max_restarts: int = 3
    window_s: float = 60.0


@dataclass(frozen=True)
class Fault:
    """One child's death as the summary reports it: what died, how, when, and what it did."""

    component: str
    pid: int
    how: str            # "was killed by signal 9", "exited with status 1"
    tick: int | None    # the world's progress when it was noticed (Status.tick)
    action: str         # restarted | halted | recording ended | fatal
    why: str = ""       # for fatal: why the run ends ("restart limit: 3 in 60 s", ...)

    def text(self) -> str:
        at = f" at tick {self.tick}" if self.tick is not None else ""
        return f"{self.component} (pid {self.pid}) {self.how}{at}"

    def as_dict(self) -> dict:
        return {"component": self.component, "pid": self.pid, "how": self.how, "tick": self.tick,
                "action": self.action, **({"why": self.why} if self.why else {})}


@dataclass
class Child:
    name: str
    argv: list[str]
    popen: subprocess.Popen
    log_path: Path
    expected_exit: bool = False
    module: str = ""
    args: list[str] = field(default_factory=list)
    out_path: Path | None = None          # its stdout, when kept (the world's summary)
    restarts: list[float] = field(default_factory=list)  # when it was restarted (monotonic)
    handled: bool = False                 # its death was handed to on_exit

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
    policy: RestartPolicy = field(default_factory=RestartPolicy)
    faults: list[Fault] = field(default_factory=list)
    retired: list[int] = field(default_factory=list)  # pids of children replaced by a restart
    fatal: Fault | None = None                         # the fault that ends the run

    def start(self, name: str, module: str, args: list[str], stdout: int | None = subprocess.DEVNULL,
              keep_stdout: bool = False) -> Child:
        """Start ``python -m module args`` as ``name`` (``keep_stdout``: into ``name.out``)."""
        argv = [sys.executable, "-m", "fleet.runtime.lifeline", module, *args]
        log_path = self.log_dir / f"{name}.log"
        out_path = self.log_dir / f"{name}.out" if keep_stdout else None
        env = dict(os.environ, **{PARENT_ENV: str(os.getpid()), "PYTHONUNBUFFERED": "1"})
        old = self.children.get(name)
        with open(log_path, "ab") as err, open(out_path or os.devnull, "ab") as out:
            p = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=out if keep_stdout else stdout,
                                 stderr=err, env=env, start_new_session=True, close_fds=True)
        child = self.children[name] = Child(name, argv, p, log_path, module=module, args=list(args),
                                            out_path=out_path)
        if old is not None:
            child.restarts = old.restarts
        return child

    # -- supervision --------------------------------------------------------------------------
    def exits(self) -> list[Child]:
        """The children that died unexpectedly since the last call (each handed over once): a
        non-zero status or a signal (a stop message ends a component with 0), or the world."""
        out = []
        for c in list(self.children.values()):
            rc = c.popen.poll()
            if not c.handled and not c.expected_exit and rc is not None and (rc or c.name == "world"):
                c.handled = True
                out.append(c)
        return out

    def on_exit(self, c: Child, tick: int | None, now: float) -> Fault:
        """Decide what ``c``'s death does (module docstring); restart it if that is the rule."""
        rc = c.popen.returncode
        how = f"was killed by signal {-rc}" if rc < 0 else f"exited with status {rc}"
        if c.name == "world":
            f = Fault(c.name, c.pid, how, tick, FATAL, "the world is the one fatal component: every robot holds")
        elif self.policy.mode == "on-failure":
            recent = [t for t in c.restarts if now - t < self.policy.window_s]
            if len(recent) >= self.policy.max_restarts:
                f = Fault(c.name, c.pid, how, tick, FATAL, f"restart limit: {c.name} restarted "
                          f"{len(recent)} times in {self.policy.window_s:g} s")
            else:
                f = Fault(c.name, c.pid, how, tick, RESTARTED)
                self.retired.append(c.pid)
                new = self.start(c.name, c.module, restart_args(c), keep_stdout=c.out_path is not None)
                new.args, new.restarts = c.args, [*c.restarts, now]  # the first incarnation's args
        elif c.name.startswith("robot-"):
            f = Fault(c.name, c.pid, how, tick, HALTED)
        elif c.name == "recorder":
            f = Fault(c.name, c.pid, how, tick, CONTINUED)
        else:
            f = Fault(c.name, c.pid, how, tick, FATAL, f"the {c.name} is gone and --restart is never")
        if f.action != RESTARTED:
            c.expected_exit = True  # its fate is the fault's, not a crash to report again
        if f.action == FATAL and self.fatal is None:
            self.fatal = f
        self.faults.append(f)
        return f

    def restarts(self) -> dict[str, int]:
        """How many times each component was restarted."""
        return {n: len(c.restarts) for n, c in self.children.items() if c.restarts}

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


def restart_args(c: Child) -> list[str]:
    """The arguments of ``c``'s next incarnation (``c.args`` are its first one's): a robot asks to
    rejoin (docs/semantics.md 3b); the recorder writes the next numbered segment (``run.mcap`` ->
    ``run.1.mcap``, ...) of the recording that ``fleet info``/``fleet verify`` read as one."""
    args = list(c.args)
    if c.name.startswith("robot-"):
        args.append("--rejoin")
    if c.name == "recorder" and "--out" in args:
        i = args.index("--out") + 1
        args[i] = str(segment_path(args[i], len(c.restarts) + 1))
    return args
