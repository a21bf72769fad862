"""The ``fleet`` supervisor CLI: one argparse tree; each subcommand lives in its own module.

Exit statuses (all subcommands): 0 success, 1 a run ended without every robot arriving,
2 bad input (the message names the field or file), 3 a safety invariant was violated.
"""
from __future__ import annotations

import argparse
import importlib
import sys

from fleet.wire.errors import UserError

# subcommand modules, each with ``register(subparsers)`` setting ``func`` on its parser
COMMAND_MODULES = (
    "fleet.cli.cmd_sim",
    "fleet.cli.cmd_bench",
    "recordings.commands",
    "fleet.cli.cmd_run",
    "fleet.cli.cmd_netem",
    "fleet.cli.cmd_components",
    "fleet.cli.cmd_check",
    "fleet.cli.cmd_spec",
    "fleet.cli.cmd_certs",
    "fleet.cli.cmd_nemesis",
)


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # argparse exits 2 already; keep its message short
        self.print_usage(sys.stderr)
        self.exit(2, f"{self.prog}: error: {message}\n")


def register_modules(sub: argparse._SubParsersAction, names: tuple[str, ...]) -> None:
    """Let each module in ``names`` add its subcommands; a module that is not installed is skipped."""
    for name in names:
        try:
            mod = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name != name:
                raise
            continue
        mod.register(sub)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="fleet", description="AS-Shield robot fleets: simulate, run, record, verify.")
    register_modules(p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser), COMMAND_MODULES)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if not getattr(args, "func", None):
        # no subcommand: the default job is a default fleet run (or the simulation if the
        # runtime is not installed)
        default = "run" if "fleet.cli.cmd_run" in COMMAND_MODULES else "sim"
        args = build_parser().parse_args([default] + (argv or []))
    try:
        return int(args.func(args) or 0)
    except UserError as exc:
        print(f"fleet: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("fleet: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # output piped into head/less that exited early
        import os
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
