"""Step-time benchmarks: controllers in closed loop, QP back-ends, linearisation back-ends.

Per controller over a closed-loop flight; the QP back-end choice on the nominal MPC's QPs; the
learned model's Jacobian back-ends on the horizons ``pinn-offline`` linearised along.

Times are wall-clock on whatever else the machine is doing: quote medians and p99s, and rerun
when a number looks off.

:func:`run_bench` does all three and returns a :class:`BenchResult`, which writes
``bench.json`` and formats the table the command line prints.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from mpc_pinn.control.mpc import MPCSettings
from mpc_pinn.control.prediction import MotorStateModel
from mpc_pinn.control.qp import LTVQP
from mpc_pinn.errors import ConfigError
from mpc_pinn.experiments.defaults import BENCH_CONTROLLERS, BENCH_DURATION_S, BENCH_SCENARIO
from mpc_pinn.experiments.fly import fly, scenario_for
from mpc_pinn.experiments.log import ESTIMATE_KEY, OBSERVE_KEY
from mpc_pinn.experiments.metrics import control_period_ms
from mpc_pinn.experiments.registry import check_overrides, resolve_settings
from mpc_pinn.world.scenario import Scenario, load_scenario

ProgressFn = Callable[[str], None]


def _stats(values_ms: np.ndarray) -> dict[str, float]:
    return {
        "p50": float(np.percentile(values_ms, 50)),
        "p99": float(np.percentile(values_ms, 99)),
        "max": float(values_ms.max()),
        "mean": float(values_ms.mean()),
    }


def _default_scenario() -> Scenario:
    """What the benchmarks fly when not told: 12 s of lemniscate_wind."""
    return load_scenario(BENCH_SCENARIO).with_overrides(duration_s=BENCH_DURATION_S)


@dataclasses.dataclass(frozen=True)
class Timing:
    """Percentiles of a time over a flight's steps, ms."""

    p50: float
    p99: float
    max: float
    mean: float

    @classmethod
    def of(cls, values_ms: np.ndarray) -> Timing:
        """The percentiles of ``values_ms`` (ms)."""
        return cls(**_stats(np.asarray(values_ms)))


#: A :class:`BenchEntry`'s fields that a controller may not have (left out of its JSON).
_OPTIONAL = ("learner_updates", "learner_accepted", "learner_applied", "lin_ms", "qp_ms",
             "estimate_ms", "observe_ms", "qp_iter_p50")  # fmt: skip


