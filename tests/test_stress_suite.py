"""Scenario files that start from another (``base``), and the shipped stress suite."""

from __future__ import annotations

from pathlib import Path

import pytest

from mpc_pinn.errors import ConfigError
from mpc_pinn.world.catalog import expand_suites, shipped_scenarios, suite_scenarios
from mpc_pinn.world.scenario import load_scenario


def _write(folder: Path, name: str, text: str) -> Path:
    path = folder / f"{name}.toml"
    path.write_text(text, encoding="utf-8")
    return path


def test_a_base_is_merged_table_by_table_and_its_arrays_replaced(tmp_path: Path) -> None:
    _write(
        tmp_path,
        "parent",
        "duration_s = 7.0\n[sim]\nmotor_tau_s = 0.05\ncommand_delay_steps = 2\n"
        '[[events]]\nat_s = 1.0\nkind = "motor"\nmotor = 1\nthrust_factor = 0.9\n',
    )
    child = _write(
        tmp_path,
        "child",
        'base = "parent.toml"\n[sim]\ncommand_delay_steps = 5\n'
        '[[events]]\nat_s = 2.0\nkind = "motor"\nmotor = 0\nthrust_factor = 0.7\n',
    )
    sc = load_scenario(child)
    assert sc.name == "child" and sc.duration_s == 7.0
    assert (sc.sim.motor_tau_s, sc.sim.command_delay_steps) == (0.05, 5)
    assert [(e.at_s, e.motor) for e in sc.events] == [(2.0, 0)]  # replaced, not appended


def test_a_base_may_be_a_shipped_name_and_is_followed_through_its_own_base(tmp_path: Path) -> None:
    mid = _write(tmp_path, "mid", 'base = "square_real"\n[model]\ncommand_delay_s = 0.0125\n')
    top = _write(tmp_path, "top", f'base = "{mid.name}"\n[sim]\ncommand_delay_steps = 3\n')
    sc, real = load_scenario(top), load_scenario("square_real")
    assert sc.model.command_delay_s == 0.0125 and sc.sim.command_delay_steps == 3
    assert sc.model.motor_tau_s == real.model.motor_tau_s  # the rest from square_real
    assert sc.plant == real.plant and sc.controller == real.controller


def test_a_base_that_leads_back_or_does_not_exist_is_refused(tmp_path: Path) -> None:
    _write(tmp_path, "a", 'base = "b.toml"\n')
    _write(tmp_path, "b", 'base = "a.toml"\n')
    with pytest.raises(ConfigError, match="leads back to itself"):
        load_scenario(tmp_path / "a.toml")
    bad = _write(tmp_path, "c", 'base = "no_such_scenario"\n')
    with pytest.raises(ConfigError, match="base 'no_such_scenario'"):
        load_scenario(bad)
    wrong = _write(tmp_path, "d", "base = 3\n")
    with pytest.raises(ConfigError, match="'base' must be a scenario name or file, got 3"):
        load_scenario(wrong)


def test_the_stress_suite_changes_only_what_its_names_say() -> None:
    names = list(suite_scenarios("stress"))
    assert expand_suites(["square_real", "stress"]) == ["square_real", *names]
    assert not set(names) & set(shipped_scenarios())  # not flown by every shipped-suite test
    h = 1.0 / 240.0
    for name in names:
        sc = load_scenario(name)
        base = load_scenario("square_real" if name.startswith("square") else "lemniscate_real")
        assert sc.trajectory == base.trajectory and sc.wind == base.wind and sc.plant == base.plant
        delay = {"delay1": 5, "delay2": 10}.get(name.split("_")[1], base.sim.command_delay_steps)
        assert sc.sim.command_delay_steps == delay, name
        told = delay * h if name.endswith("_told") else 0.0
        assert sc.model.command_delay_s == pytest.approx(told, abs=1e-6), name
        tau = {"tau_half": 0.0225, "tau_double": 0.090}
        assert sc.sim.motor_tau_s == next((v for k, v in tau.items() if k in name), 0.060), name
        assert sc.model.motor_tau_s == base.model.motor_tau_s
        assert len(sc.events) == (1 if "motor_loss" in name else 0), name
        substeps = 8 if name.endswith("_fine") else base.sim.integrator_substeps
        assert sc.sim.integrator_substeps == substeps, name
