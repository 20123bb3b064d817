"""Paired tests on held-out prediction losses: the learner's acceptance gate and its monitor.

Both compare two networks on the same fresh windows of data, through the per-window loss
differences d = loss(a) − loss(b). Measurement noise in the targets mostly cancels in d (both
networks predict the same noisy target), and what is left is judged by a one-sided t-interval
over *block means* of d. A block is a span of consecutive samples, and only the windows that
lie wholly inside one span (their target's end state included) are tested: two blocks share no
sample, so overlapping windows do not make neighbouring block means look like independent
evidence. A network is declared better or worse only when the interval excludes zero.

* :class:`PairedBlocks` accumulates d into blocks and gives the block means.
* :class:`Trial` is the gate, a group-sequential test: it looks at the data every
  ``min_blocks`` blocks up to ``max_blocks``, at a per-look confidence that spends the error
  rate over the looks (Bonferroni), so looking several times does not make a noise-fitted
  candidate more likely to pass. A candidate is *accepted* when it is better than the live
  network by more than the noise explains, *rejected* when it is worse by more than that, and
  *expires* undecided at the last look.
* :class:`Monitor` watches the live network against a reference (the frozen network the
  learner started from) over consecutive, disjoint groups of blocks, and trips when the live
  one is worse.
"""

from __future__ import annotations

import math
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
    """Paired differences grouped into blocks of ``span`` consecutive samples.

    A window of ``window`` samples starting at sample s uses the states s … s + window (its
    target ends at the next state), so it belongs to block s // span when all of them lie in
    that span: each block holds ``span − window`` windows, and blocks share no sample. Only
    complete blocks count; a block the stream skipped part of (a refused sample, or windows
    the caller left out) is dropped.

    Args:
        span: Samples per block (> window).
        window: Samples per window (>= 1).
    """

    def __init__(self, span: int, window: int = 1) -> None:
        if window < 1 or span <= window:
            raise ConfigError(
                f"a block needs span > window >= 1 samples, got span {span}, window {window}"
            )
        self.span, self.window = span, window
        self.per_block = span - window
        self._means: list[float] = []
        self._block = -1  # block id of the partial one
        self._partial: list[float] = []

    def __len__(self) -> int:
        """Complete blocks held."""
        return len(self._means)

    def add(self, diffs: np.ndarray, first: np.ndarray) -> None:
        """Per-window differences with each window's first sample index, in time order."""
        diffs = np.asarray(diffs, dtype=float).ravel()
        first = np.asarray(first, dtype=int).ravel()
        if diffs.shape != first.shape:
            raise ValueError(f"{diffs.size} differences for {first.size} window starts")
        for d, s in zip(diffs, first, strict=True):
            if s % self.span + self.window > self.span - 1:
                continue  # the window reaches into the next block
            block = s // self.span
            if block != self._block:
                self._block, self._partial = block, []
            self._partial.append(float(d))
            if len(self._partial) == self.per_block:
                self._means.append(float(np.mean(self._partial)))
                self._partial = []

    def means(self) -> np.ndarray:
        """The block means, oldest first."""
        return np.asarray(self._means)

    def pop(self, n: int) -> np.ndarray:
        """Remove and return the oldest ``n`` block means."""
        out, self._means = np.asarray(self._means[:n]), self._means[n:]
        return out

    def clear(self) -> None:
        """Forget everything."""
        self._means.clear()
        self._block, self._partial = -1, []


def look_points(min_blocks: int, max_blocks: int) -> list[int]:
    """Block counts at which a :class:`Trial` looks: every ``min_blocks``, and ``max_blocks``."""
    points = list(range(min_blocks, max_blocks + 1, min_blocks))
    return points if points[-1] == max_blocks else [*points, max_blocks]


