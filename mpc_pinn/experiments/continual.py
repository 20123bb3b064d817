"""The continual-learning study (``mpc-pinn continual``): is continual backprop worth it?

Continual backprop (CBP) against plain Adam, against a frozen model and against restarting the
network at every regime change, measured per minute where it matters:

* **Closed loop** (:func:`loop_study`): the arms (:data:`LOOP_ARMS`) fly the scenario
  (``endurance`` by default) on the sweep engine, deterministically (the default settings), with
  ``record_prediction_error`` on and every log kept. From the logs, per minute: tracking RMSE
  (position error after the scenario's metric start, m) and the RMS one-step velocity-prediction
  error (m/s) of the network in use and of the frozen starting network, against the estimated next
  state and, as a diagnostic, on the plant's true states; the live / frozen ratio over the last
  minutes with a bootstrap CI over seeds; the learner's acceptance counts from the run summaries.
  The learner cannot be probed from a sweep's rows or logs, so plasticity is measured in the
  stream.
* **Stream** (:func:`stream_study`): the estimator alone, no MPC. A long stream (30 min by
  default) of the scenario flown again and again with different seeds by a non-learning
  controller (``dob``), so the regime changes every minute, streamed prequentially through an
  :class:`~mpc_pinn.learning.learner.OnlineLearner` per arm (:data:`STREAM_ARMS`, the gate on
  and off): per minute the one-step velocity-prediction RMS error (m/s), and every
  ``probe_every_s`` of stream the live network's plasticity on the latest samples (dead units,
  effective rank of the last hidden layer's features, mean |weight|, units replaced).

The learner of the stream is the closed loop's (``pinn-online``'s resolved
``learner`` settings, :func:`~mpc_pinn.learning.config.loop_learner_config` by default) in
``sync`` mode. It learns from what the controller had: the estimated states and the estimated
mean thrust over each step (the command through the controller's own motor model where it has
motor states), as the PINN controllers' learners do. Its ``units_replaced`` (and the summary's
``replaced_units``) count the units CBP has replaced in the network being trained, as restored:
a rejection, fallback or reset takes CBP's counter back with the weights.

Tuning CBP's replacement rate ρ and maturity m: ``--set KEY=V1,V2`` makes a variant of every
arm whose settings have the key, e.g. on the cheap stream, on tuning seeds::

    mpc-pinn continual endurance --no-loop --seeds 1-3 --stream-min 10 --last-minutes 5 \
        --stream-arms frozen,cbp --set learner.replacement_rate=1e-5,1e-4,1e-3 \
        --set learner.maturity=50,100,500

(``tuning`` in the result ranks the variants by the last minutes' prequential error), or in
the closed loop with ``mpc-pinn sweep endurance --seeds 1-3 --controllers pinn-online --set
learner.replacement_rate=... --set learner.maturity=...``. The CBP-vs-Adam verdicts compare
the arms ``cbp`` and ``adam`` (and their gate-off pair) as labelled, so not swept variants.

:func:`continual` runs both parts and writes ``continual.json``, CSV tables and figures;
:func:`tables` gives the printed summary.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import hashlib
import itertools
import json
import math
import multiprocessing
import os
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mpc_pinn.errors import ConfigError, MpcPinnError
from mpc_pinn.experiments.engine import WORKER_ENV
from mpc_pinn.experiments.fly import scenario_for
from mpc_pinn.experiments.log import Log
from mpc_pinn.experiments.metrics import position_error
from mpc_pinn.experiments.output import output_dir, write_json
from mpc_pinn.experiments.provenance import jsonable, provenance
from mpc_pinn.experiments.registry import (
    check_overrides,
    controller_class,
    entry,
    resolve_settings,
)
from mpc_pinn.experiments.runner import check_scenario, run
from mpc_pinn.experiments.stats import bootstrap_mean_ci, paired
from mpc_pinn.experiments.sweep import Task, scenario_digest, spelled, sweep
from mpc_pinn.files import atomic_path
from mpc_pinn.learning.config import LearnerConfig
from mpc_pinn.tables import apply_overrides, has_key
from mpc_pinn.world.scenario import MAX_CONTROL_STEPS, Scenario, load_scenario

Progress = Callable[[str], None]

#: Length of a "minute" of the per-minute tables, s (a test may use shorter ones).
MINUTE_S = 60.0
#: Minutes at the end of a flight or stream that the last-minute comparisons are over.
LAST_MINUTES = 1
#: Stream time between two plasticity probes, s; each probe uses the samples of this last span.
PROBE_EVERY_S = 10.0
#: Flight i of stream seed s flies the scenario with seed ``FLIGHT_SEED_STRIDE * s + i``.
FLIGHT_SEED_STRIDE = 100
#: Non-learning controller that flies the stream's data.
STREAM_CONTROLLER = "dob"
#: Per-step keys of ``record_prediction_error`` in a log's info (m/s).
PREDICTION_KEYS = (
    "live_vel_err_mps", "frozen_vel_err_mps", "true_live_vel_err_mps", "true_frozen_vel_err_mps",
)  # fmt: skip
#: Plasticity measures of :meth:`~mpc_pinn.learning.learner.OnlineLearner.plasticity`.
PLASTICITY_KEYS = ("dead_unit_fraction", "effective_rank", "mean_abs_weight", "units_replaced")
#: Learner counts of a run's summary (``learner_`` prefixed in a closed-loop summary).
LEARNER_COUNTS = (
    "updates", "proposed", "accepted", "rejected", "expired", "fallbacks", "resets",
    "replaced_units",
)  # fmt: skip

_RECORD = {"record_prediction_error": True}
_NO_GATE = {"learner.gate": False, "learner.monitor": False}


@dataclass(frozen=True)
class LoopArm:
    """One controller configuration of the closed loop.

    Attributes:
        controller: Registry name.
        overrides: Settings by dotted key (as ``--set``), over the study's.
        reset: Restart the learner from the frozen network at the scenario's event times
            (``learner.reset_at_s``).
    """

    controller: str
    overrides: Mapping[str, Any] = field(default_factory=dict)
    reset: bool = False


#: The closed loop's arms by label. ``frozen``, ``cbp``, ``adam``, ``reset`` and the gate-off
#: pair are the continual-learning comparison; the hybrids and the non-learning baselines
#: ``dob``, ``offset-free`` and ``pinn-offline-dob`` (the frozen PINN with the observer, the
#: learning hybrid without its learning) are there for the tracking comparison.
LOOP_ARMS: dict[str, LoopArm] = {
    "frozen": LoopArm("pinn-offline", _RECORD),
    "cbp": LoopArm("pinn-online", _RECORD),
    "adam": LoopArm("pinn-online-adam", _RECORD),
    "reset": LoopArm("pinn-online", _RECORD, reset=True),
    "cbp-nogate": LoopArm("pinn-online", _RECORD | _NO_GATE),
    "adam-nogate": LoopArm("pinn-online-adam", _RECORD | _NO_GATE),
    "pinn-online-dob": LoopArm("pinn-online-dob", _RECORD),
    "pinn-online-kf": LoopArm("pinn-online-kf", _RECORD),
    "dob": LoopArm("dob"),
    "offset-free": LoopArm("offset-free"),
    "pinn-offline-dob": LoopArm("pinn-offline-dob", _RECORD),
}


@dataclass(frozen=True)
class StreamArm:
    """One learner configuration of the stream.

    Attributes:
        learns: Whether it learns (False: the frozen network predicts throughout).
        overrides: :class:`~mpc_pinn.learning.config.LearnerConfig` fields changed.
        reset: Restart from the frozen network at every regime change of the stream (each
            flight's start and each of its events).
    """

    learns: bool = True
    overrides: Mapping[str, Any] = field(default_factory=dict)
    reset: bool = False


_STREAM_NO_GATE = {"gate": False, "monitor": False}
#: The stream's arms by label: each learning rule with the gate (and monitor) on, and off.
STREAM_ARMS: dict[str, StreamArm] = {
    "frozen": StreamArm(learns=False),
    "cbp": StreamArm(),
    "adam": StreamArm(overrides={"cbp": False}),
    "reset": StreamArm(reset=True),
    "cbp-nogate": StreamArm(overrides=_STREAM_NO_GATE),
    "adam-nogate": StreamArm(overrides={"cbp": False, **_STREAM_NO_GATE}),
    "reset-nogate": StreamArm(overrides=_STREAM_NO_GATE, reset=True),
}

#: (CBP arm, Adam arm) pairs of the verdicts.
VERDICT_PAIRS = (("cbp", "adam"), ("cbp-nogate", "adam-nogate"))


# ---------------------------------------------------------------------------------------------
# Per-minute aggregation
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Binned:
    """A signal's sum of squares and sample count per minute, for RMS values of any span.

    Attributes:
        sumsq: Sum of the squared values per minute (the signal's unit squared).
        count: Finite values per minute.
    """

    sumsq: np.ndarray
    count: np.ndarray

    def rms(self) -> np.ndarray:
        """RMS per minute (NaN for a minute without values)."""
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(self.count > 0, np.sqrt(self.sumsq / np.maximum(self.count, 1)), np.nan)

    def last(self, minutes: int = LAST_MINUTES) -> float:
        """RMS over the samples of the last ``minutes`` minutes (NaN without any)."""
        n = int(self.count[-minutes:].sum())
        return float(np.sqrt(self.sumsq[-minutes:].sum() / n)) if n else float("nan")

    def span(self, first: int, stop: int) -> float:
        """RMS over the samples of minutes ``first`` .. ``stop - 1``."""
        n = int(self.count[first:stop].sum())
        return float(np.sqrt(self.sumsq[first:stop].sum() / n)) if n else float("nan")

    def as_dict(self) -> dict[str, list[float]]:
        """JSON form: the sums and counts."""
        return {"sumsq": self.sumsq.tolist(), "count": self.count.tolist()}

    @classmethod
    def from_dict(cls, d: Mapping[str, Sequence[float]]) -> Binned:
        """Inverse of :meth:`as_dict`."""
        return cls(np.asarray(d["sumsq"], dtype=float), np.asarray(d["count"], dtype=np.int64))


def n_minutes(duration_s: float, minute_s: float = MINUTE_S) -> int:
    """Minutes (of ``minute_s``) a span of ``duration_s`` s has; a partial last one counts."""
    return max(1, math.ceil(duration_s / minute_s - 1e-9))


def minute_of(t: np.ndarray, minute_s: float, minutes: int) -> np.ndarray:
    """Index of the minute each time ``t`` (s) falls in; times past the end join the last."""
    return np.minimum(np.floor(np.asarray(t, dtype=float) / minute_s + 1e-9), minutes - 1).astype(
        np.int64
    )


def binned(values: np.ndarray, t: np.ndarray, minute_s: float, minutes: int) -> Binned:
    """Sum of squares and count per minute of ``values`` at times ``t`` (s); NaNs skipped."""
    v = np.asarray(values, dtype=float)
    ok = np.isfinite(v)
    idx = minute_of(t, minute_s, minutes)[ok]
    sumsq = np.bincount(idx, weights=v[ok] ** 2, minlength=minutes)
    count = np.bincount(idx, minlength=minutes)
    return Binned(sumsq.astype(float), count.astype(np.int64))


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


def stream_regime_changes(durations: Sequence[float], events: Sequence[float]) -> tuple[float, ...]:
    """Stream times (s) of the regime changes of flights flown back to back.

    Each flight after the first starts a new regime, and each event at ``events`` (s into a
    flight) inside a flight of ``durations`` (s) is one.
    """
    out: set[float] = set()
    start = 0.0
    for i, d in enumerate(durations):
        if i:
            out.add(round(start, 9))
        out.update(round(start + e, 9) for e in events if 0.0 < e < d - 1e-9)
        start += d
    return tuple(sorted(out))


# ---------------------------------------------------------------------------------------------
# Settings grids
# ---------------------------------------------------------------------------------------------


def _grid(keys: Sequence[str], swept: Mapping[str, Sequence[Any]]) -> list[dict[str, Any]]:
    """Every combination of the swept ``keys``' values (one empty one without keys)."""
    keys = sorted(keys)
    return [dict(zip(keys, values, strict=True)) for values in
            itertools.product(*(swept[k] for k in keys))]  # fmt: skip


def _label(arm: str, values: Mapping[str, Any]) -> str:
    return " ".join([arm, *(f"{k}={spelled(v)}" for k, v in sorted(values.items()))])


def check_arms(names: Sequence[str], known: Mapping[str, Any], option: str) -> list[str]:
    """``names`` as a list, refusing an empty list, an unknown name or a repeated one."""
    names = list(names)
    if not names:
        raise ConfigError(f"{option}: no arms given; available: {', '.join(known)}")
    for name in names:
        if name not in known:
            raise ConfigError(f"{option}: unknown arm {name!r}; available: {', '.join(known)}")
    if len(set(names)) < len(names):
        raise ConfigError(f"{option} names an arm twice: {','.join(names)}")
    return names


def _learns(controller: str) -> bool:
    return has_key(entry(controller).settings_class(), "learner.lr")


# ---------------------------------------------------------------------------------------------
# Closed loop
# ---------------------------------------------------------------------------------------------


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
        for values in _grid(own, swept):
            extra = {"learner.reset_at_s": resets} if arm.reset else {}
            wanted = {**fixed, **values, **arm.overrides, **extra}
            overrides = {k: v for k, v in wanted.items() if has_key(cls, k)}
            out.append(_LoopVariant(_label(name, values), name, arm.controller, overrides, values))
    return out


def loop_study(
    scenario: str = "endurance",
    seeds: Sequence[int] = (10, 11, 12),
    arms: Sequence[str] = tuple(LOOP_ARMS),
    out_dir: str | Path | None = None,
    duration_s: float | None = None,
    workers: int | None = None,
    minute_s: float = MINUTE_S,
    last_minutes: int = LAST_MINUTES,
    fixed: Mapping[str, Any] | None = None,
    swept: Mapping[str, Sequence[Any]] | None = None,
    progress: Progress | None = None,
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
    check_overrides({**fixed, **{k: v[0] for k, v in swept.items()}}, controllers, "--set")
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
        "learns": _learns(v.controller),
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
            row[f"{prefix}ratio_per_min"] = _ratios(
                tables[f"{prefix}live_vel_err_mps"], tables[f"{prefix}frozen_vel_err_mps"]
            )
    if "learner_updates" in summary:
        row["learner"] = {k: summary.get(f"learner_{k}", 0) for k in LEARNER_COUNTS} | {
            "applied": summary.get("learner_applied", 0)
        }
    return row


def _ratios(live: Binned, frozen: Binned) -> list[float]:
    """Per minute, the RMS of ``live`` over that of ``frozen`` (NaN where either has none)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        r = live.rms() / frozen.rms()
    return np.where(np.isfinite(r), r, np.nan).tolist()


def _geo_lists(lists: Sequence[Sequence[float]]) -> list[float]:
    """Element-wise geometric mean over seeds of positive ratios (NaN where none is)."""
    if len(lists) == 0:
        return []
    a = np.asarray(lists, dtype=float)
    with np.errstate(invalid="ignore", divide="ignore"):
        logs = np.where(np.isfinite(a) & (a > 0), np.log(np.where(a > 0, a, 1.0)), np.nan)
    return [float(np.exp(v)) if np.isfinite(v) else float("nan") for v in _mean_lists(logs)]


def _ratio_ci(ratios: Sequence[float]) -> dict[str, Any]:
    """Geometric mean of per-seed ratios with the 95% bootstrap CI of the mean log-ratio."""
    r = np.asarray([x for x in ratios if x is not None and np.isfinite(x) and x > 0], dtype=float)
    if not r.size:
        return {"ratio": float("nan"), "ci_low": float("nan"), "ci_high": float("nan"), "n": 0}
    logs = np.log(r)
    low, high, method = bootstrap_mean_ci(logs)
    return {"ratio": float(np.exp(logs.mean())), "ci_low": float(np.exp(low)),
            "ci_high": float(np.exp(high)), "ci_method": method, "n": int(r.size)}  # fmt: skip


def _mean_lists(lists: Sequence[Sequence[float]]) -> list[float]:
    """Element-wise mean over seeds, NaN-aware (NaN where no seed has a value)."""
    if len(lists) == 0:
        return []
    a = np.asarray(lists, dtype=float)
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(a)
        s = np.where(ok, a, 0.0).sum(axis=0)
        n = ok.sum(axis=0)
    return np.where(n > 0, s / np.maximum(n, 1), np.nan).tolist()


def _acceptance(counts: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Learner counts summed over runs, with accepted / proposed."""
    total = {k: int(sum(int(c.get(k, 0)) for c in counts)) for k in LEARNER_COUNTS}
    prop = total["proposed"]
    total["acceptance_rate"] = total["accepted"] / prop if prop else float("nan")
    return total


def _loop_arm(v: _LoopVariant, every: Sequence[dict[str, Any]], last: int) -> dict[str, Any]:
    """One variant over its seeds: means and ratios over the runs that did not crash.

    The learner's counts are summed over every run, a crashed one's up to its crash.
    """
    runs = [r for r in every if not r["crashed"]]
    out: dict[str, Any] = {
        "arm": v.label, "base_arm": v.arm, "controller": v.controller, "settings": v.swept,
        "learns": _learns(v.controller), "runs": len(every),
        "crashed": len(every) - len(runs),
        "pos_rmse_mean_m": _mean([r["pos_rmse_m"] for r in runs]),
        "tracking_per_min_m": _mean_lists([r["tracking_per_min_m"] for r in runs]),
        "tracking_last_mean_m": _mean([r["tracking_last_m"] for r in runs]),
    }  # fmt: skip
    for key in PREDICTION_KEYS:
        stem = key.removesuffix("_mps")
        if runs and f"{stem}_per_min_mps" in runs[0]:
            out[f"{stem}_per_min_mps"] = _mean_lists([r[f"{stem}_per_min_mps"] for r in runs])
            out[f"{stem}_last_mean_mps"] = _mean([r[f"{stem}_last_mps"] for r in runs])
    for prefix in ("", "true_"):
        if runs and f"{prefix}ratio_last" in runs[0]:
            out[f"{prefix}ratio_last"] = _ratio_ci([r[f"{prefix}ratio_last"] for r in runs])
            out[f"{prefix}ratio_per_min"] = _geo_lists([r[f"{prefix}ratio_per_min"] for r in runs])
    if every and "learner" in every[0]:
        out["learner"] = _acceptance([r["learner"] for r in every])
    return out


def _mean(values: Sequence[float]) -> float:
    v = np.asarray([x for x in values if x is not None], dtype=float)
    v = v[np.isfinite(v)]
    return float(v.mean()) if v.size else float("nan")


def _frame(runs: Sequence[dict[str, Any]], metric: str) -> Any:
    """Rows as the table :func:`~mpc_pinn.experiments.stats.paired` reads."""
    import pandas as pd

    return pd.DataFrame([
        {"scenario": "study", "variant": r["arm"], "seed": r["seed"], "status": "ok",
         "crashed": bool(r.get("crashed", False)), metric: r.get(metric, float("nan"))}
        for r in runs
    ])  # fmt: skip


def compare_arms(
    runs: Sequence[dict[str, Any]], arm: str, baseline: str, metric: str
) -> dict[str, Any] | None:
    """``arm`` against ``baseline`` on the same seeds (:func:`~mpc_pinn.experiments.stats.paired`).

    Returns None when either has no runs. ``mean_diff`` is arm − baseline in the metric's unit,
    with its 95% t-interval and p; ``ratio`` the geometric mean of the per-seed ratios with
    its bootstrap CI; ``verdict``: "within noise" where the interval holds 0 (or there are
    too few pairs for one), else which of the two is lower.
    """
    rows = [r for r in runs if r["arm"] in (arm, baseline) and metric in r]
    if not any(r["arm"] == arm for r in rows) or not any(r["arm"] == baseline for r in rows):
        return None
    p = paired(_frame(rows, metric), baseline=baseline, metric=metric, by=("scenario",))
    rec = {k: (v.item() if hasattr(v, "item") else v) for k, v in p.iloc[0].to_dict().items()}
    low, high = rec["diff_ci_low"], rec["diff_ci_high"]
    if rec["pairs"] < 2 or not (np.isfinite(low) and np.isfinite(high)):
        verdict = f"too few seeds for an interval ({rec['pairs']} pair(s))"
    elif low <= 0 <= high:
        verdict = "within noise"
    else:
        verdict = f"{arm} lower" if high < 0 else f"{baseline} lower"
    return {"metric": metric, **{k: rec[k] for k in (
        "variant", "baseline", "pairs", "mean_diff", "diff_ci_low", "diff_ci_high", "p_value",
        "ratio", "ratio_ci_low", "ratio_ci_high", "win_rate")}, "verdict": verdict}  # fmt: skip


def verdicts(runs: Sequence[dict[str, Any]], metrics: Sequence[str]) -> list[dict[str, Any]]:
    """CBP against Adam (gate on, gate off) on each metric, where both arms ran."""
    out = []
    for arm, base in VERDICT_PAIRS:
        for metric in metrics:
            rec = compare_arms(runs, arm, base, metric)
            if rec is not None:
                out.append(rec)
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
                "true": _ratio_ci([r["true_ratio_last"] for r in mine]),
                "estimated": _ratio_ci([r["ratio_last"] for r in mine]),
            }
    for metric in ("pos_rmse_m", "tracking_last_m"):
        means = {a: _mean([r[metric] for r in runs if r["arm"] == a and not r["crashed"]])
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


# ---------------------------------------------------------------------------------------------
# Stream: data
# ---------------------------------------------------------------------------------------------


class _Recorder:
    """Mixin for a controller: remembers each step as its learner would be given it."""

    recorded: list[tuple[np.ndarray, ...]]

    def observe(self, transition: Any) -> None:
        thrust_of = getattr(self, "effective_thrust", None)
        thrust = transition.u if thrust_of is None else thrust_of(transition)
        self.recorded.append((transition.x, np.asarray(thrust, dtype=float), transition.x_next,
                              transition.x_true, transition.x_true_next))  # fmt: skip
        super().observe(transition)  # type: ignore[misc]


def fly_segment(
    scenario: str,
    seed: int,
    duration_s: float,
    controller: str = STREAM_CONTROLLER,
    overrides: Mapping[str, Any] | None = None,
) -> dict[str, np.ndarray]:
    """Fly one segment of a stream; its samples as the learner of a PINN controller sees them.

    Returns:
        ``x``, ``y`` (estimated state and next state, (n, 13)), ``u`` (the estimated mean
        thrust over the step, N, (n, 4): the command through the controller's motor model, or
        the command), ``x_true``, ``y_true`` (the plant's true states, (n, 13)).

    Raises:
        MpcPinnError: The flight crashed (a stream needs every sample).
    """
    sc, _ = scenario_for(scenario, duration_s=duration_s, seed=seed)
    cls = controller_class(controller)
    wanted = dict(overrides or {})
    settings_cls = entry(controller).settings_class()
    settings = resolve_settings(
        controller, sc, {k: v for k, v in wanted.items() if has_key(settings_cls, k)}
    )
    made: list[Any] = []

    def factory(traj: Any, params: Any, dt: float) -> Any:
        recording = type(f"Recording{cls.__name__}", (_Recorder, cls), {})
        ctrl = recording(traj, params, dt, settings)
        ctrl.recorded = []
        made.append(ctrl)
        return ctrl

    log = run(sc, factory)
    if log.crashed:
        raise MpcPinnError(f"stream flight {sc.name} seed {seed} crashed: {log.crash_reason}")
    rec = made[0].recorded
    cols = [np.asarray([r[i] for r in rec], dtype=float) for i in range(5)]
    return dict(zip(("x", "u", "y", "x_true", "y_true"), cols, strict=True))


@dataclass(frozen=True)
class StreamPlan:
    """How a stream is made: flights of a scenario back to back.

    Attributes:
        scenario: Scenario name or file (as the sweep names it).
        seed: The stream's seed; flight i has seed ``FLIGHT_SEED_STRIDE * seed + i``.
        durations: Each flight's duration, s.
        events: The scenario's event times inside a flight, s.
        controller: The non-learning controller that flies it.
        scenario_sha: Hash of the scenario file's text.
    """

    scenario: str
    seed: int
    durations: tuple[float, ...]
    events: tuple[float, ...]
    controller: str = STREAM_CONTROLLER
    scenario_sha: str = ""

    @property
    def flight_seeds(self) -> tuple[int, ...]:
        """The seed of each flight."""
        return tuple(FLIGHT_SEED_STRIDE * self.seed + i for i in range(len(self.durations)))

    @property
    def regime_changes(self) -> tuple[float, ...]:
        """Stream times of the regime changes, s."""
        return stream_regime_changes(self.durations, self.events)

    @property
    def key(self) -> str:
        """A hash of everything that decides the stream's samples."""
        text = json.dumps(jsonable(dataclasses.asdict(self)), sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:16]


def stream_plan(
    scenario: str, seed: int, stream_s: float, flight_s: float, controller: str = STREAM_CONTROLLER
) -> StreamPlan:
    """Flights of ``flight_s`` (s; the last one shorter) until ``stream_s`` s are flown."""
    name, sha = scenario_digest(scenario)
    n = max(1, math.ceil(stream_s / flight_s - 1e-9))
    durations = [flight_s] * (n - 1) + [stream_s - (n - 1) * flight_s]
    events = sorted({float(e.at_s) for e in load_scenario(scenario).events if e.at_s > 0})
    return StreamPlan(name, int(seed), tuple(float(d) for d in durations), tuple(events),
                      controller, sha)  # fmt: skip


# ---------------------------------------------------------------------------------------------
# Stream: prequential learning
# ---------------------------------------------------------------------------------------------


def prequential(
    net: Any,
    data: Mapping[str, np.ndarray],
    config: LearnerConfig,
    learns: bool = True,
    probe_every: int = 0,
) -> dict[str, Any]:
    """Stream ``data`` through an :class:`~mpc_pinn.learning.learner.OnlineLearner`.

    Each sample is predicted by the live network in place before the learner is given it (a
    reset at that sample, or an update it completes, acts from the next sample on); the
    predictions are made in batches between network changes, which gives the same numbers
    as predicting one sample at a time.

    Args:
        net: The starting network (not modified).
        data: ``x``, ``u``, ``y`` (what the learner is given) and ``x_true``, ``y_true``.
        config: Learner settings (``mode`` is not read: this is the synchronous learner).
        learns: False: nothing is pushed; the starting network predicts throughout.
        probe_every: Samples between plasticity probes, each on the last this-many samples
            (0: no probes).

    Returns:
        ``err`` and ``err_true``, |v_pred − v_next| (m/s, (n,)) against the estimated next
        state and on the true states, the same for the frozen network (``frozen_err``,
        ``frozen_err_true``), ``probes`` (sample index and :data:`PLASTICITY_KEYS`) and the
        learner's ``summary``.
    """
    import torch

    from mpc_pinn.learning.learner import OnlineLearner

    x, u, y = (np.asarray(data[k], dtype=float) for k in ("x", "u", "y"))
    xt, yt = np.asarray(data["x_true"], dtype=float), np.asarray(data["y_true"], dtype=float)
    n = len(x)
    learner = OnlineLearner(net, config)
    err, err_true = np.full(n, np.nan), np.full(n, np.nan)

    def vel(model: Any, states: np.ndarray, thrusts: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            out = model(torch.as_tensor(states, dtype=torch.float64),
                        torch.as_tensor(thrusts, dtype=torch.float64))  # fmt: skip
        return out[..., 7:10].double().numpy()

    def flush(start: int, stop: int, model: Any) -> None:
        if stop > start:
            s = slice(start, stop)
            err[s] = np.linalg.norm(vel(model, x[s], u[s]) - y[s, 7:10], axis=1)
            err_true[s] = np.linalg.norm(vel(model, xt[s], u[s]) - yt[s, 7:10], axis=1)

    frozen = np.linalg.norm(vel(net, x, u) - y[:, 7:10], axis=1)
    frozen_true = np.linalg.norm(vel(net, xt, u) - yt[:, 7:10], axis=1)
    probes: list[dict[str, Any]] = []
    start, live = 0, learner.net
    for i in range(n):
        if learns:
            learner.add(x[i], u[i], y[i])
            if learner.net is not live:  # a reset at this sample: it was predicted before
                flush(start, i + 1, live)
                start, live = i + 1, learner.net
            if learner.ready:
                learner.update()
                if learner.net is not live:
                    flush(start, i + 1, live)
                    start, live = i + 1, learner.net
        if probe_every and (i + 1) % probe_every == 0:
            window = slice(i + 1 - probe_every, i + 1)
            probes.append({"sample": i + 1, **learner.plasticity(x[window], u[window])})
    flush(start, n, live)
    summary = learner.summary() if learns else {}
    return {"err": err, "err_true": err_true, "frozen_err": frozen, "frozen_err_true": frozen_true,
            "probes": probes, "summary": summary}  # fmt: skip


def stream_learner_config(
    scenario: Scenario | None = None, fixed: Mapping[str, Any] | None = None
) -> LearnerConfig:
    """The closed loop's learner (``pinn-online``'s resolved ``learner``) in ``sync`` mode.

    ``fixed``: ``learner.*`` settings (dotted, as ``--set``) over it.
    """
    own = {k: v for k, v in (fixed or {}).items() if k.startswith("learner.")}
    learner = resolve_settings("pinn-online", scenario, own).learner
    return dataclasses.replace(learner, mode="sync")


def _stream_config(
    base: LearnerConfig, arm: StreamArm, values: Mapping[str, Any], resets: Sequence[float]
) -> LearnerConfig:
    """``base`` with the swept values, then the arm's own settings and resets."""
    mine = {k.removeprefix("learner."): v for k, v in values.items()}
    mine |= dict(arm.overrides)
    if arm.reset:
        mine["reset_at_s"] = list(resets)
    return apply_overrides(base, mine, "stream") if mine else base


# ---------------------------------------------------------------------------------------------
# Stream: jobs (run in worker processes, or here with workers = 0)
# ---------------------------------------------------------------------------------------------


def _stream_path(folder: Path, plan: StreamPlan) -> Path:
    return folder / f"stream_seed{plan.seed}_{plan.key}.npz"


def _fly_stream_job(plan: StreamPlan, i: int, path: str) -> str:
    """Fly flight ``i`` of ``plan`` into ``path`` (npz)."""
    from mpc_pinn.learning.learner import set_torch_threads

    set_torch_threads(1)
    seg = fly_segment(plan.scenario, plan.flight_seeds[i], plan.durations[i], plan.controller)
    with atomic_path(path) as tmp:
        np.savez_compressed(tmp, **seg)
    return path


def _arm_job(
    stream_file: str,
    checkpoint: str,
    config: LearnerConfig,
    learns: bool,
    probe_every: int,
    dt: float,
    minute_s: float,
    minutes: int,
) -> dict[str, Any]:
    """One arm on one stream: per-minute sums, probes (with stream time, s), summary."""
    from mpc_pinn.learning.checkpoint import load_checkpoint
    from mpc_pinn.learning.learner import set_torch_threads

    set_torch_threads(1)
    net, _ = load_checkpoint(checkpoint)
    with np.load(stream_file) as f:
        data = {k: f[k] for k in ("x", "u", "y", "x_true", "y_true")}
    tic = time.perf_counter()
    res = prequential(net, data, config, learns, probe_every)
    t = np.arange(len(data["x"])) * dt
    out: dict[str, Any] = {
        name: binned(res[name], t, minute_s, minutes).as_dict()
        for name in ("err", "err_true", "frozen_err", "frozen_err_true")
    }
    out["probes"] = [{"t_s": p.pop("sample") * dt, **p} for p in res["probes"]]
    out["summary"] = {k: v for k, v in res["summary"].items() if not isinstance(v, dict)}
    out["wall_s"] = time.perf_counter() - tic
    return out


def _timed(fn: Callable[..., Any], args: tuple[Any, ...]) -> tuple[Any, float]:
    """``fn(*args)`` and its wall time (s), measured where it runs."""
    tic = time.perf_counter()
    return fn(*args), time.perf_counter() - tic


@contextmanager
def _worker_env() -> Iterator[None]:
    """One BLAS / torch thread in the worker processes started inside the block."""
    saved = {k: os.environ.get(k) for k in WORKER_ENV}
    os.environ.update(WORKER_ENV)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _run_jobs(
    jobs: Sequence[tuple[str, Callable[..., Any], tuple[Any, ...]]],
    workers: int | None,
    done: Callable[[str, Any, float], None],
) -> dict[str, Any]:
    """Run ``(name, function, args)`` jobs; ``done(name, result, its wall s)`` as each ends.

    ``workers``: processes (spawned; default one per core); 0 runs them here one after another.
    A job that raises stops the rest and is raised as an MpcPinnError naming the job.
    """
    results: dict[str, Any] = {}
    if workers == 0:
        for name, fn, args in jobs:
            results[name], wall = _timed(fn, args)
            done(name, results[name], wall)
        return results
    n = workers or os.cpu_count() or 1
    ctx = multiprocessing.get_context("spawn")
    with _worker_env(), concurrent.futures.ProcessPoolExecutor(n, mp_context=ctx) as pool:
        futures = {pool.submit(_timed, fn, args): name for name, fn, args in jobs}
        try:
            for fut in concurrent.futures.as_completed(futures):
                name = futures[fut]
                try:
                    results[name], wall = fut.result()
                except MpcPinnError:
                    raise
                except Exception as err:
                    raise MpcPinnError(f"{name} failed: {type(err).__name__}: {err}") from err
                done(name, results[name], wall)
        except BaseException:
            for fut in futures:
                fut.cancel()
            raise
    return results


# ---------------------------------------------------------------------------------------------
# Stream: the study
# ---------------------------------------------------------------------------------------------


def stream_study(
    scenario: str = "endurance",
    seeds: Sequence[int] = (10, 11, 12),
    stream_min: float = 30.0,
    arms: Sequence[str] = tuple(STREAM_ARMS),
    out_dir: str | Path | None = None,
    flight_s: float | None = None,
    workers: int | None = None,
    minute_s: float = MINUTE_S,
    last_minutes: int = LAST_MINUTES,
    fixed: Mapping[str, Any] | None = None,
    swept: Mapping[str, Sequence[Any]] | None = None,
    probe_every_s: float = PROBE_EVERY_S,
    controller: str = STREAM_CONTROLLER,
    progress: Progress | None = None,
    resume: bool = False,
) -> dict[str, Any]:
    """Stream ``stream_min`` minutes of the scenario through each arm's learner, per seed.

    The stream of seed s is the scenario flown by ``controller`` back to back, flights of
    ``flight_s`` (default: the scenario's duration) with seeds ``FLIGHT_SEED_STRIDE * s + i``;
    it is kept in ``OUT/stream`` (``resume`` reuses a stream and the arms' results found
    there for the same settings). ``fixed`` ``learner.*`` settings apply to every arm; each
    value of a swept ``learner.*`` key makes a variant of each learning arm.

    Returns:
        ``runs`` (per arm and seed: per-minute RMS errors of the arm and of the frozen
        network, against the estimated next state and on the true states, the last minutes'
        ratio, plasticity probes, learner counts), ``arms`` (per variant over seeds),
        ``verdicts`` and, with swept keys, ``tuning`` (variants by the last minutes' error).
    """
    fixed, swept = dict(fixed or {}), {k: list(v) for k, v in (swept or {}).items()}
    for key in [*fixed, *swept]:
        if not key.startswith("learner."):
            raise ConfigError(f"--set {key}: the stream takes only learner.* settings")
    sc0 = load_scenario(scenario)
    check_scenario(sc0)
    flight_s = float(flight_s or sc0.duration_s)
    scenario_for(sc0, duration_s=flight_s)  # refuses a bad flight length
    stream_s = float(stream_min) * minute_s
    minutes = n_minutes(stream_s, minute_s)
    base = stream_learner_config(sc0, fixed)
    _check_stream_controller(controller, sc0)
    checkpoint = resolve_settings("pinn-online", sc0).pinn.checkpoint
    if not checkpoint:
        from mpc_pinn.learning.checkpoint import shipped_checkpoint
        from mpc_pinn.learning.pinn_mpc import DEFAULT_STRUCTURE

        checkpoint = str(shipped_checkpoint(DEFAULT_STRUCTURE))
    out = Path(out_dir) if out_dir is not None else output_dir(None, "continual")
    folder = out / "stream"
    (folder / "arms").mkdir(parents=True, exist_ok=True)
    plans = {s: stream_plan(scenario, s, stream_s, flight_s, controller) for s in seeds}
    dt = sc0.sim.dt
    probe_every = max(1, round(probe_every_s / dt)) if probe_every_s > 0 else 0
    variants: list[tuple[str, str, dict[str, Any]]] = []  # (label, arm, swept values)
    for name in arms:
        grid = _grid(list(swept), swept) if STREAM_ARMS[name].learns else [{}]
        variants += [(_label(name, values), name, values) for values in grid]
    configs = {
        (s, label): _stream_config(base, STREAM_ARMS[arm], values, plans[s].regime_changes)
        for s in seeds
        for label, arm, values in variants
    }
    say = progress or (lambda msg: None)

    # 1. The streams' flights.
    fly_jobs = []
    for s, plan in plans.items():
        path = _stream_path(folder, plan)
        if resume and path.is_file():
            continue
        for i in range(len(plan.durations)):
            part = folder / f".part_seed{s}_{i}_{plan.key}.npz"
            fly_jobs.append((f"stream seed {s} flight {i + 1}/{len(plan.durations)}",
                             _fly_stream_job, (plan, i, str(part))))  # fmt: skip
    total = len(fly_jobs)
    count = iter(range(1, total + 1))
    _run_jobs(fly_jobs, workers,
              lambda n, r, w: say(f"[{next(count)}/{total}] {n} flown ({w:.0f} s)"))  # fmt: skip
    for s, plan in plans.items():
        path = _stream_path(folder, plan)
        if resume and path.is_file():
            continue
        parts = [folder / f".part_seed{s}_{i}_{plan.key}.npz" for i in range(len(plan.durations))]
        arrays: dict[str, list[np.ndarray]] = {}
        for p in parts:
            with np.load(p) as f:
                for k in f.files:
                    arrays.setdefault(k, []).append(f[k])
        with atomic_path(path) as tmp:
            np.savez_compressed(tmp, **{k: np.concatenate(v) for k, v in arrays.items()})
        for p in parts:
            p.unlink()

    # 2. Every arm on every stream.
    arm_jobs, cached = [], {}
    keys: dict[tuple[int, str], Path] = {}
    for s, plan in plans.items():
        for label, _arm, _ in variants:
            cfg = configs[(s, label)]
            learns = STREAM_ARMS[_arm].learns
            ident = json.dumps(jsonable([plan.key, label, cfg, learns, probe_every, minute_s,
                                         minutes, checkpoint]), sort_keys=True)  # fmt: skip
            file = folder / "arms" / f"{hashlib.sha256(ident.encode()).hexdigest()[:16]}.json"
            keys[(s, label)] = file
            if resume and file.is_file():
                cached[(s, label)] = json.loads(file.read_text())
                continue
            arm_jobs.append((f"stream seed {s}: {label}", _arm_job,
                             (str(_stream_path(folder, plan)), checkpoint, cfg, learns,
                              probe_every, dt, minute_s, minutes)))  # fmt: skip
    total = len(arm_jobs)
    count = iter(range(1, total + 1))
    results = _run_jobs(
        arm_jobs, workers, lambda n, r, w: say(f"[{next(count)}/{total}] {n} ({w:.0f} s)")
    )
    runs = []
    for s, plan in plans.items():
        for label, arm, values in variants:
            res = cached.get((s, label)) or results[f"stream seed {s}: {label}"]
            write_json(keys[(s, label)], res)
            runs.append(_stream_run(res, label, arm, values, s, plan, configs[(s, label)],
                                    last_minutes))  # fmt: skip
    arm_rows = [_stream_arm([r for r in runs if r["arm"] == label], label, arm, values)
                for label, arm, values in variants]  # fmt: skip
    result: dict[str, Any] = {
        "scenario": plans[seeds[0]].scenario if seeds else scenario, "stream_s": stream_s,
        "flight_s": flight_s, "minute_s": minute_s, "minutes": minutes,
        "last_minutes": last_minutes, "seeds": list(seeds), "controller": controller,
        "checkpoint": checkpoint, "probe_every_s": probe_every * dt,
        "learner": base, "plans": {str(s): dataclasses.asdict(p) | {
            "flight_seeds": p.flight_seeds, "regime_changes_s": p.regime_changes}
            for s, p in plans.items()},
        "arms": arm_rows, "runs": runs,
        "verdicts": verdicts(runs, ("err_true_last_mps", "err_last_mps")),
    }  # fmt: skip
    if swept:
        result["tuning"] = tuning(arm_rows)
    return result


def _stream_run(
    res: Mapping[str, Any],
    label: str,
    arm: str,
    values: Mapping[str, Any],
    seed: int,
    plan: StreamPlan,
    config: LearnerConfig,
    last: int,
) -> dict[str, Any]:
    tables = {k: Binned.from_dict(res[k]) for k in ("err", "err_true", "frozen_err",
                                                     "frozen_err_true")}  # fmt: skip
    row: dict[str, Any] = {"arm": label, "base_arm": arm, "settings": dict(values),
                           "seed": seed, "crashed": False,
                           "learns": STREAM_ARMS[arm].learns,
                           "resets_at_s": list(config.reset_at_s)}  # fmt: skip
    for k, b in tables.items():
        row[f"{k}_per_min_mps"] = b.rms().tolist()
        row[f"{k}_last_mps"] = b.last(last)
        row[f"{k}_all_mps"] = b.span(0, len(b.count))
    for prefix in ("", "_true"):
        row[f"ratio{prefix}_per_min"] = _ratios(
            tables[f"err{prefix}"], tables[f"frozen_err{prefix}"]
        )
        frozen = row[f"frozen_err{prefix}_last_mps"]
        row[f"ratio{prefix}_last"] = row[f"err{prefix}_last_mps"] / frozen if frozen > 0 else (
            float("nan"))  # fmt: skip
    row["probes"] = list(res["probes"])
    row["learner"] = {k: res["summary"].get(k, 0) for k in (*LEARNER_COUNTS, "refused")}
    row["wall_s"] = res.get("wall_s", float("nan"))
    row["binned"] = {k: res[k] for k in tables}
    return row


def _stream_arm(
    runs: Sequence[dict[str, Any]], label: str, arm: str, values: Mapping[str, Any]
) -> dict[str, Any]:
    out: dict[str, Any] = {"arm": label, "base_arm": arm, "settings": dict(values),
                           "learns": STREAM_ARMS[arm].learns, "runs": len(runs)}  # fmt: skip
    for k in ("err", "err_true", "frozen_err", "frozen_err_true"):
        out[f"{k}_per_min_mps"] = _mean_lists([r[f"{k}_per_min_mps"] for r in runs])
        out[f"{k}_last_mean_mps"] = _mean([r[f"{k}_last_mps"] for r in runs])
        out[f"{k}_all_mean_mps"] = _mean([r[f"{k}_all_mps"] for r in runs])
    out["ratio_last"] = _ratio_ci([r["ratio_last"] for r in runs])
    out["ratio_true_last"] = _ratio_ci([r["ratio_true_last"] for r in runs])
    out["ratio_per_min"] = _geo_lists([r["ratio_per_min"] for r in runs])
    out["ratio_true_per_min"] = _geo_lists([r["ratio_true_per_min"] for r in runs])
    probes = [r["probes"] for r in runs if r["probes"]]
    if probes:
        n = min(len(p) for p in probes)
        out["plasticity"] = {"t_s": [probes[0][i]["t_s"] for i in range(n)]} | {
            k: _mean_lists([[p[i][k] for i in range(n)] for p in probes]) for k in PLASTICITY_KEYS
        }
    if out["learns"]:
        out["learner"] = _acceptance([r["learner"] for r in runs])
    return out


def tuning(arm_rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """The swept variants of the learning arms, best first by the last minutes' error.

    The score is the mean over seeds of the last minutes' prequential error against the
    estimated next state (what a learner on a vehicle can measure), m/s; the error on the true
    states is beside it.
    """
    rows = [
        {"arm": a["arm"], "base_arm": a["base_arm"], "settings": a["settings"],
         "err_last_mean_mps": a["err_last_mean_mps"],
         "err_true_last_mean_mps": a["err_true_last_mean_mps"],
         "ratio_true_last": a["ratio_true_last"]["ratio"]}
        for a in arm_rows if a["learns"] and a["settings"]
    ]  # fmt: skip
    return sorted(rows, key=lambda r: (r["base_arm"], _finite(r["err_last_mean_mps"])))


def _finite(x: float) -> float:
    return x if np.isfinite(x) else float("inf")


# ---------------------------------------------------------------------------------------------
# The whole study: outputs
# ---------------------------------------------------------------------------------------------


def continual(
    scenario: str = "endurance",
    seeds: Sequence[int] = (10, 11, 12),
    out_dir: str | Path | None = None,
    loop_arms: Sequence[str] | None = tuple(LOOP_ARMS),
    stream_arms: Sequence[str] | None = tuple(STREAM_ARMS),
    duration_s: float | None = None,
    stream_min: float = 30.0,
    minute_s: float = MINUTE_S,
    last_minutes: int = LAST_MINUTES,
    workers: int | None = None,
    fixed: Mapping[str, Any] | None = None,
    swept: Mapping[str, Sequence[Any]] | None = None,
    stream_seeds: Sequence[int] | None = None,
    probe_every_s: float = PROBE_EVERY_S,
    stream_controller: str = STREAM_CONTROLLER,
    progress: Progress | None = None,
    note: Progress | None = None,
    resume: bool = False,
    scheduler: str | None = None,
) -> tuple[dict[str, Any], Path]:
    """Run the closed loop and the stream; write ``continual.json``, CSV tables and figures.

    Args:
        scenario: Scenario name or file.
        seeds: Closed-loop seeds (and the stream's, unless ``stream_seeds``).
        out_dir: Output folder (default: a fresh ``runs/continual-TIMESTAMP``).
        loop_arms: Closed-loop arms (:data:`LOOP_ARMS`); None or empty: no closed loop.
        stream_arms: Stream arms (:data:`STREAM_ARMS`); None or empty: no stream.
        duration_s: Flight duration (closed loop and each flight of the stream), s.
        stream_min: Stream length in minutes (of ``minute_s``).
        minute_s: Length of a minute of the tables, s.
        last_minutes: Minutes at the end that the last-minute comparisons are over.
        workers: Worker processes (default: one per core; 0: everything in this process).
        fixed: Settings by dotted key applied to every arm that has them.
        swept: Settings by dotted key with several values: one variant per value.
        stream_seeds: The stream's seeds (default ``seeds``).
        probe_every_s: Stream time between plasticity probes, s.
        stream_controller: The non-learning controller that flies the stream.
        progress: Gets a line per finished flight or arm.
        note: Gets what ``duration_s`` changed in the scenario, and other notes.
        resume: Finish an interrupted study in ``out_dir``.
        scheduler: Address of a Dask scheduler for the closed loop.

    Raises:
        ConfigError: A bad arm, seed, length or setting (before anything is flown).
    """
    say = note or (lambda msg: None)
    fixed, swept = dict(fixed or {}), {k: list(v) for k, v in (swept or {}).items()}
    loop_arms = check_arms(loop_arms, LOOP_ARMS, "--arms") if loop_arms else []
    stream_arms = check_arms(stream_arms, STREAM_ARMS, "--stream-arms") if stream_arms else []
    if not loop_arms and not stream_arms:
        raise ConfigError("nothing to run: both the closed loop and the stream are off")
    seeds = _check_seeds(seeds, "--seeds")
    stream_seeds = _check_seeds(stream_seeds, "--stream-seeds") if stream_seeds else seeds
    for name, value in (("--minute-s", minute_s), ("--stream-min", stream_min)):
        if not (math.isfinite(value) and value > 0):
            raise ConfigError(f"{name} must be a number > 0, got {value!r}")
    if not (math.isfinite(probe_every_s) and probe_every_s >= 0):
        raise ConfigError(f"--probe-every-s must be >= 0 s (0: no probes), got {probe_every_s!r}")
    if not (isinstance(last_minutes, int) and last_minutes >= 1):
        raise ConfigError(f"--last-minutes must be an integer >= 1, got {last_minutes!r}")
    if workers is not None and workers < 0:  # the stream's pool would raise ValueError, late
        raise ConfigError(f"--workers must be >= 0, got {workers}")
    sc0 = load_scenario(scenario)
    flown, notes = scenario_for(sc0, duration_s=duration_s)
    for text in notes:
        say(text)
    dt = flown.sim.dt
    if minute_s < dt:  # minutes are binned control steps: a shorter one holds none
        raise ConfigError(f"--minute-s must be at least one control step ({dt:.4g} s), got "
                          f"{minute_s!r}")  # fmt: skip
    if stream_arms and not stream_min * minute_s <= MAX_CONTROL_STEPS * dt:  # inf too
        raise ConfigError(f"--stream-min {stream_min!r} of {minute_s:g} s is more than "
                          f"{MAX_CONTROL_STEPS:.0e} control steps")  # fmt: skip
    if stream_arms:  # each flight of the stream, the last (shorter) one too, is a run
        last = stream_plan(scenario, 0, stream_min * minute_s, flown.duration_s).durations[-1]
        if last < dt:
            raise ConfigError(f"--stream-min {stream_min!r} of {minute_s:g} s in flights of "
                              f"{flown.duration_s:g} s leaves a last flight of {last:.3g} s, "
                              f"shorter than a control step ({dt:.4g} s)")  # fmt: skip
    loop_minutes = n_minutes(flown.duration_s, minute_s)
    stream_minutes = n_minutes(stream_min * minute_s, minute_s)
    if loop_arms and last_minutes > loop_minutes:
        raise ConfigError(f"--last-minutes {last_minutes} is more than the flight's "
                          f"{loop_minutes} minute(s) of {minute_s:g} s")  # fmt: skip
    if stream_arms and last_minutes > stream_minutes:
        raise ConfigError(f"--last-minutes {last_minutes} is more than the stream's "
                          f"{stream_minutes} minute(s)")  # fmt: skip
    if stream_arms:
        _check_stream_controller(stream_controller, sc0)
        for key in [*fixed, *swept]:
            if not key.startswith("learner.") and not loop_arms:
                raise ConfigError(f"--set {key}: the stream takes only learner.* settings")
        stream_learner_config(sc0, {**fixed, **{k: v[0] for k, v in swept.items()}})
    if loop_arms and any(LOOP_ARMS[a].reset for a in loop_arms) and not event_times(flown):
        say(f"{flown.name}: no events inside the {flown.duration_s:g} s flight; the reset arm "
            "never resets")  # fmt: skip
    out = output_dir(out_dir, "continual")
    result: dict[str, Any] = {}
    stream_fixed = {k: v for k, v in fixed.items() if k.startswith("learner.")}
    stream_swept = {k: v for k, v in swept.items() if k.startswith("learner.")}
    if loop_arms:
        result["loop"] = loop_study(scenario, seeds, loop_arms, out, duration_s, workers,
                                    minute_s, last_minutes, fixed, swept, progress, resume,
                                    scheduler)  # fmt: skip
    if stream_arms:
        result["stream"] = stream_study(scenario, stream_seeds, stream_min, stream_arms, out,
                                        flown.duration_s, workers, minute_s, last_minutes,
                                        stream_fixed, stream_swept, probe_every_s,
                                        stream_controller, progress, resume)  # fmt: skip
    record = provenance(scenario=flown, seeds=list(seeds), stream_seeds=list(stream_seeds),
                        loop_arms=loop_arms,
                        stream_arms=stream_arms, fixed=fixed, swept=swept, minute_s=minute_s,
                        last_minutes=last_minutes, stream_min=stream_min, workers=workers,
                        stream_controller=stream_controller,
                        flight_seed_stride=FLIGHT_SEED_STRIDE)  # fmt: skip
    write_json(out / "continual.json", {"provenance": record, **result})
    write_tables(result, out)
    plot_study(result, out)
    return result, out


def _check_stream_controller(controller: str, scenario: Scenario) -> None:
    """Refuse an unknown stream controller, or one that learns (its data would move with it)."""
    resolve_settings(controller, scenario, None, "--stream-controller")
    if _learns(controller):
        raise ConfigError(
            f"--stream-controller {controller!r} learns: the stream needs a non-learning one"
        )


def _check_seeds(seeds: Sequence[int], option: str) -> list[int]:
    seeds = [int(s) for s in seeds]
    if not seeds or min(seeds) < 0 or len(set(seeds)) < len(seeds):
        raise ConfigError(f"{option} must be distinct integers >= 0, got {seeds}")
    return seeds


def write_tables(result: Mapping[str, Any], out: Path) -> list[Path]:
    """CSV tables of the study in ``out``: per minute, per arm, plasticity."""
    import pandas as pd

    paths = []

    def save(rows: list[dict[str, Any]], name: str) -> None:
        if rows:
            path = out / name
            with atomic_path(path) as tmp:
                pd.DataFrame(rows).to_csv(tmp, index=False)
            paths.append(path)

    loop = result.get("loop")
    if loop:
        rows = []
        for r in loop["runs"]:
            for m in range(loop["minutes"]):
                rec = {"arm": r["arm"], "controller": r["controller"], "seed": r["seed"],
                       "minute": m + 1, "tracking_rmse_m": r["tracking_per_min_m"][m]}  # fmt: skip
                for key in PREDICTION_KEYS:
                    stem = key.removesuffix("_mps")
                    if f"{stem}_per_min_mps" in r:
                        rec[key] = r[f"{stem}_per_min_mps"][m]
                rows.append(rec)
        save(rows, "loop_per_minute.csv")
        save([_flat_arm(a) for a in loop["arms"]], "loop_arms.csv")
    stream = result.get("stream")
    if stream:
        rows = []
        for r in stream["runs"]:
            for m in range(stream["minutes"]):
                rows.append({"arm": r["arm"], "seed": r["seed"], "minute": m + 1} | {
                    f"{k}_mps": r[f"{k}_per_min_mps"][m]
                    for k in ("err", "err_true", "frozen_err", "frozen_err_true")
                })  # fmt: skip
        save(rows, "stream_per_minute.csv")
        save([{"arm": r["arm"], "seed": r["seed"], **p} for r in stream["runs"]
              for p in r["probes"]], "stream_plasticity.csv")  # fmt: skip
        save([_flat_arm(a) for a in stream["arms"]], "stream_arms.csv")
        if stream.get("tuning"):
            save([{**t, "settings": json.dumps(t["settings"])} for t in stream["tuning"]],
                 "stream_tuning.csv")  # fmt: skip
    return paths


def _flat_arm(a: Mapping[str, Any]) -> dict[str, Any]:
    """An arm's scalar numbers as one CSV row (per-minute lists left to the per-minute table)."""
    out: dict[str, Any] = {}
    for k, v in a.items():
        if isinstance(v, Mapping) and k != "settings":
            out.update({f"{k}_{kk}": vv for kk, vv in v.items() if not isinstance(vv, list)})
        elif k == "settings":
            out[k] = json.dumps(jsonable(v), sort_keys=True)
        elif not isinstance(v, list):
            out[k] = v
    return out


def plot_study(result: Mapping[str, Any], out: Path) -> list[Path]:
    """Figures: per-minute prediction error and tracking per arm; plasticity over time."""
    import matplotlib.pyplot as plt

    from mpc_pinn.experiments.plots import save_figure

    paths = []
    loop = result.get("loop")
    if loop and loop["arms"]:
        minutes = np.arange(1, loop["minutes"] + 1)
        fig, axes = plt.subplots(2, 2, figsize=(12, 8), sharex=True)
        for col, prefix, title in ((0, "true_", "on the true states"),
                                   (1, "", "against the estimated next state")):  # fmt: skip
            for i, a in enumerate(loop["arms"]):
                key = f"{prefix}live_vel_err_per_min_mps"
                if key not in a:
                    continue
                style = {"color": f"C{i % 10}", "marker": "o", "lw": 1.2, "ms": 3,
                         "label": a["arm"]}  # fmt: skip
                axes[0, col].plot(minutes, 1e3 * np.asarray(a[key]), **style)
                axes[1, col].plot(minutes, a[f"{prefix}ratio_per_min"], **style)
            axes[0, col].set(ylabel="velocity prediction error RMS [mm/s]",
                             title=f"network in use, {title}")  # fmt: skip
            axes[1, col].axhline(1.0, color="k", lw=0.8)
            axes[1, col].set(xlabel="minute", ylabel="network in use / frozen network")  # fmt: skip
            for ax in axes[:, col]:
                ax.grid(alpha=0.3)
        axes[0, 0].legend(fontsize=7, ncol=2)
        fig.suptitle(f"{loop['scenario']}: closed-loop one-step velocity prediction, over seeds "
                     f"{loop['seeds']}")  # fmt: skip
        paths.append(save_figure(fig, out / "loop_prediction_error.png"))

        fig, ax = plt.subplots(figsize=(9, 4.5))
        for i, a in enumerate(loop["arms"]):
            ax.plot(minutes, 100 * np.asarray(a["tracking_per_min_m"]), color=f"C{i % 10}",
                    marker="o", ls="-" if a["learns"] else "--", lw=1.2, ms=3,
                    label=a["arm"])  # fmt: skip
        ax.set(xlabel="minute", ylabel="position RMSE [cm]",
               title=f"{loop['scenario']}: tracking per minute (dashed: not learning), mean "
               f"over seeds {loop['seeds']}")  # fmt: skip
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, ncol=2)
        paths.append(save_figure(fig, out / "loop_tracking.png"))
    stream = result.get("stream")
    if stream and stream["arms"]:
        minutes = np.arange(1, stream["minutes"] + 1)
        fig, axes = plt.subplots(2, 2, figsize=(12, 8), sharex=True)
        changes = stream["plans"][str(stream["seeds"][0])]["regime_changes_s"]
        for col, key, title in ((0, "_true", "on the true states"),
                                (1, "", "against the estimated next state")):  # fmt: skip
            for i, a in enumerate(stream["arms"]):
                style = {"color": f"C{i % 10}", "lw": 1.1, "label": a["arm"]}
                axes[0, col].plot(minutes, 1e3 * np.asarray(a[f"err{key}_per_min_mps"]), **style)
                axes[1, col].plot(minutes, a[f"ratio{key}_per_min"], **style)
            axes[0, col].set(ylabel="velocity prediction error RMS [mm/s]",
                             title=f"prequential one-step prediction, {title}")  # fmt: skip
            axes[1, col].axhline(1.0, color="k", lw=0.8)
            axes[1, col].set(xlabel=f"minute (of {stream['minute_s']:g} s; grey: regime "
                             "changes)", ylabel="arm / frozen network")  # fmt: skip
            for ax in axes[:, col]:
                for t in changes:  # minute m is plotted at m + 1
                    ax.axvline(t / stream["minute_s"] + 1, color="0.85", lw=0.6, zorder=0)
                ax.grid(alpha=0.3)
        axes[0, 0].legend(fontsize=7, ncol=2)
        fig.suptitle(f"{stream['scenario']}: {stream['stream_s'] / 60:g} min stream, mean over "
                     f"seeds {stream['seeds']}")  # fmt: skip
        paths.append(save_figure(fig, out / "stream_prediction_error.png"))

        with_probes = [a for a in stream["arms"] if "plasticity" in a]
        if with_probes:
            fig, axes = plt.subplots(2, 2, figsize=(12, 7), sharex=True)
            labels = {
                "dead_unit_fraction": "dead units (fraction)",
                "effective_rank": "effective rank of the last features",
                "mean_abs_weight": "mean |weight|",
                "units_replaced": "units replaced",
            }
            for ax, key in zip(axes.flat, PLASTICITY_KEYS, strict=True):
                for i, a in enumerate(with_probes):
                    p = a["plasticity"]
                    ax.plot(np.asarray(p["t_s"]) / stream["minute_s"], p[key],
                            color=f"C{i % 10}", lw=1, label=a["arm"])  # fmt: skip
                ax.set(ylabel=labels[key])
                ax.grid(alpha=0.3)
            for ax in axes[1]:
                ax.set(xlabel=f"stream time [minutes of {stream['minute_s']:g} s]")
            axes[0, 0].legend(fontsize=7, ncol=2)
            fig.suptitle(f"plasticity of the live network, probed every "
                         f"{stream['probe_every_s']:g} s on the latest samples")  # fmt: skip
            paths.append(save_figure(fig, out / "stream_plasticity.png"))
    return paths


# ---------------------------------------------------------------------------------------------
# Printed tables
# ---------------------------------------------------------------------------------------------


def _ci_text(rec: Mapping[str, Any] | None) -> str:
    if not rec or not np.isfinite(rec.get("ratio", float("nan"))):
        return "–"
    low, high = rec.get("ci_low", float("nan")), rec.get("ci_high", float("nan"))
    if np.isfinite(low) and np.isfinite(high):
        return f"{rec['ratio']:.2f} [{low:.2f}, {high:.2f}]"
    return f"{rec['ratio']:.2f}"


def _mm(v: float) -> str:
    return f"{1e3 * v:.1f}" if np.isfinite(v) else "–"


def _cm(v: float) -> str:
    return f"{100 * v:.2f}" if np.isfinite(v) else "–"


def _acc_text(a: Mapping[str, Any] | None) -> str:
    if not a:
        return "–"
    rate = a["acceptance_rate"]
    share = f"{100 * rate:.0f}%" if np.isfinite(rate) else "n/a (no gate)"
    return (f"{a['accepted']}/{a['proposed']} = {share}; rej {a['rejected']}, exp "
            f"{a['expired']}, fallb {a['fallbacks']}, resets {a['resets']}, "
            f"upd {a['updates']}, replaced {a['replaced_units']}")  # fmt: skip


def verdict_line(v: Mapping[str, Any], scale: float, unit: str) -> str:
    """One line: the CBP − Adam difference with its CI and p, and what it means."""
    diff = scale * v["mean_diff"]
    low, high = scale * v["diff_ci_low"], scale * v["diff_ci_high"]
    ci = f"[{low:+.3g}, {high:+.3g}]" if np.isfinite(low) and np.isfinite(high) else "[–]"
    p = f"p = {v['p_value']:.2g}" if np.isfinite(v["p_value"]) else "p –"
    return (f"{v['variant']} − {v['baseline']}, {v['metric']}: {diff:+.3g} {unit} {ci}, {p}, "
            f"{v['pairs']} seed(s): {v['verdict']}")  # fmt: skip


def tables(result: Mapping[str, Any]) -> list[str]:
    """The printed summary: per arm, per minute, acceptance, targets and verdicts."""
    lines: list[str] = []
    loop = result.get("loop")
    if loop:
        m, last = loop["minutes"], loop["last_minutes"]
        lines += [
            f"closed loop, {loop['scenario']} ({loop['duration_s']:g} s), seeds "
            f"{', '.join(map(str, loop['seeds']))}; minutes of {loop['minute_s']:g} s; last "
            f"{last} minute(s)",
            "",
            "prediction error of the network in use / the frozen network, last minute(s): "
            "geometric mean over seeds [95% bootstrap CI]; RMS mm/s of live (frozen)",
            "| arm | ratio, true states | ratio, estimated | true mm/s | estimated mm/s |",
            "|---|---|---|---|---|",
        ]
        for a in loop["arms"]:
            if "true_ratio_last" not in a:
                continue
            lines.append(
                f"| {a['arm']} | {_ci_text(a['true_ratio_last'])} | {_ci_text(a['ratio_last'])} "
                f"| {_mm(a['true_live_vel_err_last_mean_mps'])} "
                f"({_mm(a['true_frozen_vel_err_last_mean_mps'])}) "
                f"| {_mm(a['live_vel_err_last_mean_mps'])} "
                f"({_mm(a['frozen_vel_err_last_mean_mps'])}) |"
            )
        lines += [
            "",
            "tracking RMSE per minute, cm, mean over seeds (minute 1 from the metric start); "
            "dob, offset-free, frozen and pinn-offline-dob do not learn",
            "| arm | " + " | ".join(f"min {i + 1}" for i in range(m)) + " | flight |",
            "|" + "---|" * (m + 2),
        ]
        for a in loop["arms"]:
            cells = " | ".join(_cm(v) for v in a["tracking_per_min_m"] or [float("nan")] * m)
            crash = (f" ({a['crashed']} of {a['runs']} crashed, not in the means)"
                     if a["crashed"] else "")  # fmt: skip
            lines.append(f"| {a['arm']}{crash} | {cells} | {_cm(a['pos_rmse_mean_m'])} |")
        lines += ["", "learner: accepted/proposed, rejected, expired, fallbacks, resets, "
                  "updates, units replaced (summed over seeds)"]  # fmt: skip
        for a in loop["arms"]:
            if "learner" in a:
                lines.append(f"  {a['arm']}: {_acc_text(a['learner'])}")
        tg = loop["targets"]
        lines.append("")
        for arm, rec in tg["prediction"].items():
            met = rec["true"]["ratio"] <= tg["prediction_ratio_max"]
            lines.append(f"target, prediction (last minute(s) live/frozen <= "
                         f"{tg['prediction_ratio_max']:g}): {arm} {_ci_text(rec['true'])} on "
                         f"the true states: {'met' if met else 'not met'}")  # fmt: skip
        for metric, rec in tg["tracking"].items():
            span = "over the flight" if metric == "pos_rmse_m" else "in the last minute(s)"
            paired_text = ""
            if "paired" in rec:
                p = rec["paired"]
                paired_text = (f"; paired ratio {p['ratio']:.2f} [{p['ratio_ci_low']:.2f}, "
                               f"{p['ratio_ci_high']:.2f}]")  # fmt: skip
            lines.append(
                f"target, tracking {span} (best learning <= {tg['tracking_ratio_max']:g}x "
                f"best non-learning): {rec['best_learning']} {_cm(rec['best_learning_m'])} cm "
                f"vs {rec['best_non_learning']} {_cm(rec['best_non_learning_m'])} cm = "
                f"{rec['ratio_of_means']:.2f}x{paired_text}: "
                f"{'met' if rec['met'] else 'not met'}"
            )
        for v in loop["verdicts"]:
            scale, unit = (100, "cm") if v["metric"].endswith("_m") else (1e3, "mm/s")
            lines.append("verdict, closed loop: " + verdict_line(v, scale, unit))
        if loop["failed"]:
            lines.append(f"{len(loop['failed'])} run(s) failed: see continual.json")
    stream = result.get("stream")
    if stream:
        m, last = stream["minutes"], stream["last_minutes"]
        per_flight = max(1, round(stream["flight_s"] / stream["minute_s"]))
        spans = [(i, min(i + per_flight, m)) for i in range(0, m, per_flight)]
        lines += [
            "",
            f"stream, {stream['scenario']} flown by {stream['controller']}: "
            f"{stream['stream_s']:g} s ({len(spans)} flight(s)), seeds "
            f"{', '.join(map(str, stream['seeds']))}; last {last} minute(s)",
            "",
            "prequential one-step velocity error RMS per flight, mm/s, true states (estimated), "
            "mean over seeds",
            "| arm | "
            + " | ".join(f"flight {i + 1}" for i in range(len(spans)))
            + " | last | last / frozen, true | last / frozen, est. |",
            "|" + "---|" * (len(spans) + 4),
        ]
        for a in stream["arms"]:
            runs = [r for r in stream["runs"] if r["arm"] == a["arm"]]
            cells = []
            for lo, hi in spans:
                t = _mean([Binned.from_dict(r["binned"]["err_true"]).span(lo, hi) for r in runs])
                e = _mean([Binned.from_dict(r["binned"]["err"]).span(lo, hi) for r in runs])
                cells.append(f"{_mm(t)} ({_mm(e)})")
            lines.append(
                f"| {a['arm']} | "
                + " | ".join(cells)
                + f" | {_mm(a['err_true_last_mean_mps'])} ({_mm(a['err_last_mean_mps'])}) | "
                f"{_ci_text(a['ratio_true_last'])} | {_ci_text(a['ratio_last'])} |"
            )
        lines += ["", "stream learner: accepted/proposed, ... (summed over seeds); plasticity at "
                  "the end (dead units, effective rank, mean |w|), mean over seeds"]  # fmt: skip
        for a in stream["arms"]:
            pl = a.get("plasticity")
            end = (f"; dead {100 * pl['dead_unit_fraction'][-1]:.1f}%, rank "
                   f"{pl['effective_rank'][-1]:.1f} (start {pl['effective_rank'][0]:.1f}), "
                   f"|w| {pl['mean_abs_weight'][-1]:.4f} (start {pl['mean_abs_weight'][0]:.4f})"
                   if pl and pl["t_s"] else "")  # fmt: skip
            lines.append(f"  {a['arm']}: {_acc_text(a.get('learner'))}{end}")
        for v in stream["verdicts"]:
            lines.append("verdict, stream: " + verdict_line(v, 1e3, "mm/s"))
        if stream.get("tuning"):
            lines += ["", f"tuning (last {last} minute(s), mean over seeds; best first):",
                      "| variant | est. mm/s | true mm/s | true / frozen |",
                      "|---|---|---|---|"]  # fmt: skip
            for t in stream["tuning"]:
                lines.append(f"| {t['arm']} | {_mm(t['err_last_mean_mps'])} | "
                             f"{_mm(t['err_true_last_mean_mps'])} | "
                             f"{t['ratio_true_last']:.3f} |")  # fmt: skip
    return lines
