"""Identifying the motors' time constant in flight, from the body rates the commands produced.

The MPC has no thrust measurement: it runs the commands it sent through the motor lag it was
told (:class:`~mpc_pinn.control.prediction.MotorEstimate`). Told 45 ms where the motors take
90, it believes thrusts that are not there yet, and its attitude loop rings and grows. The rates
tell which lag is right: a change of differential thrust shows in the angular acceleration
within a period. So the identifier runs a bank of candidate constants τ_c side by side, each
with its own open-loop thrust estimate f_c of the same commands, and compares, per body axis,
the torque each candidate predicts with the one the measured rates show::

    τ_c = (M f̄_c)[1:4]                       f̄_c: candidate c's mean thrust over the period
    τ_m = J (ω_next − ω) / dt + ω × J ω      from the estimated rates, N·m
    s_c = Σ_roll,pitch (1 − ρ²(τ_m, τ_c))    ρ: their correlation over a window, weighted
                                             exponentially (ActuatorConfig.window_s)

(the yaw torque, km/kf of the thrusts' differences, is too small against the rate noise to
tell candidates apart, and would only add a score common to all).

A correlation is blind to a scale and an offset, so an inertia or motor gains off by some per
cent, or a steady torque (a centre-of-mass offset), do not pass for a lag: only the timing of
the torque does. The controller flies the best-scoring constant once it beats the one in use by
a margin (:class:`ActuatorConfig`): its motor states, motor estimate and estimator then predict
with it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mpc_pinn.errors import ConfigError
from mpc_pinn.vehicle.motors import MotorLag
from mpc_pinn.vehicle.params import CrazyflieParams
from mpc_pinn.vehicle.state import OMEGA


@dataclass(frozen=True)
class ActuatorConfig:
    """Identification of the motor time constant (module docstring).

    Attributes:
        identify: Identify it in flight (with a nominal motor lag only); false: fly the one
            told (``[model] motor_tau_s``) throughout.
        low: Smallest candidate, as a factor of the told constant, -.
        high: Largest candidate, as a factor of the told constant, -.
        candidates: Number of candidates, log-spaced from ``low`` to ``high`` (the told
            constant is always one of them).
        window_s: Memory of the scores, s (λ = 1 − dt / window_s).
        margin: A candidate replaces the constant in use when its score is below this
            fraction of the one in use's, -.
        warmup_s: Flight time before the first change, s.
        deadband: When the best candidate is closer to the told constant than this factor,
            the told one is flown: it changes only where the rates show it off by more. A
            constant some tens of per cent off is better kept: on the realistic scenarios the
            baselines tracked worse flying the identified (right) one than the told one their
            observers were tuned with (docs/robustness.md has the numbers).
    """

    identify: bool = True
    low: float = 0.4
    high: float = 2.5
    candidates: int = 13
    window_s: float = 2.0
    margin: float = 0.8
    warmup_s: float = 1.0
    deadband: float = 1.5

    def __post_init__(self) -> None:
        if not isinstance(self.identify, bool):
            raise ConfigError(
                f"ActuatorConfig.identify must be true or false, got {self.identify!r}"
            )
        if not (math.isfinite(self.low) and math.isfinite(self.high) and 0 < self.low <= 1.0):
            raise ConfigError(f"ActuatorConfig.low must be in (0, 1], got {self.low!r}")
        if not (math.isfinite(self.high) and 1.0 <= self.high <= 20.0):
            raise ConfigError(f"ActuatorConfig.high must be in [1, 20], got {self.high!r}")
        if isinstance(self.candidates, bool) or not (
            isinstance(self.candidates, int) and 2 <= self.candidates <= 64
        ):
            raise ConfigError(
                f"ActuatorConfig.candidates must be an integer in [2, 64], got {self.candidates!r}"
            )
        if not (math.isfinite(self.window_s) and self.window_s > 0):
            raise ConfigError(f"ActuatorConfig.window_s must be > 0 s, got {self.window_s!r}")
        if not (math.isfinite(self.margin) and 0 < self.margin <= 1):
            raise ConfigError(f"ActuatorConfig.margin must be in (0, 1], got {self.margin!r}")
        if not (math.isfinite(self.deadband) and 1.0 <= self.deadband < self.high):
            raise ConfigError(
                f"ActuatorConfig.deadband must be in [1, high), got {self.deadband!r}"
            )
        if not (math.isfinite(self.warmup_s) and self.warmup_s >= 0):
            raise ConfigError(f"ActuatorConfig.warmup_s must be >= 0 s, got {self.warmup_s!r}")


class MotorLagIdentifier:
    """A bank of candidate motor time constants scored on the measured body rates.

    Args:
        config: The identification's settings.
        params: Nominal vehicle parameters (the told ``motor_tau_s`` > 0, inertia, mixer).
        dt: Control period, s.
        substeps: Physics steps per control period (the lags are composed over them).
    """

    def __init__(
        self, config: ActuatorConfig, params: CrazyflieParams, dt: float, substeps: int
    ) -> None:
        if not params.motor_tau_s > 0:
            raise ConfigError("motor lag identification needs a nominal motor_tau_s > 0")
        self.config = config
        self.dt = dt
        told = params.motor_tau_s
        grid = np.geomspace(config.low * told, config.high * told, config.candidates)
        grid[np.argmin(np.abs(np.log(grid / told)))] = told  # the told one is a candidate
        self.taus = tuple(float(t) for t in grid)
        # Candidates the told constant stands for: the best of these means "as told".
        self._in_band = np.abs(np.log(grid / told)) < math.log(config.deadband) - 1e-12
        self._told = self.taus.index(told)
        self._inertia = np.asarray(params.inertia)
        self._torque_mix = params.mixing_matrix[1:]
        self._hover = params.hover_input()
        self._substeps = substeps
        self._lag_gains: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._keep = 1.0 - dt / config.window_s
        self.reset()

    def reset(self) -> None:
        """Back to the told constant, hover thrust, no scores."""
        n = len(self.taus)
        self.thrust = np.tile(self._hover, (n, 1))
        self._scores = np.zeros(n)
        self._moments = {
            "t": np.zeros((n, 3)), "tt": np.zeros((n, 3)), "mt": np.zeros((n, 3)),
            "m": np.zeros(3), "mm": np.zeros(3),
        }  # fmt: skip
        self._t = 0.0
        self.current = self._told
        self.changes = 0

    @property
    def tau_s(self) -> float:
        """The constant in use, s."""
        return self.taus[self.current]

    def observe(
        self, x: np.ndarray, x_next: np.ndarray, acting: list[tuple[np.ndarray, int]]
    ) -> bool:
        """Score the period from ``x`` to ``x_next`` (13 states) under the commands that acted.

        Args:
            x: Estimated state at the period's start.
            x_next: Estimated state at its end.
            acting: (command, physics steps) in force over the period, in order (the last
                command alone without a command delay).

        Returns:
            Whether the constant in use changed (read :attr:`tau_s` and :attr:`thrust`).
        """
        start = self.thrust.copy()
        mean = np.zeros_like(start)
        total = sum(k for _, k in acting)
        for u, steps in acting:
            alpha, beta = self._gains(steps, total)
            mean += (steps / total) * (start + beta[:, None] * (u - start))
            start += alpha[:, None] * (u - start)
        self.thrust = start
        w = x[OMEGA]
        jw = self._inertia * w
        torque = mean @ self._torque_mix.T  # (n, 3): each candidate's body torque, N·m
        measured = self._inertia * (x_next[OMEGA] - w) / self.dt + np.cross(w, jw)  # J ω̇ + ω×Jω
        if not (np.all(np.isfinite(measured)) and np.all(np.isfinite(torque))):
            return False
        k = self._keep
        m = self._moments  # running means: t, t², m·t per candidate and axis; m, m² per axis
        m["t"] = k * m["t"] + (1 - k) * torque
        m["tt"] = k * m["tt"] + (1 - k) * torque * torque
        m["mt"] = k * m["mt"] + (1 - k) * measured[None, :] * torque
        m["m"] = k * m["m"] + (1 - k) * measured
        m["mm"] = k * m["mm"] + (1 - k) * measured * measured
        var_t = np.maximum(m["tt"] - m["t"] ** 2, 1e-30)
        var_m = np.maximum(m["mm"] - m["m"] ** 2, 1e-30)
        cov = m["mt"] - m["t"] * m["m"][None, :]
        rho2 = cov * cov / (var_t * var_m[None, :])
        self._scores = np.sum(1.0 - rho2[:, :2], axis=1)  # roll, pitch (yaw: see module doc)
        self._t += self.dt
        if self._t < self.config.warmup_s:
            return False
        best = int(np.argmin(self._scores))
        if self._in_band[best]:
            best = self._told
        if (
            best != self.current
            and self._scores[best] < self.config.margin * self._scores[self.current]
        ):
            self.current = best
            self.changes += 1
            return True
        return False

    def _gains(self, steps: int, total: int) -> tuple[np.ndarray, np.ndarray]:
        """Every candidate's (α, β) over a stretch of ``steps`` of the period's ``total``."""
        if steps not in self._lag_gains:
            lags = [MotorLag(t, self.dt * steps / total, steps) for t in self.taus]
            self._lag_gains[steps] = (
                np.array([lag.alpha for lag in lags]),
                np.array([lag.beta for lag in lags]),
            )
        return self._lag_gains[steps]

    def summary(self) -> dict[str, float]:
        """The constant in use at the end (ms) and how often it changed."""
        return {"motor_tau_id_ms": 1e3 * self.tau_s, "motor_tau_changes": float(self.changes)}
