"""The stress suite's report: where each controller breaks, against what it was tuned on.

From a sweep of the stress suite (``mpc-pinn sweep stress``) and, optionally, one of the
scenarios the suite starts from (the 20-seed realistic sweep), one Markdown page:

* every cell (scenario, controller): mean RMSE with its 95% interval over the ok runs, and the
  crashes;
* each learning controller against its frozen counterpart
  (:func:`~mpc_pinn.experiments.registry.frozen_counterpart`) on the same seeds: the paired
  ratio and difference, and the seeds it crashed on where the frozen one flew;
* per scenario the best learning controller (one that learns online) against the best one
  without a learned model (the PID included, the oracle not: it reads the plant's truth), and
  the best frozen learned model beside them;
* with faults, the RMSE from the fault on (``fault_rmse_m``) and how long until the error stayed
  under 5 cm (``fault_settle_s``);
* with the reference sweep, each stress scenario against the shipped scenario it was made from
  (its ``base`` chain), per controller on the same seeds.

"Best" is the lowest mean over the ok runs among the controllers that crashed on no seed (a
controller that loses the vehicle is not best whatever its mean). Statistics are those of
:mod:`mpc_pinn.experiments.stats` (bootstrap intervals of means and of geometric-mean ratios,
t-intervals of paired differences).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from mpc_pinn.errors import ConfigError
from mpc_pinn.experiments.registry import ModelKind, entry, frozen_counterpart
from mpc_pinn.experiments.stats import compare_pair, group_stats, ok_mask
from mpc_pinn.experiments.sweep_report import read_results
from mpc_pinn.files import write_text
from mpc_pinn.world.catalog import shipped_scenarios
from mpc_pinn.world.scenario import scenario_base

METRIC = "pos_rmse_m"
#: The learning-against-frozen target: within this ratio, or this difference (m).
FROZEN_RATIO, FROZEN_DIFF_M = 1.05, 0.0005
#: After a fault: back under 5 cm within this, s.
SETTLE_TARGET_S = 3.0
#: Controllers left out of "best": they read the plant's truth.
NOT_FLYABLE = ("oracle",)


@dataclass(frozen=True)
class StressReport:
    """The page's lines and the numbers behind its verdicts (for tests and the note)."""

    lines: list[str]
    cells: pd.DataFrame
    counterparts: pd.DataFrame
    best: pd.DataFrame

    def write(self, path: str | Path) -> Path:
        """Write the page as Markdown to ``path``."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        write_text(path, "\n".join(self.lines) + "\n")
        return path


def kind_of(controller: str) -> str:
    """``"learning"`` (learns online), ``"learned"`` (a frozen learned model) or ``"classic"``."""
    try:
        recipe = entry(controller)
    except ConfigError:  # a controller of a user's, not registered in this process
        return "classic"
    if frozen_counterpart(controller) is not None:
        return "learning"
    return "learned" if recipe.model is ModelKind.PINN else "classic"


def reference_scenario(name: str) -> str | None:
    """The shipped scenario a stress scenario was made from (following its ``base`` chain)."""
    shipped = set(shipped_scenarios())
    seen: set[str] = set()
    base = scenario_base(name)
    while base is not None and base not in shipped and base not in seen:
        seen.add(base)
        base = scenario_base(base)
    return base if base in shipped else None


def _table(df: pd.DataFrame) -> pd.DataFrame:
    """A sweep's rows with the columns the statistics read (``variant``: the controller)."""
    df = df.copy()
    if "variant" not in df.columns:
        df["variant"] = df["controller"]
    return df


def _cm(x: float) -> str:
    return "–" if not math.isfinite(x) else f"{100 * x:.2f}"


def _ratio(r: dict[str, object]) -> str:
    ratio = float(r["ratio"])  # type: ignore[arg-type]
    if not math.isfinite(ratio):
        return "–"
    return f"{ratio:.2f} [{float(r['ratio_ci_low']):.2f}, {float(r['ratio_ci_high']):.2f}]"  # type: ignore[arg-type]


