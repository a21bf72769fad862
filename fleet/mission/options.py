"""Command-line options shared by ``fleet sim``, ``fleet run`` and every component: scenario,
shield, completeness, loss, seed, or one ``--spec FILE`` (:mod:`fleet.mission.spec`) that stands
for all of them."""
from __future__ import annotations

import argparse

from fleet.mission.scenario import MAX_MAP_CELLS, Scenario, from_mapf, load_scenario
from fleet.mission.spec import SpecAction
from fleet.wire.errors import UserError
from netem.loss import LinkSpec, LossNetwork, LossSpecError

DEFAULT_SCENARIO = "paper-n4"


def add_scenario_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("scenario")
    g.add_argument("--spec", action=SpecAction, metavar="FILE", default=None,
                   help="a run spec written by fleet run (scenario, rule, loss, seed, endpoints): "
                        "stands for those options; give it first, later options override it")
    g.add_argument("--scenario", default=None, help=f"built-in name or TOML file (default {DEFAULT_SCENARIO})")
    g.add_argument("--map", dest="map_file",
                   help="a MAPF benchmark .map file, or a shipped map's name (e.g. random-32-32-20)")
    g.add_argument("--scen", help="a MAPF .scen file for --map, or a shipped one's name "
                                  "(else seeded random starts/targets)")
    g.add_argument("--robots", type=int, default=None, help="robots taken from --scen (default 8)")
    g.add_argument("--max-map-cells", type=int, default=MAX_MAP_CELLS, metavar="N",
                   help=f"refuse maps of more than N cells (default {MAX_MAP_CELLS}: every MAPF "
                        "benchmark map); a larger map needs memory in proportion")
    g.add_argument("--shield", choices=("alpha", "beta"), default="beta",
                   help="alpha: collision avoidance (Eq. 34); beta: + deadlock avoidance (Eq. 38)")
    g.add_argument("--completeness", choices=("reach", "strict"), default="reach",
                   help="reach: translate on bounded-staleness reach sets (default, docs/semantics.md 3a); "
                        "strict: only with a packet from every robot for the previous tick (the paper's)")
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--max-ticks", type=int, default=None, help="tick budget (default scales with the map)")
    n = p.add_argument_group("packet loss (per directed link)")
    n.add_argument("--drop", type=float, default=0.0, help="Bernoulli drop probability")
    n.add_argument("--ge", metavar="P,R,1-H,1-K", help="Gilbert-Elliott loss with netem's parameters")
    n.add_argument("--delay", type=float, default=0.0, help="one-way delay [s]")
    n.add_argument("--jitter", type=float, default=0.0, help="uniform extra delay [s]")
    n.add_argument("--duplicate", type=float, default=0.0, help="duplication probability")
    n.add_argument("--link", action="append", default=[], metavar="S:R=DROP",
                   help="per-link override, e.g. 2:1=1.0 cuts 2->1 (repeatable)")


def scenario_from_args(args: argparse.Namespace) -> Scenario:
    spec = getattr(args, "spec", None)
    if spec is not None:
        return spec.scenario
    cells = getattr(args, "max_map_cells", MAX_MAP_CELLS)
    if cells < 1:
        raise UserError("--max-map-cells", f"must be at least 1, got {cells}")
    if args.map_file:
        if args.scenario:
            raise UserError("--scenario", "give either --scenario or --map, not both")
        return from_mapf(args.map_file, args.scen, args.robots or 8, args.seed, max_cells=cells)
    if args.scen or args.robots is not None:
        raise UserError("--scen" if args.scen else "--robots", "only valid with --map")
    return load_scenario(args.scenario or DEFAULT_SCENARIO, cells)


def _prob(v: float, name: str) -> float:
    if not 0.0 <= v <= 1.0:
        raise UserError(name, f"must be a probability in [0, 1], got {v}")
    return v


def parse_ge(text: str | None) -> tuple[float, float, float, float] | None:
    if not text:
        return None
    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise UserError("--ge", f"expected four numbers P,R,1-H,1-K, got {text!r}") from None
    if len(vals) != 4:
        raise UserError("--ge", f"expected four numbers P,R,1-H,1-K, got {text!r}")
    for v in vals:
        _prob(v, "--ge")
    return vals  # type: ignore[return-value]


def parse_link(text: str) -> tuple[int, int, float]:
    try:
        link, drop = text.split("=")
        s, r = (int(v) for v in link.split(":"))
        return s, r, _prob(float(drop), "--link")
    except ValueError:
        raise UserError("--link", f"expected S:R=DROP (e.g. 2:1=1.0), got {text!r}") from None


