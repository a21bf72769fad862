"""Per-directed-link packet loss models, shared by ``fleet sim`` and the relay process.

Models follow Linux netem: Bernoulli loss (``loss random P``), the Gilbert-Elliott model with
netem's parameters ``p r 1-h 1-k`` (``loss gemodel``), a fixed delay with uniform jitter (a packet
delayed past the tick deadline is lost to its receiver) and duplication.  Every link draws from
its own seeded stream, exactly four numbers per offered packet whatever the settings, so a run is
reproducible from its seed and the same decisions come out of the in-process simulation and the
relay, even when rates are changed mid-run.
"""
from __future__ import annotations

import math
import random
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import TypeVar

MAX_DELAY_S = 3600.0  # a delay beyond an hour is a typo, and would overflow the late-tick count


class LossSpecError(ValueError):
    """A loss setting out of range; ``field`` is the :class:`LinkSpec` field it names."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field} {message}")
        self.field, self.message = field, message


def _number(v: object) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


@dataclass(frozen=True)
class LinkSpec:
    """Loss settings of one directed link; validated on construction (ValueError names the field)."""

    drop: float = 0.0                       # Bernoulli loss probability
    ge: tuple[float, float, float, float] | None = None  # Gilbert-Elliott (p, r, 1-h, 1-k)
    delay_s: float = 0.0                    # fixed one-way delay
    jitter_s: float = 0.0                   # uniform extra delay in [0, jitter_s]
    duplicate: float = 0.0                  # probability of a second copy

    def __post_init__(self) -> None:
        """The one validation of loss settings (options, ``fleet netem set``, run specs, recordings)."""
        for name in ("drop", "duplicate"):
            v = getattr(self, name)
            if not _number(v) or not 0.0 <= v <= 1.0:
                raise LossSpecError(name, f"must be a probability in [0, 1], got {v!r}")
        for name in ("delay_s", "jitter_s"):
            v = getattr(self, name)
            if not _number(v) or not 0.0 <= v < MAX_DELAY_S:
                raise LossSpecError(name, f"must be a number of seconds in [0, {MAX_DELAY_S:g}), got {v!r}")
        if self.ge is not None:
            if len(self.ge) != 4 or not all(_number(v) and 0.0 <= v <= 1.0 for v in self.ge):
                raise LossSpecError("ge", f"must be four probabilities (p, r, 1-h, 1-k), got {self.ge!r}")

    def describe(self) -> str:
        parts = [f"ge={','.join(map(str, self.ge))}" if self.ge else f"drop={self.drop:g}"]
        if self.delay_s or self.jitter_s:
            parts.append(f"delay={self.delay_s:g}+{self.jitter_s:g}s")
        if self.duplicate:
            parts.append(f"dup={self.duplicate:g}")
        return " ".join(parts)

    def to_dict(self) -> dict:
        return {"drop": self.drop, "ge": list(self.ge) if self.ge else None, "delay_s": self.delay_s,
                "jitter_s": self.jitter_s, "duplicate": self.duplicate}

    @staticmethod
    def from_dict(d: dict) -> "LinkSpec":
        ge = d.get("ge")
        return LinkSpec(float(d.get("drop", 0.0)), tuple(float(v) for v in ge) if ge else None,
                        float(d.get("delay_s", 0.0)), float(d.get("jitter_s", 0.0)),
                        float(d.get("duplicate", 0.0)))


@dataclass(frozen=True)
class Delivery:
    """The fate of one offered packet: ``copies`` delivered (0 = lost), after ``delay_s``.

    ``late`` counts the ticks a packet delayed past the tick deadline misses: 0 when it makes the
    next tick.  A late packet is lost (``copies == 0``, reason ``late``) unless the network keeps
    late packets (``keep_late``, the ``reach`` rule), where it arrives ``late`` ticks after that.
    """

    copies: int
    delay_s: float
    reason: str  # '' delivered, 'loss', 'late'
    late: int = 0


@dataclass
class _Link:
    rng: random.Random
    bad: bool = False


@dataclass
class LossNetwork:
    """All directed links of a fleet: a default spec, per-link overrides, one stream per link."""

    seed: int
    default: LinkSpec = field(default_factory=LinkSpec)
    overrides: dict[tuple[int, int], LinkSpec] = field(default_factory=dict)
    deadline_s: float | None = None
    keep_late: bool = False                 # deliver late packets at a later tick (reach rule)
    _links: dict[tuple[int, int], _Link] = field(default_factory=dict, repr=False)

    def spec(self, sender: int, receiver: int) -> LinkSpec:
        return self.overrides.get((sender, receiver), self.default)

    def set_default(self, spec: LinkSpec) -> None:
        """Change every link without an override (takes effect for the next decision)."""
        self.default = spec

    def set_link(self, sender: int, receiver: int, spec: LinkSpec | None) -> None:
        """Override one directed link; ``None`` removes the override."""
        if spec is None:
            self.overrides.pop((sender, receiver), None)
        else:
            self.overrides[(sender, receiver)] = spec

    def decide(self, sender: int, receiver: int) -> Delivery:
        """Draw the fate of the next packet on ``sender -> receiver``."""
        link = self._links.get((sender, receiver))
        if link is None:
            link = self._links[(sender, receiver)] = _Link(random.Random(f"netem:{self.seed}:{sender}:{receiver}"))
        spec = self.spec(sender, receiver)
        r = link.rng.random
        u_loss, u_state, u_delay, u_dup = r(), r(), r(), r()
        if spec.ge is not None:
            p, r, one_minus_h, one_minus_k = spec.ge
            lost = u_loss < (one_minus_h if link.bad else one_minus_k)
            link.bad = (u_state >= r) if link.bad else (u_state < p)
        else:
            lost = u_loss < spec.drop
        delay = spec.delay_s + spec.jitter_s * u_delay
        if lost:
            return Delivery(0, delay, "loss")
        copies = 2 if u_dup < spec.duplicate else 1
        if self.deadline_s is not None and delay > self.deadline_s:
            late = max(1, math.ceil(delay / self.deadline_s - 1e-12) - 1)
            return Delivery(copies if self.keep_late else 0, delay, "late", late)
        return Delivery(copies, delay, "")

    def describe(self) -> dict:
        return {"default": self.default.to_dict(),
                "links": {f"{s}:{r}": v.to_dict() for (s, r), v in sorted(self.overrides.items())}}


def bernoulli(p: float) -> LinkSpec:
    return replace(LinkSpec(), drop=p)


T = TypeVar("T")
Row = tuple[int, int, int, str, int]  # (sender, receiver, copies, reason, late): one Delivery row


def fan_out(net: LossNetwork, roster: Sequence[int], k: int, sent: Mapping[int, T | None],
            unsent: Callable[[int], str] = lambda i: "withheld") -> tuple[list[Row], dict[int, dict[int, list[T]]]]:
    """Step 5's broadcast of tick ``k`` through the loss model, written once for ``fleet sim`` and
    the relay: one :meth:`LossNetwork.decide` per directed link in roster order (also for a robot
    that sent nothing, so every link's seeded stream stays aligned), the Delivery rows, and the
    surviving copies by arrival tick (``k + 1``, or later for a late packet the network keeps) and
    receiver.  ``sent[i]`` is robot i's payload, ``None`` when it sent none (``unsent(i)`` says why).
    """
    rows: list[Row] = []
    arrivals: dict[int, dict[int, list[T]]] = {}
    for i in roster:
        p = sent.get(i)
        for j in roster:
            if j == i:
                continue
            d = net.decide(i, j)
            if p is None:
                rows.append((i, j, 0, unsent(i), 0))
                continue
            if d.copies:
                arrivals.setdefault(k + 1 + d.late, {}).setdefault(j, []).extend([p] * d.copies)
            rows.append((i, j, d.copies, d.reason, d.late))
    return rows, arrivals


def merge_arrivals(pending: dict[int, dict[int, list[T]]], arrivals: dict[int, dict[int, list[T]]]) -> None:
    """Add one tick's surviving copies to the queue of copies still to arrive (arrival order kept)."""
    for t, by in arrivals.items():
        for j, ps in by.items():
            pending.setdefault(t, {}).setdefault(j, []).extend(ps)
