"""Closed loop with the PID: it flies, logs, survives crashes, and is reproducible."""

from __future__ import annotations

import json
import os
from functools import partial
from pathlib import Path

import numpy as np
import pytest

from mpc_pinn.cli import main
from mpc_pinn.control.controller import Controller
from mpc_pinn.control.pid import PIDController, PIDGains, PIDSettings
from mpc_pinn.errors import ConfigError
from mpc_pinn.experiments.log import Log
from mpc_pinn.experiments.metrics import summarize
from mpc_pinn.experiments.registry import controller_factory, resolve_settings
from mpc_pinn.experiments.runner import run
from mpc_pinn.world.scenario import Scenario, TrajectoryConfig, load_scenario


def test_pid_holds_hover_to_rounding() -> None:
    sc = Scenario(name="hover", duration_s=5.0, trajectory=TrajectoryConfig("hover"))
    log = run(sc, PIDController)
    err = np.linalg.norm(log.x[:, 0:3] - log.x_ref[:, 0:3], axis=1)
    # 1.0e-16 m measured: hover thrust is the exact equilibrium; only rounding moves it.
    assert not log.crashed and err.max() < 1e-12


@pytest.mark.parametrize(("name", "limit_m"), [("square_calm", 0.03), ("lemniscate_calm", 0.03)])
def test_pid_tracks_default_paths(name: str, limit_m: float) -> None:
    log = run(load_scenario(name).with_overrides(duration_s=10.0), PIDController)
    s = summarize(log)
    assert not s["crashed"]
    assert s["pos_rmse_m"] < limit_m and s["pos_max_m"] < 2 * limit_m


def test_steady_wind_pushes_an_uncompensated_controller_off_the_path() -> None:
    """Without integral action the wind scenario's steady push leaves a visible offset."""
    no_integral = partial(PIDController, settings=PIDSettings(pid=PIDGains(ki_pos=(0.0, 0.0, 0.0))))
    sc = load_scenario("square_wind").with_overrides(duration_s=8.0)
    calm = load_scenario("square_calm").with_overrides(duration_s=8.0)
    windy, still = run(sc, no_integral), run(calm, no_integral)
    wind_dir = np.asarray(sc.wind.steady) / np.linalg.norm(sc.wind.steady)
    along = lambda log: np.mean((log.x[96:, 0:3] - log.x_ref[96:, 0:3]) @ wind_dir)  # noqa: E731
    assert along(windy) > 0.02  # pushed downwind by more than 2 cm on average
    assert abs(along(still)) < 0.005
    assert summarize(windy)["pos_rmse_m"] > 3 * summarize(still)["pos_rmse_m"]


def test_same_seed_same_run_and_log_round_trip(tmp_path: Path) -> None:
    sc = load_scenario("square_wind").with_overrides(duration_s=3.0)
    a, b = run(sc, PIDController), run(sc, PIDController)
    np.testing.assert_array_equal(a.x, b.x)
    c = run(sc.with_overrides(seed=1), PIDController)
    assert np.max(np.abs(c.x - a.x)) > 1e-6
    path = a.save(tmp_path / "log.npz")
    back = Log.load(path)
    for name in ("t", "x", "x_ref", "u", "external_force", "wind_velocity", "step_time_s"):
        np.testing.assert_array_equal(getattr(back, name), getattr(a, name))
    assert back.scenario == a.scenario and back.controller == "pid"
    assert np.linalg.norm(a.wind_velocity.mean(axis=0)) > 2.0  # the wind was logged


class _Dropper(Controller):
    name = "dropper"

    def step(self, t: float, x: np.ndarray) -> np.ndarray:
        return np.zeros(4)


class _Broken(Controller):
    name = "broken"

    def step(self, t: float, x: np.ndarray) -> np.ndarray:
        return np.array([0.07, 0.07, np.nan, 0.07]) if t > 0.5 else self.params.hover_input()


