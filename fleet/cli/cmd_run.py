"""``fleet run`` (also plain ``fleet``): run a fleet as separate processes over Zenoh.

It validates the options (the same scenario, shield, completeness, loss, seed, ``--json`` and
``--max-ticks`` as ``fleet sim``), starts a Zenoh router on ``tcp/127.0.0.1:<free port>`` (never 7447; or uses
``--connect``), then the world, the relay and one process per robot (and the recorder with
``--record``), waits until each is live (liveliness tokens ``alive/<name>``; a component that does
not come up is named), shows a progress bar, and ends when the world ends the run: every robot
arrived, ``--max-ticks``, a deadlock (``fleet sim``'s rule), or Ctrl-C/SIGTERM.  It prints the
``fleet sim`` summary plus ``min_distance_m``, ``paths`` and ``pids``, and exits with the
``fleet sim`` statuses (0 all arrived, 1 not, 2 bad input, 3 an invariant was violated).

Every key is under a per-run prefix ``asf/<random hex>``, so runs sharing a router never mix.

The bus is locked down by default (``fleet.runtime.credentials``): every component gets its own
Zenoh identity, per-run usrpwd secrets in 0600 files, or with ``--tls-dir DIR`` the certificates of
``fleet certs DIR`` over ``tls/`` endpoints, and the router an ACL that lets each put only on its
own keys.  ``--open-bus`` turns this off for debugging.
"""
from __future__ import annotations

import argparse
import json
import os
import secrets
import signal
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

from fleet.cli.progress import Progress
from fleet.mission.options import add_scenario_args, network_from_args, scenario_from_args
from fleet.mission.results import default_max_ticks, exit_status, show_summary
from fleet.mission.spec import RunSpec, write_spec
from fleet.runtime.credentials import Lockdown, tls_lockdown, usrpwd_lockdown
from fleet.runtime.launch import annotate, fallback_summary, run_status, world_summary
from fleet.runtime.supervisor import FATAL, RESTART_MODES, ChildFailed, Fault, RestartPolicy, Supervisor
from fleet.wire import keys, protocol
from fleet.wire.auth import DEFAULT_SCHEME, SCHEMES, Guard, Keyring, Tallies, make_keyrings, merge_tallies, owners
from fleet.wire.sansio import Out
from fleet.wire.bus import Bus, check_prefix, open_bus
from fleet.wire.errors import UserError
from fleet.wire.zconfig import check_endpoint, free_port
from world_sim.process import MIN_RECORD_LAG, check_record_lag

READY_TIMEOUT_S = 30.0
FOXGLOVE_ADDRESS = "127.0.0.1:8765"
RECORD_LAG = 2  # --record-lag: the smallest the recorder's acknowledgements allow
STOP_WAIT_S = 1.0  # after Ctrl-C: how long the world may take to report its partial summary
FINAL_WAIT_S = 5.0  # after the stop: how long the last tallies of the cleanly stopped robots and relay
                    # may take to arrive (each put it before it exited: on a loaded machine 2 s was short)
RUN_FILE_ENV = "FLEET_RUN_FILE"


def run_file() -> Path:
    """Where the current run's endpoint and prefix are noted for ``fleet netem``."""
    if os.environ.get(RUN_FILE_ENV):
        return Path(os.environ[RUN_FILE_ENV])
    base = os.environ.get("XDG_RUNTIME_DIR") or "/tmp"
    return Path(base) / f"as-shield-fleet-{os.getuid()}" / "current-run.json"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="run the fleet as processes over Zenoh (the default command)")
    add_run_args(p)
    p.set_defaults(func=cmd_run)


