"""``fleet bench ...``: rerunnable benchmarks; each lives in its own module with ``register``."""
from __future__ import annotations

import argparse

BENCH_MODULES = (
    "fleet.bench.states",
    "fleet.bench.runtime",
    "fleet.bench.synthesis",
    "fleet.bench.fleet",
    "fleet.bench.check",
)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="benchmarks: states, synthesis, fleet, runtime, check")
    from fleet.cli.main import register_modules
    register_modules(p.add_subparsers(dest="bench", metavar="BENCH", parser_class=type(p)), BENCH_MODULES)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])
