"""Every Zenoh key expression of a fleet, under one per-run prefix (the only place they are named).

Relative keys double as the MCAP channel topics: a recording has one channel per key pattern
(e.g. ``robot/*/packet``), whether it was written by ``fleet sim`` or recorded off Zenoh.
"""
from __future__ import annotations

import re

# --- robots ---------------------------------------------------------------------------------
PACKET = "robot/*/packet"        # robot -> relay: the step-5 broadcast (robot_agent.packet codec)
WITHHELD = "robot/*/withheld"    # robot -> relay: no packet this tick (its motion did not happen)
DELIVERED = "robot/*/delivered"  # relay -> robot: the packets delivered to it (protocol.Inbox)
COMMAND = "robot/*/cmd"          # robot -> world: the input to execute this tick
DECISION = "robot/*/decision"    # robot -> recorder: what the controller and shield decided
DIGEST = "robot/*/digest"        # robot -> world: joint-state digest for cycle detection (alpha)
REJOIN = "robot/*/rejoin"        # robot -> world: a restarted controller asks to rejoin (3b)
ROBOT_REJECTED = "robot/*/rejected"  # robot -> world: its authentication tally (protocol.Rejected)

# --- world ----------------------------------------------------------------------------------
TICK = "world/tick"              # world -> all: the clock (and halted/rejoined robots)
POSES = "world/poses"            # world -> all: sensed poses at the start of a tick
EVENT = "world/event"            # world -> all: invariant violations and contacts
STATUS = "world/status"          # world -> supervisor: per-tick progress (protocol.Status)
MISSED = "world/missed"          # world -> relay: robots whose packets a tick does not wait for
TICK_PERIOD = "world/tick_s"     # world -> all: the realtime tick period in force from a tick

# --- relay and loss settings ----------------------------------------------------------------
DELIVERY = "relay/delivery"      # relay -> recorder: per tick, the fate of every packet
NETEM_SET = "netem/set"          # CLI -> relay: change loss settings
NETEM_STATE = "netem/state"      # relay -> all: loss settings in force (on every change)
RELAY_REJECTED = "relay/rejected"  # relay -> world: its authentication tally (protocol.Rejected)
RECORDER_REJECTED = "recorder/rejected"  # the recorder's own tally, written into its file only
RECORDER_FLUSHED = "recorder/flushed"    # recorder -> world: the last tick on disk (protocol.Flushed)

# --- the run --------------------------------------------------------------------------------
CONTROL = "fleet/control"        # supervisor -> all: stop
SUMMARY = "fleet/summary"        # supervisor/sim -> recorder: the run's summary
TICK_PERIOD_SET = "fleet/tick_s"  # live view/supervisor/CLI -> world: set the realtime tick period
ALIVE = "alive/*"                # liveliness tokens: alive/<component>
RECORDER = "recorder"            # the recorder's component name: liveliness token alive/recorder


ROBOT_ID_RE = re.compile(r"0|[1-9][0-9]{0,8}")  # see canonical_id


def robot_key(pattern: str, robot: int) -> str:
    """``robot/*/packet`` -> ``robot/3/packet``."""
    return pattern.replace("*", str(robot), 1)


def full(prefix: str, key: str) -> str:
    """The absolute key expression ``<prefix>/<key>``."""
    return f"{prefix.rstrip('/')}/{key}"


def topic_of(prefix: str, key: str) -> str:
    """The MCAP topic (key pattern) a concrete absolute key belongs to."""
    base = prefix.rstrip("/")
    rel = key[len(base) + 1:] if base and key.startswith(base + "/") else key
    parts = rel.split("/")
    if len(parts) == 3 and parts[0] == "robot":
        return f"robot/*/{parts[2]}"
    if parts[0] == "alive":
        return ALIVE
    return rel


def alive(component: str) -> str:
    """The liveliness token of one component."""
    return f"alive/{component}"


