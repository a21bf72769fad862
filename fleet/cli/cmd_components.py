"""``fleet router|world|relay|robot``: start one fleet component alone (e.g. on another machine).

Each subcommand takes exactly the options of its module's ``python -m`` form
(:mod:`fleet.runtime.router`, :mod:`world_sim.process`, :mod:`netem.relay`, :mod:`robot_agent.process`);
the world, relay and robots share the scenario options, ``--completeness`` included, and must be
given the same values.
"""
from __future__ import annotations

import argparse
import importlib

COMPONENTS = (
    ("router", "fleet.runtime.router", "a Zenoh router for fleets (e.g. --listen tcp/0.0.0.0:7448)"),
    ("world", "world_sim.process", "the world process: clock, physics and safety monitor"),
    ("relay", "netem.relay", "the drop-injecting relay between the robots"),
    ("robot", "robot_agent.process", "one robot process (--id I)"),
)


def register(sub: argparse._SubParsersAction) -> None:
    for name, module, help_text in COMPONENTS:
        p = sub.add_parser(name, help=help_text)
        p.set_defaults(func=_runner(module))
        importlib.import_module(module).add_args(p)


def _runner(module: str):
    def run(args: argparse.Namespace) -> int:
        return importlib.import_module(module).run(args)
    return run
