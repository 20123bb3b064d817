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


def check_event(owner: str, kind: str, expected: str, at_s: Any) -> None:
    """An ``[[events]]`` table's common fields: its ``kind`` is ``expected``, ``at_s`` a time.

    Raises:
        ConfigError: Naming ``owner`` (the event's class) and the bad field.
    """
    if kind != expected:
        raise ConfigError(f"{owner}.kind must be {expected!r}, got {kind!r}")
    if not (isinstance(at_s, numbers.Real) and math.isfinite(at_s) and at_s >= 0):
        raise ConfigError(f"{owner}.at_s must be finite and >= 0 s, got {at_s!r}")


class Interrupted(KeyboardInterrupt):
    """Ctrl-C (SIGINT) or SIGTERM during long work, with what was finished before it.

    A ``KeyboardInterrupt``, so code that does not look for it stops as it would on Ctrl-C;
    code that does finds the partial result (a run's :class:`~mpc_pinn.experiments.log.Log`
    up to the interruption, say) in :attr:`partial` and can save it.

    Args:
        signal_name: ``"SIGINT"`` or ``"SIGTERM"``.
        partial: What was finished, or None.
    """

    def __init__(self, signal_name: str = "SIGINT", partial: Any = None) -> None:
        super().__init__(signal_name)
        self.signal_name = signal_name
        self.partial = partial

    @classmethod
    def carrying(cls, err: KeyboardInterrupt, partial: Any) -> Interrupted:
        """An Interrupted for the interruption ``err`` (a plain Ctrl-C, or one of these),
        carrying ``partial``.
        """  # noqa: D205
        return cls(getattr(err, "signal_name", "SIGINT"), partial)

    @property
    def exit_status(self) -> int:
        """The shell's status for the signal: 128 + its number (130 for SIGINT, 143 SIGTERM)."""
        return 143 if self.signal_name == "SIGTERM" else 130
