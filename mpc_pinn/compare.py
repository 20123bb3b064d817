"""``mpc-pinn compare``: every controller on every scenario, with one QP, weights and horizon.

Fairness: all MPCs (nominal, dob, oracle and the PINN variants) use the same
:class:`~mpc_pinn.mpc.MPCConfig` defaults: the same QP, cost weights, constraints, horizon and
solver settings; they differ only in the prediction model and in the disturbance estimate added
to it. Every controller flies the same scenario file with the same seed, so the same wind.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from mpc_pinn.controllers import CONTROLLERS, MPCController
from mpc_pinn.controllers.pinn import default_learner_config
from mpc_pinn.errors import ConfigError
from mpc_pinn.log import Log
from mpc_pinn.metrics import position_error, summarize
from mpc_pinn.mpc import MPCConfig
from mpc_pinn.pinn.model import Jacobian
from mpc_pinn.runner import ProgressFn, run
from mpc_pinn.scenario import load_scenario

DEFAULT_SCENARIOS = ("square_wind", "lemniscate_wind")
DEFAULT_CONTROLLERS = (
    "pid", "nominal", "dob", "oracle",
    "pinn-offline", "pinn-online", "pinn-online-adam", "pinn-online-dob", "pinn-offline-dob",
)  # fmt: skip

#: Called before each run with (index, number of runs, scenario, controller, steps).
RunStartFn = Callable[[int, int, str, str, int], ProgressFn | None]


def compare(
    scenarios: Sequence[str] = DEFAULT_SCENARIOS,
    controllers: Sequence[str] = DEFAULT_CONTROLLERS,
    out_dir: str | Path = "runs/compare",
    duration_s: float | None = None,
    on_run: RunStartFn | None = None,
) -> list[dict[str, Any]]:
    """Fly every (scenario, controller) pair; write logs, summary.json, report.md and plots."""
    out = Path(out_dir)
    (out / "logs").mkdir(parents=True, exist_ok=True)
    unknown = [c for c in controllers if c not in CONTROLLERS]
    if unknown:
        raise ConfigError(f"unknown controllers {unknown}; available: {sorted(CONTROLLERS)}")
    loaded = [load_scenario(s) for s in scenarios]
    if duration_s is not None:
        loaded = [s.with_overrides(duration_s=duration_s) for s in loaded]
    rows: list[dict[str, Any]] = []
    logs: dict[str, list[Log]] = {}
    n_runs, i = len(loaded) * len(controllers), 0
    for sc in loaded:
        for name in controllers:
            progress = on_run(i, n_runs, sc.name, name, sc.n_steps) if on_run else None
            log = run(sc, CONTROLLERS[name], progress=progress)
            i += 1
            path = log.save(out / "logs" / f"{sc.name}__{name}.npz")
            row = summarize(log) | {"log_file": str(path)}
            rows.append(row)
            logs.setdefault(sc.name, []).append(log)
    (out / "summary.json").write_text(json.dumps(rows, indent=1, default=_json) + "\n")
    for name, group in logs.items():
        plot_paths(group, out / f"paths_{name}.png")
        plot_errors(group, out / f"errors_{name}.png")
        plot_step_times(group, out / f"step_times_{name}.png")
    (out / "report.md").write_text(report(rows, sorted(logs)))
    return rows


def _json(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(type(value).__name__)


def table(rows: Sequence[dict[str, Any]]) -> list[str]:
    """Markdown table lines of the runs."""
    head = ("| scenario | controller | RMSE cm | max cm | step p50 ms | p99 ms | deadline misses "
            "| fallbacks | updates acc/rej | crashed |")  # fmt: skip
    lines = [head, "|" + "---|" * 10]
    for r in rows:
        upd = "–"
        if "learner_updates" in r:
            acc, rej = r.get("learner_accepted", 0), r.get("learner_rejected", 0)
            upd = f"{r['learner_updates']} ({acc}/{rej})"
        lines.append(
            f"| {r['scenario']} | {r['controller']} | {100 * r['pos_rmse_m']:.2f} | "
            f"{100 * r['pos_max_m']:.2f} | {r['step_ms_p50']:.2f} | {r['step_ms_p99']:.2f} | "
            f"{r['deadline_misses']} | {r['fallbacks']} | {upd} | "
            f"{'yes' if r['crashed'] else 'no'} |"
        )
    return lines


def report(rows: Sequence[dict[str, Any]], scenarios: Sequence[str]) -> str:
    """The Markdown report: the table, how to read it, and the figures."""
    parts = [
        "# Controller comparison",
        "",
        "Position error against the reference at the same time, after the first "
        f"{rows[0]['metric_start_s']:g} s. Every MPC uses the same QP, cost weights, horizon and "
        "solver settings; only the prediction model and the disturbance estimate differ. "
        "`oracle` is told the simulator's true force: an upper bound, not a controller one could "
        "fly. Step times are wall-clock on this machine (p50 / p99); a deadline miss is a "
        "control step longer than the 1/48 s period.",
        "",
        *table(rows),
        "",
    ]
    for name in scenarios:
        parts += [f"## {name}", ""]
        for fig in ("paths", "errors", "step_times"):
            parts += [f"![{fig}]({fig}_{name}.png)", ""]
    return "\n".join(parts)


def plot_paths(logs: Sequence[Log], path: Path) -> Path:
    """Top view of each controller's path against the reference, one panel each."""
    n = len(logs)
    cols = min(4, n)
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(3.4 * cols, 3.2 * rows), squeeze=False)
    for ax, log in zip(axes.flat, logs, strict=False):
        ax.plot(log.x_ref[:, 0], log.x_ref[:, 1], "k--", lw=0.8)
        ax.plot(log.x[:, 0], log.x[:, 1], "C0", lw=1)
        rmse = summarize(log)["pos_rmse_m"]
        ax.set_title(f"{log.controller}: {100 * rmse:.2f} cm", fontsize=9)
        ax.set_aspect("equal", adjustable="datalim")
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    fig.suptitle(f"{logs[0].scenario}: paths (x-y, m) against the reference (dashed)")
    return _save(fig, path)


