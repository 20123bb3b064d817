"""Monte-Carlo sweeps: scenarios × controllers × seeds × setting values, on Dask.

One task is one closed-loop run (:func:`run_task`), returning its summary as one flat row (and
writing its log when asked). :func:`sweep` runs the tasks on the job engine
(:func:`~mpc_pinn.experiments.engine.run_all`): on Dask distributed, a ``LocalCluster`` of
single-threaded worker processes on this machine by default, or the cluster at a scheduler
address, with a few tasks per worker in flight at once.

Results reach the disk as they finish: each finished row is at once a Parquet part file under
``DIR/results/``, and a sweep that completes merges its parts into one (read the whole table
with :meth:`ResultTable.read`). A
sweep that is interrupted keeps every finished row, and ``resume=True`` runs only the tasks
whose ``task_id`` is not in the table yet. A task that raises is a row with ``status =
"error"`` and the error; it never stops the sweep. The folder also holds the resolved grid
(``grid.json``) and the sweep's provenance (``provenance.json``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import logging
import os
import time
import traceback
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from mpc_pinn.errors import ConfigError, Interrupted
from mpc_pinn.experiments.defaults import ALL_CONTROLLERS, COMPARE_SCENARIOS, SWEEP_SEEDS
from mpc_pinn.experiments.engine import Outcome, run_all
from mpc_pinn.experiments.output import write_json
from mpc_pinn.experiments.provenance import jsonable, provenance
from mpc_pinn.experiments.registry import CONTROLLERS, SHIPPED, check_overrides, entry
from mpc_pinn.tables import has_key

if TYPE_CHECKING:  # pandas loads with the first table, not with the module
    import pandas as pd

log = logging.getLogger(__name__)

#: Called after each finished task with (tasks done, tasks in all, the task's row).
SweepProgress = Callable[[int, int, dict[str, Any]], None]


def spelled(value: Any) -> str:
    """A setting's value as ``--set`` takes it (booleans as true / false)."""
    return str(value).lower() if isinstance(value, bool) else str(value)


@dataclasses.dataclass(frozen=True)
class Task:
    """One closed-loop run of a sweep.

    Attributes:
        scenario: Scenario name or file.
        controller: Registry name.
        seed: The run's seed (wind, noise, motor spread).
        overrides: Controller settings by dotted key: the fixed ones and this task's values
            of the swept ones, as sorted (key, value) pairs.
        swept: The swept keys among ``overrides`` (they name the variant).
        duration_s: Flight duration, s; None: the scenario's.
        log_dir: Folder to save the run's log into, or None.
        label: The variant's name where a study names it (default: from ``swept``).
        replicate: Tells apart tasks that are otherwise the same (a study flying one variant
            twice, to see that it flies the same).
        scenario_sha: A hash of the scenario file's text (:func:`scenario_digest`), so that a
            sweep resumed after the file changed is refused rather than mixed.
        realtime: Emulate real time (``[sim] realtime``): wall-clock QP caps and learner
            latency, so the run depends on the host's load.
    """

    scenario: str
    controller: str
    seed: int
    overrides: tuple[tuple[str, Any], ...] = ()
    swept: tuple[str, ...] = ()
    duration_s: float | None = None
    log_dir: str | None = None
    label: str = ""
    replicate: int = 0
    scenario_sha: str = ""
    realtime: bool = False

    @property
    def variant(self) -> str:
        """The label, or the controller and its swept settings (``"dob observer.gain=0.5"``)."""
        if self.label:
            return self.label
        values = dict(self.overrides)
        return " ".join([self.controller, *(f"{k}={spelled(values[k])}" for k in self.swept)])

    @property
    def settings_json(self) -> str:
        """The swept settings as JSON (a table column)."""
        values = dict(self.overrides)
        return json.dumps(jsonable({k: values[k] for k in self.swept}), sort_keys=True)

    @property
    def overrides_json(self) -> str:
        """Every setting the task changes, fixed and swept, as JSON (a table column)."""
        return json.dumps(jsonable(dict(self.overrides)), sort_keys=True)

    @property
    def scenario_name(self) -> str:
        """The scenario's name in the table: its file's stem."""
        return Path(self.scenario).name.removesuffix(".toml")

    @property
    def task_id(self) -> str:
        """A hash of everything that decides the run (not where its log goes)."""
        key = json.dumps(
            [self.scenario, self.controller, self.seed, jsonable(self.overrides),
             self.duration_s, self.label, self.replicate, self.scenario_sha,
             *(["realtime"] if self.realtime else [])],
            sort_keys=True,
        )  # fmt: skip
        return hashlib.sha256(key.encode()).hexdigest()[:16]


