"""The continual-learning study's stream: the estimator alone, learning prequentially.

A long stream (:data:`~mpc_pinn.experiments.defaults.STREAM_MIN` minutes by default) of the
scenario flown again and again with different seeds by a non-learning controller
(:data:`~mpc_pinn.experiments.defaults.STREAM_CONTROLLER`), so the regime changes every
minute, streamed prequentially through an :class:`~mpc_pinn.learning.learner.OnlineLearner`
per arm (:data:`~mpc_pinn.experiments.arms.STREAM_ARMS`, the gate on and off): per minute the
one-step velocity-prediction RMS error (m/s), and every ``probe_every_s`` of stream the live
network's plasticity on the latest samples (dead units, effective rank of the last hidden
layer's features, mean |weight|, units replaced).

The learner of the stream is the closed loop's (``pinn-online``'s resolved ``learner``
settings, :func:`~mpc_pinn.learning.config.loop_learner_config` by default) in ``sync`` mode.
It learns from what the controller had: the estimated states and the estimated mean thrust
over each step (the command through the controller's own motor model where it has motor
states), as the PINN controllers' learners do. Its ``units_replaced`` (and the summary's
``replaced_units``) count the units CBP has replaced in the network being trained, as
restored: a rejection, fallback or reset takes CBP's counter back with the weights.

The stream's flights, then every arm on every stream, are jobs of the job engine
(:func:`~mpc_pinn.experiments.engine.run_all`): on Dask, or here with ``workers = 0``. The
jobs read and write the study's folder, so the workers of a ``scheduler`` must see it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mpc_pinn.control.controller import Transition, Truth
from mpc_pinn.errors import ConfigError, MpcPinnError
from mpc_pinn.experiments.arms import STREAM_ARMS, StreamArm, learns, setting_grid, variant_label
from mpc_pinn.experiments.binning import Binned, binned, n_minutes, ratios
from mpc_pinn.experiments.defaults import (
    CONTINUAL_SCENARIO,
    CONTINUAL_SEEDS,
    LAST_MINUTES,
    MINUTE_S,
    PROBE_EVERY_S,
    STREAM_CONTROLLER,
    STREAM_MIN,
)
from mpc_pinn.experiments.engine import Outcome, run_all
from mpc_pinn.experiments.fly import fly, scenario_for
from mpc_pinn.experiments.output import output_dir, write_json
from mpc_pinn.experiments.provenance import jsonable
from mpc_pinn.experiments.registry import entry, resolve_settings
from mpc_pinn.experiments.runner import check_scenario
from mpc_pinn.experiments.seed_stats import (
    LEARNER_COUNTS,
    acceptance,
    finite_mean,
    geo_mean_lists,
    mean_lists,
    ratio_ci,
    verdicts,
)
from mpc_pinn.experiments.sweep import scenario_digest
from mpc_pinn.files import atomic_path
from mpc_pinn.learning.config import LearnerConfig
from mpc_pinn.tables import apply_overrides, has_key
from mpc_pinn.world.scenario import Scenario, load_scenario

#: Flight i of stream seed s flies the scenario with seed ``FLIGHT_SEED_STRIDE * s + i``.
FLIGHT_SEED_STRIDE = 100
#: Plasticity measures of :meth:`~mpc_pinn.learning.learner.OnlineLearner.plasticity`.
PLASTICITY_KEYS = ("dead_unit_fraction", "effective_rank", "mean_abs_weight", "units_replaced")
#: The prequential errors of an arm on a stream (m/s): the arm's and the frozen network's,
#: against the estimated next state and on the true states.
ERROR_KEYS = ("err", "err_true", "frozen_err", "frozen_err_true")

# ---------------------------------------------------------------------------------------------
# The stream's data
# ---------------------------------------------------------------------------------------------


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


class _Recorder:
    """A probe: each step as a learner would be given it, with the plant's true states.

    The runner feeds it the truth (the controller flying the stream never sees it).
    """

    keys: tuple[str, ...] = ()

    def __init__(self, controller: Any) -> None:
        self.thrust_of = getattr(controller, "effective_thrust", None)
        self.recorded: list[tuple[np.ndarray, ...]] = []

    def observe(self, transition: Transition, truth: Truth) -> dict[str, float]:
        """Keep (x, the thrust that acted, x_next, the true x and x_next)."""
        thrust = transition.u if self.thrust_of is None else self.thrust_of(transition)
        self.recorded.append((transition.x, np.asarray(thrust, dtype=float), transition.x_next,
                              truth.x, truth.x_next))  # fmt: skip
        return {}

    def summary(self) -> dict[str, Any]:
        """Nothing for the run's summary."""
        return {}


