"""The vocabulary between a node's sans-IO core and its Zenoh driver (docs/runtime.md).

A core's ``handle(event, now)`` takes a :class:`Received` message (or a core-specific event) and returns :class:`Out` messages for the driver to put, and keeps
:class:`LogLine` records for the driver to log; :class:`Wake` tells it that time passed (its
``next_deadline()`` came), :class:`Shutdown` that the driver is ending (a stop or a signal).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

INFO, WARNING, ERROR = 20, 30, 40  # the numeric levels of the logging module


class Out(NamedTuple):
    """One message to put: a key relative to the run's prefix and its encoded payload."""

    key: str
    payload: bytes


class LogLine(NamedTuple):
    """One line for the driver's log (``level`` as in :mod:`logging`)."""

    level: int
    text: str


@dataclass(frozen=True)
class Received:
    """A message's bytes as they came off one of the core's subscriptions (``source``, an enum of
    the core's), with its relative key where the core needs it (``robot/3/packet``)."""

    source: Any
    payload: bytes
    key: str = ""


@dataclass(frozen=True)
class Wake:
    """Time passed: the driver's wait for the core's ``next_deadline()`` ended."""


@dataclass(frozen=True)
class Shutdown:
    """The driver is ending (a stop message or a signal): the core settles its last accounts."""
