"""The continual-learning study's numbers over seeds: means, ratios, learner counts, verdicts.

A run is one arm on one seed, as a row (a dict: the arm's ``arm`` label, ``seed``,
``crashed`` and its metrics); these functions reduce the rows of both parts of the study
(:mod:`~mpc_pinn.experiments.loop_study`, :mod:`~mpc_pinn.experiments.stream_study`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from mpc_pinn.experiments.arms import VERDICT_PAIRS
from mpc_pinn.experiments.stats import bootstrap_mean_ci, paired

#: Learner counts of a run's summary (``learner_`` prefixed in a closed-loop summary).
LEARNER_COUNTS = (
    "updates", "proposed", "accepted", "rejected", "expired", "fallbacks", "resets",
    "replaced_units",
)  # fmt: skip


def finite_mean(values: Sequence[float | None]) -> float:
    """The mean of the finite values (NaN without any)."""
    v = np.asarray([x for x in values if x is not None], dtype=float)
    v = v[np.isfinite(v)]
    return float(v.mean()) if v.size else float("nan")


def mean_lists(lists: Sequence[Sequence[float]]) -> list[float]:
    """Element-wise mean over seeds, NaN-aware (NaN where no seed has a value)."""
    if len(lists) == 0:
        return []
    a = np.asarray(lists, dtype=float)
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(a)
        s = np.where(ok, a, 0.0).sum(axis=0)
        n = ok.sum(axis=0)
    return np.where(n > 0, s / np.maximum(n, 1), np.nan).tolist()


def geo_mean_lists(lists: Sequence[Sequence[float]]) -> list[float]:
    """Element-wise geometric mean over seeds of positive ratios (NaN where none is)."""
    if len(lists) == 0:
        return []
    a = np.asarray(lists, dtype=float)
    with np.errstate(invalid="ignore", divide="ignore"):
        logs = np.where(np.isfinite(a) & (a > 0), np.log(np.where(a > 0, a, 1.0)), np.nan)
    return [float(np.exp(v)) if np.isfinite(v) else float("nan") for v in mean_lists(logs)]


def ratio_ci(ratios: Sequence[float | None]) -> dict[str, Any]:
    """Geometric mean of per-seed ratios with the 95% bootstrap CI of the mean log-ratio.

    Returns:
        ``ratio``, ``ci_low``, ``ci_high``, ``n`` (the finite positive ratios) and, where
        there is one, ``ci_method``.
    """
    r = np.asarray([x for x in ratios if x is not None and np.isfinite(x) and x > 0], dtype=float)
    if not r.size:
        return {"ratio": float("nan"), "ci_low": float("nan"), "ci_high": float("nan"), "n": 0}
    logs = np.log(r)
    low, high, method = bootstrap_mean_ci(logs)
    return {"ratio": float(np.exp(logs.mean())), "ci_low": float(np.exp(low)),
            "ci_high": float(np.exp(high)), "ci_method": method, "n": int(r.size)}  # fmt: skip


def acceptance(counts: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Learner counts (:data:`LEARNER_COUNTS`) summed over runs, with accepted / proposed."""
    total = {k: int(sum(int(c.get(k, 0)) for c in counts)) for k in LEARNER_COUNTS}
    prop = total["proposed"]
    total["acceptance_rate"] = total["accepted"] / prop if prop else float("nan")
    return total


def _frame(runs: Sequence[Mapping[str, Any]], metric: str) -> Any:
    """Rows as the table :func:`~mpc_pinn.experiments.stats.paired` reads."""
    import pandas as pd

    return pd.DataFrame([
        {"scenario": "study", "variant": r["arm"], "seed": r["seed"], "status": "ok",
         "crashed": bool(r.get("crashed", False)), metric: r.get(metric, float("nan"))}
        for r in runs
    ])  # fmt: skip


def compare_arms(
    runs: Sequence[Mapping[str, Any]], arm: str, baseline: str, metric: str
) -> dict[str, Any] | None:
    """``arm`` against ``baseline`` on the same seeds (:func:`~mpc_pinn.experiments.stats.paired`).

    Returns None when either has no runs. ``mean_diff`` is arm − baseline in the metric's unit,
    with its 95% t-interval and p; ``ratio`` the geometric mean of the per-seed ratios with
    its bootstrap CI; ``verdict``: "within noise" where the interval holds 0 (or there are
    too few pairs for one), else which of the two is lower.
    """
    rows = [r for r in runs if r["arm"] in (arm, baseline) and metric in r]
    if not any(r["arm"] == arm for r in rows) or not any(r["arm"] == baseline for r in rows):
        return None
    p = paired(_frame(rows, metric), baseline=baseline, metric=metric, by=("scenario",))
    rec = {k: (v.item() if hasattr(v, "item") else v) for k, v in p.iloc[0].to_dict().items()}
    low, high = rec["diff_ci_low"], rec["diff_ci_high"]
    if rec["pairs"] < 2 or not (np.isfinite(low) and np.isfinite(high)):
        verdict = f"too few seeds for an interval ({rec['pairs']} pair(s))"
    elif low <= 0 <= high:
        verdict = "within noise"
    else:
        verdict = f"{arm} lower" if high < 0 else f"{baseline} lower"
    return {"metric": metric, **{k: rec[k] for k in (
        "variant", "baseline", "pairs", "mean_diff", "diff_ci_low", "diff_ci_high", "p_value",
        "ratio", "ratio_ci_low", "ratio_ci_high", "win_rate")}, "verdict": verdict}  # fmt: skip


def verdicts(runs: Sequence[Mapping[str, Any]], metrics: Sequence[str]) -> list[dict[str, Any]]:
    """CBP against Adam (:data:`~mpc_pinn.experiments.arms.VERDICT_PAIRS`) on each metric."""
    out = []
    for arm, base in VERDICT_PAIRS:
        for metric in metrics:
            rec = compare_arms(runs, arm, base, metric)
            if rec is not None:
                out.append(rec)
    return out
