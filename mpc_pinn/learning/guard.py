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
network, which the guard then judges afresh.

Learning that hurts (:class:`LearningGuard`, learning controllers only). A network that predicts
one step well can still close a worse loop: a head that chases noise, or features that drift,
move the model's thrust and attitude response a little at every step, and the MPC answers
with a thrust oscillation that builds over seconds while every one-step error stays small. Two
signs, both against what the controller had before it learned:

* **The loop.** High-passed (step-to-step differenced) commanded thrusts, per motor, and
  estimated body rates, per axis, at the control rate: a quiet flight changes them by a few mN
  and a few tenths of rad/s per step (noise, corners), a loop going unstable by more and more.
  The RMS change over the last :attr:`GuardConfig.loop_window_s` is compared with the RMS over
  the :attr:`GuardConfig.loop_reference_s` before it: growth by :attr:`GuardConfig.loop_growth`
  (an amplitude ratio) above an absolute floor (:attr:`GuardConfig.thrust_floor_n`,
  :attr:`GuardConfig.rate_floor_radps`, set above what the realistic scenarios' flights reach
  with corners and noise: ``docs/robustness.md``) is a growing oscillation. Differencing removes
  a constant offset and slow manoeuvres; the ratio leaves a steady oscillation alone (whatever
  its cause, it is not growing); the floor leaves noise alone. It trips only while learning has
  changed the model materially: the live model's multi-step prediction departs from the frozen
  one's, on average, by over :attr:`GuardConfig.changed_mps` and over
  :attr:`GuardConfig.changed_fraction` of the frozen network's own multi-step error. An
  oscillation the starting network would fly too is not learning's fault: where the starting
  network is itself far off the flight (a plant whose motors are slower than the model is told:
  both predict the next 8 steps 1 m/s wrong) and learning has moved the prediction by a fifth of
  that, flying the starting network would not help; and a frozen controller is never judged by
  it. (Whether the live model predicts better than the frozen one is no test: a learner that has
  learnt the steady wind predicts better on average even while its loop goes unstable.)
* **The multi-step error.** After every step, the live model and the frozen starting network
  are each rolled open loop over the last :attr:`GuardConfig.rollout_steps` steps' thrusts (with
  the observer's share, for a hybrid) from the estimated state that many steps ago, and their
  velocities compared with the estimated one now. Rolled over several steps the error grows with
  what the MPC plans on (a wrong thrust or attitude response compounds), and most of the
  estimation noise of one-step differences averages out. It trips when the live mean over
  :attr:`GuardConfig.rollout_window` steps exceeds :attr:`GuardConfig.rollout_ratio` times the
  frozen one's plus :attr:`GuardConfig.rollout_floor_mps`. By default (1 and 1 mm/s) learning
  may not make the prediction the MPC plans on worse than the starting network's at all: a
  network the gate accepted for predicting one step better on fresh data can still predict
  8 steps worse, and an observer hybrid then tracks worse than its frozen counterpart.