def scenario_digest(name_or_path: str) -> tuple[str, str]:
    """(how a task names the scenario, a hash of its file's text).

    A shipped scenario keeps its bare name (every worker finds it in its own install); a file
    is named by its absolute path, so that a sweep resumed from another folder is the same grid.

    Raises:
        ConfigError: No such file or shipped scenario.
    """
    from mpc_pinn.world.scenario import resolve_scenario_path

    found = resolve_scenario_path(name_or_path)
    given = Path(name_or_path)
    name = str(given.resolve()) if given.is_file() else str(name_or_path)
    return name, hashlib.sha256(found.read_text().encode()).hexdigest()[:16]


def expand_grid(
    scenarios: Sequence[str],
    controllers: Sequence[str],
    seeds: Sequence[int],
    sweep_values: Mapping[str, Sequence[Any]] | None = None,
    fixed: Mapping[str, Any] | None = None,
    duration_s: float | None = None,
    log_dir: str | Path | None = None,
) -> list[Task]:
    """Every task of the grid, in order scenario, seed, controller, setting values.

    A swept or fixed key applies to each controller that has it (as ``--set`` does): a
    controller without a swept key flies once per seed, not once per value.

    Raises:
        ConfigError: An unknown controller, a key no controller has, an empty value list, a
            negative seed or a seed named twice, a missing scenario, two scenario files of one
            name (the table tells scenarios apart by name), or a duration a scenario cannot
            be flown for.
    """
    sweep_values = {k: list(v) for k, v in (sweep_values or {}).items()}
    fixed = dict(fixed or {})
    for name in controllers:
        entry(name)  # refuses an unknown controller, naming the valid ones
    check_overrides({**fixed, **{k: v[0] for k, v in sweep_values.items() if v}}, controllers,
                    "--set")  # fmt: skip
    for key, values in sweep_values.items():
        if not values:
            raise ConfigError(f"swept {key}: no values to sweep")
    if not seeds or min(seeds) < 0 or len(set(seeds)) < len(seeds):
        raise ConfigError(f"seeds must be distinct integers >= 0, got {list(seeds)}")
    from mpc_pinn.experiments.registry import resolve_settings

    digests = {str(sc): scenario_digest(str(sc)) for sc in scenarios}
    stems: dict[str, str] = {}
    for given, (name, _) in digests.items():
        stem = Path(name).name.removesuffix(".toml")
        if stems.setdefault(stem, name) != name:
            raise ConfigError(
                f"scenarios {stems[stem]!r} and {given!r} share the name {stem!r}: the table "
                "could not tell their runs apart (rename one)"
            )
    if duration_s is not None:  # a bad --duration is refused now, not by every run
        from mpc_pinn.experiments.fly import scenario_for

        for sc in scenarios:
            scenario_for(sc, duration_s=duration_s)
    tasks = []
    checked: set[tuple[str, str]] = set()
    for scenario, seed, controller in itertools.product(scenarios, seeds, controllers):
        cls = CONTROLLERS[controller].settings_class()
        own_fixed = {k: v for k, v in fixed.items() if has_key(cls, k)}
        own_swept = sorted(k for k in sweep_values if has_key(cls, k))
        for values in itertools.product(*(sweep_values[k] for k in own_swept)):
            overrides = {**own_fixed, **dict(zip(own_swept, values, strict=True))}
            key = (controller, json.dumps(jsonable(overrides), sort_keys=True))
            if key not in checked:  # a bad value is refused now, not in every run
                resolve_settings(controller, None, overrides, "--set")
                checked.add(key)
            tasks.append(
                Task(
                    digests[str(scenario)][0], controller, int(seed),
                    tuple(sorted(overrides.items())), tuple(own_swept), duration_s,
                    None if log_dir is None else str(log_dir),
                    scenario_sha=digests[str(scenario)][1],
                )
            )  # fmt: skip
    ids = [t.task_id for t in tasks]
    if len(set(ids)) < len(ids):
        twice = next(t for t in tasks if ids.count(t.task_id) > 1)
        raise ConfigError(
            f"the grid names one run twice ({twice.variant} on {twice.scenario}, seed "
            f"{twice.seed}): a value is repeated in the swept settings or the seeds"
        )
    return tasks


