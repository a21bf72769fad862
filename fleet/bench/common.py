"""Helpers shared by the ``fleet bench`` benchmarks: benchmark maps, peak memory, the machine line.

The MAPF benchmark maps ship with the package, in ``fleet/mission/mapf/`` (:data:`DEFAULT_MAPS_DIR`, see its
README.md for their origin); ``--maps-dir`` points the benchmarks at another directory of them.
"""
from __future__ import annotations

import os
import platform
import resource
from pathlib import Path

from fleet.mission.scenario import MAPS_DIR
from fleet.wire.errors import UserError

DEFAULT_MAPS_DIR = MAPS_DIR  # fleet/mission/mapf/, package data (pyproject.toml)


def maps_dir(path: str | None = None) -> Path:
    """The benchmark maps directory; UserError naming ``--maps-dir`` when it does not exist."""
    d = Path(path) if path else DEFAULT_MAPS_DIR
    if not d.is_dir():
        raise UserError("--maps-dir", f"{d} is not a directory of MAPF benchmark maps "
                        f"(default: the maps shipped in the package, {DEFAULT_MAPS_DIR})")
    return d


def map_file(name: str, path: str | None = None) -> Path:
    """``<maps dir>/<name>.map``; UserError naming the file when it is missing."""
    f = maps_dir(path) / f"{name}.map"
    if not f.is_file():
        raise UserError(str(f), "benchmark map not found")
    return f


def rss_mb() -> float:
    """Current resident set size of this process [MB] (Linux /proc, else the peak)."""
    try:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2 ** 20
    except OSError:  # pragma: no cover - not Linux
        return peak_rss_mb()


def vm_size_bytes() -> int:
    """Current virtual address space of this process [bytes] (0 when unknown)."""
    try:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[0]) * os.sysconf("SC_PAGE_SIZE")
    except OSError:  # pragma: no cover - not Linux
        return 0


def peak_rss_mb() -> float:
    """Peak resident set size of this process [MB]: ``VmHWM`` (since :func:`reset_peak`), else ru_maxrss."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:  # pragma: no cover - not Linux
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # pragma: no cover


def reset_peak() -> bool:
    """Reset the peak resident set size to the current one (Linux ``clear_refs``); False if unsupported."""
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
        return True
    except OSError:  # pragma: no cover - not Linux or not permitted
        return False


def machine() -> str:
    cpu = platform.processor() or "unknown CPU"
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return f"{os.cpu_count()} CPUs (nproc), {cpu}, Python {platform.python_version()}, {platform.system()}"