class _Raiser(Controller):
    name = "raiser"

    def step(self, t: float, x: np.ndarray) -> np.ndarray:
        if t > 0.5:
            raise FloatingPointError("solver blew up")
        return self.params.hover_input()


def test_a_controller_exception_ends_the_run_but_keeps_the_log() -> None:
    log = run(load_scenario("square_calm").with_overrides(duration_s=3.0), _Raiser)
    assert log.crashed and "FloatingPointError: solver blew up" in log.crash_reason
    assert log.n_steps == 25 and np.all(np.isfinite(log.x))


def test_a_crash_keeps_everything_logged(tmp_path: Path) -> None:
    sc = load_scenario("square_calm").with_overrides(duration_s=5.0)
    log = run(sc, _Dropper)
    assert log.crashed and "ground" in log.crash_reason
    assert 10 < log.n_steps < sc.n_steps and log.x.shape == (log.n_steps + 1, 13)
    assert log.x[-1, 2] < 0.1 and np.all(np.isfinite(log.x))
    assert Log.load(log.save(tmp_path / "c.npz")).crashed


def test_an_invalid_command_stops_the_run_with_a_reason() -> None:
    log = run(load_scenario("square_calm").with_overrides(duration_s=3.0), _Broken)
    assert (
        log.crashed and "invalid command" in log.crash_reason and "non-finite" in log.crash_reason
    )
    assert log.n_steps == 25  # steps 0..24 flew (t <= 0.5 s); step 25 was refused
    assert np.all(np.isfinite(log.u))


def test_cli_fly_writes_summary_log_and_plots(tmp_path: Path) -> None:
    out = tmp_path / "run"
    args = ["fly", "square_wind", "--controller", "pid", "--out", str(out), "--duration", "3"]
    code = main([*args, "--quiet"])
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    keys = ("pos_rmse_m", "pos_max_m", "crashed", "sim_time_s", "wall_time_s", "realtime_factor")
    assert set(keys) <= set(summary)
    assert summary["sim_time_s"] == pytest.approx(3.0) and summary["crashed"] is False
    assert Log.load(out / "log.npz").n_steps == summary["steps"] == 144
    assert (out / "path.png").stat().st_size > 10_000
    assert (out / "error.png").stat().st_size > 10_000


def test_cli_crashed_run_still_writes_summary(tmp_path: Path) -> None:
    scenario = tmp_path / "fragile.toml"
    scenario.write_text('[trajectory]\nkind = "square"\n[sim]\nmax_tilt_deg = 0.5\n')
    out = tmp_path / "crash"
    assert main(["fly", str(scenario), "--out", str(out), "--quiet", "--no-plots"]) == 1
    summary = json.loads((out / "summary.json").read_text())
    assert summary["crashed"] is True and "tilt" in summary["crash_reason"]
    assert Log.load(out / "log.npz").n_steps == summary["steps"]


