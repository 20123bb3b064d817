"""The studies' result objects print and write what the command line printed and wrote.

The expected lines are the command line's output from before the tables moved into the
library, for the same rows (each test builds its rows by hand: nothing flies).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import pytest

from mpc_pinn.world.scenario import load_scenario


def _run(scenario: str, seed: int, variant: str, rmse_m: float, **extra: Any) -> dict[str, Any]:
    return {"scenario": scenario, "seed": seed, "variant": variant, "controller": "dob",
            "pos_rmse_m": rmse_m, "pos_max_m": 0.05, "crashed": False, "updates": 10,
            "accepted": 5, "update_s_p50": 0.01, "realtime_factor": 2.0,
            "controller_config": {}} | extra  # fmt: skip


def test_a_study_table_gives_mean_sd_per_variant_and_scenario(tmp_path: Path) -> None:
    from mpc_pinn.experiments.studies import StudyResult, aggregate

    rows = (
        _run("square_wind", 1, "a", 0.010), _run("square_wind", 2, "a", 0.012),
        _run("lemniscate_wind", 1, "a", 0.020), _run("lemniscate_wind", 2, "a", 0.024),
        _run("square_wind", 1, "b", 0.030), _run("square_wind", 2, "b", 0.030),
        _run("lemniscate_wind", 1, "b", 0.040), _run("lemniscate_wind", 2, "b", 0.046),
    )  # fmt: skip
    flown = (load_scenario("square_wind").with_overrides(duration_s=3.0),)
    result = StudyResult("ablation", rows, (1, 2), flown, realtime=True, workers=0)
    assert result.table() == [
        "position RMSE, cm: mean ± sd over seeds 1, 2",
        "| variant | square_wind | lemniscate_wind |",
        "|---|---|---|",
        "| a | 1.100 ± 0.141 | 2.200 ± 0.283 |",
        "| b | 3.000 ± 0.000 | 4.300 ± 0.424 |",
    ]
    a = aggregate(rows)[1]
    assert (a.variant, a.scenario, a.runs) == ("a", "lemniscate_wind", 2)
    assert a.pos_rmse_mean_m == pytest.approx(0.022) and a.mean_sd_cm() == "2.200 ± 0.283"
    single = StudyResult("ablation", rows[:1], (1,), flown)
    assert single.table()[-1] == "| a | 1.000 |"  # one run: no sd
    path = result.write(tmp_path / "out")
    assert path == tmp_path / "out" / "ablation.json"
    written = json.loads(path.read_text())
    assert written["runs"] == [dict(r) for r in rows]
    p = written["provenance"]
    assert (p["seeds"], p["realtime"], p["workers"]) == ([1, 2], True, 0)
    assert p["scenarios"]["square_wind"]["duration_s"] == 3.0
    assert list(p)[-3:] == ["seeds", "realtime", "workers"]  # the keys the CLI wrote


def test_the_cadence_table_has_a_line_per_scenario_and_cadence(tmp_path: Path) -> None:
    from mpc_pinn.experiments.studies import CadenceResult

    def run(seed: int, rmse_m: float, accepted: int, update_s: float) -> dict[str, Any]:
        return _run("square_wind", seed, "100 / 200", rmse_m, accepted=accepted,
                    update_s_p50=update_s, samples_per_update=100, iterations_per_update=200,
                    update_period_s=100 / 48)  # fmt: skip

    rows = (run(1, 0.0125, 5, 0.02), run(2, 0.0145, 6, 0.04))
    result = CadenceResult("cadence", rows, (1, 2), (), realtime=None, workers=0)
    assert result.table() == [
        "position RMSE, cm: mean ± sd over seeds 1, 2",
        "| scenario | samples / update | iterations | update every | RMSE cm "
        "| updates (accepted, mean) | update s p50 |",
        "|---|---|---|---|---|---|---|",
        "| square_wind | 100 | 200 | 2.08 s | 1.350 ± 0.141 | 10 (6) | 0.030 |",
    ]
    p = json.loads(result.write(tmp_path).read_text())["provenance"]
    assert "realtime" not in p and (p["seeds"], p["workers"]) == ([1, 2], 0)


def test_the_observer_tuning_names_the_best_variant_per_world() -> None:
    from mpc_pinn.experiments.studies import ObserverTuning

    flown = tuple(load_scenario(s) for s in ("square_real", "square_wind"))
    rows = (
        _run("square_real", 1, "dob gain=0.1", 0.02), _run("square_real", 1, "dob gain=0.5", 0.03),
        _run("square_wind", 1, "dob gain=0.1", 0.02, crashed=True),
        _run("square_wind", 1, "dob gain=0.5", 0.04),
    )  # fmt: skip
    result = ObserverTuning("tune-observers", rows, (1,), flown)
    assert result.groups() == {"realistic": ["square_real"], "ideal": ["square_wind"]}
    assert result.verdicts() == [
        "1 run(s) crashed (their variants cannot be best): see the JSON",
        "best dob on the realistic scenarios: dob gain=0.1 (2.000 cm mean)",
        "best dob on the ideal scenarios: dob gain=0.5 (4.000 cm mean)",
    ]
    every = tuple(r | {"crashed": True} for r in rows)
    assert ObserverTuning("tune-observers", every, (1,), flown).verdicts()[1:] == [
        "best dob on the realistic scenarios: none (every variant crashed)",
        "best dob on the ideal scenarios: none (every variant crashed)",
    ]


def _compare_row(controller: str, seed: int, rmse_m: float, crashed: bool = False) -> dict:
    return {"scenario": "square_wind", "seed": seed, "controller": controller,
            "pos_rmse_m": rmse_m, "pos_max_m": 0.05, "step_ms_p50": 1.234, "step_ms_p99": 5.0,
            "deadline_misses": 0, "fallbacks": 2, "crashed": crashed}  # fmt: skip


def test_a_comparison_prints_its_runs_or_over_seeds_the_mean_and_sd() -> None:
    from mpc_pinn.experiments.compare import CompareResult

    rows = (
        _compare_row("pid", 0, 0.0123),
        _compare_row("dob", 0, 0.02, crashed=True) | {"learner_updates": 4, "learner_accepted": 3},
    )
    one = CompareResult(rows, Path("out"))
    assert one.table() == [
        "| scenario | seed | controller | RMSE cm | max cm | step p50 ms | p99 ms "
        "| deadline misses | fallbacks | updates acc/rej | crashed |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
        "| square_wind | 0 | pid | 1.23 | 5.00 | 1.23 | 5.00 | 0 | 2 | – | no |",
        "| square_wind | 0 | dob | 2.00 | 5.00 | 1.23 | 5.00 | 0 | 2 | 4 (3/0) | yes |",
    ]
    assert one.crashed == 1
    seeded = CompareResult((*rows, _compare_row("pid", 1, 0.0143)), Path("out"), (0, 1))
    assert seeded.table() == [
        "position RMSE, cm: mean ± sd over seeds 0, 1",
        "| controller | square_wind |",
        "|---|---|",
        "| pid | 1.33 ± 0.14 |",
        "| dob | 2.00 (1 of 1 crashed) |",
    ]


def test_a_lag_check_prints_its_table_and_crashes_and_writes_its_runs(tmp_path: Path) -> None:
    from mpc_pinn.experiments.lagcheck import LagCheckResult

    def row(tau_s: float, told_s: float, crashed: bool) -> dict[str, Any]:
        return {"controller": "pid", "scenario": "square_calm", "plant_tau_s": tau_s,
                "nominal_tau_s": told_s, "rmse_cm": 1.234, "max_cm": 3.2, "crashed": crashed,
                "crash_reason": "tilt" if crashed else "", "fallbacks": 1, "steps": 240,
                "wall_time_s": 1.0}  # fmt: skip

    rows = (row(0.0, 0.0, False), row(0.08, 0.104, True))
    result = LagCheckResult(rows, 5.0, ("square_calm",), {"mpc.horizon": 15})
    assert result.lines() == [
        "position RMSE and max after 2 s, 5 s flights",
        "| controller | scenario | plant τ ms | nominal τ ms | RMSE cm | max cm | fallbacks "
        "| crashed |",
        "|---|---|---:|---:|---:|---:|---:|---|",
        "| pid | square_calm | 0 | 0 | 1.23 | 3.20 | 1 | no |",
        "| pid | square_calm | 80 | 104 | 1.23 | 3.20 | 1 | yes: tilt |",
        "1 of 2 runs crashed",
    ]
    written = json.loads(result.write(tmp_path).read_text())
    assert written["runs"] == [dict(r) for r in rows]
    p = written["provenance"]
    assert p["overrides"] == {"mpc.horizon": 15} and p["duration_s"] == 5.0
    assert p["scenarios_flown"] == ["square_calm"]


def _timing(p50_ms: float) -> Any:
    from mpc_pinn.experiments.bench import Timing

    return Timing(p50_ms, 2 * p50_ms, 3 * p50_ms, 1.5 * p50_ms)


def test_a_benchmark_prints_its_table_and_writes_the_entries_keys(tmp_path: Path) -> None:
    from mpc_pinn.experiments.bench import BenchEntry, BenchResult

    common = {"steps": 576, "motor_tau_s": 0.0, "step_ms": _timing(1.1), "pos_rmse_m": 0.02,
              "realtime_factor": 3.3, "deadline_misses": 2, "fallbacks": 1,
              "controller_config": {"x": 1}, "control_ms": _timing(1.2),
              "estimate_ms": _timing(0.05), "observe_ms": _timing(0.07)}  # fmt: skip
    pid = BenchEntry(crashed=True, **common)
    nominal = BenchEntry(crashed=False, lin_ms=_timing(0.2), qp_ms=_timing(0.3), qp_iter_p50=12.0,
                         learner_updates=3, **common)  # fmt: skip
    qp = {"qps": 576, "osqp_direct_ms": {"p50": 0.4, "p99": 0.8},
          "casadi_conic_osqp_ms": {"p50": 1.4, "p99": 2.8}}  # fmt: skip
    lin = {"horizons": 576, "horizon": 20, "repeats": 3, "structure": "full", "activation": "",
           "jacobian": "network", "controller_backend": "torch_func",
           "torch_func_ms": {"p50": 0.5, "p99": 1.0}}  # fmt: skip
    sc = load_scenario("lemniscate_wind")
    result = BenchResult("lemniscate_wind", 12.0, {"pid": pid}, qp, lin, sc,
                         motor_states={"nominal": nominal}, motor_tau_s=0.05)  # fmt: skip
    lines = result.lines()
    assert lines[0] == (
        "controller          step p50     p99     max  lin p50    p99  QP p50    p99  iter  "
        "est p50  +est p50    p99  obs p50  misses  fallb.    RTF   (times in ms)"
    )
    assert lines[1] == (
        "pid                     1.10    2.20    3.30" + " " * 37
        + "    0.050      1.20   2.40    0.070       2       1    3.3  CRASHED"
    )  # fmt: skip
    assert lines[2] == (
        "nominal +motors         1.10    2.20    3.30    0.200  0.400   0.300  0.600    12    "
        "0.050      1.20   2.40    0.070       2       1    3.3"
    )
    assert lines[4] == (
        "+motors: plant motor lag 50 ms, controllers told it (MPCs with 17-state motor-state "
        "models, the PID compensating the lag)"
    )
    assert lines[5:] == [
        "QP over 576 closed-loop problems: OSQP direct p50 0.400 / p99 0.800 ms; CasADi "
        "conic(osqp) p50 1.400 / p99 2.800 ms",
        "linearisation over 576 pinn-offline horizons of 20, x3 (full user network, jacobian "
        "network; the controller used torch_func):",
        "  torch.func p50 0.500 / p99 1.000 ms",
    ]
    written = json.loads(result.write(tmp_path).read_text())
    assert list(written) == ["provenance", "scenario", "duration_s", "controllers",
                             "motor_states", "qp_backends", "linearization"]  # fmt: skip
    # A controller's entry has only the keys it has, in the order the command line wrote them.
    assert list(written["controllers"]["pid"]) == [
        "steps", "motor_tau_s", "crashed", "step_ms", "pos_rmse_m", "realtime_factor",
        "deadline_misses", "fallbacks", "controller_config", "estimate_ms", "observe_ms",
        "control_ms",
    ]  # fmt: skip
    entry = written["motor_states"]["nominal"]
    assert entry["lin_ms"] == dataclasses.asdict(_timing(0.2))  # {p50, p99, max, mean}
    assert list(entry["lin_ms"]) == ["p50", "p99", "max", "mean"]
    assert entry["learner_updates"] == 3 and "learner_accepted" not in entry
    assert BenchEntry.from_dict(entry) == dataclasses.replace(nominal, controller_config={"x": 1})


def test_a_soak_prints_its_minutes_and_writes_them(tmp_path: Path) -> None:
    from mpc_pinn.experiments.soak import SoakResult, minute_line

    row = {"minute": 1, "t_s": 60.0, "rss_mb": 301.2, "replay": 100, "replay_capacity": 5000,
           "updates": 7}  # fmt: skip
    assert minute_line(row | {"_update_s": [0.1]}) == (
        "minute 1: RSS 301 MB  replay 100  replay_capacity 5000  updates 7"
    )
    row |= {"step_ms_p50": 1.0, "step_ms_p99": 2.0, "step_ms_max": 3.0, "observe_ms_p50": 0.1,
            "observe_ms_p99": 0.2, "observe_ms_max": 0.3, "update_ms_p50": 10.0,
            "update_ms_p99": 11.0, "update_ms_max": 12.0, "pos_rmse_m": 0.0123}  # fmt: skip
    summary = {"outcome": "ok", "log_bytes_per_step": 900, "fallbacks": 0, "model_fallbacks": 2}
    sc = load_scenario("endurance").with_overrides(duration_s=60.0)
    result = SoakResult((row,), summary, "pinn-online-dob", sc, {"learner.lr": 1e-3})
    assert result.lines() == [
        "      min step p50      p99      max  obs p50      p99      max  upd p50      max  "
        "updates   RSS MB   replay  rmse cm   (times in ms)",
        "        1     1.00     2.00     3.00     0.10     0.20     0.30    10.00    12.00"
        "        7      301      100     1.23",
        "outcome ok; the log's own arrays add 2.5 MB a minute as they are written; learner "
        "replay capacity 5000; guard fallbacks 2, QP fallbacks 0",
    ]
    written = json.loads(result.write(tmp_path).read_text())
    assert list(written) == ["provenance", "controller", "minutes", "summary"]
    assert written["minutes"] == [row] and written["summary"] == summary
    assert written["provenance"]["overrides"] == {"learner.lr": 1e-3}
    assert written["provenance"]["scenario"]["duration_s"] == 60.0


def test_the_model_check_prints_its_gaps_per_discrete_step() -> None:
    from mpc_pinn.experiments.modelcheck import ModelCheck, StepGap

    result = ModelCheck(200, {"plant": StepGap(1e-9, 2e-9, 3e-9, 4e-9),
                              "rk4": StepGap(1e-3, 2e-3, 3e-3, 4e-3)})  # fmt: skip
    assert result.lines() == [
        "max gap over 200 random brisk states, one 1/48 s control step:",
        "model step                    position m  quaternion  velocity m/s  rate rad/s",
        "plant (5 semi-impl. Euler)      1.00e-09    2.00e-09      3.00e-09    4.00e-09",
        "rk4 (one step)                  1.00e-03    2.00e-03      3.00e-03    4.00e-03",
    ]


def test_the_estimation_prints_its_errors_in_mm_per_s_and_writes_its_summary(
    tmp_path: Path,
) -> None:
    from mpc_pinn.experiments.estimate import EstimateResult

    v = [0.001, 0.002, 0.003]
    offline = {"wind": "square_wind", "structure": "full", "variant": "offline",
               "vel_max_err_mps": v, "vel_rmse_mps": v, "vel_rmse_second_half_mps": v,
               "noise_floor_vel_rmse_mps": v, "forgetting": {"vel_rmse_mps": v}}  # fmt: skip
    online = offline | {"variant": "online_cbp", "update_s_p50": 0.05, "accepted": 3,
                        "rejected": 1,
                        "plasticity": {"units_replaced": 4, "dead_unit_fraction": 0.1}}  # fmt: skip
    summary = {"offline_one_step": {"full": {"all": {"vel_max_err_mps": v, "vel_rmse_mps": v}}},
               "runs": [offline, online]}  # fmt: skip
    result = EstimateResult(summary, tmp_path, {"full": "f.pt"}, 4.0, 3.0)
    errors = "max 1.0/2.0/3.0 | RMSE 1.0/2.0/3.0 (2nd half 1.0/2.0/3.0) | floor 1.0/2.0/3.0 " \
        "| forget 1.0/2.0/3.0"  # fmt: skip
    assert result.lines() == [
        "one-step velocity error of the offline models, still air (max | RMSE per axis, mm/s)",
        "  full      max 1.0/2.0/3.0 | RMSE 1.0/2.0/3.0",
        "online phase (prequential; max | RMSE per axis, mm/s; forgetting = still-air RMSE after)",
        f"  square_wind    full     offline      {errors}",
        f"  square_wind    full     online_cbp   {errors}  upd 0.050 s, acc/rej 3/1, "
        "replaced 4, dead 10%",
    ]
    with_times = dataclasses.replace(result, summary=summary | {
        "update_s_p50": 0.05, "update_s_p99": 0.07, "inference_ms_p50": 0.3,
        "inference_ms_p99": 0.5})  # fmt: skip
    assert with_times.lines()[-1] == (
        "update 0.050 s p50 / 0.070 s p99 per batch; inference 0.300 ms p50 / 0.500 ms p99 per "
        "step (full PINN)"
    )
    written = json.loads(result.write().read_text())
    assert result.write() == tmp_path / "summary.json"
    assert written["runs"] == summary["runs"] and written["offline_one_step"] == summary[
        "offline_one_step"]  # fmt: skip
    p = written["provenance"]
    assert (p["checkpoints"], p["online_s"], p["flight_s"]) == ({"full": "f.pt"}, 4.0, 3.0)
