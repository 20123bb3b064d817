"""Studies over tuning seeds: a set of controller variants on every scenario and seed.

* :func:`study` flies each :class:`Variant` (a registered controller with settings changed);
* :func:`cadence_study` — ``pinn-online``'s learning cadence against the wind;
* :func:`ablation_variants` — the PINN-MPCs' and the observer's design choices;
* :func:`observer_variants` — ``dob``'s and ``offset-free``'s disturbance tuning.

:func:`run_cadence`, :func:`run_ablation` and :func:`run_tune_observers` fly these over the
tuning seeds and return a :class:`StudyResult` that writes its JSON and formats its tables::

    result = run_ablation(["square_wind"], seeds=(1, 2))
    for line in result.table():
        print(line)
    result.write("runs/ablation")  # ablation.json: provenance and one row per run
"""

from __future__ import annotations

import math
import tempfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mpc_pinn.errors import MpcPinnError
from mpc_pinn.experiments.defaults import (
    CADENCE_WORKERS,
    STUDY_SCENARIOS,
    TUNING_SCENARIOS,
    TUNING_SEEDS,
)
from mpc_pinn.experiments.fly import scenario_for
from mpc_pinn.experiments.registry import check_overrides, entry, resolve_settings
from mpc_pinn.experiments.runner import check_scenario
from mpc_pinn.experiments.sweep import Task, sweep
from mpc_pinn.learning.config import Jacobian
from mpc_pinn.tables import has_key
from mpc_pinn.world.scenario import Scenario, load_scenario


@dataclass(frozen=True)
class Variant:
    """One configuration in a study: a registered controller with some settings changed.

    Attributes:
        label: Name of the variant in tables.
        controller: Registry name (:data:`~mpc_pinn.experiments.registry.CONTROLLERS`).
        overrides: Settings by dotted key (as ``--set``), e.g. ``{"learner.lr": 5e-4}``.
        info: Extra columns copied into the variant's rows.
    """

    label: str
    controller: str
    overrides: Mapping[str, Any] = field(default_factory=dict)
    info: Mapping[str, Any] = field(default_factory=dict)

    def settings(self, scenario: Scenario | None = None) -> Any:
        """The variant's resolved settings on ``scenario`` (its tables, ``[sim] realtime``)."""
        return resolve_settings(
            self.controller, scenario, dict(self.overrides), f"variant {self.label!r}"
        )


