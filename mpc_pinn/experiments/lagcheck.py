"""Motor-lag robustness: every controller against plant motor lags, told the constant or not.

The grid flies each controller on each scenario for each plant motor time constant τ_p
(the scenario's ``[sim] motor_tau_s``) and each factor κ on the constant the controller is told
(its nominal ``params.motor_tau_s = κ τ_p``: κ = 1 right, 0.7 and 1.3 thirty per cent off).
For τ_p = 0 every factor gives the same run, which is flown once. Runs are deterministic (the
default settings).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from mpc_pinn.errors import ConfigError
from mpc_pinn.experiments.defaults import ALL_CONTROLLERS
from mpc_pinn.experiments.defaults import LAGCHECK_DURATION_S as DURATION_S
from mpc_pinn.experiments.defaults import LAGCHECK_FACTORS as NOMINAL_FACTORS
from mpc_pinn.experiments.defaults import LAGCHECK_PLANT_TAUS_S as PLANT_TAUS_S
from mpc_pinn.experiments.defaults import LAGCHECK_SCENARIOS as SCENARIOS
from mpc_pinn.experiments.fly import fly, scenario_for
from mpc_pinn.experiments.registry import check_overrides, resolve_settings
from mpc_pinn.vehicle.params import CrazyflieParams
from mpc_pinn.world.scenario import Scenario, load_scenario

__all__ = [
    "DURATION_S",
    "METRIC_START_S",
    "NOMINAL_FACTORS",
    "PLANT_TAUS_S",
    "SCENARIOS",
    "LagCheckResult",
    "grid",
    "lag_check",
    "lagged",
    "run_lagcheck",
    "table",
]

#: Tracking metrics ignore the first this-many seconds (take-off transient), s.
METRIC_START_S = 2.0

#: Called before each run: (index, runs in all, controller, scenario, plant τ s, nominal τ s).
RunFn = Callable[[int, int, str, str, float, float], None]


def grid(
    plant_taus_s: Sequence[float] = PLANT_TAUS_S, factors: Sequence[float] = NOMINAL_FACTORS
) -> list[tuple[float, float]]:
    """(plant τ, nominal τ) pairs in s, each once (τ_p = 0 gives 0 whatever the factor)."""
    for tau in plant_taus_s:
        if not tau >= 0:
            raise ConfigError(f"plant motor time constants must be >= 0 s, got {tau!r}")
    for f in factors:
        if not f >= 0:
            raise ConfigError(f"nominal-constant factors must be >= 0, got {f!r}")
    return list(
        dict.fromkeys((float(t), float(t) * float(f)) for t in plant_taus_s for f in factors)
    )


def lagged(scenario: Scenario, plant_tau_s: float, duration_s: float) -> Scenario:
    """``scenario`` with plant motor time constant ``plant_tau_s`` (s), flown ``duration_s`` s.

    Its tracking metrics start at 2 s (half the flight if that is shorter).
    """
    sim = dataclasses.replace(scenario.sim, motor_tau_s=plant_tau_s)
    return dataclasses.replace(
        scenario,
        sim=sim,
        duration_s=duration_s,
        metric_start_s=min(METRIC_START_S, 0.5 * duration_s),
    )


def lag_check(
    controllers: Sequence[str] = ALL_CONTROLLERS,
    scenarios: Sequence[str] = SCENARIOS,
    plant_taus_s: Sequence[float] = PLANT_TAUS_S,
    factors: Sequence[float] = NOMINAL_FACTORS,
    duration_s: float = DURATION_S,
    overrides: Mapping[str, Any] | None = None,
    on_run: RunFn | None = None,
    params: CrazyflieParams | None = None,
) -> list[dict[str, Any]]:
    """Fly the grid (controllers × scenarios × plant τ × nominal factors).

    Args:
        controllers: Registry names.
        scenarios: Scenario names or files.
        plant_taus_s: Plant motor time constants, s.
        factors: Factors on the plant's constant the controllers are told.
        duration_s: Length of every flight, s.
        overrides: Controller settings by dotted key (``--set``); each must exist in at
            least one of the controllers.
        on_run: Called before each run (progress).
        params: Nominal parameters the controllers get, their ``motor_tau_s`` replaced by the
            grid's (default: each scenario's nominal parameters, ``[model]``).

    Returns:
        One row per run: controller, scenario, plant_tau_s, nominal_tau_s, rmse_cm (position
        RMSE at t >= 2 s), max_cm, crashed, crash_reason, fallbacks, steps flown, wall_time_s.
    """
    overrides = dict(overrides or {})
    check_overrides(overrides, controllers, "--set")
    pairs = grid(plant_taus_s, factors)
    loaded = {name: load_scenario(name) for name in scenarios}
    for sc in loaded.values():  # a bad duration is refused before any flight
        scenario_for(sc, duration_s=duration_s)
    settings = {
        (c, s): resolve_settings(c, sc, overrides) for c in controllers for s, sc in loaded.items()
    }
    runs = [(c, s, p) for c in controllers for s in scenarios for p in pairs]
    rows = []
    for i, (name, sc_name, (plant_tau, nominal_tau)) in enumerate(runs):
        if on_run is not None:
            on_run(i, len(runs), name, sc_name, plant_tau, nominal_tau)
        sc = lagged(loaded[sc_name], plant_tau, duration_s)
        base = params or sc.nominal_params()
        told = dataclasses.replace(base, motor_tau_s=nominal_tau)
        s = fly(sc, name, settings=settings[(name, sc_name)], params=told).summary()
        rows.append(
            {
                "controller": name,
                "scenario": sc.name,
                "plant_tau_s": plant_tau,
                "nominal_tau_s": nominal_tau,
                "rmse_cm": 100 * s["pos_rmse_m"],
                "max_cm": 100 * s["pos_max_m"],
                "crashed": s["crashed"],
                "crash_reason": s["crash_reason"],
                "fallbacks": s["fallbacks"],
                "steps": s["steps"],
                "wall_time_s": s["wall_time_s"],
            }
        )
    return rows


def table(rows: Sequence[Mapping[str, Any]]) -> list[str]:
    """The rows as a Markdown table (times in ms, errors in cm)."""
    out = [
        "| controller | scenario | plant τ ms | nominal τ ms | RMSE cm | max cm | fallbacks "
        "| crashed |",
        "|---|---|---:|---:|---:|---:|---:|---|",
    ]
    for r in rows:
        crashed = f"yes: {r['crash_reason']}" if r["crashed"] else "no"
        out.append(
            f"| {r['controller']} | {r['scenario']} | {1e3 * r['plant_tau_s']:.0f} | "
            f"{1e3 * r['nominal_tau_s']:.0f} | {r['rmse_cm']:.2f} | {r['max_cm']:.2f} | "
            f"{r['fallbacks']} | {crashed} |"
        )
    return out


@dataclasses.dataclass(frozen=True)
class LagCheckResult:
    """A finished lag check: its runs, and how to write and show them.

    Attributes:
        rows: One row per run (:func:`lag_check`).
        duration_s: Length of every flight, s.
        scenarios: The scenarios flown, as named.
        overrides: The controller settings changed, by dotted key.
    """

    rows: tuple[dict[str, Any], ...]
    duration_s: float
    scenarios: tuple[str, ...]
    overrides: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    @property
    def crashed(self) -> int:
        """Runs that crashed."""
        return sum(bool(r["crashed"]) for r in self.rows)

    def lines(self) -> list[str]:
        """What the errors are over, the table (:func:`table`), and how many runs crashed."""
        return [
            f"position RMSE and max after {METRIC_START_S:g} s, {self.duration_s:g} s flights",
            *table(self.rows),
            f"{self.crashed} of {len(self.rows)} runs crashed",
        ]

    def write(self, out: str | Path | None = None) -> Path:
        """Write ``lagcheck.json`` (provenance, one row per run) into ``out``; its path.

        Args:
            out: The folder (made if needed); None: a fresh ``runs/lagcheck-TIMESTAMP``.
        """
        from mpc_pinn.experiments.output import output_dir, write_json
        from mpc_pinn.experiments.provenance import provenance

        record = provenance(overrides=dict(self.overrides), duration_s=self.duration_s,
                            scenarios_flown=list(self.scenarios))  # fmt: skip
        path = output_dir(out, "lagcheck") / "lagcheck.json"
        return write_json(path, {"provenance": record, "runs": list(self.rows)})


def run_lagcheck(
    controllers: Sequence[str] = ALL_CONTROLLERS,
    scenarios: Sequence[str] = SCENARIOS,
    plant_taus_s: Sequence[float] = PLANT_TAUS_S,
    factors: Sequence[float] = NOMINAL_FACTORS,
    duration_s: float = DURATION_S,
    overrides: Mapping[str, Any] | None = None,
    progress: Callable[[str], None] | None = None,
    params: CrazyflieParams | None = None,
) -> LagCheckResult:
    """Fly the grid (:func:`lag_check`); the result to write and show.

    Args:
        controllers: Registry names.
        scenarios: Scenario names or files.
        plant_taus_s: Plant motor time constants, s.
        factors: Factors on the plant's constant the controllers are told.
        duration_s: Length of every flight, s.
        overrides: Controller settings by dotted key; each must exist in at least one of the
            controllers.
        progress: Receives a line before each run.
        params: Nominal parameters the controllers get (default: each scenario's).
    """

    def on_run(i: int, n: int, controller: str, scenario: str, plant: float, told: float) -> None:
        if progress is not None:
            progress(f"[{i + 1}/{n}] {scenario} / {controller}: plant motor lag "
                     f"{1e3 * plant:g} ms, told {1e3 * told:.3g} ms")  # fmt: skip

    overrides = dict(overrides or {})
    rows = lag_check(controllers, scenarios, plant_taus_s, factors, duration_s, overrides, on_run,
                     params)  # fmt: skip
    return LagCheckResult(tuple(rows), duration_s, tuple(scenarios), overrides)
