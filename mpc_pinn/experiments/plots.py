"""Figures of a run, from its :class:`~mpc_pinn.experiments.log.Log` only; how figures draw it.

Each registered controller has one colour and line style (:data:`STYLES`, :func:`style`) in
every figure (``compare``'s, the sweep report's, a run's), and figures of many controllers
draw them in families (:data:`FAMILIES`, :func:`families`): each panel a few lines one can
tell apart, beside the best baseline.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any

import matplotlib.pyplot as plt
import numpy as np

from mpc_pinn.experiments.log import Log
from mpc_pinn.experiments.metrics import position_error
from mpc_pinn.files import atomic_path


@dataclass(frozen=True)
class Style:
    """How a controller is drawn.

    Attributes:
        color: A matplotlib colour.
        linestyle: A matplotlib line style.
    """

    color: str
    linestyle: str | tuple[float, tuple[float, ...]]

    def line(self) -> dict[str, Any]:
        """Keyword arguments of ``Axes.plot`` for this style."""
        return {"color": self.color, "linestyle": self.linestyle}


#: Each registered controller's style, by registry name. One colour each (matplotlib's ten
#: "tab" colours and black); the line style says what kind it is: solid flies as it is or
#: learns online, dashed a frozen PINN, dash-dot the oracle (a reference, not flyable), dotted
#: the offset-free MPC (so it shows where it lies on dob).
STYLES: Mapping[str, Style] = MappingProxyType({
    "pid": Style("#7f7f7f", "-"),
    "nominal": Style("#8c564b", "-"),
    "dob": Style("#1f77b4", "-"),
    "oracle": Style("#000000", "-."),
    "offset-free": Style("#17becf", ":"),
    "pinn-offline": Style("#ff7f0e", "--"),
    "pinn-online": Style("#d62728", "-"),
    "pinn-online-adam": Style("#9467bd", "-"),
    "pinn-online-kf": Style("#2ca02c", "-"),
    "pinn-online-dob": Style("#e377c2", "-"),
    "pinn-offline-dob": Style("#bcbd22", "--"),
})  # fmt: skip

#: Colours and the line style of controllers registered by users (not in :data:`STYLES`):
#: tab20's light shades, and a dash-dot-dot no registered controller has, so that a user's
#: controller never looks like a registered one.
_FALLBACK_COLORS = ("#aec7e8", "#ffbb78", "#98df8a", "#ff9896", "#c5b0d5", "#c49c94",
                    "#f7b6d2", "#c7c7c7", "#dbdb8d", "#9edae5")  # fmt: skip
_FALLBACK_LINESTYLE = (0.0, (6.0, 2.0, 1.0, 2.0, 1.0, 2.0))


def style(name: str) -> Style:
    """The style of controller ``name``: its entry in :data:`STYLES`, or one chosen from a
    hash of the name (the same in every process and run) for a controller registered by a user.

    A sweep's variant (``"dob observer.gain=0.5"``) is drawn as its controller (the first word).
    """  # noqa: D205
    controller = name.split()[0] if name.strip() else name
    if controller in STYLES:
        return STYLES[controller]
    digest = int.from_bytes(hashlib.sha256(controller.encode()).digest()[:4], "big")
    return Style(_FALLBACK_COLORS[digest % len(_FALLBACK_COLORS)], _FALLBACK_LINESTYLE)


@dataclass(frozen=True)
class Family:
    """Controllers drawn together in a figure of many.

    Attributes:
        title: The panel's title.
        members: The family's controllers (each registered one is in exactly one family).
        beside: Drawn in the family's panel for comparison, not members.
    """

    title: str
    members: tuple[str, ...]
    beside: tuple[str, ...] = ()


#: The best flyable baseline in the shipped comparisons (``oracle`` is not flyable): the line
#: every learner's panel is read against.
BEST_BASELINE = "dob"

#: The families, in the order figures draw them: the baselines; the PINN learners with their
#: frozen counterpart; the PINN with the observer, learning and frozen. Each learner's panel
#: has the best baseline beside it.
FAMILIES: tuple[Family, ...] = (
    Family("baselines", ("pid", "nominal", "dob", "oracle", "offset-free")),
    Family("PINN learners",
           ("pinn-offline", "pinn-online", "pinn-online-adam", "pinn-online-kf"),
           (BEST_BASELINE,)),
    Family("PINN + observer", ("pinn-offline-dob", "pinn-online-dob"), (BEST_BASELINE,)),
)  # fmt: skip


def families(names: Sequence[str]) -> list[Family]:
    """The families of ``names`` (registry names or variants), as drawn: members in family
    order, those in no family last as ``"other controllers"``, families without a member of
    ``names`` left out, and ``beside`` only those of ``names`` that are not members.
    """  # noqa: D205
    present = list(dict.fromkeys(names))
    key = {n: n.split()[0] if n.strip() else n for n in present}
    out: list[Family] = []
    placed: set[str] = set()
    for fam in (*FAMILIES, Family("other controllers", (), (BEST_BASELINE,))):
        if fam.members:
            members = tuple(n for m in fam.members for n in present if key[n] == m)
        else:  # the rest
            members = tuple(n for n in present if n not in placed)
        placed.update(members)
        if members:
            beside = tuple(b for b in fam.beside if b in present and b not in members)
            out.append(Family(fam.title, members, beside))
    return out


def _title(log: Log) -> str:
    crash = f" — CRASHED: {log.crash_reason}" if log.crashed else ""
    return f"{log.scenario} / {log.controller}{crash}"


def plot_path(log: Log, path: str | Path) -> Path:
    """Flown path against the reference, in 3D and from above; saved as PNG at ``path``."""
    fig = plt.figure(figsize=(11, 5))
    ax3 = fig.add_subplot(1, 2, 1, projection="3d")
    ref, pos = log.x_ref[:, 0:3], log.x[:, 0:3]
    ax3.plot(*ref.T, "k--", lw=1, label="reference")
    flown = style(log.controller).line()
    ax3.plot(*pos.T, lw=1.2, label="flown", **flown)
    ax3.set(xlabel="x [m]", ylabel="y [m]", zlabel="z [m]")
    ax3.legend(loc="upper left")
    ax = fig.add_subplot(1, 2, 2)
    ax.plot(ref[:, 0], ref[:, 1], "k--", lw=1, label="reference")
    ax.plot(pos[:, 0], pos[:, 1], lw=1.2, label="flown", **flown)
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
    """Lay ``fig`` out tightly (unless it has a layout engine of its own), write it to ``path``
    (PNG, 110 dpi, folders made, atomically), close it.
    """  # noqa: D205
    path = Path(path)
    if fig.get_layout_engine() is None:  # a figure laid out by its own engine keeps it
        fig.tight_layout()
    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=110)
    finally:
        plt.close(fig)
    return path