def study(
    variants: Sequence[Variant],
    scenarios: Sequence[str] = STUDY_SCENARIOS,
    seeds: Sequence[int | None] = (None,),
    duration_s: float | None = None,
    progress: Callable[[str], None] | None = None,
    realtime: bool = False,
    note: Callable[[str], None] | None = None,
    workers: int | None = None,
    out_dir: str | Path | None = None,
) -> list[dict[str, Any]]:
    """Fly every variant on every scenario and seed (None: the scenario's own).

    The runs are tasks of the sweep engine (:func:`~mpc_pinn.experiments.sweep.sweep`), in
    parallel on a local Dask cluster by default (``workers``: its size; 0: one after another
    in this process). ``progress`` gets a line per finished run; ``note`` what ``duration_s``
    changed in a scenario; ``realtime`` emulates real time (wall-clock QP caps and learner
    latency: the rows then depend on the host's load). ``out_dir`` keeps the engine's results
    table (default: a temporary folder).

    Returns:
        One row per run: scenario, seed, variant, controller, the variant's ``info``, RMSE and
        max error (m), learner updates and acceptances, update time p50 (s), real-time factor,
        and the run's ``controller_config`` (its full resolved settings).
    """
    rows = []
    for v in variants:  # every variant's settings are checked before the first flight
        check_overrides(v.overrides, [v.controller], f"variant {v.label!r}")
        v.settings()
    for name in scenarios:
        check_scenario(load_scenario(name))
    runs = [(name, seed) for name in scenarios for seed in seeds]
    noted: set[str] = set()
    tasks: list[Task] = []
    meta: dict[str, tuple[Scenario, Variant, Any]] = {}
    for name, seed in runs:
        sc, notes = scenario_for(name, duration_s=duration_s, seed=seed, realtime=realtime)
        for text in notes if note and sc.name not in noted else ():
            note(text)
        noted.add(sc.name)
        for j, v in enumerate(variants):
            settings = v.settings(sc)
            cls = entry(v.controller).settings_class()
            own = tuple(sorted((k, val) for k, val in v.overrides.items() if has_key(cls, k)))
            task = Task(name, v.controller, sc.seed, own, (), duration_s, None, v.label, j,
                        realtime=realtime)  # fmt: skip
            tasks.append(task)
            meta[task.task_id] = (sc, v, settings)

    def report(done: int, total: int, row: dict[str, Any]) -> None:
        if progress:
            progress(f"[{done}/{total}] {row['scenario']} seed {row['seed']}: {row['variant']}")

    with tempfile.TemporaryDirectory(prefix="mpc_pinn_study_") as tmp:
        table = sweep(tasks, out_dir or tmp, workers=workers, progress=report)
    by_id = {r["task_id"]: r for r in table.to_dict("records")}
    rows = []
    for task in tasks:
        sc, v, settings = meta[task.task_id]
        s = by_id[task.task_id]
        if s["status"] != "ok":
            raise MpcPinnError(f"{sc.name} seed {sc.seed} / {v.label} failed: {s['error']}")
        rows.append({
            "scenario": sc.name, "seed": sc.seed, "variant": v.label,
            "controller": v.controller, **v.info,
            "pos_rmse_m": s["pos_rmse_m"], "pos_max_m": s["pos_max_m"],
            "crashed": bool(s["crashed"]),
            "updates": _count(s, "learner_updates"), "accepted": _count(s, "learner_accepted"),
            "update_s_p50": _number(s, "learner_update_s_p50"),
            "realtime_factor": s["realtime_factor"], "controller_config": settings,
        })  # fmt: skip
    return rows


def _count(row: dict[str, Any], key: str) -> int:
    """An integer column of a sweep row; 0 where the run has none (a NaN in the table)."""
    value = row.get(key)
    return 0 if value is None or value != value else int(value)


def _number(row: dict[str, Any], key: str) -> float:
    value = row.get(key)
    return float("nan") if value is None else float(value)


@dataclass(frozen=True)
class Aggregate:
    """One variant on one scenario, over the seeds.

    Attributes:
        variant: The variant's label.
        scenario: The scenario's name.
        runs: Runs (seeds) aggregated.
        pos_rmse_mean_m: Mean of the runs' position RMSE, m.
        pos_rmse_sd_m: Their sample standard deviation, m (NaN from a single run).
    """

    variant: str
    scenario: str
    runs: int
    pos_rmse_mean_m: float
    pos_rmse_sd_m: float

    def mean_sd_cm(self) -> str:
        """The RMSE as a table cell, cm: mean ± sd (the mean alone from a single run)."""
        mean, sd = 100 * self.pos_rmse_mean_m, 100 * self.pos_rmse_sd_m
        return f"{mean:.3f}" if self.runs < 2 else f"{mean:.3f} ± {sd:.3f}"


def aggregate(rows: Sequence[Mapping[str, Any]]) -> list[Aggregate]:
    """Per (variant, scenario) over seeds: RMSE mean and standard deviation (m), runs."""
    groups: dict[tuple[str, str], list[float]] = {}
    for r in rows:
        groups.setdefault((r["variant"], r["scenario"]), []).append(r["pos_rmse_m"])
    out = []
    for (variant, scenario), v in groups.items():
        sd = float(np.std(v, ddof=1)) if len(v) > 1 else float("nan")
        out.append(Aggregate(variant, scenario, len(v), float(np.mean(v)), sd))
    return out


#: (samples per update, iterations per update) of the cadence study; the first is the paper's.
CADENCES = ((100, 200), (50, 100), (25, 50), (10, 20))


