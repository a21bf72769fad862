"""Running a command's ``main()`` in the test process, as a user's shell would run it."""
from __future__ import annotations

from collections.abc import Callable, Sequence

import pytest


def run_cli(main: Callable[[Sequence[str]], int], argv: list[str],
            capsys: pytest.CaptureFixture) -> tuple[int, str]:
    """``main(argv)``: (exit status, stderr); argparse's own errors exit, and count the same."""
    try:
        code = main(argv)
    except SystemExit as exc:
        code = exc.code
    return code, capsys.readouterr().err
