"""A run's result and the rules that end it, written once for ``fleet sim``, the world process and
the benchmarks: the end-of-run verdict, the exit status, the summary and its text form."""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field

from fleet.mission.scenario import Scenario
from fleet.safety.monitor import Violation
from robot_agent.memory import REACH

STUCK_TICKS = 10  # a non-arrived robot that has not moved for this long is 'held' at the end
UNINFORMED = ("stale", "incomplete")  # hold reasons of a robot waiting for news


@dataclass(frozen=True)
class Fault:
    """``--halt ID@TICK`` or ``--rejoin ID@TICK`` (docs/semantics.md 3b)."""

    robot: int
    tick: int


@dataclass(frozen=True)
class Freeze:
    """``fleet sim --freeze ID@TICK``: robot ID's controller stops dead, as under SIGSTOP, before it
    steps tick TICK (``after_command``: once it has sent tick TICK's command, so its packet of TICK
    never goes out).  It sends nothing more and its liveliness token stays, so the world notices
    only by the commands it misses and halts it after H of them in a row (docs/semantics.md 3b),
    or at a ``--halt`` of it, whichever comes first.  Why: a dead controller's last packet can be
    older than the tick before its halt, and its frozen reach set is then larger; ``--halt`` alone
    always leaves the packet of the tick before."""

    robot: int
    tick: int
    after_command: bool = False


@dataclass
class SimResult:
    scenario: str
    robots: int
    shield: str
    drop: float
    seed: int
    completeness: str = REACH
    ticks: int = 0
    arrived: list[bool] = field(default_factory=list)
    violations: list[Violation] = field(default_factory=list)
    deadlock: bool = False
    stalled: bool = False
    cycle: bool = False
    shield_overrides: int = 0
    avoidance_trajectories: int = 0
    packets_sent: int = 0
    packets_dropped: int = 0
    packets_late: int = 0
    robot_ticks: int = 0
    full_knowledge_ticks: int = 0
    arrival_tick: dict[int, int | None] = field(default_factory=dict)
    paths: dict[int, list[tuple[int, int]]] = field(default_factory=dict)
    halted: dict[int, int] = field(default_factory=dict)

    @property
    def all_arrived(self) -> bool:
        return bool(self.arrived) and all(self.arrived)

    @property
    def makespan(self) -> int | None:
        return max(self.arrival_tick.values()) if self.all_arrived else None

    @property
    def sum_of_costs(self) -> int | None:
        return sum(self.arrival_tick.values()) if self.all_arrived else None

    @property
    def exit_status(self) -> int:
        """0 all arrived safely, 1 not all arrived, 3 an invariant was violated."""
        return exit_status({"collisions": len(self.violations), "all_arrived": self.all_arrived})

    @property
    def full_knowledge(self) -> float | None:
        """The fraction of robot-ticks with every other robot's packet of the previous tick."""
        return round(self.full_knowledge_ticks / self.robot_ticks, 4) if self.robot_ticks else None

    def summary(self) -> dict:
        return {"scenario": self.scenario, "robots": self.robots, "shield": self.shield,
                "completeness": self.completeness,
                "drop": self.drop, "seed": self.seed, "ticks": self.ticks, "arrived": self.arrived,
                "all_arrived": self.all_arrived, "collisions": len(self.violations),
                "violations": [str(v) for v in self.violations[:10]], "deadlock": self.deadlock,
                "stalled": self.stalled, "full_knowledge": self.full_knowledge,
                "shield_overrides": self.shield_overrides,
                "avoidance_trajectories": self.avoidance_trajectories,
                "packets_sent": self.packets_sent, "packets_dropped": self.packets_dropped,
                "packets_late": self.packets_late,
                "halted": {str(i): k for i, k in sorted(self.halted.items())},
                "makespan": self.makespan, "sum_of_costs": self.sum_of_costs}


def end_verdict(res: SimResult, still: dict[int, int], last_reason: dict[int, str],
                roster: tuple[int, ...]) -> None:
    """The end-of-run rule: every unarrived, unhalted robot held ``STUCK_TICKS`` ticks is a
    deadlock when some hold rests on fresh knowledge, and a stall when all wait for news."""
    if res.all_arrived or res.deadlock:
        return
    waiting = [i for i, a in zip(roster, res.arrived) if not a and i not in res.halted]
    if not waiting or not all(still[i] >= STUCK_TICKS for i in waiting):
        return
    if all(last_reason.get(i, "") in UNINFORMED for i in waiting):
        res.stalled = True
    else:
        res.deadlock = True


def show_summary(summary: dict, as_json: bool, record: str | None, out) -> None:
    """Print a run's summary as one JSON line or as text (``fleet sim`` and ``fleet run``)."""
    if record:
        summary["record"] = record
    if as_json:
        print(json.dumps(summary), file=out)
    else:
        print_summary(summary, out)


def print_summary(s: dict, out) -> None:
    arrived = sum(s["arrived"])
    verdict = ("all arrived" if s["all_arrived"] else "DEADLOCK" if s["deadlock"]
               else "STALLED (waiting for news)" if s.get("stalled") else "not all arrived")
    print(f"{s['scenario']}: {s['robots']} robots, shield {s['shield']}, "
          f"completeness {s.get('completeness', 'strict')}, drop {s['drop']}, seed {s['seed']}", file=out)
    print(f"  {verdict} after {s['ticks']} ticks ({arrived}/{s['robots']} arrived); "
          f"invariant violations: {s['collisions']}", file=out)
    print(f"  makespan {s['makespan']}  sum of costs {s['sum_of_costs']}  shield overrides "
          f"{s['shield_overrides']}  avoidance trajectories {s['avoidance_trajectories']}", file=out)
    late = f"  late {s['packets_late']}" if s.get("packets_late") else ""
    full = s.get("full_knowledge")
    know = f"  full knowledge {100 * full:.1f} % of robot-ticks" if full is not None else ""
    print(f"  packets sent {s['packets_sent']}  dropped {s['packets_dropped']}{late}{know}", file=out)
    if s.get("halted"):
        print("  halted: " + ", ".join(f"MR{i} since tick {k}" for i, k in s["halted"].items()), file=out)
    for v in s.get("violations", []):
        print(f"  VIOLATION {v}", file=out)


def default_max_ticks(sc: Scenario) -> int:
    """A tick budget that scales with the map: generous for the paper's small maps."""
    return max(500, 4 * (sc.grid.width + sc.grid.height) * max(1, len(sc.robots)))


def exit_status(summary: dict) -> int:
    """The statuses of ``fleet sim`` and ``fleet run``: 3 an invariant was violated, 0 every robot
    arrived, else 1 (2, bad input, never gets this far)."""
    if summary["collisions"]:
        return 3
    return 0 if summary["all_arrived"] else 1


def percentile(xs, q: float) -> float | None:
    """The nearest-rank ``q`` quantile of ``xs`` (``None`` when empty): one definition of the p99
    that every latency report uses."""
    s = sorted(xs)
    if not s:
        return None
    return float(s[min(len(s) - 1, max(0, math.ceil(q * len(s)) - 1))])
