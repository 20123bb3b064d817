"""The continual-learning study (``mpc-pinn continual``): is continual backprop worth it?

Continual backprop (CBP) against plain Adam, against a frozen model and against restarting the
network at every regime change, measured per minute where it matters, in two parts:

* **Closed loop** (:func:`~mpc_pinn.experiments.loop_study.loop_study`): the arms
  (:data:`~mpc_pinn.experiments.arms.LOOP_ARMS`) fly the scenario (``endurance`` by default)
  as sweep tasks; per-minute tracking and prediction errors from their logs.
* **Stream** (:func:`~mpc_pinn.experiments.stream_study.stream_study`): the estimator alone,
  no MPC: a long stream of the scenario flown by a non-learning controller, streamed
  prequentially through a learner per arm (:data:`~mpc_pinn.experiments.arms.STREAM_ARMS`);
  per-minute prediction errors and the network's plasticity.

Both run on the job engine (:mod:`~mpc_pinn.experiments.engine`): a local Dask cluster of
``workers`` processes, the cluster at ``scheduler``, or this process (``workers = 0``).

Tuning CBP's replacement rate ρ and maturity m: ``--set KEY=V1,V2`` makes a variant of every
arm whose settings have the key, e.g. on the cheap stream, on tuning seeds::

    mpc-pinn continual endurance --no-loop --seeds 1-3 --stream-min 10 --last-minutes 5 \
        --stream-arms frozen,cbp --set learner.replacement_rate=1e-5,1e-4,1e-3 \
        --set learner.maturity=50,100,500

(``tuning`` in the result ranks the variants by the last minutes' prequential error), or in
the closed loop with ``mpc-pinn sweep endurance --seeds 1-3 --controllers pinn-online --set
learner.replacement_rate=... --set learner.maturity=...``. The CBP-vs-Adam verdicts compare
the arms ``cbp`` and ``adam`` (and their gate-off pair) as labelled, so not swept variants.

:func:`continual` runs both parts and writes ``continual.json``, CSV tables
(:func:`write_tables`) and figures (:func:`plot_study`); :func:`tables` gives the printed
summary.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mpc_pinn.errors import ConfigError
from mpc_pinn.experiments.arms import LOOP_ARMS, STREAM_ARMS, check_arms
from mpc_pinn.experiments.binning import Binned, n_minutes
from mpc_pinn.experiments.defaults import (
    CONTINUAL_SCENARIO,
    CONTINUAL_SEEDS,
    LAST_MINUTES,
    MINUTE_S,
    PROBE_EVERY_S,
    STREAM_CONTROLLER,
    STREAM_MIN,
)
from mpc_pinn.experiments.engine import check_cluster
from mpc_pinn.experiments.fly import scenario_for
from mpc_pinn.experiments.loop_study import PREDICTION_KEYS, event_times, loop_study
from mpc_pinn.experiments.output import output_dir, write_json
from mpc_pinn.experiments.provenance import jsonable, provenance
from mpc_pinn.experiments.seed_stats import finite_mean
from mpc_pinn.experiments.stream_study import (
    ERROR_KEYS,
    FLIGHT_SEED_STRIDE,
    PLASTICITY_KEYS,
    check_stream_controller,
    check_stream_settings,
    stream_learner_config,
    stream_plan,
    stream_study,
)
from mpc_pinn.files import atomic_path
from mpc_pinn.world.scenario import MAX_CONTROL_STEPS, load_scenario


def continual(
    scenario: str = CONTINUAL_SCENARIO,
    seeds: Sequence[int] = CONTINUAL_SEEDS,
    out_dir: str | Path | None = None,
    loop_arms: Sequence[str] | None = tuple(LOOP_ARMS),
    stream_arms: Sequence[str] | None = tuple(STREAM_ARMS),
    duration_s: float | None = None,
    stream_min: float = STREAM_MIN,
    minute_s: float = MINUTE_S,
    last_minutes: int = LAST_MINUTES,
    workers: int | None = None,
    fixed: Mapping[str, Any] | None = None,
    swept: Mapping[str, Sequence[Any]] | None = None,
    stream_seeds: Sequence[int] | None = None,
    probe_every_s: float = PROBE_EVERY_S,
    stream_controller: str = STREAM_CONTROLLER,
    progress: Callable[[str], None] | None = None,
    note: Callable[[str], None] | None = None,
    resume: bool = False,
    scheduler: str | None = None,
) -> tuple[dict[str, Any], Path]:
    """Run the closed loop and the stream; write ``continual.json``, CSV tables and figures.

    Args:
        scenario: Scenario name or file.
        seeds: Closed-loop seeds (and the stream's, unless ``stream_seeds``).
        out_dir: Output folder (default: a fresh ``runs/continual-TIMESTAMP``).
        loop_arms: Closed-loop arms (:data:`~mpc_pinn.experiments.arms.LOOP_ARMS`); None or
            empty: no closed loop.
        stream_arms: Stream arms (:data:`~mpc_pinn.experiments.arms.STREAM_ARMS`); None or
            empty: no stream.
        duration_s: Flight duration (closed loop and each flight of the stream), s.
        stream_min: Stream length in minutes (of ``minute_s``).
        minute_s: Length of a minute of the tables, s.
        last_minutes: Minutes at the end that the last-minute comparisons are over.
        workers: Worker processes of the local Dask cluster (default: one per core; 0:
            everything in this process, without Dask).
        fixed: Settings by dotted key applied to every arm that has them.
        swept: Settings by dotted key with several values: one variant per value.
        stream_seeds: The stream's seeds (default ``seeds``).
        probe_every_s: Stream time between plasticity probes, s.
        stream_controller: The non-learning controller that flies the stream.
        progress: Gets a line per finished flight or arm.
        note: Gets what ``duration_s`` changed in the scenario, and other notes.
        resume: Finish an interrupted study in ``out_dir``.
        scheduler: Address of a running Dask scheduler for both parts, instead of a local
            cluster (its workers must see ``out_dir``).

    Raises:
        ConfigError: A bad arm, seed, length or setting (before anything is flown); where the
            message is about one parameter it starts with the parameter's name.
    """
    say = note or (lambda msg: None)
    fixed, swept = dict(fixed or {}), {k: list(v) for k, v in (swept or {}).items()}
    loop_arms = check_arms(loop_arms, LOOP_ARMS, "loop_arms") if loop_arms else []
    stream_arms = check_arms(stream_arms, STREAM_ARMS, "stream_arms") if stream_arms else []
    if not loop_arms and not stream_arms:
        raise ConfigError("nothing to run: both the closed loop and the stream are off")
    seeds = _check_seeds(seeds, "seeds")
    stream_seeds = _check_seeds(stream_seeds, "stream_seeds") if stream_seeds else seeds
    for name, value in (("minute_s", minute_s), ("stream_min", stream_min)):
        if not (math.isfinite(value) and value > 0):
            raise ConfigError(f"{name} must be a number > 0, got {value!r}")
    if not (math.isfinite(probe_every_s) and probe_every_s >= 0):
        raise ConfigError(f"probe_every_s must be >= 0 s (0: no probes), got {probe_every_s!r}")
    if not (isinstance(last_minutes, int) and last_minutes >= 1):
        raise ConfigError(f"last_minutes must be an integer >= 1, got {last_minutes!r}")
    check_cluster(workers, scheduler)
    sc0 = load_scenario(scenario)
    flown, notes = scenario_for(sc0, duration_s=duration_s)
    for text in notes:
        say(text)
    dt = flown.sim.dt
    if minute_s < dt:  # minutes are binned control steps: a shorter one holds none
        raise ConfigError(f"minute_s must be at least one control step ({dt:.4g} s), got "
                          f"{minute_s!r}")  # fmt: skip
    if stream_arms and not stream_min * minute_s <= MAX_CONTROL_STEPS * dt:  # inf too
        raise ConfigError(f"stream_min {stream_min!r} of {minute_s:g} s is more than "
                          f"{MAX_CONTROL_STEPS:.0e} control steps")  # fmt: skip
    if stream_arms:  # each flight of the stream, the last (shorter) one too, is a run
        last = stream_plan(scenario, 0, stream_min * minute_s, flown.duration_s).durations[-1]
        if last < dt:
            raise ConfigError(f"stream_min {stream_min!r} of {minute_s:g} s in flights of "
                              f"{flown.duration_s:g} s leaves a last flight of {last:.3g} s, "
                              f"shorter than a control step ({dt:.4g} s)")  # fmt: skip
    loop_minutes = n_minutes(flown.duration_s, minute_s)
    stream_minutes = n_minutes(stream_min * minute_s, minute_s)
    if loop_arms and last_minutes > loop_minutes:
        raise ConfigError(f"last_minutes {last_minutes} is more than the flight's "
                          f"{loop_minutes} minute(s) of {minute_s:g} s")  # fmt: skip
    if stream_arms and last_minutes > stream_minutes:
        raise ConfigError(f"last_minutes {last_minutes} is more than the stream's "
                          f"{stream_minutes} minute(s)")  # fmt: skip
    stream_fixed = {k: v for k, v in fixed.items() if k.startswith("learner.")}
    stream_swept = {k: v for k, v in swept.items() if k.startswith("learner.")}
    if stream_arms:
        check_stream_controller(stream_controller, sc0)
        if not loop_arms:  # with the loop on, its other settings are the loop's
            check_stream_settings(fixed, swept)
        stream_learner_config(sc0, stream_fixed, "fixed")
        if stream_swept:  # the first value of each; the others are checked as the arms are made
            first = {k: v[0] for k, v in stream_swept.items()}
            stream_learner_config(sc0, {**stream_fixed, **first}, "swept")
    if loop_arms and any(LOOP_ARMS[a].reset for a in loop_arms) and not event_times(flown):
        say(f"{flown.name}: no events inside the {flown.duration_s:g} s flight; the reset arm "
            "never resets")  # fmt: skip
    out = output_dir(out_dir, "continual")
    result: dict[str, Any] = {}
    if loop_arms:
        result["loop"] = loop_study(scenario, seeds, loop_arms, out, duration_s, workers,
                                    minute_s, last_minutes, fixed, swept, progress, resume,
                                    scheduler)  # fmt: skip
    if stream_arms:
        result["stream"] = stream_study(scenario, stream_seeds, stream_min, stream_arms, out,
                                        flown.duration_s, workers, minute_s, last_minutes,
                                        stream_fixed, stream_swept, probe_every_s,
                                        stream_controller, progress, resume,
                                        scheduler)  # fmt: skip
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


def _check_seeds(seeds: Sequence[int], name: str) -> list[int]:
    seeds = [int(s) for s in seeds]
    if not seeds or min(seeds) < 0 or len(set(seeds)) < len(seeds):
        raise ConfigError(f"{name} must be distinct integers >= 0, got {seeds}")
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
                    for k in ERROR_KEYS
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
                t = finite_mean(
                    [Binned.from_dict(r["binned"]["err_true"]).span(lo, hi) for r in runs]
                )
                e = finite_mean([Binned.from_dict(r["binned"]["err"]).span(lo, hi) for r in runs])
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
