"""Fixtures shared by the world tests: the relation check and the scenario drive loop.

(The test tree is imported with ``--import-mode=importlib``, so helpers are fixtures.)
"""
from __future__ import annotations

import math
from collections.abc import Callable

import pytest

from robot_agent.abstraction import State
from robot_agent.grid import GridMap
from world_sim.model import HEADING_TOL, Pose, World, target_pose, wrap_angle

R_D, E = 0.0704, 0.02
OPEN5 = GridMap.from_rows(["....."] * 5)  # 5 x 5, centre cell (2, 2) at the origin
CENTRE = (2, 2)


def _assert_in_relation(grid: GridMap, pose: Pose, state: State, e: float = E) -> None:
    """``pose`` is within ``e`` (inf-norm) and 0.01 rad of ``state`` (Eq. 27 with Eq. 31's e)."""
    tx, ty, tth = target_pose(grid, state)
    x, y, th = pose
    assert max(abs(x - tx), abs(y - ty)) <= e, (pose, state)
    assert abs(wrap_angle(th - tth)) <= HEADING_TOL, (pose, state)
    assert -math.pi < th <= math.pi


def _drive_scenario(world_kind: str, scenario: str = "paper-n4", drop: float = 0.0, seed: int = 0,
                    max_ticks: int = 400) -> tuple[int, float]:
    """Run ``scenario`` with shield beta, the world executing the simulation's applied inputs.

    Asserts every tick that the world's cells are the simulation's states, that nothing touched
    and that the pose stayed within R; returns ``(ticks until all arrived, min distance)``.
    """
    from fleet.mission.scenario import load_scenario
    from fleet.runtime.sim import FleetSim
    from netem.loss import LinkSpec, LossNetwork
    from world_sim.model import make_world

    sc = load_scenario(scenario)
    sim = FleetSim(sc, "beta", LossNetwork(seed, LinkSpec(drop=drop)), seed)
    starts = {r.robot_id: (r.start, r.heading) for r in sc.robots}
    world: World = make_world(world_kind, sc.grid, starts, sc.r_d, sc.e)
    min_d = math.inf
    try:
        for k in range(max_ticks):
            results = sim.step_all()
            rep = world.execute({i: r.applied for i, r in results.items()})
            expected = {i: (s.cell, s.heading) for i, s in sim.states.items()}
            assert rep.cells == expected, f"tick {k}"
            assert rep.min_distance_m >= 2 * sc.r_d, f"tick {k}"
            assert rep.robot_contacts == () and rep.wall_contacts == (), f"tick {k}"
            assert rep.relation_violations == (), f"tick {k}"
            for i, st in expected.items():
                _assert_in_relation(sc.grid, rep.poses[i], st, sc.e)
            min_d = min(min_d, rep.min_distance_m)
            if all(t is not None for t in sim.result.arrival_tick.values()):
                return k + 1, min_d
    finally:
        world.close()
    raise AssertionError(f"{scenario} did not finish in {max_ticks} ticks")


@pytest.fixture
def in_relation() -> Callable[..., None]:
    """``in_relation(grid, pose, state, e=E)`` asserts the pose is within e / 0.01 rad of state."""
    return _assert_in_relation


@pytest.fixture
def drive_scenario() -> Callable[..., tuple[int, float]]:
    """``drive_scenario(kind, scenario, drop, seed)`` drives a built-in scenario through a world
    with the in-process fleet simulation's decisions; returns (ticks, min distance)."""
    return _drive_scenario