def _pair(df: pd.DataFrame, scenario: str, a: str, b: str, metric: str = METRIC) -> dict:
    """``a`` against ``b`` on the seeds of ``scenario`` both flew ok (``compare_pair``)."""
    ok = df[ok_mask(df, metric) & (df["scenario"] == scenario)]
    va = ok[ok["variant"] == a].set_index("seed")[metric]
    vb = ok[ok["variant"] == b].set_index("seed")[metric]
    seeds = sorted(set(va.index) & set(vb.index))
    return compare_pair(va.loc[seeds].to_numpy(float), vb.loc[seeds].to_numpy(float))


def _crashed_where_flew(df: pd.DataFrame, scenario: str, a: str, b: str) -> list[int]:
    """Seeds on which ``a`` crashed and ``b`` did not (both run)."""
    s = df[df["scenario"] == scenario]
    ca = s[s["variant"] == a].set_index("seed")["crashed"].astype(bool)
    cb = s[s["variant"] == b].set_index("seed")["crashed"].astype(bool)
    seeds = sorted(set(ca.index) & set(cb.index))
    return [int(k) for k in seeds if ca[k] and not cb[k]]


def _best(cells: pd.DataFrame, scenario: str, kinds: Iterable[str]) -> str | None:
    """The controller of ``kinds`` with the lowest mean on ``scenario`` among those that never
    crashed (and not the oracle).
    """  # noqa: D205
    c = cells[(cells["scenario"] == scenario) & (cells["crashed"] == 0) & (cells["ok"] > 0)]
    c = c[c["variant"].map(kind_of).isin(list(kinds)) & ~c["variant"].isin(NOT_FLYABLE)]
    return None if c.empty else str(c.sort_values("mean").iloc[0]["variant"])


def stress_report(
    stress: pd.DataFrame, reference: pd.DataFrame | None = None, title: str = "stress"
) -> StressReport:
    """The report of a stress sweep's rows (and a reference sweep's), see the module."""
    df = _table(stress)
    cells = group_stats(df, METRIC, ("scenario", "variant"))
    scenarios = sorted(set(df["scenario"]))
    controllers = [c for c in dict.fromkeys(df["variant"])]
    lines = [f"# {title}: where each controller breaks", ""]
    lines += _provenance(df)
    lines += _cells_section(cells, scenarios, controllers)
    counter, counter_lines = _counterparts_section(df, scenarios, controllers)
    lines += counter_lines
    best, best_lines = _best_section(df, cells, scenarios)
    lines += best_lines
    lines += _faults_section(df, scenarios, controllers)
    if reference is not None:
        lines += _reference_section(df, _table(reference), scenarios, controllers)
    return StressReport(lines, cells, counter, best)


def _provenance(df: pd.DataFrame) -> list[str]:
    seeds = sorted({int(s) for s in df["seed"]})
    commits = sorted({str(c) for c in df.get("git_commit", pd.Series(dtype=str)).dropna()})
    return [
        f"{len(df)} runs ({int(df['crashed'].astype(bool).sum())} crashed), seeds "
        f"{seeds[0]}-{seeds[-1]} ({len(seeds)}), commit{'s' if len(commits) > 1 else ''} "
        f"{', '.join(c[:7] for c in commits) or 'unknown'}. Position RMSE in cm after each "
        "scenario's metric start; intervals are 95%.",
        "",
    ]


