"""The live view's per-tick scene, written into recordings next to the other Foxglove channels.

What: :class:`RecordedScene` feeds every raw message a recording writer writes to a
:class:`recordings.live.scene.LiveScene` and returns the frames of :data:`RECORDED` to write with
it: ``foxglove/scene``, one ``SceneUpdate`` per tick (robots, cells, announced next cells, blocked
cells, trajectories, the first robot's view of the reach sets, dropped links, events, the HUD).
``foxglove/map`` and ``foxglove/tf`` are not repeated: :class:`recordings.foxglove.FoxgloveDeriver`
writes them already, the same messages.

Why: a recording opened in Foxglove with the shipped layout (``recordings/foxglove-layout.json``)
then shows the 3D view of ``fleet run --foxglove``, with nothing to configure.  ``fleet/stats`` and
``foxglove/log`` stay out (``fleet replay --foxglove`` derives both again from the raw channels):
the stats have the project's own schema, and every recorded channel outside ``foxglove/*`` is a raw
msgpack one; the log would be a channel that most files (no event, no setting change) never hold.

Pure: the frames are a function of the messages and their log times, so same-seed simulations
still give byte-identical files.
"""
from __future__ import annotations

from typing import Any

from recordings.live.scene import TOPIC_SCENE, TOPICS, LiveScene

RECORDED = (TOPIC_SCENE,)


class RecordedScene:
    """Raw messages in (``derive``), ``(topic, schema name, JSON bytes, log time)`` out."""

    def __init__(self, core: LiveScene) -> None:
        self.core = core
        self.core.watched = frozenset(RECORDED)
        self.last_ns = 0

    @staticmethod
    def from_meta(meta: dict[str, Any]) -> "RecordedScene | None":
        """For the run the ``run`` metadata describes; None when it has no map to draw on."""
        try:
            return RecordedScene(LiveScene.from_meta(meta))
        except ValueError:
            return None

    def derive(self, topic: str, payload: bytes, log_time: int) -> list[tuple[str, str, bytes, int]]:
        """The recorded frames that raw message ``topic``/``payload`` completes."""
        self.last_ns = max(self.last_ns, log_time)
        return self._out(self.core.handle(topic, payload, log_time))

    def finish(self) -> list[tuple[str, str, bytes, int]]:
        """At the end of the file: the ticks still pending (a run that ended without a summary)."""
        return self._out(self.core.finish(self.last_ns))

    @staticmethod
    def _out(frames) -> list[tuple[str, str, bytes, int]]:
        return [(f.topic, TOPICS[f.topic], f.data, f.log_time) for f in frames if f.topic in RECORDED]
