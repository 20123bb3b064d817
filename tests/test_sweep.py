"""Sweeps: the grid, Dask against in-process, results on disk as they finish, resume, failures."""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import pandas as pd
import pytest

from mpc_pinn.errors import ConfigError
from mpc_pinn.experiments.sweep import (
    ResultTable,
    Task,
    expand_grid,
    parse_sweep_sets,
    sweep,
    values_of,
    wall_clock_columns,
)

DET = {"mpc.osqp.time_limit_s": 0.0}  # deterministic MPCs: no wall-clock limit on the QP


def _grid() -> list[Task]:
    return expand_grid(["square_wind"], ["pid", "nominal"], [0, 1], fixed=DET, duration_s=1.0)


def test_grid_sweeps_a_key_only_for_the_controllers_that_have_it() -> None:
    tasks = expand_grid(
        ["square_wind", "lemniscate_wind"], ["pid", "dob"], [3, 4],
        {"observer.gain": [0.5, 0.9]}, DET,
    )  # fmt: skip
    assert len(tasks) == 2 * 2 * (1 + 2)  # pid once per seed, dob once per gain
    assert [t.variant for t in tasks[:3]] == [
        "pid", "dob observer.gain=0.5", "dob observer.gain=0.9",
    ]  # fmt: skip
    assert dict(tasks[1].overrides) == {"mpc.osqp.time_limit_s": 0.0, "observer.gain": 0.5}
    assert dict(tasks[0].overrides) == {}  # the PID has neither key
    assert len({t.task_id for t in tasks}) == len(tasks)
    assert json.loads(tasks[2].settings_json) == {"observer.gain": 0.9}


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: expand_grid(["square_wind"], ["pdi"], [0]), "pdi"),
        (lambda: expand_grid(["square_wind"], ["pid"], [0], {"observer.gain": [1]}), "gain"),
        (lambda: expand_grid(["square_wind"], ["dob"], [0, 0]), "distinct"),
        (lambda: expand_grid(["square_wind"], ["dob"], [0], {"observer.gain": []}), "no values"),
        (
            lambda: expand_grid(["square_wind"], ["dob"], [0], {"observer.gain": [0.5, 0.5]}),
            "twice",
        ),
        (
            lambda: expand_grid(["square_wind"], ["dob"], [0], {"observer.gain": ["abc"]}),
            "observer.gain",
        ),
    ],
)
def test_bad_grids_are_refused_before_any_flight(call: Any, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        call()


def test_set_values_split_at_top_level_commas() -> None:
    assert values_of("0.1,0.5") == [0.1, 0.5]
    assert values_of("[1, 2, 3],[4, 5, 6]") == [[1, 2, 3], [4, 5, 6]]
    assert values_of("process") == ["process"]
    fixed, swept = parse_sweep_sets(["mpc.horizon=25", "observer.gain=0.3,0.9"])
    assert fixed == {"mpc.horizon": 25} and swept == {"observer.gain": [0.3, 0.9]}
    with pytest.raises(ConfigError, match="twice"):
        parse_sweep_sets(["mpc.horizon=25", "mpc.horizon=30"])


def test_dask_cluster_gives_the_rows_of_the_same_tasks_run_in_process(tmp_path: Path) -> None:
    tasks = _grid()
    local = sweep(tasks, tmp_path / "local", workers=0)
    dask = sweep(tasks, tmp_path / "dask", workers=2)
    # Every column but those that time the run on the wall clock.
    timed = wall_clock_columns(local.columns)
    assert {"step_ms_p99", "qp_ms_p50", "task_wall_s", "estimate_ms_p50", "control_ms_p99",
            "observe_ms_p50"} <= set(timed)  # fmt: skip
    assert not {"pos_rmse_m", "sim_time_s", "qp_iter_max"} & set(timed)
    a = local.drop(columns=timed).sort_values("task_id").reset_index(drop=True)
    b = dask.drop(columns=timed)[a.columns].sort_values("task_id").reset_index(drop=True)
    pd.testing.assert_frame_equal(a, b)
    assert set(a["status"]) == {"ok"} and len(a) == 4
    # The hash is of the run's inputs (code, scenario with its seed, settings), equal in-process
    # and on Dask (the frames above), not of the process or the command line.
    assert a["provenance_hash"].nunique() == len(a)
    # Two controllers of one settings class (nominal, oracle) on one run differ in the hash.
    pair = expand_grid(["square_wind"], ["nominal", "oracle"], [0], fixed=DET, duration_s=0.5)
    rows = sweep(pair, tmp_path / "pair", workers=0)
    assert rows["provenance_hash"].nunique() == 2
    assert (tmp_path / "dask" / "grid.json").is_file()
    assert (tmp_path / "dask" / "provenance.json").is_file()


def test_an_interrupted_sweep_keeps_its_rows_and_resumes_without_redoing_them(
    tmp_path: Path,
) -> None:
    tasks = _grid()
    out = tmp_path / "sw"

    def stop_after_two(done: int, total: int, row: dict[str, Any]) -> None:
        if done == 2:
            raise KeyboardInterrupt  # as Ctrl-C between two runs

    with pytest.raises(KeyboardInterrupt):
        sweep(tasks, out, workers=0, progress=stop_after_two)
    kept = ResultTable(out).read()
    assert len(kept) == 2  # written at once, not at the end
    with pytest.raises(ConfigError, match=r"already holds 2 finished run\(s\): resume that sweep"):
        sweep(tasks, out, workers=0)
    ran: list[str] = []
    table = sweep(tasks, out, workers=0, resume=True,
                  progress=lambda d, n, row: ran.append(row["task_id"]))  # fmt: skip
    assert set(ran) == {t.task_id for t in tasks} - set(kept["task_id"])
    assert sorted(table["task_id"]) == sorted(t.task_id for t in tasks)


@pytest.mark.parametrize("workers", [0, 1])
def test_a_failing_task_is_a_row_and_the_rest_complete(tmp_path: Path, workers: int) -> None:
    tasks = [Task("no_such_scenario", "pid", 0, duration_s=1.0), *_grid()[:2]]
    table = sweep(tasks, tmp_path / "sw", workers=workers)
    bad = table[table["status"] == "error"]
    assert len(bad) == 1 and "no_such_scenario" in bad["error"].iloc[0]
    assert (table["status"] == "ok").sum() == 2


def test_a_sweep_of_failed_runs_only_is_reported(tmp_path: Path) -> None:
    from mpc_pinn.experiments.sweep_report import report

    tasks = [Task("no_such_scenario", c, 0, duration_s=1.0) for c in ("pid", "nominal")]
    sweep(tasks, tmp_path / "sw", workers=0)
    lines, _ = report(tmp_path / "sw", "nominal")
    assert "| no_such_scenario | pid | 1 | 0 | 0 | 1 |" in "\n".join(lines)


def test_part_files_are_never_replaced(tmp_path: Path) -> None:
    table = ResultTable(tmp_path)
    first = table.append([{"task_id": "a", "status": "ok"}])
    second = table.append([{"task_id": "b", "status": "ok"}])
    first.unlink()  # a part gone: the next must not take the name of the one still there
    third = table.append([{"task_id": "c", "status": "ok"}])
    assert third not in (first, second) and second.is_file()
    assert sorted(table.read()["task_id"]) == ["b", "c"]
    (table.folder / "part-00009.parquet").write_text("not parquet")
    with pytest.raises(ConfigError, match=r"part-00009\.parquet"):
        table.read()


def test_edited_scenario_file_or_shared_name_is_refused(tmp_path: Path) -> None:
    import shutil

    from mpc_pinn.world.catalog import shipped_scenarios

    mine = tmp_path / "mine.toml"
    shutil.copyfile(str(shipped_scenarios()["square_wind"]), mine)
    before = expand_grid([str(mine)], ["pid"], [0], duration_s=1.0)
    assert Path(before[0].scenario).is_absolute()
    mine.write_text(mine.read_text() + "\n# edited\n")
    after = expand_grid([str(mine)], ["pid"], [0], duration_s=1.0)
    assert before[0].task_id != after[0].task_id  # --resume would refuse the changed grid
    other = tmp_path / "sub" / "square_wind.toml"
    other.parent.mkdir()
    shutil.copyfile(mine, other)
    with pytest.raises(ConfigError, match="share the name 'square_wind'"):
        expand_grid(["square_wind", str(other)], ["pid"], [0])
    with pytest.raises(
        ConfigError, match="workers sizes a local cluster: it cannot go with a scheduler"
    ):
        sweep(before, tmp_path / "sw", scheduler="tcp://127.0.0.1:1", workers=1)


def test_cli_sweep_killed_mid_way_resumes_and_redoes_nothing(tmp_path: Path) -> None:
    import os
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "sw"
    argv = [sys.executable, "-m", "mpc_pinn.cli", "sweep", "square_wind", "--controllers",
            "pid,nominal", "--seeds", "0-3", "--duration", "1", "--workers", "0",
            "--set", "mpc.osqp.time_limit_s=0", "--out", str(out), "--quiet"]  # fmt: skip
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while len(ResultTable(out).parts()) < 2 and time.monotonic() < deadline:
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    kept = ResultTable(out).read()
    assert 2 <= len(kept) < 8  # killed with some runs done and some not
    done = subprocess.run([*argv, "--resume"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    table = ResultTable(out).read()
    raw = ResultTable(out).raw()  # every row written, superseded ones included
    assert len(raw) == 8 and raw["task_id"].is_unique  # nothing ran twice
    # The rows from before the kill are untouched (same part files, same numbers).
    merged = table.set_index("task_id").loc[kept["task_id"], "pos_rmse_m"].to_numpy()
    assert (merged == kept["pos_rmse_m"].to_numpy()).all()
    assert "Paired against nominal" in done.stdout and (out / "report.md").is_file()


def test_resume_refuses_a_different_grid_and_reports_read_every_part(tmp_path: Path) -> None:
    from mpc_pinn.experiments.sweep_report import report

    out = tmp_path / "sw"
    # The first part holds only a failed run: its columns are not those of the later parts.
    tasks = [Task("no_such_scenario", "nominal", 0, duration_s=1.0), *_grid()]
    sweep(tasks, out, workers=0, flush_every=1)
    assert len(ResultTable(out).parts()) == 1  # one part per row, merged when the sweep ended
    with pytest.raises(ConfigError, match="grid differs"):
        sweep(_grid()[:2], out, workers=0, resume=True)
    lines, path = report(out, "nominal")
    text = "\n".join(lines)
    assert path.is_file() and "| square_wind | pid |" in text and "errors" in text


def test_retry_errors_reruns_only_the_failed_runs_and_the_new_row_wins(tmp_path: Path) -> None:
    import shutil

    from mpc_pinn.world.catalog import shipped_scenarios

    late = tmp_path / "late.toml"  # missing at first: its run fails, then it is put in place
    tasks = [Task(str(late), "pid", 0, duration_s=1.0), *_grid()[:2]]
    out = tmp_path / "sw"
    first = sweep(tasks, out, workers=0)
    assert sorted(first["status"]) == ["error", "ok", "ok"]
    with pytest.raises(
        ConfigError, match="retry_errors reruns the failed runs of a sweep: it needs resume"
    ):
        sweep(tasks, out, workers=0, retry_errors=True)
    shutil.copyfile(str(shipped_scenarios()["square_wind"]), late)
    ran: list[str] = []
    again = sweep(tasks, out, workers=0, resume=True,
                  progress=lambda d, n, row: ran.append(row["task_id"]))  # fmt: skip
    assert ran == []  # a plain resume counts a failed run as finished
    again = sweep(tasks, out, workers=0, resume=True, retry_errors=True,
                  progress=lambda d, n, row: ran.append(row["task_id"]))  # fmt: skip
    assert ran == [tasks[0].task_id]
    assert len(ResultTable(out).raw()) == 4  # the failed row stays on disk, superseded
    assert len(again) == 3 and set(again["status"]) == {"ok"} and again["task_id"].is_unique
    ok = first[first["status"] == "ok"].set_index("task_id")["pos_rmse_m"]
    assert (again.set_index("task_id").loc[ok.index, "pos_rmse_m"] == ok).all()


def test_a_fresh_grid_in_a_folder_without_rows_rewrites_grid_json(tmp_path: Path) -> None:
    out = tmp_path / "sw"
    out.mkdir()
    (out / "grid.json").write_text(json.dumps({"grid": {}, "tasks": [{"task_id": "stale"}]}))
    tasks = _grid()[:1]
    sweep(tasks, out, workers=0)
    ids = [t["task_id"] for t in json.loads((out / "grid.json").read_text())["tasks"]]
    assert ids == [tasks[0].task_id]


def test_variant_labels_spell_values_as_set_takes_them() -> None:
    tasks = expand_grid(["square_wind"], ["dob"], [0], {"estimator_model": [False, True]})
    assert [t.variant for t in tasks] == ["dob estimator_model=false", "dob estimator_model=true"]


def test_a_dask_sweep_closes_quietly_and_says_each_run_once(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, capfd: pytest.CaptureFixture[str]
) -> None:
    import dask

    # A worker slower to exit than the 4 s a nanny waits by default before it kills it and
    # warns: as one that has loaded torch is on a busy machine.
    slow_exit = tmp_path / "slow_exit.py"
    slow_exit.write_text("import atexit, time\n\natexit.register(time.sleep, 6.0)\n")
    # An iteration cap of 5 makes every QP of the nominal MPC fail: a fallback every step.
    tasks = expand_grid(["square_wind"], ["nominal"], [0], fixed={**DET, "mpc.osqp.max_iter": 5},
                        duration_s=1.0)  # fmt: skip
    with (
        dask.config.set({"distributed.worker.preload": [str(slow_exit)]}),
        caplog.at_level(logging.INFO, logger="mpc_pinn"),
    ):
        rows = sweep(tasks, tmp_path / "sweep", workers=1)
    assert rows["fallbacks"].tolist() == [48]
    err = capfd.readouterr().err
    assert "still alive" not in err and "still alive" not in caplog.text
    # The worker's records reach this process's handlers (above a progress bar), not the
    # terminal from the worker: one warning for the run, and at INFO its first fallback.
    said = [r for r in caplog.records if "fallback" in r.getMessage()]
    assert all(hasattr(r, "worker") for r in said)  # forwarded from the worker
    assert [(r.levelno, r.name) for r in said] == [
        (logging.INFO, "mpc_pinn.control.mpc"),
        (logging.WARNING, "mpc_pinn.experiments.runner"),
    ]
    assert "fallback" not in err
