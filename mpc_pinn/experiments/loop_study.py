"""The continual-learning study's closed loop: its arms fly, and per-minute tables of the logs.

The arms (:data:`~mpc_pinn.experiments.arms.LOOP_ARMS`) fly the scenario as tasks of the
sweep engine (:func:`~mpc_pinn.experiments.sweep.sweep`, which flies through
:func:`~mpc_pinn.experiments.fly.fly`), deterministically (the default settings), with
``record_prediction_error`` on and every log kept. From the logs, per minute: tracking RMSE
(position error after the scenario's metric start, m) and the RMS one-step
velocity-prediction error (m/s) of the network in use and of the frozen starting network,
against the estimated next state and, as a diagnostic, on the plant's true states; the
live / frozen ratio over the last minutes with a bootstrap CI over seeds; the learner's
acceptance counts from the run summaries. The learner cannot be probed from a sweep's rows
or logs, so plasticity is measured in the stream (:mod:`~mpc_pinn.experiments.stream_study`).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mpc_pinn.experiments.arms import LOOP_ARMS, learns, setting_grid, variant_label
from mpc_pinn.experiments.binning import Binned, binned, n_minutes, ratios
from mpc_pinn.experiments.defaults import (
    CONTINUAL_SCENARIO,
    CONTINUAL_SEEDS,
    LAST_MINUTES,
    MINUTE_S,
)
from mpc_pinn.experiments.fly import scenario_for
from mpc_pinn.experiments.log import Log
from mpc_pinn.experiments.metrics import position_error
from mpc_pinn.experiments.output import output_dir
from mpc_pinn.experiments.registry import check_overrides, entry, resolve_settings
from mpc_pinn.experiments.runner import check_scenario
from mpc_pinn.experiments.seed_stats import (
    LEARNER_COUNTS,
    acceptance,
    compare_arms,
    finite_mean,
    geo_mean_lists,
    mean_lists,
    ratio_ci,
    verdicts,
)
from mpc_pinn.experiments.sweep import Task, scenario_digest, sweep
from mpc_pinn.tables import has_key
from mpc_pinn.world.scenario import Scenario, load_scenario

#: Per-step keys of ``record_prediction_error`` in a log's info (m/s).
PREDICTION_KEYS = (
    "live_vel_err_mps", "frozen_vel_err_mps", "true_live_vel_err_mps", "true_frozen_vel_err_mps",
)  # fmt: skip


def per_minute(
    log: Log, minute_s: float = MINUTE_S, minutes: int | None = None
) -> dict[str, Binned]:
    """Per-minute sums of a closed-loop log: tracking and prediction errors.

    ``tracking_m``: the position error |p − p_ref| (m) of every logged state at
    t >= the log's ``metric_start_s`` (as :func:`~mpc_pinn.experiments.metrics.summarize`),
    binned by the state's time. The prediction errors (:data:`PREDICTION_KEYS`, m/s, those the
    log has) of step k are binned by the step's start time t_k; every step counts.

    Args:
        log: A closed-loop log.
        minute_s: Length of a minute, s.
        minutes: Minutes in the table (default: those of the flown time); a crashed flight's
            minutes after the crash have no samples.
    """
    minutes = minutes or n_minutes(log.sim_time_s, minute_s)
    scored = log.t >= log.metric_start_s - 1e-9
    out = {
        "tracking_m": binned(position_error(log)[scored], log.t[scored], minute_s, minutes),
    }
    t_step = log.t[: log.n_steps]
    for key in PREDICTION_KEYS:
        if key in log.info:
            out[key] = binned(log.info[key], t_step, minute_s, minutes)
    return out


def event_times(scenario: Scenario) -> tuple[float, ...]:
    """The times (s) of the scenario's ``[[events]]`` inside its flight, sorted, each once.

    Events at t <= 0 or at or after the end of the flight are left out (they change nothing a
    learner could restart for).
    """
    times = {float(e.at_s) for e in scenario.events}
    return tuple(sorted(t for t in times if 0.0 < t < scenario.duration_s - 1e-9))


@dataclass(frozen=True)
class _LoopVariant:
    label: str
    arm: str
    controller: str
    overrides: dict[str, Any]  # everything the variant's runs change, by dotted key
    swept: dict[str, Any]  # the swept settings' values (part of the label)


def _loop_variants(
    arms: Sequence[str],
    scenario: Scenario,
    fixed: Mapping[str, Any],
    swept: Mapping[str, Sequence[Any]],
) -> list[_LoopVariant]:
    """The arms with the study's settings, one variant per value of the keys each has."""
    out = []
    resets = list(event_times(scenario))
    for name in arms:
        arm = LOOP_ARMS[name]
        cls = entry(arm.controller).settings_class()
        own = [k for k in swept if has_key(cls, k)]
        for values in setting_grid(own, swept):
            extra = {"learner.reset_at_s": resets} if arm.reset else {}
            wanted = {**fixed, **values, **arm.overrides, **extra}
            overrides = {k: v for k, v in wanted.items() if has_key(cls, k)}
            out.append(
                _LoopVariant(variant_label(name, values), name, arm.controller, overrides, values)
            )
    return out


