"""``fleet replay``: a recording as a tick-by-tick timeline, or republished onto Zenoh.

The timeline prints, per tick, every robot's sensed state, the controller's and the applied input,
why the shield held it, its events and inbox, then the packets lost on the links and the world's
events.  ``--publish`` puts the recorded raw messages back on Zenoh under ``<prefix>/<key>`` in
recorded order, paced by their ``log_time`` (``--rate 1`` is recorded speed, ``--rate 0`` as fast
as possible), optionally looping and restricted to a tick window and to topics, so a live viewer
(or a recorder) can follow a past run.  Channels are key patterns, so the concrete key of a
``robot/*/...`` message comes from its content (``robot``, ``receiver`` or the packet's sender);
``robot/*/inbox`` copies do not say their receiver and are not republished, and the derived
``foxglove/*`` channels only when ``--topics`` asks for them.
"""
from __future__ import annotations

import fnmatch
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import msgpack

from fleet.wire import keys
from recordings.model import NOT_SENT, Recording, message_tick
from recordings.reader import RawMessage
from robot_agent.abstraction import Input

HEADINGS = "ENWS"  # heading 0..3: east, north, west, south


def _sym(u: int) -> str:
    try:
        return Input(u).symbol
    except ValueError:
        return f"?{u}"


def _cell(c) -> str:
    return f"({c[0]},{c[1]})"


def timeline(rec: Recording) -> Iterator[str]:
    """The lines of the tick-by-tick text timeline."""
    n = len(rec.roster)
    events_by_tick: dict[int, list] = {}
    for e in rec.events:
        events_by_tick.setdefault(e.tick, []).append(e)
    for k in rec.ticks:
        rows = [r for r in rec.deliveries.get(k, []) if r[3] not in NOT_SENT]
        lost = [f"{s}->{r}" + ("(late)" if why == "late" else "") for s, r, copies, why, _ in rows if copies == 0]
        late = [f"{s}->{r}(+{n})" for s, r, copies, why, n in rows if copies and why == "late"]
        head = f"tick {k:4d}"
        if rows:
            head += (f"   packets {len(rows) - len(lost)}/{len(rows)} delivered" + (f", lost {' '.join(lost)}" if lost else "")
                     + (f", late {' '.join(late)}" if late else ""))
        yield head
        for i in rec.roster:
            d = rec.decisions.get(k, {}).get(i)
            if d is None:
                yield f"  MR{i}  (no decision recorded)"
                continue
            state = f"{_cell(d.cell)}{HEADINGS[d.heading % 4]}"
            parts = [f"  MR{i}  {state:<9} D={_sym(d.controller_input):<2} -> {_sym(d.applied):<2}"]
            if d.overridden:
                parts.append("OVERRIDE" + (f" ({d.reason})" if d.reason else ""))
            if d.event:
                parts.append(f"[{d.event}]")
            parts.append(f"inbox {len(d.inbox)}/{n - 1}" + (" DROPOUT" if d.dropout else ""))
            if d.rejected:
                parts.append(f"rejected {d.rejected}")
            parts.append(f"next {_cell(d.next_cell)}")
            if d.blocked:
                parts.append("blocks " + " ".join(_cell(c) for c in d.blocked))
            yield "  ".join(parts)
        for e in events_by_tick.get(k, []):
            yield f"  EVENT {e.kind}: robots {list(e.robots)} cells {[tuple(c) for c in e.cells]} {e.detail}".rstrip()
    if rec.summary is not None:
        s = rec.summary
        yield (f"summary: all_arrived={s.get('all_arrived')} deadlock={s.get('deadlock')} "
               f"collisions={s.get('collisions')} ticks={s.get('ticks')} makespan={s.get('makespan')}")


def concrete_key(m: RawMessage) -> str | None:
    """The relative Zenoh key a recorded message was published on (None if it cannot be known)."""
    if "*" not in m.topic:
        return m.topic
    try:
        d = msgpack.unpackb(m.data, raw=False, strict_map_key=False)
    except Exception:
        return None
    rid = None
    if isinstance(d, dict):
        rid = next((d[f] for f in ("robot", "receiver", "s") if f in d), None)
    if not isinstance(rid, int) or isinstance(rid, bool):
        return None
    return keys.robot_key(m.topic, rid)


@dataclass(frozen=True)
class Selected:
    key: str
    log_time: int
    data: bytes


def select(messages: Iterable[RawMessage], from_tick: int | None, to_tick: int | None,
           topics: list[str] | None) -> list[Selected]:
    """The messages to republish: within ticks [from, to] (tickless ones follow the last tick seen)."""
    out = []
    current: int | None = None
    for m in messages:
        t = message_tick(m.topic, m.data)
        if t is not None:
            current = t
        if current is not None and ((from_tick is not None and current < from_tick)
                                    or (to_tick is not None and current > to_tick)):
            continue
        if current is None and from_tick is not None:
            continue
        if topics and not any(fnmatch.fnmatchcase(m.topic, pat) for pat in topics):
            continue
        if not topics and m.topic.startswith("foxglove/"):
            continue  # derived channels: only on request (a recorder derives them again)
        key = concrete_key(m)
        if key is not None:
            out.append(Selected(key, m.log_time, m.data))
    return out


def publish(session, prefix: str, msgs: list[Selected], rate: float, loop: bool = False,
            wait_s: float = 1.0) -> int:
    """Put ``msgs`` on Zenoh, paced by their log times divided by ``rate``; returns how many."""
    from fleet.wire.zconfig import PUT_LOCKSTEP
    pubs: dict[str, object] = {}

    def pub(key: str):
        p = pubs.get(key)
        if p is None:
            p = pubs[key] = session.declare_publisher(keys.full(prefix, key), **PUT_LOCKSTEP)
        return p

    if not msgs:
        return 0
    first = pub(msgs[0].key)
    deadline = time.monotonic() + wait_s
    while time.monotonic() < deadline and not getattr(first.matching_status, "matching", False):
        time.sleep(0.02)
    sent = 0
    try:
        while True:
            t0, w0 = msgs[0].log_time, time.monotonic()
            for m in msgs:
                if rate > 0:
                    delay = (m.log_time - t0) / 1e9 / rate - (time.monotonic() - w0)
                    if delay > 0:
                        time.sleep(delay)
                pub(m.key).put(m.data)
                sent += 1
            if not loop:
                break
    except KeyboardInterrupt:
        pass
    return sent