def cadence_study(
    scenarios: Sequence[str] = STUDY_SCENARIOS,
    cadences: Sequence[tuple[int, int]] = CADENCES,
    controller: str = "pinn-online",
    duration_s: float | None = None,
    progress: Callable[[str], None] | None = None,
    seeds: Sequence[int | None] = (None,),
    note: Callable[[str], None] | None = None,
    workers: int | None = CADENCE_WORKERS,
) -> list[dict[str, Any]]:
    """Fly ``controller`` with each learning cadence; RMSE, updates and update time per run.

    Every other learner setting is the controller's default. The study emulates real time:
    the learner's latency is the measured update time (a long update spans several control
    steps, the cadence's cost), so these runs depend on the host, and they fly one after
    another by default (``workers=0``): beside another run, every update would take longer and
    the study would measure the neighbour.
    """
    hz = load_scenario(scenarios[0]).sim.control_hz if scenarios else 48.0
    variants = [
        Variant(
            f"{samples} / {iterations}",
            controller,
            {"learner.batch_samples": samples, "learner.iterations": iterations},
            {
                "samples_per_update": samples,
                "iterations_per_update": iterations,
                "update_period_s": samples / hz,
            },
        )
        for samples, iterations in cadences
    ]
    return study(variants, scenarios, seeds, duration_s, progress, realtime=True, note=note,
                 workers=workers)  # fmt: skip


#: Learning rates of the study, for ``pinn-online`` and the hybrid; the first is the paper's.
LEARNING_RATES = (2e-3, 5e-4, 2e-4, 1e-4)

#: Observer gains per step of the study, for every controller with the observer.
OBSERVER_GAINS = (0.3, 0.5, 0.7, 0.9, 1.0)


def ablation_variants() -> list[Variant]:
    """The design choices of the PINN-MPCs and the observer, each against its alternatives.

    * How much of the network's Jacobian the MPC uses
      (:class:`~mpc_pinn.learning.config.Jacobian`), for ``pinn-offline``, ``pinn-online``
      and ``pinn-online-dob``.
    * Continual backprop against plain Adam (``pinn-online-adam`` as it is).
    * The collocation points redrawn at every update instead of every 10.
    * The learning rate of ``pinn-online`` and of the hybrid.
    * The hybrid's learning target: the measured next state less the observer's share (the
      default), or the measured next state itself.
    * The observer gain, alike for ``dob`` and both hybrids.
    """
    out = [
        Variant(f"{c} jacobian={j.value}", c, {"pinn.jacobian": j.value}, {"jacobian": j.value})
        for c in ("pinn-offline", "pinn-online", "pinn-online-dob")
        for j in Jacobian
    ]
    out.append(Variant("pinn-online-adam", "pinn-online-adam", {}, {"cbp": False}))
    out.append(
        Variant(
            "pinn-online collocation redrawn every update",
            "pinn-online",
            {"learner.collocation_refresh": 1},
            {"collocation_refresh": 1},
        )
    )
    out.append(
        Variant(
            "pinn-online-dob target=x_next",
            "pinn-online-dob",
            {"observer_in_target": False},
            {"observer_in_target": False},
        )
    )
    out += [
        Variant(f"{c} lr={lr:g}", c, {"learner.lr": lr}, {"lr": lr})
        for c in ("pinn-online", "pinn-online-dob")
        for lr in LEARNING_RATES
    ]
    out += [
        Variant(f"{c} gain={g:g}", c, {"observer.gain": g}, {"gain": g})
        for c in ("dob", "pinn-offline-dob", "pinn-online-dob")
        for g in OBSERVER_GAINS
    ]
    return out


#: Observer gains per step tried for ``dob`` (the hybrids share its gain).
TUNING_GAINS = (0.05, 0.1, 0.2, 0.3, 0.5, 0.7, 0.9)
#: Random-walk intensities (m/s² per √s) tried for ``offset-free``'s disturbance states.
TUNING_WALKS = (0.1, 0.25, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0)
#: The observer's gain on the body rates (an angular-acceleration estimate), with ``gain`` as
#: the scenario sets it.
TUNING_RATE_GAINS = (0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.3)
#: Random-walk intensities (rad/s² per √s) tried for ``offset-free``'s angular-acceleration
#: states on the body rates, with its ``disturbance_walk`` as the scenario sets it.
TUNING_RATE_WALKS = (2.0, 5.0, 10.0, 20.0, 40.0, 80.0)