def add_run_args(p: argparse.ArgumentParser) -> None:
    add_scenario_args(p)
    w = p.add_argument_group("runtime")
    w.add_argument("--world", choices=("physics", "kinematic"), default="physics",
                   help="PyBullet physics (default) or ideal motion")
    w.add_argument("--gui", action="store_true", help="open the PyBullet GUI (needs a display)")
    w.add_argument("--realtime", action="store_true", help="ticks follow the wall clock")
    w.add_argument("--tick-s", type=float, default=1.0, metavar="S",
                   help="tick length: simulated, and wall clock with --realtime (default 1 s; "
                        "the physics world needs about 1 s for a 0.2 m translation)")
    w.add_argument("--record", metavar="FILE.mcap", help="record the run to MCAP (recorder process)")
    w.add_argument("--record-lag", type=int, default=RECORD_LAG, metavar="L",
                   help="with --record (lock-step): tick k waits until the recorder has flushed tick k - L, "
                        f"so a killed recorder loses at most L + 1 ticks (>= {MIN_RECORD_LAG}; default {RECORD_LAG})")
    w.add_argument("--foxglove", nargs="?", const=FOXGLOVE_ADDRESS, default=None, metavar="HOST:PORT",
                   help=f"watch and tune the run in Foxglove: a WebSocket server (default {FOXGLOVE_ADDRESS})")
    w.add_argument("--foxglove-wait", action="store_true",
                   help="with --foxglove: start tick 0 only once a Foxglove client watches the scene")
    w.add_argument("--json", action="store_true", help="print one JSON summary object")
    w.add_argument("--auth", choices=SCHEMES, default=DEFAULT_SCHEME,
                   help=f"end-to-end message authentication (default {DEFAULT_SCHEME}; ed25519 also stops a "
                        "robot forging another's packets; none: bare messages; docs/security.md)")
    w.add_argument("--progress", action="store_true", help="show the progress bar even when not a TTY")
    f = p.add_argument_group("faults (docs/reliability.md)")
    f.add_argument("--restart", choices=RESTART_MODES, default="never",
                   help="on-failure: restart a crashed robot (it rejoins), relay, recorder (next "
                        "segment) or router; the world is fatal (default never)")
    f.add_argument("--max-restarts", type=int, default=3, metavar="R",
                   help="at most R restarts of one component within --restart-window (default 3)")
    f.add_argument("--restart-window", type=float, default=60.0, metavar="T",
                   help="the window of --max-restarts, in seconds (default 60)")
    f.add_argument("--halt-after", type=int, default=3, metavar="H",
                   help="the world halts a robot whose commands missed H ticks in a row (default 3)")
    f.add_argument("--wait-for", action="append", default=[], metavar="COMPONENT",
                   help="tick 0 also waits for this liveliness token (alive/COMPONENT), e.g. a tap")
    z = p.add_argument_group("zenoh")
    z.add_argument("--listen", metavar="ENDPOINT",
                   help="the router's endpoint (default tcp/127.0.0.1:<free port>)")
    z.add_argument("--connect", metavar="ENDPOINT", help="use this running router instead of starting one")
    z.add_argument("--prefix", help="key prefix of the run (default asf/<random hex>)")
    z.add_argument("--zenoh-config", metavar="FILE.json5", help="a Zenoh config file for every component")
    z.add_argument("--tls-dir", metavar="DIR",
                   help="mutual TLS with the certificates of 'fleet certs DIR' (ACL by certificate name)")
    z.add_argument("--open-bus", action="store_true",
                   help="debugging only: no credentials and no access control on the router")
    z.add_argument("--ready-timeout", type=float, default=READY_TIMEOUT_S, metavar="S",
                   help=f"fail when a component is not live after this long (default {READY_TIMEOUT_S:g} s)")
    z.add_argument("--log-level", default="WARNING", choices=("DEBUG", "INFO", "WARNING", "ERROR"),
                   help="the components' log level (logs are kept when a component fails)")
    z.add_argument("--keep-logs", action="store_true", help="keep the components' log directory")