# --- who may put what: the router's access control (fleet.runtime.credentials) is derived here --
# A key is put by the component its first segment names: ``robot/<id>/*`` by that robot only,
# ``world/*`` by the world, ``relay/*`` by the relay, ``recorder/*`` by the recorder; a new key
# needs no line here.  The exceptions and the other keys:
OWNER = {"robot": "robot", "world": "world", "relay": "relay", RECORDER: RECORDER}
EXTRA_PUTS: dict[str, tuple[str, ...]] = {
    "world": (SUMMARY, CONTROL),
    "relay": (DELIVERED, NETEM_STATE),
    "supervisor": (CONTROL, NETEM_SET, TICK_PERIOD_SET),
    "cli": (NETEM_SET, TICK_PERIOD_SET),  # fleet netem set|show against a locked-down run
    "foxglove": (CONTROL, NETEM_SET, TICK_PERIOD_SET),  # the live view (recordings.live): pause, its
                                                        # loss parameters, the realtime tick period
}
NOT_BY_ROBOTS = (DELIVERED,)        # under robot/*/ but the relay's
QUERIES: dict[str, tuple[str, ...]] = {"supervisor": (NETEM_SET, NETEM_STATE), "cli": (NETEM_SET, NETEM_STATE),
                                       "foxglove": (NETEM_SET, NETEM_STATE)}
QUERYABLES: dict[str, tuple[str, ...]] = {"relay": (NETEM_SET, NETEM_STATE)}


def all_keys() -> tuple[str, ...]:
    """Every relative key (pattern) this module names, liveliness tokens excepted."""
    return tuple(v for k, v in globals().items() if k.isupper() and isinstance(v, str) and "/" in v
                 and not v.startswith("alive/"))


def owned_by(owner: str) -> tuple[str, ...]:
    """The keys whose first segment is ``owner`` (``robot``: the ``robot/*/`` patterns)."""
    return tuple(k for k in all_keys() if OWNER.get(k.split("/", 1)[0]) == owner)


def robot_puts() -> tuple[str, ...]:
    """The ``robot/*/`` patterns a robot puts on (with its own id)."""
    return tuple(k for k in owned_by("robot") if k not in NOT_BY_ROBOTS)


def canonical_id(text: str) -> int | None:
    """``"3"`` -> 3; None unless ``text`` is a robot id as this fleet writes it: ASCII digits, no
    leading zero, at most 9 digits (``str.isdigit`` alone accepts ``"²"`` and 5000-digit strings,
    on which ``int()`` raises: an attacker-chosen key must never reach such a call)."""
    return int(text) if ROBOT_ID_RE.fullmatch(text) else None


def robot_of_key(key: str) -> int | None:
    """The robot a relative key names (``robot/3/cmd`` -> 3); None when it names none, or not
    canonically (see :func:`canonical_id`)."""
    parts = key.split("/")
    return canonical_id(parts[1]) if len(parts) == 3 and parts[0] == "robot" else None


def robot_id_of(component: str) -> int | None:
    """``robot-3`` -> 3; None for a component that is not a robot."""
    name, _, num = component.partition("-")
    return canonical_id(num) if name == "robot" else None


def puts_of(component: str) -> tuple[str, ...]:
    """The relative keys ``component`` may put on: a robot only on its own ``robot/<id>/*``."""
    rid = robot_id_of(component)
    if rid is not None:
        return tuple(robot_key(k, rid) for k in robot_puts())
    own = owned_by(component) if component != "robot" else ()
    return tuple(dict.fromkeys((*own, *EXTRA_PUTS.get(component, ()))))


# The same tables as data (fleet.wire.auth checks senders against them; a key constant must be
# named above this line to be in them, which tests/fleet/runtime/test_lockdown.py checks).
ROBOT_PUTS: tuple[str, ...] = robot_puts()
PUTS: dict[str, tuple[str, ...]] = {c: puts_of(c) for c in ("world", "relay", "supervisor", "cli", RECORDER,
                                                             "foxglove")}


def every_put() -> tuple[str, ...]:
    """Every key some component may put on (patterns; what a trusted peer router may forward)."""
    return tuple(dict.fromkeys((*robot_puts(), *(k for c in (*OWNER, *EXTRA_PUTS) if c != "robot"
                                                   for k in puts_of(c)))))
