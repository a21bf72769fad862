"""Plumbing shared by every fleet process (router, world, relay, robot, supervisor taps).

What: common command-line options (``--connect``, ``--prefix``, ``--zenoh-config``), a
:class:`Bus` that opens one Zenoh client session, pre-declares publishers under the run's key
prefix and routes subscriptions, a liveliness token, and the process lifecycle rules: SIGTERM and
SIGINT only set a flag, the session is always closed, and a child of the supervisor dies with it
(``PR_SET_PDEATHSIG``).

Why here: the components must behave identically about endpoints, key prefixes, reliability and
shutdown; keeping it in one module keeps the component modules about their job.
"""
from __future__ import annotations

import argparse
import ctypes
import json
import logging
import os
import re
import signal
import sys
import threading
from collections.abc import Callable
from typing import Any

import zenoh

from fleet.wire import keys
from fleet.wire.errors import UserError
from fleet.wire.zconfig import PUT_LOCKSTEP, check_endpoint, make_config

PARENT_ENV = "FLEET_PARENT_PID"   # set by the supervisor: the child dies with that process
PREFIX_RE = re.compile(r"^[A-Za-z0-9_\-]+(/[A-Za-z0-9_\-]+)*$")
log = logging.getLogger("fleet")


def add_connection_args(p: argparse.ArgumentParser, required: bool = True) -> None:
    """``--connect``, ``--prefix``, ``--zenoh-config``, ``--connect-timeout``, ``--log-level``."""
    g = p.add_argument_group("zenoh")
    need = " (required, unless a --spec names it)" if required else ""
    g.add_argument("--connect", metavar="ENDPOINT", action="append",
                   help=f"router endpoint, e.g. tcp/127.0.0.1:7448 (repeatable){need}")
    g.add_argument("--prefix", help=f"key prefix of the run, e.g. asf/1a2b3c{need}")
    g.add_argument("--zenoh-config", metavar="FILE.json5", help="a Zenoh config file (JSON5)")
    g.add_argument("--credentials", metavar="FILE.json",
                   help="this component's Zenoh identity (usrpwd or TLS; fleet run and fleet certs write them)")
    g.add_argument("--connect-timeout", type=float, default=10.0, metavar="S",
                   help="keep trying to reach the router for this long (default 10 s)")
    g.add_argument("--log-level", default=os.environ.get("FLEET_LOG", "WARNING"),
                   choices=("DEBUG", "INFO", "WARNING", "ERROR"), help="stderr log level")


def check_prefix(prefix: str) -> str:
    if not PREFIX_RE.match(prefix):
        raise UserError("--prefix", f"expected key segments like asf/1a2b3c, got {prefix!r}")
    return prefix.rstrip("/")


def setup_logging(level: str, name: str) -> None:
    logging.basicConfig(level=getattr(logging, level), stream=sys.stderr,
                        format=f"%(asctime)s {name} %(levelname)s %(message)s")


def die_with_parent() -> None:
    """If started by the supervisor, get SIGTERM when it dies (even by SIGKILL); Linux only."""
    want = os.environ.get(PARENT_ENV)
    if not want or not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM, 0, 0, 0)  # PR_SET_PDEATHSIG
    except OSError:  # pragma: no cover - no libc: the supervisor's process group kill remains
        return
    if os.getppid() != int(want):  # the parent died before prctl took effect
        os._exit(1)


class StopFlag:
    """SIGTERM/SIGINT set this flag (a second signal exits at once); loops poll ``is_set``."""

    def __init__(self) -> None:
        self.event = threading.Event()
        self.signals = 0

    def install(self) -> "StopFlag":
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, self._handle)
        return self

    def _handle(self, signum: int, frame: Any) -> None:
        self.signals += 1
        if self.signals > 1:
            os._exit(128 + signum)
        self.event.set()

    def set(self) -> None:
        self.event.set()

    def is_set(self) -> bool:
        return self.event.is_set()

    def wait(self, timeout: float) -> bool:
        return self.event.wait(timeout)


def client_config(args: argparse.Namespace, mode: str = "client") -> zenoh.Config:
    """The component's Zenoh config from its options (endpoints validated, scouting off)."""
    for ep in args.connect or ():
        check_endpoint(ep, "--connect")
    conf = make_config(mode, connect=args.connect or (), config_file=args.zenoh_config,
                       credentials=getattr(args, "credentials", None))
    if args.connect_timeout < 0:
        raise UserError("--connect-timeout", "must be >= 0")
    conf.insert_json5("connect/timeout_ms", json.dumps(int(args.connect_timeout * 1000)))
    return conf


