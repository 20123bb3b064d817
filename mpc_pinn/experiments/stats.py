"""Statistics of a sweep's results table: per-group summaries and seed-paired comparisons.

The table has one row per closed-loop run (see :mod:`mpc_pinn.experiments.sweep`); the
functions here read the columns ``scenario``, ``variant``, ``seed``, ``status``, ``crashed`` and
the metric (by default ``pos_rmse_m``, m). All statistics are over the *ok* runs only (status
``"ok"``, not crashed, a finite metric): crashes and errors are counted, never averaged in.

Confidence intervals:

* of a mean (``group_stats``) and of a geometric-mean ratio (``paired``, the bootstrap of
  the mean log-ratio, exponentiated): 95 % bootstrap with
  :func:`scipy.stats.bootstrap`, ``N_RESAMPLES`` resamples from a fresh
  ``numpy.random.default_rng(BOOTSTRAP_SEED)`` per group, method BCa; where BCa is undefined
  (a degenerate sample, e.g. all values equal, whose jackknife has no spread) the percentile
  interval (same resamples, same seed) is used instead. The method used is in the
  ``ci_method`` / ``ratio_ci_method`` column. NaN with fewer than 2 values.
* of a mean paired difference (``paired``): the t-interval of
  :func:`scipy.stats.ttest_rel`. Its p-values are also adjusted for the number of comparisons
  in the table (Benjamini-Hochberg, :func:`scipy.stats.false_discovery_control`).

Everything is deterministic given the table's contents, whatever its row order: groups are
sorted by key and the values of each group by seed (then task id) before resampling.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence

import numpy as np
import pandas as pd
from scipy import stats

from mpc_pinn.errors import ConfigError

CONFIDENCE = 0.95
N_RESAMPLES = 9999
BOOTSTRAP_SEED = 0
BOOTSTRAP_METHOD = "BCa"
FALLBACK_METHOD = "percentile"

_REQUIRED = ("status", "crashed", "seed", "variant")
_STATUSES = ("ok", "error")

GROUP_COLUMNS = (
    "runs", "ok", "crashed", "errors", "mean", "sd", "median", "ci_low", "ci_high", "ci_method",
)  # fmt: skip
PAIRED_COLUMNS = (
    "variant", "baseline", "pairs", "mean_diff", "diff_ci_low", "diff_ci_high", "p_value",
    "ratio", "ratio_ci_low", "ratio_ci_high", "ratio_ci_method", "win_rate", "significant",
    "q_value", "significant_fdr",
)  # fmt: skip


def bootstrap_mean_ci(values: np.ndarray) -> tuple[float, float, str]:
    """95 % bootstrap CI of the mean of ``values`` (same unit as the values).

    Args:
        values: 1-D sample, finite.

    Returns:
        (low, high, method): method is ``"BCa"``, ``"percentile"`` (BCa undefined for this
        sample) or ``""`` with NaN bounds for fewer than 2 values.
    """
    x = np.asarray(values, dtype=float)
    if x.size < 2:
        return np.nan, np.nan, ""
    for method in (BOOTSTRAP_METHOD, FALLBACK_METHOD):
        with warnings.catch_warnings():
            # BCa on a degenerate sample warns and returns NaN: the fallback handles it.
            warnings.simplefilter("ignore", stats.DegenerateDataWarning)
            warnings.simplefilter("ignore", RuntimeWarning)
            ci = stats.bootstrap(
                (x,),
                np.mean,
                n_resamples=N_RESAMPLES,
                confidence_level=CONFIDENCE,
                method=method,
                # A fresh generator per sample: a group's CI does not depend on the other groups.
                rng=np.random.default_rng(BOOTSTRAP_SEED),
            ).confidence_interval
        if np.isfinite(ci.low) and np.isfinite(ci.high):
            return float(ci.low), float(ci.high), method
    return np.nan, np.nan, ""


def ok_mask(df: pd.DataFrame, metric: str) -> pd.Series:
    """Rows that count in the statistics: status ok, not crashed, a finite ``metric``."""
    values = pd.to_numeric(df[metric], errors="coerce").to_numpy(dtype=float)
    return (df["status"] == "ok") & ~df["crashed"].astype(bool) & np.isfinite(values)


def group_stats(
    df: pd.DataFrame, metric: str = "pos_rmse_m", by: Sequence[str] = ("scenario", "variant")
) -> pd.DataFrame:
    """Summary of ``metric`` per group of runs.

    Args:
        df: The results table, one row per run.
        metric: Column to summarize (its unit is kept, e.g. m for ``pos_rmse_m``).
        by: Columns that define a group.

    Returns:
        One row per group (sorted by key), columns ``by`` then: ``runs``; ``ok`` (status ok,
        not crashed, finite metric); ``crashed`` (status ok but crashed); ``errors`` (status
        error); so ``runs = ok + crashed + errors`` up to ok runs with a non-finite metric;
        ``mean``, ``sd`` (ddof=1), ``median``, ``ci_low``, ``ci_high`` (95 % bootstrap CI of
        the mean) and ``ci_method`` over the ok runs. NaN statistics where there are too few ok
        runs (mean and median need 1, sd and CI 2).

    Raises:
        ConfigError: A missing column or an unknown status.
    """
    df, by = _check(df, metric, by)
    ok = ok_mask(df, metric)
    errors = df["status"] == "error"
    crashed = df["crashed"].astype(bool) & ~errors
    rows = []
    for key, g in _sorted(df).groupby(list(by), sort=True, dropna=False):
        v = g.loc[ok.loc[g.index], metric].to_numpy(dtype=float)
        low, high, method = bootstrap_mean_ci(v)
        rows.append(
            dict(zip(by, key, strict=True))
            | {
                "runs": len(g),
                "ok": int(ok.loc[g.index].sum()),
                "crashed": int(crashed.loc[g.index].sum()),
                "errors": int(errors.loc[g.index].sum()),
                "mean": float(v.mean()) if v.size else np.nan,
                "sd": float(v.std(ddof=1)) if v.size > 1 else np.nan,
                "median": float(np.median(v)) if v.size else np.nan,
                "ci_low": low,
                "ci_high": high,
                "ci_method": method,
            }
        )
    return pd.DataFrame(rows, columns=[*by, *GROUP_COLUMNS])


def paired(
    df: pd.DataFrame,
    baseline: str = "nominal",
    metric: str = "pos_rmse_m",
    by: Sequence[str] = ("scenario",),
) -> pd.DataFrame:
    """Each variant against ``baseline`` on the same seeds, per group (scenario).

    A pair is a seed on which both the variant and the baseline ran ok (status ok, not crashed,
    finite metric); other runs are left out of the comparison (:func:`group_stats` counts them).

    Args:
        df: The results table, one row per run.
        baseline: The ``variant`` everything else is compared with.
        metric: Column compared; lower is better (e.g. ``pos_rmse_m``, m).
        by: Columns that define a group; ``variant`` and ``seed`` are implied.

    Returns:
        One row per (group, variant ≠ baseline), sorted by key, columns ``by`` then:
        ``variant``, ``baseline``, ``pairs``; ``mean_diff`` (variant − baseline, the metric's
        unit) with ``diff_ci_low`` / ``diff_ci_high`` (95 % t-interval) and ``p_value`` (two-sided)
        of :func:`scipy.stats.ttest_rel`; ``ratio``, the geometric mean of the per-seed
        variant / baseline (so that A against B is the inverse of B against A; NaN if a value
        is not positive) with its 95 % bootstrap CI ``ratio_ci_low`` / ``ratio_ci_high`` (of
        the mean log-ratio, exponentiated) and ``ratio_ci_method``; ``win_rate`` (fraction of
        pairs where the variant is strictly lower); ``significant`` (the difference CI excludes 0);
        ``q_value``, the Benjamini-Hochberg adjusted p-value over every comparison of the
        returned table with a p-value, and ``significant_fdr`` (``q_value`` < 1 − confidence:
        the false-discovery rate among the marked ones is held at 5 %). A group without the
        baseline gives its variants 0 pairs and NaN statistics.

    Raises:
        ConfigError: ``baseline`` is not a variant of the table, a missing column, an unknown
            status, ``by`` holding ``variant`` or ``seed``, or a run repeated (same group,
            variant and seed).
    """
    df, by = _check(df, metric, by)
    for col in ("variant", "seed"):
        if col in by:
            raise ConfigError(f"paired: by={by!r} may not hold {col!r} (pairs are per {col})")
    variants = set(df["variant"])
    if baseline not in variants:
        raise ConfigError(
            f"paired: baseline {baseline!r} is not a variant of the table "
            f"(variants: {', '.join(sorted(map(str, variants)))})"
        )
    keys = [*by, "variant", "seed"]
    repeated = df.duplicated(keys, keep=False)
    if repeated.any():
        first = df.loc[repeated, keys].iloc[0].to_dict()
        raise ConfigError(f"paired: run {first} appears {int(repeated.sum())} times")
    ok = ok_mask(df, metric)
    rows = []
    for key, g in _sorted(df).groupby(list(by), sort=True, dropna=False):
        ok_g = g.loc[ok.loc[g.index]]
        base = ok_g.loc[ok_g["variant"] == baseline].set_index("seed")[metric]
        for variant in sorted(set(g["variant"]) - {baseline}):
            run = ok_g.loc[ok_g["variant"] == variant].set_index("seed")[metric]
            seeds = sorted(set(run.index) & set(base.index))
            v = run.loc[seeds].to_numpy(dtype=float)
            b = base.loc[seeds].to_numpy(dtype=float)
            rows.append(
                dict(zip(by, key, strict=True))
                | {"variant": variant, "baseline": baseline}
                | compare_pair(v, b)
            )
    out = pd.DataFrame(rows, columns=[*by, *PAIRED_COLUMNS])
    tested = out["p_value"].notna()
    out["q_value"] = np.nan
    if tested.any():
        out.loc[tested, "q_value"] = stats.false_discovery_control(out.loc[tested, "p_value"])
    out["significant_fdr"] = (out["q_value"] < 1 - CONFIDENCE).to_numpy(dtype=bool)
    return out


def compare_pair(v: np.ndarray, b: np.ndarray) -> dict[str, object]:
    """Paired statistics of ``v`` against ``b`` (same seeds, same order)."""
    n = v.size
    diff_low = diff_high = p = np.nan
    if n >= 2:
        with np.errstate(divide="ignore", invalid="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # zero spread: p is NaN or 0
            t = stats.ttest_rel(v, b)
            ci = t.confidence_interval(CONFIDENCE)
        diff_low, diff_high, p = float(ci.low), float(ci.high), float(t.pvalue)
    ratio, r_low, r_high, r_method = np.nan, np.nan, np.nan, ""
    if n and np.all(b > 0) and np.all(v > 0):
        log_r = np.log(v / b)
        ratio = float(np.exp(log_r.mean()))
        low, high, r_method = bootstrap_mean_ci(log_r)
        r_low, r_high = float(np.exp(low)), float(np.exp(high))
    return {
        "pairs": n,
        "mean_diff": float((v - b).mean()) if n else np.nan,
        "diff_ci_low": diff_low,
        "diff_ci_high": diff_high,
        "p_value": p,
        "ratio": ratio,
        "ratio_ci_low": r_low,
        "ratio_ci_high": r_high,
        "ratio_ci_method": r_method,
        "win_rate": float(np.mean(v < b)) if n else np.nan,
        # NaN bounds compare False: too few pairs is never significant.
        "significant": bool(diff_low > 0 or diff_high < 0),
    }


def _check(
    df: pd.DataFrame, metric: str, by: Sequence[str]
) -> tuple[pd.DataFrame, tuple[str, ...]]:
    """The table with a fresh index, and ``by`` as a tuple; refuses missing columns or statuses."""
    if isinstance(by, str):  # a bare "scenario" would be read as its letters
        by = (by,)
    by = tuple(by)
    for col in (*_REQUIRED, metric, *by):
        if col not in df.columns:
            raise ConfigError(
                f"results table has no column {col!r} (columns: {', '.join(map(str, df.columns))})"
            )
    unknown = sorted(set(df["status"]) - set(_STATUSES), key=str)
    if unknown:
        raise ConfigError(f"results table: unknown status {unknown!r}, expected one of {_STATUSES}")
    # A unique index: concatenated part files may repeat one, and rows are looked up by it.
    return df.reset_index(drop=True), by


def _sorted(df: pd.DataFrame) -> pd.DataFrame:
    """``df`` by seed (then task id): the bootstrap resamples do not depend on row order."""
    cols = ["seed", *(["task_id"] if "task_id" in df.columns else [])]
    return df.sort_values(cols, kind="stable")