def run_task(task: Task) -> dict[str, Any]:
    """Fly one task; its summary as a flat row. Never raises: a failure is a row with its error.

    Imports inside, so that a Dask worker loads the simulator and the controllers it needs only
    when it first runs a task (and keeps them for the next).
    """
    from mpc_pinn.experiments.fly import fly, scenario_for, settings_for

    row = _base_row(task)
    tic = time.perf_counter()
    try:
        if _in_dask_worker():  # a --scheduler worker may not have the local cluster's env
            import torch

            torch.set_num_threads(1)
        sc, _ = scenario_for(
            task.scenario, seed=task.seed, duration_s=task.duration_s, realtime=task.realtime
        )
        settings = settings_for(task.controller, sc, dict(task.overrides), "sweep")
        result = fly(sc, task.controller, settings=settings)
        summary = result.summary()
        record = result.provenance
        row["git_commit"], row["git_dirty"] = record["git_commit"], record["git_dirty"]
        # What decides the numbers: code, libraries, scenario, settings (not when, where or
        # by which command line the run was made).
        decisive = {k: v for k, v in record.items() if k not in ("created", "command", "host")}
        row["provenance_hash"] = hashlib.sha256(
            json.dumps(decisive, sort_keys=True, default=str).encode()
        ).hexdigest()[:16]
        if task.log_dir is not None:
            folder = Path(task.log_dir)
            folder.mkdir(parents=True, exist_ok=True)
            result.save(folder / f"{task.task_id}.npz")
        row.update(_flat(summary))
    except Exception as err:  # the sweep records it and goes on
        row["status"] = "error"
        row["error"] = f"{type(err).__name__}: {err}"
        row["traceback"] = traceback.format_exc(limit=8)
    row["task_wall_s"] = time.perf_counter() - tic
    return row


def wall_clock_columns(columns: Iterable[str]) -> list[str]:
    """The columns of a results table that time the run on the wall clock.

    Two runs of one task differ in these alone when the run is deterministic (QP time limit
    off, fixed learner latency): compare tables without them.
    """
    exact = {"wall_time_s", "realtime_factor", "task_wall_s", "deadline_misses"}
    return [
        c for c in columns
        if c in exact or c.endswith(("_ms_p50", "_ms_p99", "_ms_max"))
        or c.startswith("learner_update_s")
    ]  # fmt: skip


def _base_row(task: Task) -> dict[str, Any]:
    """The columns every row has, whatever became of the run."""
    return {
        "task_id": task.task_id,
        "scenario": task.scenario_name,
        "controller": task.controller,
        "variant": task.variant,
        "seed": task.seed,
        "settings": task.settings_json,
        "overrides": task.overrides_json,
        "status": "ok",
        "error": "",
    }


def _in_dask_worker() -> bool:
    try:
        from distributed import get_worker

        get_worker()
    except (ImportError, ValueError):
        return False
    return True


def _flat(summary: Mapping[str, Any]) -> dict[str, Any]:
    """The scalar entries of a run summary (nested tables and lists become JSON text)."""
    out: dict[str, Any] = {}
    for key, value in summary.items():
        if key in ("scenario", "controller", "seed"):
            continue
        if isinstance(value, bool | int | float | str) or value is None:
            out[key] = value
        else:
            out[key] = json.dumps(jsonable(value), sort_keys=True)
    return out


