"""The scenario files shipped with the package, by name (light: imports nothing heavy).

They live in the repository's top-level ``sims/`` and are installed as the package data of
``mpc_pinn.sims`` (``pyproject.toml`` maps one to the other), so a wheel install finds them from
any directory through :mod:`importlib.resources`.
"""

from __future__ import annotations

from collections.abc import Sequence
from importlib import resources
from importlib.resources.abc import Traversable
from pathlib import Path

#: Package holding the shipped scenario files.
SIMS_PACKAGE = "mpc_pinn.sims"


#: Suites of further shipped scenarios, each a subdirectory of ``sims/``: a suite's name given
#: where scenarios are (``mpc-pinn sweep stress``) stands for all of its files.
SUITES = ("stress",)


def _root() -> Traversable | None:
    """``sims/``: the package data, or beside the package in a checkout not installed."""
    try:
        return resources.files(SIMS_PACKAGE)
    except ModuleNotFoundError:
        root = Path(__file__).resolve().parents[2] / "sims"
        return root if root.is_dir() else None


def _files(folder: Traversable | None) -> dict[str, Traversable]:
    if folder is None or not folder.is_dir():
        return {}
    found = {f.name.removesuffix(".toml"): f for f in folder.iterdir() if f.name.endswith(".toml")}
    return dict(sorted(found.items()))


def shipped_scenarios() -> dict[str, Traversable]:
    """The shipped scenario files by name (file stem), sorted by name; not the suites'.

    Run from a checkout that is not installed (``PYTHONPATH=.``), the package data is not
    mapped; the repository's ``sims/`` beside the package is read instead.
    """
    return _files(_root())


def suite_scenarios(suite: str) -> dict[str, Traversable]:
    """The scenario files of the shipped suite ``suite`` (one of :data:`SUITES`) by name."""
    root = _root()
    return _files(root / suite if root is not None else None)


def all_scenarios() -> dict[str, Traversable]:
    """Every shipped scenario by name: the main ones and every suite's (names are unique)."""
    out = shipped_scenarios()
    for suite in SUITES:
        out |= suite_scenarios(suite)
    return out


def expand_suites(names: Sequence[str]) -> list[str]:
    """``names`` with each suite's name replaced by its scenarios' names, in order."""
    out: list[str] = []
    for name in names:
        out += list(suite_scenarios(name)) if name in SUITES else [name]
    return out
