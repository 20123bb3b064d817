"""Checks shared by the disturbance models: their parameters and the times they are asked at.

Parameters are checked once, when a model is built, and refused with
:class:`~mpc_pinn.errors.ConfigError`. Query times are checked at every call by a
:class:`QueryClock` and refused with :class:`~mpc_pinn.errors.InputError` (a ``ValueError``):
a model's state advances with time, so between resets it may only be asked forward.
"""

from __future__ import annotations

import math

import numpy as np

from mpc_pinn.errors import ConfigError, InputError, MpcPinnError

__all__ = ["TIME_TOL_S", "QueryClock", "check_scalar", "check_vector3"]

#: Slack for float rounding in query times, s: a time this much earlier than the last still counts.
TIME_TOL_S = 1e-12


def check_scalar(
    owner: str,
    name: str,
    value: object,
    *,
    minimum: float | None = None,
    strict: bool = False,
    unit: str = "",
) -> float:
    """Convert a parameter to a finite float, optionally bounded below.

    Args:
        owner: Who asks, for the message (a class name).
        name: The parameter's name.
        value: The value given.
        minimum: Lower bound, in the parameter's unit; None for none.
        strict: The bound itself is refused (``value > minimum``).
        unit: The unit for the message, e.g. ``" (m/s)"``.

    Returns:
        The value as a float.

    Raises:
        ConfigError: If ``value`` is not a finite number or is below the bound.
    """
    rule = ""
    if minimum is not None:
        rule = f" and {'>' if strict else '>='} {minimum:g}"
    try:
        x = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        x = math.nan
    ok = math.isfinite(x)
    if ok and minimum is not None:
        ok = x > minimum if strict else x >= minimum
    if not ok:
        raise ConfigError(f"{owner}: {name} must be finite{rule}{unit}, got {value!r}")
    return x


def check_vector3(
    owner: str,
    name: str,
    value: object,
    *,
    nonnegative: bool = False,
    positive: bool = False,
    unit: str = "",
) -> np.ndarray:
    """Convert a parameter to exactly three finite floats, optionally signed.

    Args:
        owner: Who asks, for the message (a class name).
        name: The parameter's name.
        value: The value given.
        nonnegative: Every element must be >= 0.
        positive: Every element must be > 0 (wins over ``nonnegative``).
        unit: The unit for the message, e.g. ``" (m/s)"``.

    Returns:
        A read-only float array of shape (3,), a copy of ``value``.

    Raises:
        ConfigError: If ``value`` is not three finite numbers of the required sign.
    """
    rule = " > 0" if positive else " >= 0" if nonnegative else ""
    try:
        v = np.array(value, dtype=float)  # a copy: the read-only flag must not reach the caller
    except (TypeError, ValueError):
        v = np.full(0, np.nan)
    ok = v.shape == (3,) and bool(np.all(np.isfinite(v)))
    if ok and positive:
        ok = bool(np.all(v > 0.0))
    elif ok and nonnegative:
        ok = bool(np.all(v >= 0.0))
    if not ok:
        raise ConfigError(
            f"{owner}: {name} must be exactly 3 finite values{rule}{unit}, got {value!r}"
        )
    v.setflags(write=False)
    return v


class QueryClock:
    """The times one stateful model is asked at, checked from reset to reset.

    Every model that keeps state between queries holds one clock, resets it in its own
    ``reset`` and passes each query time through :meth:`check`. A time must be finite and not
    earlier than the previous one by more than :data:`TIME_TOL_S`; ``from_zero`` also refuses
    times before t = 0, where a model whose state starts at reset has no sample; ``needs_reset``
    refuses any query before the first reset, when such a model has no generator yet.

    Args:
        owner: The method asked, ``"Class.method"``; every message starts with it.
        from_zero: Refuse t < 0 s.
        needs_reset: Refuse queries until :meth:`reset` is first called.
    """

    def __init__(self, owner: str, *, from_zero: bool = False, needs_reset: bool = False) -> None:
        self._owner = owner
        self._from_zero = from_zero
        self._ready = not needs_reset
        self._last: float | None = None

    def reset(self) -> None:
        """Start a new episode: the next query may be at any time (>= 0 with ``from_zero``)."""
        self._ready = True
        self._last = None

    def check(self, t: object) -> float:
        """Check a query time and remember it as the latest.

        Args:
            t: The query time, s since reset.

        Returns:
            ``t`` as a float.

        Raises:
            MpcPinnError: If ``needs_reset`` and the clock has not been reset yet.
            InputError: If ``t`` is not finite, is earlier than the previous query, or (with
                ``from_zero``) is negative.
        """
        owner = self._owner
        if not self._ready:
            method = owner.rpartition(".")[2]
            raise MpcPinnError(f"{owner}: call reset(rng) before {method}(t)")
        try:
            x = float(t)  # type: ignore[arg-type]
        except (TypeError, ValueError):
            x = math.nan
        if not math.isfinite(x):
            raise InputError(f"{owner}: t must be a finite time in s, got {t!r}")
        previous = self._last
        if previous is not None and x < previous - TIME_TOL_S:
            raise InputError(
                f"{owner}: t went backwards: t={x!r} s is earlier than the previous t="
                f"{previous!r} s (times must be non-decreasing after reset)"
            )
        if self._from_zero and x < -TIME_TOL_S:
            raise InputError(f"{owner}: t must be >= 0 s (time since reset), got {x!r}")
        self._last = x
        return x