def observer_variants(
    gains: Sequence[float] = TUNING_GAINS,
    walks: Sequence[float] = TUNING_WALKS,
    rate_gains: Sequence[float] = TUNING_RATE_GAINS,
    rate_walks: Sequence[float] = TUNING_RATE_WALKS,
) -> list[Variant]:
    """``dob``'s observer gain and rate gain, ``offset-free``'s random walks, each over its grid.

    One setting varies at a time, the others as the scenario sets them.
    """
    out = [Variant(f"dob gain={g:g}", "dob", {"observer.gain": g}, {"gain": g}) for g in gains]
    out += [
        Variant(f"dob rate_gain={r:g}", "dob", {"observer.rate_gain": r}, {"rate_gain": r})
        for r in rate_gains
    ]
    out += [
        Variant(
            f"offset-free walk={w:g}",
            "offset-free",
            {"offset_free.disturbance_walk": w},
            {"walk": w},
        )
        for w in walks
    ]
    out += [
        Variant(
            f"offset-free rate_walk={w:g}",
            "offset-free",
            {"offset_free.rate_walk": w},
            {"rate_walk": w},
        )
        for w in rate_walks
    ]
    return out


def best_variants(rows: Sequence[dict[str, Any]], groups: Mapping[str, Sequence[str]]) -> dict:
    """Per controller and scenario group, the variant of lowest mean RMSE over all its runs.

    A variant with a crashed run scores infinity.

    Args:
        rows: Rows of :func:`study`.
        groups: Scenario groups by label, e.g. ``{"realistic": ("square_real", …)}``.

    Returns:
        ``{controller: {group: (variant label, mean RMSE m)}}``.
    """
    out: dict[str, dict[str, tuple[str, float]]] = {}
    for group, names in groups.items():
        scores: dict[tuple[str, str], list[float]] = {}
        for r in rows:
            if r["scenario"] in names:
                # A crash disqualifies the variant, whatever its error before the crash.
                rmse = float("inf") if r.get("crashed") else r["pos_rmse_m"]
                scores.setdefault((r["controller"], r["variant"]), []).append(rmse)
        for (controller, variant), values in scores.items():
            mean = float(np.mean(values))
            best = out.setdefault(controller, {}).get(group)
            if best is None or mean < best[1]:
                out[controller][group] = (variant, mean)
    return out


