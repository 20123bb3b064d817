"""Figures of a run, drawn from its :class:`~mpc_pinn.experiments.log.Log` only."""

from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from mpc_pinn.experiments.log import Log
from mpc_pinn.experiments.metrics import position_error
from mpc_pinn.files import atomic_path


def _title(log: Log) -> str:
    crash = f" — CRASHED: {log.crash_reason}" if log.crashed else ""
    return f"{log.scenario} / {log.controller}{crash}"


def plot_path(log: Log, path: str | Path) -> Path:
    """Flown path against the reference, in 3D and from above; saved as PNG at ``path``."""
    fig = plt.figure(figsize=(11, 5))
    ax3 = fig.add_subplot(1, 2, 1, projection="3d")
    ref, pos = log.x_ref[:, 0:3], log.x[:, 0:3]
    ax3.plot(*ref.T, "k--", lw=1, label="reference")
    ax3.plot(*pos.T, "C0", lw=1.2, label="flown")
    ax3.set(xlabel="x [m]", ylabel="y [m]", zlabel="z [m]")
    ax3.legend(loc="upper left")
    ax = fig.add_subplot(1, 2, 2)
    ax.plot(ref[:, 0], ref[:, 1], "k--", lw=1, label="reference")
    ax.plot(pos[:, 0], pos[:, 1], "C0", lw=1.2, label="flown")
    ax.plot(*pos[0, :2], "go", label="start")
    if log.crashed:
        ax.plot(*pos[-1, :2], "rx", ms=10, label="crash")
    wind = log.wind_velocity.mean(axis=0) if log.n_steps else np.zeros(3)
    if np.linalg.norm(wind[:2]) > 0.05:
        c = pos[:, :2].mean(axis=0)
        ax.annotate(
            f"mean wind {np.linalg.norm(wind[:2]):.1f} m/s",
            xy=c + 0.25 * wind[:2] / np.linalg.norm(wind[:2]),
            xytext=c,
            arrowprops={"arrowstyle": "->", "color": "C3"},
            color="C3",
        )
    ax.set(xlabel="x [m]", ylabel="y [m]", title="top view")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=8)
    fig.suptitle(_title(log))
    fig.tight_layout()
    return save_figure(fig, path)


def plot_error(log: Log, path: str | Path) -> Path:
    """Position error over time (norm and per axis) and thrust commands; PNG at ``path``."""
    fig, (ax, axu) = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    err = log.x[:, 0:3] - log.x_ref[:, 0:3]
    ax.plot(log.t, 100 * position_error(log), "k", lw=1.4, label="|e|")
    for i, name in enumerate("xyz"):
        ax.plot(log.t, 100 * err[:, i], lw=0.8, label=f"e_{name}")
    ax.axvspan(0, log.metric_start_s, color="0.9", label="not scored")
    ax.set(ylabel="position error [cm]", title=_title(log))
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right", ncol=5, fontsize=8)
    tu = log.t[: log.n_steps]
    for i in range(4):
        axu.plot(tu, log.u[:, i], lw=0.8, label=f"F{i}")
    axu.plot(tu, log.u_ff.mean(axis=1), "k--", lw=0.8, label="feed-forward (mean)")
    axu.set(xlabel="t [s]", ylabel="thrust [N]")
    axu.grid(alpha=0.3)
    axu.legend(loc="upper right", ncol=5, fontsize=8)
    fig.tight_layout()
    return save_figure(fig, path)


def save_run_plots(log: Log, out_dir: str | Path) -> list[Path]:
    """Write ``path.png`` and ``error.png`` for a run into ``out_dir``."""
    out = Path(out_dir)
    return [plot_path(log, out / "path.png"), plot_error(log, out / "error.png")]


def save_figure(fig: plt.Figure, path: str | Path) -> Path:
    """Lay ``fig`` out tightly, write it to ``path`` (PNG, 110 dpi, folders made, atomically),
    close it.
    """  # noqa: D205
    path = Path(path)
    fig.tight_layout()
    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=110)
    finally:
        plt.close(fig)
    return path
