"""Results pages: made from a sweep folder, stamped, and remade byte for byte from their CSV."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from mpc_pinn.cli import main
from mpc_pinn.errors import ConfigError
from mpc_pinn.experiments.results_pages import (
    COLUMNS,
    MAGIC,
    load_source,
    seed_ranges,
    write_pages,
)
from mpc_pinn.experiments.stats import group_stats
from mpc_pinn.experiments.sweep import ResultTable

COMMIT = "0123456789abcdef0123456789abcdef01234567"
COMMAND = ["mpc-pinn", "sweep", "square_wind", "lemniscate_wind", "--seeds", "10-15",
           "--controllers", "nominal,dob,pid", "--out", "/somewhere/s6"]  # fmt: skip
SEEDS = list(range(10, 16))


def _sweep(folder: Path, planned_extra: int = 0) -> Path:
    """A sweep folder as ``mpc-pinn sweep`` leaves it, with known RMSEs (m).

    dob is 2 cm better than nominal on every seed (beyond noise); pid differs from nominal by
    ± 0.1 cm alternating (within noise); one pid run crashed and one failed on square_wind.
    """
    rng = np.random.default_rng(0)
    rows = []
    for scenario in ("square_wind", "lemniscate_wind"):
        for seed in SEEDS:
            base = 0.03 + 0.005 * rng.random()
            values = {"nominal": base, "dob": base - 0.02, "pid": base + 0.001 * (-1) ** seed}
            for controller, rmse in values.items():
                row = {"task_id": f"{scenario}-{controller}-{seed}", "scenario": scenario,
                       "controller": controller, "variant": controller, "seed": seed,
                       "status": "ok", "crashed": False, "pos_rmse_m": rmse,
                       "git_commit": COMMIT, "git_dirty": False, "wall_time_s": 1.0}  # fmt: skip
                if scenario == "square_wind" and controller == "pid" and seed == 10:
                    row |= {"crashed": True, "pos_rmse_m": 0.5}
                if scenario == "square_wind" and controller == "pid" and seed == 11:
                    row |= {"status": "error", "crashed": None, "pos_rmse_m": np.nan}
                rows.append(row)
    table = ResultTable(folder)
    table.append(rows[: len(rows) // 2])  # two parts, as a sweep that ran leaves them
    table.append(rows[len(rows) // 2 :])
    grid = {"scenarios": ["square_wind", "lemniscate_wind"],
            "controllers": ["nominal", "dob", "pid"], "seeds": SEEDS, "fixed": {}, "swept": {},
            "duration_s": None, "realtime": False}  # fmt: skip
    tasks = [{"task_id": r["task_id"]} for r in rows] + [{}] * planned_extra
    (folder / "grid.json").write_text(json.dumps({"grid": grid, "tasks": tasks}))
    prov = {"package_version": "0.1.0", "git_commit": COMMIT, "git_dirty": False,
            "python": "3.11.7", "packages": {"numpy": "2.4.6", "torch": "2.13.0+cpu"},
            "host": {"platform": "Linux-x", "machine": "x86_64", "cpu_count": 2},
            "created": "2026-12-23T14:41:03+00:00", "command": COMMAND, "scheduler": None,
            "workers": 2}  # fmt: skip
    (folder / "provenance.json").write_text(json.dumps(prov))
    return folder


def test_a_page_carries_its_stamp_its_tables_and_its_verdicts(tmp_path: Path) -> None:
    (page,) = write_pages([_sweep(tmp_path / "s6")], tmp_path / "pages", "nominal", ("dob",))
    text = page.markdown.read_text()
    assert page.markdown.name == "s6.md" and page.table.name == "s6.csv"
    assert (page.runs, page.planned) == (36, 36)
    # The stamp: the sweep's own command, commit, date, versions and seeds.
    assert "`mpc-pinn sweep square_wind lemniscate_wind --seeds 10-15" in text
    assert f"`{COMMIT}` (clean)" in text and f"`{COMMIT} (clean)`: 36" in text
    assert "2026-12-23T14:41:03+00:00" in text and "torch 2.13.0+cpu" in text
    assert "| seeds | 10-15 |" in text
    assert "36 of 36 planned (complete): 1 crashed, 1 failed" in text
    assert "deterministic" in text
    # The group table's numbers are the statistics module's, in cm.
    groups = group_stats(load_source(tmp_path / "s6").runs)
    row = groups.loc[(groups.scenario == "lemniscate_wind") & (groups.variant == "dob")].iloc[0]
    assert f"| lemniscate_wind | dob | 6 | 6 | 0 | 0 | {100 * row['mean']:.2f} ± " in text
    assert "| square_wind | pid | 6 | 4 | 1 | 1 |" in text
    # The verdicts: dob beyond noise, pid within it; and the command that remakes the page.
    assert "Significantly lower than nominal: dob on lemniscate_wind, dob on square_wind." in text
    assert "Within noise (the difference CI holds 0): pid on lemniscate_wind, pid on" in text
    remake = f"mpc-pinn results {tmp_path / 'pages' / 's6.csv'} --out {tmp_path / 'pages'}"
    assert remake + " --baseline nominal --also dob" in text
    # The overview lists the controllers in the grid's order, not the table's.
    order = [ln.split(" | ")[0] for ln in text.splitlines() if ln.startswith("| ")]
    start = order.index("| variant")
    assert order[start + 1 : start + 4] == ["| nominal", "| dob", "| pid"]


def test_the_page_made_from_its_csv_is_the_page_made_from_the_sweep(tmp_path: Path) -> None:
    out = tmp_path / "pages"
    (first,) = write_pages([_sweep(tmp_path / "s6")], out, "dob", ("nominal",))
    md, csv = first.markdown.read_text(), first.table.read_text()
    (again,) = write_pages([first.table], out, "dob", ("nominal",))
    assert again.markdown.read_text() == md and again.table.read_text() == csv
    # The CSV is the compact per-run table: its columns only, every value exact.
    lines = csv.splitlines()
    assert lines[0] == MAGIC and lines[6] == ",".join(COLUMNS)
    swept = load_source(tmp_path / "s6").runs
    back = load_source(first.table).runs
    assert list(back.columns) == list(COLUMNS) and len(back) == 36
    assert np.array_equal(back["pos_rmse_m"], swept["pos_rmse_m"], equal_nan=True)
    assert len(csv) < 4000  # small enough to keep in git beside its page


def test_an_unfinished_sweep_is_marked_incomplete(tmp_path: Path) -> None:
    (page,) = write_pages([_sweep(tmp_path / "s6", planned_extra=4)], tmp_path / "p")
    assert "36 of 40 planned (**incomplete**)" in page.markdown.read_text()


def test_bad_sources_and_baselines_are_refused_and_write_nothing(tmp_path: Path) -> None:
    folder = _sweep(tmp_path / "s6")
    out = tmp_path / "pages"
    with pytest.raises(ConfigError, match="oracle"):
        write_pages([folder], out, "oracle")
    with pytest.raises(ConfigError, match="page 's6'"):
        write_pages([folder, folder], out)
    (folder / "grid.json").unlink()
    with pytest.raises(ConfigError, match=r"no grid\.json"):
        write_pages([folder], out)
    foreign = tmp_path / "foreign.csv"
    foreign.write_text("scenario,seed\nsquare_wind,1\n")
    with pytest.raises(ConfigError, match="not a results page"):
        write_pages([foreign], out)
    with pytest.raises(ConfigError, match="neither a sweep folder"):
        write_pages([tmp_path / "missing"], out)
    assert not out.exists()


def test_the_command_line_writes_the_pages_and_says_where(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    folder = _sweep(tmp_path / "s6")
    out = tmp_path / "pages"
    assert main(["results", str(folder), "--out", str(out), "--also", "dob", "-q"]) == 0
    assert f"wrote {out / 's6.md'} and s6.csv (36 of 36 runs)" in capsys.readouterr().out
    assert main(["results", str(out / "s6.csv"), "--out", str(out), "--baseline", "pdi"]) == 2
    assert "pdi" in capsys.readouterr().err


def test_seed_ranges_spell_seeds_as_the_seeds_option_does() -> None:
    assert seed_ranges([12, 10, 11, 15, 17, 16]) == "10-12,15-17"
    assert seed_ranges([3]) == "3" and seed_ranges([]) == "–"