def open_bus(args: argparse.Namespace, component: str | None) -> "Bus":
    """Open the session (UserError naming --connect when the router cannot be reached)."""
    if not args.connect:
        raise UserError("--connect", "a router endpoint is required (or a --spec that names one)")
    if not args.prefix:
        raise UserError("--prefix", "the run's key prefix is required (or a --spec that names it)")
    prefix = check_prefix(args.prefix)
    conf = client_config(args)
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as exc:
        raise UserError("--connect", f"cannot reach a Zenoh router at {', '.join(args.connect or [])}: "
                        f"{str(exc).split(' at ')[0]}") from None
    return Bus(session, prefix, component)


class Bus:
    """One Zenoh session with the run's prefix: pre-declared publishers, subscriptions, a token."""

    def __init__(self, session: zenoh.Session, prefix: str, component: str | None) -> None:
        self.session, self.prefix = session, prefix
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._subs: list[Any] = []
        self._token = None
        self.component = component
        self.closed = False

    def key(self, rel: str) -> str:
        return keys.full(self.prefix, rel)

    def publisher(self, rel: str) -> zenoh.Publisher:
        """A reliable, blocking publisher on ``<prefix>/<rel>`` (declared once, reused)."""
        pub = self._pubs.get(rel)
        if pub is None:
            pub = self._pubs[rel] = self.session.declare_publisher(self.key(rel), express=True,
                                                                   **PUT_LOCKSTEP)
        return pub

    def put(self, rel: str, payload: bytes) -> None:
        self.publisher(rel).put(payload)

    def subscribe(self, rel: str, callback: Callable[[str, bytes], None]) -> None:
        """Call ``callback(relative_key, payload_bytes)`` for every sample on ``<prefix>/<rel>``."""
        n = len(self.prefix) + 1

        def handler(sample: zenoh.Sample) -> None:
            callback(str(sample.key_expr)[n:], sample.payload.to_bytes())

        self._subs.append(self.session.declare_subscriber(self.key(rel), handler))

    def watch_alive(self, callback: Callable[[str, bool], None]) -> None:
        """``callback(component, alive)`` for every liveliness token of the run (with history)."""
        n = len(self.key("alive/"))

        def handler(sample: zenoh.Sample) -> None:
            callback(str(sample.key_expr)[n:], sample.kind == zenoh.SampleKind.PUT)

        self._subs.append(self.session.liveliness().declare_subscriber(self.key(keys.ALIVE), handler,
                                                                       history=True))

    def queryable(self, rel: str, callback: Callable[[Any], None]) -> None:
        self._subs.append(self.session.declare_queryable(self.key(rel), callback))

    def announce(self) -> None:
        """Declare ``alive/<component>``: call after every subscription is declared."""
        if self.component and self._token is None:
            self._token = self.session.liveliness().declare_token(self.key(keys.alive(self.component)))

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        try:
            if self._token is not None:
                self._token.undeclare()
            for s in self._subs:
                try:
                    s.undeclare()
                except Exception:  # already gone with the session
                    pass
            for p in self._pubs.values():
                try:
                    p.undeclare()
                except Exception:
                    pass
        finally:
            self.session.close()


PROFILE_ENV = "FLEET_PROFILE"  # a directory: each component writes a cProfile dump there


def _profiled(main: Callable[[], int]) -> int:
    import cProfile
    from pathlib import Path
    prof = cProfile.Profile()
    try:
        return prof.runcall(main)
    finally:
        d = Path(os.environ[PROFILE_ENV])
        d.mkdir(parents=True, exist_ok=True)
        arg0 = Path(sys.argv[0] if sys.argv and sys.argv[0] else "component")
        name = arg0.parent.name if arg0.stem == "__main__" else arg0.stem
        prof.dump_stats(str(d / f"{name}-{os.getpid()}.prof"))


def run_component(main: Callable[[], int]) -> int:
    """Run a component's main: UserError -> exit 2 with the field named, never a traceback.

    With ``FLEET_PROFILE=DIR`` in the environment the component runs under cProfile and dumps
    its profile to ``DIR/<module>-<pid>.prof`` (how the runtime's hot path was profiled).
    """
    try:
        if os.environ.get(PROFILE_ENV):
            return int(_profiled(main) or 0)
        return int(main() or 0)
    except UserError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
