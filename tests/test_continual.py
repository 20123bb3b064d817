"""The continual-learning study: per-minute tables, event times, prequential streaming, CLI."""

from __future__ import annotations

import csv
import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from conftest import Flew, tripwire

from mpc_pinn.cli import main
from mpc_pinn.errors import ConfigError
from mpc_pinn.experiments.binning import binned, minute_of
from mpc_pinn.experiments.continual import continual
from mpc_pinn.experiments.engine import Outcome, run_all
from mpc_pinn.experiments.log import Log
from mpc_pinn.experiments.loop_study import event_times, per_minute
from mpc_pinn.experiments.stream_study import (
    fly_segment,
    prequential,
    stream_learner_config,
    stream_regime_changes,
)
from mpc_pinn.world.scenario import load_scenario

ENDURANCE = Path(__file__).resolve().parent.parent / "sims" / "endurance.toml"


def _log(n: int = 20, dt: float = 0.5, metric_start_s: float = 1.0) -> Log:
    """A log whose position error at state k is k m, with known prediction errors."""
    t = np.arange(n + 1) * dt
    x = np.zeros((n + 1, 13))
    x[:, 3] = 1.0
    x[:, 0] = np.arange(n + 1)  # |p - p_ref| = k
    live = np.where(t[:n] < 5.0, 3.0, 4.0)
    live[1] = np.nan  # skipped, not counted
    info = {"live_vel_err_mps": live, "frozen_vel_err_mps": np.full(n, 5.0),
            "true_live_vel_err_mps": np.arange(n, dtype=float),
            "true_frozen_vel_err_mps": np.ones(n)}  # fmt: skip
    z3, z4 = np.zeros((n, 3)), np.zeros((n, 4))
    return Log(
        scenario="synthetic", controller="pinn-online", seed=0, dt=dt,
        metric_start_s=metric_start_s, t=t, x=x, x_est=x.copy(), y=x.copy(),
        x_ref=np.zeros((n + 1, 13)), u=z4, u_ff=z4, external_force=z3, wind_velocity=z3,
        applied_thrust=z4, step_time_s=np.zeros(n), clipped=np.zeros(n, dtype=np.int64),
        info=info,
    )  # fmt: skip


def test_per_minute_aggregation_on_a_synthetic_log() -> None:
    tables = per_minute(_log(), minute_s=5.0)
    track = tables["tracking_m"]
    # Scored states t >= 1 s: k = 2..9 in minute 1 (t < 5 s); k = 10..20 in minute 2, the
    # final state at t = 10 s joining the last minute.
    first, second = np.arange(2, 10), np.arange(10, 21)
    np.testing.assert_allclose(track.rms(), [np.sqrt(np.mean(first**2)),
                                             np.sqrt(np.mean(second**2))])  # fmt: skip
    assert track.count.tolist() == [8, 11]
    assert track.last(2) == pytest.approx(np.sqrt(np.mean(np.arange(2, 21) ** 2)))
    assert track.last(1) == pytest.approx(np.sqrt(np.mean(second**2)))
    # Prediction errors by the step's start time, every step counted, NaN skipped.
    live = tables["live_vel_err_mps"]
    assert live.count.tolist() == [9, 10] and live.rms().tolist() == [3.0, 4.0]
    assert live.last(2) == pytest.approx(np.sqrt((9 * 9 + 10 * 16) / 19))
    assert tables["frozen_vel_err_mps"].rms().tolist() == [5.0, 5.0]
    np.testing.assert_allclose(tables["true_live_vel_err_mps"].rms(),
                               [np.sqrt(np.mean(np.arange(10) ** 2)),
                                np.sqrt(np.mean(np.arange(10, 20) ** 2))])  # fmt: skip
    # A table longer than the flight: the minutes after it have no samples.
    longer = per_minute(_log(), minute_s=5.0, minutes=3)["tracking_m"]
    assert longer.count.tolist() == [8, 10, 1] and np.isnan(binned([], [], 5.0, 2).rms()).all()


def test_minutes_are_counted_from_the_control_grid() -> None:
    t = np.arange(2881) / 48.0  # 60 s at 48 Hz: the state at 60 s starts minute 2
    idx = minute_of(t, 60.0, 2)
    assert idx[2879] == 0 and idx[2880] == 1


def test_event_times_are_read_from_the_scenario() -> None:
    sc = load_scenario("endurance")
    assert event_times(sc) == (60.0, 120.0, 150.0, 180.0, 240.0)
    assert event_times(sc.with_overrides(duration_s=130.0)) == (60.0, 120.0)
    assert event_times(load_scenario("square_wind")) == ()
    # Flights back to back: each later flight starts a regime, and so does each event in it.
    changes = stream_regime_changes((300.0, 300.0, 100.0), (60.0, 150.0, 240.0))
    assert changes == (60.0, 150.0, 240.0, 300.0, 360.0, 450.0, 540.0, 600.0, 660.0)