class _Watch:
    """What the supervisor hears from the fleet: liveliness, progress and the summary."""

    def __init__(self, bus: Bus, guard: Guard | None = None) -> None:
        self.alive: set[str] = set()
        self.status: protocol.Status | None = None
        self.summary: dict | None = None
        self.changed = threading.Event()
        self.guard = guard or Guard()   # the supervisor's identity: it opens and seals (fleet.wire.auth)
        self._lock = threading.Lock()   # Zenoh calls the callbacks on its own threads
        bus.watch_alive(self._alive)
        bus.subscribe(keys.STATUS, self._status)
        bus.subscribe(keys.SUMMARY, self._summary)
        self.violations = 0  # the world's violation Events: the summary's if the world dies
        bus.subscribe(keys.EVENT, self._event)
        self.tallies = Tallies()  # the robots' and the relay's, to their final ones (fleet.wire.auth)
        bus.subscribe(keys.ROBOT_REJECTED, self._tally)
        bus.subscribe(keys.RELAY_REJECTED, self._tally)

    def _tally(self, key: str, data: bytes) -> None:
        with self._lock:
            env = self.guard.gate.open_envelope(key, data)
        try:
            msg = protocol.decode(env.payload) if env is not None else None
        except protocol.MessageError:
            return
        if isinstance(msg, protocol.Rejected) and msg.component in owners(key):
            with self._lock:  # the seq tells a restarted component's tallies from its predecessor's
                self.tallies.add(msg, env.seq if self.guard.enabled else None)
            self.changed.set()

    def await_finals(self, names: list[str], timeout_s: float) -> None:
        """Wait until the final tally of each of ``names`` (stopped cleanly) is in, or ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while not set(names) <= self.tallies.finals and time.monotonic() < deadline:
            self.changed.wait(0.05)
            self.changed.clear()

    def auth_into(self, summary: dict) -> None:
        """The final tallies heard into the summary's ``auth``: newer than the world's (it reported
        before the robots and the relay stopped), and the supervisor's own."""
        a = summary.get("auth")
        if a is None or a.get("scheme", "none") == "none":
            return
        with self._lock:
            per, dups = self.tallies.counts(), self.tallies.duplicates()
        a["duplicates"] = max(a.get("duplicates", 0), sum(dups.values()))
        seen = a.setdefault("rejected", {})
        for name, counts in per.items():  # per reason the larger: a final may be missing (a crash)
            old = seen.get(name, {})
            seen[name] = {r: max(counts.get(r, 0), old.get(r, 0)) for r in sorted({*counts, *old})}
        seen["supervisor"] = self.guard.gate.tally()

    def _event(self, key: str, data: bytes) -> None:
        data = self._open(key, data)
        try:
            msg = protocol.decode(data) if data is not None else None
        except protocol.MessageError:
            return
        if isinstance(msg, protocol.Event) and not msg.kind.startswith("command refused"):
            self.violations += 1

    def _alive(self, name: str, up: bool) -> None:
        (self.alive.add if up else self.alive.discard)(name)
        self.changed.set()

    def _open(self, key: str, data: bytes) -> bytes | None:
        with self._lock:
            return self.guard.open(key, data)

    def seal(self, key: str, payload: bytes) -> bytes:
        """``payload`` sealed by the supervisor for ``key`` (unchanged without authentication)."""
        with self._lock:
            tick = self.status.tick if self.status is not None else 0
            return self.guard.seal([Out(key, payload)], tick)[0].payload

    def _status(self, key: str, data: bytes) -> None:
        data = self._open(key, data)
        if data is None:
            return
        try:
            msg = protocol.decode(data)
        except protocol.MessageError:
            return
        if isinstance(msg, protocol.Status):
            self.status = msg
            self.changed.set()

    def _summary(self, key: str, data: bytes) -> None:
        data = self._open(key, data)
        if data is None:
            return
        try:
            msg = protocol.decode(data)
        except protocol.MessageError:
            return
        if isinstance(msg, protocol.Summary):
            self.summary = msg.summary
            self.changed.set()


class _Signals:
    """Ctrl-C / SIGTERM set a flag; the run loop stops the fleet (within 5 s)."""

    def __init__(self) -> None:
        self.caught = 0
        self.old = {s: signal.signal(s, self._handle) for s in (signal.SIGINT, signal.SIGTERM)}

    def _handle(self, signum: int, frame) -> None:
        self.caught = self.caught or signum

    def restore(self) -> None:
        for s, h in self.old.items():
            signal.signal(s, h)