class ResultTable:
    """The sweep's rows on disk: Parquet part files under ``DIR/results``, appended to.

    Args:
        folder: The sweep folder.
    """

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder) / "results"

    def parts(self) -> list[Path]:
        """The part files written so far, in order."""
        found = self.folder.glob("part-*.parquet")
        return sorted(found, key=lambda p: int(p.stem.removeprefix("part-")))

    def read(self) -> pd.DataFrame:
        """Every task's newest row so far as a pandas DataFrame (empty if none).

        A task rerun with ``retry_errors`` has its failed row in an earlier part and its new
        row in a later one: the later row is the task's result.
        """
        import pandas as pd

        parts = self.parts()
        if not parts:
            return pd.DataFrame()
        table = pd.concat([_read_part(p) for p in parts], ignore_index=True)
        return table.drop_duplicates("task_id", keep="last").reset_index(drop=True)

    def raw(self) -> pd.DataFrame | None:
        """Every row of every part in order, superseded ones included (to audit what ran)."""
        import pandas as pd

        parts = self.parts()
        return pd.concat([_read_part(p) for p in parts], ignore_index=True) if parts else None

    def compact(self) -> Path | None:
        """Merge the part files into one, every row kept in order (superseded ones too).

        The merged part is written first, under the next free index, and the old parts are
        removed after: an interruption in between leaves each row twice, which :meth:`read`
        resolves (the later copy is the same row).
        """
        parts = self.parts()
        if len(parts) < 2:
            return None
        merged = self._write(self.raw())
        for p in parts:
            p.unlink()
        return merged

    def append(self, rows: Sequence[dict[str, Any]]) -> Path | None:
        """Write ``rows`` as the next part file (atomically: a partial file never appears)."""
        if not rows:
            return None
        import pandas as pd

        return self._write(pd.DataFrame(list(rows)))

    def _write(self, frame: pd.DataFrame) -> Path:
        self.folder.mkdir(parents=True, exist_ok=True)
        tmp = self.folder / f".part-{os.getpid()}-{time.monotonic_ns()}.tmp"  # not globbed
        try:
            frame.to_parquet(tmp, index=False)
            with open(tmp, "rb") as f:
                os.fsync(f.fileno())
        except BaseException:  # Ctrl-C included: no half part is left behind
            tmp.unlink(missing_ok=True)
            raise
        parts = self.parts()
        index = 1 + max((int(p.stem.removeprefix("part-")) for p in parts), default=-1)
        while True:  # claim the next free name: never replace a part, even beside a rival
            path = self.folder / f"part-{index:05d}.parquet"
            try:
                os.link(tmp, path)
                break
            except FileExistsError:
                index += 1
        tmp.unlink()
        return path


def _read_part(path: Path) -> pd.DataFrame:
    import pandas as pd

    try:
        part = pd.read_parquet(path)
    except Exception as err:  # a foreign or damaged file: say which, lose nothing else
        raise ConfigError(
            f"{path}: not a readable part of a results table ({type(err).__name__}: {err}); "
            "move it away and a resumed sweep runs its tasks again"
        ) from err
    missing = [c for c in _PART_COLUMNS if c not in part.columns]
    if missing:  # a Parquet file, but not one a sweep wrote
        raise ConfigError(
            f"{path}: not a part of a results table (no column {missing[0]!r}); move it away "
            "and a resumed sweep runs its tasks again"
        )
    return part


#: Columns every row of a results table has, failed runs' too.
_PART_COLUMNS = ("task_id", "status")