def test_prequential_predicts_each_sample_before_the_learner_sees_it() -> None:
    from mpc_pinn.learning.checkpoint import load_checkpoint, shipped_checkpoint
    from mpc_pinn.learning.online import OnlineLearner

    data = fly_segment("endurance", 7, 3.0)
    assert data["x"].shape == (144, 13) and data["u"].shape == (144, 4)
    # Resets and the gate off make the network change often: at every update and reset.
    config = dataclasses.replace(stream_learner_config(), gate=False, monitor=False,
                                 reset_at_s=(1.0, 2.0))  # fmt: skip
    net, _ = load_checkpoint(shipped_checkpoint("residual"))
    res = prequential(net, data, config, probe_every=48)
    one = OnlineLearner(net, config)
    err = np.zeros(len(data["x"]))
    for i in range(len(err)):
        err[i] = np.linalg.norm(one.predict(data["x"][i], data["u"][i])[7:10] - data["y"][i, 7:10])
        one.push(data["x"][i], data["u"][i], data["y"][i])
    np.testing.assert_allclose(res["err"], err, rtol=1e-6, atol=1e-9)
    assert res["summary"]["resets"] == 2 and res["summary"]["accepted"] > 2
    assert not np.allclose(res["err"], res["frozen_err"])
    assert len(res["probes"]) == 3 and 0 <= res["probes"][0]["dead_unit_fraction"] <= 1


def _mini(tmp_path: Path) -> Path:
    """endurance in 6 s: its events at 2, 3, 3.5, 4 and 5 s."""
    text = ENDURANCE.read_text().replace("duration_s = 300.0", "duration_s = 6.0")
    for old, new in (("60.0", "2.0"), ("120.0", "3.0"), ("150.0", "3.5"), ("180.0", "4.0"),
                     ("240.0", "5.0")):  # fmt: skip
        text = text.replace(f"at_s = {old}", f"at_s = {new}")
    path = tmp_path / "mini.toml"
    path.write_text(text)
    return path


def test_continual_end_to_end_on_a_tiny_scenario(tmp_path: Path) -> None:
    out = tmp_path / "out"
    argv = ["continual", str(_mini(tmp_path)), "--seeds", "3", "--minute-s", "3",
            "--stream-min", "3", "--arms", "frozen,cbp,reset,dob",
            "--stream-arms", "frozen,cbp,adam,reset", "--probe-every-s", "2", "--workers", "0",
            "--out", str(out), "-q"]  # fmt: skip
    assert main(argv) == 0
    result = json.loads((out / "continual.json").read_text())
    assert result["provenance"]["command"][:2] == ["mpc-pinn", "continual"]
    loop = result["loop"]
    assert loop["event_times_s"] == [2.0, 3.0, 3.5, 4.0, 5.0] and loop["minutes"] == 2
    arms = {a["arm"]: a for a in loop["arms"]}
    assert list(arms) == ["frozen", "cbp", "reset", "dob"]
    assert all(len(a["tracking_per_min_m"]) == 2 for a in arms.values())
    assert arms["frozen"]["true_ratio_last"]["ratio"] == 1.0  # the frozen net is the one in use
    assert "true_ratio_last" not in arms["dob"] and "learner" not in arms["dob"]
    assert arms["reset"]["learner"]["resets"] == 5 and arms["cbp"]["learner"]["resets"] == 0
    cbp = arms["cbp"]["learner"]
    assert cbp["acceptance_rate"] == cbp["accepted"] / cbp["proposed"]
    assert loop["targets"]["tracking"]["pos_rmse_m"]["best_non_learning"] in ("frozen", "dob")
    stream = result["stream"]
    plan = stream["plans"]["3"]
    assert plan["durations"] == [6.0, 3.0] and plan["flight_seeds"] == [300, 301]
    assert plan["regime_changes_s"] == [2.0, 3.0, 3.5, 4.0, 5.0, 6.0, 8.0]
    sarms = {a["arm"]: a for a in stream["arms"]}
    assert sarms["reset"]["learner"]["resets"] == 7
    assert sarms["frozen"]["ratio_true_last"]["ratio"] == 1.0
    assert len(sarms["cbp"]["plasticity"]["t_s"]) == 4  # every 2 s of 9
    assert [v["variant"] for v in stream["verdicts"]] == ["cbp", "cbp"]
    for name in ("loop_per_minute.csv", "loop_arms.csv", "stream_per_minute.csv",
                 "stream_plasticity.csv", "stream_arms.csv"):  # fmt: skip
        assert (out / name).stat().st_size > 100
    with open(out / "loop_per_minute.csv") as f:
        assert len(list(csv.DictReader(f))) == 4 * 2  # arms x minutes
    for name in ("loop_prediction_error", "loop_tracking", "stream_prediction_error",
                 "stream_plasticity"):  # fmt: skip
        assert (out / f"{name}.png").stat().st_size > 10_000


