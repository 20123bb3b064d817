"""Project exceptions: every user-facing error names the bad value."""

from __future__ import annotations

import math
import numbers
from typing import Any


class MpcPinnError(Exception):
    """Base class of every error this package raises on purpose."""


class ConfigError(MpcPinnError, ValueError):
    """A parameter, scenario file or setting is invalid (raised at construction)."""


class InputError(MpcPinnError, ValueError):
    """A runtime input (state, thrust command) has the wrong shape or is not finite."""


def check_real(name: str, value: Any, lo: float, hi: float, *, upper_open: bool = False) -> float:
    """``value`` as a float in [lo, hi] (or [lo, hi)), else a ConfigError naming it."""
    ok = isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)
    if ok:
        value = float(value)
        ok = lo <= value < hi if upper_open else lo <= value <= hi
    if not ok:
        bracket = ")" if upper_open else "]"
        raise ConfigError(f"{name} must be a real number in [{lo}, {hi}{bracket}, got {value!r}")
    return value
