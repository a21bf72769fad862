"""The Foxglove WebSocket side shared by the live view and the playback of a recording.

What: :func:`parse_address` reads ``--foxglove HOST:PORT``; :class:`Channels` opens one SDK channel
per topic of :data:`recordings.live.scene.TOPICS` (JSON, with the SDK-derived schemas) in a
context of its own and logs :class:`recordings.live.scene.Frame` s to them; :func:`start` starts the
SDK's server (subprotocol ``foxglove.sdk.v1``) and turns a port in use into a user error.

Why the SDK's server: it speaks Foxglove's current protocol, and ``Channel.log`` never blocks: each
client has a bounded queue (``message_backlog_size``) from which the oldest data message is dropped
when that client does not keep up, so a slow or stalled client costs frames, never ticks.
"""
from __future__ import annotations

from typing import Any

from fleet.wire.errors import UserError
from recordings.live.scene import TOPICS, Frame, schema_of

DEFAULT_ADDRESS = "127.0.0.1:8765"
BACKLOG = 256  # messages queued per client before the oldest is dropped


def parse_address(text: str, option: str = "--foxglove") -> tuple[str, int]:
    """``HOST:PORT`` -> (host, port); UserError naming ``option`` when malformed."""
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise UserError(option, f"expected HOST:PORT (e.g. {DEFAULT_ADDRESS}), got {text!r}")
    return host.strip("[]"), int(port)


def url(host: str, port: int) -> str:
    return f"ws://{host}:{port}"


class Channels:
    """One JSON channel per live topic, in a context of its own (nothing else logs into it)."""

    def __init__(self) -> None:
        import foxglove
        self.context = foxglove.Context()
        self.by_topic = {t: foxglove.Channel(t, schema=schema_of(t), message_encoding="json", context=self.context)
                         for t in TOPICS}

    def watched(self) -> frozenset[str]:
        """The topics some client is subscribed to (the SDK's ``has_sinks``)."""
        return frozenset(t for t, ch in self.by_topic.items() if ch.has_sinks())

    def log(self, frames: list[Frame]) -> None:
        for f in frames:
            self.by_topic[f.topic].log(f.data, log_time=f.log_time)


def start(channels: Channels, host: str, port: int, name: str, listener: Any, capabilities: list,
          playback_time_range: tuple[int, int] | None = None):
    """The SDK's WebSocket server on ``host:port`` (UserError naming --foxglove if it cannot listen)."""
    import foxglove
    try:
        return foxglove.start_server(name=name, host=host, port=port, capabilities=capabilities,
                                     server_listener=listener, supported_encodings=["json"],
                                     context=channels.context, playback_time_range=playback_time_range,
                                     message_backlog_size=BACKLOG)
    except Exception as exc:  # the SDK raises RuntimeError for a port in use or a bad host
        raise UserError("--foxglove", f"cannot serve on {host}:{port}: {exc}") from None
