"""Figures of many controllers: one style per controller, families, and the figures using them."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest
from matplotlib.colors import to_hex
from matplotlib.lines import Line2D

from mpc_pinn.experiments import compare, sweep_report
from mpc_pinn.experiments.log import Log
from mpc_pinn.experiments.plots import BEST_BASELINE, FAMILIES, STYLES, families, style
from mpc_pinn.experiments.registry import names


def test_no_two_registered_controllers_share_a_style() -> None:
    assert set(STYLES) == set(names())  # a newly registered controller needs a style here
    pairs = [(style(n).color, str(style(n).linestyle)) for n in names()]
    assert len(set(pairs)) == len(pairs)
    # Stronger: each has a colour of its own, so a legend's swatch alone tells them apart.
    assert len({to_hex(style(n).color) for n in names()}) == len(names())


def test_a_users_controller_has_a_fixed_style_unlike_every_registered_one() -> None:
    registered = {(s.color, str(s.linestyle)) for s in STYLES.values()}
    for name in ("mine", "my-mpc", "x"):
        mine = style(name)
        assert (mine.color, str(mine.linestyle)) not in registered
        assert style(name) == mine  # a hash of the name, not of the process (hash() is salted)
        Line2D([0, 1], [0, 1], **mine.line())  # a style matplotlib accepts
    assert style("mine").color != style("my-mpc").color
    # A sweep's variant is drawn as its controller.
    assert style("dob observer.gain=0.5") == style("dob")


def test_families_hold_every_registered_controller_once_beside_the_best_baseline() -> None:
    members = [m for fam in FAMILIES for m in fam.members]
    assert sorted(members) == sorted(names())
    learners = {fam.title: fam for fam in FAMILIES if fam.beside}
    assert {"pinn-online", "pinn-online-adam", "pinn-online-kf", "pinn-offline"} <= set(
        learners["PINN learners"].members
    )
    assert set(learners["PINN + observer"].members) == {"pinn-online-dob", "pinn-offline-dob"}
    assert all(fam.beside == (BEST_BASELINE,) for fam in learners.values())

    got = families(["pinn-online", "mine", "pid", "dob gain=1", "dob"])
    assert [(f.title, f.members, f.beside) for f in got] == [
        ("baselines", ("pid", "dob gain=1", "dob"), ()),
        ("PINN learners", ("pinn-online",), ("dob",)),
        ("other controllers", ("mine",), ("dob",)),
    ]
    # The best baseline beside a family only where it flew.
    assert families(["pinn-online"])[0].beside == ()


def _log(name: str, scale: float, n: int = 96) -> Log:
    """A flight of ``n`` steps whose position error is ``scale`` m times a fixed wave."""
    t = np.arange(n + 1) / 48
    x_ref = np.zeros((n + 1, 13))
    x_ref[:, 0], x_ref[:, 3] = t, 1.0
    x = x_ref.copy()
    x[:, 1] = scale * (1.5 + np.sin(5 * t))
    z3, z4 = np.zeros((n, 3)), np.zeros((n, 4))
    return Log(
        scenario="synthetic", controller=name, seed=0, dt=1 / 48, metric_start_s=0.5, t=t,
        x=x, x_est=x.copy(), y=x.copy(), x_ref=x_ref, u=z4, u_ff=z4, external_force=z3,
        wind_velocity=z3, applied_thrust=z4, step_time_s=np.full(n, 0.002 + scale),
        clipped=np.zeros(n, dtype=np.int64),
    )  # fmt: skip


@pytest.fixture
def figures(monkeypatch: pytest.MonkeyPatch) -> list[Any]:
    """The figures the plot functions save (saved still, then inspected)."""
    seen: list[Any] = []
    for module in (compare, sweep_report):
        save = module.save_figure

        def keep(fig: Any, path: Path, save: Any = save) -> Path:
            seen.append(fig)
            return save(fig, path)

        monkeypatch.setattr(module, "save_figure", keep)
    return seen


def _drawn(name: str) -> tuple[str, str]:
    """(colour, line style) as matplotlib reports them for a line in ``name``'s style."""
    line = Line2D([], [], **style(name).line())
    return to_hex(line.get_color()), line.get_linestyle()