OPTION_OF = {"drop": "--drop", "duplicate": "--duplicate", "delay_s": "--delay", "jitter_s": "--jitter",
             "ge": "--ge"}


def link_spec(**fields) -> LinkSpec:
    """A :class:`LinkSpec` from option values; its own validation, reported as the option's error."""
    try:
        return LinkSpec(**fields)
    except LossSpecError as exc:
        raise UserError(OPTION_OF.get(exc.field, exc.field), exc.message) from None


def spec_from_args(args: argparse.Namespace) -> LinkSpec:
    return link_spec(drop=args.drop, ge=parse_ge(args.ge), delay_s=args.delay, jitter_s=args.jitter,
                     duplicate=args.duplicate)


def network_from_args(args: argparse.Namespace, sc: Scenario, deadline_s: float | None = None) -> LossNetwork:
    spec = getattr(args, "spec", None)
    if spec is not None:
        return spec.network_model(deadline_s)
    base = spec_from_args(args)
    net = LossNetwork(args.seed, base, deadline_s=deadline_s)
    for text in args.link:
        s, r, drop = parse_link(text)
        for rid, name in ((s, "sender"), (r, "receiver")):
            if rid not in sc.roster:
                raise UserError("--link", f"{name} {rid} is not a robot of {sc.name} (robots {list(sc.roster)})")
        net.set_link(s, r, LinkSpec(drop, None, base.delay_s, base.jitter_s, base.duplicate))
    return net


def parse_faults(texts: list[str], option: str, sc: Scenario) -> tuple:
    """``ID@TICK`` values of ``--halt``/``--rejoin`` as :class:`fleet.runtime.sim.Fault` (exit 2 if bad)."""
    from fleet.mission.results import Fault
    out = []
    for text in texts:
        try:
            rid, tick = (int(v) for v in text.split("@"))
        except ValueError:
            raise UserError(option, f"expected ID@TICK (e.g. 2@10), got {text!r}") from None
        if rid not in sc.roster:
            raise UserError(option, f"robot {rid} is not a robot of {sc.name} (robots {list(sc.roster)})")
        if tick < 0:
            raise UserError(option, f"tick must be >= 0, got {tick}")
        out.append(Fault(rid, tick))
    return tuple(out)


def check_faults(halts: tuple, rejoins: tuple, freezes: tuple = (), halt_after: int = 3) -> None:
    """Every rejoin follows a halt of the same robot, and a robot is halted at most once between;
    a robot freezes at most once, and not while it is halted.  A freeze at F is a halt at
    F + ``halt_after`` (the world's H missed commands), or at a ``--halt`` of the robot within
    [F, F + H], its notice; so a frozen robot may rejoin after that."""
    seen: dict[int, int] = {}
    implied = []
    for f in freezes:
        if f.robot in seen:
            raise UserError("--freeze", f"robot {f.robot} freezes twice (ticks {seen[f.robot]} and {f.tick})")
        seen[f.robot] = f.tick
        last_halt = max((h.tick for h in halts if h.robot == f.robot and h.tick < f.tick), default=None)
        if last_halt is not None and not any(r.robot == f.robot and last_halt < r.tick <= f.tick for r in rejoins):
            raise UserError("--freeze", f"robot {f.robot} freezes at tick {f.tick}, but it is halted from "
                                        f"tick {last_halt} on (no --rejoin between)")
        k_h = f.tick + f.after_command + halt_after
        if not any(h.robot == f.robot and f.tick <= h.tick <= k_h for h in halts):
            implied.append(_fault(f.robot, k_h))
    down: dict[int, int] = {}
    events = [(0, h) for h in tuple(halts) + tuple(implied)] + [(1, r) for r in rejoins]
    for kind, f in sorted(events, key=lambda x: (x[1].tick, x[0])):
        if kind == 0:
            if f.robot in down:
                raise UserError("--halt", f"robot {f.robot} is halted twice (ticks {down[f.robot]} and {f.tick})")
            down[f.robot] = f.tick
        elif f.robot not in down or down[f.robot] >= f.tick:
            raise UserError("--rejoin", f"robot {f.robot} rejoins at tick {f.tick} without an earlier --halt "
                                        "(or a --freeze halted by then)")
        else:
            del down[f.robot]


def _fault(robot: int, tick: int):
    from fleet.mission.results import Fault
    return Fault(robot, tick)
