"""Shared fixtures of the recording tests: simulated recordings, hand-made tiny recordings, a
Zenoh router, and a runner for ``fleet`` subcommands in-process."""
from __future__ import annotations

import json
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from fleet.wire import keys, protocol
from fleet.cli.main import main as fleet_main
from recordings.writer import McapRecorder, TICK_NS
from robot_agent.grid import GridMap, heading_angle
from robot_agent.packet import Packet, encode_packet


@dataclass
class Result:
    rc: int
    out: str
    err: str

    def json(self) -> dict:
        return json.loads(self.out)


@pytest.fixture
def fleet(capsys):
    """``fleet(*argv)`` runs a fleet subcommand in-process and returns its status and output."""
    def run(*argv: str) -> Result:
        capsys.readouterr()
        rc = fleet_main([str(a) for a in argv])
        cap = capsys.readouterr()
        return Result(rc, cap.out, cap.err)
    return run


def sim_record(path: Path, *args: str) -> Path:
    rc = fleet_main(["sim", *args, "--record", str(path), "--json"])
    assert rc in (0, 1), f"fleet sim {args} exited {rc}"
    return path


@pytest.fixture(name="sim_record")
def sim_record_fixture():
    """``sim_record(path, *fleet_sim_args)`` records a simulation and returns the path."""
    return sim_record


@pytest.fixture(scope="session")
def n4_beta(tmp_path_factory) -> Path:
    """paper-n4, shield beta, Bernoulli drop 0.2, seed 0 (every robot arrives)."""
    return sim_record(tmp_path_factory.mktemp("sim") / "n4-beta.mcap",
                      "--scenario", "paper-n4", "--shield", "beta", "--drop", "0.2", "--seed", "0")


@pytest.fixture(scope="session")
def n3_alpha(tmp_path_factory) -> Path:
    """paper-n3, shield alpha, no loss: the Section V-B head-on deadlock."""
    return sim_record(tmp_path_factory.mktemp("sim") / "n3-alpha.mcap",
                      "--scenario", "paper-n3", "--shield", "alpha", "--seed", "0")


# --- hand-made tiny recordings --------------------------------------------------------------

TINY_ROWS = [".....", ".....", "....."]  # 5 x 3, all free
TINY_G = 0.2
TINY_RD = 0.0704


@dataclass
class Tiny:
    """A tiny two- or three-robot run given by its cells per tick; every other message is derived
    so that, unless a test overrides something, every invariant holds."""

    cells: list[dict[int, tuple[int, int]]]                       # cells at the start of tick k
    headings: dict[int, int] = field(default_factory=dict)
    announce: dict[tuple[int, int], tuple[int, int]] = field(default_factory=dict)   # (k, robot)
    blocked: dict[tuple[int, int], tuple[tuple[int, int], ...]] = field(default_factory=dict)
    missing: dict[tuple[int, int], set[int]] = field(default_factory=dict)           # inbox gaps
    pose: dict[tuple[int, int], tuple[float, float, float]] = field(default_factory=dict)
    deliveries: bool = True   # write relay/delivery rows (a lost row for every inbox gap)

    @property
    def roster(self) -> list[int]:
        return sorted(self.cells[0])

    def heading(self, rid: int) -> int:
        return self.headings.get(rid, 0)

    def after(self, k: int, rid: int) -> tuple[int, int]:
        return self.cells[k + 1][rid] if k + 1 < len(self.cells) else self.cells[k][rid]

    def write(self, path: Path) -> Path:
        grid = GridMap.from_rows(TINY_ROWS, TINY_G)
        roster = self.roster
        meta = {"scenario": "tiny", "robots": roster, "seed": 0, "shield": "beta",
                "loss_model": {"default": {"drop": 0.0}, "links": {}}, "grid": TINY_G,
                "robot_radius": TINY_RD, "position_error": 0.02, "map_rows": TINY_ROWS,
                "starts": {str(i): [list(self.cells[0][i]), self.heading(i)] for i in roster},
                "targets": {str(i): [list(self.cells[-1][i]), None] for i in roster},
                "source": "test", "created_wall_clock": "2000-01-01T00:00:00Z"}
        w = McapRecorder(path, meta, foxglove_channels=False)
        for k, cells in enumerate(self.cells):
            t = k * TICK_NS
            w.write(keys.TICK, protocol.encode(protocol.Tick(k)), t)
            rows = []
            for i in roster:
                x, y = grid.centre(cells[i])
                th = heading_angle(self.heading(i))
                x, y, th = self.pose.get((k, i), (x, y, th))
                rows.append((i, x, y, th, cells[i][0], cells[i][1], self.heading(i)))
            w.write(keys.POSES, protocol.encode(protocol.Poses(k, tuple(rows))), t)
            for i in roster:
                nxt = self.after(k, i)
                announce = self.announce.get((k, i), self.after(k + 1, i) if k + 1 < len(self.cells) else nxt)
                moved = nxt != cells[i]
                inbox = tuple(j for j in roster if j != i and k > 0 and j not in self.missing.get((k, i), set()))
                complete = len(inbox) == len(roster) - 1
                d = protocol.Decision(tick=k, robot=i, cell=cells[i], heading=self.heading(i),
                                      controller_input=1 if moved else 0, applied=1 if moved else 0,
                                      overridden=False, dropout=not complete, reason="", event="",
                                      next_cell=announce, blocked=self.blocked.get((k, i), ()),
                                      trajectory=(), inbox=inbox)
                w.write(keys.DECISION, protocol.encode(d), t)
                p = Packet(sender=i, tick=k, seq=k + 1, cell=nxt, heading=self.heading(i), next_cell=announce,
                           blocked=self.blocked.get((k, i), ()))
                w.write(keys.PACKET, encode_packet(p), t)
            if self.deliveries:  # the fate of every packet of tick k: lost where tick k+1's inbox lacks it
                links = tuple((i, j, 0 if i in self.missing.get((k + 1, j), set()) else 1,
                               "loss" if i in self.missing.get((k + 1, j), set()) else "", 0)
                              for i in roster for j in roster if j != i)
                w.write(keys.DELIVERY, protocol.encode(protocol.Delivery(k, links)), t)
        w.close()
        return path