def _lines(ax: Any) -> dict[str, tuple[str, str]]:
    """Legend name -> (colour, line style) of an axes' labelled lines."""
    return {
        line.get_label().split(" (")[0]: (to_hex(line.get_color()), line.get_linestyle())
        for line in ax.get_lines()
        if not line.get_label().startswith("_")
    }


def test_error_figure_draws_each_family_beside_the_best_baseline_in_fixed_styles(
    tmp_path: Path, figures: list[Any]
) -> None:
    logs = [_log(n, 0.001 * (i + 1)) for i, n in enumerate(names())]
    logs.append(_log("x", 0.003))  # a user's controller that flies exactly as dob
    assert compare.plot_errors(logs, tmp_path / "errors.png").stat().st_size > 10_000
    (fig,) = figures
    panels = {ax.get_title(loc="left"): _lines(ax) for ax in fig.axes}
    assert list(panels) == ["baselines", "PINN learners, beside dob", "PINN + observer, beside dob",
                            "other controllers, beside dob"]  # fmt: skip
    want = {n: _drawn(n) for n in [*names(), "x"]}
    for title, lines in panels.items():
        assert lines == {n: want[n] for n in lines}, title  # every line in its own style
        assert len(set(lines.values())) == len(lines), title
    assert set(panels["PINN + observer, beside dob"]) == {"pinn-online-dob", "pinn-offline-dob",
                                                          "dob"}  # fmt: skip
    assert set().union(*panels.values()) == {*names(), "x"}
    # A line on another hides it: its legend entry says so, and only there.
    rmse = {log.controller: f"{compare._rmse_cm(log):.2f}" for log in logs}
    legend = [t.get_text() for t in fig.axes[3].get_legend().get_texts()]
    assert legend == [f"dob ({rmse['dob']} cm)", f"x ({rmse['x']} cm), on dob"]
    others = [t.get_text() for ax in fig.axes[:3] for t in ax.get_legend().get_texts()]
    assert len(others) == 11 + 2 and not any(", on " in t for t in others)


def test_paths_and_step_times_in_each_controllers_style(tmp_path: Path, figures: list[Any]) -> None:
    logs = [_log(n, 0.001 * (i + 1)) for i, n in enumerate(names())]
    compare.plot_paths(logs, tmp_path / "paths.png")
    compare.plot_step_times(logs, tmp_path / "steps.png")
    paths, steps = figures
    drawn = [ax for ax in paths.axes if ax.get_lines()]
    assert [ax.get_title().split(":")[0] for ax in drawn] == [
        m for f in FAMILIES for m in f.members
    ]
    for ax in drawn:
        name = ax.get_title().split(":")[0]
        flown = ax.get_lines()[-1]
        assert (to_hex(flown.get_color()), flown.get_linestyle()) == (
            to_hex(style(name).color), style(name).linestyle
        )  # fmt: skip
    (ax,) = steps.axes
    ticks = [t.get_text() for t in ax.get_xticklabels()]
    assert ticks == [m for f in FAMILIES for m in f.members]
    boxes = [p for p in ax.patches if p.get_facecolor()[3] > 0]
    assert [to_hex(b.get_edgecolor()) for b in boxes] == [to_hex(style(n).color) for n in ticks]


def test_sweep_report_draws_variants_in_their_controllers_colours(
    tmp_path: Path, figures: list[Any]
) -> None:
    rows = [{"scenario": "A", "variant": v, "controller": v.split()[0], "seed": s,
             "pos_rmse_m": 0.01 * (1 + i) + 0.001 * s, "status": "ok", "crashed": False}
            for i, v in enumerate(["pinn-online", "dob", "dob observer.gain=0.5", "pid"])
            for s in range(3)]  # fmt: skip
    runs = pd.DataFrame(rows)
    groups = sweep_report.group_stats(runs, sweep_report.METRIC)
    ok = sweep_report.ok_mask(runs, sweep_report.METRIC)
    sweep_report.plot_rmse(runs, ok, groups, tmp_path / "rmse.png")
    (fig,) = figures
    (ax,) = fig.axes
    ticks = [t.get_text() for t in ax.get_xticklabels()]
    assert ticks == ["pid", "dob", "dob observer.gain=0.5", "pinn-online"]  # by family
    points = [line for line in ax.get_lines() if line.get_marker() == "o"]
    assert [to_hex(p.get_color()) for p in points] == [to_hex(style(v).color) for v in ticks]