def validate(args: argparse.Namespace):
    sc = scenario_from_args(args)
    net = network_from_args(args, sc)
    max_ticks = args.max_ticks if args.max_ticks is not None else default_max_ticks(sc)
    if max_ticks < 1:
        raise UserError("--max-ticks", "must be at least 1")
    if not args.tick_s > 0:
        raise UserError("--tick-s", f"must be positive, got {args.tick_s}")
    if args.listen and args.connect:
        raise UserError("--connect", "give either --listen (start a router) or --connect (use one)")
    for opt, ep in (("--listen", args.listen), ("--connect", args.connect)):
        if ep:
            check_endpoint(ep, opt)
    if args.zenoh_config and not Path(args.zenoh_config).exists():
        raise UserError("--zenoh-config", f"{args.zenoh_config}: no such file")
    if args.ready_timeout <= 0:
        raise UserError("--ready-timeout", "must be positive")
    if args.prefix:
        check_prefix(args.prefix)
    if args.tls_dir and args.open_bus:
        raise UserError("--open-bus", "give either --open-bus or --tls-dir, not both")
    if args.tls_dir and not Path(args.tls_dir).is_dir():
        raise UserError("--tls-dir", f"{args.tls_dir}: no such directory (make it with fleet certs)")
    for opt, ep in (("--listen", args.listen), ("--connect", args.connect)):
        if ep and args.tls_dir and not ep.startswith("tls/"):
            raise UserError(opt, f"--tls-dir needs a tls/ endpoint, got {ep!r}")
    if args.foxglove_wait and not args.foxglove:
        raise UserError("--foxglove-wait", "needs --foxglove")
    if args.foxglove:
        _check_foxglove(args.foxglove)
    if args.record:
        rec = Path(args.record)
        if rec.parent and not rec.parent.exists():
            raise UserError("--record", f"{rec.parent}: no such directory")
    check_record_lag(args.record_lag)
    return sc, net, max_ticks


def cmd_run(args: argparse.Namespace) -> int:
    sc, net, max_ticks = validate(args)
    prefix = args.prefix or f"asf/{secrets.token_hex(4)}"
    scheme = "tls" if args.tls_dir else "tcp"
    endpoint = args.connect or args.listen or f"{scheme}/127.0.0.1:{free_port()}"  # never 7447
    sup = Supervisor(keep_logs=args.keep_logs,
                     policy=RestartPolicy(args.restart, args.max_restarts, args.restart_window))
    sig = _Signals()
    bus: Bus | None = None
    watch: _Watch | None = None  # unbound if start-up fails after the bus opened
    summary: dict | None = None
    failure = ""
    try:
        lock = _lockdown(args, sup, prefix, [f"robot-{r.robot_id}" for r in sc.robots])
        if not args.connect:
            router = sup.start("router", "fleet.runtime.router", ["--listen", endpoint, "--log-level", args.log_level]
                               + (["--zenoh-config", args.zenoh_config] if args.zenoh_config else [])
                               + list(lock.router_args if lock else ()), stdout=-1)
            sup.wait_line(router, "listening on", args.ready_timeout, lambda: bool(sig.caught))
        conn = argparse.Namespace(connect=[endpoint], prefix=prefix, zenoh_config=args.zenoh_config,
                                  connect_timeout=args.ready_timeout,
                                  credentials=str(lock.files["supervisor"]) if lock else None)
        bus = open_bus(conn, "supervisor")
        rings = make_keyrings(args.auth, _identities(sc), secrets.token_bytes)  # the run id and keys
        watch = _Watch(bus, Guard(rings["supervisor"]))
        bus.announce()
        _note_run(endpoint, prefix, str(lock.files["cli"]) if lock else None)
        if not args.json:
            print(f"fleet: {sc.name}, {len(sc.robots)} robots, {args.world} world, "
                  f"{'realtime' if args.realtime else 'lock-step'}; router {endpoint}, prefix {prefix}\n"
                  f"       change loss live: fleet netem set --drop 0.3 | --link 2:1 --drop 1.0",
                  file=sys.stderr)
        _start_components(sup, args, sc, net, endpoint, prefix, lock, rings)
        if rings["cli"].enabled:  # the cli identity's keys, for fleet netem set (0600)
            _note_run(endpoint, prefix, str(lock.files["cli"]) if lock else None,
                      str(sup.log_dir / "spec-cli.json"))
            _note_auth(prefix, sup.log_dir / "spec-cli.json")
        _wait_live(sup, watch, sig, args.ready_timeout)
        summary = _run_until_done(sup, watch, bus, sig, max_ticks, len(sc.robots), args)
        if summary is not None and summary.get("end", "").startswith("aborted"):
            sup.expect_exit(["world"])
            sup.check_crashed(failures_only=True)  # name the component that took the run down
    except ChildFailed as exc:
        failure = str(exc)
        sup.keep_logs = True
        if sup.fatal is None and not sig.caught:
            sup.fatal = Fault(exc.child.name if exc.child else "fleet", exc.child.pid if exc.child else os.getpid(),
                              "failed", None, FATAL, failure.split("; last lines")[0])
    finally:
        names = [n for n in sup.children if n != "router"]
        quick = bool(sig.caught or failure)  # Ctrl-C/SIGTERM: everything ends within 5 s
        sup.stop(names, clean_s=0.3 if quick else 3.0, grace_s=1.5)
        if watch is not None:  # the last tallies, put as each robot and the relay stopped
            watch.await_finals([n for n in names if _reports(n) and sup.children[n].popen.returncode == 0],
                               0.3 if quick else FINAL_WAIT_S)
        if bus is not None:
            bus.close()
        if "router" in sup.children:
            sup.stop(["router"], clean_s=0.0, grace_s=0.5 if quick else 1.0)
        sig.restore()
        _forget_run(prefix)
        summary = _final_summary(summary, sup, watch, sc, net, args,
                                 sig.caught, failure)
        sup.cleanup()
    if summary is not None and bus is not None:
        watch.auth_into(summary)
    return _report(summary, failure, sig.caught, sup.pids(), args)