# ---------------------------------------------------------------------------------------------
# The studies as results: what the command line prints and writes
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StudyResult:
    """A finished study: its runs, and how to write and show them.

    Attributes:
        name: The study's name; its JSON is ``NAME.json``.
        rows: One row per run (:func:`study`).
        seeds: The seeds flown (None: a scenario's own).
        scenarios: The scenarios as flown (duration changed), for the provenance.
        realtime: Whether the runs emulated real time; None where the study always does and
            its provenance does not record it (the cadence study).
        workers: Worker processes that flew the runs (None: one per core).
    """

    name: str
    rows: tuple[dict[str, Any], ...]
    seeds: tuple[int | None, ...]
    scenarios: tuple[Scenario, ...]
    realtime: bool | None = False
    workers: int | None = None

    @property
    def scenario_names(self) -> list[str]:
        """The scenarios of the rows, in the order flown."""
        return list(dict.fromkeys(r["scenario"] for r in self.rows))

    @property
    def crashed(self) -> int:
        """Runs that crashed."""
        return sum(bool(r["crashed"]) for r in self.rows)

    def aggregates(self) -> dict[tuple[str, str], Aggregate]:
        """The RMSE over seeds per (variant, scenario)."""
        return {(a.variant, a.scenario): a for a in aggregate(self.rows)}

    def heading(self) -> str:
        """The line above the table: what its cells are."""
        return f"position RMSE, cm: mean ± sd over seeds {', '.join(map(str, self.seeds))}"

    def table(self) -> list[str]:
        """The heading and a Markdown table: RMSE mean ± sd (cm), variants by scenarios."""
        means, names = self.aggregates(), self.scenario_names
        lines = [self.heading(), "| variant | " + " | ".join(names) + " |"]
        lines.append("|" + "---|" * (len(names) + 1))
        for variant in dict.fromkeys(r["variant"] for r in self.rows):
            cells = " | ".join(means[(variant, s)].mean_sd_cm() for s in names)
            lines.append(f"| {variant} | {cells} |")
        return lines

    def write(self, out: str | Path | None = None) -> Path:
        """Write ``NAME.json`` (provenance, one row per run) into ``out``; its path.

        Args:
            out: The folder (made if needed); None: a fresh ``runs/NAME-TIMESTAMP``.
        """
        from mpc_pinn.experiments.output import output_dir, write_json
        from mpc_pinn.experiments.provenance import provenance

        extra: dict[str, Any] = {"seeds": list(self.seeds)}
        if self.realtime is not None:
            extra["realtime"] = self.realtime
        record = provenance(scenarios=list(self.scenarios), **extra, workers=self.workers)
        path = output_dir(out, self.name) / f"{self.name}.json"
        return write_json(path, {"provenance": record, "runs": list(self.rows)})


@dataclass(frozen=True)
class CadenceResult(StudyResult):
    """The cadence study: its table has one line per (scenario, cadence)."""

    def table(self) -> list[str]:
        """The heading and a Markdown table: cadence, RMSE mean ± sd (cm), updates, time.

        The updates are the first seed's, the accepted ones their mean over the seeds, the
        update time (s) the median of the runs' medians.
        """
        means = self.aggregates()
        lines = [
            self.heading(),
            "| scenario | samples / update | iterations | update every | RMSE cm "
            "| updates (accepted, mean) | update s p50 |",
            "|" + "---|" * 7,
        ]
        groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
        for r in self.rows:
            groups.setdefault((r["variant"], r["scenario"]), []).append(r)
        for (variant, scenario), group in groups.items():
            a, r = means[(variant, scenario)], group[0]
            accepted = np.mean([g["accepted"] for g in group])
            update_s = np.median([g["update_s_p50"] for g in group])
            lines.append(
                f"| {scenario} | {r['samples_per_update']} | {r['iterations_per_update']} | "
                f"{r['update_period_s']:.2f} s | {a.mean_sd_cm()} | "
                f"{r['updates']} ({accepted:.0f}) | {update_s:.3f} |"
            )
        return lines


@dataclass(frozen=True)
class ObserverTuning(StudyResult):
    """The observer tuning: the table, and the best variant per controller and world."""

    def groups(self) -> dict[str, list[str]]:
        """The scenarios flown by world: ``realistic`` (the controllers get estimates, not the
        true state) and ``ideal``.
        """  # noqa: D205
        kinds = {sc.name: sc.sensors.kind for sc in self.scenarios}
        names = self.scenario_names
        real = [s for s in names if kinds.get(s, "") != "perfect"]
        return {"realistic": real, "ideal": [s for s in names if s not in real]}

    def verdicts(self) -> list[str]:
        """How many runs crashed, and the best variant per controller and scenario group."""
        lines = []
        if self.crashed:
            lines.append(
                f"{self.crashed} run(s) crashed (their variants cannot be best): see the JSON"
            )
        for controller, best in best_variants(self.rows, self.groups()).items():
            for group, (variant, rmse) in best.items():
                head = f"best {controller} on the {group} scenarios:"
                if math.isfinite(rmse):
                    lines.append(f"{head} {variant} ({100 * rmse:.3f} cm mean)")
                else:
                    lines.append(f"{head} none (every variant crashed)")
        return lines


