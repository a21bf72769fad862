"""``fleet resim``: re-drive every robot's pure ``step()`` from a recording and compare outputs.

The metadata rebuilds each robot's :class:`~robot_agent.step.RobotConfig` (map, roster, target,
shield, completeness rule (``strict`` when not recorded), r_d, e and the recorded
``robot_params``) and its initial state.  Then, tick by tick, the robot is stepped with exactly
what it had recorded as inputs:

- received: the packets ``Decision.received`` lists as (sender, tick), looked up in the recorded
  ``robot/*/packet`` messages, in that order (late ones and duplicates included); a ``strict``
  recording made before ``Decision.received`` existed uses the recorded packets of tick k-1 of the
  senders its decision lists as accepted (``Decision.inbox``);
- the tick's news: the halted and rejoined robots of the recorded ``world/tick`` (a rejoined
  robot restarts from an empty state at its rejoin cell, docs/semantics.md 3b);
- sensed state: ``Decision.cell`` and ``Decision.heading``;
- RNG: ``tick_rng(seed, robot, k)``.

Its outputs must equal the recorded ones: the decision's controller input, applied input,
override, dropout, reason, event, announced next cell, blocked cells and avoidance trajectory
(with ``Decision.received`` also the accepted senders, the rejections, ``stale`` and
``full_knowledge``), and the packet's bytes (unless the runtime recorded it as withheld on
``robot/*/withheld`` or the delivery rows say ``withheld``/``halted``: the motion did not happen,
so no packet was sent).  As in the robot process, a robot's state takes
the tick it steps at (in realtime runs a robot that fell behind skips ticks: those have no
decision and are skipped here too).  The first difference is reported.  Exit status 0 when everything matches,
1 on a divergence (a reproducibility failure, not a safety violation: that is ``fleet verify``'s
exit 3), 2 on bad input.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

from fleet.mission.configs import robot_configs
from fleet.mission.scenario import RobotSpec, Scenario
from fleet.wire.errors import UserError
from fleet.wire.records import decision_message
from recordings.model import Recording
from robot_agent.memory import COMPLETENESS, NO_NEWS, REACH, TickNews
from robot_agent.packet import Packet, decode_packet, encode_packet
from robot_agent.rng import tick_rng
from robot_agent.step import RobotState, step

COMPARED = ("controller_input", "applied", "overridden", "dropout", "reason", "event", "next_cell",
            "blocked", "trajectory")
# compared too when the robot was re-driven with what it received (recordings with Decision.received)
RECEIVED_COMPARED = ("inbox", "rejected", "rejections", "stale", "full_knowledge")


@dataclass(frozen=True)
class Divergence:
    tick: int
    robot: int
    what: str
    recorded: object
    resimulated: object

    def __str__(self) -> str:
        return (f"tick {self.tick}: MR{self.robot} {self.what}: recorded {self.recorded!r}, "
                f"resimulated {self.resimulated!r}")


@dataclass
class ResimReport:
    robots: int = 0
    steps: int = 0
    ticks: int = 0
    skipped: int = 0          # (tick, robot) pairs without a decision: the robot did not step
    divergence: Divergence | None = None

    @property
    def ok(self) -> bool:
        return self.divergence is None


def scenario_of(rec: Recording) -> Scenario:
    """The scenario as far as the robots' configs need it, rebuilt from the metadata."""
    starts, targets = rec.starts, rec.targets
    try:
        specs = tuple(RobotSpec(i, starts[i][0], starts[i][1], targets[i][0], targets[i][1]) for i in rec.roster)
    except KeyError as exc:
        raise UserError(str(rec.path), f"the 'run' metadata has no start or target for robot {exc.args[0]}") from None
    return Scenario(str(rec.meta.get("scenario", "")), rec.grid, specs, rec.r_d, rec.e)


def _news(rec: Recording, k: int) -> TickNews:
    """``Tick(k)``'s halted and rejoined robots as the robots were handed them."""
    halted, rejoined = rec.news(k)
    if not halted and not rejoined:
        return NO_NEWS
    return TickNews(tuple(sorted(halted.items())), tuple(rejoined))


def _received(rec: Recording, k: int, i: int, d) -> tuple[list[Packet] | None, Divergence | None]:
    """The packets robot i was handed at tick k: ``Decision.received`` looked up, in order."""
    got: list[Packet] = []
    for s, t in d.received:
        p = rec.packets.get(int(t), {}).get(int(s))
        if p is None:
            return None, Divergence(k, i, f"received packet of MR{s} for tick {t}", "not recorded", "needed")
        got.append(decode_packet(p[1]))
    return got, None