def _reports(name: str) -> bool:
    """Whether the component puts its authentication tally (``protocol.Rejected``) as it stops."""
    return name == "relay" or name.startswith("robot-")


def _identities(sc) -> list[str]:
    """Every component of a run that signs or checks messages (fleet.wire.auth)."""
    return [f"robot-{r.robot_id}" for r in sc.robots] + ["world", "relay", "supervisor", "cli", "recorder",
                                                         "foxglove"]


def auth_line(summary: dict) -> str | None:
    """The summary's authentication line: the scheme and every rejection per reason."""
    a = summary.get("auth")
    if not a or a.get("scheme", "none") == "none":
        return None
    per = a.get("rejected", {})
    total = merge_tallies(per.values())
    what = ", ".join(f"{why} {n}" for why, n in total.items()) or "none"
    return f"  auth {a['scheme']}: rejected {sum(total.values())} ({what}); duplicates {a.get('duplicates', 0)}"


def _report(summary: dict, failure: str, caught: int, pids: dict, args: argparse.Namespace) -> int:
    """Print the summary (text or ``--json``, always, even after an abort) and return the exit
    status (:func:`fleet.runtime.launch.run_status`), naming what went wrong."""
    if failure and not caught:
        print(f"fleet: error: {failure}", file=sys.stderr)
    summary["pids"] = pids
    summary["bus"] = bus_kind(args)
    if "auth" in summary:
        summary["auth"]["rejected_total"] = merge_tallies(summary["auth"].get("rejected", {}).values())
    show_summary(summary, args.json, args.record, sys.stdout)
    if not args.json:
        if auth_line(summary):
            print(auth_line(summary))
        md = summary.get("min_distance_m")
        print(f"  min centre distance {md if md is None else round(md, 4)} m; world {summary.get('world')}; "
              f"ended: {summary.get('end')}")
        for f in summary.get("faults", ()):
            print(f"  fault: {f['component']} (pid {f['pid']}) {f['how']}"
                  + (f" at tick {f['tick']}" if f["tick"] is not None else "") + f": {f['action']}")
    if summary.get("end", "").startswith("aborted"):
        who = summary.get("culprit") or "world"
        print(f"fleet: error: {summary['end']} (culprit: {who})", file=sys.stderr)
    elif caught:
        print(f"fleet: interrupted ({summary['stopped_by']})", file=sys.stderr)
    return run_status(summary, caught)


def _lockdown(args: argparse.Namespace, sup: Supervisor, prefix: str, robots: list[str]) -> Lockdown | None:
    """Every component's identity and the router's ACL; None with ``--open-bus`` or with
    ``--connect`` and no ``--tls-dir`` (the running router decides who may connect)."""
    names = [*robots, "world", "relay", "supervisor", "cli", "recorder"] + (["foxglove"] if args.foxglove else [])
    kind = bus_kind(args)
    if kind == "tls":
        needed = [n for n in names if n != "recorder" or args.record]
        return tls_lockdown(Path(args.tls_dir).resolve(), sup.log_dir, prefix, needed)
    return usrpwd_lockdown(sup.log_dir, prefix, names) if kind == "usrpwd" else None


