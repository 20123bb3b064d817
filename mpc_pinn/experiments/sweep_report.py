"""The report of a sweep: RMSE per variant with bootstrap CIs, seed-paired differences, figures.

Reads the results table a sweep wrote (``SWEEP_DIR/results/part-*.parquet``, one row per run)
and writes ``report.md``, ``rmse_<scenario>.png`` and ``paired_<baseline>_<scenario>.png``
into the sweep folder. The statistics are :mod:`mpc_pinn.experiments.stats`'s.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from mpc_pinn.errors import ConfigError
from mpc_pinn.experiments.plots import families, save_figure, style
from mpc_pinn.experiments.stats import (
    BOOTSTRAP_METHOD,
    CONFIDENCE,
    FALLBACK_METHOD,
    N_RESAMPLES,
    group_stats,
    ok_mask,
    paired,
)
from mpc_pinn.files import atomic_path, write_text

METRIC = "pos_rmse_m"
CM = 100.0  # m -> cm


def read_results(sweep_dir: str | Path) -> pd.DataFrame:
    """The results table of a sweep folder (``results/*.parquet``), one row per run.

    Raises:
        ConfigError: The folder has no results table, or it has no rows.
    """
    from mpc_pinn.experiments.sweep import ResultTable

    table = ResultTable(sweep_dir)
    results = table.folder
    if not table.parts():
        raise ConfigError(
            f"{str(sweep_dir)!r} has no results table: expected Parquet part files in {results}"
        )
    # Part by part (columns aligned by name: a part of failed runs lacks the summary columns),
    # the finished part files only; a fresh index, as rows are looked up by it.
    df = table.read().reset_index(drop=True)
    if df.empty:
        raise ConfigError(f"the results table in {results} has no rows")
    # A table of failed runs only has no summary columns: the statistics count them as errors.
    if "crashed" not in df.columns:
        df["crashed"] = False
    if METRIC not in df.columns:
        df[METRIC] = float("nan")
    return df


def report(
    sweep_dir: str | Path, baseline: str = "nominal", others: Sequence[str] = ()
) -> tuple[list[str], Path]:
    """Summarize a sweep folder: the lines to print, and ``report.md`` plus figures on disk.

    Args:
        sweep_dir: The sweep's output folder (holds ``results/``).
        baseline: The variant every other is paired with.
        others: More baselines, each given its own paired table (e.g. ``("dob",)``).

    Returns:
        The Markdown lines (group table, then a paired table and a verdict per baseline; the
        figure links are in ``report.md`` only) and the path of ``report.md``. Beside it:
        ``stats_groups.csv`` and ``stats_paired_BASELINE.csv`` (metric in m, as in the table)
        and the figures.

    Raises:
        ConfigError: No results table in ``sweep_dir``, or a baseline that is not a variant
            of it. Nothing is written then.
    """
    out = Path(sweep_dir)
    df = read_results(out)
    baselines = list(dict.fromkeys([baseline, *others]))
    groups = group_stats(df, METRIC)
    pairs = {b: paired(df, b, METRIC) for b in baselines}  # every error before any file

    lines = [
        f"# Sweep report: {out.name}",
        "",
        f"{len(df)} runs. Position RMSE in cm over the ok runs (status ok, not crashed): "
        f"mean ± sd, median and a {CONFIDENCE:.0%} bootstrap CI of the mean "
        f"({N_RESAMPLES} resamples, {BOOTSTRAP_METHOD}; {FALLBACK_METHOD} where {BOOTSTRAP_METHOD}"
        " is undefined). Crashed and failed runs are counted, never averaged in.",
        "",
        *overview(groups, pairs, list(dict.fromkeys(df["variant"]))),
        "",
        "## Per scenario and variant",
        "",
        *group_table(groups),
    ]
    for b in baselines:
        lines += ["", *paired_section(pairs[b], b)]

    figures: list[str] = []
    ok = ok_mask(df, METRIC)
    for scenario, g in groups.groupby("scenario", sort=True):
        rows = df.loc[df["scenario"] == scenario]
        path = plot_rmse(rows, ok.loc[rows.index], g, out / f"rmse_{_slug(scenario)}.png")
        figures += [f"## {scenario}", "", f"![RMSE per variant]({path.name})", ""]
        for b in baselines:
            p = pairs[b].loc[pairs[b]["scenario"] == scenario]
            if (p["pairs"] > 0).any():
                name = f"paired_{_slug(b)}_{_slug(scenario)}.png"
                path = plot_paired(p, b, scenario, out / name)
                figures += [f"![paired against {b}]({path.name})", ""]
    with atomic_path(out / "stats_groups.csv") as tmp:  # the numbers, for other tools
        groups.to_csv(tmp, index=False)
    for b in baselines:
        with atomic_path(out / f"stats_paired_{_slug(b)}.csv") as tmp:
            pairs[b].to_csv(tmp, index=False)
    md = out / "report.md"
    write_text(md, "\n".join([*lines, "", *figures]))
    return lines, md


def overview(
    groups: pd.DataFrame, pairs: dict[str, pd.DataFrame], variants: Sequence[str]
) -> list[str]:
    """Markdown lines: variants × scenarios, the mean RMSE [CI] and each paired difference.

    One cell per (variant, scenario): ``mean [CI]`` in cm, then per baseline the paired
    difference in cm with its CI and the marks of :func:`paired_section` (`*`, `**`).
    """
    scenarios = sorted(set(groups["scenario"]))
    cell = {(r.variant, r.scenario): r for r in groups.itertuples(index=False)}
    lines = [
        "## Overview",
        "",
        f"Position RMSE, cm: mean [{CONFIDENCE:.0%} CI] over the ok runs"
        + "".join(f"; Δ{b}: the paired difference against {b}, cm [CI]" for b in pairs)
        + " (`*` the CI excludes 0, `**` and it survives the Benjamini-Hochberg correction).",
        "",
        "| variant | " + " | ".join(scenarios) + " |",
        "|" + "---|" * (len(scenarios) + 1),
    ]
    diffs = {
        b: {(r.variant, r.scenario): r for r in p.itertuples(index=False)} for b, p in pairs.items()
    }
    for v in variants:
        texts = []
        for sc in scenarios:
            g = cell.get((v, sc))
            if g is None:
                texts.append("–")
                continue
            parts = [f"{_num(CM * g.mean)} {_ci(CM * g.ci_low, CM * g.ci_high)}"]
            for b, d in diffs.items():
                r = d.get((v, sc))
                if r is None or not np.isfinite(r.mean_diff):
                    continue
                mark = _mark(r)
                diff = _diff(CM * r.mean_diff, CM * r.diff_ci_low, CM * r.diff_ci_high)
                parts.append(f"Δ{b} {diff}{mark}")
            texts.append("<br>".join(parts))
        lines.append(f"| {v} | " + " | ".join(texts) + " |")
    return lines


def _mark(r: Any) -> str:
    """A paired row's mark, escaped: ``**`` (survives Benjamini-Hochberg), ``*`` or nothing.

    Escaped because two bare ``**`` in one cell (the overview's several differences) are
    markdown emphasis: they would embolden the text between them and vanish.
    """
    return r"\*\*" if r.significant and r.significant_fdr else r"\*" if r.significant else ""


def group_table(groups: pd.DataFrame) -> list[str]:
    """Markdown lines: one row per (scenario, variant) of :func:`stats.group_stats` (m -> cm)."""
    lines = [
        "| scenario | variant | runs | ok | crashed | errors | RMSE cm mean ± sd | median | "
        f"{CONFIDENCE:.0%} CI |",
        "|" + "---|" * 9,
    ]
    for r in groups.itertuples(index=False):
        ms = _num(CM * r.mean) + (f" ± {CM * r.sd:.2f}" if np.isfinite(r.sd) else "")
        lines.append(
            f"| {r.scenario} | {r.variant} | {r.runs} | {r.ok} | {r.crashed} | {r.errors} | "
            f"{ms} | {_num(CM * r.median)} | {_ci(CM * r.ci_low, CM * r.ci_high)} |"
        )
    return lines


def paired_section(pairs: pd.DataFrame, baseline: str) -> list[str]:
    """Markdown lines: the paired table against ``baseline`` and which differences are real."""
    lines = [
        f"## Paired against {baseline}",
        "",
        f"Per seed on which both ran ok: difference variant − {baseline} in cm (negative: "
        f"lower RMSE than {baseline}) with its {CONFIDENCE:.0%} t-interval and p-value "
        f"(paired t-test); ratio variant / {baseline} (geometric mean over the seeds) with a "
        "bootstrap CI; "
        f"win rate: the fraction of seeds where the variant is lower. `*`: the difference CI "
        f"excludes 0; `**`: and it survives the Benjamini-Hochberg correction for the "
        f"{len(pairs)} comparisons of this table (q < {1 - CONFIDENCE:.2f}, q the adjusted p).",
        "",
        "| scenario | variant | pairs | diff cm [CI] | p | q | ratio [CI] | win rate | sig |",
        "|" + "---|" * 9,
    ]
    for r in pairs.itertuples(index=False):
        ratio = f"{r.ratio:.2f}" if np.isfinite(r.ratio) else "–"
        lines.append(
            f"| {r.scenario} | {r.variant} | {r.pairs} | "
            f"{_diff(CM * r.mean_diff, CM * r.diff_ci_low, CM * r.diff_ci_high)} | "
            f"{_p(r.p_value)} | {_p(r.q_value)} | {ratio} "
            f"{_ci(r.ratio_ci_low, r.ratio_ci_high)} | {_win(r.win_rate, r.pairs)} | "
            f"{_mark(r)} |"
        )
    sig = pairs.loc[pairs["significant"]]
    noise = pairs.loc[~pairs["significant"] & (pairs["pairs"] >= 2)]
    few = pairs.loc[pairs["pairs"] < 2]
    lines += [
        "",
        f"- Significantly lower than {baseline}: {_names(sig.loc[sig['mean_diff'] < 0])}.",
        f"- Significantly higher than {baseline}: {_names(sig.loc[sig['mean_diff'] > 0])}.",
        f"- Within noise (the difference CI holds 0): {_names(noise)}.",
    ]
    if len(few):
        lines.append(f"- Too few pairs for a CI (< 2): {_names(few)}.")
    if len(pairs) > 1:
        # Say it: with many comparisons some marks are chance.
        fragile = sig.loc[~sig["significant_fdr"]]
        lines.append(
            f"- Each CI is for one comparison ({len(pairs)} here): about {1 - CONFIDENCE:.0%} of "
            "true nulls are marked `*` by chance. Marked but not surviving the correction "
            f"(read as weak evidence): {_names(fragile)}."
        )
    return lines


def plot_rmse(runs: pd.DataFrame, ok: pd.Series, groups: pd.DataFrame, path: Path) -> Path:
    """Box plot of the ok runs' RMSE (cm) per variant of one scenario, each seed a point.

    The variants are grouped by family (:func:`~mpc_pinn.experiments.plots.families`), each in
    its controller's colour; on a log axis where the RMSEs span more than a factor of 10.

    Args:
        runs: The scenario's rows of the results table.
        ok: Which of ``runs`` count (:func:`stats.ok_mask`).
        groups: The scenario's rows of :func:`stats.group_stats` (variant order, counts).
        path: The PNG to write.
    """
    by_variant = {g.variant: g for g in groups.itertuples()}
    variants = [v for fam in families(list(by_variant)) for v in fam.members]
    fig, ax = plt.subplots(figsize=(max(5.0, 1.1 * len(variants) + 2), 4.2))
    for i, variant in enumerate(variants, start=1):
        sel = runs.loc[ok & (runs["variant"] == variant)].sort_values("seed")
        v = CM * sel[METRIC].to_numpy(dtype=float)
        color = style(variant).color
        if v.size:
            ax.boxplot([v], positions=[i], widths=0.55, showfliers=False, patch_artist=True,
                       boxprops={"facecolor": color, "alpha": 0.3, "edgecolor": color},
                       whiskerprops={"color": color}, capprops={"color": color},
                       medianprops={"color": "k"})  # fmt: skip
            # Deterministic spread so the seeds do not hide each other.
            ax.plot(i + np.linspace(-0.15, 0.15, v.size), v, "o", color=color, ms=3, alpha=0.8)
    # Crashes and errors have no RMSE to draw: the tick label says how many there were.
    labels = [
        v + (f"\n{g.crashed} crashed" if (g := by_variant[v]).crashed else "")
        + (f"\n{g.errors} errors" if g.errors else "")
        for v in variants
    ]  # fmt: skip
    ax.set_xticks(range(1, len(variants) + 1), labels, rotation=30, ha="right", fontsize=8)
    ax.set_xlim(0.4, len(variants) + 0.6)
    scenario = runs["scenario"].iloc[0]
    drawn = CM * runs.loc[ok, METRIC].to_numpy(dtype=float)
    drawn = drawn[np.isfinite(drawn) & (drawn > 0)]
    if drawn.size and drawn.max() > 10 * drawn.min():  # else the best variants lie on the floor
        ax.set_yscale("log")
    ax.set(ylabel="position RMSE [cm]", title=f"{scenario}: RMSE per variant (ok runs, seeds)")
    ax.grid(alpha=0.3, axis="y", which="both")
    return save_figure(fig, path)


def plot_paired(pairs: pd.DataFrame, baseline: str, scenario: str, path: Path) -> Path:
    """Mean paired difference (cm) of each variant against ``baseline`` with its CI.

    Each variant in its controller's colour, grouped by family; a filled marker where the
    difference is significant (the CI excludes 0), a hollow one where it is not.
    """
    order = [v for fam in families(list(pairs["variant"])) for v in fam.members]
    pairs = pairs.set_index("variant").loc[order].reset_index()
    y = np.arange(len(pairs))[::-1]
    mean = CM * pairs["mean_diff"].to_numpy(dtype=float)
    low = np.nan_to_num(mean - CM * pairs["diff_ci_low"].to_numpy(dtype=float))
    high = np.nan_to_num(CM * pairs["diff_ci_high"].to_numpy(dtype=float) - mean)
    fig, ax = plt.subplots(figsize=(7, max(2.5, 0.45 * len(pairs) + 1.5)))
    for yi, m, lo, hi, sig, variant in zip(y, mean, low, high, pairs["significant"],
                                           pairs["variant"], strict=True):  # fmt: skip
        color = style(variant).color
        ax.errorbar(m, yi, xerr=[[lo], [hi]], fmt="o", capsize=3, color=color, ms=6,
                    markerfacecolor=color if sig else "white", markeredgewidth=1.5)  # fmt: skip
    ax.axvline(0, color="k", lw=0.8)
    labels = [f"{v} (n={n})" for v, n in zip(pairs["variant"], pairs["pairs"], strict=True)]
    ax.set_yticks(y, labels, fontsize=8)
    ax.set(
        xlabel=f"RMSE difference variant − {baseline} [cm] ({CONFIDENCE:.0%} CI)",
        title=f"{scenario}: paired against {baseline}\n(filled: the CI excludes 0)",
    )
    ax.grid(alpha=0.3, axis="x")
    return save_figure(fig, path)


def _slug(name: str) -> str:
    """``name`` safe in a file name (a scenario may be given as a path)."""
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", str(name))


def _num(x: float) -> str:
    return f"{x:.2f}" if np.isfinite(x) else "–"


def _ci(low: float, high: float) -> str:
    if not (np.isfinite(low) and np.isfinite(high)):
        return "[–]"
    return f"[{low:.2f}, {high:.2f}]"


def _diff(d: float, low: float, high: float) -> str:
    """``+0.12 [+0.05, +0.20]``, with three decimals where two would round it all to 0."""
    if not np.isfinite(d):
        return "–"
    finite = [abs(x) for x in (d, low, high) if np.isfinite(x)]
    f = "+.3f" if max(finite) < 0.1 else "+.2f"
    ci = f"[{low:{f}}, {high:{f}}]" if np.isfinite(low) and np.isfinite(high) else "[–]"
    return f"{d:{f}} {ci}"


def _p(p: float) -> str:
    if not np.isfinite(p):
        return "–"
    return "<0.001" if p < 1e-3 else f"{p:.3f}"


def _win(rate: float, n: int) -> str:
    return f"{rate:.0%} ({round(rate * n)}/{n})" if n else "–"


def _names(rows: pd.DataFrame) -> str:
    if rows.empty:
        return "none"
    return ", ".join(f"{r.variant} on {r.scenario}" for r in rows.itertuples(index=False))