def sweep(
    tasks: Sequence[Task],
    out_dir: str | Path,
    scheduler: str | None = None,
    workers: int | None = None,
    resume: bool = False,
    progress: SweepProgress | None = None,
    flush_every: int | None = None,
    grid: Mapping[str, Any] | None = None,
    retry_errors: bool = False,
) -> pd.DataFrame:
    """Run ``tasks``, writing rows as they finish; the whole table as a DataFrame.

    Args:
        tasks: The grid (:func:`expand_grid`).
        out_dir: The sweep folder.
        scheduler: Address of a running Dask scheduler; None: a ``LocalCluster`` here.
        workers: Worker processes of the local cluster (default: one per core); 0 runs the
            tasks one after another in this process, without Dask (for tests and debugging).
        resume: Run only the tasks without a row; without it a folder that already has rows
            is refused (so that two grids never mix).
        progress: Called after every finished task.
        flush_every: Rows per part file while the sweep runs (default 1: a sweep killed
            without warning, by SIGKILL or out of memory, loses only the runs in flight).
        grid: The grid's description for ``grid.json`` (scenarios, controllers, seeds, …).
        retry_errors: With ``resume``, also rerun the tasks whose row is an error (their new
            row supersedes the old one; see :meth:`ResultTable.read`).

    Raises:
        ConfigError: The folder has rows and ``resume`` is off; ``workers`` < 0.
        Interrupted: Ctrl-C or SIGTERM; the finished rows are written (``resume`` finishes
            the rest) and are its ``partial`` table.
    """
    out = Path(out_dir)
    table = ResultTable(out)
    if retry_errors and not resume:
        raise ConfigError("retry_errors reruns the failed runs of a sweep: it needs resume")
    rows = table.read()  # once: what is finished, and what finished ok
    done = set(rows["task_id"]) if len(rows) else set()
    if done and not resume:
        raise ConfigError(
            f"out_dir {str(out)!r} already holds {len(done)} finished run(s): resume that "
            "sweep to finish it, or choose a fresh folder"
        )
    if workers is not None and workers < 0:
        raise ConfigError(f"workers must be >= 0, got {workers}")
    if workers is not None and scheduler is not None:
        raise ConfigError("workers sizes a local cluster: it cannot go with a scheduler")
    own = sorted({t.controller for t in tasks} - set(SHIPPED))
    if own and workers != 0:  # a recipe registered here is unknown to a worker process
        raise ConfigError(
            f"controller {own[0]!r} is registered in this process only: the workers of a Dask "
            "cluster do not know it; sweep it with workers=0"
        )
    out.mkdir(parents=True, exist_ok=True)
    if resume and (out / "grid.json").is_file():
        before = {t["task_id"] for t in _read_json(out / "grid.json").get("tasks", [])}
        if before != {t.task_id for t in tasks}:
            raise ConfigError(
                f"resume: the grid differs from the one {out} was started with (scenarios, "
                "controllers, seeds, settings and duration must be the same)"
            )
    skip = set(rows.loc[rows["status"] == "ok", "task_id"]) if retry_errors and done else done
    todo = [t for t in tasks if t.task_id not in skip]
    if not resume or not (out / "grid.json").is_file():  # a resume keeps the first start's
        write_json(out / "grid.json", {"grid": dict(grid or {}), "tasks": [
            {"task_id": t.task_id, **dataclasses.asdict(t)} for t in tasks
        ]})  # fmt: skip
    started = provenance(scheduler=scheduler, workers=workers)
    if resume and (out / "provenance.json").is_file():  # the first start's stays; a resume's too
        first = _read_json(out / "provenance.json")
        if (first.get("git_commit"), first.get("git_dirty")) != (
            started["git_commit"],
            started["git_dirty"],
        ):
            log.warning("resuming %s with other code (git %s, dirty %s) than it began with "
                        "(git %s, dirty %s): each row's git_commit says which made it", out,
                        started["git_commit"], started["git_dirty"], first.get("git_commit"),
                        first.get("git_dirty"))  # fmt: skip
        n = len(list(out.glob("provenance-resume-*.json")))
        write_json(out / f"provenance-resume-{n + 1}.json", started)
    else:
        write_json(out / "provenance.json", started)
    if resume and done:
        log.info("resuming %s: %d of %d task(s) already finished", out, len(done), len(tasks))
    if retry_errors and len(skip) < len(done):
        log.info("retrying %d failed run(s)", len(done) - len(skip))
    collector = _Collector(table, len(tasks), len(tasks) - len(todo), progress, flush_every or 1)
    try:
        run_all(run_task, todo, lambda done: collector.add(_row_of(done)), workers=workers,
                scheduler=scheduler)  # fmt: skip
    except KeyboardInterrupt as err:  # Ctrl-C or SIGTERM: the finished runs are kept
        collector.write()
        log.warning("sweep interrupted: %d of %d run(s) finished", collector.done, len(tasks))
        raise Interrupted.carrying(err, table.read()) from err
    finally:
        collector.write()  # whatever finished before an error is kept
    table.compact()
    return table.read()