def loop_study(
    scenario: str = CONTINUAL_SCENARIO,
    seeds: Sequence[int] = CONTINUAL_SEEDS,
    arms: Sequence[str] = tuple(LOOP_ARMS),
    out_dir: str | Path | None = None,
    duration_s: float | None = None,
    workers: int | None = None,
    minute_s: float = MINUTE_S,
    last_minutes: int = LAST_MINUTES,
    fixed: Mapping[str, Any] | None = None,
    swept: Mapping[str, Sequence[Any]] | None = None,
    progress: Callable[[str], None] | None = None,
    resume: bool = False,
    scheduler: str | None = None,
) -> dict[str, Any]:
    """Fly the closed-loop arms on every seed; per-minute tables from the saved logs.

    The flights are tasks of the sweep engine (:func:`~mpc_pinn.experiments.sweep.sweep`) in
    ``OUT/loop`` with their logs in ``OUT/loop/logs`` (``resume``: finish an interrupted
    study there). ``fixed`` settings apply to every arm whose controller has the key, as
    ``--set`` does; each value of a ``swept`` key makes a variant of each arm that has it
    (labelled ``"cbp learner.maturity=50"``). An arm's own settings (the gate, the resets)
    come last.

    Returns:
        ``runs`` (one row per run: per-minute RMS values, the last minutes', the learner's
        counts), ``arms`` (per variant over seeds: mean per minute, the last minutes'
        live / frozen prediction-error ratio with its bootstrap CI, acceptance counts and
        rates), ``targets``, ``verdicts`` and ``failed`` (runs that did not finish).
    """
    fixed, swept = dict(fixed or {}), {k: list(v) for k, v in (swept or {}).items()}
    sc0 = load_scenario(scenario)
    check_scenario(sc0)
    flown, _ = scenario_for(sc0, duration_s=duration_s)
    minutes = n_minutes(flown.duration_s, minute_s)
    controllers = [LOOP_ARMS[a].controller for a in arms]
    check_overrides(fixed, controllers, "fixed")
    check_overrides({k: v[0] for k, v in swept.items()}, controllers, "swept")
    variants = _loop_variants(arms, flown, fixed, swept)
    for v in variants:  # every settings error before the first flight
        resolve_settings(v.controller, flown, v.overrides, f"arm {v.label!r}")
    name, sha = scenario_digest(scenario)
    out = Path(out_dir) if out_dir is not None else output_dir(None, "continual")
    folder = out / "loop"
    logs = folder / "logs"
    tasks: list[tuple[Task, _LoopVariant]] = []
    for seed in seeds:
        for j, v in enumerate(variants):
            cls = entry(v.controller).settings_class()
            swept_keys = tuple(sorted(k for k in v.swept if has_key(cls, k)))
            task = Task(name, v.controller, int(seed), tuple(sorted(v.overrides.items())),
                        swept_keys, duration_s, str(logs), v.label, j, sha)  # fmt: skip
            tasks.append((task, v))

    def report(done: int, total: int, row: dict[str, Any]) -> None:
        if progress:
            state = "" if row["status"] == "ok" else f" FAILED: {row['error']}"
            progress(f"[{done}/{total}] closed loop, seed {row['seed']}: {row['variant']} "
                     f"({row.get('task_wall_s', float('nan')):.0f} s){state}")  # fmt: skip

    grid = {"continual": scenario, "arms": list(arms), "seeds": list(seeds), "fixed": fixed,
            "swept": swept, "duration_s": duration_s}  # fmt: skip
    table = sweep([t for t, _ in tasks], folder, scheduler, workers, resume, report, grid=grid)
    by_id = {r["task_id"]: r for r in table.to_dict("records")}
    runs, failed = [], []
    for task, v in tasks:
        row = by_id[task.task_id]
        if row["status"] != "ok":
            failed.append({"arm": v.label, "seed": task.seed, "error": row["error"]})
            continue
        log = Log.load(logs / f"{task.task_id}.npz")
        runs.append(_loop_run(log, v, task, minute_s, minutes, last_minutes))
    arm_rows = [_loop_arm(v, [r for r in runs if r["arm"] == v.label], last_minutes)
                for v in variants]  # fmt: skip
    return {
        "scenario": flown.name, "duration_s": flown.duration_s, "minute_s": minute_s,
        "minutes": minutes, "last_minutes": last_minutes, "seeds": list(seeds),
        "event_times_s": list(event_times(flown)),
        "arms": arm_rows, "runs": runs, "failed": failed,
        "targets": loop_targets(runs, last_minutes),
        "verdicts": verdicts(runs, ("true_live_vel_err_last_mps", "live_vel_err_last_mps",
                                    "tracking_last_m")),
    }  # fmt: skip


