"""Fast adaptation of a residual PINN's output layer: a Kalman filter on its weights.

The two-time-scale learner of ``pinn-online-kf``: the hidden layers (the *features*) learn
slowly by continual backprop, and the output layer adapts at every control step by a Kalman
filter over the features, as in Neural-Fly's composite adaptation (O'Connell et al., Science
Robotics 2022). The residual network's correction is linear in its output layer::

    y = Θ φ̃,   φ̃ = (φ(x, u), 1),   y = (a, α) ∈ R⁶

with φ the last hidden layer's activation and y the velocity and body-rate rows of the
correction (m/s², rad/s²). Each step gives a measurement of y over the window of the last k
steps: the mean over it of (measured next state − nominal next state) / T on those rows,
against the mean of φ̃ (the targets telescope, as the learner's do, so state-estimation noise
enters k times weaker). The window slides by one step, so each sample takes part in k
measurements: the filter counts each measurement with k times the variance r of one window
measurement, so that k steps bring the information of one window and P does not shrink k
times too fast (a test measures the calibration); the filter still moves at every step. Θ is a
random walk (process noise q per step on every weight); one covariance P serves the six
outputs, which share the regressor. Outputs are scaled by the network's output
statistics, so one q and one r fit all six.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from mpc_pinn.errors import ConfigError


class KalmanHead:
    """Kalman filter on a linear output layer Θ (m × n) with a shared covariance.

    Args:
        theta: Initial weights (m, n), bias in the last column.
        scale: Output scale (m,): the filter works on y / scale.
        process_noise: q, variance added to every (scaled) weight per control step.
        measurement_noise: r, variance of one (scaled) window measurement (each step's
            measurement counts with k r: see the module docstring).
        prior_variance: Initial variance of every (scaled) weight.
        window: Samples per measurement window k.
    """

    def __init__(
        self,
        theta: np.ndarray,
        scale: np.ndarray,
        process_noise: float,
        measurement_noise: float,
        prior_variance: float,
        window: int,
    ) -> None:
        for name, value in (
            ("process_noise", process_noise),
            ("measurement_noise", measurement_noise),
            ("prior_variance", prior_variance),
        ):
            if not (np.isfinite(value) and value > 0):
                raise ConfigError(f"KalmanHead {name} must be finite and > 0, got {value!r}")
        if window < 1:
            raise ConfigError(f"KalmanHead window must be >= 1 sample, got {window}")
        self.scale = np.asarray(scale, dtype=float)
        self.q, self.r, self.p0 = process_noise, measurement_noise, prior_variance
        self.window = window
        self.rebase(theta)
        self.updates = 0
        self.skipped = 0

    def rebase(self, theta: np.ndarray) -> None:
        """Start again from ``theta`` (m, n), e.g. the output layer of a new network."""
        theta = np.asarray(theta, dtype=float)
        self._theta = theta / self.scale[:, None]
        self._p = np.eye(theta.shape[1]) * self.p0
        self._recent: deque[tuple[np.ndarray, np.ndarray]] = deque(maxlen=self.window)

    @property
    def theta(self) -> np.ndarray:
        """The current weights (m, n), in output units."""
        return self._theta * self.scale[:, None]

    def update(self, features: np.ndarray, y: np.ndarray, usable: bool = True) -> bool:
        """One sample: regressor φ̃ (n,) and measured output y (m,); True if Θ moved.

        The sample joins the window; once it holds k samples, their means are a measurement
        (with variance k r). A non-finite sample, or one the caller marks not
        ``usable`` (the learner refused it as absurd), clears the window (counted in
        ``skipped``).
        """
        features, y = np.asarray(features, dtype=float), np.asarray(y, dtype=float)
        if not (usable and np.all(np.isfinite(features)) and np.all(np.isfinite(y))):
            self.skipped += 1
            self._recent.clear()
            return False
        self._recent.append((features, y / self.scale))
        if len(self._recent) < self.window:
            return False
        phi = np.mean([f for f, _ in self._recent], axis=0)
        z = np.mean([v for _, v in self._recent], axis=0)
        p = self._p
        p += self.q * np.eye(len(phi))
        p_phi = p @ phi
        gain = p_phi / (phi @ p_phi + self.window * self.r)
        self._theta += np.outer(z - self._theta @ phi, gain)
        self._p = p - np.outer(gain, p_phi)
        self._p = 0.5 * (self._p + self._p.T)  # keep it symmetric against rounding
        self.updates += 1
        return True
