"""Foxglove parameters of a running fleet: the loss model, pause, the tick length, the view.

What: :func:`parameter_values` lists the parameters a Foxglove *Parameters* panel shows, from the
relay's settings in force (``NetemState.settings``) and the run's controls; :func:`netem_changes`
turns one edited loss parameter into the :class:`fleet.wire.protocol.NetemSet` messages that
``fleet netem set`` would send for it.  The driver sends them the same way (a query on
``netem/set``: the relay stages, acknowledges, installs the change at the next tick boundary and
publishes ``NetemState``), so a change made in Foxglove is recorded exactly like one typed in a
terminal.

Why pure: the mapping (names, types, the ``S:R=DROP`` link syntax of ``--link``) is tested without
a server; a bad value raises :class:`TuningError` naming the parameter, and the driver reports it to
the client and keeps the old value.  :func:`tick_period` checks a new realtime tick period the same
way before the driver sends it to the world as a :class:`fleet.wire.protocol.TickPeriod`.
"""
from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

from fleet.wire import protocol

DROP, GE, DELAY, JITTER, DUPLICATE, LINKS = ("netem/drop", "netem/ge", "netem/delay_s", "netem/jitter_s",
                                             "netem/duplicate", "netem/links")
PAUSED, TICK_S, ROBOT = "run/paused", "run/tick_s", "view/robot"
FIELD_OF = {DROP: "drop", DELAY: "delay_s", JITTER: "jitter_s", DUPLICATE: "duplicate"}
NETEM = (*FIELD_OF, GE, LINKS)


class TuningError(ValueError):
    """A parameter value that cannot be applied; the message names the parameter."""


def _number(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise TuningError(f"{name}: expected a number, got {value!r}")
    return float(value)


def format_ge(ge: Any) -> str:
    return ",".join(f"{float(v):g}" for v in ge) if ge else ""


def format_links(links: dict[str, dict]) -> str:
    """The per-link overrides in ``--link`` syntax: ``2:1=1,3:1=0.5`` (their drop probability)."""
    return ",".join(f"{link}={float(spec.get('drop', 0.0)):g}" for link, spec in sorted(links.items()))


def parse_links(text: str) -> dict[str, float]:
    """``"2:1=1.0, 3:1=0.5"`` -> ``{"2:1": 1.0, "3:1": 0.5}`` (TuningError on a malformed item)."""
    out: dict[str, float] = {}
    for item in (t.strip() for t in text.split(",")):
        if not item:
            continue
        try:
            link, drop = item.split("=")
            s, r = (int(v) for v in link.split(":"))
            out[f"{s}:{r}"] = float(drop)
        except ValueError:
            raise TuningError(f"{LINKS}: expected S:R=DROP items (e.g. 2:1=1.0), got {item!r}") from None
    return out


def parameter_values(settings: dict, paused: bool, tick_s: float, selected: int | None) -> dict[str, Any]:
    """Every parameter's current value (the relay's settings in force and the run's controls)."""
    d = settings.get("default", {}) if isinstance(settings, dict) else {}
    links = settings.get("links", {}) if isinstance(settings, dict) else {}
    return {DROP: float(d.get("drop", 0.0)), GE: format_ge(d.get("ge")), DELAY: float(d.get("delay_s", 0.0)),
            JITTER: float(d.get("jitter_s", 0.0)), DUPLICATE: float(d.get("duplicate", 0.0)),
            LINKS: format_links(links), PAUSED: bool(paused), TICK_S: float(tick_s),
            ROBOT: -1 if selected is None else int(selected)}


def _ge(value: Any) -> list[float] | None:
    if not isinstance(value, str):
        raise TuningError(f"{GE}: expected \"P,R,1-H,1-K\" or \"\" (off), got {value!r}")
    if not value.strip():
        return None
    try:
        vals = [float(v) for v in value.split(",")]
    except ValueError:
        vals = []
    if len(vals) != 4:
        raise TuningError(f"{GE}: expected four numbers P,R,1-H,1-K, got {value!r}")
    return vals


def tick_period(value: Any, realtime: bool) -> float:
    """``run/tick_s`` as the period to request (seconds); TuningError when it cannot be set: a
    lock-step run has no wall-clock period, and the value must be a finite number within
    :data:`fleet.wire.protocol.TICK_S_MIN` .. :data:`~fleet.wire.protocol.TICK_S_MAX`."""
    if not realtime:
        raise TuningError(f"{TICK_S}: only a --realtime run has a tick period (this one is lock-step)")
    s = _number(TICK_S, value)
    lo, hi = protocol.TICK_S_MIN, protocol.TICK_S_MAX
    if not math.isfinite(s) or not lo <= s <= hi:
        raise TuningError(f"{TICK_S}: expected seconds within {lo:g}..{hi:g}, got {value!r}")
    return s


def netem_changes(name: str, value: Any, settings: dict, roster: Iterable[int]) -> list[protocol.NetemSet]:
    """The ``NetemSet`` messages that set loss parameter ``name`` to ``value`` (none if unchanged).

    The relay validates the values themselves (a probability above 1, a negative delay) and
    rejects the change with a message that the driver passes on.
    """
    if name in FIELD_OF:
        return [protocol.NetemSet("", {FIELD_OF[name]: _number(name, value)})]
    if name == GE:
        return [protocol.NetemSet("", {"ge": _ge(value)})]
    if name != LINKS:
        raise TuningError(f"{name}: not a loss parameter (known: {', '.join(NETEM)})")
    if not isinstance(value, str):
        raise TuningError(f"{LINKS}: expected S:R=DROP items as text, got {value!r}")
    want, ids = parse_links(value), set(roster)
    for link in want:
        s, r = (int(v) for v in link.split(":"))
        if s not in ids or r not in ids or s == r:
            raise TuningError(f"{LINKS}: {link} is not a link between two robots of the fleet ({sorted(ids)})")
    have = settings.get("links", {}) if isinstance(settings, dict) else {}
    out = [protocol.NetemSet(link, {}, clear=True) for link in sorted(have) if link not in want]
    out += [protocol.NetemSet(link, {"drop": drop}) for link, drop in sorted(want.items())
            if link not in have or float(have[link].get("drop", 0.0)) != drop]
    return out
