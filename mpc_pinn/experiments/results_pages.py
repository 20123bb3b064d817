"""Results pages: one Markdown page per sweep, stamped with where its numbers came from.

A page is made from a *source*: either a sweep folder (its ``results/`` table, ``grid.json`` and
``provenance.json``) or the page's own CSV, written beside it. The CSV holds one row per run
(scenario, variant, controller, seed, status, crashed, ``pos_rmse_m`` in m) after a header of
``#`` lines carrying the sweep's provenance and grid as JSON, so a page can be remade from the
docs alone, and the page made from the CSV is the page made from the sweep, byte for byte::

    mpc-pinn results runs/real20 --out docs/results --baseline dob --also nominal
    mpc-pinn results docs/results/real20.csv --out docs/results --baseline dob --also nominal

The statistics and their tables are :mod:`~mpc_pinn.experiments.stats`'s and
:mod:`~mpc_pinn.experiments.sweep_report`'s (the page is a sweep report without figures, plus
the stamp). Nothing here prints: the functions return lines and write files.
"""

from __future__ import annotations

import dataclasses
import io
import json
import math
import shlex
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from mpc_pinn.errors import ConfigError
from mpc_pinn.experiments.provenance import jsonable
from mpc_pinn.files import write_text

if TYPE_CHECKING:
    import pandas as pd

#: The metric of the pages: position RMSE after the scenario's metric start, m.
METRIC = "pos_rmse_m"
#: The per-run columns a page is computed from, in the CSV's order.
COLUMNS = ("scenario", "variant", "controller", "seed", "status", "crashed", METRIC)
#: The first line of a page's CSV; the version changes if the header's JSON changes meaning.
MAGIC = "# mpc-pinn results source, format 1"


@dataclasses.dataclass(frozen=True)
class Source:
    """What one page is made from.

    Attributes:
        name: The page's name (its files are ``NAME.md`` and ``NAME.csv``).
        runs: One row per run, the :data:`COLUMNS`, in the page's order (the grid's controllers,
            then variant, scenario and seed).
        meta: JSON-safe: ``provenance`` (the sweep's ``provenance.json``), ``resumes`` (each
            resume's), ``grid`` (scenarios, controllers, seeds, settings, duration, realtime),
            ``planned`` (runs in the grid) and ``commits`` (the rows' git commits, counted).
    """

    name: str
    runs: pd.DataFrame
    meta: dict[str, Any]


@dataclasses.dataclass(frozen=True)
class Page:
    """A page made and written: its files and its run counts."""

    markdown: Path
    table: Path
    runs: int
    planned: int


def load_source(path: str | Path, name: str | None = None) -> Source:
    """A sweep folder or a page's CSV, as a :class:`Source`.

    Args:
        path: A sweep's ``--out`` folder, or a ``NAME.csv`` this module wrote.
        name: The page's name; default the folder's name or the CSV's stem.

    Raises:
        ConfigError: ``path`` is neither, or is missing its grid, provenance or rows.
    """
    path = Path(path)
    if path.is_dir():
        return _from_sweep(path, name or path.resolve().name)
    if path.is_file() and path.suffix == ".csv":
        return _from_csv(path, name or path.stem)
    raise ConfigError(
        f"{str(path)!r} is neither a sweep folder (with results/, grid.json and provenance.json) "
        "nor a results page's .csv"
    )


def _from_sweep(folder: Path, name: str) -> Source:
    from mpc_pinn.experiments.sweep_report import read_results

    files = {f: folder / f for f in ("grid.json", "provenance.json")}
    for f, p in files.items():
        if not p.is_file():
            raise ConfigError(f"{folder}: no {f}, so a page could not say where its runs came from")
    grid = _read_json(files["grid.json"])
    df = read_results(folder)  # refuses a folder without rows
    resumes = sorted(folder.glob("provenance-resume-*.json"), key=_resume_index)
    commits: dict[str, int] = {}
    for commit, dirty in zip(df.get("git_commit", []), df.get("git_dirty", []), strict=True):
        key = f"{commit} ({'dirty' if dirty else 'clean'})"
        commits[key] = commits.get(key, 0) + 1
    meta = {
        "provenance": _read_json(files["provenance.json"]),
        "resumes": [_read_json(p) for p in resumes],
        "grid": grid.get("grid", {}),
        "planned": len(grid.get("tasks", [])),
        "commits": commits,
    }
    # One JSON round trip, so the page made from the sweep and from its CSV see equal values.
    meta = json.loads(json.dumps(jsonable(meta), sort_keys=True))
    return Source(name, _ordered(df, meta["grid"]), meta)


def _ordered(df: pd.DataFrame, grid: Mapping[str, Any]) -> pd.DataFrame:
    """The page's columns and row order: the grid's controllers, then variant, scenario, seed."""
    order = {c: i for i, c in enumerate(grid.get("controllers", []))}
    scenarios = {s: i for i, s in enumerate(grid.get("scenarios", []))}
    runs = df.loc[:, list(COLUMNS)].copy()
    runs["crashed"] = runs["crashed"].fillna(False).astype(bool)
    keys = runs.assign(
        _c=runs["controller"].map(order).fillna(len(order)),
        _s=runs["scenario"].map(scenarios).fillna(len(scenarios)),
    )
    keys = keys.sort_values(["_c", "variant", "_s", "scenario", "seed"], kind="stable")
    return runs.loc[keys.index].reset_index(drop=True)