def fly_segment(
    scenario: str,
    seed: int,
    duration_s: float,
    controller: str = STREAM_CONTROLLER,
    overrides: Mapping[str, Any] | None = None,
) -> dict[str, np.ndarray]:
    """Fly one segment of a stream; its samples as the learner of a PINN controller sees them.

    Args:
        scenario: Scenario name or file.
        seed: The flight's seed.
        duration_s: The flight's duration, s.
        controller: The registered controller that flies it.
        overrides: Settings by dotted key; those the controller has apply.

    Returns:
        ``x``, ``y`` (estimated state and next state, (n, 13)), ``u`` (the estimated mean
        thrust over the step, N, (n, 4): the command through the controller's motor model, or
        the command), ``x_true``, ``y_true`` (the plant's true states, (n, 13)).

    Raises:
        MpcPinnError: The flight crashed (a stream needs every sample).
    """
    sc, _ = scenario_for(scenario, duration_s=duration_s, seed=seed)
    settings_cls = entry(controller).settings_class()
    mine = {k: v for k, v in (overrides or {}).items() if has_key(settings_cls, k)}
    recorder: list[_Recorder] = []

    def record(ctrl: Any) -> _Recorder:
        recorder.append(_Recorder(ctrl))
        return recorder[0]

    log = fly(sc, controller, overrides=mine, probes=[record])
    if log.crashed:
        raise MpcPinnError(f"stream flight {sc.name} seed {seed} crashed: {log.crash_reason}")
    cols = [np.asarray([r[i] for r in recorder[0].recorded], dtype=float) for i in range(5)]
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
# Prequential learning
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

    from mpc_pinn.learning.online import OnlineLearner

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
    scenario: Scenario | None = None,
    fixed: Mapping[str, Any] | None = None,
    source: str = "fixed",
) -> LearnerConfig:
    """The closed loop's learner (``pinn-online``'s resolved ``learner``) in ``sync`` mode.

    ``fixed``: ``learner.*`` settings (dotted, as ``--set``) over it; ``source`` names where
    they came from in an error's message.
    """
    own = {k: v for k, v in (fixed or {}).items() if k.startswith("learner.")}
    learner = resolve_settings("pinn-online", scenario, own, source).learner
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
# The stream's jobs (on the job engine's workers, or here with workers = 0)
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FlightJob:
    """Fly flight ``index`` of ``plan`` into the npz file ``path``."""

    plan: StreamPlan
    index: int
    path: str

    @property
    def name(self) -> str:
        """For progress lines and errors."""
        return f"stream seed {self.plan.seed} flight {self.index + 1}/{len(self.plan.durations)}"


@dataclass(frozen=True)
class ArmJob:
    """One arm (variant ``label``) on the stream of ``seed``, kept in ``stream_file``.

    Attributes:
        seed: The stream's seed.
        label: The arm's variant.
        stream_file: The stream's npz file.
        checkpoint: The starting network's checkpoint file.
        config: The arm's learner.
        learns: False: the starting network predicts throughout.
        probe_every: Samples between plasticity probes (0: none).
        dt: Time between samples, s.
        minute_s: Length of a minute of the tables, s.
        minutes: Minutes of the stream.
    """

    seed: int
    label: str
    stream_file: str
    checkpoint: str
    config: LearnerConfig
    learns: bool
    probe_every: int
    dt: float
    minute_s: float
    minutes: int

    @property
    def name(self) -> str:
        """For progress lines and errors."""
        return f"stream seed {self.seed}: {self.label}"


def _fly_flight(job: FlightJob) -> str:
    """Fly ``job``'s flight into its file; the file."""
    from mpc_pinn.learning.learner import set_torch_threads

    set_torch_threads(1)
    plan, i = job.plan, job.index
    seg = fly_segment(plan.scenario, plan.flight_seeds[i], plan.durations[i], plan.controller)
    with atomic_path(job.path) as tmp:
        np.savez_compressed(tmp, **seg)
    return job.path


def _run_arm(job: ArmJob) -> dict[str, Any]:
    """One arm on one stream: per-minute sums (:data:`ERROR_KEYS`), probes (with stream time, s),
    the learner's summary and the wall time, s.
    """  # noqa: D205
    from mpc_pinn.learning.checkpoint import load_checkpoint
    from mpc_pinn.learning.learner import set_torch_threads

    set_torch_threads(1)
    net, _ = load_checkpoint(job.checkpoint)
    with np.load(job.stream_file) as f:
        data = {k: f[k] for k in ("x", "u", "y", "x_true", "y_true")}
    tic = time.perf_counter()
    res = prequential(net, data, job.config, job.learns, job.probe_every)
    t = np.arange(len(data["x"])) * job.dt
    out: dict[str, Any] = {
        name: binned(res[name], t, job.minute_s, job.minutes).as_dict() for name in ERROR_KEYS
    }
    out["probes"] = [{"t_s": p.pop("sample") * job.dt, **p} for p in res["probes"]]
    out["summary"] = {k: v for k, v in res["summary"].items() if not isinstance(v, dict)}
    out["wall_s"] = time.perf_counter() - tic
    return out