def _loop_run(
    log: Log, v: _LoopVariant, task: Task, minute_s: float, minutes: int, last: int
) -> dict[str, Any]:
    """One run's row: per-minute RMS values and the last minutes', learner counts."""
    tables = per_minute(log, minute_s, minutes)
    summary = log.controller_summary
    row: dict[str, Any] = {
        "arm": v.label, "base_arm": v.arm, "controller": v.controller, "seed": task.seed,
        "settings": v.swept, "crashed": log.crashed, "crash_reason": log.crash_reason,
        "learns": learns(v.controller),
        "pos_rmse_m": tables["tracking_m"].span(0, minutes),
        "tracking_per_min_m": tables["tracking_m"].rms().tolist(),
        "tracking_last_m": tables["tracking_m"].last(last),
        "binned": {k: b.as_dict() for k, b in tables.items()},
    }  # fmt: skip
    for key in PREDICTION_KEYS:
        if key in tables:
            stem = key.removesuffix("_mps")
            row[f"{stem}_per_min_mps"] = tables[key].rms().tolist()
            row[f"{stem}_last_mps"] = tables[key].last(last)
    for prefix in ("", "true_"):
        live, frozen = (
            row.get(f"{prefix}live_vel_err_last_mps"),
            row.get(f"{prefix}frozen_vel_err_last_mps"),
        )
        if live is not None and frozen is not None:
            row[f"{prefix}ratio_last"] = live / frozen if frozen > 0 else float("nan")
            row[f"{prefix}ratio_per_min"] = ratios(
                tables[f"{prefix}live_vel_err_mps"], tables[f"{prefix}frozen_vel_err_mps"]
            )
    if "learner_updates" in summary:
        row["learner"] = {k: summary.get(f"learner_{k}", 0) for k in LEARNER_COUNTS} | {
            "applied": summary.get("learner_applied", 0)
        }
    return row


