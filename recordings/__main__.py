"""``python -m recordings record|info|replay|verify|resim|recover``: the recording tools alone.

The same subcommands as ``fleet``'s (see :mod:`recordings.commands`); the supervisor starts the
recorder as ``python -m recordings record --connect EP --prefix P --out FILE.mcap [scenario options]``.
"""
from __future__ import annotations

import argparse
import sys

from fleet.wire.errors import UserError
from recordings import commands


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m recordings",
                                description="The recording tools: record, info, replay, verify, resim, recover.")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)
    commands.register(sub)
    args = p.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except UserError as exc:
        print(f"recordings: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("recordings: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