def _value(outcome: Outcome[Any]) -> Any:
    """A job's result, or its error as an MpcPinnError naming the job (the study stops)."""
    err = outcome.error
    if err is None:
        return outcome.value
    if isinstance(err, MpcPinnError):
        raise err
    raise MpcPinnError(f"{outcome.item.name} failed: {type(err).__name__}: {err}") from err


def _stream_path(folder: Path, plan: StreamPlan) -> Path:
    return folder / f"stream_seed{plan.seed}_{plan.key}.npz"


def _part_path(folder: Path, plan: StreamPlan, i: int) -> Path:
    return folder / f".part_seed{plan.seed}_{i}_{plan.key}.npz"


# ---------------------------------------------------------------------------------------------
# The stream study
# ---------------------------------------------------------------------------------------------


def stream_study(
    scenario: str = CONTINUAL_SCENARIO,
    seeds: Sequence[int] = CONTINUAL_SEEDS,
    stream_min: float = STREAM_MIN,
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
    progress: Callable[[str], None] | None = None,
    resume: bool = False,
    scheduler: str | None = None,
) -> dict[str, Any]:
    """Stream ``stream_min`` minutes of the scenario through each arm's learner, per seed.

    The stream of seed s is the scenario flown by ``controller`` back to back, flights of
    ``flight_s`` (default: the scenario's duration) with seeds ``FLIGHT_SEED_STRIDE * s + i``;
    it is kept in ``OUT/stream`` (``resume`` reuses a stream and the arms' results found
    there for the same settings). ``fixed`` ``learner.*`` settings apply to every arm; each
    value of a swept ``learner.*`` key makes a variant of each learning arm. The flights and
    the arms run on the job engine: ``workers`` local worker processes (0: here), or the
    cluster at ``scheduler``.

    Returns:
        ``runs`` (per arm and seed: per-minute RMS errors of the arm and of the frozen
        network, against the estimated next state and on the true states, the last minutes'
        ratio, plasticity probes, learner counts), ``arms`` (per variant over seeds),
        ``verdicts`` and, with swept keys, ``tuning`` (variants by the last minutes' error).

    Raises:
        ConfigError: A setting that is not ``learner.*``, a bad one, or a bad controller.
        MpcPinnError: A flight crashed or a job failed (naming it).
    """
    fixed, swept = dict(fixed or {}), {k: list(v) for k, v in (swept or {}).items()}
    check_stream_settings(fixed, swept)
    sc0 = load_scenario(scenario)
    check_scenario(sc0)
    flight_s = float(flight_s or sc0.duration_s)
    scenario_for(sc0, duration_s=flight_s)  # refuses a bad flight length
    stream_s = float(stream_min) * minute_s
    minutes = n_minutes(stream_s, minute_s)
    base = stream_learner_config(sc0, fixed)
    check_stream_controller(controller, sc0)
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
        grid = setting_grid(list(swept), swept) if STREAM_ARMS[name].learns else [{}]
        variants += [(variant_label(name, values), name, values) for values in grid]
    configs = {
        (s, label): _stream_config(base, STREAM_ARMS[arm], values, plans[s].regime_changes)
        for s in seeds
        for label, arm, values in variants
    }
    say = progress or (lambda msg: None)
    engine = {"workers": workers, "scheduler": scheduler}

    # 1. The streams' flights, a part file each, joined into the stream's file.
    todo = [p for p in plans.values() if not (resume and _stream_path(folder, p).is_file())]
    flights = [FlightJob(p, i, str(_part_path(folder, p, i)))
               for p in todo for i in range(len(p.durations))]  # fmt: skip
    flown = 0

    def flight_done(outcome: Outcome[FlightJob]) -> None:
        nonlocal flown
        _value(outcome)
        flown += 1
        say(f"[{flown}/{len(flights)}] {outcome.item.name} flown ({outcome.wall_s:.0f} s)")

    run_all(_fly_flight, flights, flight_done, **engine)
    for plan in todo:
        parts = [_part_path(folder, plan, i) for i in range(len(plan.durations))]
        arrays: dict[str, list[np.ndarray]] = {}
        for p in parts:
            with np.load(p) as f:
                for k in f.files:
                    arrays.setdefault(k, []).append(f[k])
        with atomic_path(_stream_path(folder, plan)) as tmp:
            np.savez_compressed(tmp, **{k: np.concatenate(v) for k, v in arrays.items()})
        for p in parts:
            p.unlink()

    # 2. Every arm on every stream; each result is kept under a hash of what decides it.
    results: dict[tuple[int, str], dict[str, Any]] = {}
    files: dict[tuple[int, str], Path] = {}
    jobs: list[ArmJob] = []
    for s, plan in plans.items():
        for label, arm, _ in variants:
            job = ArmJob(s, label, str(_stream_path(folder, plan)), checkpoint,
                         configs[(s, label)], STREAM_ARMS[arm].learns, probe_every, dt,
                         minute_s, minutes)  # fmt: skip
            decides = [plan.key, label, job.config, job.learns, probe_every, minute_s, minutes,
                       checkpoint]  # fmt: skip
            ident = json.dumps(jsonable(decides), sort_keys=True)
            file = folder / "arms" / f"{hashlib.sha256(ident.encode()).hexdigest()[:16]}.json"
            files[(s, label)] = file
            if resume and file.is_file():
                results[(s, label)] = json.loads(file.read_text())
            else:
                jobs.append(job)
    finished = 0

    def arm_done(outcome: Outcome[ArmJob]) -> None:
        nonlocal finished
        job = outcome.item
        results[(job.seed, job.label)] = _value(outcome)
        finished += 1
        say(f"[{finished}/{len(jobs)}] {job.name} ({outcome.wall_s:.0f} s)")

    run_all(_run_arm, jobs, arm_done, **engine)
    runs = []
    for s in plans:
        for label, arm, values in variants:
            res = results[(s, label)]
            write_json(files[(s, label)], res)
            runs.append(_stream_run(res, label, arm, values, s, configs[(s, label)],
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
    config: LearnerConfig,
    last: int,
) -> dict[str, Any]:
    tables = {k: Binned.from_dict(res[k]) for k in ERROR_KEYS}
    row: dict[str, Any] = {"arm": label, "base_arm": arm, "settings": dict(values),
                           "seed": seed, "crashed": False,
                           "learns": STREAM_ARMS[arm].learns,
                           "resets_at_s": list(config.reset_at_s)}  # fmt: skip
    for k, b in tables.items():
        row[f"{k}_per_min_mps"] = b.rms().tolist()
        row[f"{k}_last_mps"] = b.last(last)
        row[f"{k}_all_mps"] = b.span(0, len(b.count))
    for prefix in ("", "_true"):
        row[f"ratio{prefix}_per_min"] = ratios(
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
    for k in ERROR_KEYS:
        out[f"{k}_per_min_mps"] = mean_lists([r[f"{k}_per_min_mps"] for r in runs])
        out[f"{k}_last_mean_mps"] = finite_mean([r[f"{k}_last_mps"] for r in runs])
        out[f"{k}_all_mean_mps"] = finite_mean([r[f"{k}_all_mps"] for r in runs])
    out["ratio_last"] = ratio_ci([r["ratio_last"] for r in runs])
    out["ratio_true_last"] = ratio_ci([r["ratio_true_last"] for r in runs])
    out["ratio_per_min"] = geo_mean_lists([r["ratio_per_min"] for r in runs])
    out["ratio_true_per_min"] = geo_mean_lists([r["ratio_true_per_min"] for r in runs])
    probes = [r["probes"] for r in runs if r["probes"]]
    if probes:
        n = min(len(p) for p in probes)
        out["plasticity"] = {"t_s": [probes[0][i]["t_s"] for i in range(n)]} | {
            k: mean_lists([[p[i][k] for i in range(n)] for p in probes]) for k in PLASTICITY_KEYS
        }
    if out["learns"]:
        out["learner"] = acceptance([r["learner"] for r in runs])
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


def check_stream_settings(fixed: Mapping[str, Any], swept: Mapping[str, Any]) -> None:
    """Refuse a setting the stream's learner does not take (anything but ``learner.*``).

    Raises:
        ConfigError: Starting with ``fixed`` or ``swept``, naming the key.
    """
    for param, keys in (("fixed", fixed), ("swept", swept)):
        for key in keys:
            if not key.startswith("learner."):
                raise ConfigError(
                    f"{param} setting {key!r}: the stream takes only learner.* settings"
                )


def check_stream_controller(controller: str, scenario: Scenario) -> None:
    """Refuse an unknown stream controller, or one that learns (its data would move with it).

    Raises:
        ConfigError: Naming the controller.
    """
    resolve_settings(controller, scenario, None, "stream_controller")
    if learns(controller):
        raise ConfigError(
            f"stream_controller {controller!r} learns: the stream needs a non-learning one"
        )