@dataclasses.dataclass(frozen=True)
class BenchEntry:
    """One controller's closed-loop step times (ms) and counts over a benchmark flight.

    Attributes:
        steps: Control steps flown.
        motor_tau_s: The plant's motor time constant the controller was told, s (0: none).
        crashed: Whether the flight crashed.
        step_ms: The controller's step.
        pos_rmse_m: Tracking RMSE, m.
        realtime_factor: Simulated time over wall time.
        deadline_misses: Steps alone longer than a control period.
        fallbacks: QP fallback steps.
        controller_config: The controller's resolved settings.
        control_ms: The control period's work: the state estimate plus the step.
        learner_updates: The learner's updates (learning controllers only).
        learner_accepted: Its accepted candidates.
        learner_applied: Its candidates in use.
        lin_ms: The MPC's linearisation (MPCs only).
        qp_ms: The MPC's QP solve (MPCs only).
        estimate_ms: The state estimate a step flew on (sensor read, estimator update).
        observe_ms: The controller's ``observe`` after the step.
        qp_iter_p50: Median OSQP iterations (MPCs only).
    """

    steps: int
    motor_tau_s: float
    crashed: bool
    step_ms: Timing
    pos_rmse_m: float
    realtime_factor: float
    deadline_misses: int
    fallbacks: int
    controller_config: Any
    control_ms: Timing
    learner_updates: int | None = None
    learner_accepted: int | None = None
    learner_applied: int | None = None
    lin_ms: Timing | None = None
    qp_ms: Timing | None = None
    estimate_ms: Timing | None = None
    observe_ms: Timing | None = None
    qp_iter_p50: float | None = None

    def as_dict(self) -> dict[str, Any]:
        """The entry as ``bench.json`` holds it: the fields a controller has, in the file's
        order, times as ``{p50, p99, max, mean}``.
        """  # noqa: D205
        order = ("steps", "motor_tau_s", "crashed", "step_ms", "pos_rmse_m", "realtime_factor",
                 "deadline_misses", "fallbacks", "controller_config", "learner_updates",
                 "learner_accepted", "learner_applied", "lin_ms", "qp_ms", "estimate_ms",
                 "observe_ms", "control_ms", "qp_iter_p50")  # fmt: skip
        out = {}
        for name in order:
            value = getattr(self, name)
            if value is None and name in _OPTIONAL:
                continue
            out[name] = dataclasses.asdict(value) if isinstance(value, Timing) else value
        return out

    @classmethod
    def from_dict(cls, entry: Mapping[str, Any]) -> BenchEntry:
        """The entry of a ``bench.json`` controller (:meth:`as_dict`'s inverse)."""
        fields = {f.name: f.type for f in dataclasses.fields(cls)}
        return cls(**{
            k: Timing(**v) if k.endswith("_ms") and isinstance(v, Mapping) else v
            for k, v in entry.items() if k in fields
        })  # fmt: skip

    def line(self, name: str, width: int) -> str:
        """The entry's line of :meth:`BenchResult.lines`'s table."""
        s = self.step_ms
        line = f"{name:<{width}}{s.p50:>10.2f}{s.p99:>8.2f}{s.max:>8.2f}"
        lin, qp = self.lin_ms, self.qp_ms
        if lin and qp:
            line += f"{lin.p50:>9.3f}{lin.p99:>7.3f}{qp.p50:>8.3f}{qp.p99:>7.3f}"
            line += f"{self.qp_iter_p50:>6.0f}"
        else:
            line += " " * 37
        est, period, obs = self.estimate_ms, self.control_ms, self.observe_ms
        line += f"{_p50(est):>9.3f}{period.p50:>10.2f}{period.p99:>7.2f}{_p50(obs):>9.3f}"
        line += f"{self.deadline_misses:>8d}{self.fallbacks:>8d}{self.realtime_factor:>7.1f}"
        return line + ("  CRASHED" if self.crashed else "")


def _p50(timing: Timing | None) -> float:
    return float("nan") if timing is None else timing.p50


def bench_controllers(
    controllers: Sequence[str] = BENCH_CONTROLLERS,
    scenario: Scenario | None = None,
    progress: ProgressFn | None = None,
    overrides: Mapping[str, Any] | None = None,
    motor_tau_s: float = 0.0,
) -> dict[str, BenchEntry]:
    """Closed-loop step times per controller on ``scenario`` (default: 12 s of lemniscate_wind).

    ``overrides`` are controller settings by dotted key, applied where a controller
    has the key. ``motor_tau_s`` > 0 (s): the plant's motors lag with this time constant and the
    controllers are told it, so the MPCs predict with motor states (17 states) and the PID
    compensates the lag; 0: the scenario's plant, controllers without motor states.

    Returns:
        Per controller: step, linearisation, QP, state-estimate and ``observe`` times, and
        the control period's (estimate plus step), in ms (p50, p99, max, mean), QP
        iterations, fallbacks, deadline misses, tracking RMSE, the real-time factor, the
        learner's counts for the learning controllers, the ``motor_tau_s`` the controller was
        told, and the ``controller_config``.
    """
    sc = scenario or _default_scenario()
    overrides = dict(overrides or {})
    check_overrides(overrides, controllers, "--set")
    settings = {name: resolve_settings(name, sc, overrides) for name in controllers}
    params = None
    if motor_tau_s:
        if not motor_tau_s > 0:
            raise ConfigError(f"bench motor time constant must be >= 0 s, got {motor_tau_s!r}")
        sc = dataclasses.replace(sc, sim=dataclasses.replace(sc.sim, motor_tau_s=motor_tau_s))
        params = dataclasses.replace(sc.nominal_params(), motor_tau_s=motor_tau_s)
    out: dict[str, BenchEntry] = {}
    for name in controllers:
        if progress:
            told = f", motor states at {1e3 * motor_tau_s:g} ms" if motor_tau_s else ""
            progress(f"flying {sc.name} with {name} ({sc.n_steps} steps{told})")
        log = fly(sc, name, settings=settings[name], params=params)
        s = log.summary()
        timed = {k: Timing.of(log.info[k]) for k in ("lin_ms", "qp_ms", ESTIMATE_KEY, OBSERVE_KEY)
                 if k in log.info}  # fmt: skip
        out[name] = BenchEntry(
            steps=log.n_steps,
            motor_tau_s=motor_tau_s,
            crashed=log.crashed,
            step_ms=Timing.of(1e3 * log.step_time_s),
            pos_rmse_m=s["pos_rmse_m"],
            realtime_factor=s["realtime_factor"],
            deadline_misses=s["deadline_misses"],
            fallbacks=s["fallbacks"],
            controller_config=settings[name],
            control_ms=Timing.of(control_period_ms(log)),
            **{k: s[k] for k in ("learner_updates", "learner_accepted", "learner_applied")
               if k in s},
            **timed,
            qp_iter_p50=float(np.median(log.info["qp_iter"])) if "qp_iter" in log.info else None,
        )  # fmt: skip
    return out


