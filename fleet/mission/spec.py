"""One run specification: what the supervisor hands every child of ``fleet run``.

A :class:`RunSpec` holds the whole run (the resolved scenario, shield, completeness rule, loss
network, seed, tick budget, clock, and the Zenoh endpoints and key prefix), serialised as one
JSON document with a schema version.  ``fleet run`` writes it once (a 0600 file in the run's log
directory) and starts each component with ``--spec FILE`` plus only what is its own (a robot's
``--id``, the world's ``--world``): no option is re-typed for each child, so a new option needs
no forwarding line, and every process is sure to load the same scenario.

The scenario travels resolved (map rows, origin, robots), not as the name or path it was loaded
from, so a child on another machine needs no file but the spec.
"""
from __future__ import annotations

import argparse
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fleet.mission.scenario import RobotSpec, Scenario, validate
from fleet.wire.auth import NO_AUTH, Keyring
from fleet.wire.errors import UserError
from netem.loss import LinkSpec, LossNetwork
from robot_agent.grid import GridMap

SPEC_VERSION = 1
MAX_SPEC_BYTES = 16 << 20  # a spec is a few kB; 16 MiB covers the largest map the loader accepts


@dataclass(frozen=True)
class RunSpec:
    """Everything a component needs to take part in one run (see the module docstring)."""

    scenario: Scenario
    shield: str
    completeness: str
    seed: int
    network: dict = field(default_factory=lambda: LossNetwork(0).describe())  # LossNetwork.describe()
    max_ticks: int | None = None
    realtime: bool = False
    tick_s: float = 1.0
    connect: tuple[str, ...] = ()
    prefix: str = ""
    zenoh_config: str | None = None
    keyring: Keyring = NO_AUTH  # this component's run id and keys (fleet.wire.auth); one file each

    def to_json(self) -> str:
        sc = self.scenario
        doc = {"v": SPEC_VERSION, "shield": self.shield, "completeness": self.completeness, "seed": self.seed,
               "network": self.network, "max_ticks": self.max_ticks, "realtime": self.realtime,
               "tick_s": self.tick_s, "connect": list(self.connect), "prefix": self.prefix,
               "zenoh_config": self.zenoh_config, "scenario": scenario_data(sc),
               "auth": self.keyring.to_data()}
        return json.dumps(doc, indent=1, sort_keys=True)

    def options(self) -> dict[str, Any]:
        """The argparse attributes this spec stands for (scenario and loss options cleared)."""
        return {"shield": self.shield, "completeness": self.completeness, "seed": self.seed,
                "max_ticks": self.max_ticks, "realtime": self.realtime, "tick_s": self.tick_s,
                "connect": list(self.connect) or None, "prefix": self.prefix or None,
                "zenoh_config": self.zenoh_config, "scenario": None, "map_file": None, "scen": None,
                "robots": None, "keyring": self.keyring}

    def network_model(self, deadline_s: float | None = None) -> LossNetwork:
        """The run's :class:`LossNetwork` (seeded streams as ``fleet sim`` and the relay use)."""
        net = LossNetwork(self.seed, LinkSpec.from_dict(self.network["default"]), deadline_s=deadline_s)
        for link, d in self.network.get("links", {}).items():
            s, r = (int(v) for v in link.split(":"))
            net.set_link(s, r, LinkSpec.from_dict(d))
        return net


def scenario_data(sc: Scenario) -> dict:
    """A scenario as plain JSON data, resolved: map rows, grid size, origin, robots."""
    g = sc.grid
    return {"name": sc.name, "description": sc.description, "source": sc.source, "r_d": sc.r_d, "e": sc.e,
            "grid": {"rows": g.rows(), "g": g.g, "origin": list(g.origin)},
            "robots": [{"id": r.robot_id, "start": list(r.start), "heading": r.heading,
                        "target": list(r.target), "target_heading": r.target_heading} for r in sc.robots]}


def scenario_from_data(d: dict, origin: str) -> Scenario:
    """Inverse of :func:`scenario_data`; UserError naming the field on bad data."""
    try:
        gd = d["grid"]
        grid = GridMap.from_rows(list(gd["rows"]), float(gd["g"]), _cell(gd["origin"]))
        robots = tuple(RobotSpec(int(r["id"]), _cell(r["start"]), int(r["heading"]), _cell(r["target"]),
                                 None if r["target_heading"] is None else int(r["target_heading"]))
                       for r in d["robots"])
        sc = Scenario(str(d["name"]), grid, robots, float(d["r_d"]), float(d["e"]), str(d["description"]),
                      str(d["source"]))
    except (KeyError, TypeError, ValueError) as exc:
        raise UserError(origin, f"bad scenario in the run spec: {exc!r}") from None
    validate(sc, origin)
    return sc


