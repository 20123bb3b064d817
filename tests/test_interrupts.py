"""Interruptions and files: Ctrl-C and SIGTERM keep what was done; bad files get one line.

The commands run as real processes, signalled once their progress bar shows work done.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mpc_pinn.errors import MpcPinnError
from mpc_pinn.experiments.log import Log
from mpc_pinn.learning.checkpoint import load_checkpoint

#: A progress bar that has counted at least one unit: "| 3/2880".
_WORK_DONE = re.compile(rb"\|\s*[1-9]\d*/\d+")


def _signal_once_working(args: list[str], sig: int, cwd: Path, timeout_s: float = 180.0):
    """Run ``mpc-pinn ARGS``; send ``sig`` once its progress shows work; (status, stderr)."""
    env = dict(os.environ, MPLBACKEND="Agg")
    proc = subprocess.Popen(
        [sys.executable, "-m", "mpc_pinn.cli", *args],
        cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env,
    )  # fmt: skip
    seen = b""
    deadline = time.monotonic() + timeout_s
    assert proc.stderr is not None
    os.set_blocking(proc.stderr.fileno(), False)
    while not _WORK_DONE.search(seen):
        assert proc.poll() is None, (proc.returncode, seen.decode()[-2000:])
        assert time.monotonic() < deadline, seen.decode()[-2000:]
        chunk = proc.stderr.read()
        if chunk:
            seen += chunk
        else:
            time.sleep(0.05)
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=timeout_s)
    return proc.returncode, out.decode(), (seen + err).decode()


def _no_temporary_files(folder: Path) -> bool:
    return not [p for p in folder.rglob(".*") if ".tmp" in p.name]


def test_sigterm_during_fly_saves_the_partial_log_and_summary(tmp_path: Path) -> None:
    status, out, err = _signal_once_working(
        ["fly", "lemniscate_wind", "--controller", "pinn-online", "--duration", "120",
         "--out", "run", "--set", "learner.latency_steps=1"],
        signal.SIGTERM, tmp_path,
    )  # fmt: skip
    assert status == 143, err[-2000:]
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["interrupted"] is True and summary["outcome"] == "interrupted"
    log = Log.load(tmp_path / "run" / "log.npz")
    assert log.interrupted and 0 < log.n_steps < 120 * 48 and log.n_steps == summary["steps"]
    assert np.all(np.isfinite(log.x)) and "learner_updates" in summary
    assert "INTERRUPTED (SIGTERM)" in out and "Traceback" not in err
    assert _no_temporary_files(tmp_path)


def test_ctrl_c_during_train_keeps_the_best_network_so_far(tmp_path: Path) -> None:
    status, out, err = _signal_once_working(
        ["train", "--structure", "residual", "--flight-s", "3", "--max-iterations", "1000000",
         "--out", "train"],
        signal.SIGINT, tmp_path,
    )  # fmt: skip
    assert status == 130, err[-2000:]
    _, info = load_checkpoint(tmp_path / "train" / "pinn_offline_residual_interrupted.pt")
    record = json.loads((tmp_path / "train" / "train_residual.json").read_text())
    assert record["interrupted"] is True and record["stopped"] == "interrupted"
    assert info["interrupted"] is True and 0 < record["iterations"] < 1_000_000
    assert not (tmp_path / "train" / "pinn_offline_residual.pt").exists()
    assert "interrupted (SIGINT)" in out and "Traceback" not in err


@pytest.mark.parametrize(
    ("command", "workers", "sig"),
    [("sweep", "0", signal.SIGTERM), ("compare", "2", signal.SIGINT)],
)
def test_an_interrupted_sweep_or_comparison_keeps_its_finished_runs(
    tmp_path: Path, command: str, workers: str, sig: int
) -> None:
    # (Resuming the rest is tests/test_sweep.py's.)
    args = [command, "lemniscate_calm", "--controllers", "nominal,pid", "--seeds", "0-19",
            "--duration", "1.5", "--workers", workers, "--out", "out"]  # fmt: skip
    status, out, err = _signal_once_working(args, sig, tmp_path)
    assert status == 128 + sig, err[-2000:]
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["interrupted"] is True and summary["planned"] == 40
    finished = summary["finished"] if command == "sweep" else len(summary["runs"])
    assert 1 <= finished < 40
    assert "Traceback" not in err and _no_temporary_files(tmp_path)
    if command == "sweep":  # the finished rows are there to resume from
        results = tmp_path / "out" / "results"
        assert len(list(results.glob("part-*.parquet"))) == finished
        assert f"{finished} of 40 runs" in out and summary["resume"].endswith("--resume")


def _one_line_error(capsys: pytest.CaptureFixture[str], argv: list[str], *names: str) -> None:
    """``mpc-pinn ARGV`` in this process: status 2 and one error line naming ``names``."""
    from mpc_pinn.cli import main

    assert main(argv) == 2
    err = capsys.readouterr().err
    errors = [line for line in err.splitlines() if line.startswith("mpc-pinn: error: ")]
    assert len(errors) == 1 and all(n in errors[0] for n in names), err
    assert "Traceback" not in err


def test_a_truncated_or_foreign_checkpoint_or_results_table_is_one_line_and_status_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    from mpc_pinn.learning.checkpoint import shipped_checkpoint

    monkeypatch.chdir(tmp_path)
    good = shipped_checkpoint("residual").read_bytes()
    (tmp_path / "cut.pt").write_bytes(good[: len(good) // 2])
    (tmp_path / "foreign.pt").write_bytes(b"PK\x03\x04 not a torch file")
    for name in ("cut.pt", "foreign.pt"):
        argv = ["fly", "lemniscate_calm", "--controller", "pinn-offline", "-q", "--duration",
                "3", "--set", f"pinn.checkpoint={name}"]  # fmt: skip
        _one_line_error(capsys, argv, name)
    results = tmp_path / "sweep" / "results"
    results.mkdir(parents=True)
    (results / "part-00000.parquet").write_bytes(b"PAR1 truncated")
    _one_line_error(capsys, ["report", "sweep"], "part-00000.parquet")
    import pandas as pd

    pd.DataFrame({"a": [1, 2]}).to_parquet(results / "part-00000.parquet")
    _one_line_error(capsys, ["report", "sweep"], "part-00000.parquet", "task_id")


def test_a_truncated_or_foreign_log_is_refused_in_one_line(tmp_path: Path) -> None:
    from mpc_pinn.experiments.registry import controller_factory
    from mpc_pinn.experiments.runner import run
    from mpc_pinn.world.scenario import load_scenario

    log = run(load_scenario("lemniscate_calm").with_overrides(duration_s=2.5),
              controller_factory("pid"))  # fmt: skip
    data = log.save(tmp_path / "log.npz").read_bytes()
    (tmp_path / "cut.npz").write_bytes(data[: len(data) // 2])
    np.savez(tmp_path / "foreign.npz", a=np.zeros(3))
    for name in ("cut.npz", "foreign.npz"):
        with pytest.raises(MpcPinnError, match=re.escape(name)) as err:
            Log.load(tmp_path / name)
        assert "\n" not in str(err.value)
