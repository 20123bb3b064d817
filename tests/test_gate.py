"""The paired tests of the learner's gate and monitor, and the windowed derivative loss."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy import stats

from mpc_pinn.errors import ConfigError
from mpc_pinn.learning.gate import Monitor, PairedBlocks, Trial, Verdict, mean_bounds
from mpc_pinn.learning.losses import (
    PrecomputedDerivativeLoss,
    WindowedDerivativeLoss,
    per_sample_derivative_loss,
)
from mpc_pinn.learning.network import PINN


def test_blocks_are_means_of_consecutive_windows_and_bounds_are_t_intervals() -> None:
    blocks = PairedBlocks(3)
    blocks.add(np.arange(4.0))
    blocks.add(np.arange(4.0, 9.0))
    assert np.allclose(blocks.means(), [1.0, 4.0, 7.0])  # 9 windows, the last block complete
    means = np.array([0.3, -0.1, 0.5, 0.2])
    lo, hi = mean_bounds(means, 0.9)
    ref = stats.t.interval(0.8, 3, loc=means.mean(), scale=stats.sem(means))
    assert np.allclose((lo, hi), ref)
    assert mean_bounds(np.array([1.0]), 0.9) == (-np.inf, np.inf)


@pytest.mark.parametrize(
    ("shift", "verdict"), [(-0.5, Verdict.ACCEPT), (0.5, Verdict.REJECT), (0.0, Verdict.EXPIRE)]
)
def test_a_trial_decides_only_beyond_the_noise(shift: float, verdict: Verdict) -> None:
    rng = np.random.default_rng(0)
    trial = Trial(block=5, min_blocks=4, max_blocks=12, confidence=0.9)
    got, n = None, 0
    while got is None:  # one block per batch: windows with sd 1, block means shift ± 0.3
        n += 1
        noise = rng.normal(0.0, 1.0, 5)
        trial.add(noise - noise.mean() + shift + 0.3 * (-1) ** n)
        got = trial.verdict()
    assert got is verdict
    assert n == (12 if verdict is Verdict.EXPIRE else 4)


def test_a_trial_waits_for_its_minimum_and_rejects_nan() -> None:
    trial = Trial(block=2, min_blocks=3, max_blocks=5, confidence=0.9)
    trial.add(np.full(4, -1.0))
    assert trial.verdict() is None  # two blocks only
    trial.add(np.array([np.nan, -1.0]))
    assert trial.verdict() is Verdict.REJECT
    with pytest.raises(ConfigError, match="min_blocks"):
        Trial(block=2, min_blocks=1, max_blocks=5, confidence=0.9)
    with pytest.raises(ConfigError, match="confidence"):
        Trial(block=2, min_blocks=2, max_blocks=5, confidence=0.4)


def test_the_monitor_trips_only_on_a_consistent_loss_and_on_nan() -> None:
    rng = np.random.default_rng(1)
    mon = Monitor(block=5, blocks=4, confidence=0.95)
    assert not any(mon.add(rng.normal(0.0, 1.0, 5)) for _ in range(40))  # no difference
    mon.reset()
    tripped = [mon.add(rng.normal(1.0, 0.5, 5)) for _ in range(4)]
    assert tripped == [False, False, False, True]  # worse, once its window is full
    mon.reset()
    assert mon.add(np.array([0.0, np.inf]))


@pytest.mark.parametrize("structure", ["residual", "full"])
def test_windowed_loss_is_the_mean_derivative_over_each_window(structure: str) -> None:
    torch.manual_seed(0)
    net = PINN(structure)
    if structure == "residual":
        torch.nn.init.normal_(net.linears[-1].weight, std=0.1)
    n_w, k = 6, 4
    x = torch.randn(n_w, k, 13, dtype=torch.float64) * 0.1
    x[..., 2] += 1.0
    x[..., 3] += 1.0
    x[..., 3:7] /= torch.linalg.vector_norm(x[..., 3:7], dim=-1, keepdim=True)
    u = torch.full((n_w, k, 4), 0.066, dtype=torch.float64) + 0.005 * torch.randn(n_w, k, 4)
    target = torch.randn(n_w, 13, dtype=torch.float64)
    with torch.no_grad():
        nominal = net.nominal_derivative(x, u)
    loss = WindowedDerivativeLoss(net, (x, u, target, nominal))
    got, hidden = loss(net)
    with torch.no_grad():
        mean_pred = net.derivative(x, u).mean(dim=1)
        want = (((mean_pred - target) / net.out_std) ** 2).mean(dim=-1, keepdim=True)
    assert torch.allclose(got.double(), want, rtol=1e-4, atol=1e-6)
    assert hidden[0].shape == (n_w * k, net.hidden)
    # Windows of one sample plus points: the one-step loss of every item.
    xp, up, tp = x[:, 0], u[:, 0], target
    one = WindowedDerivativeLoss(net, (xp[:, None], up[:, None], tp, nominal[:, :1]),
                                 (xp, up, tp, nominal[:, 0]))  # fmt: skip
    ref = PrecomputedDerivativeLoss(net, xp, up, tp, nominal[:, 0])(net)[0]
    assert torch.equal(one(net)[0], torch.cat((ref, ref)))
    ref_direct = per_sample_derivative_loss(net, xp, up, tp, nominal[:, 0])[0]
    assert torch.allclose(ref.double(), ref_direct, rtol=1e-4, atol=1e-6)
