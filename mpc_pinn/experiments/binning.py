"""Per-minute binning: a signal's sum of squares and count per minute, for RMS of any span.

A "minute" is :data:`~mpc_pinn.experiments.defaults.MINUTE_S` seconds unless the caller
says otherwise (a test may use shorter ones); a sample at time t belongs to minute
floor(t / minute), and samples past the last minute join it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from mpc_pinn.experiments.defaults import LAST_MINUTES, MINUTE_S


@dataclass(frozen=True)
class Binned:
    """A signal's sum of squares and sample count per minute, for RMS values of any span.

    Attributes:
        sumsq: Sum of the squared values per minute (the signal's unit squared).
        count: Finite values per minute.
    """

    sumsq: np.ndarray
    count: np.ndarray

    def rms(self) -> np.ndarray:
        """RMS per minute (NaN for a minute without values)."""
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(self.count > 0, np.sqrt(self.sumsq / np.maximum(self.count, 1)), np.nan)

    def last(self, minutes: int = LAST_MINUTES) -> float:
        """RMS over the samples of the last ``minutes`` minutes (NaN without any)."""
        n = int(self.count[-minutes:].sum())
        return float(np.sqrt(self.sumsq[-minutes:].sum() / n)) if n else float("nan")

    def span(self, first: int, stop: int) -> float:
        """RMS over the samples of minutes ``first`` .. ``stop - 1``."""
        n = int(self.count[first:stop].sum())
        return float(np.sqrt(self.sumsq[first:stop].sum() / n)) if n else float("nan")

    def as_dict(self) -> dict[str, list[float]]:
        """JSON form: the sums and counts."""
        return {"sumsq": self.sumsq.tolist(), "count": self.count.tolist()}

    @classmethod
    def from_dict(cls, d: Mapping[str, Sequence[float]]) -> Binned:
        """Inverse of :meth:`as_dict`."""
        return cls(np.asarray(d["sumsq"], dtype=float), np.asarray(d["count"], dtype=np.int64))


def n_minutes(duration_s: float, minute_s: float = MINUTE_S) -> int:
    """Minutes (of ``minute_s``) a span of ``duration_s`` s has; a partial last one counts."""
    return max(1, math.ceil(duration_s / minute_s - 1e-9))


def minute_of(t: np.ndarray, minute_s: float, minutes: int) -> np.ndarray:
    """Index of the minute each time ``t`` (s) falls in; times past the end join the last."""
    return np.minimum(np.floor(np.asarray(t, dtype=float) / minute_s + 1e-9), minutes - 1).astype(
        np.int64
    )


def binned(values: np.ndarray, t: np.ndarray, minute_s: float, minutes: int) -> Binned:
    """Sum of squares and count per minute of ``values`` at times ``t`` (s); NaNs skipped."""
    v = np.asarray(values, dtype=float)
    ok = np.isfinite(v)
    idx = minute_of(t, minute_s, minutes)[ok]
    sumsq = np.bincount(idx, weights=v[ok] ** 2, minlength=minutes)
    count = np.bincount(idx, minlength=minutes)
    return Binned(sumsq.astype(float), count.astype(np.int64))


def ratios(live: Binned, frozen: Binned) -> list[float]:
    """Per minute, the RMS of ``live`` over that of ``frozen`` (NaN where either has none)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        r = live.rms() / frozen.rms()
    return np.where(np.isfinite(r), r, np.nan).tolist()
