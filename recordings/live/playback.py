"""``fleet replay FILE --foxglove [HOST:PORT]``: a recording served to Foxglove, with a timeline.

What: :func:`recording_frames` re-derives the live view's frames (:class:`recordings.live.scene.
LiveScene`, the same channels as ``fleet run --foxglove``) from the recording's raw messages, at
their recorded log times; :class:`Timeline` is the sans-IO player over them (play, pause, speed,
seek; which frames are due at a given recording time); :func:`serve` runs the SDK's server with
``playback_time_range`` set, so Foxglove shows a seekable timeline, and paces the timeline by the
monotonic clock.  It serves until Ctrl-C or SIGTERM.  The ``view/robot`` parameter works as in the
live view: the frames are re-derived with that robot's view of the reach sets (once per robot,
kept), swapped in at the same place of the timeline, and the current scene is redrawn at once.

Why re-derive instead of serving the recorded ``foxglove/*`` channels: a recording of any age (or a
``fleet sim`` one) then gets the full live scene, reach sets and dropped links included.
"""
from __future__ import annotations

import bisect
import sys
import threading
import time
from dataclasses import dataclass

from recordings.live import tuning
from recordings.live.scene import TOPIC_SCENE, TOPIC_STATS, Frame, LiveScene
from recordings.live.ws import Channels, start, url
from recordings.model import Recording

POLL_S = 0.05


def recording_frames(rec: Recording, selected: int | None = None) -> list[Frame]:
    """Every live frame of a recording, in log-time order (the map first); the reach sets drawn
    are those ``selected`` holds (default: the first robot's; ValueError: not a robot of the run)."""
    core = LiveScene.from_meta(rec.meta)
    if selected is not None:
        core.select(selected)
    out: list[Frame] = []
    last = 0
    for m in rec.contents.messages:
        if m.topic.startswith("foxglove/"):
            continue
        out += core.handle(m.topic, m.data, m.log_time)
        last = max(last, m.log_time)
    out += core.finish(last)
    out.sort(key=lambda f: f.log_time)  # stable: a tick's frames keep their order
    return out


@dataclass
class State:
    """Where the player is: ``status`` is ``playing``, ``paused`` or ``ended``."""

    status: str
    current: int
    speed: float
    did_seek: bool = False


class Timeline:
    """Play, pause, speed and seek over frames sorted by log time; no clock, no I/O."""

    def __init__(self, frames: list[Frame]) -> None:
        if not frames:
            raise ValueError("nothing to play: the recording has no messages")
        self.frames = frames
        self.times = [f.log_time for f in frames]
        self.start, self.end = self.times[0], self.times[-1]
        self.cursor = 0
        self.state = State("paused", self.start, 1.0)

    def control(self, play: bool, speed: float, seek: int | None) -> tuple[State, list[Frame]]:
        """A client's request; returns the new state and what to log at once (after a seek: the map
        and the last scene at or before the new time, so the view is complete immediately)."""
        now: list[Frame] = []
        did_seek = seek is not None
        if did_seek:
            t = min(max(int(seek), self.start), self.end)
            self.cursor = bisect.bisect_right(self.times, t)
            self.state.current = t
            now = self._context(self.cursor)
        self.state.speed = speed if speed > 0 else self.state.speed
        at_end = self.cursor >= len(self.frames)
        self.state.status = "ended" if at_end else ("playing" if play else "paused")
        self.state.did_seek = did_seek
        return self.state, now

    def replace(self, frames: list[Frame]) -> list[Frame]:
        """The same recording's frames drawn another way (another robot's view): the player stays
        where it is; returns what to log at once (the map and the current scene)."""
        if [f.log_time for f in frames] != self.times:
            raise ValueError("the frames are not those of this timeline")
        self.frames = frames
        return self._context(self.cursor)

    def _context(self, cursor: int) -> list[Frame]:
        before = self.frames[:cursor]
        out = [f for f in before[:1]]  # the map is the first frame
        for topic in (TOPIC_SCENE, TOPIC_STATS):
            last = next((f for f in reversed(before) if f.topic == topic), None)
            if last is not None:
                out.append(last)
        return out

    def advance(self, to: int) -> list[Frame]:
        """The frames due up to recording time ``to`` (playing only); ends at the last frame."""
        if self.state.status != "playing":
            return []
        to = min(to, self.end)
        stop = bisect.bisect_right(self.times, to)
        due = self.frames[self.cursor:stop]
        self.cursor = max(self.cursor, stop)
        self.state.current = to
        if self.cursor >= len(self.frames):
            self.state.status = "ended"
        return due