@dataclasses.dataclass(frozen=True)
class SweepResult:
    """A finished sweep: its folder and its results table.

    Attributes:
        folder: The sweep folder (``results/``, ``grid.json``, ``provenance.json``).
        frame: One row per run (:meth:`ResultTable.read`).
        planned: The runs of the grid (more than the rows if the sweep was interrupted).
    """

    folder: Path
    frame: pd.DataFrame
    planned: int

    @property
    def errors(self) -> int:
        """Runs that raised (their errors are in the table)."""
        return int((self.frame["status"] != "ok").sum()) if len(self.frame) else 0

    def report(self, baseline: str = "nominal", also: Sequence[str] = ()) -> list[str]:
        """Write ``report.md``, the statistics tables and figures; the report's lines."""
        from mpc_pinn.experiments.sweep_report import report

        lines, _ = report(self.folder, baseline, tuple(also))
        return lines


def run_sweep(
    scenarios: Sequence[str] = COMPARE_SCENARIOS,
    controllers: Sequence[str] = ALL_CONTROLLERS,
    seeds: Sequence[int] = SWEEP_SEEDS,
    out: str | Path | None = None,
    *,
    fixed: Mapping[str, Any] | None = None,
    swept: Mapping[str, Sequence[Any]] | None = None,
    duration_s: float | None = None,
    realtime: bool = False,
    save_logs: bool = False,
    workers: int | None = None,
    scheduler: str | None = None,
    resume: bool = False,
    retry_errors: bool = False,
    progress: SweepProgress | None = None,
    baselines: Sequence[str] = (),
) -> SweepResult:
    """Fly the grid scenarios × seeds × controllers × swept values on Dask; its table.

    Everything is checked before the first run flies: the scenarios (with their estimators),
    the controllers, every key and value, the seeds, the duration, and that each baseline
    the caller will report against is a variant of the grid.

    Args:
        scenarios: Shipped scenario names or files.
        controllers: Registry names.
        seeds: Distinct seeds >= 0.
        out: The sweep folder (default: a fresh ``runs/sweep-TIMESTAMP``).
        fixed: Settings every controller that has the key flies with.
        swept: Settings to sweep, key to values (a controller without the key flies once).
        duration_s: Replaces every scenario's duration, s.
        realtime: Emulate real time (wall-clock QP caps and learner latency).
        save_logs: Also write every run's log under ``out/logs``.
        workers: Worker processes of the local cluster (default one per core; 0: no Dask).
        scheduler: Address of a running Dask scheduler instead of a local cluster.
        resume: Finish the sweep in ``out``: run only the tasks without a row.
        retry_errors: With ``resume``, rerun the runs that raised.
        progress: Called after every finished run.
        baselines: Variants the report will pair against (refused now if not in the grid).

    Raises:
        ConfigError: Bad input, naming it; nothing has flown then.
        Interrupted: Ctrl-C or SIGTERM: the finished rows are kept (``resume`` finishes).
    """
    from mpc_pinn.experiments.output import check_output_dir, output_dir
    from mpc_pinn.experiments.runner import check_scenario
    from mpc_pinn.world.catalog import expand_suites
    from mpc_pinn.world.scenario import load_scenario

    if resume and out is None:
        raise ConfigError("resume needs the folder of the sweep to finish")
    check_output_dir(out)
    scenarios = expand_suites(scenarios)  # "stress": the suite's scenarios
    for name in scenarios:
        check_scenario(load_scenario(name))
    fixed, swept = dict(fixed or {}), {k: list(v) for k, v in (swept or {}).items()}
    tasks = expand_grid(scenarios, controllers, seeds, swept, fixed, duration_s)
    planned = {t.variant for t in tasks}
    for base in baselines:
        if base not in planned:  # found now, not after every run has flown
            raise ConfigError(f"baseline {base!r} is not a variant of this sweep: "
                              f"{sorted(planned)}")  # fmt: skip
    grid = {"scenarios": list(scenarios), "controllers": list(controllers), "seeds": list(seeds),
            "fixed": fixed, "swept": swept, "duration_s": duration_s,
            "realtime": realtime}  # fmt: skip
    folder = output_dir(out, "sweep")  # made once the grid is known to be good
    logs = str(folder / "logs") if save_logs else None
    tasks = [dataclasses.replace(t, realtime=realtime, log_dir=logs) for t in tasks]
    try:
        frame = sweep(tasks, folder, scheduler, workers, resume, progress, grid=grid,
                      retry_errors=retry_errors)  # fmt: skip
    except Interrupted as err:  # the caller learns the folder to resume, with the finished rows
        err.partial = SweepResult(folder, err.partial, len(tasks))
        raise
    return SweepResult(folder, frame, len(tasks))