def bus_kind(args: argparse.Namespace) -> str:
    """``usrpwd`` (the default), ``tls`` (``--tls-dir``) or ``open`` (``--open-bus``, or a
    ``--connect`` router without ``--tls-dir``): the summary's ``bus`` field."""
    if args.tls_dir:
        return "tls"
    return "open" if args.open_bus or args.connect else "usrpwd"


def _start_components(sup: Supervisor, args: argparse.Namespace, sc, net, endpoint: str, prefix: str,
                      lock: Lockdown | None = None, rings: dict[str, Keyring] | None = None) -> None:
    """Start the recorder, the world, the relay and the robots, each with the one run spec
    (and, on a locked-down bus, its own ``--credentials``)."""
    ident = (lambda name: lock.args_for(name)) if lock else (lambda name: [])
    spec = RunSpec(sc, args.shield, args.completeness, args.seed, net.describe(), args.max_ticks,
                   args.realtime, args.tick_s, (endpoint,), prefix, args.zenoh_config)
    shared = ["--spec", str(write_spec(spec, sup.log_dir / "run-spec.json"))]

    def common(name: str) -> list[str]:  # authenticated: one 0600 spec per component, its own keys
        if rings is None or not rings[name].enabled:
            return shared
        return ["--spec", str(write_spec(replace(spec, keyring=rings[name]), sup.log_dir / f"spec-{name}.json"))]

    if rings is not None and rings["cli"].enabled:
        common("cli")  # fleet netem set --spec (the run note names it)
    proc = ["--log-level", args.log_level, "--connect-timeout", repr(args.ready_timeout)]
    wait = ["--wait-for", "supervisor"] + (["--wait-for", "recorder"] if args.record else [])
    wait += ["--wait-for", "foxglove"] if args.foxglove_wait else []
    if args.foxglove:
        _start_foxglove(sup, args, [*common("foxglove"), *proc, *ident("foxglove")])
    if args.record:
        sup.start("recorder", "recordings", ["record", *common("recorder"), "--out", args.record,
                                             *ident("recorder")])
    faults = ["--halt-after", str(args.halt_after)] + [a for w in args.wait_for for a in ("--wait-for", w)]
    if args.record:  # back-pressure: the recording keeps up within --record-lag ticks
        faults += ["--record-lag", str(args.record_lag)]
    if args.restart == "on-failure":  # the relay or router may come back; a robot may rejoin
        faults += ["--comeback-s", repr(args.restart_window), "--rejoin-wait", repr(args.restart_window)]
    sup.start("world", "world_sim", [*common("world"), "--world", args.world, *(["--gui"] if args.gui else []),
                                     *wait, "--json", *proc, *ident("world"), *faults], keep_stdout=True)
    sup.start("relay", "netem", [*common("relay"), *proc, *ident("relay")])
    for r in sc.robots:
        name = f"robot-{r.robot_id}"
        sup.start(name, "robot_agent", [*common(name), "--id", str(r.robot_id), *proc, *ident(name)])


def _check_foxglove(address: str) -> None:
    """``--foxglove HOST:PORT`` well formed, and the foxglove-sdk package installed (exit 2 if not)."""
    from recordings.live.ws import parse_address
    parse_address(address)
    try:
        import foxglove  # noqa: F401
    except ImportError:
        raise UserError("--foxglove", "needs the foxglove-sdk package (pip install foxglove-sdk)") from None


def _start_foxglove(sup: Supervisor, args: argparse.Namespace, rest: list[str]) -> None:
    """The live view (``python -m recordings.live``); its URL is printed once it serves."""
    child = sup.start("foxglove", "recordings.live",
                      ["--foxglove", args.foxglove, *(["--wait-viewer"] if args.foxglove_wait else []), *rest],
                      stdout=-1)
    line = sup.wait_line(child, "serving", args.ready_timeout)
    wait = " (the fleet starts when a client watches foxglove/scene)" if args.foxglove_wait else ""
    print(f"fleet: watch in Foxglove: open a Foxglove WebSocket connection to {line.split()[-1]}{wait}",
          file=sys.stderr, flush=True)