@pytest.fixture
def tiny() -> Tiny:
    """MR1 drives east along the middle row for two ticks; MR2 and MR3 stand still.

    Tick 0 nobody moves (no inbox yet); during ticks 1 and 2 MR1 moves (0,1) -> (1,1) -> (2,1).
    """
    a = {1: (0, 1), 2: (4, 1), 3: (4, 2)}
    b = {1: (1, 1), 2: (4, 1), 3: (4, 2)}
    c = {1: (2, 1), 2: (4, 1), 3: (4, 2)}
    return Tiny([a, a, b, c])


# --- Zenoh ----------------------------------------------------------------------------------

@pytest.fixture(scope="session")
def router():
    """A Zenoh router on a free loopback port; yields its endpoint."""
    from fleet.wire.zconfig import free_port, open_session
    ep = f"tcp/127.0.0.1:{free_port()}"
    session = open_session("router", listen=[ep])
    yield ep
    session.close()


def _start_recorder(endpoint: str, prefix: str, out: Path, *extra: str) -> subprocess.Popen:
    """The recorder process, as the supervisor starts it."""
    return subprocess.Popen([sys.executable, "-m", "recordings", "record", "--connect", endpoint,
                             "--prefix", prefix, "--out", str(out), *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_alive(session, prefix: str, proc: subprocess.Popen, timeout: float = 60.0) -> None:
    """Until the recorder's liveliness token ``<prefix>/alive/recorder`` is visible."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"recorder exited {proc.returncode}: {proc.stderr.read()}")
        replies = list(session.liveliness().get(keys.full(prefix, keys.alive(keys.RECORDER)), timeout=1.0))
        if any(r.ok is not None for r in replies):
            return
        time.sleep(0.05)
    raise AssertionError("the recorder's liveliness token never appeared")


@pytest.fixture
def start_recorder():
    """``start_recorder(endpoint, prefix, out, *args)`` starts a recorder process."""
    return _start_recorder


@pytest.fixture
def wait_alive():
    """``wait_alive(session, prefix, proc)`` waits for the recorder's liveliness token."""
    return _wait_alive


@pytest.fixture(scope="session")
def client(router):
    from fleet.wire.zconfig import open_session
    session = open_session("client", connect=[router])
    yield session
    session.close()


@pytest.fixture(scope="session")
def live_recording(router, client, n4_beta, tmp_path_factory) -> Path:
    """A recorder process records the n4_beta run republished on Zenoh by ``fleet replay
    --publish``; the run ends with a ``fleet/control`` stop message, as ``fleet run`` ends."""
    out = tmp_path_factory.mktemp("live") / "live.mcap"
    prefix = "test/live"
    proc = _start_recorder(router, prefix, out, "--scenario", "paper-n4", "--drop", "0.2", "--seed", "0")
    try:
        _wait_alive(client, prefix, proc)
        assert fleet_main(["replay", str(n4_beta), "--publish", "--connect", router, "--prefix", prefix,
                           "--rate", "0"]) == 0
        stop = client.declare_publisher(keys.full(prefix, keys.CONTROL))
        stop.put(protocol.encode(protocol.Control("stop")))
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, proc.stderr.read()
    return out