def _inbox(rec: Recording, k: int, i: int, d) -> tuple[dict[int, Packet] | None, Divergence | None]:
    """Strict recordings without ``Decision.received``: the accepted packets of tick k-1."""
    prev = rec.packets.get(k - 1, {})
    inbox: dict[int, Packet] = {}
    for j in d.inbox:
        if j not in prev:
            return None, Divergence(k, i, f"inbox packet from MR{j}", "not recorded", "needed")
        inbox[j] = decode_packet(prev[j][1])
    return inbox, None


def resim(rec: Recording) -> ResimReport:
    """Re-drive every robot; stops at the first divergence."""
    if "seed" not in rec.meta or "shield" not in rec.meta:
        raise UserError(str(rec.path), "the 'run' metadata has no seed or shield: cannot re-simulate")
    seed, shield, completeness = int(rec.meta["seed"]), str(rec.meta["shield"]), rec.completeness
    if completeness not in COMPLETENESS:
        raise UserError(str(rec.path), f"unknown completeness rule {completeness!r} in the 'run' metadata")
    sc = scenario_of(rec)
    cfgs = robot_configs(sc, shield, completeness, **dict(rec.meta.get("robot_params", {})))
    report = ResimReport(robots=len(cfgs))
    ticks = sorted(rec.decisions)
    if not ticks:
        raise UserError(str(rec.path), "no robot/*/decision messages: nothing to re-simulate")
    if ticks[0] != 0:
        raise UserError(str(rec.path), f"the recording starts at tick {ticks[0]}; resim needs the run from tick 0")
    states = {r.robot_id: RobotState.initial(r.start, r.heading) for r in sc.robots}
    report.ticks = len(ticks)
    for k in ticks:
        news = _news(rec, k)
        rejoined = {j for j, _kr, _c in news.rejoined}
        for i in sc.roster:
            d = rec.decisions[k].get(i)
            if d is None:
                report.skipped += 1  # halted, or (realtime) it fell behind: the robot did not step
                continue
            sensed = ((int(d.cell[0]), int(d.cell[1])), int(d.heading))
            if i in rejoined:  # docs/semantics.md 3b: a new controller in its cell, an empty memory
                cell = next(c for j, _kr, c in news.rejoined if j == i)
                states[i] = replace(RobotState.initial(cell, sensed[1]), tick=k)
            by_received = completeness == REACH or bool(d.received)
            if by_received:
                got, bad = _received(rec, k, i, d)
            else:
                got, bad = _inbox(rec, k, i, d)
            if bad is not None:
                report.divergence = bad
                return report
            st = states[i] if states[i].tick == k else replace(states[i], tick=k)
            r = step(cfgs[i], st, got, sensed, tick_rng(seed, i, k), news)
            mine = decision_message(k, i, sensed, r, got if by_received else ())
            for name in COMPARED + (RECEIVED_COMPARED if by_received else ()):
                a, b = getattr(d, name), getattr(mine, name)
                if a != b:
                    report.divergence = Divergence(k, i, name, a, b)
                    return report
            sent = rec.packets.get(k, {}).get(i)
            if sent is None and not rec.not_sent(k, i):
                report.divergence = Divergence(k, i, "packet", "not recorded", r.packet)
                return report
            if sent is not None and sent[1] != encode_packet(r.packet):
                report.divergence = Divergence(k, i, "packet", sent[0], r.packet)
                return report
            states[i] = r.state
            report.steps += 1
    return report


def format_report(rec: Recording, report: ResimReport) -> str:
    if report.ok:
        skipped = f" ({report.skipped} robot-ticks without a decision skipped)" if report.skipped else ""
        return (f"{rec.path}: OK, {report.steps} steps of {report.robots} robots over {report.ticks} ticks "
                f"re-simulated; every applied input, decision and packet matches{skipped}")
    return (f"{rec.path}: DIVERGED at {report.divergence}\n"
            f"  {report.steps} steps matched before it")


def report_json(rec: Recording, report: ResimReport) -> dict:
    """The ``fleet resim --json`` object."""
    d = report.divergence
    return {"file": str(rec.path), "ok": report.ok, "steps": report.steps, "ticks": report.ticks,
            "robots": report.robots, "skipped": report.skipped,
            "divergence": None if d is None else {"tick": d.tick, "robot": d.robot, "what": d.what,
                                                  "recorded": repr(d.recorded), "resimulated": repr(d.resimulated),
                                                  "text": str(d)}}
