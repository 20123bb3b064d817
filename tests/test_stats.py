"""Sweep statistics and report on hand-built results tables (no simulation)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from mpc_pinn.errors import ConfigError
from mpc_pinn.experiments.stats import (
    BOOTSTRAP_SEED,
    CONFIDENCE,
    N_RESAMPLES,
    group_stats,
    paired,
)
from mpc_pinn.experiments.sweep_report import report

BASE = np.array([0.030, 0.032, 0.028, 0.035, 0.031, 0.029, 0.033, 0.030])  # nominal, m
# dob: clearly lower, except seed 7 (so the win rate is 7/8).
DOB = np.array([0.018, 0.020, 0.017, 0.022, 0.019, 0.018, 0.021, 0.034])
# same: the baseline plus noise, no real difference (p about 0.3: not significant at 5 %).
SAME = BASE + np.array([2.5, -1.5, 1.5, -0.5, 2.0, -1.0, 1.0, 0.0]) * 1e-3


def _row(scenario: str, variant: str, seed: int, rmse: float, **kw: object) -> dict:
    status = kw.pop("status", "ok")
    row = {
        "task_id": f"{scenario}-{variant}-{seed}",
        "scenario": scenario,
        "controller": variant.split()[0],
        "variant": variant,
        "seed": seed,
        "settings": json.dumps({}),
        "status": status,
        "error": "" if status == "ok" else "boom",
        "crashed": False,
        "pos_rmse_m": rmse,
        "pos_max_m": 2 * rmse,
        "realtime_factor": 3.0,
        "wall_time_s": 1.0,
    }
    return row | kw


def table() -> pd.DataFrame:
    rows = [_row("A", "nominal", s, v) for s, v in enumerate(BASE)]
    rows += [_row("A", "dob", s, v) for s, v in enumerate(DOB)]
    rows += [_row("A", "same", s, v) for s, v in enumerate(SAME)]
    rows += [
        # dob crashed on seed 8 with a huge error: counted, never averaged, never paired.
        _row("A", "dob", 8, 5.0, crashed=True),
        _row("A", "nominal", 8, 0.031),
        # the baseline failed on seed 9: dob's seed 9 has no partner.
        _row("A", "nominal", 9, np.nan, status="error"),
        _row("A", "dob", 9, 0.001),
        # a seed only "same" flew.
        _row("A", "same", 10, 0.5),
        # scenario B: same seeds, other values; pairing across scenarios would show.
        _row("B", "nominal", 0, 1.0),
        _row("B", "nominal", 1, 1.2),
        _row("B", "dob", 0, 0.5),
        _row("B", "dob", 1, 0.7),
        # scenario C has no baseline at all.
        _row("C", "dob", 0, 0.02),
        _row("C", "dob", 1, 0.02),
    ]
    return pd.DataFrame(rows)


def _boot(x: np.ndarray, method: str = "BCa") -> tuple[float, float]:
    ci = stats.bootstrap(
        (x,), np.mean, n_resamples=N_RESAMPLES, confidence_level=CONFIDENCE, method=method,
        rng=np.random.default_rng(BOOTSTRAP_SEED),
    ).confidence_interval  # fmt: skip
    return ci.low, ci.high


def _one(df: pd.DataFrame, **key: str) -> pd.Series:
    sel = np.logical_and.reduce([df[k] == v for k, v in key.items()])
    assert sel.sum() == 1, key
    return df.loc[sel].iloc[0]


def test_group_stats_matches_numpy_and_scipy_bootstrap() -> None:
    g = group_stats(table())
    assert list(g[["scenario", "variant"]].itertuples(index=False, name=None)) == [
        ("A", "dob"), ("A", "nominal"), ("A", "same"), ("B", "dob"), ("B", "nominal"),
        ("C", "dob"),
    ]  # fmt: skip
    nom = _one(g, scenario="A", variant="nominal")
    x = np.append(BASE, 0.031)
    assert nom["mean"] == pytest.approx(x.mean(), rel=1e-12)
    assert nom["sd"] == pytest.approx(x.std(ddof=1), rel=1e-12)
    assert nom["median"] == pytest.approx(np.median(x), rel=1e-12)
    assert (nom["ci_low"], nom["ci_high"]) == pytest.approx(_boot(x), rel=1e-12)
    assert nom["ci_method"] == "BCa"
    assert nom["ci_low"] < nom["mean"] < nom["ci_high"]


def test_crashes_and_errors_are_counted_not_averaged() -> None:
    g = group_stats(table())
    dob = _one(g, scenario="A", variant="dob")
    assert (dob["runs"], dob["ok"], dob["crashed"], dob["errors"]) == (10, 9, 1, 0)
    x = np.append(DOB, 0.001)  # without the crashed 5.0 m
    assert dob["mean"] == pytest.approx(x.mean(), rel=1e-12)
    assert (dob["ci_low"], dob["ci_high"]) == pytest.approx(_boot(x), rel=1e-12)
    nom = _one(g, scenario="A", variant="nominal")
    assert (nom["runs"], nom["ok"], nom["crashed"], nom["errors"]) == (10, 9, 0, 1)
    assert np.isfinite(nom["mean"])  # the error's NaN is not in it


def test_degenerate_and_tiny_samples() -> None:
    g = group_stats(table())
    c = _one(g, scenario="C", variant="dob")  # all values equal: BCa undefined
    assert c["ci_method"] == "percentile"
    assert (c["ci_low"], c["ci_high"]) == pytest.approx((0.02, 0.02))
    df = pd.DataFrame([_row("D", "x", 0, 0.1), _row("D", "y", 0, np.nan, status="error")])
    one = group_stats(df)
    x = _one(one, variant="x")
    assert x["mean"] == 0.1 and np.isnan(x["sd"]) and np.isnan(x["ci_low"])
    y = _one(one, variant="y")
    assert (y["ok"], y["errors"]) == (0, 1) and np.isnan(y["mean"])


def test_deterministic_whatever_the_row_order() -> None:
    df = table()
    shuffled = df.sample(frac=1.0, random_state=3).reset_index(drop=True)
    pd.testing.assert_frame_equal(group_stats(df), group_stats(shuffled))
    pd.testing.assert_frame_equal(paired(df), paired(shuffled))


def test_paired_matches_ttest_rel_on_common_ok_seeds() -> None:
    p = paired(table())
    assert list(p[["scenario", "variant"]].itertuples(index=False, name=None)) == [
        ("A", "dob"), ("A", "same"), ("B", "dob"), ("C", "dob"),
    ]  # fmt: skip
    dob = _one(p, scenario="A", variant="dob")
    assert dob["pairs"] == 8  # seeds 0-7: seed 8 crashed, seed 9's baseline failed
    t = stats.ttest_rel(DOB, BASE)
    ci = t.confidence_interval(CONFIDENCE)
    assert dob["mean_diff"] == pytest.approx(np.mean(DOB - BASE), rel=1e-12)
    assert (dob["diff_ci_low"], dob["diff_ci_high"]) == pytest.approx((ci.low, ci.high))
    assert dob["p_value"] == pytest.approx(t.pvalue, rel=1e-9)
    r = DOB / BASE
    assert dob["ratio"] == pytest.approx(stats.gmean(r), rel=1e-12)
    ci = np.exp(_boot(np.log(r)))  # the CI of the mean log-ratio, back to a ratio
    assert (dob["ratio_ci_low"], dob["ratio_ci_high"]) == pytest.approx(tuple(ci), rel=1e-12)
    back = _one(paired(table(), baseline="dob"), scenario="A", variant="nominal")
    assert back["ratio"] == pytest.approx(1 / dob["ratio"], rel=1e-12)  # symmetric
    assert dob["win_rate"] == pytest.approx(7 / 8)
    assert dob["significant"] and dob["diff_ci_high"] < 0

    same = _one(p, scenario="A", variant="same")
    assert same["pairs"] == 8  # seed 10 has no baseline
    t = stats.ttest_rel(SAME, BASE)
    assert same["p_value"] == pytest.approx(t.pvalue, rel=1e-9)
    assert 0.1 < same["p_value"] < 0.5
    assert same["diff_ci_low"] < 0 < same["diff_ci_high"]
    assert not same["significant"]
    assert same["win_rate"] == pytest.approx(3 / 8)  # a tie (seed 7) is not a win

    b = _one(p, scenario="B", variant="dob")  # paired within B only
    assert b["pairs"] == 2 and b["mean_diff"] == pytest.approx(-0.5)
    assert b["win_rate"] == 1.0
    c = _one(p, scenario="C", variant="dob")
    assert c["pairs"] == 0 and np.isnan(c["mean_diff"]) and not c["significant"]


def test_paired_other_baseline() -> None:
    p = paired(table(), baseline="dob")
    nom = _one(p, scenario="A", variant="nominal")
    assert nom["baseline"] == "dob"
    assert nom["pairs"] == 8  # seed 8: dob crashed; seed 9: nominal failed
    assert nom["mean_diff"] == pytest.approx(np.mean(BASE - DOB), rel=1e-12)
    assert nom["win_rate"] == pytest.approx(1 / 8)


def test_bad_input_is_refused() -> None:
    df = table()
    with pytest.raises(ConfigError, match="'pid'"):
        paired(df, baseline="pid")
    with pytest.raises(ConfigError, match="'pos_p99_m'"):
        group_stats(df, metric="pos_p99_m")
    with pytest.raises(ConfigError, match="'lost'"):
        group_stats(df.assign(status=df["status"].where(df.index > 0, "lost")))
    with pytest.raises(ConfigError, match="2 times"):
        paired(pd.concat([df, df.iloc[[0]]]))
    with pytest.raises(ConfigError, match="'variant'"):
        paired(df, by=("scenario", "variant"))


def _write(tmp_path: Path, df: pd.DataFrame) -> Path:
    (tmp_path / "results").mkdir()
    df.to_parquet(tmp_path / "results" / "part-00000.parquet")
    return tmp_path


def test_report_writes_markdown_and_figures(tmp_path: Path) -> None:
    out = _write(tmp_path, table())
    lines, md = report(out, baseline="nominal", others=("dob",))
    assert md == out / "report.md" and md.is_file()
    for name in ("rmse_A", "rmse_B", "rmse_C", "paired_nominal_A", "paired_nominal_B",
                 "paired_dob_A", "paired_dob_B"):  # fmt: skip
        assert (out / f"{name}.png").stat().st_size > 1000, name
    assert not (out / "paired_nominal_C.png").exists()  # C has no pairs

    text = "\n".join(lines)
    x = 100 * np.append(DOB, 0.001)  # cm, without the crash
    ci = 100 * np.asarray(_boot(x / 100))
    assert (
        f"| A | dob | 10 | 9 | 1 | 0 | {x.mean():.2f} ± {x.std(ddof=1):.2f} | "
        f"{np.median(x):.2f} | [{ci[0]:.2f}, {ci[1]:.2f}] |"
    ) in lines
    t = stats.ttest_rel(DOB, BASE).confidence_interval(CONFIDENCE)
    diff = f"{100 * np.mean(DOB - BASE):+.2f} [{100 * t.low:+.2f}, {100 * t.high:+.2f}]"
    dob_row = next(ln for ln in lines if ln.startswith("| A | dob | 8 |"))
    assert diff in dob_row and f"{stats.gmean(DOB / BASE):.2f} [" in dob_row
    assert "88% (7/8)" in dob_row and dob_row.endswith(r"| \*\* |")  # survives BH, escaped
    wide = next(ln for ln in lines if ln.startswith("| dob | "))  # the overview's row
    mark = r"\*\*"  # escaped: two bare ** in one cell would be emphasis
    assert (
        wide.split(" | ")[1]
        == f"{x.mean():.2f} [{ci[0]:.2f}, {ci[1]:.2f}]<br>Δnominal {diff}{mark}"
    )
    same_row = next(ln for ln in lines if ln.startswith("| A | same | 8 |"))
    assert same_row.endswith("|  |")
    assert "## Paired against nominal" in text and "## Paired against dob" in text
    assert "Significantly lower than nominal: dob on A, dob on B." in text
    assert "Within noise (the difference CI holds 0): same on A." in text
    assert "Too few pairs for a CI (< 2): dob on C." in text

    written = md.read_text()
    assert text in written and "![RMSE per variant](rmse_A.png)" in written
    assert "![paired against dob](paired_dob_A.png)" in written
    pd.testing.assert_frame_equal(pd.read_csv(out / "stats_paired_dob.csv"),
                                  paired(table(), "dob"), check_dtype=False)  # fmt: skip
    assert len(pd.read_csv(out / "stats_groups.csv")) == len(group_stats(table()))


def test_report_without_results_table(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="no results table"):
        report(tmp_path)
    (tmp_path / "results").mkdir()
    with pytest.raises(ConfigError, match="no results table"):
        report(tmp_path)


def test_report_refuses_a_missing_baseline_before_writing(tmp_path: Path) -> None:
    out = _write(tmp_path, table())
    with pytest.raises(ConfigError, match="'oracle'"):
        report(out, others=("oracle",))
    assert not (out / "report.md").exists()


def test_variant_identical_to_baseline_is_within_noise() -> None:
    # A swept setting that changes nothing: every difference exactly 0, the t-test degenerate.
    df = pd.DataFrame(
        [_row("A", v, s, x) for v in ("nominal", "nominal k=1") for s, x in enumerate(BASE)]
    )
    p = _one(paired(df), variant="nominal k=1")
    assert p["pairs"] == 8 and p["mean_diff"] == 0.0 and p["ratio"] == 1.0
    assert not p["significant"] and p["win_rate"] == 0.0


def test_q_values_are_benjamini_hochberg_over_the_table() -> None:
    p = paired(table())
    tested = p["p_value"].notna()
    assert tested.sum() == 3  # C/dob has no pairs and no p-value
    q = stats.false_discovery_control(p.loc[tested, "p_value"].to_numpy())
    assert p.loc[tested, "q_value"].to_numpy() == pytest.approx(q, rel=1e-12)
    assert (p.loc[tested, "q_value"] >= p.loc[tested, "p_value"]).all()
    assert np.isnan(_one(p, scenario="C", variant="dob")["q_value"])
    assert list(p["significant_fdr"]) == list(p["q_value"] < 0.05)


def test_small_differences_keep_three_decimals() -> None:
    from mpc_pinn.experiments.sweep_report import _diff

    assert _diff(0.004, 0.001, 0.007) == "+0.004 [+0.001, +0.007]"  # not "+0.00 [+0.00, +0.00]"
    assert _diff(-0.43, -0.77, -0.08) == "-0.43 [-0.77, -0.08]"
    assert _diff(float("nan"), float("nan"), float("nan")) == "–"
