"""Step-time benchmarks: controllers in closed loop, QP back-ends, linearisation back-ends.

Per controller over a closed-loop flight; the QP back-end choice on the nominal MPC's QPs; the
learned model's Jacobian back-ends on the horizons ``pinn-offline`` linearised along.

Times are wall-clock on whatever else the machine is doing: quote medians and p99s, and rerun
when a number looks off.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import casadi as ca
import numpy as np

from mpc_pinn.control.mpc import MPCSettings
from mpc_pinn.control.prediction import MotorStateModel
from mpc_pinn.control.qp import LTVQP
from mpc_pinn.errors import ConfigError
from mpc_pinn.experiments.fly import fly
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


def bench_controllers(
    controllers: Sequence[str] = ("pid", "nominal", "dob", "oracle", "pinn-offline", "pinn-online"),
    scenario: Scenario | None = None,
    progress: ProgressFn | None = None,
    overrides: Mapping[str, Any] | None = None,
    motor_tau_s: float = 0.0,
) -> dict[str, Any]:
    """Closed-loop step times per controller on ``scenario`` (default: 12 s of lemniscate_wind).

    ``overrides`` are controller settings by dotted key (``--set``), applied where a controller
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
    sc = scenario or load_scenario("lemniscate_wind").with_overrides(duration_s=12.0)
    overrides = dict(overrides or {})
    check_overrides(overrides, controllers, "--set")
    settings = {name: resolve_settings(name, sc, overrides) for name in controllers}
    params = None
    if motor_tau_s:
        if not motor_tau_s > 0:
            raise ConfigError(f"bench motor time constant must be >= 0 s, got {motor_tau_s!r}")
        sc = dataclasses.replace(sc, sim=dataclasses.replace(sc.sim, motor_tau_s=motor_tau_s))
        params = dataclasses.replace(sc.nominal_params(), motor_tau_s=motor_tau_s)
    out: dict[str, Any] = {}
    for name in controllers:
        if progress:
            told = f", motor states at {1e3 * motor_tau_s:g} ms" if motor_tau_s else ""
            progress(f"flying {sc.name} with {name} ({sc.n_steps} steps{told})")
        log = fly(sc, name, settings=settings[name], params=params)
        s = log.summary()
        entry: dict[str, Any] = {
            "steps": log.n_steps,
            "motor_tau_s": motor_tau_s,
            "crashed": log.crashed,
            "step_ms": _stats(1e3 * log.step_time_s),
            "pos_rmse_m": s["pos_rmse_m"],
            "realtime_factor": s["realtime_factor"],
            "deadline_misses": s["deadline_misses"],
            "fallbacks": s["fallbacks"],
            "controller_config": settings[name],
        }
        for key in ("learner_updates", "learner_accepted", "learner_applied"):
            if key in s:
                entry[key] = s[key]
        for key in ("lin_ms", "qp_ms", ESTIMATE_KEY, OBSERVE_KEY):
            if key in log.info:
                entry[key] = _stats(log.info[key])
        entry["control_ms"] = _stats(control_period_ms(log))
        if "qp_iter" in log.info:
            entry["qp_iter_p50"] = float(np.median(log.info["qp_iter"]))
        out[name] = entry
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
    sc = scenario or load_scenario("lemniscate_wind").with_overrides(duration_s=12.0)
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
    sc = scenario or load_scenario("lemniscate_wind").with_overrides(duration_s=12.0)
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
