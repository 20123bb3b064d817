"""The vehicle the user configures, not the checkpoint's, is the PINN-MPC's physics (issue 25).

A checkpoint carries the parameters it was trained for; the controller flies the scenario's
``[model]``. With ``[model] mass = 0.03`` the shipped residual checkpoint (trained for 0.027 kg)
must predict the configured vehicle's hover plus only its small learned correction; it
predicted +1.1 m/s² at the configured hover thrust when its physics was the checkpoint's.
"""

from __future__ import annotations

import dataclasses
import logging
import tomllib
from typing import Any

import numpy as np
import pytest

import mpc_pinn as mp
from mpc_pinn.control.mpc import MPCController, rigid_params
from mpc_pinn.control.prediction import NominalModel
from mpc_pinn.errors import ConfigError
from mpc_pinn.experiments.registry import make_controller, resolve_settings
from mpc_pinn.learning.checkpoint import load_checkpoint, shipped_checkpoint
from mpc_pinn.learning.pinn_mpc import LearnedModel
from mpc_pinn.world.scenario import Scenario, resolve_scenario_path, scenario_from_dict

#: The configured vehicle's mass, kg (the shipped checkpoints were trained for 0.027 kg).
MASS = 0.03


def scenario(mass: float = MASS, **model: Any) -> Scenario:
    """``square_real`` read from its TOML with ``[model] mass = mass`` (and ``model``'s keys).

    ``square_real``'s ``[model]`` also tells a motor lag of 45 ms, which the checkpoints (0 s)
    do not have: it must not count as a difference.
    """
    path = resolve_scenario_path("square_real")
    data = tomllib.loads(path.read_text(encoding="utf-8"))
    data["model"] = {**data.get("model", {}), "mass": mass, **model}
    return scenario_from_dict(data, source=f"{path} ([model] mass = {mass})")


def build(name: str, sc: Scenario, **overrides: Any) -> MPCController:
    settings = resolve_settings(name, sc, overrides)
    return make_controller(name, sc.build_trajectory(), sc.nominal_params(), sc.sim.dt, settings)


def hover_state() -> np.ndarray:
    x = np.zeros(13)
    x[2], x[3] = 1.0, 1.0  # 1 m up, level, at rest
    return x


def vertical_acceleration(model: Any, params: Any, dt: float) -> float:
    """One step's mean vertical acceleration (m/s²) at hover with ``params``' hover thrust."""
    x = hover_state()
    return float((model.step(x, np.full(4, params.hover_thrust))[9] - x[9]) / dt)


def test_the_pinn_predicts_the_configured_vehicles_hover_plus_its_learned_correction() -> None:
    sc = scenario()
    params, dt = sc.nominal_params(), sc.sim.dt
    assert params.hover_thrust == pytest.approx(MASS * 9.8 / 4)
    controller = build("pinn-offline", sc)
    try:
        pinn = controller.learned.pinn
        x, u = hover_state(), np.full(4, params.hover_thrust)
        configured = NominalModel(rigid_params(params), dt, "plant", 5, jit=False)
        trained = NominalModel(load_checkpoint(shipped_checkpoint("residual"))[0].params, dt,
                               "plant", 5, jit=False)  # fmt: skip
        # The old physics (the checkpoint's 0.027 kg) climbs at the told hover thrust.
        assert vertical_acceleration(trained, params, dt) > 1.0
        assert abs(vertical_acceleration(configured, params, dt)) < 1e-9
        # The PINN: the configured vehicle's hover, plus the network's correction only.
        assert abs(vertical_acceleration(pinn, params, dt)) < 0.01
        out = pinn._output_of(x[None], u[None])[0]
        np.testing.assert_allclose(
            pinn.step(x, u) - configured.step(x, u), pinn.net.output_map().numpy() @ out,
            rtol=0, atol=1e-12,
        )  # fmt: skip
        assert np.abs(out[7:10]).max() < 0.01  # the shipped correction at hover is small
        # The estimator's correction is that change too, not the vehicles' difference.
        accel, _ = controller.learned.correction(x, u)
        assert np.abs(accel).max() < 0.01
    finally:
        controller.close()


