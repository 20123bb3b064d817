"""First-order motor lag, written once: the plant steps it, the models and estimators predict it.

Each physics step of length h the actual thrust f moves towards the command u::

    f ← f + a (u − f),      a = 1 − exp(−h / τ)

(the plant updates f before applying it, so the first physics step of a control period already
feels part of the new command). Over a control period of n physics steps with u held, the
thrust at its end and the mean thrust that acted over it are affine in (f, u)::

    f_end  = f + α (u − f),     α = 1 − (1 − a)^n
    f_mean = f + β (u − f),     β = 1 − (1/n) Σ_{i=1..n} (1 − a)^i

A model with motor states predicts the rigid body with f_mean held over the period (exact for
the thrust's mean, not its shape within the period) and carries f_end to the next step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from mpc_pinn.errors import ConfigError


def physics_step_gain(tau_s: float, h: float) -> float:
    """A = 1 − exp(−h / τ) of one physics step of h seconds; 1 for τ = 0 (no lag)."""
    if not (math.isfinite(tau_s) and tau_s >= 0):
        raise ConfigError(f"motor time constant must be finite and >= 0 s, got {tau_s!r}")
    if not h > 0:
        raise ConfigError(f"physics step must be > 0 s, got {h!r}")
    return 1.0 - math.exp(-h / tau_s) if tau_s > 0 else 1.0


@dataclass(frozen=True)
class MotorLag:
    """The lag over one control period of ``substeps`` physics steps (see the module docstring).

    Attributes:
        tau_s: Motor time constant, s (0: no lag).
        dt: Control period, s.
        substeps: Physics steps per control period.
        alpha: Fraction of the command step reached at the end of the period, α.
        beta: Fraction of the command step in the period's mean thrust, β.
    """

    tau_s: float
    dt: float
    substeps: int
    alpha: float = 0.0
    beta: float = 0.0

    def __post_init__(self) -> None:
        if not (isinstance(self.substeps, int) and self.substeps >= 1):
            raise ConfigError(f"MotorLag.substeps must be an integer >= 1, got {self.substeps!r}")
        a = physics_step_gain(self.tau_s, self.dt / self.substeps)
        keep = 1.0 - a
        n = self.substeps
        object.__setattr__(self, "alpha", 1.0 - keep**n)
        object.__setattr__(self, "beta", 1.0 - sum(keep**i for i in range(1, n + 1)) / n)

    @property
    def active(self) -> bool:
        """Whether there is a lag at all (τ > 0)."""
        return self.tau_s > 0

    def end(self, f: Any, u: Any) -> Any:
        """Thrust at the period's end from thrust ``f`` at its start and command ``u``, N.

        ``f`` and ``u`` may be numpy arrays, CasADi or torch expressions alike.
        """
        return f + self.alpha * (u - f)

    def mean(self, f: Any, u: Any) -> Any:
        """Mean thrust over the period, N."""
        return f + self.beta * (u - f)