def _record_qps(scenario: Scenario, settings: MPCSettings) -> tuple[list[np.ndarray], LTVQP]:
    """The QP parameters of every step the nominal MPC solved, and a fresh QP of its shape."""
    store: list[np.ndarray] = []
    fresh: list[LTVQP] = []

    def record(ctl: Any) -> None:
        solve = ctl.qp.solve
        ctl.qp.solve = lambda p: (store.append(p.copy()), solve(p))[1]
        # The same shape (motor states, if the scenario's model has them), set up anew.
        c, model = ctl.config, ctl.model
        pattern = model.jacobian_pattern if isinstance(model, MotorStateModel) else None
        fresh.append(LTVQP(ctl.params, c.horizon, c.weights, c.floor_z, c.osqp,
                           nx=model.nx, pattern=pattern))  # fmt: skip

    fly(scenario, "nominal", settings=settings, on_build=record)
    return store, fresh[0]


def bench_qp_backends(
    scenario: Scenario | None = None,
    repeats: int = 1,
    overrides: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The MPC's closed-loop QPs solved by OSQP directly and through CasADi's ``conic``.

    Both get the same numbers (formed by the same CasADi function) and the same tolerances.
    Direct: ``update`` + warm start + ``solve`` on one solver set up once. CasADi: a
    ``conic("osqp")`` called with the full matrices, which sets OSQP up at every call. The QPs
    are the nominal MPC's on ``scenario`` (default: 12 s of lemniscate_wind), with its settings
    after ``overrides``.
    """
    sc = scenario or _default_scenario()
    settings = resolve_settings("nominal", sc, overrides)
    params, direct = _record_qps(sc, settings)
    s = direct.settings
    rows, colind = direct.p_pattern
    a_rows, a_colind = direct.a_pattern
    nz, m = direct.nz, direct.n_rows
    p_sp = ca.Sparsity(nz, nz, colind.tolist(), rows.tolist())
    h_sp = p_sp + p_sp.T
    a_sp = ca.Sparsity(m, nz, a_colind.tolist(), a_rows.tolist())
    opts = {
        "osqp": {
            "eps_abs": s.eps_abs, "eps_rel": s.eps_rel, "max_iter": s.max_iter,
            "polishing": s.polish, "adaptive_rho": s.adaptive_rho,
            "check_termination": s.check_termination, "verbose": False,
        },
        "warm_start_primal": True,
        "warm_start_dual": True,
        "error_on_fail": False,
    }  # fmt: skip
    conic = ca.conic("mpc_qp", "osqp", {"h": h_sp, "a": a_sp}, opts)
    t_direct, t_casadi, du = [], [], []
    x_prev = lam_a = None
    for _ in range(repeats):
        for p in params:
            tic = time.perf_counter()
            sol = direct.solve(p)
            t_direct.append(time.perf_counter() - tic)
            tic = time.perf_counter()
            px, q, ax, lo, up = direct._data(p)
            p_triu = ca.DM(p_sp, px)
            h = p_triu + p_triu.T - ca.diag(ca.diag(p_triu))
            args = {"h": h, "g": q, "a": ca.DM(a_sp, ax), "lba": lo, "uba": up}
            if x_prev is not None:
                args.update(x0=x_prev, lam_a0=lam_a)
            res = conic(**args)
            t_casadi.append(time.perf_counter() - tic)
            x_prev, lam_a = res["x"], res["lam_a"]
            if sol.ok:
                u_casadi = np.asarray(res["x"]).ravel()[direct.u_index(0)]
                du.append(float(np.max(np.abs(u_casadi - sol.us[0]))))
    return {
        "qps": len(t_direct),
        "osqp_direct_ms": _stats(1e3 * np.asarray(t_direct)),
        "casadi_conic_osqp_ms": _stats(1e3 * np.asarray(t_casadi)),
        "max_first_input_difference_n": max(du) if du else float("nan"),
    }


def _record_horizons(scenario: Scenario, settings: Any) -> tuple[Any, list[tuple[np.ndarray, ...]]]:
    """Fly ``pinn-offline``; its learned part and every (xs, us) its MPC linearised along."""
    store: list[tuple[np.ndarray, ...]] = []
    built: list[Any] = []

    def record(ctl: Any) -> None:
        built.append(ctl.learned)
        linearize = ctl.learned.pinn.linearize

        def recorded(xs: np.ndarray, us: np.ndarray) -> tuple[np.ndarray, ...]:
            store.append((xs.copy(), us.copy()))
            return linearize(xs, us)

        ctl.learned.pinn.linearize = recorded

    fly(scenario, "pinn-offline", settings=settings, on_build=record)
    return built[0], store


def bench_linearization(
    scenario: Scenario | None = None,
    repeats: int = 3,
    overrides: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The learned model's linearisation per control step by each Jacobian back-end.

    The horizons are those ``pinn-offline``'s MPC linearised along over ``scenario`` (default:
    12 s of lemniscate_wind), with its settings after ``overrides`` (``pinn.checkpoint``,
    ``pinn.jacobian``). Each is linearised ``repeats`` times by a ``PINNModel`` per back-end
    (``exact_relu``, if the network is a ReLU PINN, and ``torch_func``), the two taking turns
    in the same run, so they share the machine's load. A time is one whole ``linearize`` (the
    network's Jacobian and, for ``residual``, the nominal model's), what an MPC step pays.

    Returns:
        The horizons timed and their length, the network (structure, activation, checkpoint),
        the back-end the controller used, per back-end the times in ms (p50, p99, max, mean),
        the p50 and p99 ratios torch_func / exact_relu, and the largest difference between the
        back-ends' (A, B, c) relative to the largest entry of each.
    """
    from mpc_pinn.learning.network import PINN, Activation
    from mpc_pinn.learning.pinn_model import JacobianBackend, PINNModel

    if repeats < 1:
        raise ConfigError(f"bench_linearization repeats must be >= 1, got {repeats!r}")
    sc = scenario or _default_scenario()
    settings = resolve_settings("pinn-offline", sc, overrides)
    ctl, horizons = _record_horizons(sc, settings)
    net = ctl.pinn.net
    backends = [JacobianBackend.TORCH_FUNC]
    if isinstance(net, PINN) and net.activation is Activation.RELU:
        backends.insert(0, JacobianBackend.EXACT_RELU)
    models = {
        b: PINNModel(net, settings.mpc.horizon, settings.mpc.jit, settings.pinn.jacobian,
                     ctl.pinn.nominal, jacobian_backend=b)
        for b in backends
    }  # fmt: skip
    times: dict[str, list[float]] = {b: [] for b in backends}
    for r in range(repeats):
        for i, (xs, us) in enumerate(horizons):
            order = backends if (i + r) % 2 == 0 else backends[::-1]
            for b in order:
                tic = time.perf_counter()
                models[b].linearize(xs, us)
                times[b].append(time.perf_counter() - tic)
    out: dict[str, Any] = {
        "horizons": len(horizons),
        "horizon": settings.mpc.horizon,
        "repeats": repeats,
        "checkpoint": ctl.checkpoint,
        "structure": str(net.structure),
        "activation": str(getattr(net, "activation", "")),
        "jacobian": str(settings.pinn.jacobian),
        "controller_backend": str(ctl.pinn.jacobian_backend),
    }
    for b in backends:
        out[f"{b}_ms"] = _stats(1e3 * np.asarray(times[b]))
    if JacobianBackend.EXACT_RELU in models:
        exact, general = out["exact_relu_ms"], out["torch_func_ms"]
        out["ratio_p50"] = general["p50"] / exact["p50"]
        out["ratio_p99"] = general["p99"] / exact["p99"]
        diff = 0.0
        for xs, us in horizons:
            pairs = zip(*(models[b].linearize(xs, us) for b in backends), strict=True)
            for m_e, m_g in pairs:
                diff = max(diff, float(np.abs(m_g - m_e).max() / max(np.abs(m_e).max(), 1e-300)))
        out["max_relative_difference"] = diff
    return out


@dataclasses.dataclass(frozen=True)
class BenchResult:
    """A finished benchmark: every controller's step times, and the back-ends'.

    Attributes:
        scenario: The scenario as the caller named it (a name or a file).
        duration_s: Seconds flown per controller (None: the scenario's own).
        controllers: Per controller, its closed-loop times (:func:`bench_controllers`).
        qp_backends: The QP back-ends' times (:func:`bench_qp_backends`).
        linearization: The Jacobian back-ends' times (:func:`bench_linearization`).
        flown: The scenario as flown, for the provenance.
        overrides: The controller settings changed, by dotted key.
        motor_states: Per controller, its times with the plant's motors lagging and the
            controller told it; None if not flown.
        motor_tau_s: That motor time constant, s; None if not flown.
    """

    scenario: str
    duration_s: float | None
    controllers: Mapping[str, BenchEntry]
    qp_backends: Mapping[str, Any]
    linearization: Mapping[str, Any]
    flown: Scenario
    overrides: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    motor_states: Mapping[str, BenchEntry] | None = None
    motor_tau_s: float | None = None

    def as_dict(self) -> dict[str, Any]:
        """The result as ``bench.json`` holds it, less the provenance."""
        out: dict[str, Any] = {
            "scenario": self.scenario,
            "duration_s": self.duration_s,
            "controllers": {n: e.as_dict() for n, e in self.controllers.items()},
        }
        if self.motor_states is not None:
            out["motor_states"] = {n: e.as_dict() for n, e in self.motor_states.items()}
        return out | {"qp_backends": dict(self.qp_backends),
                      "linearization": dict(self.linearization)}  # fmt: skip

    def write(self, out: str | Path | None = None) -> Path:
        """Write ``bench.json`` (provenance and :meth:`as_dict`) into ``out``; its path.

        Args:
            out: The folder (made if needed); None: a fresh ``runs/bench-TIMESTAMP``.
        """
        from mpc_pinn.experiments.output import output_dir, write_json
        from mpc_pinn.experiments.provenance import provenance

        record = provenance(scenario=self.flown, overrides=dict(self.overrides))
        path = output_dir(out, "bench") / "bench.json"
        return write_json(path, {"provenance": record, **self.as_dict()})

    def lines(self) -> list[str]:
        """The table of step times per controller (ms), what its columns are, and the QP and
        linearisation back-ends' times.
        """  # noqa: D205
        rows = dict(self.controllers)
        rows |= {f"{n} +motors": e for n, e in (self.motor_states or {}).items()}
        cols = (("step p50", 10), ("p99", 8), ("max", 8), ("lin p50", 9), ("p99", 7),
                ("QP p50", 8), ("p99", 7), ("iter", 6), ("est p50", 9), ("+est p50", 10),
                ("p99", 7), ("obs p50", 9), ("misses", 8), ("fallb.", 8), ("RTF", 7))  # fmt: skip
        width = max(18, *(len(n) + 2 for n in rows))
        head = f"{'controller':<{width}}" + "".join(f"{h:>{w}}" for h, w in cols)
        lines = [head + "   (times in ms)"]
        lines += [e.line(name, width) for name, e in rows.items()]
        lines.append(
            "est: the state estimate a step flew on (sensor read, estimator update); +est: that "
            "estimate plus the step; obs: the controller's observe after the step (observers, "
            "Kalman head, and an emulated learner's training); misses: steps alone over a period"
        )
        if self.motor_tau_s is not None:
            lines.append(
                f"+motors: plant motor lag {1e3 * self.motor_tau_s:g} ms, controllers told it "
                "(MPCs with 17-state motor-state models, the PID compensating the lag)"
            )
        qb = self.qp_backends
        d, c = qb["osqp_direct_ms"], qb["casadi_conic_osqp_ms"]
        lines.append(
            f"QP over {qb['qps']} closed-loop problems: OSQP direct p50 {d['p50']:.3f} / p99 "
            f"{d['p99']:.3f} ms; CasADi conic(osqp) p50 {c['p50']:.3f} / p99 {c['p99']:.3f} ms"
        )
        lb = self.linearization
        lines.append(
            f"linearisation over {lb['horizons']} pinn-offline horizons of {lb['horizon']}, "
            f"x{lb['repeats']} ({lb['structure']} {lb['activation'] or 'user'} network, "
            f"jacobian {lb['jacobian']}; the controller used {lb['controller_backend']}):"
        )
        g = lb["torch_func_ms"]
        line = f"torch.func p50 {g['p50']:.3f} / p99 {g['p99']:.3f} ms"
        if "exact_relu_ms" in lb:
            e = lb["exact_relu_ms"]
            line = (f"exact ReLU p50 {e['p50']:.3f} / p99 {e['p99']:.3f} ms; {line}; torch.func "
                    f"/ exact x{lb['ratio_p50']:.1f} p50, x{lb['ratio_p99']:.1f} p99; (A, B, c) "
                    f"agree to {lb['max_relative_difference']:.0e} relative")  # fmt: skip
        lines.append("  " + line)
        return lines


def run_bench(
    controllers: Sequence[str] = BENCH_CONTROLLERS,
    scenario: str | Path | Scenario = BENCH_SCENARIO,
    duration_s: float | None = BENCH_DURATION_S,
    overrides: Mapping[str, Any] | None = None,
    motor_tau_s: float | None = None,
    realtime: bool | None = None,
    progress: ProgressFn | None = None,
) -> BenchResult:
    """Time the controllers in closed loop, and the QP and linearisation back-ends.

    Args:
        controllers: Registry names.
        scenario: A shipped scenario's name, a file, or a loaded scenario.
        duration_s: Seconds flown per controller (None: the scenario's own).
        overrides: Controller settings by dotted key, applied where a controller has the key.
        motor_tau_s: Also fly every controller with the plant's motors lagging with this time
            constant (s, > 0), the controller told it (:func:`bench_controllers`).
        realtime: Emulate real time (None: the scenario's ``[sim] realtime``).
        progress: Receives a line per flight.

    Raises:
        ConfigError: A bad scenario, duration, controller, setting or motor time constant,
            before the first flight.
    """
    if motor_tau_s is not None and not (math.isfinite(motor_tau_s) and motor_tau_s > 0):
        raise ConfigError(f"motor_tau_s must be a finite number > 0 s, got {motor_tau_s!r}")
    sc, _ = scenario_for(scenario, duration_s=duration_s, realtime=realtime)
    overrides = dict(overrides or {})
    say = progress or (lambda msg: None)
    controllers = list(controllers)
    entries = bench_controllers(controllers, sc, progress=progress, overrides=overrides)
    lagged = None
    if motor_tau_s is not None:
        lagged = bench_controllers(controllers, sc, progress=progress, overrides=overrides,
                                   motor_tau_s=motor_tau_s)  # fmt: skip
    say("QP back-ends: OSQP direct vs CasADi conic (the nominal MPC's settings)")
    qp = bench_qp_backends(sc, overrides=overrides)
    say("linearisation back-ends: exact ReLU vs torch.func (on pinn-offline's horizons)")
    lin = bench_linearization(sc, overrides=overrides)
    name = sc.name if isinstance(scenario, Scenario) else str(scenario)
    return BenchResult(name, duration_s, entries, qp, lin, sc, overrides, lagged, motor_tau_s)