def test_cli_bad_scenario_is_a_clear_error(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[wind]\nsteady = [1.0]\n")
    assert main(["fly", str(bad), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "wind.steady" in err and str(bad) in err


@pytest.mark.parametrize("controller", ["nominal", "dob", "oracle"])
def test_cli_fly_mpc_controllers_report_solver_numbers(tmp_path: Path, controller: str) -> None:
    out = tmp_path / controller
    args = ["fly", "lemniscate_wind", "--controller", controller, "--out", str(out)]
    assert main([*args, "--duration", "3", "--quiet", "--no-plots"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert 0 < s["step_ms_p50"] <= s["step_ms_p99"] <= s["step_ms_max"]
    assert 0 < s["qp_iter_p50"] <= s["qp_iter_max"] and s["controller"] == controller
    assert s["steps"] == 144
    # The counts are what the saved log shows (the QP time limit may cause fallbacks here).
    log = Log.load(out / "log.npz")
    assert s["fallbacks"] == np.count_nonzero(log.info["fallback"]) < 144
    assert s["deadline_misses"] == np.count_nonzero(log.step_time_s > 1 / 48)
    assert s["pos_rmse_m"] < 0.05 and not s["crashed"]
    # Provenance: the resolved scenario and settings, the code and the libraries.
    p = s["provenance"]
    assert p["scenario"]["duration_s"] == 3.0 and p["scenario"]["name"] == "lemniscate_wind"
    assert p["controller_config"]["mpc"]["horizon"] == 20
    assert set(p["packages"]) >= {"numpy", "casadi", "osqp", "torch", "pybullet", "scipy"}
    # main() called in-process records the arguments it was given, not pytest's command line.
    assert p["command"] == ["mpc-pinn", *args, "--duration", "3", "--quiet", "--no-plots"]
    assert Log.load(out / "log.npz").provenance["command"] == p["command"]
    assert p["created"].endswith("+00:00") and p["host"]["cpu_count"] == os.cpu_count()


def test_cli_bench_writes_split_step_times(tmp_path: Path) -> None:
    out = tmp_path / "bench"
    argv = ["bench", "--out", str(out), "--duration", "3", "--controllers", "pid,nominal"]
    assert main([*argv, "--quiet"]) == 0
    b = json.loads((out / "bench.json").read_text())
    nominal = b["controllers"]["nominal"]
    assert nominal["steps"] == 144
    assert 0 < nominal["lin_ms"]["p50"] < nominal["step_ms"]["p50"]
    assert 0 < nominal["qp_ms"]["p50"] < nominal["step_ms"]["p50"]
    assert "lin_ms" not in b["controllers"]["pid"]
    for e in b["controllers"].values():  # the control period: the estimate plus the step
        assert e["control_ms"]["p50"] > e["step_ms"]["p50"] and e["estimate_ms"]["p50"] > 0
    qb = b["qp_backends"]
    # 1.19e-6 N measured (both to OSQP's 1e-4 tolerances, warm-started differently).
    assert qb["qps"] == 144 and qb["max_first_input_difference_n"] < 2e-5


def test_bench_qp_backends_take_the_scenarios_motor_states() -> None:
    from mpc_pinn.experiments.bench import bench_qp_backends

    # square_real's MPC has motor states (17 of them): the QPs recorded and the solver match.
    qb = bench_qp_backends(load_scenario("square_real").with_overrides(duration_s=2.5))
    assert qb["qps"] == 120 and qb["max_first_input_difference_n"] < 1e-4


def test_cli_compare_writes_summary_report_and_plots(tmp_path: Path) -> None:
    out = tmp_path / "cmp"
    argv = ["compare", "square_wind", "--controllers", "nominal,dob,pinn-online", "--out", str(out)]
    assert main([*argv, "--duration", "4", "--quiet"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    rows = summary["runs"]
    assert [r["controller"] for r in rows] == ["nominal", "dob", "pinn-online"]
    assert summary["provenance"]["scenarios"]["square_wind"]["duration_s"] == 4.0
    assert rows[1]["controller_config"]["observer"]["gain"] == 0.9
    assert rows[2]["controller_config"]["learner"]["mode"] == "emulated"
    assert all(r["scenario"] == "square_wind" for r in rows)
    for r in rows:  # the table's numbers are those of the saved logs
        log = Log.load(r["log_file"])
        err = np.linalg.norm(log.x[:, 0:3] - log.x_ref[:, 0:3], axis=1)
        err = err[log.t >= log.metric_start_s - 1e-9]
        assert log.n_steps == 192 and err.size == 192 + 1 - round(48 * log.metric_start_s)
        assert r["pos_rmse_m"] == pytest.approx(np.sqrt(np.mean(err**2)), rel=1e-12)
        assert r["pos_max_m"] == err.max()
    assert rows[2]["learner_updates"] >= 3 and "step_ms_p99" in rows[2]
    assert 0 < rows[2]["learner_applied"] <= rows[2]["learner_accepted"]
    report = (out / "report.md").read_text()
    assert "| square_wind | 0 | pinn-online |" in report and "paths_square_wind.png" in report
    for fig in ("paths", "errors", "step_times"):
        assert (out / f"{fig}_square_wind.png").stat().st_size > 10_000


def test_study_flies_each_variant_with_its_arguments() -> None:
    from mpc_pinn.experiments.studies import (
        LEARNING_RATES,
        OBSERVER_GAINS,
        Variant,
        ablation_variants,
        study,
    )
    from mpc_pinn.learning.config import Jacobian
    from mpc_pinn.vehicle.params import CRAZYFLIE
    from mpc_pinn.world.trajectories import Hover

    none = Variant("none", "pinn-online", {"pinn.jacobian": "none"}, {"jacobian": "none"})
    settings = none.settings()
    assert settings.pinn.jacobian is Jacobian.NONE and settings.learner.latency_steps == 1
    assert settings.mpc.osqp.time_limit_s == 0.0
    ctl = controller_factory("pinn-online", settings)(Hover(), CRAZYFLIE, 1 / 48)
    assert ctl.model.jacobian is Jacobian.NONE
    own = Variant("own", "dob", {"mpc.horizon": 15}).settings()
    assert own.mpc.horizon == 15 and own.mpc.osqp.time_limit_s == 0.0  # all but the limit kept
    with pytest.raises(ConfigError, match=r"has a setting 'mpc\.horizn'"):
        study([Variant("typo", "dob", {"mpc.horizn": 15})], ["square_wind"], duration_s=1.0)
    variants = [Variant("whole", "pinn-online", {"pinn.jacobian": "network"}), none, none]
    rows = study(variants, ["square_wind"], seeds=[5], duration_s=3.0)
    assert [(r["variant"], r["seed"]) for r in rows] == [("whole", 5), ("none", 5), ("none", 5)]
    assert rows[1]["jacobian"] == "none" and all(r["updates"] >= 3 for r in rows)
    # Deterministic: the same variant twice flies the same; another variant does not.
    assert rows[1]["pos_rmse_m"] == rows[2]["pos_rmse_m"] != rows[0]["pos_rmse_m"]
    labels = [v.label for v in ablation_variants()]
    assert all(f"pinn-online jacobian={j.value}" in labels for j in Jacobian)
    assert all(f"pinn-online-dob lr={lr:g}" in labels for lr in LEARNING_RATES)
    assert all(f"dob gain={g:g}" in labels for g in OBSERVER_GAINS)


def test_cli_cadence_runs_every_cadence_on_every_seed(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    out = tmp_path / "cad"
    argv = ["cadence", "square_wind", "--duration", "2", "--seeds", "1,2", "--out", str(out)]
    assert main([*argv, "--quiet"]) == 0
    result = json.loads((out / "cadence.json").read_text())
    rows = result["runs"]
    assert (
        result["provenance"]["seeds"] == [1, 2]
        and "square_wind" in result["provenance"]["scenarios"]
    )
    assert sorted((r["seed"], r["samples_per_update"]) for r in rows) == sorted(
        (seed, n) for seed in (1, 2) for n in (100, 50, 25, 10)
    )
    # Each run learned at its own cadence: 96 samples make 89 windows of 8, each tested and
    # trained on, one update per full batch (the slowest cadence, 100, has none in 2 s).
    n = 96
    train = n - resolve_settings("pinn-online").learner.target_window + 1
    assert [r["updates"] for r in rows if r["seed"] == 1] == [0, 1, 3, 8]
    assert all(r["accepted"] <= r["updates"] == train // r["samples_per_update"]
               for r in rows)  # fmt: skip
    assert "mean ± sd over seeds 1, 2" in capsys.readouterr().out
    assert main(["cadence", "--seeds", "1,x", "--out", str(out), "--quiet"]) == 2
    assert "--seeds takes comma-separated integers or ranges (0-9), got '1,x'" in (
        capsys.readouterr().err
    )