def _cells_section(cells: pd.DataFrame, scenarios: Sequence[str], ctrls: Sequence[str]) -> list:
    lines = [
        "## Every cell",
        "",
        "Mean RMSE [95% CI] over the ok runs; `✗k`: k runs crashed.",
        "",
        "| scenario | " + " | ".join(ctrls) + " |",
        "|---|" + "---|" * len(ctrls),
    ]
    for s in scenarios:
        row = []
        for c in ctrls:
            g = cells[(cells["scenario"] == s) & (cells["variant"] == c)]
            if g.empty:
                row.append("")
                continue
            r = g.iloc[0]
            text = f"{_cm(r['mean'])} [{_cm(r['ci_low'])}, {_cm(r['ci_high'])}]"
            if r["crashed"]:
                text += f" ✗{int(r['crashed'])}"
            row.append(text)
        lines.append(f"| {s} | " + " | ".join(row) + " |")
    return [*lines, ""]


def _counterparts_section(
    df: pd.DataFrame, scenarios: Sequence[str], ctrls: Sequence[str]
) -> tuple[pd.DataFrame, list[str]]:
    rows = []
    for s in scenarios:
        for c in ctrls:
            frozen = frozen_counterpart(c) if kind_of(c) == "learning" else None
            if frozen is None or frozen not in ctrls:
                continue
            r = _pair(df, s, c, frozen)
            lost = _crashed_where_flew(df, s, c, frozen)
            within = r["pairs"] > 0 and (
                float(r["ratio"]) <= FROZEN_RATIO or float(r["mean_diff"]) <= FROZEN_DIFF_M
            )
            rows.append({"scenario": s, "learner": c, "frozen": frozen, **r,
                         "lost_where_frozen_flew": lost,
                         "within": within and not lost})  # fmt: skip
    out = pd.DataFrame(rows)
    lines = [
        "## Learning against its frozen counterpart",
        "",
        f"Paired on the seeds both flew: ratio learner / frozen (geometric mean) [CI], difference "
        f"in cm [CI]; lost: seeds the learner crashed on where the frozen one flew. Target: no "
        f"such seed, and within {FROZEN_RATIO:g}x or {100 * FROZEN_DIFF_M:g} cm.",
        "",
        "| scenario | learner | frozen | pairs | ratio [CI] | diff cm [CI] | lost | target |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        low, high = 100 * r["diff_ci_low"], 100 * r["diff_ci_high"]
        diff = f"{100 * r['mean_diff']:+.2f} [{low:+.2f}, {high:+.2f}]"
        lost = ", ".join(map(str, r["lost_where_frozen_flew"])) or "none"
        lines.append(
            f"| {r['scenario']} | {r['learner']} | {r['frozen']} | {r['pairs']} | {_ratio(r)} "
            f"| {diff} | {lost} | {'met' if r['within'] else 'missed'} |"
        )
    return out, [*lines, ""]


def _best_section(
    df: pd.DataFrame, cells: pd.DataFrame, scenarios: Sequence[str]
) -> tuple[pd.DataFrame, list[str]]:
    rows = []
    for s in scenarios:
        classic = _best(cells, s, ("classic",))
        learning = _best(cells, s, ("learning",))
        learned = _best(cells, s, ("learned",))
        r = (
            _pair(df, s, learning, classic)
            if classic and learning
            else compare_pair(np.array([]), np.array([]))
        )
        rows.append(
            {"scenario": s, "classic": classic, "learning": learning, "learned": learned, **r}
        )
    out = pd.DataFrame(rows)
    lines = [
        "## The best learning controller against the best without a learned model",
        "",
        "Best: the lowest mean among the controllers that crashed on no seed (the oracle left "
        "out). Ratio learning / classic paired on the seeds [CI]; the best frozen learned model "
        "beside them.",
        "",
        "| scenario | best without learned model | best learning | ratio [CI] "
        "| best frozen learned |",
        "|---|---|---|---|---|",
    ]
    for r in rows:
        mean = {
            k: cells[(cells["scenario"] == r["scenario"]) & (cells["variant"] == r[k])]["mean"]
            for k in ("classic", "learning", "learned")
        }
        name = {k: f"{r[k]} ({_cm(float(m.iloc[0]))})" if r[k] else "none" for k, m in mean.items()}
        lines.append(
            f"| {r['scenario']} | {name['classic']} | {name['learning']} | {_ratio(r)} "
            f"| {name['learned']} |"
        )
    return out, [*lines, ""]


def _faults_section(df: pd.DataFrame, scenarios: Sequence[str], ctrls: Sequence[str]) -> list:
    if "fault_rmse_m" not in df.columns:
        return []
    faulty = [s for s in scenarios if df.loc[df["scenario"] == s, "fault_rmse_m"].notna().any()]
    if not faulty:
        return []
    lines = [
        "## After a fault",
        "",
        f"RMSE from the fault's start to the end, cm, mean [CI] over the runs that flew; settled: "
        f"runs whose error stayed under 5 cm from at most {SETTLE_TARGET_S:g} s after the fault "
        "on, and the median time to that (s).",
        "",
        "| scenario | controller | fault RMSE [CI] | settled | median settle s |",
        "|---|---|---|---|---|",
    ]
    cells = group_stats(df, "fault_rmse_m", ("scenario", "variant"))
    for s in faulty:
        for c in ctrls:
            g = cells[(cells["scenario"] == s) & (cells["variant"] == c)]
            runs = df[(df["scenario"] == s) & (df["variant"] == c)]
            if g.empty or runs.empty:
                continue
            r = g.iloc[0]
            settle = pd.to_numeric(runs["fault_settle_s"], errors="coerce")
            settled = int((settle <= SETTLE_TARGET_S).sum())
            median = float(settle.median()) if settle.notna().any() else math.nan
            lines.append(
                f"| {s} | {c} | {_cm(r['mean'])} [{_cm(r['ci_low'])}, {_cm(r['ci_high'])}] "
                f"| {settled}/{len(runs)} | {'–' if math.isnan(median) else f'{median:.2f}'} |"
            )
    return [*lines, ""]


def _reference_section(
    df: pd.DataFrame, ref: pd.DataFrame, scenarios: Sequence[str], ctrls: Sequence[str]
) -> list:
    lines = [
        "## Against the scenario each was made from",
        "",
        "Per controller, ratio stress / shipped scenario (the `base` it was made from) paired on "
        "the seeds both flew ok [CI], from the reference sweep; `✗k`: k crashed in the stress "
        "scenario.",
        "",
        "| scenario | from | " + " | ".join(ctrls) + " |",
        "|---|---|" + "---|" * len(ctrls),
    ]
    ok_s, ok_r = df[ok_mask(df, METRIC)], ref[ok_mask(ref, METRIC)]
    for s in scenarios:
        base = reference_scenario(s)
        if base is None or base not in set(ref["scenario"]):
            continue
        row = []
        for c in ctrls:
            a = ok_s[(ok_s["scenario"] == s) & (ok_s["variant"] == c)].set_index("seed")[METRIC]
            b = ok_r[(ok_r["scenario"] == base) & (ok_r["variant"] == c)].set_index("seed")[METRIC]
            seeds = sorted(set(a.index) & set(b.index))
            r = compare_pair(a.loc[seeds].to_numpy(float), b.loc[seeds].to_numpy(float))
            crashed = int(
                df[(df["scenario"] == s) & (df["variant"] == c)]["crashed"].astype(bool).sum()
            )
            row.append(_ratio(r) + (f" ✗{crashed}" if crashed else ""))
        lines.append(f"| {s} | {base} | " + " | ".join(row) + " |")
    return [*lines, ""]


def write_stress_report(
    stress_dir: str | Path, out: str | Path, reference_dir: str | Path | None = None
) -> tuple[Path, StressReport]:
    """Read the sweeps, write the page ``out`` (a ``.md`` file), return it and the report."""
    stress = read_results(stress_dir)
    reference = None if reference_dir is None else read_results(reference_dir)
    report = stress_report(stress, reference, Path(out).stem)
    return report.write(out), report
