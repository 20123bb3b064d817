"""Test-suite configuration: hypothesis profiles, and a tripwire against flying.

``default`` keeps a plain ``pytest`` run bounded and reproducible (derandomised: the same
examples every run, no example database). ``thorough`` tries thousands of cases with fresh
randomness and keeps the failures it finds in ``.hypothesis/`` (ignored by git)::

    HYPOTHESIS_PROFILE=thorough python -m pytest tests/test_fuzz.py
    python -m pytest tests/test_fuzz.py --hypothesis-profile=thorough

Each property's budget is a share of the profile's ``max_examples`` (tests/test_fuzz.py).

The tripwire (``no_flight``, :func:`tripwire`) makes a test of bad input fail fast, rather than
fly for minutes, when the input is not refused before the first flight.

``flown`` flies a shipped controller with its default (deterministic) settings once per
session: the tests that judge the same flight (the stored references, every controller's
tracking, the truth test) share it instead of flying it again.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any
from unittest import mock

import pytest
from hypothesis import HealthCheck, settings

_COMMON = {
    "deadline": None,  # a case may build a simulator or a controller: tenths of a second
    "suppress_health_check": [HealthCheck.too_slow, HealthCheck.data_too_large],
    "print_blob": True,  # a failure prints the blob that replays it (@reproduce_failure)
}
settings.register_profile("default", max_examples=100, derandomize=True, database=None, **_COMMON)
settings.register_profile("thorough", max_examples=2500, derandomize=False, **_COMMON)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))


class Flew(BaseException):
    """Raised by the ``no_flight`` tripwire where a command would start flying.

    A BaseException, so that no handler of the package's (a sweep records a run's error and
    goes on) takes it for a failed run.
    """


@contextmanager
def tripwire() -> Iterator[None]:
    """Within it, the first physics step or the job engine's first Dask cluster raises Flew.

    Every job that runs on Dask (a sweep's runs, the continual study's stream) goes through
    :func:`mpc_pinn.experiments.engine.run_all`, which starts its cluster in ``_on_dask``.
    """

    def flew(*args: Any, **kwargs: Any) -> Any:
        raise Flew

    with (
        mock.patch("mpc_pinn.world.simulator.QuadSim.step", flew),
        mock.patch("mpc_pinn.experiments.engine._on_dask", flew),
    ):
        yield


@pytest.fixture
def no_flight() -> Iterator[None]:
    """A test of input refused before anything flies: flying raises Flew (a failure)."""
    with tripwire():
        yield


@functools.cache
def _flown(scenario: str, controller: str, seed: int, duration_s: float) -> Any:
    import mpc_pinn as mp

    return mp.fly(scenario, controller, seed=seed, duration_s=duration_s)


@pytest.fixture(scope="session")
def flown() -> Callable[[str, str, int, float], Any]:
    """``flown(scenario, controller, seed, duration_s)``: the flight's Log, flown once a session.

    Shipped controllers only, with their defaults: deterministic, so a cached flight is the
    flight. Treat the Log as read-only.
    """
    return _flown
