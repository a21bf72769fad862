"""Shared fixtures and Hypothesis profiles (CI uses a derandomised, bounded profile)."""
from __future__ import annotations

import os

import pytest
from hypothesis import HealthCheck, settings

settings.register_profile("ci", derandomize=True, deadline=None, max_examples=60,
                          suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("dev", deadline=None, max_examples=40,
                          suppress_health_check=[HealthCheck.too_slow])
settings.load_profile("ci" if os.environ.get("CI") else os.environ.get("HYPOTHESIS_PROFILE", "dev"))


@pytest.fixture(autouse=True)
def _close_leaked_taps():
    """After each test, close any :class:`tap.Tap` it left open (a test that failed before its
    ``close()``): a Zenoh session left open keeps the whole pytest process alive at exit."""
    yield
    from tap import OPEN_TAPS
    for t in list(OPEN_TAPS):
        t.close()