class Trial:
    """The acceptance test of one candidate against the live network on fresh data.

    Feed it d = loss(candidate) − loss(live) per fresh window with :meth:`add`. At each look
    (:func:`look_points`: after ``min_blocks``, ``2 min_blocks``, … blocks and at
    ``max_blocks``) :meth:`verdict` says ``ACCEPT`` if the upper one-sided bound of the mean
    block difference over the blocks so far is below zero, ``REJECT`` if the lower bound is
    above zero, and ``EXPIRE`` at the last look without either; else None (keep testing). Each
    look uses the confidence 1 − (1 − ``confidence``) / looks, so that over all looks a candidate
    no better than the live network passes with probability at most 1 − ``confidence``
    (likewise for rejecting one no worse) when the block means are independent.

    Args:
        span: Samples per block (:class:`PairedBlocks`).
        window: Samples per window.
        min_blocks: Blocks before the first look, and between looks (>= 2: the interval needs
            a spread).
        max_blocks: Blocks at the last look.
        confidence: One-sided confidence over all looks, in (0.5, 1).
    """

    def __init__(
        self, span: int, window: int, min_blocks: int, max_blocks: int, confidence: float
    ) -> None:
        if min_blocks < 2 or max_blocks < min_blocks:
            raise ConfigError(
                f"a trial needs 2 <= min_blocks <= max_blocks, got {min_blocks}, {max_blocks}"
            )
        check_confidence("gate confidence", confidence)
        self.blocks = PairedBlocks(span, window)
        self.looks = look_points(min_blocks, max_blocks)
        self.look_confidence = 1.0 - (1.0 - confidence) / len(self.looks)
        self._next = 0  # index of the next look
        self.bounds = (-math.inf, math.inf)
        self._n = 0  # blocks of the last look

    def add(self, diffs: np.ndarray, first: np.ndarray) -> None:
        """Per-window loss differences, candidate minus live, with the windows' first samples."""
        self.blocks.add(diffs, first)

    def verdict(self) -> Verdict | None:
        """The decision so far (None: not yet)."""
        means = self.blocks.means()
        while self._next < len(self.looks) and len(means) >= self.looks[self._next]:
            self._n = self.looks[self._next]
            self._next += 1
            upto = means[: self._n]
            if not np.all(np.isfinite(upto)):
                self.bounds = (math.nan, math.nan)
                return Verdict.REJECT  # a candidate that predicts NaN is worse than any
            self.bounds = mean_bounds(upto, self.look_confidence)
            if self.bounds[1] < 0.0:
                return Verdict.ACCEPT
            if self.bounds[0] > 0.0:
                return Verdict.REJECT
        return Verdict.EXPIRE if self._next == len(self.looks) else None

    def summary(self) -> dict[str, float]:
        """Blocks of the last look, their mean difference and its bounds (normalised loss)."""
        means = self.blocks.means()[: self._n]
        return {
            "blocks": float(len(means)),
            "mean_diff": float(np.mean(means)) if len(means) else math.nan,
            "lower": self.bounds[0],
            "upper": self.bounds[1],
        }


class Monitor:
    """Trips when the live network predicts worse than a reference over recent blocks.

    Feed it d = loss(live) − loss(reference) per fresh window; each time it holds ``blocks``
    new block means it tests them and starts a new group (groups are disjoint, so a long flight
    is judged on fresh evidence each time rather than on a rolling window whose looks repeat the
    same blocks). It trips when a group's lower ``confidence`` bound is above zero, or at once on
    a non-finite difference (the live network predicted NaN or inf).

    Args:
        span: Samples per block.
        window: Samples per window.
        blocks: Block means per test (>= 2).
        confidence: One-sided confidence, in (0.5, 1).
    """

    def __init__(self, span: int, window: int, blocks: int, confidence: float) -> None:
        if blocks < 2:
            raise ConfigError(f"the monitor needs >= 2 blocks, got {blocks}")
        check_confidence("monitor confidence", confidence)
        self.group = PairedBlocks(span, window)
        self.blocks, self.confidence = blocks, confidence

    def add(self, diffs: np.ndarray, first: np.ndarray) -> bool:
        """Per-window differences, live minus reference; True if the monitor trips now."""
        diffs = np.asarray(diffs, dtype=float)
        if not np.all(np.isfinite(diffs)):
            return True
        self.group.add(diffs, first)
        tripped = False
        while len(self.group) >= self.blocks:
            tripped |= mean_bounds(self.group.pop(self.blocks), self.confidence)[0] > 0.0
        return tripped

    def reset(self) -> None:
        """Start watching afresh (after the live network changed)."""
        self.group.clear()


def check_confidence(name: str, value: float) -> None:
    """Refuse a one-sided confidence outside (0.5, 1)."""
    if not (isinstance(value, float | int) and 0.5 < value < 1.0):
        raise ConfigError(f"{name} must be in (0.5, 1), got {value!r}")
