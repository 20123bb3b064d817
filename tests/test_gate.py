"""The paired tests of the learner's gate and monitor, and the windowed derivative loss."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy import stats

from mpc_pinn.errors import ConfigError
from mpc_pinn.learning.gate import (
    Monitor,
    PairedBlocks,
    Trial,
    Verdict,
    look_points,
    mean_bounds,
)
from mpc_pinn.learning.losses import (
    PrecomputedDerivativeLoss,
    WindowedDerivativeLoss,
    per_sample_derivative_loss,
)
from mpc_pinn.learning.network import PINN


def starts(block: int, n: int, span: int = 6) -> np.ndarray:
    """First samples of the n windows of one sample at the start of block ``block``."""
    return block * span + np.arange(n)


def test_blocks_hold_only_windows_inside_a_span_and_bounds_are_t_intervals() -> None:
    # Spans of 5 samples, windows of 2 (states s..s+2): windows 0-2 of each span are inside it.
    blocks = PairedBlocks(span=5, window=2)
    first = np.arange(15)
    blocks.add(first.astype(float), first)
    assert blocks.per_block == 3 and np.allclose(blocks.means(), [1.0, 6.0, 11.0])
    gap = PairedBlocks(span=5, window=2)
    keep = first != 6  # the stream skipped a window of the second block: that block is dropped
    gap.add(first[keep].astype(float), first[keep])
    assert np.allclose(gap.means(), [1.0, 11.0])
    assert np.allclose(gap.pop(1), [1.0]) and np.allclose(gap.means(), [11.0])
    with pytest.raises(ConfigError, match="span > window"):
        PairedBlocks(span=4, window=4)
    means = np.array([0.3, -0.1, 0.5, 0.2])
    lo, hi = mean_bounds(means, 0.9)
    ref = stats.t.interval(0.8, 3, loc=means.mean(), scale=stats.sem(means))
    assert np.allclose((lo, hi), ref)
    assert mean_bounds(np.array([1.0]), 0.9) == (-np.inf, np.inf)


def test_looks_and_their_confidence() -> None:
    assert look_points(4, 12) == [4, 8, 12] and look_points(3, 10) == [3, 6, 9, 10]
    assert look_points(4, 4) == [4]
    trial = Trial(span=6, window=1, min_blocks=4, max_blocks=12, confidence=0.9)
    assert trial.look_confidence == pytest.approx(1 - 0.1 / 3)


@pytest.mark.parametrize(
    ("shift", "verdict", "blocks"),
    [(-0.5, Verdict.ACCEPT, 4), (0.5, Verdict.REJECT, 4), (0.0, Verdict.EXPIRE, 12)],
)
def test_a_trial_decides_only_beyond_the_noise(shift: float, verdict: Verdict, blocks: int) -> None:
    rng = np.random.default_rng(0)
    trial = Trial(span=6, window=1, min_blocks=4, max_blocks=12, confidence=0.9)
    got, n = None, 0
    while got is None:  # one block per batch: windows with sd 1, block means shift ± 0.3
        noise = rng.normal(0.0, 1.0, 5)
        trial.add(noise - noise.mean() + shift + 0.3 * (-1) ** n, starts(n, 5))
        n += 1
        got = trial.verdict()
    assert got is verdict and n == blocks
    assert trial.summary()["blocks"] == blocks


def test_the_trials_error_rate_holds_over_its_looks() -> None:
    """A candidate no better than the live one passes at most 1 − confidence of the time.

    Block means iid N(0, 1); the same test at the full confidence on every look passes about
    twice as often, which is what spending the error over the looks prevents.
    """
    rng = np.random.default_rng(3)
    passed = naive = 0
    trials = 4000
    for _ in range(trials):
        d = rng.normal(0.0, 1.0, 12)
        trial = Trial(span=2, window=1, min_blocks=4, max_blocks=12, confidence=0.9)
        trial.add(d, 2 * np.arange(12))
        passed += trial.verdict() is Verdict.ACCEPT
        naive += any(mean_bounds(d[:n], 0.9)[1] < 0 for n in (4, 8, 12))
    assert 0.04 < passed / trials <= 0.1 < 0.15 < naive / trials


def pass_rate(rho: float, trials: int = 4000) -> float:
    """How often the loop's gate (looks at 2, 4, 6 blocks, 0.7 over them) accepts a candidate
    no better than the live network, with block means AR(1)-correlated by ``rho``."""
    rng = np.random.default_rng(5)
    passed = 0
    for _ in range(trials):
        e = rng.normal(0.0, 1.0, 6)
        d = np.empty(6)
        d[0] = e[0]
        for i in range(1, 6):
            d[i] = rho * d[i - 1] + np.sqrt(1 - rho * rho) * e[i]
        trial = Trial(span=2, window=1, min_blocks=2, max_blocks=6, confidence=0.7)
        trial.add(d, 2 * np.arange(6))
        passed += trial.verdict() is Verdict.ACCEPT
    return passed / trials


def test_correlated_blocks_push_the_loop_gates_error_rate_to_its_nominal_and_past() -> None:
    """Independent blocks: below the nominal 30% (19% measured); correlated 0.3 and 0.5 from
    block to block, as wind and estimation errors carry over: 28% and 33%."""
    independent, some, more = pass_rate(0.0), pass_rate(0.3), pass_rate(0.5)
    assert independent < 0.22 < some < 0.3 < more < 0.36


def test_a_trial_handles_several_looks_in_one_batch_and_rejects_nan() -> None:
    trial = Trial(span=3, window=1, min_blocks=3, max_blocks=5, confidence=0.9)
    trial.add(np.full(4, -1.0), np.array([0, 1, 3, 4]))
    assert trial.verdict() is None  # two blocks only
    trial.add(np.array([np.nan, -1.0]), np.array([6, 7]))
    assert trial.verdict() is Verdict.REJECT and np.isnan(trial.summary()["lower"])
    # Ten blocks at once: looks at 3 and 5 blocks, and the first one already decides.
    many = Trial(span=3, window=1, min_blocks=3, max_blocks=5, confidence=0.9)
    first = np.array([3 * b + i for b in range(10) for i in (0, 1)])
    many.add(-1.0 - 0.1 * (first % 2), first)
    assert many.verdict() is Verdict.ACCEPT and many.summary()["blocks"] == 3
    with pytest.raises(ConfigError, match="min_blocks"):
        Trial(span=2, window=1, min_blocks=1, max_blocks=5, confidence=0.9)
    with pytest.raises(ConfigError, match="confidence"):
        Trial(span=2, window=1, min_blocks=2, max_blocks=5, confidence=0.4)


def test_the_monitor_judges_disjoint_groups_and_trips_on_a_consistent_loss_and_nan() -> None:
    rng = np.random.default_rng(1)
    mon = Monitor(span=6, window=1, blocks=4, confidence=0.95)
    trips = sum(mon.add(rng.normal(0.0, 1.0, 5), starts(b, 5)) for b in range(2000))
    assert trips <= 500 * 0.05 * 2  # 500 disjoint tests of no difference at 5%
    mon.reset()
    tripped = [mon.add(rng.normal(1.0, 0.5, 5), starts(b, 5)) for b in range(8)]
    assert tripped == [False, False, False, True] * 2  # worse: at the end of each group
    mon.reset()
    assert mon.add(np.array([0.0, np.inf]), np.array([0, 1]))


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
