"""``mpc-pinn compare``: every controller on every scenario, with one QP, weights and horizon.

Fairness: all MPCs (nominal, dob, oracle and the PINN variants) use the same
:class:`~mpc_pinn.control.qp.MPCConfig` defaults: the same QP, cost weights, constraints,
horizon and solver settings; they differ only in the prediction model and in the disturbance
estimate added to it. Every controller flies the same scenario file with the same seed, so the
same wind.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib.pyplot as plt
import numpy as np

from mpc_pinn.errors import Interrupted, MpcPinnError
from mpc_pinn.experiments.defaults import ALL_CONTROLLERS, COMPARE_SCENARIOS
from mpc_pinn.experiments.fly import scenario_for
from mpc_pinn.experiments.log import Log
from mpc_pinn.experiments.metrics import position_error, summarize
from mpc_pinn.experiments.output import output_dir, write_json
from mpc_pinn.experiments.plots import families, save_figure, style
from mpc_pinn.experiments.provenance import provenance
from mpc_pinn.experiments.registry import check_overrides, entry, resolve_settings
from mpc_pinn.experiments.runner import check_scenario
from mpc_pinn.experiments.sweep import SweepProgress, Task, sweep
from mpc_pinn.files import write_text
from mpc_pinn.tables import has_key
from mpc_pinn.world.catalog import expand_suites
from mpc_pinn.world.scenario import load_scenario


@dataclass(frozen=True)
class CompareResult:
    """A finished comparison: one summary row per run, and the folder it was written into.

    Attributes:
        rows: One summary row per (scenario, seed, controller), with its ``log_file`` and
            ``controller_config``.
        folder: The output folder (``summary.json``, ``report.md``, logs and plots).
        seeds: The seeds flown; None: each scenario's own.
    """

    rows: tuple[dict[str, Any], ...]
    folder: Path
    seeds: tuple[int, ...] | None = None

    @property
    def crashed(self) -> int:
        """Runs that crashed."""
        return sum(bool(r["crashed"]) for r in self.rows)

    def table(self) -> list[str]:
        """The runs' table (:func:`table`); over seeds, the RMSE mean ± sd (:func:`seed_table`)
        under a heading that names them.
        """  # noqa: D205
        if self.seeds is None:
            return table(self.rows)
        heading = f"position RMSE, cm: mean ± sd over seeds {', '.join(map(str, self.seeds))}"
        return [heading, *seed_table(self.rows)]


def compare(
    scenarios: Sequence[str] = COMPARE_SCENARIOS,
    controllers: Sequence[str] = ALL_CONTROLLERS,
    out_dir: str | Path | None = None,
    duration_s: float | None = None,
    progress: SweepProgress | None = None,
    overrides: Mapping[str, Any] | None = None,
    say: Callable[[str], None] | None = None,
    seeds: Sequence[int] | None = None,
    workers: int | None = None,
    scheduler: str | None = None,
    realtime: bool = False,
) -> CompareResult:
    """Fly every (scenario, seed, controller); write logs, summary.json, report.md and plots.

    The flights are tasks of the sweep engine (:func:`~mpc_pinn.experiments.sweep.sweep`): on
    a local Dask cluster of one worker per core by default, so that they run in parallel; its
    results table and grid are in ``OUT/sweep``.

    Args:
        scenarios: Scenario names or files.
        controllers: Registry names.
        out_dir: Output folder; None: a fresh ``runs/compare-TIMESTAMP``.
        duration_s: Override every scenario's duration, s.
        progress: Called after each finished run with (runs done, runs in all, its row).
        overrides: Controller settings by dotted key (``--set``), applied to every controller
            that has the key; a key none of them has is refused.
        say: Receives notes on what the overrides changed.
        seeds: Fly each scenario with each of these seeds (wind, noise, motor spread); None:
            the scenario's own. The report then gives mean ± sd over the seeds, and plots the
            first seed's flights.
        workers: Worker processes of the local cluster (default one per core; 0: one run
            after another in this process).
        scheduler: Address of a running Dask scheduler instead of a local cluster.
        realtime: Emulate real time (wall-clock QP caps and learner latency): the table then
            depends on the host's load.

    Returns:
        One summary row per run (with its ``controller_config``) and the output folder.
        Every settings error is raised before the first flight.

    Raises:
        ConfigError: A bad scenario, controller, setting or seed, before the first flight.

        Interrupted: Ctrl-C or SIGTERM; ``summary.json`` then holds the finished runs' rows
            and ``"interrupted": true``, and ``partial`` is (those rows, the folder).
    """
    overrides = dict(overrides or {})
    check_overrides(overrides, controllers, "--set")  # also refuses an unknown controller
    loaded = []
    for s in expand_suites(scenarios):  # "stress": the suite's scenarios
        base = load_scenario(s)
        check_scenario(base)
        for seed in seeds if seeds is not None else (None,):
            sc, notes = scenario_for(base, duration_s=duration_s, seed=seed, realtime=realtime)
            loaded.append(sc)
            for note in notes if seed is None or seed == seeds[0] else ():
                if say:
                    say(note)
    settings = {
        (sc.name, sc.seed, name): resolve_settings(name, sc, overrides)
        for sc in loaded
        for name in controllers
    }
    out = output_dir(out_dir, "compare")
    (out / "logs").mkdir(exist_ok=True)
    engine = out / "sweep"
    shutil.rmtree(engine, ignore_errors=True)  # a comparison into an old folder starts afresh
    tasks: dict[tuple[str, int, str], Task] = {}
    for sc, source in zip(loaded, [s for s in scenarios for _ in (seeds or (None,))], strict=True):
        for name in controllers:
            cls = entry(name).settings_class()
            own = sorted((k, v) for k, v in overrides.items() if has_key(cls, k))
            tasks[(sc.name, sc.seed, name)] = Task(
                str(source),
                name,
                sc.seed,
                tuple(own),
                (),
                duration_s,
                str(engine / "logs"),
                realtime=realtime,
            )
    try:
        table = sweep(list(tasks.values()), engine, scheduler, workers, progress=progress,
                      grid={"compare": list(scenarios), "controllers": list(controllers),
                            "seeds": None if seeds is None else list(seeds)})  # fmt: skip
    except Interrupted as err:  # the finished runs' summaries, and the engine's table, stay
        done = err.partial
        runs = [] if done is None or not len(done) else done.to_dict("records")
        record = provenance(scenarios=loaded, overrides=overrides, seeds=seeds, workers=workers,
                            scheduler=scheduler)  # fmt: skip
        write_json(out / "summary.json", {"provenance": record, "interrupted": True,
                                          "planned": len(tasks), "runs": runs})  # fmt: skip
        raise Interrupted(err.signal_name, (runs, out)) from err
    failed = table[table["status"] != "ok"]
    if len(failed):
        first = failed.iloc[0]
        raise MpcPinnError(
            f"{len(failed)} run(s) of the comparison failed; first: {first['scenario']} / "
            f"{first['controller']} seed {first['seed']}: {first['error']}"
        )
    rows: list[dict[str, Any]] = []
    logs: dict[str, list[Log]] = {}
    for sc in loaded:
        for name in controllers:
            task = tasks[(sc.name, sc.seed, name)]
            saved = engine / "logs" / f"{task.task_id}.npz"
            if not saved.is_file():  # written by a worker that does not share this disk
                raise MpcPinnError(
                    f"{saved}: the worker that flew {sc.name} / {name} wrote its log where "
                    "this machine cannot read it; the workers of a scheduler must share "
                    "the output folder's filesystem"
                )
            log = Log.load(saved)
            stem = f"{sc.name}__{name}" if seeds is None else f"{sc.name}__s{sc.seed}__{name}"
            path = log.save(out / "logs" / f"{stem}.npz")
            config = settings[(sc.name, sc.seed, name)]
            rows.append(summarize(log) | {"log_file": str(path), "controller_config": config})
            if seeds is None or sc.seed == seeds[0]:
                logs.setdefault(sc.name, []).append(log)
    shutil.rmtree(engine / "logs")  # each log is kept once, under its readable name
    record = provenance(scenarios=loaded, overrides=overrides, seeds=seeds, workers=workers,
                        scheduler=scheduler)  # fmt: skip
    write_json(out / "summary.json", {"provenance": record, "runs": rows})
    for name, group in logs.items():
        plot_paths(group, out / f"paths_{name}.png")
        plot_errors(group, out / f"errors_{name}.png")
        plot_step_times(group, out / f"step_times_{name}.png")
    write_text(out / "report.md", report(rows, sorted(logs), seeds))
    return CompareResult(tuple(rows), out, None if seeds is None else tuple(seeds))


def table(rows: Sequence[dict[str, Any]]) -> list[str]:
    """Markdown table lines of the runs."""
    head = ("| scenario | seed | controller | RMSE cm | max cm | step p50 ms | p99 ms "
            "| deadline misses | fallbacks | updates acc/rej | crashed |")  # fmt: skip
    lines = [head, "|" + "---|" * 11]
    for r in rows:
        upd = "–"
        if "learner_updates" in r:
            acc, rej = r.get("learner_accepted", 0), r.get("learner_rejected", 0)
            upd = f"{r['learner_updates']} ({acc}/{rej})"
        lines.append(
            f"| {r['scenario']} | {r['seed']} | {r['controller']} | {100 * r['pos_rmse_m']:.2f} | "
            f"{100 * r['pos_max_m']:.2f} | {r['step_ms_p50']:.2f} | {r['step_ms_p99']:.2f} | "
            f"{r['deadline_misses']} | {r['fallbacks']} | {upd} | "
            f"{'yes' if r['crashed'] else 'no'} |"
        )
    return lines


def seed_table(rows: Sequence[dict[str, Any]]) -> list[str]:
    """Markdown lines: RMSE mean ± sd (cm) over seeds per controller (rows) and scenario.

    A crashed run counts in the mean with the error it had when it crashed, and the cell says
    how many of its runs crashed: a crash is never averaged away.
    """
    scenarios = list(dict.fromkeys(r["scenario"] for r in rows))
    controllers = list(dict.fromkeys(r["controller"] for r in rows))
    cells: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in rows:
        cells.setdefault((r["controller"], r["scenario"]), []).append(r)
    lines = ["| controller | " + " | ".join(scenarios) + " |", "|" + "---|" * (len(scenarios) + 1)]
    for c in controllers:
        out = []
        for sc in scenarios:
            group = cells.get((c, sc), [])
            if not group:
                out.append("–")
                continue
            v = 100 * np.asarray([g["pos_rmse_m"] for g in group], dtype=float)
            v = v[np.isfinite(v)]  # a run that crashed before the metric start has no RMSE
            crashes = sum(bool(g["crashed"]) for g in group)
            text = "–" if not v.size else f"{v.mean():.2f}"
            text += f" ± {np.std(v, ddof=1):.2f}" if v.size > 1 else ""
            out.append(text + (f" ({crashes} of {len(group)} crashed)" if crashes else ""))
        lines.append(f"| {c} | " + " | ".join(out) + " |")
    return lines


def report(
    rows: Sequence[dict[str, Any]], scenarios: Sequence[str], seeds: Sequence[int] | None = None
) -> str:
    """The Markdown report: the table, how to read it, and the figures."""
    parts = [
        "# Controller comparison",
        "",
        "Position error against the reference at the same time, after the first "
        f"{rows[0]['metric_start_s']:g} s. Every MPC uses the same QP, cost weights, horizon and "
        "solver settings; only the prediction model and the disturbance estimate differ. "
        "`oracle` is told the true disturbance (what its model missed over the last step, from the "
        "plant's true states): a reference, not a controller one could fly (a bound in the "
        "ideal world; on a state estimate, a better estimate beats it). Step times are "
        "wall-clock on this machine (p50 / p99); a deadline miss is a "
        "control step longer than the 1/48 s period.",
        "",
        *table(rows),
        "",
    ]
    if seeds is not None and len(seeds) > 1:
        parts += [
            f"Position RMSE, cm, mean ± sd over seeds {', '.join(map(str, seeds))}:",
            "",
            *seed_table(rows),
            "",
        ]
    for name in scenarios:
        parts += [f"## {name}", ""]
        for fig in ("paths", "errors", "step_times"):
            parts += [f"![{fig}]({fig}_{name}.png)", ""]
    return "\n".join(parts)


def _by_name(logs: Sequence[Log]) -> dict[str, Log]:
    return {log.controller: log for log in logs}


def _rmse_cm(log: Log) -> float:
    return 100 * summarize(log)["pos_rmse_m"]


def plot_paths(logs: Sequence[Log], path: Path) -> Path:
    """Top view of each controller's path against the reference, one panel each.

    One row per family (:func:`~mpc_pinn.experiments.plots.families`), every panel on the same
    axes, each path in its controller's style.
    """
    by_name = _by_name(logs)
    groups = families(list(by_name))
    cols = max(len(f.members) for f in groups)
    fig = plt.figure(figsize=(2.9 * cols, 2.7 * len(groups) + 0.4), layout="constrained")
    rows = fig.subfigures(len(groups), 1, squeeze=False)[:, 0]
    first = None
    for sub, fam in zip(rows, groups, strict=True):
        sub.suptitle(fam.title, fontsize=10, x=0.01, ha="left")
        axes = []
        for j in range(cols):  # every panel on the first one's axes, so that they compare
            axes.append(sub.add_subplot(1, cols, j + 1, sharex=first, sharey=first))
            first = first or axes[0]
        for ax, name in zip(axes, fam.members, strict=False):
            log = by_name[name]
            ax.plot(log.x_ref[:, 0], log.x_ref[:, 1], color="0.6", ls="--", lw=1.6)
            ax.plot(log.x[:, 0], log.x[:, 1], lw=1.2, **style(name).line())
            ax.set_title(f"{name}: {_rmse_cm(log):.2f} cm", fontsize=9)
            ax.set_aspect("equal", adjustable="box")
            ax.tick_params(labelsize=7)
            ax.grid(alpha=0.3)
        for ax in axes[len(fam.members) :]:
            ax.axis("off")
    fig.suptitle(f"{logs[0].scenario}: paths (x-y, m) against the reference (grey dashed), "
                 "RMSE after the unscored start")  # fmt: skip
    return save_figure(fig, path)


def plot_errors(logs: Sequence[Log], path: Path) -> Path:
    """Position error over time (log scale): one panel per family, beside the best baseline.

    Every panel has the same axes; each controller's line is in its own style, its legend entry
    gives its RMSE.
    """
    by_name = _by_name(logs)
    groups = families(list(by_name))
    fig, axes = plt.subplots(len(groups), 1, figsize=(11, 0.6 + 2.7 * len(groups)),
                             sharex=True, sharey=True, squeeze=False)  # fmt: skip
    for ax, fam in zip(axes[:, 0], groups, strict=True):
        # What the family is read against first and thinner; then its solid lines, then the
        # broken ones, which leave a line they lie on visible between their dashes.
        members = sorted(fam.members, key=lambda n: style(n).linestyle != "-")
        drawn: dict[str, np.ndarray] = {}
        lines: dict[str, Any] = {}
        for name in [*fam.beside, *members]:
            log = by_name[name]
            err = 100 * np.maximum(position_error(log), 1e-5)
            label = f"{name} ({_rmse_cm(log):.2f} cm)"
            # A line on another hides it whatever the styles: the legend says so.
            same = [o for o, e in drawn.items() if e.shape == err.shape
                    and np.allclose(err, e, rtol=0.02, atol=1e-3)]  # fmt: skip
            label += f", on {same[0]}" if same else ""
            beside = name in fam.beside
            (lines[name],) = ax.semilogy(log.t, err, lw=1.0 if beside else 1.3,
                                         alpha=0.7 if beside else 1.0, label=label,
                                         **style(name).line())  # fmt: skip
            drawn[name] = err
        ax.axvspan(0, logs[0].metric_start_s, color="0.92")
        with_ = f", beside {', '.join(fam.beside)}" if fam.beside else ""
        ax.set_title(fam.title + with_, fontsize=9, loc="left")
        ax.set_ylabel("|position error| [cm]", fontsize=8)
        ax.grid(alpha=0.3, which="both")
        order = [lines[n] for n in (*fam.beside, *fam.members)]  # the legend in family order
        ax.legend(handles=order, fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0),
                  title="RMSE", title_fontsize=8, handlelength=3)  # fmt: skip
    axes[-1, 0].set_xlabel("t [s]")
    fig.suptitle(f"{logs[0].scenario}: position error (grey: before the metric starts)")
    return save_figure(fig, path)


def plot_step_times(logs: Sequence[Log], path: Path) -> Path:
    """Distribution of the control-step wall time per controller, with the deadline.

    The boxes are grouped by family, each in its controller's colour.
    """
    by_name = _by_name(logs)
    groups = families(list(by_name))
    fig, ax = plt.subplots(figsize=(max(6.0, 0.75 * len(logs) + 2.5), 4.6))
    x, ticks, names = 0.0, [], []
    for i, fam in enumerate(groups):
        if i:  # a gap and a rule between families
            x += 0.6
            ax.axvline(x + 0.2, color="0.8", lw=0.8)
        start = x + 1
        for name in fam.members:
            x += 1
            data = 1e3 * np.maximum(by_name[name].step_time_s, 1e-6)  # > 0 on a log axis
            color = style(name).color
            ax.boxplot([data], positions=[x], widths=0.6, whis=(1, 99), patch_artist=True,
                       boxprops={"facecolor": color, "alpha": 0.45, "edgecolor": color},
                       whiskerprops={"color": color}, capprops={"color": color},
                       medianprops={"color": "k"},
                       flierprops={"markersize": 2, "markeredgecolor": color})  # fmt: skip
            ticks.append(x)
            names.append(name)
        ax.text((start + x) / 2, 1.0, fam.title, transform=ax.get_xaxis_transform(),
                ha="center", va="bottom", fontsize=8)  # fmt: skip
    ax.set_xticks(ticks, names, rotation=30, ha="right", fontsize=8)
    ax.set_xlim(0.4, x + 0.6)
    ax.set_yscale("log")
    ax.axhline(1e3 * logs[0].dt, color="C3", ls="--", lw=1, label="deadline (1/48 s)")
    ax.set(ylabel="step time [ms]")
    fig.suptitle(f"{logs[0].scenario}: control step time (whiskers p1-p99)", fontsize=11)
    ax.legend(fontsize=8, loc="lower right")
    ax.grid(alpha=0.3, axis="y", which="both")
    return save_figure(fig, path)