class _Listener:
    """The SDK's callbacks: playback control and the ``view/robot`` parameter, handed to the player."""

    def __init__(self, player: "_Player") -> None:
        self.player = player

    def on_unsubscribe(self, client, channel) -> None:
        """Nothing to release: every client gets the same frames."""

    def on_parameters_subscribe(self, param_names: list[str]) -> None:
        """A client watches parameters: the SDK sends it every later parameter update."""

    def on_parameters_unsubscribe(self, param_names: list[str]) -> None:
        """No client watches these any more (nothing to release)."""

    def on_get_parameters(self, client, param_names: list[str], request_id: str | None = None) -> list:
        return self.player.parameters()

    def on_set_parameters(self, client, parameters: list, request_id: str | None = None) -> list:
        for p in parameters:
            try:
                self.player.select(p.name, p.get_value())
            except tuning.TuningError as exc:
                self.player.tell(str(exc))
        return self.player.parameters()

    def on_subscribe(self, client, channel) -> None:
        if channel.topic == self.player.timeline.frames[0].topic:  # the map: drawn for a late client
            self.player.channels.log(self.player.timeline.frames[:1])

    def on_playback_control_request(self, req):
        from foxglove.websocket import PlaybackCommand
        return self.player.control(req.playback_command == PlaybackCommand.Play, req.playback_speed,
                                   req.seek_time, req.request_id)


class _Player:
    """The driver: the timeline paced by the monotonic clock, frames out to the SDK's channels."""

    def __init__(self, timeline: Timeline, channels: Channels, rec: Recording | None = None) -> None:
        self.timeline, self.channels, self.rec = timeline, channels, rec
        self.lock = threading.Lock()
        self.wake = threading.Event()
        self.base = (time.monotonic(), timeline.start)  # (monotonic, recording time) when last set
        self.roster = tuple(rec.roster) if rec is not None else ()
        self.selected = self.roster[0] if self.roster else None
        self.drawn: dict[int, list[Frame]] = {} if self.selected is None else {self.selected: timeline.frames}
        self.server = None

    def parameters(self) -> list:
        import foxglove
        return [foxglove.Parameter(tuning.ROBOT, value=-1 if self.selected is None else self.selected)]

    def select(self, name: str, value) -> None:
        """``view/robot``: whose reach sets are drawn (TuningError naming the parameter otherwise)."""
        if name != tuning.ROBOT:
            raise tuning.TuningError(f"{name}: not a parameter of a replay (only {tuning.ROBOT})")
        robot = int(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else None
        if robot not in self.roster:
            raise tuning.TuningError(f"{name}: robot {value!r} is not in the fleet {list(self.roster)}")
        frames = self.drawn.get(robot)
        if frames is None:  # derived outside the lock: playback goes on meanwhile
            frames = self.drawn[robot] = recording_frames(self.rec, robot)
        with self.lock:
            self.selected = robot
            self.channels.log(self.timeline.replace(frames))
        if self.server is not None:
            self.server.publish_parameter_values(self.parameters())

    def tell(self, text: str) -> None:
        from foxglove import StatusLevel
        if self.server is not None:
            self.server.publish_status(text, StatusLevel.Error)

    def control(self, play: bool, speed: float, seek: int | None, request_id: str):
        with self.lock:
            state, now = self.timeline.control(play, speed, seek)
            self.base = (time.monotonic(), state.current)
            self.channels.log(now)
        self.wake.set()
        return _sdk_state(state, request_id)

    def step(self, server) -> None:
        with self.lock:
            t = self.timeline
            was = t.state.status
            mono, rec_t = self.base
            due = t.advance(rec_t + int((time.monotonic() - mono) * t.state.speed * 1e9))
            self.channels.log(due)
            ended = was == "playing" and t.state.status == "ended"
            current, state = t.state.current, t.state
        if due or ended:
            server.broadcast_time(current)
        if ended:
            server.broadcast_playback_state(_sdk_state(state, None))


def _sdk_state(state: State, request_id: str | None):
    from foxglove.websocket import PlaybackState, PlaybackStatus
    status = {"playing": PlaybackStatus.Playing, "paused": PlaybackStatus.Paused,
              "ended": PlaybackStatus.Ended}[state.status]
    return PlaybackState(status, state.current, state.speed, state.did_seek, request_id)


def serve(rec: Recording, host: str, port: int, stop: threading.Event) -> int:
    """Serve ``rec`` until ``stop`` is set (the caller's signal handler sets it)."""
    from foxglove.websocket import Capability
    timeline = Timeline(recording_frames(rec))
    channels = Channels()
    player = _Player(timeline, channels, rec)
    server = player.server = start(channels, host, port, f"as-shield-fleet {rec.path.name}", _Listener(player),
                                   [Capability.PlaybackControl, Capability.Parameters],
                                   playback_time_range=(timeline.start, timeline.end))
    try:
        print(f"replay: serving {rec.path} ({len(rec.ticks)} ticks) on {url(host, server.port)}; "
              f"Ctrl-C to stop", flush=True)
        while not stop.is_set():
            player.step(server)
            player.wake.wait(POLL_S)
            player.wake.clear()
    finally:
        server.stop()
    print("replay: stopped", file=sys.stderr, flush=True)
    return 0
