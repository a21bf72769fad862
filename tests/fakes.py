"""In-memory stand-ins for the runtime's I/O, so node decisions are tested without processes."""
from __future__ import annotations

from fleet.wire import protocol


class FakeBus:
    """The :class:`fleet.wire.bus.Bus` surface the nodes use, in memory: puts are decoded and kept."""

    def __init__(self) -> None:
        self.puts: list[tuple[str, object]] = []

    def publisher(self, key: str) -> None:
        pass

    def subscribe(self, key: str, callback) -> None:
        pass

    def queryable(self, key: str, callback) -> None:
        pass

    def watch_alive(self, callback) -> None:
        pass

    def announce(self) -> None:
        pass

    def put(self, key: str, payload: bytes) -> None:
        self.puts.append((key, protocol.decode(payload)))

    def of(self, cls: type, key: str | None = None) -> list:
        """The kept messages of one type (on one key)."""
        return [m for k, m in self.puts if isinstance(m, cls) and (key is None or k == key)]
