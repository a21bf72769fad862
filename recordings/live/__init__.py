"""Watching and tuning a fleet in Foxglove: a live WebSocket view of a running fleet, and a recording
served with a timeline.

- :mod:`recordings.live.schemas`: the JSON schemas of every Foxglove channel, generated from the
  ``foxglove-sdk`` package's own message descriptors (the live server and the recordings use them);
- :mod:`recordings.live.scene`: the sans-IO core that turns bus messages into Foxglove frames;
- :mod:`recordings.live.tuning`: Foxglove parameters <-> ``NetemSet`` changes, pause, tick length;
- :mod:`recordings.live.server`: the component (``python -m recordings.live``, started by
  ``fleet run --foxglove``), the Zenoh and WebSocket driver of the core;
- :mod:`recordings.live.playback`: ``fleet replay FILE --foxglove``, a recording with a timeline.
"""
