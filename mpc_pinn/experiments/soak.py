"""A long flight with learning on, read minute by minute: does anything grow or slow down?

``mpc-pinn soak`` flies one controller for many minutes and reports, per simulated minute, the
control step's time (p50, p99, max), the ``observe`` time that holds the learner's updates
(p50, p99, max, and the updates' own wall times), the process's resident memory at the
minute's end, the sizes of the learner's buffers, and the minute's tracking error.

Memory: the run's :class:`~mpc_pinn.experiments.log.Log` is allocated for the whole flight up
front and its pages are touched as steps are written, so the resident set grows by the log's
size per minute (:func:`log_bytes_per_step`, reported beside it); everything else should stay
flat.

:func:`run_soak` returns a :class:`SoakResult`, which writes ``soak.json`` and formats the
per-minute table.
"""

from __future__ import annotations

import dataclasses
import os
import resource
import sys
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from mpc_pinn.control.controller import Controller
from mpc_pinn.errors import Interrupted
from mpc_pinn.experiments.defaults import SOAK_CONTROLLER
from mpc_pinn.experiments.fly import fly, settings_for
from mpc_pinn.experiments.log import OBSERVE_KEY, Log
from mpc_pinn.experiments.metrics import position_error, summarize
from mpc_pinn.world.scenario import Scenario

MinuteFn = Callable[[dict[str, Any]], None]


def rss_mb() -> float:
    """Resident set size of this process now, MB (Linux ``/proc``; else the peak so far)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # bytes on macOS, else kB
        return peak / (2**20 if sys.platform == "darwin" else 2**10)


def log_bytes_per_step(log: Log) -> int:
    """Bytes the log holds per control step (all its per-step arrays)."""
    arrays = [v for v in vars(log).values() if isinstance(v, np.ndarray)]
    arrays += list(log.info.values())
    return int(sum(a.nbytes for a in arrays) / max(log.n_steps, 1))


def soak(
    scenario: Scenario,
    controller: str = SOAK_CONTROLLER,
    overrides: Mapping[str, Any] | None = None,
    on_minute: MinuteFn | None = None,
    period_s: float = 60.0,
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Fly ``controller`` over ``scenario`` and read each simulated minute.

    Args:
        scenario: What to fly (its ``duration_s`` sets the length).
        controller: Registry name.
        overrides: Controller settings by dotted key.
        on_minute: Called with each minute's row as the minute ends (RSS and buffers are read
            then; times and tracking are filled in from the log after the flight).
        period_s: Length of a "minute", s (shorter ones for tests).

    Returns:
        The per-minute rows, and the run's summary.

    Raises:
        Interrupted: Ctrl-C or SIGTERM; its ``partial`` is the (rows, summary) of the minutes
            flown, the summary marked ``interrupted``.
    """
    settings = settings_for(controller, scenario, overrides, "--set")
    built: list[Controller] = []

    per_min = round(period_s * scenario.sim.control_hz)
    rows: list[dict[str, Any]] = []

    def progress(k: int, n: int, t: float) -> None:
        if k % per_min and k != n:
            return
        learned = getattr(built[0], "learned", None)
        learner = None if learned is None else learned.learner
        row: dict[str, Any] = {"minute": len(rows) + 1, "t_s": t, "rss_mb": rss_mb()}
        row |= learner.buffers() if learner is not None else {}
        if learner is not None and hasattr(learner, "core"):
            stats = learner.core.stats
            new = stats["updates"] - sum(r.get("updates", 0) for r in rows)
            row["updates"] = new
            row["_update_s"] = list(stats["update_s"])[len(stats["update_s"]) - new :]
        rows.append(row)
        if on_minute is not None:
            on_minute(row)

    interrupted: Interrupted | None = None
    try:
        log = fly(scenario, controller, settings=settings, progress=progress, on_build=built.append)
    except Interrupted as err:  # the minutes flown are read as a finished run's
        interrupted, log = err, err.partial
    summary = summarize(log)
    err = position_error(log)
    step_ms = 1e3 * log.step_time_s
    observe_ms = log.info[OBSERVE_KEY]
    for i, row in enumerate(rows):
        lo, hi = i * per_min, min((i + 1) * per_min, log.n_steps)
        row["step_ms_p50"], row["step_ms_p99"], row["step_ms_max"] = _pcts(step_ms[lo:hi])
        row["observe_ms_p50"], row["observe_ms_p99"], row["observe_ms_max"] = _pcts(
            observe_ms[lo:hi]
        )
        update_ms = 1e3 * np.asarray(row.pop("_update_s", []))
        row["update_ms_p50"], row["update_ms_p99"], row["update_ms_max"] = _pcts(update_ms)
        row["pos_rmse_m"] = float(np.sqrt(np.mean(err[lo + 1 : hi + 1] ** 2)))
    summary["log_bytes_per_step"] = log_bytes_per_step(log)
    if interrupted is not None:
        raise Interrupted(interrupted.signal_name, (rows, summary)) from interrupted
    return rows, summary


