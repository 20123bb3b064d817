"""The tutorial notebooks run top to bottom through a real Jupyter kernel (nbclient).

Each notebook is executed as a user would run it in Jupyter: in an IPython kernel, its cells in
order, with the kernel's own matplotlib backend, in a scratch working directory. The
environment variable ``MPC_PINN_FAST=1`` (set here) is the notebooks' fast setting for the test
suite; without it they run their full setting.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOKS = sorted((Path(__file__).resolve().parent.parent / "notebooks").glob("*.ipynb"))
#: Seconds a cell may take in the fast setting before the run fails.
CELL_TIMEOUT_S = 300


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_runs_in_a_kernel(
    path: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("MPC_PINN_FAST", "1")
    monkeypatch.delenv("MPLBACKEND", raising=False)  # the kernel's inline backend, as in Jupyter
    nb = nbformat.read(path, as_version=4)
    client = NotebookClient(
        nb,
        timeout=CELL_TIMEOUT_S,
        kernel_name="python3",
        resources={"metadata": {"path": str(tmp_path)}},
    )
    client.execute()  # raises CellExecutionError, naming the cell, if any cell fails
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code, f"{path.name} has no code cells"
    errors = [o for c in code for o in c.get("outputs", []) if o.get("output_type") == "error"]
    assert not errors
    # The plots reached the kernel's display, as they would in Jupyter.
    images = [o for c in code for o in c.get("outputs", []) if "image/png" in o.get("data", {})]
    assert images, f"{path.name} showed no figure"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebooks_are_kept_without_outputs(path: Path) -> None:
    # Stored outputs bloat git and go stale; the suite runs every notebook instead.
    nb = nbformat.read(path, as_version=4)
    stored = [
        i
        for i, c in enumerate(nb.cells)
        if c.cell_type == "code" and (c.outputs or c.execution_count)
    ]
    assert not stored, f"{path.name}: cells {stored} keep outputs (clear them before committing)"


def test_there_is_a_notebook() -> None:
    assert NOTEBOOKS


def test_importing_the_package_leaves_the_users_matplotlib_backend_alone() -> None:
    # A library that calls matplotlib.use("Agg") at import turns a notebook's inline plots off.
    code = (
        "import matplotlib; matplotlib.use('svg')\n"
        "import mpc_pinn.experiments.compare, mpc_pinn.experiments.plots\n"
        "import mpc_pinn.experiments.sweep_report, mpc_pinn.experiments.estimate\n"
        "import mpc_pinn.experiments.continual\n"
        "print(matplotlib.get_backend())"
    )
    assert _python_without_mplbackend(code).strip() == "svg"


def test_the_command_line_draws_into_files_not_windows() -> None:
    # The library leaves the backend to the application; the CLI, which only writes figures,
    # chooses Agg (unless MPLBACKEND says otherwise), so a desktop's GUI backend is never started.
    code = (
        "import matplotlib\n"
        "from mpc_pinn.cli import main\n"
        "main(['modelcheck'])\n"
        "print(dict.__getitem__(matplotlib.rcParams, 'backend'))"
    )
    assert _python_without_mplbackend(code).strip().splitlines()[-1].lower() == "agg"


def _python_without_mplbackend(code: str) -> str:
    """Run ``code`` in a fresh interpreter with no MPLBACKEND set; its standard output."""
    env = {k: v for k, v in os.environ.items() if k != "MPLBACKEND"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    return out.stdout
