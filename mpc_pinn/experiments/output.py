"""Where results go and how they are written: fresh run folders, JSON with provenance.

Also the command line's changes to a scenario (duration, seed), which say what they changed.
"""

from __future__ import annotations

import datetime as dt
import json
from pathlib import Path
from typing import Any

from mpc_pinn.errors import ConfigError
from mpc_pinn.experiments.provenance import jsonable
from mpc_pinn.files import write_text

#: Folder that fresh run folders are made in, relative to the working directory.
RUNS_DIR = Path("runs")


def fresh_dir(stem: str, root: str | Path = RUNS_DIR) -> Path:
    """A new folder ``root/stem-YYYYmmdd-HHMMSS`` (suffixed ``-2``, ``-3`` … if taken)."""
    stamp = dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    base = Path(root) / f"{stem}-{stamp}"
    path, i = base, 1
    while True:
        try:
            path.mkdir(parents=True)
            return path
        except FileExistsError:
            if not path.is_dir():  # a file named like the folder, or root is a file
                raise _unmakeable(path, None) from None
            i += 1
            path = base.with_name(f"{base.name}-{i}")
        except OSError as err:  # no permission, a file on the way, a full disk
            raise _unmakeable(path, err) from None


def output_dir(out: str | Path | None, stem: str) -> Path:
    """``out`` (created if needed), or a fresh run folder named after ``stem``."""
    if out is None:
        return fresh_dir(stem)
    path = Path(out)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:  # a file there or on the way, no permission, a full disk
        raise _unmakeable(path, err) from None
    return path


def check_output_dir(out: str | Path | None) -> None:
    """Refuse, without making it, an output folder that cannot be made (a file there or on the way).

    For commands that make their folder only after minutes of flying: a bad ``--out`` is
    refused before the first flight, and a refused command leaves no empty folder behind.
    """
    if out is None:
        return
    path = Path(out)
    for existing in (path, *path.parents):
        if existing.exists():
            if not existing.is_dir():
                raise _unmakeable(path, None)
            return


def _unmakeable(path: Path, err: OSError | None) -> ConfigError:
    """The error for an output folder that cannot be made, naming it and why, in one line."""
    why = (
        "a file is in the way"
        if err is None or isinstance(err, FileExistsError)
        else (err.strerror or type(err).__name__)
    )
    return ConfigError(f"output folder {str(path)!r} cannot be made: {why}")


def write_json(path: str | Path, payload: Any) -> Path:
    """Write ``payload`` as indented JSON (NaN as null, numpy scalars and dataclasses as JSON).

    Atomically: the text goes to a temporary file beside ``path`` that then replaces it, so an
    interrupted write never leaves half a file.
    """
    return write_text(path, json.dumps(jsonable(payload), indent=1) + "\n")