def _from_csv(path: Path, name: str) -> Source:
    import pandas as pd

    text = path.read_text()
    lines = text.splitlines(keepends=True)
    if not lines or lines[0].rstrip("\n") != MAGIC:
        raise ConfigError(f"{path}: not a results page's table (its first line is not {MAGIC!r})")
    header = [ln for ln in lines[1:] if ln.startswith("#")]
    meta: dict[str, Any] = {}
    for ln in header:  # "# key: JSON"
        key, _, value = ln.removeprefix("# ").partition(": ")
        try:
            meta[key] = json.loads(value)
        except json.JSONDecodeError as err:
            raise ConfigError(f"{path}: header line {key!r} is not 'key: JSON' ({err})") from err
    body = "".join(lines[1 + len(header) :])
    try:
        runs = pd.read_csv(
            io.StringIO(body),
            # The metric as text, parsed by Python's float(): exact for repr-written floats on
            # every pandas (whose own parser need not be), so the CSV's page is the sweep's.
            dtype={c: str for c in ("scenario", "variant", "controller", "status", METRIC)},
        )
    except (ValueError, pd.errors.ParserError) as err:
        raise ConfigError(f"{path}: the rows could not be read ({err})") from err
    missing = [c for c in COLUMNS if c not in runs.columns]
    if missing:
        raise ConfigError(f"{path}: no column {missing[0]!r} (columns: {', '.join(COLUMNS)})")
    if runs.empty:
        raise ConfigError(f"{path}: no rows")
    runs["crashed"] = runs["crashed"].astype(bool)
    runs[METRIC] = [float(v) if isinstance(v, str) else math.nan for v in runs[METRIC]]
    return Source(name, runs.loc[:, list(COLUMNS)], meta)


def csv_text(source: Source) -> str:
    """The page's CSV: the :data:`MAGIC` line, ``# key: JSON`` lines of metadata, the rows."""
    meta = [f"# {k}: {json.dumps(v, sort_keys=True)}" for k, v in sorted(source.meta.items())]
    buf = io.StringIO()
    source.runs.to_csv(buf, index=False, lineterminator="\n")  # floats as repr: exact
    return "\n".join([MAGIC, *meta]) + "\n" + buf.getvalue()


def page_lines(
    source: Source, baseline: str = "nominal", others: Sequence[str] = (), regenerate: str = ""
) -> list[str]:
    """The page's Markdown lines: title, provenance stamp, the group and paired tables.

    Args:
        source: The runs and their metadata.
        baseline: The variant every other is paired with.
        others: More baselines, each with its own paired table.
        regenerate: The command that remakes the page, quoted on it.

    Raises:
        ConfigError: A baseline that is not a variant of the runs.
    """
    from mpc_pinn.experiments.stats import group_stats, paired
    from mpc_pinn.experiments.sweep_report import group_table, overview, paired_section

    df = source.runs
    baselines = list(dict.fromkeys([baseline, *others]))
    groups = group_stats(df, METRIC)
    pairs = {b: paired(df, b, METRIC) for b in baselines}
    variants = list(dict.fromkeys(df["variant"]))
    grid = source.meta.get("grid", {})
    flown = set(df["scenario"])  # an unfinished sweep's title names what has flown
    title = ", ".join([s for s in grid.get("scenarios", []) if s in flown]
                      + sorted(flown - set(grid.get("scenarios", []))))  # fmt: skip
    seeds = sorted({int(s) for s in df["seed"]})
    lines = [
        f"# {source.name}: {title}, seeds {seed_ranges(seeds)}",
        "",
        "<!-- Generated by `mpc-pinn results` from the CSV beside it: remake it, do not edit. -->",
        "",
        f"Position RMSE after each scenario's metric start, in cm, over {len(seeds)} seeds; "
        f"made from [{source.name}.csv]({source.name}.csv) (one row per run) by",
        "",
        "```bash",
        regenerate or f"mpc-pinn results {source.name}.csv --out .",
        "```",
        "",
        *stamp(source),
        "",
        *overview(groups, pairs, variants),
        "",
        "## Per scenario and controller",
        "",
        *group_table(groups),
    ]
    for b in baselines:
        lines += ["", *paired_section(pairs[b], b)]
    return lines