class NodeHarness:
    """A :class:`world_sim.node.WorldNode` over a kinematic world, driven in memory.

    ``send`` hands the node one event at the harness's ``now`` (or ``at``) and keeps every
    message it returns decoded in ``puts``; the helpers build the robots' and relay's messages.
    """

    def __init__(self, scenario: str = "paper-n3", shield: str = "beta", completeness: str = "reach",
                 **clock) -> None:
        from fleet.mission.scenario import load_scenario
        from world_sim.model import make_world
        from world_sim.node import WorldClock, WorldNode

        self.sc = sc = load_scenario(scenario)
        self.start = {r.robot_id: (r.start, r.heading) for r in sc.robots}
        self.world = make_world("kinematic", sc.grid, self.start, sc.r_d, sc.e)
        clock = {"ready_timeout": 5.0, "stall_timeout": 5.0, **clock}
        self.node = WorldNode(sc, shield, self.world, "kinematic", 0, WorldClock(**clock),
                              completeness=completeness)
        self.now = 0.0
        self.puts: list[tuple[str, object]] = []

    def send(self, event, at: float | None = None) -> list[tuple[str, object]]:
        """Hand ``event`` to the node; return (and keep) its messages, decoded."""
        from fleet.wire import protocol

        if at is not None:
            self.now = at
        out = [(k, protocol.decode(b)) for k, b in self.node.handle(event, self.now)]
        self.puts += out
        return out

    def msg(self, source: str, message, robot: int | None = None) -> list[tuple[str, object]]:
        """One protocol message off the subscription ``source`` (a :class:`Source` name)."""
        from fleet.wire import protocol
        from world_sim.node import Received, Source

        src = Source[source]
        key = "" if robot is None else f"robot/{robot}/{src.value}"
        return self.send(Received(src, protocol.encode(message), key))

    def go_live(self) -> list[tuple[str, object]]:
        """Every required component's liveliness token appears."""
        from world_sim.node import Alive

        out = []
        for name in self.node.required:
            out += self.send(Alive(name, True))
        return out

    def packet(self, i: int, k: int, cell=None, next_cell=None):
        """Robot i's step-5 packet of tick k (by default at its start, announcing staying)."""
        from robot_agent.packet import Packet

        c = self.start[i][0] if cell is None else cell
        return Packet(i, k, k + 1, c, self.start[i][1], c if next_cell is None else next_cell)

    def send_packet(self, p) -> list[tuple[str, object]]:
        from robot_agent.packet import encode_packet
        from world_sim.node import Received, Source

        return self.send(Received(Source.PACKET, encode_packet(p), f"robot/{p.sender}/packet"))

    def delivery(self, k: int, rows) -> list[tuple[str, object]]:
        from fleet.wire import protocol

        return self.msg("DELIVERY", protocol.Delivery(k, tuple(rows)))

    def all_delivered(self, k: int) -> list[tuple[str, object]]:
        """Tick k's packet of every robot (at its current cell), each delivered to every other."""
        out = []
        for i in self.sc.roster:
            cell, _ = self.node.states[i]
            out += self.send_packet(self.packet(i, k, cell=cell))
        rows = [(i, j, 1, "", 0) for i in self.sc.roster for j in self.sc.roster if i != j]
        return out + self.delivery(k, rows)

    def decide(self, k: int, inputs=None, announce=None, robots=None) -> list[tuple[str, object]]:
        """Decision(k) and Command(k) of every robot (of ``robots``): ``inputs`` default STAY."""
        from fleet.wire import protocol
        from robot_agent.abstraction import Input

        out = []
        for i in (self.sc.roster if robots is None else robots):
            cell, h = self.node.states[i]
            u = (inputs or {}).get(i, Input.STAY)
            nxt = (announce or {}).get(i, cell)
            out += self.msg("DECISION", protocol.Decision(
                k, i, cell, h, int(u), int(u), False, False, "", "", nxt, (), (), ()), i)
            out += self.msg("COMMAND", protocol.Command(k, i, int(u)), i)
        return out

    def of(self, cls: type, out=None) -> list:
        """The kept (or the given) messages of one type."""
        return [m for _, m in (self.puts if out is None else out) if isinstance(m, cls)]

    def close(self) -> None:
        self.world.close()


@pytest.fixture
def world_node():
    """``world_node(scenario="paper-n3", shield="beta", completeness="reach", **WorldClock)``:
    a :class:`NodeHarness` (its kinematic world is closed after the test)."""
    made: list[NodeHarness] = []

    def make(*args, **kwargs) -> NodeHarness:
        made.append(NodeHarness(*args, **kwargs))
        return made[-1]

    yield make
    for h in made:
        h.close()
