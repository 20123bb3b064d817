"""A runtime check of the network the MPC predicts with: the nominal model as the safe fallback.

The learner's gate decides which network goes live, and its monitor falls back to the frozen
starting network when the live one predicts worse on fresh data; both judge the learner's own
copies. The guard judges what the controller actually flies with, after every step, against
the nominal model on the same measured step, so that weights broken in flight (a corrupted
copy, a filter that diverged, a bad network handed over) never steer the vehicle for long:

* at once, on a non-finite prediction or linearisation, or a predicted velocity change that
  departs from the nominal model's by more than :attr:`GuardConfig.jump_mps` in one step
  (beyond anything drag or wind does in a control period);
* when, over the last :attr:`GuardConfig.window` steps (a tenth of a second: weights broken by
  noise have flipped the vehicle within a third of one), the network's mean one-step velocity
  error exceeds :attr:`GuardConfig.ratio` times the nominal model's plus
  :attr:`GuardConfig.floor_mps` (loose on purpose: the two errors share the estimation noise,
  and a network that only fails to help is the gate's business, not a fault).

On a trip the controller predicts with the nominal model until the learner hands it a new
network, which the guard then judges afresh. Importable without torch (the settings use it).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from mpc_pinn.errors import ConfigError


@dataclass(frozen=True)
class GuardConfig:
    """Settings of the runtime check (:class:`ModelGuard`).

    Attributes:
        enabled: Check at all.
        window: Steps over which the mean errors are compared (a sliding window).
        ratio: The network trips when its mean error over a window exceeds ``ratio`` times the
            nominal model's plus ``floor_mps``.
        floor_mps: See ``ratio``, m/s; keeps estimation noise from tripping it where the
            nominal model's error is itself near zero.
        jump_mps: The network trips at once when its predicted velocity after one step departs
            from the nominal model's by more than this, m/s.
    """

    enabled: bool = True
    window: int = 5
    ratio: float = 3.0
    floor_mps: float = 0.02
    jump_mps: float = 1.0

    def __post_init__(self) -> None:
        if not isinstance(self.enabled, bool):
            raise ConfigError(f"GuardConfig.enabled must be true or false, got {self.enabled!r}")
        if isinstance(self.window, bool) or not isinstance(self.window, int) or self.window < 1:
            raise ConfigError(f"GuardConfig.window must be >= 1, got {self.window!r}")
        if not (math.isfinite(self.ratio) and self.ratio >= 1):
            raise ConfigError(f"GuardConfig.ratio must be finite and >= 1, got {self.ratio!r}")
        for name in ("floor_mps", "jump_mps"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(f"GuardConfig.{name} must be finite and > 0, got {value!r}")


class ModelGuard:
    """Judges a network's one-step predictions against the nominal model's (see the module).

    Args:
        config: Settings.
    """

    def __init__(self, config: GuardConfig) -> None:
        self.config = config
        #: Why it tripped last ("" while the network is trusted).
        self.tripped = ""
        self.trips: dict[str, int] = {}
        self.first_trip_s: float | None = None
        self.nominal_steps = 0
        # (network's, nominal model's) one-step velocity errors over the last window, m/s.
        self._errors: deque[tuple[float, float]] = deque(maxlen=config.window)

    def trusted(self) -> bool:
        """Whether the controller may predict with the network."""
        return not self.tripped

    def trust_again(self) -> None:
        """A new network: judge it from scratch."""
        self.tripped = ""
        self._errors.clear()

    def check(self, live: np.ndarray, nominal: np.ndarray, v_next: np.ndarray) -> str:
        """One measured step: why the network should no longer be trusted, or "".

        Args:
            live: The network's predicted velocity after the step, m/s, (3,).
            nominal: The nominal model's, m/s, (3,).
            v_next: The measured velocity after the step, m/s, (3,).
        """
        c = self.config
        if not np.all(np.isfinite(live)):
            return "non-finite prediction"
        if np.abs(live - nominal).max() > c.jump_mps:
            return f"prediction departs from the nominal by over {c.jump_mps:g} m/s"
        if not np.all(np.isfinite(v_next)):
            return ""  # nothing to judge the step by
        self._errors.append(
            (float(np.linalg.norm(live - v_next)), float(np.linalg.norm(nominal - v_next)))
        )
        if len(self._errors) < c.window:
            return ""
        live_mean, nominal_mean = np.mean(self._errors, axis=0)
        if live_mean > c.ratio * nominal_mean + c.floor_mps:
            return (
                f"predicts worse than the nominal model ({1e3 * live_mean:.0f} against "
                f"{1e3 * nominal_mean:.0f} mm/s over the last {c.window} steps)"
            )
        return ""

    def trip(self, t: float, reason: str) -> bool:
        """Stop trusting the network, for ``reason``, at time ``t`` (s); False if already."""
        if self.tripped:
            return False
        self.tripped = reason
        key = reason.split(" (")[0]
        self.trips[key] = self.trips.get(key, 0) + 1
        if self.first_trip_s is None:
            self.first_trip_s = t
        return True

    def summary(self) -> dict[str, Any]:
        """Trips (by reason), the time of the first, steps flown on the nominal model."""
        return {
            "model_fallbacks": sum(self.trips.values()),
            "model_fallback_reasons": dict(self.trips),
            "model_fallback_first_s": self.first_trip_s,
            "model_fallback_steps": self.nominal_steps,
        }
