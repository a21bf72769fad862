"""``python -m fleet.runtime.lifeline MODULE ARGS...``: run ``python -m MODULE ARGS...`` tied to its parent.

What: asks the kernel to send SIGTERM to this process when the supervisor dies
(``PR_SET_PDEATHSIG``, kept across the module's start because nothing is exec'd), then runs the
module as ``__main__``.  Why: the supervisor starts components from a threaded process, where
``preexec_fn`` is unsafe; doing it here covers every component, including those (like the
recorder) that do not call :func:`fleet.wire.bus.die_with_parent` themselves.
"""
from __future__ import annotations

import runpy
import sys

from fleet.wire.bus import die_with_parent


def main() -> None:
    if len(sys.argv) < 2:
        sys.exit("usage: python -m fleet.runtime.lifeline MODULE [ARGS...]")
    die_with_parent()
    module = sys.argv[1]
    sys.argv = [module, *sys.argv[2:]]
    runpy.run_module(module, run_name="__main__", alter_sys=True)


if __name__ == "__main__":
    main()