def _pcts(values: np.ndarray) -> tuple[float, float, float]:
    if not values.size:
        return (float("nan"),) * 3
    return (
        float(np.percentile(values, 50)),
        float(np.percentile(values, 99)),
        float(values.max()),
    )


def minute_line(row: Mapping[str, Any]) -> str:
    """A minute's progress line as it ends: the memory, and the learner's buffers and updates."""
    shown = {k: v for k, v in row.items() if k not in ("minute", "t_s", "rss_mb")}
    extra = "".join(f"  {k} {v}" for k, v in shown.items() if not k.startswith("_"))
    return f"minute {row['minute']}: RSS {row['rss_mb']:.0f} MB{extra}"


@dataclasses.dataclass(frozen=True)
class SoakResult:
    """A soak flight read minute by minute.

    Attributes:
        rows: One row per simulated minute (:func:`soak`).
        summary: The run's summary, with ``log_bytes_per_step``.
        controller: The registry name flown.
        scenario: The scenario as flown.
        overrides: The controller settings changed, by dotted key.
        interrupted: The signal that stopped the flight early, or None.
    """

    rows: tuple[dict[str, Any], ...]
    summary: Mapping[str, Any]
    controller: str
    scenario: Scenario
    overrides: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    interrupted: str | None = None

    def lines(self) -> list[str]:
        """The per-minute table (times in ms) and the outcome: log growth, buffers, fallbacks."""
        head = ("min", "step p50", "p99", "max", "obs p50", "p99", "max", "upd p50", "max",
                "updates", "RSS MB", "replay", "rmse cm")  # fmt: skip
        lines = ["".join(f"{h:>9}" for h in head) + "   (times in ms)"]
        for r in self.rows:
            cells = (r["step_ms_p50"], r["step_ms_p99"], r["step_ms_max"], r["observe_ms_p50"],
                     r["observe_ms_p99"], r["observe_ms_max"], r["update_ms_p50"],
                     r["update_ms_max"])  # fmt: skip
            lines.append(f"{r['minute']:>9d}" + "".join(f"{c:>9.2f}" for c in cells)
                         + f"{r.get('updates', 0):>9d}{r['rss_mb']:>9.0f}"
                         + f"{r.get('replay', 0):>9d}{100 * r['pos_rmse_m']:>9.2f}")  # fmt: skip
        s = self.summary
        mb_min = s["log_bytes_per_step"] * 60 * self.scenario.sim.control_hz / 2**20
        capacity = self.rows[-1].get("replay_capacity", "-") if self.rows else "-"
        lines.append(
            f"outcome {s['outcome']}; the log's own arrays add {mb_min:.1f} MB a minute as "
            f"they are written; learner replay capacity {capacity}; "
            f"guard fallbacks {s.get('model_fallbacks', '-')}, QP fallbacks {s['fallbacks']}"
        )
        return lines

    def write(self, out: str | Path | None = None) -> Path:
        """Write ``soak.json`` (provenance, controller, minutes, summary) into ``out``; its path.

        Args:
            out: The folder (made if needed); None: a fresh ``runs/soak-TIMESTAMP``.
        """
        from mpc_pinn.experiments.output import output_dir, write_json
        from mpc_pinn.experiments.provenance import provenance

        record = provenance(scenario=self.scenario, overrides=dict(self.overrides))
        path = output_dir(out, "soak") / "soak.json"
        payload = {"provenance": record, "controller": self.controller,
                   "minutes": list(self.rows), "summary": dict(self.summary)}  # fmt: skip
        return write_json(path, payload)


def run_soak(
    scenario: Scenario,
    controller: str = SOAK_CONTROLLER,
    overrides: Mapping[str, Any] | None = None,
    progress: Callable[[str], None] | None = None,
) -> SoakResult:
    """Fly ``controller`` over ``scenario`` (:func:`soak`); the minutes as a result.

    Args:
        scenario: What to fly (its ``duration_s`` sets the length).
        controller: Registry name.
        overrides: Controller settings by dotted key.
        progress: Receives a line before the flight and one per minute (:func:`minute_line`).

    Raises:
        Interrupted: Ctrl-C or SIGTERM; its ``partial`` is the :class:`SoakResult` of the
            minutes flown, ``interrupted`` naming the signal.
    """
    say = progress or (lambda msg: None)
    overrides = dict(overrides or {})
    minutes = scenario.duration_s / 60.0
    say(f"{controller} on {scenario.name}, {minutes:g} min, seed {scenario.seed}")
    try:
        rows, summary = soak(scenario, controller, overrides, lambda row: say(minute_line(row)))
    except Interrupted as err:  # the minutes flown are a result too
        rows, summary = err.partial
        partial = SoakResult(tuple(rows), summary, controller, scenario, overrides,
                             err.signal_name)  # fmt: skip
        raise Interrupted(err.signal_name, partial) from err
    return SoakResult(tuple(rows), summary, controller, scenario, overrides)