def plot_errors(logs: Sequence[Log], path: Path) -> Path:
    """Position error over time for every controller (log scale)."""
    fig, ax = plt.subplots(figsize=(10, 4.5))
    for i, log in enumerate(logs):
        ax.semilogy(log.t, 100 * np.maximum(position_error(log), 1e-5), f"C{i % 10}", lw=0.9,
                    label=log.controller)  # fmt: skip
    ax.axvspan(0, logs[0].metric_start_s, color="0.92")
    ax.set(xlabel="t [s]", ylabel="|position error| [cm]", title=f"{logs[0].scenario}")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8, ncol=4)
    return _save(fig, path)


def plot_step_times(logs: Sequence[Log], path: Path) -> Path:
    """Distribution of the control-step wall time per controller, with the deadline."""
    fig, ax = plt.subplots(figsize=(10, 4))
    data = [1e3 * np.maximum(log.step_time_s, 1e-3) for log in logs]
    ax.boxplot(data, whis=(1, 99), showfliers=True, flierprops={"markersize": 2})
    ax.set_xticks(range(1, len(logs) + 1), [log.controller for log in logs], fontsize=8)
    ax.set_yscale("log")
    ax.axhline(1e3 * logs[0].dt, color="C3", ls="--", lw=1, label="deadline (1/48 s)")
    ax.set(
        ylabel="step time [ms]", title=f"{logs[0].scenario}: control step time (whiskers p1-p99)"
    )
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, axis="y", which="both")
    return _save(fig, path)