def _as_flown(scenarios: Sequence[str], duration_s: float | None) -> tuple[Scenario, ...]:
    """The scenarios with ``duration_s``, as a study's provenance records them."""
    return tuple(scenario_for(s, duration_s=duration_s)[0] for s in scenarios)


def run_cadence(
    scenarios: Sequence[str] = STUDY_SCENARIOS,
    seeds: Sequence[int | None] = TUNING_SEEDS,
    duration_s: float | None = None,
    progress: Callable[[str], None] | None = None,
    note: Callable[[str], None] | None = None,
    workers: int = CADENCE_WORKERS,
) -> CadenceResult:
    """The cadence study (:func:`cadence_study`) over ``seeds``, as a result to write and show.

    Args:
        scenarios: Scenario names or files.
        seeds: Scenario seeds (None: a scenario's own).
        duration_s: Replaces every scenario's duration, s.
        progress: Receives a line per finished run.
        note: Receives what ``duration_s`` changed in a scenario.
        workers: Worker processes flying the runs (0: one after another in this process).
    """
    rows = cadence_study(scenarios, duration_s=duration_s, progress=progress, seeds=seeds,
                         note=note, workers=workers)  # fmt: skip
    return CadenceResult("cadence", tuple(rows), tuple(seeds), _as_flown(scenarios, duration_s),
                         realtime=None, workers=workers)  # fmt: skip


def _run_variants(
    name: str,
    kind: type[StudyResult],
    variants: Sequence[Variant],
    scenarios: Sequence[str],
    seeds: Sequence[int | None],
    duration_s: float | None,
    progress: Callable[[str], None] | None,
    realtime: bool,
    note: Callable[[str], None] | None,
    workers: int | None,
) -> Any:
    rows = study(variants, scenarios, seeds, duration_s, progress, realtime=realtime, note=note,
                 workers=workers)  # fmt: skip
    return kind(name, tuple(rows), tuple(seeds), _as_flown(scenarios, duration_s),
                realtime=realtime, workers=workers)  # fmt: skip


def run_ablation(
    scenarios: Sequence[str] = STUDY_SCENARIOS,
    seeds: Sequence[int | None] = TUNING_SEEDS,
    duration_s: float | None = None,
    progress: Callable[[str], None] | None = None,
    realtime: bool = False,
    note: Callable[[str], None] | None = None,
    workers: int | None = None,
) -> StudyResult:
    """The ablation (:func:`ablation_variants`) over ``seeds``; ``ablation.json`` when written.

    Args:
        scenarios: Scenario names or files.
        seeds: Scenario seeds (None: a scenario's own).
        duration_s: Replaces every scenario's duration, s.
        progress: Receives a line per finished run.
        realtime: Emulate real time (wall-clock QP caps, measured learner latency).
        note: Receives what ``duration_s`` changed in a scenario.
        workers: Worker processes flying the runs (None: one per core; 0: in this process).
    """
    return _run_variants("ablation", StudyResult, ablation_variants(), scenarios, seeds,
                         duration_s, progress, realtime, note, workers)  # fmt: skip


def run_tune_observers(
    scenarios: Sequence[str] = TUNING_SCENARIOS,
    seeds: Sequence[int | None] = TUNING_SEEDS,
    duration_s: float | None = None,
    progress: Callable[[str], None] | None = None,
    realtime: bool = False,
    note: Callable[[str], None] | None = None,
    workers: int | None = None,
) -> ObserverTuning:
    """The observer tuning (:func:`observer_variants`); ``tune-observers.json`` when written.

    Args:
        scenarios: Scenario names or files.
        seeds: Scenario seeds (None: a scenario's own).
        duration_s: Replaces every scenario's duration, s.
        progress: Receives a line per finished run.
        realtime: Emulate real time (wall-clock QP caps, measured learner latency).
        note: Receives what ``duration_s`` changed in a scenario.
        workers: Worker processes flying the runs (None: one per core; 0: in this process).
    """
    return _run_variants("tune-observers", ObserverTuning, observer_variants(), scenarios,
                         seeds, duration_s, progress, realtime, note, workers)  # fmt: skip
