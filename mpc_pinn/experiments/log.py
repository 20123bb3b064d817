"""The Log: a plain, saved record of one closed-loop run. Metrics and plots read only this."""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mpc_pinn.errors import MpcPinnError
from mpc_pinn.experiments.provenance import jsonable
from mpc_pinn.files import atomic_path

LOG_VERSION = 3
_ARRAYS = (
    "t", "x", "x_est", "y", "x_ref", "u", "u_ff", "external_force", "wind_velocity",
    "applied_thrust",
    "step_time_s", "clipped",
)  # fmt: skip


#: ``Log.info`` keys of the runner's own per-step numbers, wall times in ms: the state estimate
#: step k flew on (sensor read and estimator update), and the controller's ``observe`` after
#: step k (its observers' and Kalman head's updates, an emulated or sync learner's training).
ESTIMATE_KEY = "estimate_ms"
OBSERVE_KEY = "observe_ms"


@dataclass
class Log:
    """Record of a run of ``n`` control steps (``n + 1`` states).

    Attributes:
        scenario: Scenario name.
        controller: Controller name.
        seed: Seed of the run.
        dt: Control period, s.
        metric_start_s: Metrics ignore samples before this time, s.
        t: Times of the states, s, (n + 1,).
        x: True states of the plant, (n + 1, 13); metrics use these.
        x_est: The estimator's states, what the controller was given, (n + 1, 13).
        y: The newest measurement available at each control step in the state layout (the
            gyro in the rate slots), NaN where nothing was measured, (n + 1, 13).
        x_ref: Reference states at the same times, (n + 1, 13).
        u: Commanded thrusts, N, (n, 4).
        u_ff: Feed-forward (flatness) thrusts of the reference, N, (n, 4).
        external_force: True mean disturbance force per step, world, N, (n, 3).
        wind_velocity: Wind velocity at the end of each step, world, m/s, (n, 3).
        applied_thrust: Mean thrust the motors produced per step, N, (n, 4).
        step_time_s: Wall time of each ``controller.step`` call, s, (n,).
        clipped: Motors clipped by the simulator per step, (n,).
        info: Per-step numbers the controller reported, name -> (n,), and the runner's
            :data:`ESTIMATE_KEY` and :data:`OBSERVE_KEY`.
        crashed: Whether the run ended in a crash.
        crash_reason: Why it crashed.
        wall_time_s: Wall time of the whole closed loop, s.
        controller_summary: The controller's own run totals.
        provenance: Where the run came from (:mod:`mpc_pinn.experiments.provenance`), with
            the resolved scenario and the controller's resolved settings.
        faults_end_s: When the scenario's last fault was over, s (None: it had none), for
            the summary's ``outcome``.
        faults_start_s: When its first fault started, s (None: it had none), for the
            summary's error after it.
        interrupted: The run was stopped by Ctrl-C or SIGTERM before its end.
    """

    scenario: str
    controller: str
    seed: int
    dt: float
    metric_start_s: float
    t: np.ndarray
    x: np.ndarray
    x_est: np.ndarray
    y: np.ndarray
    x_ref: np.ndarray
    u: np.ndarray
    u_ff: np.ndarray
    external_force: np.ndarray
    wind_velocity: np.ndarray
    applied_thrust: np.ndarray
    step_time_s: np.ndarray
    clipped: np.ndarray
    info: dict[str, np.ndarray] = field(default_factory=dict)
    crashed: bool = False
    crash_reason: str = ""
    wall_time_s: float = 0.0
    controller_summary: dict[str, Any] = field(default_factory=dict)
    provenance: dict[str, Any] = field(default_factory=dict)
    faults_end_s: float | None = None
    faults_start_s: float | None = None
    interrupted: bool = False

    @property
    def n_steps(self) -> int:
        """Number of control steps flown."""
        return int(self.u.shape[0])

    @property
    def sim_time_s(self) -> float:
        """Simulated time flown, s."""
        return self.n_steps * self.dt

    def summary(self) -> dict[str, Any]:
        """The run's numbers: tracking, timing, fallbacks, the controller's counts.

        :func:`~mpc_pinn.experiments.metrics.summarize` of this log (what ``summary.json``
        holds).
        """
        from mpc_pinn.experiments.metrics import summarize

        return summarize(self)

    def save(self, path: str | Path) -> Path:
        """Write the log as a compressed ``.npz`` (arrays + JSON metadata); returns the path.

        Atomically (:func:`~mpc_pinn.files.atomic_path`): an interrupted save leaves no file.
        """
        path = Path(path)
        meta = {
            "version": LOG_VERSION,
            "scenario": self.scenario,
            "controller": self.controller,
            "seed": self.seed,
            "dt": self.dt,
            "metric_start_s": self.metric_start_s,
            "crashed": self.crashed,
            "crash_reason": self.crash_reason,
            "wall_time_s": self.wall_time_s,
            "controller_summary": self.controller_summary,
            "provenance": self.provenance,
            "faults_end_s": self.faults_end_s,
            "faults_start_s": self.faults_start_s,
            "interrupted": self.interrupted,
            "info_keys": sorted(self.info),
        }
        arrays = {name: getattr(self, name) for name in _ARRAYS}
        arrays.update({f"info__{k}": v for k, v in self.info.items()})
        with atomic_path(path) as tmp:
            np.savez_compressed(tmp, meta=np.array(json.dumps(jsonable(meta))), **arrays)
        return path

    @classmethod
    def load(cls, path: str | Path) -> Log:
        """Read a log written by :meth:`save`."""
        try:
            with np.load(path, allow_pickle=False) as data:
                meta = json.loads(str(data["meta"]))
                if meta.get("version") != LOG_VERSION:
                    raise MpcPinnError(
                        f"{path}: log version {meta.get('version')!r}, expected {LOG_VERSION}"
                    )
                arrays = {name: data[name] for name in _ARRAYS}
                info = {k: data[f"info__{k}"] for k in meta["info_keys"]}
        except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile) as err:
            # A truncated file is a bad zip; a foreign .npz lacks our keys.
            raise MpcPinnError(
                f"{path}: not a readable mpc_pinn log ({type(err).__name__}: {err})"
            ) from err
        del meta["version"], meta["info_keys"]
        return cls(**meta, **arrays, info=info)