def _save(fig: plt.Figure, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


@dataclass(frozen=True)
class Variant:
    """One configuration in a study: a registered controller and its constructor arguments.

    Attributes:
        label: Name of the variant in tables.
        controller: Registry name (:data:`~mpc_pinn.controllers.CONTROLLERS`).
        kwargs: Keyword arguments for the controller's constructor.
        info: Extra columns copied into the variant's rows.
    """

    label: str
    controller: str
    kwargs: Mapping[str, Any] = field(default_factory=dict)
    info: Mapping[str, Any] = field(default_factory=dict)

    def factory(self, deterministic: bool = False) -> Callable[..., Any]:
        """The controller factory ``(trajectory, params, dt) -> controller`` of this variant.

        ``deterministic`` (MPCs only) removes what makes two runs of one configuration differ on
        a busy machine: the QP's wall-clock time limit, and for a learner the latency taken
        from the measured update time, fixed instead at one control step (what a 20-iteration
        update of ~17 ms gets here).
        """
        cls = CONTROLLERS[self.controller]
        kwargs = dict(self.kwargs)
        if deterministic and isinstance(cls, type) and issubclass(cls, MPCController):
            config = kwargs.get("config") or MPCConfig()
            no_limit = dataclasses.replace(config.osqp, time_limit_s=0.0)
            kwargs["config"] = dataclasses.replace(config, osqp=no_limit)
            if getattr(cls, "learn", False):
                kwargs.setdefault("latency_steps", 1)
        return partial(cls, **kwargs)


def study(
    variants: Sequence[Variant],
    scenarios: Sequence[str] = DEFAULT_SCENARIOS,
    seeds: Sequence[int | None] = (None,),
    duration_s: float | None = None,
    progress: Callable[[str], None] | None = None,
    deterministic: bool = False,
) -> list[dict[str, Any]]:
    """Fly every variant on every scenario and seed (None: the scenario's own).

    Returns:
        One row per run: scenario, seed, variant, controller, the variant's ``info``, RMSE and
        max error (m), learner updates and acceptances, update time p50 (s), real-time factor.
    """
    rows = []
    runs = [(name, seed) for name in scenarios for seed in seeds]
    for k, (name, seed) in enumerate(runs):
        sc = load_scenario(name)
        if duration_s is not None:
            sc = sc.with_overrides(duration_s=duration_s)
        if seed is not None:
            sc = sc.with_overrides(seed=seed)
        for j, v in enumerate(variants):
            if progress:
                done = k * len(variants) + j + 1
                progress(f"[{done}/{len(runs) * len(variants)}] {sc.name} seed {sc.seed}: "
                         f"{v.label}")  # fmt: skip
            s = summarize(run(sc, v.factory(deterministic)))
            rows.append({
                "scenario": sc.name, "seed": sc.seed, "variant": v.label,
                "controller": v.controller, **v.info,
                "pos_rmse_m": s["pos_rmse_m"], "pos_max_m": s["pos_max_m"],
                "updates": s.get("learner_updates", 0), "accepted": s.get("learner_accepted", 0),
                "update_s_p50": s.get("learner_update_s_p50", float("nan")),
                "realtime_factor": s["realtime_factor"],
            })  # fmt: skip
    return rows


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
    scenarios: Sequence[str] = DEFAULT_SCENARIOS,
    cadences: Sequence[tuple[int, int]] = CADENCES,
    controller: str = "pinn-online",
    duration_s: float | None = None,
    progress: Callable[[str], None] | None = None,
    seeds: Sequence[int | None] = (None,),
) -> list[dict[str, Any]]:
    """Fly ``controller`` with each learning cadence; RMSE, updates and update time per run.

    Every other learner setting is the controller's default. The learner's latency is the
    measured update time (a 200-iteration update takes ~10 control steps), so these runs are
    not deterministic.
    """
    cls = CONTROLLERS[controller]
    base = default_learner_config(cls.cbp, cls.lr)
    hz = load_scenario(scenarios[0]).sim.control_hz if scenarios else 48.0
    train_fraction = 1.0 - 1.0 / base.holdout_every  # the rest is held out for the gate
    variants = [
        Variant(
            f"{samples} / {iterations}",
            controller,
            {"learner": dataclasses.replace(base, batch_samples=samples, iterations=iterations)},
            {
                "samples_per_update": samples,
                "iterations_per_update": iterations,
                "update_period_s": samples / (train_fraction * hz),
            },
        )
        for samples, iterations in cadences
    ]
    return study(variants, scenarios, seeds, duration_s, progress)


#: Learning rates of the study, for ``pinn-online`` and the hybrid; the first is the paper's.
LEARNING_RATES = (2e-3, 5e-4, 2e-4, 1e-4)

#: Observer gains per step of the study, for every controller with the observer.
OBSERVER_GAINS = (0.3, 0.5, 0.7, 0.9, 1.0)

#: Seeds the design choices are made on: not the shipped scenarios' seed 0 that ``compare``
#: reports, so the reported runs are not the ones the choices were tuned on.
TUNING_SEEDS = (1, 2, 3)


def ablation_variants() -> list[Variant]:
    """The design choices of the PINN-MPCs and the observer, each against its alternatives.

    * How much of the network's Jacobian the MPC uses (:class:`~mpc_pinn.pinn.model.Jacobian`),
      for ``pinn-offline``, ``pinn-online`` and ``pinn-online-dob``.
    * Continual backprop against plain Adam (``pinn-online-adam`` as it is).
    * The collocation points redrawn at every update instead of every 10.
    * The learning rate of ``pinn-online`` and of the hybrid.
    * The hybrid's learning target: the measured next state less the observer's share (the
      default), or the measured next state itself.
    * The observer gain, alike for ``dob`` and both hybrids.
    """
    out = [
        Variant(f"{c} jacobian={j.value}", c, {"jacobian": j.value}, {"jacobian": j.value})
        for c in ("pinn-offline", "pinn-online", "pinn-online-dob")
        for j in Jacobian
    ]
    out.append(Variant("pinn-online-adam", "pinn-online-adam", {}, {"cbp": False}))
    out.append(
        Variant(
            "pinn-online collocation redrawn every update",
            "pinn-online",
            {"learner": dataclasses.replace(default_learner_config(), collocation_refresh=1)},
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
        Variant(f"{c} lr={lr:g}", c, {"learner": default_learner_config(lr=lr)}, {"lr": lr})
        for c in ("pinn-online", "pinn-online-dob")
        for lr in LEARNING_RATES
    ]
    out += [
        Variant(f"{c} gain={g:g}", c, {"gain": g}, {"gain": g})
        for c in ("dob", "pinn-offline-dob", "pinn-online-dob")
        for g in OBSERVER_GAINS
    ]
    return out