def test_the_learner_learns_against_the_configured_vehicle() -> None:
    """One source of truth: the learner's nominal model and physics loss use the same vehicle."""
    controller = build("pinn-online", scenario())
    try:
        core = controller.learned.learner.core  # the emulated learner's OnlineLearner
        for params in (core.net.params, core._train.params, core._nominal.params):
            assert params == rigid_params(controller.params)
        assert controller.learned.pinn.nominal.params == rigid_params(controller.params)
    finally:
        controller.close()


def test_a_full_network_trained_for_another_vehicle_is_refused_naming_the_parameter() -> None:
    full = {"pinn.checkpoint": str(shipped_checkpoint("full")), "pinn.jacobian": "network"}
    with pytest.raises(ConfigError, match=r"'full'.*mass 0\.027 \(checkpoint\) vs 0\.03"):
        build("pinn-offline", scenario(), **full)
    # The motor lag is no part of the rigid body: the default mass flies the full network.
    build("pinn-offline", scenario(0.027), **full).close()


def test_a_residual_network_is_refused_where_the_vehicle_hovers_outside_its_thrusts() -> None:
    with pytest.raises(ConfigError, match=r"mass 0\.027 \(checkpoint\) vs 0\.05.*standard dev"):
        build("pinn-offline", scenario(0.05))


def test_another_period_or_substeps_is_refused_for_any_structure() -> None:
    sc = scenario()
    with pytest.raises(ConfigError, match="model_substeps = 4"):
        build("pinn-offline", sc, **{"mpc.model_substeps": 4})
    fast = dataclasses.replace(sc, sim=dataclasses.replace(sc.sim, control_hz=60.0))
    with pytest.raises(ConfigError, match="control period"):
        build("pinn-offline", fast)


def test_a_difference_is_logged_once_and_the_default_vehicle_has_none(caplog) -> None:
    with caplog.at_level(logging.INFO, logger="mpc_pinn.learning.pinn_mpc"):
        build("pinn-offline", scenario()).close()
        said = [r for r in caplog.records if "another vehicle" in r.getMessage()]
        assert len(said) == 1 and said[0].levelno == logging.INFO
        assert "mass 0.027 (checkpoint) vs 0.03 (configured)" in said[0].getMessage()
        assert "motor_tau_s" not in said[0].getMessage()
        caplog.clear()
        controller = build("pinn-offline", scenario(0.027))
        controller.close()
    assert not [r for r in caplog.records if "another vehicle" in r.getMessage()]
    assert controller.learned.vehicle_differences == {}


def test_a_learned_model_of_another_vehicle_is_refused_by_the_controller() -> None:
    sc = scenario()
    settings = resolve_settings("pinn-offline", sc)
    learned = LearnedModel(settings, sc.sim.dt)  # no params: the checkpoint's vehicle
    with pytest.raises(ConfigError, match=r"another vehicle.*mass 0\.027 vs 0\.03"):
        MPCController(sc.build_trajectory(), sc.nominal_params(), sc.sim.dt, settings,
                      learned=learned, name="pinn-offline")  # fmt: skip


def test_the_flights_provenance_records_the_checkpoints_parameters() -> None:
    log = mp.fly(scenario(), "pinn-offline", duration_s=0.5)
    record = log.provenance["learned_model"]
    assert record["checkpoint"] == "shipped:pinn_offline_residual.pt"
    assert record["structure"] == "residual"
    assert record["checkpoint_params"]["mass"] == 0.027
    assert record["differs"] == {"mass": {"checkpoint": 0.027, "configured": MASS}}
    assert not log.crashed


def test_vehicle_differences_leave_out_the_motor_lag() -> None:
    from mpc_pinn.learning.checkpoint import vehicle_differences

    a = rigid_params(scenario(0.027).nominal_params())
    assert vehicle_differences(a, dataclasses.replace(a, motor_tau_s=0.07)) == {}
    b = dataclasses.replace(a, inertia=(1.5e-5, 1.4e-5, 2.17e-5), thrust_to_weight=2.0)
    assert list(vehicle_differences(a, b)) == ["inertia", "thrust_to_weight"]