def _loop_arm(v: _LoopVariant, every: Sequence[dict[str, Any]], last: int) -> dict[str, Any]:
    """One variant over its seeds: means and ratios over the runs that did not crash.

    The learner's counts are summed over every run, a crashed one's up to its crash.
    """
    runs = [r for r in every if not r["crashed"]]
    out: dict[str, Any] = {
        "arm": v.label, "base_arm": v.arm, "controller": v.controller, "settings": v.swept,
        "learns": learns(v.controller), "runs": len(every),
        "crashed": len(every) - len(runs),
        "pos_rmse_mean_m": finite_mean([r["pos_rmse_m"] for r in runs]),
        "tracking_per_min_m": mean_lists([r["tracking_per_min_m"] for r in runs]),
        "tracking_last_mean_m": finite_mean([r["tracking_last_m"] for r in runs]),
    }  # fmt: skip
    for key in PREDICTION_KEYS:
        stem = key.removesuffix("_mps")
        if runs and f"{stem}_per_min_mps" in runs[0]:
            out[f"{stem}_per_min_mps"] = mean_lists([r[f"{stem}_per_min_mps"] for r in runs])
            out[f"{stem}_last_mean_mps"] = finite_mean([r[f"{stem}_last_mps"] for r in runs])
    for prefix in ("", "true_"):
        if runs and f"{prefix}ratio_last" in runs[0]:
            out[f"{prefix}ratio_last"] = ratio_ci([r[f"{prefix}ratio_last"] for r in runs])
            out[f"{prefix}ratio_per_min"] = geo_mean_lists(
                [r[f"{prefix}ratio_per_min"] for r in runs]
            )
    if every and "learner" in every[0]:
        out["learner"] = acceptance([r["learner"] for r in every])
    return out


def loop_targets(runs: Sequence[dict[str, Any]], last: int) -> dict[str, Any]:
    """The study's two targets, read from the closed-loop runs.

    * Prediction: per learning arm, the last minutes' live / frozen ratio of the prediction
      error (true states, and estimated), against 0.7.
    * Tracking: the best learning arm (lowest mean over seeds) against the best non-learning
      one (frozen PINN, ``dob``, ``offset-free``), over the flight and over the last minutes,
      against 0.75: the ratio of the means and the paired per-seed ratio with its CI.
    """
    out: dict[str, Any] = {"prediction_ratio_max": 0.7, "tracking_ratio_max": 0.75,
                           "last_minutes": last, "prediction": {}, "tracking": {}}  # fmt: skip
    arms = list(dict.fromkeys(r["arm"] for r in runs))
    for arm in arms:
        mine = [r for r in runs if r["arm"] == arm]
        if mine[0]["learns"] and "true_ratio_last" in mine[0]:
            out["prediction"][arm] = {
                "true": ratio_ci([r["true_ratio_last"] for r in mine]),
                "estimated": ratio_ci([r["ratio_last"] for r in mine]),
            }
    for metric in ("pos_rmse_m", "tracking_last_m"):
        means = {a: finite_mean([r[metric] for r in runs if r["arm"] == a and not r["crashed"]])
                 for a in arms}  # fmt: skip
        learning = {a: m for a, m in means.items() if _arm_learns(runs, a) and np.isfinite(m)}
        fixed = {a: m for a, m in means.items() if not _arm_learns(runs, a) and np.isfinite(m)}
        if not learning or not fixed:
            continue
        best_l, best_f = min(learning, key=learning.get), min(fixed, key=fixed.get)
        rec = {"best_learning": best_l, "best_learning_m": learning[best_l],
               "best_non_learning": best_f, "best_non_learning_m": fixed[best_f],
               "ratio_of_means": learning[best_l] / fixed[best_f]}  # fmt: skip
        pair = compare_arms([r for r in runs if not r["crashed"]], best_l, best_f, metric)
        if pair is not None:
            rec["paired"] = pair
        rec["met"] = bool(rec["ratio_of_means"] <= out["tracking_ratio_max"])
        out["tracking"][metric] = rec
    return out


def _arm_learns(runs: Sequence[dict[str, Any]], arm: str) -> bool:
    return bool(next(r["learns"] for r in runs if r["arm"] == arm))
