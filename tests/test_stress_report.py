"""The stress suite's report on made-up sweep rows: counterparts, best, faults, reference."""

from __future__ import annotations

import math

import pandas as pd
import pytest

from mpc_pinn.cli import main
from mpc_pinn.experiments.registry import frozen_counterpart
from mpc_pinn.experiments.stress_report import kind_of, reference_scenario, stress_report

SEEDS = (10, 11, 12, 13)


def _rows(scenario: str, controller: str, rmse_m: float, crashed=(), **extra) -> list[dict]:
    return [
        {"scenario": scenario, "controller": controller, "seed": s, "status": "ok",
         "crashed": s in crashed, "pos_rmse_m": rmse_m * (1 + 0.01 * i), "git_commit": "abc1234",
         **{k: (v[i] if isinstance(v, tuple) else v) for k, v in extra.items()}}
        for i, s in enumerate(SEEDS)
    ]  # fmt: skip


def _stress() -> pd.DataFrame:
    rows = []
    for scen in ("square_delay1", "square_motor_loss"):
        fault = {}
        if scen.endswith("motor_loss"):
            fault = {"fault_rmse_m": 0.04, "fault_settle_s": (1.0, 2.0, 4.0, math.nan)}
        rows += _rows(scen, "pid", 0.030, **fault)
        rows += _rows(scen, "nominal", 0.010, crashed=(12,), **fault)  # lowest, but it crashed
        rows += _rows(scen, "dob", 0.020, **fault)
        rows += _rows(scen, "pinn-offline-dob", 0.010, **fault)
        rows += _rows(scen, "pinn-online-dob", 0.012, crashed=(11,), **fault)
    return pd.DataFrame(rows)


def test_the_registry_and_the_files_name_counterparts_and_origins() -> None:
    assert frozen_counterpart("pinn-online-dob") == "pinn-offline-dob"
    assert frozen_counterpart("pinn-online-kf") == "pinn-offline"
    assert frozen_counterpart("dob") is None and frozen_counterpart("pinn-offline") is None
    assert [kind_of(c) for c in ("pid", "offset-free", "pinn-offline-dob", "pinn-online")] == [
        "classic", "classic", "learned", "learning",
    ]  # fmt: skip
    # delay1_told is made from delay1, which is made from square_real.
    assert reference_scenario("square_delay1_told") == "square_real"
    assert reference_scenario("lemniscate_fine") == "lemniscate_real"
    assert reference_scenario("square_real") is None


def test_the_report_pairs_learners_with_their_frozen_ones_and_names_the_best() -> None:
    reference = pd.DataFrame(
        _rows("square_real", "dob", 0.010) + _rows("square_real", "pinn-online-dob", 0.006)
    )
    report = stress_report(_stress(), reference)
    c = report.counterparts.set_index("scenario").loc["square_delay1"]
    assert c["learner"] == "pinn-online-dob" and c["frozen"] == "pinn-offline-dob"
    assert c["lost_where_frozen_flew"] == [11] and not c["within"]
    assert c["pairs"] == 3 and c["ratio"] == pytest.approx(1.2, rel=1e-9)
    best = report.best.set_index("scenario").loc["square_delay1"]
    # nominal has the lowest mean but crashed on a seed; pinn-online-dob crashed too.
    assert (best["classic"], best["learning"], best["learned"]) == ("dob", None, "pinn-offline-dob")
    text = "\n".join(report.lines)
    assert "| square_delay1 | pinn-online-dob | pinn-offline-dob | 3 | 1.20 [1.20, 1.20]" in text
    assert "| square_motor_loss | pid | 4.00 [4.00, 4.00] | 2/4 | 2.00 |" in text
    # Against the scenario each was made from: dob 2x its square_real RMSE, seed by seed.
    row = "| square_delay1 | square_real | – | – ✗1 | 2.00 [2.00, 2.00] | – | 2.00 [2.00, 2.00] ✗1"
    assert row in text


def test_the_command_writes_the_page_and_refuses_an_out_that_is_no_page(tmp_path, capsys) -> None:
    from mpc_pinn.experiments.sweep import ResultTable

    folder = tmp_path / "stress"
    df = _stress()
    df["task_id"] = [f"t{i}" for i in range(len(df))]
    ResultTable(folder).append(df.to_dict("records"))
    assert main(["stress-report", str(folder), "--out", str(tmp_path / "stress.md")]) == 0
    page = (tmp_path / "stress.md").read_text()
    assert page.startswith("# stress: where each controller breaks")
    assert "## After a fault" in page and "Against the scenario" not in page
    assert main(["stress-report", str(folder), "--out", str(tmp_path / "stress.txt")]) == 2
    assert "--out must name a .md file, got" in capsys.readouterr().err