def _read_json(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise ConfigError(f"{path}: not readable JSON ({err})") from err
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a JSON object")
    return data


class _Collector:
    """Rows as they finish: counted, reported, written a part file at a time."""

    def __init__(
        self,
        table: ResultTable,
        total: int,
        done: int,
        progress: SweepProgress | None,
        flush: int,
    ) -> None:
        self.table, self.total, self.done, self.progress = table, total, done, progress
        self.flush = flush
        self.rows: list[dict[str, Any]] = []

    def add(self, row: dict[str, Any]) -> None:
        self.done += 1
        self.rows.append(row)
        if row["status"] != "ok":
            log.warning("%s / %s seed %s failed: %s", row["scenario"], row["variant"],
                        row["seed"], row["error"])  # fmt: skip
        if len(self.rows) >= self.flush:
            self.write()
        if self.progress is not None:
            self.progress(self.done, self.total, row)

    def write(self) -> None:
        self.table.append(self.rows)
        self.rows = []


def _row_of(outcome: Outcome[Task]) -> dict[str, Any]:
    """A finished task's row; a task lost with its worker (or cancelled) is an error row."""
    if outcome.error is None:
        return outcome.value
    # run_task never raises: the cluster failed it (a lost worker, KilledWorker, or
    # FutureCancelledError, which is an Exception too)
    row = _base_row(outcome.item)
    row.update(status="error", error=f"{type(outcome.error).__name__}: {outcome.error}")
    return row


def values_of(text: str) -> list[Any]:
    """``"0.1,0.5,[1, 2]"`` -> ``[0.1, 0.5, [1, 2]]``: split at top-level commas, read as TOML."""
    from mpc_pinn.tables import parse_assignment

    parts, depth, start = [], 0, 0
    for i, ch in enumerate(text):
        if ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            parts.append(text[start:i])
            start = i + 1
    parts.append(text[start:])
    return [parse_assignment(f"v={p.strip()}")[1] for p in parts if p.strip()]


def parse_sweep_sets(texts: Iterable[str]) -> tuple[dict[str, Any], dict[str, list[Any]]]:
    """``--set KEY=V`` (fixed) and ``--set KEY=V1,V2`` (swept) -> (fixed, swept)."""
    fixed: dict[str, Any] = {}
    swept: dict[str, list[Any]] = {}
    for text in texts:
        key, sep, raw = text.partition("=")
        key = key.strip()
        if not sep or not key or not raw.strip():
            raise ConfigError(f"--set takes KEY=VALUE or KEY=V1,V2,… , got {text!r}")
        values = values_of(raw)
        if key in fixed or key in swept:
            raise ConfigError(f"--set names {key!r} twice")
        if len(values) == 1:
            fixed[key] = values[0]
        else:
            swept[key] = values
    return fixed, swept