def stamp(source: Source) -> list[str]:
    """Markdown lines: where the runs came from (code, libraries, machine, date, command, seeds).

    Every value is read from the sweep's own records, never from the running process.
    """
    meta, df = source.meta, source.runs
    prov, grid = meta.get("provenance", {}), meta.get("grid", {})
    packages = prov.get("packages", {})
    host = prov.get("host", {})
    counts = df.assign(error=df["status"] != "ok")
    crashed = int((counts["crashed"] & ~counts["error"]).sum())
    errors = int(counts["error"].sum())
    planned = int(meta.get("planned", 0))
    complete = "complete" if len(df) >= planned else "**incomplete**"
    from mpc_pinn.experiments.sweep import spelled

    fixed = grid.get("fixed") or {}
    swept = grid.get("swept") or {}
    resumes = meta.get("resumes", [])
    realtime = grid.get("realtime", False)
    rows = [
        ("sweep command", f"`{shlex.join(prov.get('command', []))}`"),
        ("runs", f"{len(df)} of {planned} planned ({complete}): {crashed} crashed, "
                 f"{errors} failed"),
        ("seeds", seed_ranges(grid.get("seeds") or sorted({int(s) for s in df["seed"]}))),
        ("scenarios", ", ".join(grid.get("scenarios", [])) or "–"),
        ("controllers", ", ".join(grid.get("controllers", [])) or "–"),
        ("settings", ", ".join(
            [f"`{k}={spelled(v)}`" for k, v in fixed.items()]
            + [f"`{k}={','.join(map(spelled, v))}` (swept)" for k, v in swept.items()]
        ) or "the defaults (each scenario's tables)"),
        ("duration", f"{grid['duration_s']:g} s" if grid.get("duration_s") else
                     "each scenario's"),
        ("clock", "real time emulated (wall-clock QP cap, measured learner latency)" if realtime
                  else "deterministic (no wall-clock QP cap, learner latency one control step)"),
        ("git commit", f"`{prov.get('git_commit')}`"
                       + (" with uncommitted changes" if prov.get("git_dirty") else " (clean)")),
        ("rows' commits", "; ".join(f"`{k}`: {n}" for k, n in meta.get("commits", {}).items())
                          or "–"),
        ("started", str(prov.get("created", "–"))),
        ("resumed", "; ".join(f"{r.get('created')} at `{r.get('git_commit')}`" for r in resumes)
                    or "never"),
        ("versions", f"mpc_pinn {prov.get('package_version')}, Python {prov.get('python')}, "
                     + ", ".join(f"{k} {v}" for k, v in packages.items())),
        ("host", f"{host.get('platform')}, {host.get('cpu_count')} CPUs, "
                 f"workers: {_workers(prov.get('workers'))}"
                 + (f", scheduler {prov['scheduler']}" if prov.get("scheduler") else "")),
    ]  # fmt: skip
    return ["## Provenance", "", "| | |", "|---|---|", *(f"| {k} | {v} |" for k, v in rows)]


def seed_ranges(seeds: Sequence[int]) -> str:
    """Seeds as ``--seeds`` spells them: ``[10, 11, 12, 15]`` -> ``"10-12,15"``."""
    out: list[str] = []
    ordered = sorted(int(s) for s in seeds)
    i = 0
    while i < len(ordered):
        j = i
        while j + 1 < len(ordered) and ordered[j + 1] == ordered[j] + 1:
            j += 1
        out.append(str(ordered[i]) if i == j else f"{ordered[i]}-{ordered[j]}")
        i = j + 1
    return ",".join(out) or "–"


def write_pages(
    sources: Sequence[str | Path],
    out: str | Path,
    baseline: str = "nominal",
    others: Sequence[str] = (),
    name: str | None = None,
) -> list[Page]:
    """Make one page per source and write ``NAME.md`` and ``NAME.csv`` into ``out``.

    Every page is made before any file is written, so a bad source or baseline writes nothing.

    Args:
        sources: Sweep folders or pages' CSVs (:func:`load_source`).
        out: The folder of the pages (made if missing).
        baseline: The variant every other is paired with.
        others: More baselines.
        name: The page's name, with one source only.

    Raises:
        ConfigError: A bad source or baseline, two sources of one name, or ``name`` with
            several sources.
    """
    if not sources:
        raise ConfigError("results: give at least one sweep folder or page CSV")
    if name is not None and len(sources) != 1:
        raise ConfigError("results: --name names one page: give one source with it")
    out = Path(out)
    loaded = [load_source(s, name) for s in sources]
    names = [s.name for s in loaded]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise ConfigError(f"results: two sources would both make the page {twice[0]!r}")
    made = []
    for source in loaded:
        command = ["mpc-pinn", "results", str(out / f"{source.name}.csv"), "--out", str(out)]
        command += ["--baseline", baseline] + (["--also", ",".join(others)] if others else [])
        lines = page_lines(source, baseline, others, shlex.join(command))
        made.append((source, "\n".join(lines) + "\n"))
    pages = []
    for source, text in made:
        table = write_text(out / f"{source.name}.csv", csv_text(source))
        md = write_text(out / f"{source.name}.md", text)
        pages.append(Page(md, table, len(source.runs), int(source.meta.get("planned", 0))))
    return pages


def _workers(n: int | None) -> str:
    return "one per core" if n is None else "none (in process)" if n == 0 else str(n)


def _resume_index(path: Path) -> int:
    return int(path.stem.removeprefix("provenance-resume-"))


def _read_json(path: Path) -> dict[str, Any]:
    try:
        value = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ConfigError(f"{path}: not readable JSON ({err})") from err
    if not isinstance(value, dict):
        raise ConfigError(f"{path}: expected a JSON object")
    return value
