"""The Kalman filter on the output layer (``pinn-online-kf``'s fast time scale)."""

from __future__ import annotations

import numpy as np
import pytest

from mpc_pinn.errors import ConfigError
from mpc_pinn.learning.head import KalmanHead


def test_the_head_converges_to_the_true_weights_and_follows_a_change() -> None:
    rng = np.random.default_rng(0)
    m, n = 6, 9
    truth = rng.normal(0.0, 1.0, (m, n))
    scale = np.array([0.2, 0.2, 0.2, 1.0, 1.0, 1.0])
    head = KalmanHead(np.zeros((m, n)), scale, 1e-3, 0.05, 1.0, window=4)

    def feed(theta: np.ndarray, steps: int) -> None:
        for _ in range(steps):
            phi = np.append(rng.uniform(0.0, 2.0, n - 1), 1.0)
            head.update(phi, theta @ phi + scale * rng.normal(0.0, 0.3, m))

    feed(truth, 2000)
    assert np.abs(head.theta - truth).max() < 0.15 * np.abs(truth).max()
    assert head.updates == 2000 - 3  # one per step once the window is full
    changed = truth.copy()
    changed[:, -1] += 2.0  # the bias jumps (a gust)
    feed(changed, 600)
    assert np.abs(head.theta[:, -1] - changed[:, -1]).max() < 0.3


def error_spread(r: float, k: int = 4, sd: float = 0.3, runs: int = 40) -> float:
    """Spread of (Θ − truth) / sqrt(P) over repeated runs: static weights, negligible q."""
    rng = np.random.default_rng(1)
    m, n = 6, 5
    truth = rng.normal(0.0, 1.0, (m, n))
    z = []
    for _ in range(runs):
        head = KalmanHead(np.zeros((m, n)), np.ones(m), 1e-12, r, 1.0, window=k)
        for _ in range(200):
            phi = np.append(rng.uniform(0.0, 2.0, n - 1), 1.0)
            head.update(phi, truth @ phi + rng.normal(0.0, sd, m))
        z.append((head.theta - truth) / np.sqrt(np.diag(head._p))[None, :])
    return float(np.std(z))


def test_the_heads_covariance_is_calibrated() -> None:
    """Its P is about the spread of its error, though each sample is in k measurements.

    With r the true variance of a window mean the errors over sqrt(P) have about unit spread;
    with each sliding measurement counted at one window's variance (r / k here, since the
    filter multiplies by k) P is too small and the spread far above 1.
    """
    k, sd = 4, 0.3
    calibrated, overconfident = error_spread(sd**2 / k), error_spread(sd**2 / k / k)
    assert 0.7 < calibrated < 1.1 and overconfident > 1.4


def test_the_head_skips_bad_samples_and_restarts_from_a_new_layer() -> None:
    head = KalmanHead(np.ones((2, 3)), np.ones(2), 1e-4, 0.1, 1.0, window=2)
    assert not head.update(np.array([1.0, np.nan, 1.0]), np.zeros(2))
    assert head.skipped == 1
    assert not head.update(np.ones(3), np.zeros(2))  # the window was cleared: one sample
    assert head.update(np.ones(3), np.zeros(2))
    assert head.update(np.ones(3), np.zeros(2))  # the window slides
    assert not head.update(np.ones(3), np.zeros(2), usable=False)  # the learner refused it
    assert head.skipped == 2 and not head.update(np.ones(3), np.zeros(2))
    head.rebase(np.full((2, 3), 5.0))
    np.testing.assert_array_equal(head.theta, np.full((2, 3), 5.0))
    with pytest.raises(ConfigError, match="measurement_noise"):
        KalmanHead(np.ones((2, 3)), np.ones(2), 1e-4, 0.0, 1.0, window=2)