_STATES = frozenset({"t", "x", "x_est", "y", "x_ref"})


class LogBuilder:
    """Preallocated arrays filled step by step; :meth:`finish` truncates at a crash."""

    def __init__(self, n_steps: int, info_keys: tuple[str, ...] = ()) -> None:
        n = n_steps
        self.k = 0
        self.t = np.zeros(n + 1)
        self.x = np.zeros((n + 1, 13))
        self.x_est = np.zeros((n + 1, 13))
        self.y = np.full((n + 1, 13), np.nan)
        self.x_ref = np.zeros((n + 1, 13))
        self.u = np.zeros((n, 4))
        self.u_ff = np.zeros((n, 4))
        self.external_force = np.zeros((n, 3))
        self.wind_velocity = np.zeros((n, 3))
        self.applied_thrust = np.zeros((n, 4))
        self.step_time_s = np.zeros(n)
        self.clipped = np.zeros(n, dtype=np.int64)
        self.info: dict[str, np.ndarray] = {key: np.zeros(n) for key in info_keys}

    def finish(self, **meta: Any) -> Log:
        """The :class:`Log` of the ``k`` steps recorded so far."""
        k = self.k
        arrays = {
            name: getattr(self, name)[: k + 1 if name in _STATES else k].copy() for name in _ARRAYS
        }
        info = {key: v[:k].copy() for key, v in self.info.items()}
        return Log(**meta, **arrays, info=info)
