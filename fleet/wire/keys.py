"""Every Zenoh key expression of a fleet, under one per-run prefix (the only place they are named).

Relative keys double as the MCAP channel topics: a recording has one channel per key pattern
(e.g. ``robot/*/packet``), whether it was written by ``fleet sim`` or recorded off Zenoh.
"""
from __future__ import annotations

# --- robots ---------------------------------------------------------------------------------
PACKET = "robot/*/packet"        # robot -> relay: the step-5 broadcast (robot_agent.packet codec)
WITHHELD = "robot/*/withheld"    # robot -> relay: no packet this tick (its motion did not happen)
DELIVERED = "robot/*/delivered"  # relay -> robot: the packets delivered to it (protocol.Inbox)
COMMAND = "robot/*/cmd"          # robot -> world: the input to execute this tick
DECISION = "robot/*/decision"    # robot -> recorder: what the controller and shield decided
DIGEST = "robot/*/digest"        # robot -> world: joint-state digest for cycle detection (alpha)

# --- world ----------------------------------------------------------------------------------
TICK = "world/tick"              # world -> all: the clock (and halted/rejoined robots)
POSES = "world/poses"            # world -> all: sensed poses at the start of a tick
EVENT = "world/event"            # world -> all: invariant violations and contacts
STATUS = "world/status"          # world -> supervisor: per-tick progress (protocol.Status)

# --- relay and loss settings ----------------------------------------------------------------
DELIVERY = "relay/delivery"      # relay -> recorder: per tick, the fate of every packet
NETEM_SET = "netem/set"          # CLI -> relay: change loss settings
NETEM_STATE = "netem/state"      # relay -> all: loss settings in force (on every change)

# --- the run --------------------------------------------------------------------------------
CONTROL = "fleet/control"        # supervisor -> all: stop
SUMMARY = "fleet/summary"        # supervisor/sim -> recorder: the run's summary
ALIVE = "alive/*"                # liveliness tokens: alive/<component>
RECORDER = "recorder"            # the recorder's component name: liveliness token alive/recorder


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
