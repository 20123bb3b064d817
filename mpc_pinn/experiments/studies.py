"""Studies over tuning seeds: a set of controller variants on every scenario and seed.

* :func:`study` flies each :class:`Variant` (a registered controller with settings changed);
* :func:`cadence_study` — ``pinn-online``'s learning cadence against the wind;
* :func:`ablation_variants` — the PINN-MPCs' and the observer's design choices.
"""

from __future__ import annotations

import tempfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mpc_pinn.errors import MpcPinnError
from mpc_pinn.experiments.defaults import STUDY_SCENARIOS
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


def aggregate(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per (variant, scenario) over seeds: RMSE mean and standard deviation (m), runs."""
    groups: dict[tuple[str, str], list[float]] = {}
    for r in rows:
        groups.setdefault((r["variant"], r["scenario"]), []).append(r["pos_rmse_m"])
    out = []
    for (variant, scenario), v in groups.items():
        sd = float(np.std(v, ddof=1)) if len(v) > 1 else float("nan")
        out.append({"variant": variant, "scenario": scenario, "runs": len(v),
                    "pos_rmse_mean_m": float(np.mean(v)), "pos_rmse_sd_m": sd})  # fmt: skip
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
    workers: int | None = 0,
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


#: Scenarios the observers are tuned for: the realistic suite, and the ideal one beside it.
TUNING_SCENARIOS = ("square_real", "lemniscate_real", "square_wind", "lemniscate_wind")
#: Observer gains per step tried for ``dob`` (the hybrids share its gain).
TUNING_GAINS = (0.05, 0.1, 0.2, 0.3, 0.5, 0.7, 0.9)
#: Random-walk intensities (m/s² per √s) tried for ``offset-free``'s disturbance states.
TUNING_WALKS = (0.1, 0.25, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0)


def observer_variants(
    gains: Sequence[float] = TUNING_GAINS, walks: Sequence[float] = TUNING_WALKS
) -> list[Variant]:
    """``dob``'s observer gain and ``offset-free``'s random walk, each over its grid."""
    out = [Variant(f"dob gain={g:g}", "dob", {"observer.gain": g}, {"gain": g}) for g in gains]
    out += [
        Variant(
            f"offset-free walk={w:g}",
            "offset-free",
            {"offset_free.disturbance_walk": w},
            {"walk": w},
        )
        for w in walks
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