def _cell(v: Any) -> tuple[int, int]:
    x, y = v
    return (int(x), int(y))


def parse_spec(text: str, origin: str) -> RunSpec:
    """A :class:`RunSpec` from its JSON text; UserError naming ``origin`` and the field."""
    try:
        d = json.loads(text)
    except ValueError as exc:
        raise UserError(origin, f"not a run spec (JSON): {exc}") from None
    if not isinstance(d, dict) or d.get("v") != SPEC_VERSION:
        raise UserError(origin, f"run spec version {d.get('v') if isinstance(d, dict) else None!r}, "
                                f"expected {SPEC_VERSION}")
    try:
        spec = RunSpec(scenario_from_data(d["scenario"], origin), str(d["shield"]), str(d["completeness"]),
                       int(d["seed"]), dict(d["network"]),
                       None if d["max_ticks"] is None else int(d["max_ticks"]), bool(d["realtime"]),
                       float(d["tick_s"]), tuple(str(c) for c in d["connect"]), str(d["prefix"]),
                       None if d["zenoh_config"] is None else str(d["zenoh_config"]),
                       Keyring.from_data(d.get("auth", {"scheme": "none"})))
        spec.network_model()  # the loss settings validate
    except KeyError as exc:
        raise UserError(origin, f"run spec field {exc.args[0]!r} missing") from None
    except (TypeError, ValueError) as exc:
        raise UserError(origin, f"bad run spec: {exc}") from None
    if spec.shield not in ("alpha", "beta") or spec.completeness not in ("reach", "strict"):
        raise UserError(origin, f"bad shield {spec.shield!r} or completeness {spec.completeness!r}")
    if not (math.isfinite(spec.tick_s) and spec.tick_s > 0):
        raise UserError(origin, f"tick_s must be a positive number, got {spec.tick_s}")
    return spec


def load_spec(path: str) -> RunSpec:
    """Read ``--spec FILE``; UserError (exit 2) on a missing, oversized, binary or bad file."""
    p = Path(path)
    try:
        if p.stat().st_size > MAX_SPEC_BYTES:
            raise UserError(path, f"run spec larger than {MAX_SPEC_BYTES} bytes")
        text = p.read_bytes().decode("utf-8")
    except OSError as exc:
        raise UserError(path, f"cannot read the run spec: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise UserError(path, "the run spec is not UTF-8 text") from None
    _check_json(text, path)
    try:
        return parse_spec(text, path)
    except (AttributeError, TypeError, ValueError, KeyError, IndexError, OverflowError) as exc:
        raise UserError(path, f"bad run spec: {exc!r}") from None  # a field of the wrong shape


def _finite_float(text: str) -> float:
    v = float(text)
    if not math.isfinite(v):
        raise ValueError(f"number {text} is not finite")
    return v


def _no_constant(name: str) -> float:
    raise ValueError(f"{name} is not a finite number")


def _check_json(text: str, path: str) -> None:
    """The run spec is JSON with finite numbers only (no NaN, Infinity or 1e999), not too deep."""
    try:
        json.loads(text, parse_float=_finite_float, parse_constant=_no_constant)
    except RecursionError:
        raise UserError(path, "not a run spec (JSON): nested too deeply") from None
    except ValueError as exc:
        raise UserError(path, f"not a run spec (JSON): {exc}") from None


def write_spec(spec: RunSpec, path: Path) -> Path:
    """Write ``spec`` to ``path``, readable by its owner only (it names the run's endpoints)."""
    path.touch(mode=0o600, exist_ok=True)
    path.chmod(0o600)
    path.write_text(spec.to_json())
    return path


class SpecAction(argparse.Action):
    """``--spec FILE``: load the run spec and set every option it stands for on the namespace."""

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        try:
            spec = load_spec(str(values))
        except UserError as exc:  # raised inside parse_args, before main() can catch it
            parser.exit(2, f"{parser.prog}: error: {exc}\n")
        namespace.spec = spec
        for k, v in spec.options().items():
            setattr(namespace, k, v)