def test_a_swept_learner_setting_tunes_the_stream(tmp_path: Path, capsys) -> None:
    argv = ["continual", str(_mini(tmp_path)), "--seeds", "1", "--no-loop", "--minute-s", "3",
            "--stream-min", "1", "--stream-arms", "frozen,cbp", "--set",
            "learner.maturity=50,100", "--workers", "0", "--out", str(tmp_path / "t"),
            "-q"]  # fmt: skip
    assert main(argv) == 0
    result = json.loads((tmp_path / "t" / "continual.json").read_text())
    assert "loop" not in result
    labels = [a["arm"] for a in result["stream"]["arms"]]
    assert labels == ["frozen", "cbp learner.maturity=50", "cbp learner.maturity=100"]
    assert {t["settings"]["learner.maturity"] for t in result["stream"]["tuning"]} == {50, 100}
    assert "tuning" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("args", "match"),
    [
        (["--arms", "frozen,cpb"], "'cpb'"),
        (["--stream-arms", "cbp,cbp"], "twice"),
        (["--stream-min", "0"], "--stream-min"),
        (["--minute-s", "-1"], "--minute-s"),
        (["--last-minutes", "9", "--duration", "60"], "--last-minutes: last_minutes 9"),
        (["--set", "learner.bogus=1"], "bogus"),
        (["--no-loop", "--set", "mpc.horizon=30"], "learner.* settings"),
        (["--stream-controller", "pinn-online"], "learns"),
        (["--stream-controller", "pdi"], "pdi"),
        (["--seeds", "3,3"], "twice"),
        (["--no-loop", "--no-stream"], "nothing to run"),
    ],
)
def test_bad_input_is_refused_naming_the_value(
    tmp_path: Path, capsys, args: list[str], match: str
) -> None:
    assert main(["continual", "--out", str(tmp_path), "-q", *args]) == 2
    assert match in capsys.readouterr().err
    assert not any(tmp_path.iterdir())  # refused before anything was written


def test_an_unknown_scenario_is_refused(capsys) -> None:
    assert main(["continual", "no_such_scenario", "-q"]) == 2
    assert "no_such_scenario" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"stream_min": 0.0}, "stream_min must be a number > 0"),
        ({"minute_s": 1e-3}, "minute_s must be at least one control step"),
        ({"last_minutes": 9, "duration_s": 60.0}, "last_minutes 9 is more than"),
        ({"workers": -1}, "workers must be >= 0, got -1"),
        ({"workers": 1, "scheduler": "tcp://127.0.0.1:1"}, "workers sizes a local cluster"),
        ({"loop_arms": ["cpb"]}, "loop_arms: unknown arm 'cpb'"),
        ({"loop_arms": (), "fixed": {"mpc.horizon": 30}}, "fixed setting 'mpc.horizon'"),
        ({"stream_controller": "pinn-online"}, "stream_controller 'pinn-online' learns"),
    ],
)
def test_the_library_names_its_parameters_not_the_options(
    tmp_path: Path, kwargs: dict, name: str
) -> None:
    with tripwire(), pytest.raises(ConfigError) as err:
        continual("square_calm", out_dir=tmp_path / "out", **kwargs)
    assert str(err.value).startswith(name) and "--" not in str(err.value)
    assert not (tmp_path / "out").exists()


def test_the_stream_runs_its_jobs_on_the_job_engine(tmp_path: Path) -> None:
    # The stream's flights go to the engine's Dask cluster (the tripwire's), not a pool of its own.
    argv = ["continual", "square_calm", "--no-loop", "--stream-arms", "frozen", "--workers", "1",
            "--stream-min", "0.01", "--seeds", "1", "--out", str(tmp_path), "-q"]  # fmt: skip
    with tripwire(), pytest.raises(Flew):
        main(argv)


def test_the_engine_hands_every_outcome_on_in_order_here() -> None:
    got: list[Outcome[int]] = []
    run_all(lambda x: 10 // x, [5, 0, 2], got.append, workers=0)
    assert [o.item for o in got] == [5, 0, 2]
    assert [o.value for o in got] == [2, None, 5]
    assert isinstance(got[1].error, ZeroDivisionError) and got[0].error is None
    assert all(o.wall_s >= 0 for o in got)
    with tripwire():  # no items: no cluster is started
        run_all(abs, [], got.append, workers=2)
    with pytest.raises(ConfigError, match="workers must be >= 0"):
        run_all(abs, [1], got.append, workers=-1)
