"""Live loss settings of a relay: a default link spec and per-link overrides, changed by NetemSet.

What: :class:`NetemSettings` applies a :class:`fleet.wire.protocol.NetemSet` (a partial spec for the
default or for one directed link ``"S:R"``, or a clear) and installs the result into a
:class:`netem.loss.LossNetwork` at a tick boundary.  Why separate: the relay receives changes on
Zenoh threads at any time, but the network may only change between ticks, so changes are staged
here and installed by the relay's main loop; the staged view is also what ``fleet netem set``
gets back as its acknowledgement.
"""
from __future__ import annotations

import threading
from collections.abc import Iterable

from fleet.wire import protocol
from netem.loss import LinkSpec, LossNetwork

SPEC_FIELDS = ("drop", "ge", "delay_s", "jitter_s", "duplicate")


class SettingsError(ValueError):
    """A NetemSet that cannot be applied; the message names the field."""


def parse_link(text: str, roster: Iterable[int]) -> tuple[int, int]:
    try:
        s, r = (int(v) for v in text.split(":"))
    except ValueError:
        raise SettingsError(f"link: expected S:R (e.g. 2:1), got {text!r}") from None
    ids = set(roster)
    for rid, name in ((s, "sender"), (r, "receiver")):
        if rid not in ids:
            raise SettingsError(f"link: {name} {rid} is not a robot of the fleet (robots {sorted(ids)})")
    if s == r:
        raise SettingsError(f"link: {text} links a robot to itself")
    return s, r


def merged(base: LinkSpec, spec: dict) -> LinkSpec:
    """``base`` with the fields of ``spec`` replaced; a new ``drop`` alone switches GE off."""
    unknown = set(spec) - set(SPEC_FIELDS)
    if unknown:
        raise SettingsError(f"{sorted(unknown)[0]}: unknown loss setting (known: {', '.join(SPEC_FIELDS)})")
    d = base.to_dict()
    d.update(spec)
    if "drop" in spec and "ge" not in spec:
        d["ge"] = None
    try:
        return LinkSpec.from_dict(d)
    except (TypeError, ValueError) as exc:
        raise SettingsError(str(exc)) from None


class NetemSettings:
    """The staged settings (thread-safe); :meth:`install` copies them into the network."""

    def __init__(self, net: LossNetwork, roster: Iterable[int]) -> None:
        self.roster = tuple(roster)
        self._lock = threading.Lock()
        self._default = net.default
        self._links = dict(net.overrides)
        self._version = 0
        self._installed = -1

    def apply(self, msg: protocol.NetemSet) -> dict:
        """Stage a change; returns the staged settings (``LossNetwork.describe`` form)."""
        with self._lock:
            if msg.link:
                link = parse_link(msg.link, self.roster)
                if msg.clear:
                    self._links.pop(link, None)
                else:
                    self._links[link] = merged(self._links.get(link, self._default), msg.spec)
            elif msg.clear:
                self._default, self._links = LinkSpec(), {}
            else:
                self._default = merged(self._default, msg.spec)
            self._version += 1
            return self._describe()

    def _describe(self) -> dict:
        return {"default": self._default.to_dict(),
                "links": {f"{s}:{r}": v.to_dict() for (s, r), v in sorted(self._links.items())}}

    def install(self, net: LossNetwork) -> bool:
        """Copy the staged settings into ``net``; True when something changed since last time."""
        with self._lock:
            if self._version == self._installed:
                return False
            net.set_default(self._default)
            net.overrides = dict(self._links)
            self._installed = self._version
            return True


def deterministic(settings: dict) -> bool:
    """The ``fleet sim`` rule: every link drops with probability 0 or 1, no GE, dup or jitter."""
    specs = [settings.get("default", {}), *settings.get("links", {}).values()]
    return all(s.get("drop", 0.0) in (0.0, 1.0) and not s.get("ge") and not s.get("duplicate")
               and not s.get("jitter_s") for s in specs)


def describe_spec(spec: dict) -> str:
    return LinkSpec.from_dict(spec).describe()