On either, the controller flies its frozen starting network (a Kalman head's starting output
layer, the head stopped) for the rest of the flight and the learner's later networks are
ignored: the starting network is the one known to fly. The one-step checks above keep judging
it. Importable without torch (the settings use it).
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
        learning: Also watch a learning controller for learning that hurts (the loop and the
            multi-step error, :class:`LearningGuard`) and fall back to its frozen network.
        loop_window_s: The recent window of the loop watch, s.
        loop_reference_s: The earlier window it is compared with (just before it), s.
        loop_growth: A growing oscillation: the recent RMS step change exceeds this many times
            the earlier window's (an amplitude ratio, > 1).
        thrust_floor_n: ... and the recent RMS step change of the commanded thrusts (per
            motor) exceeds this, N.
        rate_floor_radps: ... or that of the estimated body rates (per axis) exceeds this,
            rad/s.
        changed_mps: Learning has changed the model when the live and frozen multi-step
            predicted velocities differ by more than this on average over
            ``rollout_window`` steps, m/s, ...
        changed_fraction: ... and by more than this fraction of the frozen network's mean
            multi-step error (its distance from the flight).
        rollout_steps: Steps the models are rolled open loop over (the multi-step error).
        rollout_window: Steps over which the multi-step errors are averaged.
        rollout_ratio: The live model trips when its mean multi-step error exceeds
            ``rollout_ratio`` times the frozen network's plus ``rollout_floor_mps``.
        rollout_floor_mps: See ``rollout_ratio``, m/s.
    """

    enabled: bool = True
    window: int = 5
    ratio: float = 3.0
    floor_mps: float = 0.02
    jump_mps: float = 1.0
    learning: bool = True
    loop_window_s: float = 0.5
    loop_reference_s: float = 1.5
    loop_growth: float = 1.5
    thrust_floor_n: float = 0.04
    rate_floor_radps: float = 0.8
    changed_mps: float = 0.01
    changed_fraction: float = 0.5
    rollout_steps: int = 8
    rollout_window: int = 24
    rollout_ratio: float = 1.0
    rollout_floor_mps: float = 0.001

    def __post_init__(self) -> None:
        if not isinstance(self.enabled, bool):
            raise ConfigError(f"GuardConfig.enabled must be true or false, got {self.enabled!r}")
        if not isinstance(self.learning, bool):
            raise ConfigError(f"GuardConfig.learning must be true or false, got {self.learning!r}")
        for name in ("window", "rollout_steps", "rollout_window"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ConfigError(f"GuardConfig.{name} must be an integer >= 1, got {value!r}")
        for name in ("ratio", "rollout_ratio"):
            value = getattr(self, name)
            if not (_real(value) and value >= 1):
                raise ConfigError(f"GuardConfig.{name} must be finite and >= 1, got {value!r}")
        if not (_real(self.loop_growth) and self.loop_growth > 1):
            raise ConfigError(
                f"GuardConfig.loop_growth must be finite and > 1, got {self.loop_growth!r}"
            )
        for name in (
            "floor_mps", "jump_mps", "loop_window_s", "loop_reference_s", "thrust_floor_n",
            "rate_floor_radps", "changed_mps", "changed_fraction", "rollout_floor_mps",
        ):  # fmt: skip
            value = getattr(self, name)
            if not (_real(value) and value > 0):
                raise ConfigError(f"GuardConfig.{name} must be finite and > 0, got {value!r}")


def _real(value: object) -> bool:
    """A finite real number (not a bool)."""
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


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


class LoopWatch:
    """A growing oscillation of the commanded thrusts or the body rates (see the module).

    Args:
        config: Settings (the ``loop_*`` and floor fields).
        dt: Control period, s: the windows' lengths in steps.
    """

    def __init__(self, config: GuardConfig, dt: float) -> None:
        self.config = config
        #: Steps in the recent window and in the earlier (reference) one.
        self.recent = max(2, round(config.loop_window_s / dt))
        self.reference = max(2, round(config.loop_reference_s / dt))
        n = self.recent + self.reference
        # Per step: mean square step change of the thrusts (per motor, N²) and of the body
        # rates (per axis, (rad/s)²), oldest first.
        self._du2: deque[float] = deque(maxlen=n)
        self._dw2: deque[float] = deque(maxlen=n)
        self._last: tuple[np.ndarray, np.ndarray] | None = None

    def push(self, u: np.ndarray, omega: np.ndarray) -> None:
        """One control step: the thrusts commanded (N, (4,)) and the body rates (rad/s, (3,)).

        A non-finite step is skipped (and the next difference taken from the last good one).
        """
        u, omega = np.asarray(u, dtype=float), np.asarray(omega, dtype=float)
        if not (np.all(np.isfinite(u)) and np.all(np.isfinite(omega))):
            return
        if self._last is not None:
            self._du2.append(float(np.mean((u - self._last[0]) ** 2)))
            self._dw2.append(float(np.mean((omega - self._last[1]) ** 2)))
        self._last = (u.copy(), omega.copy())

    def levels(self) -> tuple[float, float, float, float] | None:
        """RMS step changes over the two windows; None until both are full.

        Returns:
            (recent thrust N, earlier thrust N, recent rates rad/s, earlier rates rad/s).
        """
        if len(self._du2) < self.recent + self.reference:
            return None
        du2, dw2 = np.asarray(self._du2), np.asarray(self._dw2)
        r = self.reference
        return (
            math.sqrt(du2[r:].mean()),
            math.sqrt(du2[:r].mean()),
            math.sqrt(dw2[r:].mean()),
            math.sqrt(dw2[:r].mean()),
        )

    def check(self) -> str:
        """Why the loop looks like a growing oscillation now, or ""."""
        levels = self.levels()
        if levels is None:
            return ""
        c = self.config
        thrust, thrust_before, rates, rates_before = levels
        if thrust > c.thrust_floor_n and thrust > c.loop_growth * thrust_before:
            return (
                f"growing thrust oscillation ({1e3 * thrust:.0f} mN RMS step change over the "
                f"last {c.loop_window_s:g} s, {1e3 * thrust_before:.0f} mN before)"
            )
        if rates > c.rate_floor_radps and rates > c.loop_growth * rates_before:
            return (
                f"growing body-rate oscillation ({rates:.2f} rad/s RMS step change over the "
                f"last {c.loop_window_s:g} s, {rates_before:.2f} rad/s before)"
            )
        return ""


class LearningGuard:
    """Learning that hurts: the loop and the multi-step error against the frozen network.

    The learned model rolls the models out and pushes the errors (:meth:`push_rollout`) and
    the loop's signals (:attr:`loop`); :meth:`check` says whether to fly the frozen network.

    Args:
        config: Settings.
        dt: Control period, s.
    """

    def __init__(self, config: GuardConfig, dt: float) -> None:
        self.config = config
        self.loop = LoopWatch(config, dt)
        # (live, frozen) multi-step velocity errors and their difference, m/s, per step.
        self._rollouts: deque[tuple[float, float, float]] = deque(maxlen=config.rollout_window)
        #: Why it tripped ("" while the learning is trusted), and when (s).
        self.tripped = ""
        self.tripped_s: float | None = None

    def push_rollout(self, live_err: float, frozen_err: float, divergence: float) -> None:
        """One step's multi-step errors, m/s.

        Args:
            live_err: The live model's velocity error at the rollout's end.
            frozen_err: The frozen network's.
            divergence: The distance between the two predicted velocities.
        """
        if math.isfinite(live_err) and math.isfinite(frozen_err) and math.isfinite(divergence):
            self._rollouts.append((live_err, frozen_err, divergence))

    def forget_rollouts(self) -> None:
        """Drop the multi-step errors so far (the model they judged is not flown now)."""
        self._rollouts.clear()

    def means(self) -> tuple[float, float, float] | None:
        """Mean (live, frozen) errors and divergence over the window (m/s); None until full."""
        if len(self._rollouts) < self.config.rollout_window:
            return None
        live, frozen, divergence = np.mean(self._rollouts, axis=0)
        return float(live), float(frozen), float(divergence)

    def check(self) -> str:
        """Why the controller should fly its frozen network from now on, or ""."""
        c = self.config
        means = self.means()
        if means is None:
            return ""
        live, frozen, divergence = means
        if live > c.rollout_ratio * frozen + c.rollout_floor_mps:
            return (
                f"multi-step error above the frozen network's ({1e3 * live:.0f} against "
                f"{1e3 * frozen:.0f} mm/s over {c.rollout_steps} steps)"
            )
        # A growing oscillation is learning's fault only once learning has changed the model,
        # and by a good part of what the starting network gets wrong (see the module).
        if divergence <= max(c.changed_mps, c.changed_fraction * frozen):
            return ""
        return self.loop.check()

    def trip(self, t: float, reason: str) -> bool:
        """Stop trusting the learning, for ``reason``, at ``t`` (s); False if already."""
        if self.tripped:
            return False
        self.tripped, self.tripped_s = reason, t
        return True

    def summary(self) -> dict[str, Any]:
        """Whether it fell back to the frozen network (0 or 1), why (its kind) and when (s)."""
        return {
            "model_fallbacks_frozen": int(bool(self.tripped)),
            "model_fallback_frozen_reason": self.tripped.split(" (")[0],
            "model_fallback_frozen_s": self.tripped_s,
        }
