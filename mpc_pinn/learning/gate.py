"""Paired tests on held-out prediction losses: the learner's acceptance gate and its monitor.

Both compare two networks on the same fresh windows of data, through the per-window loss
differences d = loss(a) − loss(b). Measurement noise in the targets mostly cancels in d (both
networks predict the same noisy target), and what is left is judged by a one-sided t-interval
over *block means* of d: consecutive windows share their disturbance and their estimation
errors, so single windows are not independent, while blocks of several windows are much closer
to it. A network is declared better or worse only when the interval excludes zero.

* :class:`PairedBlocks` accumulates d in time order into blocks and gives the interval.
* :class:`Trial` is the gate: a candidate is *accepted* when it is better than the live
  network by more than the noise explains, *rejected* when it is worse by more than that, and
  *expires* undecided after ``max_blocks`` blocks.
* :class:`Monitor` watches the live network against a reference (the frozen network the
  learner started from) over a rolling window of blocks, and trips when the live one is worse.
"""

from __future__ import annotations

import math
from collections import deque
from enum import StrEnum

import numpy as np
from scipy import stats

from mpc_pinn.errors import ConfigError


class Verdict(StrEnum):
    """What a :class:`Trial` concluded."""

    ACCEPT = "accept"
    REJECT = "reject"
    EXPIRE = "expire"


def mean_bounds(means: np.ndarray, confidence: float) -> tuple[float, float]:
    """One-sided lower and upper ``confidence`` bounds of the mean of ``means`` (t, n − 1 df).

    With fewer than two values the bounds are (−inf, inf); with zero spread they are the mean.
    """
    n = len(means)
    if n < 2:
        return -math.inf, math.inf
    m = float(np.mean(means))
    se = float(np.std(means, ddof=1)) / math.sqrt(n)
    half = float(stats.t.ppf(confidence, n - 1)) * se
    return m - half, m + half


class PairedBlocks:
    """Paired differences in time order, grouped into blocks of ``block`` windows.

    Args:
        block: Windows per block (>= 1).
        capacity: Newest blocks kept (None: all).
    """

    def __init__(self, block: int, capacity: int | None = None) -> None:
        if block < 1:
            raise ConfigError(f"PairedBlocks block must be >= 1 window, got {block}")
        self.block = block
        self._means: deque[float] = deque(maxlen=capacity)
        self._partial: list[float] = []

    def __len__(self) -> int:
        """Complete blocks held."""
        return len(self._means)

    def add(self, diffs: np.ndarray) -> None:
        """Append per-window differences (in time order); complete blocks become block means."""
        for d in np.asarray(diffs, dtype=float).ravel():
            self._partial.append(float(d))
            if len(self._partial) == self.block:
                self._means.append(float(np.mean(self._partial)))
                self._partial = []

    def means(self) -> np.ndarray:
        """The block means, oldest first."""
        return np.asarray(self._means)

    def clear(self) -> None:
        """Forget everything."""
        self._means.clear()
        self._partial = []


class Trial:
    """The acceptance test of one candidate against the live network on fresh data.

    Feed it d = loss(candidate) − loss(live) per fresh window with :meth:`add`; :meth:`verdict`
    says ``ACCEPT`` once the upper ``confidence`` bound of the mean block difference is below
    zero, ``REJECT`` once the lower bound is above zero (both after at least ``min_blocks``
    blocks), ``EXPIRE`` at ``max_blocks`` blocks without either, else None (keep testing).

    Args:
        block: Windows per block.
        min_blocks: Blocks before any verdict (>= 2: the interval needs a spread).
        max_blocks: Blocks after which an undecided trial expires.
        confidence: One-sided confidence of the bounds, in (0.5, 1).
    """

    def __init__(self, block: int, min_blocks: int, max_blocks: int, confidence: float) -> None:
        if min_blocks < 2 or max_blocks < min_blocks:
            raise ConfigError(
                f"a trial needs 2 <= min_blocks <= max_blocks, got {min_blocks}, {max_blocks}"
            )
        check_confidence("gate confidence", confidence)
        self.blocks = PairedBlocks(block)
        self.min_blocks, self.max_blocks, self.confidence = min_blocks, max_blocks, confidence
        self.bounds = (-math.inf, math.inf)

    def add(self, diffs: np.ndarray) -> None:
        """Per-window loss differences, candidate minus live, in time order."""
        self.blocks.add(diffs)

    def verdict(self) -> Verdict | None:
        """The decision so far (None: not yet)."""
        n = len(self.blocks)
        if n < self.min_blocks:
            return None
        means = self.blocks.means()
        if not np.all(np.isfinite(means)):
            return Verdict.REJECT  # a candidate that predicts NaN is worse than any
        self.bounds = mean_bounds(means, self.confidence)
        if self.bounds[1] < 0.0:
            return Verdict.ACCEPT
        if self.bounds[0] > 0.0:
            return Verdict.REJECT
        return Verdict.EXPIRE if n >= self.max_blocks else None

    def summary(self) -> dict[str, float]:
        """Blocks seen, mean difference and its bounds (normalised loss units)."""
        means = self.blocks.means()
        return {
            "blocks": float(len(means)),
            "mean_diff": float(np.mean(means)) if len(means) else math.nan,
            "lower": self.bounds[0],
            "upper": self.bounds[1],
        }


class Monitor:
    """Trips when the live network predicts worse than a reference over the recent blocks.

    Feed it d = loss(live) − loss(reference) per fresh window; it keeps the newest ``blocks``
    block means and trips once it holds all of them and their lower ``confidence`` bound is
    above zero, or at once on a non-finite difference (the live network predicted NaN or inf).

    Args:
        block: Windows per block.
        blocks: Block means in the rolling window (>= 2).
        confidence: One-sided confidence, in (0.5, 1).
    """

    def __init__(self, block: int, blocks: int, confidence: float) -> None:
        if blocks < 2:
            raise ConfigError(f"the monitor needs >= 2 blocks, got {blocks}")
        check_confidence("monitor confidence", confidence)
        self.window = PairedBlocks(block, capacity=blocks)
        self.blocks, self.confidence = blocks, confidence

    def add(self, diffs: np.ndarray) -> bool:
        """Per-window differences, live minus reference; True if the monitor trips now."""
        diffs = np.asarray(diffs, dtype=float)
        if not np.all(np.isfinite(diffs)):
            return True
        self.window.add(diffs)
        if len(self.window) < self.blocks:
            return False
        return mean_bounds(self.window.means(), self.confidence)[0] > 0.0

    def reset(self) -> None:
        """Start watching afresh (after the live network changed)."""
        self.window.clear()


def check_confidence(name: str, value: float) -> None:
    """Refuse a one-sided confidence outside (0.5, 1)."""
    if not (isinstance(value, float | int) and 0.5 < value < 1.0):
        raise ConfigError(f"{name} must be in (0.5, 1), got {value!r}")
