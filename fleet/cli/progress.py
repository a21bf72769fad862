"""A dependency-free progress bar on stderr: ticks, robots arrived, packets dropped, overrides."""
from __future__ import annotations

import sys
import time
from typing import TextIO


class Progress:
    """Redraws one status line; silent unless the stream is a terminal or ``force`` is set."""

    def __init__(self, total: int, robots: int, stream: TextIO | None = None, force: bool = False,
                 width: int = 30) -> None:
        self.total, self.robots, self.width = max(1, total), robots, width
        self.stream = stream or sys.stderr
        self.enabled = force or self.stream.isatty()
        self._last = ""
        self._drawn_at = 0.0
        self._pending: tuple[int, int, int, int] | None = None

    def update(self, tick: int, arrived: int, dropped: int, overrides: int) -> None:
        if not self.enabled:
            return
        self._pending = (tick, arrived, dropped, overrides)
        now = time.monotonic()
        if now - self._drawn_at < 0.1 and tick < self.total:
            return  # redraw at most ten times a second; close() draws the last state
        self._drawn_at = now
        self._pending = None
        n = min(self.width, self.width * tick // self.total)
        line = (f"\r[{'#' * n}{'.' * (self.width - n)}] tick {tick}/{self.total}  "
                f"arrived {arrived}/{self.robots}  dropped {dropped}  overrides {overrides}")
        if line != self._last:
            self.stream.write(line)
            self.stream.flush()
            self._last = line

    def close(self) -> None:
        if self._pending is not None:
            self._drawn_at = 0.0
            self.update(*self._pending)
        if self.enabled and self._last:
            self.stream.write("\n")
            self.stream.flush()