def _wait_live(sup: Supervisor, watch: _Watch, sig: _Signals, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    want = [n for n in sup.children if n != "router"]
    while True:
        missing = [n for n in want if n not in watch.alive]
        if not missing or sig.caught:
            return
        sup.check_crashed()
        if time.monotonic() > deadline:
            c = sup.children[missing[0]]
            raise ChildFailed(c, f"{', '.join(missing)} did not come up within {timeout:g} s "
                              f"(no liveliness token alive/{missing[0]}; pid {c.pid}, log {c.log_path})")
        watch.changed.wait(0.1)
        watch.changed.clear()


def _run_until_done(sup: Supervisor, watch: _Watch, bus: Bus, sig: _Signals, max_ticks: int,
                    robots: int, args: argparse.Namespace) -> dict | None:
    bar = Progress(max_ticks, robots, force=args.progress and not args.json)
    stop_sent_at: float | None = None
    try:
        while watch.summary is None:
            if (sig.caught or sup.fatal) and stop_sent_at is None:  # an outside stop, or a fatal fault
                stop_sent_at = time.monotonic()
                bus.put(keys.CONTROL, watch.seal(keys.CONTROL, protocol.encode(protocol.Control("stop"))))
            if stop_sent_at is not None and time.monotonic() - stop_sent_at > STOP_WAIT_S:
                return None
            if stop_sent_at is None:
                _check_children(sup, watch)
            s = watch.status
            if s is not None:
                bar.update(s.tick, s.arrived, s.dropped, s.overrides)
            watch.changed.wait(0.1)
            watch.changed.clear()
        s = watch.summary
        bar.update(s["ticks"], sum(s["arrived"]), s["packets_dropped"], s["shield_overrides"])
    finally:
        bar.close()
    return watch.summary


def _check_children(sup: Supervisor, watch: _Watch) -> None:
    """Hand every child that died to the restart policy (a world that exits with its summary
    just in flight did not die); a fatal fault is ``sup.fatal``, and the run loop ends the run."""
    for c in sup.exits():
        if c.name == "world":
            deadline = time.monotonic() + 1.0
            while watch.summary is None and time.monotonic() < deadline:
                watch.changed.wait(0.05)
            if watch.summary is not None:
                return
        f = sup.on_exit(c, watch.status.tick if watch.status is not None else None, time.monotonic())
        print(f"fleet: {f.text()}: {f.action}" + (f" ({f.why})" if f.why else ""), file=sys.stderr)


def _final_summary(summary: dict | None, sup: Supervisor, watch: _Watch | None, sc, net,
                   args: argparse.Namespace, caught: int, failure: str) -> dict:
    """The summary to print, whatever ended the run: the world's over the bus, else what the
    world printed, else the supervisor's own; annotated with the faults and the culprit."""
    world = sup.children.get("world")
    summary = summary or world_summary(world.out_path if world else None)
    if summary is None:
        d = net.describe().get("default", {})
        summary = fallback_summary(sc.name, len(sc.robots), args.shield, args.completeness,
                                   float("nan") if d.get("ge") else float(d.get("drop", 0.0)), args.seed,
                                   watch.status if watch else None, watch.violations if watch else 0)
    return annotate(summary, sup.faults, sup.restarts(), sup.fatal, caught)


def _note_run(endpoint: str, prefix: str, credentials: str | None = None, spec: str | None = None) -> None:
    """Note the run for ``fleet netem`` (with the ``cli`` identity of a locked-down bus)."""
    p = run_file()
    try:
        p.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
        p.write_text(json.dumps({"connect": endpoint, "prefix": prefix, "pid": os.getpid(),
                                 "credentials": credentials, "spec": spec}))
    except OSError:
        pass


def auth_note(prefix: str) -> Path:
    """Where the cli identity's spec of the run under ``prefix`` is noted on this machine, so
    ``fleet netem set --prefix P`` finds its keys however many runs share the machine."""
    return run_file().parent / f"auth-{prefix.replace('/', '-')}.json"


def _note_auth(prefix: str, spec: Path) -> None:
    try:
        p = auth_note(prefix)
        p.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
        p.touch(mode=0o600, exist_ok=True)
        p.write_text(json.dumps({"prefix": prefix, "spec": str(spec)}))
    except OSError:
        pass


def _forget_run(prefix: str) -> None:
    try:
        auth_note(prefix).unlink(missing_ok=True)
    except OSError:
        pass
    p = run_file()
    try:
        if json.loads(p.read_text()).get("prefix") == prefix:
            p.unlink()
    except (OSError, ValueError):
        pass
