"""Run metrics, computed from a :class:`~mpc_pinn.experiments.log.Log` only."""

from __future__ import annotations

from typing import Any

import numpy as np

from mpc_pinn.experiments.log import ESTIMATE_KEY, OBSERVE_KEY, Log

#: A run with faults ``recovered`` when, over the flight's last second after the last fault,
#: its position error stayed under this, m.
RECOVERED_M = 0.1
#: After a fault, the error under which the run counts as back on the track, m.
SETTLED_M = 0.05


def position_error(log: Log) -> np.ndarray:
    """Euclidean position error |p − p_ref| at every logged state, m, (n + 1,)."""
    return np.linalg.norm(log.x[:, 0:3] - log.x_ref[:, 0:3], axis=1)


def summarize(log: Log) -> dict[str, Any]:
    """The numbers of a run: tracking (after ``metric_start_s``), timing, events.

    Tracking error is measured against the reference at the same time (not the nearest point
    of the path), over the states at t >= ``metric_start_s``.
    """
    err = position_error(log)
    window = log.t >= log.metric_start_s - 1e-9
    tracked = err[window]
    step_ms = log.step_time_s * 1e3
    wall = log.wall_time_s
    out: dict[str, Any] = {
        "scenario": log.scenario,
        "controller": log.controller,
        "seed": log.seed,
        "pos_rmse_m": float(np.sqrt(np.mean(tracked**2))) if tracked.size else float("nan"),
        "pos_max_m": float(tracked.max()) if tracked.size else float("nan"),
        "est_pos_rmse_m": _rms(np.linalg.norm(log.x_est[window, 0:3] - log.x[window, 0:3], axis=1)),
        "est_vel_rmse_mps": _rms(
            np.linalg.norm(log.x_est[window, 7:10] - log.x[window, 7:10], axis=1)
        ),
        "metric_start_s": log.metric_start_s,
        "crashed": log.crashed,
        "crash_reason": log.crash_reason,
        "interrupted": log.interrupted,
        "sim_time_s": log.sim_time_s,
        "wall_time_s": wall,
        "realtime_factor": log.sim_time_s / wall if wall > 0 else float("nan"),
        "steps": log.n_steps,
        "step_ms_p50": _pct(step_ms, 50),
        "step_ms_p99": _pct(step_ms, 99),
        "step_ms_max": float(step_ms.max()) if step_ms.size else float("nan"),
        "deadline_misses": int(np.count_nonzero(log.step_time_s > log.dt)),
        "motor_clips": int(log.clipped.sum()),
    }
    for key in ("lin_ms", "qp_ms", ESTIMATE_KEY, OBSERVE_KEY):
        if key in log.info:
            out[f"{key}_p50"] = _pct(log.info[key], 50)
            out[f"{key}_p99"] = _pct(log.info[key], 99)
    if ESTIMATE_KEY in log.info:  # a control period's estimate and step (observe apart)
        control_ms = control_period_ms(log)
        out["control_ms_p50"] = _pct(control_ms, 50)
        out["control_ms_p99"] = _pct(control_ms, 99)
    if "qp_iter" in log.info:
        out["qp_iter_p50"] = _pct(log.info["qp_iter"], 50)
        out["qp_iter_max"] = float(log.info["qp_iter"].max()) if log.n_steps else float("nan")
    out["outcome"] = outcome(log, err)
    out.update(after_fault(log, err))
    out.setdefault("fallbacks", 0)
    out.update(log.controller_summary)
    return out


def outcome(log: Log, err: np.ndarray | None = None) -> str:
    """How the run ended: ``"crashed"``, ``"interrupted"``, or with faults ``"recovered"`` /
    ``"lost track"``, or ``"flew"`` (no faults).

    Recovered: over the flight's last second, or what there is of it after the last fault ended
    (at least the final state), the position error stayed under :data:`RECOVERED_M`.
    """  # noqa: D205
    if log.crashed:
        return "crashed"
    if log.interrupted:
        return "interrupted"
    if log.faults_end_s is None:
        return "flew"
    err = position_error(log) if err is None else err
    after = log.t >= max(log.faults_end_s, log.t[-1] - 1.0) - 1e-9
    after[-1] = True
    return "recovered" if float(err[after].max()) < RECOVERED_M else "lost track"


def after_fault(log: Log, err: np.ndarray) -> dict[str, float]:
    """With faults, the tracking from the first one's start on; else nothing.

    ``fault_rmse_m``: the position RMSE from the first fault's start to the end, m.
    ``fault_settle_s``: how long after that start the error last exceeded :data:`SETTLED_M`
    (0 if it never did), s; NaN if it ends above it or the run crashed.
    """
    start = log.faults_start_s
    if start is None:
        return {}
    after = log.t >= start - 1e-9
    if not after.any():
        return {"fault_rmse_m": float("nan"), "fault_settle_s": float("nan")}
    e, t = err[after], log.t[after]
    out = {"fault_rmse_m": float(np.sqrt(np.mean(e**2)))}
    above = np.flatnonzero(e > SETTLED_M)
    if log.crashed or (above.size and above[-1] == e.size - 1):
        out["fault_settle_s"] = float("nan")
    else:
        out["fault_settle_s"] = float(t[above[-1] + 1] - start) if above.size else 0.0
    return out


def control_period_ms(log: Log) -> np.ndarray:
    """Per step (ms): the state estimate the step flew on plus the controller's step.

    The controller's ``observe`` after the step is apart (``info[OBSERVE_KEY]``): with an
    emulated learner it holds the training a parallel learner would do beside the loop.
    """
    return log.step_time_s * 1e3 + log.info[ESTIMATE_KEY]


def _rms(values: np.ndarray) -> float:
    return float(np.sqrt(np.mean(values**2))) if values.size else float("nan")


def _pct(values: np.ndarray, q: float) -> float:
    return float(np.percentile(values, q)) if values.size else float("nan")
