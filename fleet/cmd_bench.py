"""``fleet bench ...``: rerunnable benchmarks; each lives in its own module with ``register``."""
from __future__ import annotations

import argparse
import importlib

BENCH_MODULES = (
    "fleet.bench_states",
    "fleet.bench_runtime",
    "fleet.bench_synthesis",
    "fleet.bench_fleet",
)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="benchmarks: states, synthesis, fleet, runtime")
    bsub = p.add_subparsers(dest="bench", metavar="BENCH", parser_class=type(p))
    for name in BENCH_MODULES:
        try:
            mod = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name != name:
                raise
            continue
        mod.register(bsub)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])
