"""The source paper's estimation experiments, reproduced and extended (``mpc-pinn estimate``).

1. One-step prediction of the offline model on the four trajectories without wind.
2. Online learning on the square in the paper's Gaussian force and in the steady + turbulent
   wind of ``square_wind``: frozen offline model, online with CBP, online with plain Adam, for
   both network structures. Errors are prequential: each sample is predicted with the weights in
   use *before* the learner sees it.
3. Forgetting: the one-step error on the still-air flights after the online phase.
4. Plasticity: dead units, mean weight magnitude, units replaced.
5. The noise floor: the part of the velocity change that the disturbance's randomness makes
   unpredictable from (x, u), computed from the simulator's true force.
6. Update time per batch and inference time per step.

The estimator is not in the loop here: the PID flies, the models predict.

:func:`run_estimation` runs them all into a folder and returns an :class:`EstimateResult`,
which writes ``summary.json`` and formats the tables the command line prints.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mpc_pinn.control.pid import PIDController
from mpc_pinn.errors import ConfigError
from mpc_pinn.experiments.defaults import ESTIMATE_ONLINE_S, OFFLINE_FLIGHT_S
from mpc_pinn.experiments.estimate_figures import (
    plot_errors,
    plot_summary_bars,
    plot_training,
    plot_velocity_prediction,
)
from mpc_pinn.experiments.flights import OFFLINE_TRAJECTORIES, fly, offline_flights
from mpc_pinn.learning.checkpoint import load_checkpoint, shipped_checkpoint
from mpc_pinn.learning.config import LearnerConfig
from mpc_pinn.learning.dataset import Dataset
from mpc_pinn.learning.network import PINN
from mpc_pinn.learning.online import OnlineLearner
from mpc_pinn.learning.training import velocity_errors
from mpc_pinn.vehicle.state import quat_to_rotmat
from mpc_pinn.world.scenario import Scenario, TrajectoryConfig, load_scenario

log = logging.getLogger(__name__)
ProgressFn = Callable[[str], None]

#: Online winds: scenario name -> label.
WINDS = {"paper_gaussian": "paper Gaussian force", "square_wind": "steady + Dryden wind"}
VARIANTS = ("offline", "online_cbp", "online_adam")


def _errors(err: np.ndarray) -> dict[str, list[float]]:
    """Per-axis max |e| and RMSE over all samples, and RMSE over the second half (m/s)."""
    late = err[len(err) // 2 :]
    return {
        "vel_max_err_mps": np.abs(err).max(axis=0).tolist(),
        "vel_rmse_mps": np.sqrt((err**2).mean(axis=0)).tolist(),
        "vel_rmse_second_half_mps": np.sqrt((late**2).mean(axis=0)).tolist(),
    }


def noise_floor(data: Dataset, scenario: Scenario, mass: float, dt: float) -> np.ndarray:
    """Per-axis RMS velocity change (m/s) of the disturbance beyond its predictable part.

    The predictable part is what a function of (x, u) can know: the drag of the steady wind at
    the measured state and the mean of any direct force. The rest (turbulence, gusts, the
    random force) changes the next velocity by (F − F_predictable) T / m.
    """
    _, drag, force = scenario.build_disturbances()
    predictable = np.zeros_like(data.force)
    if drag is not None:
        steady = np.asarray(scenario.wind.steady)
        rot = quat_to_rotmat(data.x[:, 3:7])
        for i in range(len(data)):
            # The commands stand in for the actual thrusts (rotor drag grows with them).
            predictable[i] = drag.force(rot[i], steady - data.x[i, 7:10], data.u[i])
    if force is not None:
        predictable += np.asarray(scenario.force.mean_n)
    dv = (data.force - predictable) * dt / mass
    return np.sqrt((dv**2).mean(axis=0))


def online_run(
    net: PINN,
    data: Dataset,
    config: LearnerConfig,
    replay: Dataset | None,
) -> tuple[OnlineLearner, np.ndarray, np.ndarray, np.ndarray]:
    """Stream ``data`` through a learner prequentially.

    Returns:
        The learner, the predicted next velocities (n, 3), their errors (n, 3) and the
        inference times (s) per sample.
    """
    seed = None if replay is None else (replay.x, replay.u, replay.y)
    learner = OnlineLearner(net, config, replay_seed=seed)
    pred = np.zeros((len(data), 3))
    t_inf = np.zeros(len(data))
    for i in range(len(data)):
        tic = time.perf_counter()
        p = learner.predict(data.x[i], data.u[i])
        t_inf[i] = time.perf_counter() - tic
        pred[i] = p[7:10]
        learner.push(data.x[i], data.u[i], data.y[i])
    return learner, pred, pred - data.y[:, 7:10], t_inf


def run_estimate(
    out_dir: str | Path,
    checkpoints: dict[str, str | Path] | None = None,
    online_s: float = ESTIMATE_ONLINE_S,
    seed: int = 0,
    learner: LearnerConfig | None = None,
    progress: ProgressFn | None = None,
    flight_s: float = OFFLINE_FLIGHT_S,
) -> dict[str, Any]:
    """Run every experiment, write figures into ``out_dir`` and return the summary.

    Args:
        out_dir: Folder for the figures.
        checkpoints: Offline checkpoint per structure (default: the shipped ones).
        online_s: Length of each online flight, s.
        seed: Seed of the flights and learners.
        learner: Online learning settings (default: the paper's cadence).
        progress: Receives one line per stage.
        flight_s: Length of each still-air flight (test and replay data), s.
    """
    say = progress or (lambda msg: None)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    checkpoints = checkpoints or {s: shipped_checkpoint(s) for s in ("full", "residual")}
    nets = {s: load_checkpoint(p) for s, p in checkpoints.items()}
    base_cfg = learner or LearnerConfig(seed=seed)

    # Every scenario is built (and so checked) before the first flight: a bad flight_s or
    # online_s is refused now, not after minutes of flying.
    try:
        calm_scenarios = {
            kind: Scenario(
                name=f"{kind}_calm",
                duration_s=flight_s,
                seed=1000 + seed + i,
                metric_start_s=0.0,  # the test flights are data, not tracking runs
                trajectory=TrajectoryConfig(kind),
            )
            for i, kind in enumerate(OFFLINE_TRAJECTORIES)
        }
    except ConfigError as err:
        raise ConfigError(f"flight_s = {flight_s!r} s: {err}") from err
    try:
        online = {w: load_scenario(w).with_overrides(duration_s=online_s, seed=seed) for w in WINDS}
    except ConfigError as err:  # else it would name the shipped file's duration_s
        raise ConfigError(f"online_s = {online_s!r} s: {err}") from err
    say("flying still-air test flights (line, circle, square, lemniscate; unseen seeds)")
    calm = {kind: fly(sc, PIDController) for kind, sc in calm_scenarios.items()}
    calm_all = Dataset.concat(list(calm.values()))
    replay = offline_flights(flight_s, seed)  # the offline training flights seed the replay
    summary: dict[str, Any] = {"offline_one_step": {}, "runs": [], "checkpoints": {}}
    for structure, (net, info) in nets.items():
        summary["checkpoints"][structure] = {"path": str(checkpoints[structure]),
                                             "iterations": info.get("iterations")}  # fmt: skip
        per = {kind: velocity_errors(net, d) for kind, d in calm.items()}
        per["all"] = velocity_errors(net, calm_all)
        summary["offline_one_step"][structure] = per
    histories = {s: i.get("history", []) for s, (_, i) in nets.items() if i.get("history")}
    if histories:
        plot_training(histories, out / "training.png")

    for wind, label in WINDS.items():
        sc = online[wind]
        say(f"flying the online set: {sc.name}, {online_s:g} s ({sc.n_steps} samples)")
        data = fly(sc, PIDController)
        floor = noise_floor(data, sc, nets["full"][0].params.mass, sc.sim.dt)
        t = data.t
        preds: dict[str, np.ndarray] = {}
        errors: dict[str, np.ndarray] = {}
        for structure in nets:
            for variant in VARIANTS:
                net = load_checkpoint(checkpoints[structure])[0]
                say(f"  {structure} / {variant}")
                if variant == "offline":
                    with torch.no_grad():
                        x, u, _y = data.tensors()
                        p = net(x, u)[:, 7:10].numpy()
                    err, t_inf, lrn = p - data.y[:, 7:10], np.zeros(0), None
                else:
                    cfg = dataclasses.replace(base_cfg, cbp=variant == "online_cbp")
                    lrn, p, err, t_inf = online_run(net, data, cfg, replay)
                key = f"{structure}/{variant}"
                preds[key], errors[key] = p, err
                rec: dict[str, Any] = {
                    "wind": wind, "structure": structure, "variant": variant,
                    **_errors(err),
                    "noise_floor_vel_rmse_mps": floor.tolist(),
                }  # fmt: skip
                if lrn is not None:
                    s = lrn.summary()
                    final = lrn.net
                    rec.update(
                        updates=s["updates"], proposed=s["proposed"], accepted=s["accepted"],
                        rejected=s["rejected"], expired=s["expired"],
                        refused=s["refused"], update_s_p50=s["update_s_p50"],
                        update_s_p99=s["update_s_p99"],
                        inference_ms_p50=float(1e3 * np.percentile(t_inf, 50)),
                        inference_ms_p99=float(1e3 * np.percentile(t_inf, 99)),
                        forgetting=velocity_errors(final, calm_all),
                        plasticity=lrn.plasticity(data.x, data.u),
                    )  # fmt: skip
                else:
                    rec["forgetting"] = summary["offline_one_step"][structure]["all"]
                summary["runs"].append(rec)
        plot_velocity_prediction(
            t, data.y[:, 7:10],
            {k: v for k, v in preds.items() if k.startswith("full/")},
            f"next-step velocity, full PINN, {label}", out / f"velocity_{wind}.png",
        )  # fmt: skip
        plot_errors(t, errors, floor, f"velocity error, {label}", out / f"errors_{wind}.png")
    plot_summary_bars(summary["runs"], out / "summary_bars.png")
    _headline(summary)
    return summary


def _headline(summary: dict[str, Any]) -> None:
    """Top-level keys: the paper's setting (full PINN, Gaussian force) per variant."""
    for r in summary["runs"]:
        if r["structure"] == "full" and r["wind"] == "paper_gaussian":
            keys = ("vel_max_err_mps", "vel_rmse_mps", "vel_rmse_second_half_mps")
            summary[r["variant"]] = {k: r[k] for k in keys}
            summary["noise_floor_vel_rmse_mps"] = r["noise_floor_vel_rmse_mps"]
            if r["variant"] == "online_cbp":
                summary["update_s_p50"] = r["update_s_p50"]
                summary["update_s_p99"] = r["update_s_p99"]
                summary["inference_ms_p50"] = r["inference_ms_p50"]
                summary["inference_ms_p99"] = r["inference_ms_p99"]


def _mm(values: Sequence[float]) -> str:
    """Per-axis values in m/s as mm/s, slash-separated."""
    return "/".join(f"{1e3 * x:.1f}" for x in values)


@dataclasses.dataclass(frozen=True)
class EstimateResult:
    """The estimation experiments' results, in the folder that holds their figures.

    Attributes:
        summary: What :func:`run_estimate` returns.
        folder: The folder of the figures (and of ``summary.json`` when written).
        checkpoints: The offline checkpoint per structure.
        online_s: Length of each online flight, s.
        flight_s: Length of each still-air flight, s.
    """

    summary: Mapping[str, Any]
    folder: Path
    checkpoints: Mapping[str, str | Path]
    online_s: float
    flight_s: float

    def lines(self) -> list[str]:
        """The offline one-step errors, each online run's errors, and the update and inference
        times, per axis in mm/s.
        """  # noqa: D205
        s = self.summary
        lines = [
            "one-step velocity error of the offline models, still air (max | RMSE per axis, mm/s)"
        ]
        for structure, per in s["offline_one_step"].items():
            a = per["all"]
            lines.append(f"  {structure:<9} max {_mm(a['vel_max_err_mps'])} | "
                         f"RMSE {_mm(a['vel_rmse_mps'])}")  # fmt: skip
        lines.append(
            "online phase (prequential; max | RMSE per axis, mm/s; forgetting = still-air RMSE "
            "after)"
        )
        for r in s["runs"]:
            extra = ""
            if "update_s_p50" in r:
                p = r["plasticity"]
                extra = (f"  upd {r['update_s_p50']:.3f} s, acc/rej {r['accepted']}/"
                         f"{r['rejected']}, replaced {p['units_replaced']}, dead "
                         f"{100 * p['dead_unit_fraction']:.0f}%")  # fmt: skip
            lines.append(
                f"  {r['wind']:<15}{r['structure']:<9}{r['variant']:<12} max "
                f"{_mm(r['vel_max_err_mps'])} | RMSE {_mm(r['vel_rmse_mps'])} (2nd half "
                f"{_mm(r['vel_rmse_second_half_mps'])}) | floor "
                f"{_mm(r['noise_floor_vel_rmse_mps'])} | forget "
                f"{_mm(r['forgetting']['vel_rmse_mps'])}{extra}"
            )
        if "inference_ms_p50" in s:
            lines.append(
                f"update {s['update_s_p50']:.3f} s p50 / {s['update_s_p99']:.3f} s p99 per "
                f"batch; inference {s['inference_ms_p50']:.3f} ms p50 / "
                f"{s['inference_ms_p99']:.3f} ms p99 per step (full PINN)"
            )
        return lines

    def write(self, out: str | Path | None = None) -> Path:
        """Write ``summary.json`` (provenance and the summary); its path.

        Args:
            out: The folder (made if needed); None: :attr:`folder`, beside the figures.
        """
        from mpc_pinn.experiments.output import output_dir, write_json
        from mpc_pinn.experiments.provenance import provenance

        record = provenance(checkpoints={k: str(v) for k, v in self.checkpoints.items()},
                            online_s=self.online_s, flight_s=self.flight_s)  # fmt: skip
        folder = self.folder if out is None else output_dir(out, "estimate")
        return write_json(folder / "summary.json", {"provenance": record, **self.summary})


def run_estimation(
    out: str | Path | None = None,
    checkpoint_full: str | Path | None = None,
    checkpoint_residual: str | Path | None = None,
    online_s: float = ESTIMATE_ONLINE_S,
    flight_s: float = OFFLINE_FLIGHT_S,
    seed: int = 0,
    progress: ProgressFn | None = None,
) -> EstimateResult:
    """Every estimation experiment (:func:`run_estimate`), its figures written into ``out``.

    Torch runs on one thread here (two on a busy machine slow every update).

    Args:
        out: The folder (made if needed); None: a fresh ``runs/estimate-TIMESTAMP``.
        checkpoint_full: The full-structure offline checkpoint (default: the shipped one).
        checkpoint_residual: The residual one (default: the shipped one).
        online_s: Length of each online flight, s.
        flight_s: Length of each still-air flight, s.
        seed: Seed of the flights and learners.
        progress: Receives one line per stage.

    Raises:
        ConfigError: A bad ``online_s`` or ``flight_s`` (the message starts with its name),
            before the first flight.
    """
    from mpc_pinn.experiments.output import output_dir
    from mpc_pinn.learning.learner import set_torch_threads

    set_torch_threads(1)
    folder = output_dir(out, "estimate")
    ckpts: dict[str, str | Path] = {
        "full": checkpoint_full or shipped_checkpoint("full"),
        "residual": checkpoint_residual or shipped_checkpoint("residual"),
    }
    summary = run_estimate(folder, ckpts, online_s=online_s, seed=seed, progress=progress,
                           flight_s=flight_s)  # fmt: skip
    return EstimateResult(summary, folder, ckpts, online_s, flight_s)
