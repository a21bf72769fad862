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
from pathlib import Path

from fleet.cli.progress import Progress
from fleet.mission.options import add_scenario_args, network_from_args, scenario_from_args
from fleet.mission.results import default_max_ticks, exit_status, show_summary
from fleet.mission.spec import RunSpec, write_spec
from fleet.runtime.supervisor import ChildFailed, Supervisor
from fleet.wire import keys, protocol
from fleet.wire.bus import Bus, check_prefix, open_bus
from fleet.wire.errors import UserError
from fleet.wire.zconfig import check_endpoint, free_port

READY_TIMEOUT_S = 30.0
STOP_WAIT_S = 1.0  # after Ctrl-C: how long the world may take to report its partial summary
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
    w.add_argument("--json", action="store_true", help="print one JSON summary object")
    w.add_argument("--progress", action="store_true", help="show the progress bar even when not a TTY")
    z = p.add_argument_group("zenoh")
    z.add_argument("--listen", metavar="ENDPOINT",
                   help="the router's endpoint (default tcp/127.0.0.1:<free port>)")
    z.add_argument("--connect", metavar="ENDPOINT", help="use this running router instead of starting one")
    z.add_argument("--prefix", help="key prefix of the run (default asf/<random hex>)")
    z.add_argument("--zenoh-config", metavar="FILE.json5", help="a Zenoh config file for every component")
    z.add_argument("--ready-timeout", type=float, default=READY_TIMEOUT_S, metavar="S",
                   help=f"fail when a component is not live after this long (default {READY_TIMEOUT_S:g} s)")
    z.add_argument("--log-level", default="WARNING", choices=("DEBUG", "INFO", "WARNING", "ERROR"),
                   help="the components' log level (logs are kept when a component fails)")
    z.add_argument("--keep-logs", action="store_true", help="keep the components' log directory")


class _Watch:
    """What the supervisor hears from the fleet: liveliness, progress and the summary."""

    def __init__(self, bus: Bus) -> None:
        self.alive: set[str] = set()
        self.status: protocol.Status | None = None
        self.summary: dict | None = None
        self.changed = threading.Event()
        bus.watch_alive(self._alive)
        bus.subscribe(keys.STATUS, self._status)
        bus.subscribe(keys.SUMMARY, self._summary)

    def _alive(self, name: str, up: bool) -> None:
        (self.alive.add if up else self.alive.discard)(name)
        self.changed.set()

    def _status(self, key: str, data: bytes) -> None:
        try:
            msg = protocol.decode(data)
        except protocol.MessageError:
            return
        if isinstance(msg, protocol.Status):
            self.status = msg
            self.changed.set()

    def _summary(self, key: str, data: bytes) -> None:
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
    if args.record:
        rec = Path(args.record)
        if rec.parent and not rec.parent.exists():
            raise UserError("--record", f"{rec.parent}: no such directory")
    return sc, net, max_ticks


def cmd_run(args: argparse.Namespace) -> int:
    sc, net, max_ticks = validate(args)
    prefix = args.prefix or f"asf/{secrets.token_hex(4)}"
    endpoint = args.connect or args.listen or f"tcp/127.0.0.1:{_run_port()}"
    sup = Supervisor(keep_logs=args.keep_logs)
    sig = _Signals()
    bus: Bus | None = None
    summary: dict | None = None
    failure = ""
    try:
        if not args.connect:
            router = sup.start("router", "fleet.runtime.router", ["--listen", endpoint, "--log-level", args.log_level]
                               + (["--zenoh-config", args.zenoh_config] if args.zenoh_config else []),
                               stdout=-1)
            sup.wait_line(router, "listening on", args.ready_timeout, lambda: bool(sig.caught))
        conn = argparse.Namespace(connect=[endpoint], prefix=prefix, zenoh_config=args.zenoh_config,
                                  connect_timeout=args.ready_timeout)
        bus = open_bus(conn, "supervisor")
        watch = _Watch(bus)
        bus.announce()
        _note_run(endpoint, prefix)
        if not args.json:
            print(f"fleet: {sc.name}, {len(sc.robots)} robots, {args.world} world, "
                  f"{'realtime' if args.realtime else 'lock-step'}; router {endpoint}, prefix {prefix}\n"
                  f"       change loss live: fleet netem set --drop 0.3 | --link 2:1 --drop 1.0",
                  file=sys.stderr)
        _start_components(sup, args, sc, net, endpoint, prefix)
        _wait_live(sup, watch, sig, args.ready_timeout)
        summary = _run_until_done(sup, watch, bus, sig, max_ticks, len(sc.robots), args)
        if summary is not None and summary.get("end", "").startswith("aborted"):
            sup.expect_exit(["world"])
            sup.check_crashed(failures_only=True)  # name the component that took the run down
    except ChildFailed as exc:
        failure = str(exc)
        sup.keep_logs = True
    finally:
        names = [n for n in sup.children if n != "router"]
        quick = bool(sig.caught or failure)  # Ctrl-C/SIGTERM: everything ends within 5 s
        sup.stop(names, clean_s=0.3 if quick else 3.0, grace_s=1.5)
        if bus is not None:
            bus.close()
        if "router" in sup.children:
            sup.stop(["router"], clean_s=0.0, grace_s=0.5 if quick else 1.0)
        sig.restore()
        _forget_run(prefix)
        sup.cleanup()
    return _report(summary, failure, sig.caught, sup.pids(), args)


