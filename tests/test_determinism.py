"""Determinism: one scenario, settings and seed give one flight, wherever it is flown.

By default (no wall-time cap on a solve, a fixed learner latency) a learning controller's
summary is the same in this process, in a Dask worker and in another process, in every column
but those that time the run on the wall clock; the wall clock enters only where asked for.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

import mpc_pinn as mp
from mpc_pinn.experiments.registry import wall_clock
from mpc_pinn.experiments.sweep import expand_grid, sweep, wall_clock_columns
from mpc_pinn.world.catalog import shipped_scenarios

SCENARIO, CONTROLLER, SEED, DURATION_S = "square_real", "pinn-online-dob", 3, 2.5


def _comparable(summary: dict[str, Any], timed: set[str]) -> dict[str, Any]:
    """The summary's numbers and words, less the wall-clock ones and the file paths."""
    out = {}
    for key, value in summary.items():
        if key in timed or key.endswith(("_file", "plots")) or key == "provenance":
            continue
        if hasattr(value, "item"):  # a numpy scalar, as a results table holds them
            value = value.item()
        if isinstance(value, str) and value.startswith("{"):  # a table's JSON-encoded dict
            value = json.loads(value)
        if isinstance(value, float) and math.isnan(value):
            value = None  # JSON writes NaN as null
        out[key] = value
    return out


def test_a_deterministic_learning_flight_is_the_same_here_in_a_dask_worker_and_elsewhere(
    tmp_path: Path,
) -> None:
    log = mp.fly(SCENARIO, CONTROLLER, seed=SEED, duration_s=DURATION_S)
    assert log.provenance["wall_clock"] == []
    here = log.summary()
    timed = set(wall_clock_columns(list(here))) | {"wall_time_s", "realtime_factor"}
    assert here["learner_updates"] > 0 and here["learner_accepted"] > 0  # it did learn

    # A Dask worker: the sweep engine's row of the same task.
    tasks = expand_grid([SCENARIO], [CONTROLLER], [SEED], duration_s=DURATION_S)
    row = sweep(tasks, tmp_path / "dask", workers=1).iloc[0].to_dict()
    assert row["status"] == "ok"
    in_worker = {k: row[k] for k in here if k in row}

    # Another process: the command line's summary.json.
    proc = subprocess.run(
        [sys.executable, "-m", "mpc_pinn.cli", "fly", SCENARIO, "--controller", CONTROLLER,
         "--seed", str(SEED), "--duration", str(DURATION_S), "--no-plots", "-q",
         "--out", str(tmp_path / "cli")],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    elsewhere = json.loads((tmp_path / "cli" / "summary.json").read_text())

    expected = json.loads(json.dumps(_comparable(here, timed), default=str))
    for name, other in (("a Dask worker", in_worker), ("another process", elsewhere)):
        got = json.loads(json.dumps(_comparable(other, timed), default=str))
        got = {k: got[k] for k in expected if k in got}
        diff = {k: (expected[k], got.get(k)) for k in expected if got.get(k) != expected[k]}
        assert not diff, f"{name} differs: {diff}"
    assert len(set(expected) & set(in_worker)) > 40  # the table holds the summary's numbers


def test_a_retrained_checkpoint_is_another_network_that_tracks_like_the_shipped_one(
    tmp_path: Path,
) -> None:
    """What holds on any machine: not the bits of `mpc-pinn train`, but its quality.

    The same machine retrains the shipped weights bit for bit; another machine's float
    rounding takes training elsewhere (another stopping iteration, weights up to 0.5 apart).
    Retrained here on another seed and a tenth of the budget, the network still tracks within
    a third of the gap between the shipped network and the nominal model (full retrains, on
    three held-out seeds: within 0.01 cm, docs/results/history.md).
    """
    from mpc_pinn.experiments.flights import offline_flights
    from mpc_pinn.learning.checkpoint import save_checkpoint, shipped_checkpoint
    from mpc_pinn.learning.learner import set_torch_threads
    from mpc_pinn.learning.training import TrainConfig, train_offline

    set_torch_threads(1)
    config = TrainConfig(structure="residual", max_iterations=2000, seed=1)
    net, info = train_offline(offline_flights(5.0, seed=1), config)
    assert max(info["val_errors"]["vel_max_err_mps"]) < 5e-3  # m/s, held out
    path = save_checkpoint(net, tmp_path / "retrained.pt", info)
    rmse = {}
    for label, name, extra in (
        ("shipped", "pinn-offline", {"pinn.checkpoint": str(shipped_checkpoint("residual"))}),
        ("retrained", "pinn-offline", {"pinn.checkpoint": str(path)}),
        ("nominal", "nominal", {}),
    ):
        log = mp.fly("lemniscate_wind", name, seed=10, duration_s=6.0, overrides=extra)
        rmse[label] = log.summary()["pos_rmse_m"]
    gap = abs(rmse["nominal"] - rmse["shipped"])
    assert gap > 1e-3  # the network matters here (m)
    assert abs(rmse["retrained"] - rmse["shipped"]) < gap / 3, rmse


@pytest.mark.parametrize("scenario", shipped_scenarios())
def test_no_default_flight_reads_the_wall_clock(scenario: str) -> None:
    """Every controller on every shipped scenario: no QP time cap, no measured latency."""
    sc = mp.load_scenario(scenario)
    for name in mp.controllers():
        assert wall_clock(mp.settings_for(name, sc)) == [], (scenario, name)


def test_realtime_is_asked_for_and_recorded() -> None:
    sc, _ = mp.scenario_for("square_real", realtime=True)
    timed = {name: wall_clock(mp.settings_for(name, sc)) for name in mp.controllers()}
    assert timed["pid"] == []  # nothing of its own reads the clock
    assert timed["nominal"] == ["mpc.osqp.time_limit_s=0.01"]
    assert timed["pinn-online"] == ["mpc.osqp.time_limit_s=0.01", "learner.latency_steps=0"]
    log = mp.fly("square_calm", "nominal", duration_s=0.5, realtime=True)
    assert log.provenance["wall_clock"] == ["mpc.osqp.time_limit_s=0.01"]
    assert log.provenance["scenario"]["sim"]["realtime"] is True


def test_a_scenario_that_asks_for_real_time_keeps_it_and_overrides_of_it_are_flown(
    tmp_path: Path,
) -> None:
    path = tmp_path / "rt.toml"
    path.write_text("duration_s = 0.5\nmetric_start_s = 0.0\n[sim]\nrealtime = true\n")
    sc, _ = mp.scenario_for(path, realtime=False)  # False: as the scenario says, not "off"
    assert sc.sim.realtime
    # A sweep's task keeps the file's wish (it flies realtime=False, the grid's default).
    (task,) = expand_grid([str(path)], ["nominal"], [0])
    settings = mp.settings_for("nominal", mp.scenario_for(task.scenario)[0])
    assert wall_clock(settings) == ["mpc.osqp.time_limit_s=0.01"]
    # An override of a real-time key is what flies, not REALTIME again.
    mine = mp.settings_for("nominal", sc, {"mpc.osqp.time_limit_s": 0.005})
    log = mp.fly(sc, "nominal", settings=mine)
    assert log.provenance["wall_clock"] == ["mpc.osqp.time_limit_s=0.005"]