def _report(summary: dict | None, failure: str, caught: int, pids: dict, args: argparse.Namespace) -> int:
    """Print the summary (text or ``--json``) and return the exit status, naming what went wrong."""
    if failure and not caught:
        print(f"fleet: error: {failure}", file=sys.stderr)
        if summary is None:
            return 1
    if summary is None:
        print("fleet: interrupted before the world reported a summary", file=sys.stderr)
        return 128 + (caught or signal.SIGINT)
    summary["pids"] = pids
    show_summary(summary, args.json, args.record, sys.stdout)
    if not args.json:
        md = summary.get("min_distance_m")
        print(f"  min centre distance {md if md is None else round(md, 4)} m; world {summary.get('world')}; "
              f"ended: {summary.get('end')}")
    if summary.get("end", "").startswith("aborted"):
        print(f"fleet: error: world {summary['end']}", file=sys.stderr)
        return 1
    if caught and summary.get("end") == "stopped":
        print("fleet: interrupted", file=sys.stderr)
        return 128 + caught
    return exit_status(summary)


def _run_port() -> int:
    """A free loopback port for this run's router, never Zenoh's default 7447."""
    port = free_port()
    while port == 7447:
        port = free_port()
    return port


def _start_components(sup: Supervisor, args: argparse.Namespace, sc, net, endpoint: str, prefix: str) -> None:
    """Start the recorder, the world, the relay and the robots, each with the one run spec."""
    spec = RunSpec(sc, args.shield, args.completeness, args.seed, net.describe(), args.max_ticks,
                   args.realtime, args.tick_s, (endpoint,), prefix, args.zenoh_config)
    common = ["--spec", str(write_spec(spec, sup.log_dir / "run-spec.json"))]
    proc = ["--log-level", args.log_level, "--connect-timeout", repr(args.ready_timeout)]
    wait = ["--wait-for", "supervisor"] + (["--wait-for", "recorder"] if args.record else [])
    if args.record:
        sup.start("recorder", "recordings", ["record", *common, "--out", args.record])
    sup.start("world", "world_sim", [*common, "--world", args.world, *(["--gui"] if args.gui else []),
                                     *wait, "--json", *proc])
    sup.start("relay", "netem", [*common, *proc])
    for r in sc.robots:
        sup.start(f"robot-{r.robot_id}", "robot_agent", [*common, "--id", str(r.robot_id), *proc])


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
            if sig.caught and stop_sent_at is None:
                stop_sent_at = time.monotonic()
                bus.put(keys.CONTROL, protocol.encode(protocol.Control("stop")))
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
    """A child that exits before the summary crashed, unless the summary is just in flight."""
    try:
        sup.check_crashed()
    except ChildFailed:
        deadline = time.monotonic() + 1.0
        while watch.summary is None and time.monotonic() < deadline:
            watch.changed.wait(0.05)
        if watch.summary is None:
            raise


def _note_run(endpoint: str, prefix: str) -> None:
    p = run_file()
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(json.dumps({"connect": endpoint, "prefix": prefix, "pid": os.getpid()}))
    except OSError:
        pass


def _forget_run(prefix: str) -> None:
    p = run_file()
    try:
        if json.loads(p.read_text()).get("prefix") == prefix:
            p.unlink()
    except (OSError, ValueError):
        pass
