"""Scenario files: the shipped ones load and build; bad files are refused by key and file."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest

from mpc_pinn.errors import ConfigError
from mpc_pinn.vehicle.params import CRAZYFLIE
from mpc_pinn.vehicle.state import make_state
from mpc_pinn.world.forces import LinearDrag, RotorDrag
from mpc_pinn.world.plant import MassEvent, PlantConfig
from mpc_pinn.world.scenario import WindEvent, load_scenario, shipped_scenarios

SHIPPED = list(shipped_scenarios())


def test_required_scenarios_are_shipped() -> None:
    required = {
        "square_wind",
        "lemniscate_wind",
        "paper_gaussian",
        "square_calm",
        "lemniscate_calm",
    }
    assert required <= set(SHIPPED)


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_scenario_builds(name: str) -> None:
    sc = load_scenario(name)
    written = tomllib.loads(Path(sc.source).read_text())  # what the file says, read apart
    assert sc.name == name and sc.duration_s == written.get("duration_s", 20.0)
    assert sc.seed == written.get("seed", 0)
    sim = sc.build_sim()
    try:
        traj = sc.build_trajectory()
        assert traj.name == written["trajectory"]["kind"]
        assert traj.flat(0.0).pos.shape == (1, 3)
    finally:
        sim.close()


def test_wind_scenarios_have_turbulent_steady_wind() -> None:
    sc = load_scenario("square_wind")
    assert np.linalg.norm(sc.wind.steady) >= 2.0 and sc.wind.dryden is not None
    sim = sc.build_sim()
    try:
        sim.wind.reset(np.random.default_rng(0))
        v = np.array([sim.wind.velocity(k / 240) for k in range(2400)])
        assert np.std(v[:, 2]) > 0.05  # turbulence present
        assert np.linalg.norm(v.mean(axis=0)[:2]) > 2.0
    finally:
        sim.close()
    paper = load_scenario("paper_gaussian")
    assert paper.force is not None and paper.force.sigma_n == pytest.approx(0.006)
    assert paper.sim.pybullet_damping and not paper.drag.enabled


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        ("duraton_s = 10.0\n", "duraton_s"),
        ("[wind]\nstedy = [1.0, 0.0, 0.0]\n", "wind.stedy"),
        ("[wind]\nsteady = [1.0, 0.0]\n", "wind.steady"),
        ("[wind]\nsteady = [1.0, 'a', 0.0]\n", "wind.steady[1]"),
        ("duration_s = -1.0\n", "duration_s"),
        ("seed = 1.5\n", "seed"),
        ("[sim]\ncontrol_hz = 50.0\n", "integer multiple"),
        ("[trajectory]\nkind = 'spiral'\n", "spiral"),
        ("[trajectory]\nkind = 'square'\nsped = 0.5\n", "sped"),
        ("[drag]\nenabled = 1\n", "drag.enabled"),
        ("[wind.dryden]\nw20 = 3.0\nsigma = [1.0, 1.0, 1.0]\n", "not both"),
        ("[[wind.gusts]]\nstart_s = 1.0\n", "wind.gusts"),
        ("duration_s = \n", "not valid TOML"),
        ("[drag]\ncoeffs = [-1.0, 0.0, 0.0]\n", "[drag]"),
        ("[force]\nsigma_n = -1.0\n", "[force]"),
        ("[wind.dryden]\nw20 = -3.0\n", "[wind.dryden]"),
        (
            "[[wind.gusts]]\nstart_s = 1.0\nduration_s = -1.0\namplitude = [1.0, 0.0, 0.0]\n",
            "gusts",
        ),
        ("seed = -1\n", "seed"),
        ("duration_s = 0.001\n", "duration_s"),
        ("[model]\nmas = 0.03\n", "model.mas"),
        ("[model]\nmass = -0.03\n", "mass"),
        ("[model]\nmotor_tau_s = 'fast'\n", "model.motor_tau_s"),
        ("[plant]\nmass_factr = 1.1\n", "plant.mass_factr"),
        ("[plant]\nmass_factor = -1.1\n", "mass_factor"),
        ("[plant]\nmass_factor = 3.0\n", "[plant]"),  # too heavy to hover
        ("[plant]\ninertia_factor = [1.0, 1.0]\n", "plant.inertia_factor"),
        ("[plant]\ninertia_factor = 0.0\n", "inertia_factor"),
        ("[plant]\nmotor_gains = [1.0, 1.0, 1.0]\n", "plant.motor_gains"),
        ("[plant]\nmotor_gain_spread = 1.5\n", "motor_gain_spread"),
        ("[plant]\ncom_offset_m = 0.01\n", "plant.com_offset_m"),
        ("[drag]\nkind = 'cubic'\n", "cubic"),
        ("[drag]\nkind = 'rotor'\nquadratic = 0.1\n", "rotor_coeffs"),
        ("[drag]\nkind = 'rotor'\nrotor_coeffs = [1e-7, -1e-7, 1e-7]\n", "[drag]"),
        ("[ground_effect]\nenabled = 1\n", "ground_effect.enabled"),
        ("[ground_effect]\ncoeff = 1.0\n", "ground_effect.coeff"),
        ("[battery]\nduration_s = 0.0\n", "duration_s"),
        ("[battery]\ngain_end = -1.0\n", "gain_end"),
        ("[battery]\nshap = 2.0\n", "battery.shap"),
        ("[sim]\nthrust_rate_limit = -1.0\n", "thrust_rate_limit"),
        ("[sim]\ncommand_delay_steps = 1.5\n", "sim.command_delay_steps"),
        ("[sim]\ncommand_delay_steps = -2\n", "command_delay_steps"),
        ("events = 3\n", "events"),
        ("[[events]]\nat_s = 1.0\nkind = 'teleport'\n", "events[0].kind"),
        ("[[events]]\nat_s = 1.0\nmass_factor = 1.1\n", "events[0].kind"),
        (
            "[[events]]\nat_s = 1.0\nkind = 'mass'\nmass_factor = 1.1\n"
            "[[events]]\nat_s = 2.0\nkind = 'mass'\n",
            "events[1]",
        ),
        (
            "[[events]]\nat_s = 1.0\nkind = 'mass'\nmass_factor = 1.1\nsteady = [1, 0, 0]\n",
            "events[0].steady",
        ),
        ("[[events]]\nat_s = -1.0\nkind = 'mass'\nmass_factor = 1.1\n", "at_s"),
        ("[[events]]\nat_s = 1.0\nkind = 'mass'\nmass_factor = 0.0\n", "events[0]"),
        ("[[events]]\nat_s = 1.0\nkind = 'wind'\nsteady = [1.0, 0.0]\n", "events[0].steady"),
        ("[[events]]\nkind = 'wind'\nsteady = [1.0, 0.0, 0.0]\n", "at_s"),
    ],
)
def test_bad_scenario_is_refused_naming_key_and_file(
    tmp_path: Path, text: str, fragment: str
) -> None:
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as err:
        load_scenario(path)  # refused at load, before any simulator is built
    assert fragment in str(err.value)
    assert str(path) in str(err.value)


def test_unknown_scenario_name_lists_shipped_ones() -> None:
    with pytest.raises(ConfigError, match="square_wind"):
        load_scenario("no_such_scenario")


PLANT_TOML = """
duration_s = 5.0
[model]
motor_tau_s = 0.045
[plant]
mass_factor = 1.1
inertia_factor = 1.2
motor_gains = [1.0, 0.97, 1.0, 1.02]
com_offset_m = [0.001, 0.0, 0.0]
[drag]
kind = "rotor"
[ground_effect]
enabled = true
[battery]
gain_end = 0.9
duration_s = 60.0
[sim]
motor_tau_s = 0.03
thrust_rate_limit = 5.0
command_delay_steps = 2
[[events]]
at_s = 3.0
kind = "mass"
mass_factor = 1.15
[[events]]
at_s = 1.0
kind = "wind"
steady = [0.0, 2.0, 0.0]
"""


def test_plant_and_model_tables_load_and_stay_apart(tmp_path: Path) -> None:
    sc = load_scenario(write(tmp_path, PLANT_TOML))
    nominal, plant = sc.nominal_params(), sc.plant_params()
    assert nominal.motor_tau_s == 0.045 and nominal.mass == CRAZYFLIE.mass
    assert plant is not nominal
    assert plant.mass == pytest.approx(1.1 * CRAZYFLIE.mass)
    np.testing.assert_allclose(plant.inertia, 1.2 * np.array(CRAZYFLIE.inertia))
    assert sc.plant == PlantConfig(
        mass_factor=1.1,
        inertia_factor=(1.2, 1.2, 1.2),
        motor_gains=(1.0, 0.97, 1.0, 1.02),
        com_offset_m=(0.001, 0.0, 0.0),
    )
    assert sc.sim.motor_tau_s == 0.03 and sc.sim.thrust_rate_limit == 5.0
    assert sc.sim.command_delay_steps == 2
    assert sc.ground_effect.enabled and sc.battery.gain_end == 0.9
    assert sc.events == (MassEvent(3.0, 1.15), WindEvent(1.0, (0.0, 2.0, 0.0)))
    sim = sc.build_sim()
    try:
        # The plant is built from the plant parameters; the controllers' object is unchanged.
        assert sim.params.mass == pytest.approx(1.1 * CRAZYFLIE.mass)
        assert sim.params is not nominal and sc.nominal_params().mass == CRAZYFLIE.mass
        assert sim.ground_effect and sim.battery is sc.battery
        assert sim.plant_events == (MassEvent(3.0, 1.15),)
        assert isinstance(sim.drag, RotorDrag) and sim.drag.kf == plant.kf
        sim.reset(0, make_state(pos=[0, 0, 1]))
        np.testing.assert_array_equal(sim.motor_gains, [1.0, 0.97, 1.0, 1.02])
    finally:
        sim.close()
    # The default scenario: the plant is the nominal vehicle, with today's linear drag.
    default = load_scenario("square_calm")
    assert default.plant_params() == default.nominal_params() == CRAZYFLIE
    _, drag, _ = default.build_disturbances()
    assert isinstance(drag, LinearDrag)


def test_wind_event_steps_the_steady_wind_at_its_time(tmp_path: Path) -> None:
    base = "[wind]\nsteady = [1.0, 0.0, 0.0]\n[wind.dryden]\nw20 = 3.0\n"
    event = "[[events]]\nat_s = 0.5\nkind = 'wind'\nsteady = [0.0, 2.0, 0.0]\n"
    with_event = load_scenario(write(tmp_path, base + event))
    plain = load_scenario(write(tmp_path, base))
    winds = []
    for sc in (with_event, plain):
        sim = sc.build_sim()
        try:
            sim.reset(3, make_state(pos=[0, 0, 1]))
            winds.append(
                np.array([sim.step(CRAZYFLIE.hover_input())[1].wind_velocity for _ in range(30)])
            )
        finally:
            sim.close()
    # Same turbulence; the steady part steps from (1, 0, 0) to (0, 2, 0) at control step 24.
    diff = winds[0] - winds[1]
    np.testing.assert_allclose(diff[:24], 0.0, atol=1e-15)
    np.testing.assert_allclose(diff[24:], np.broadcast_to([-1.0, 2.0, 0.0], (6, 3)), atol=1e-12)
    # From still air too: the scheduled wind goes last, the turbulence keeps its stream.
    calm = "[wind.dryden]\nsigma = [0.3, 0.3, 0.3]\nlength_scale = [5.0, 5.0, 5.0]\n"
    a, _, _ = load_scenario(write(tmp_path, calm + event)).build_disturbances()
    b, _, _ = load_scenario(write(tmp_path, calm)).build_disturbances()
    a.reset(np.random.default_rng(1))
    b.reset(np.random.default_rng(1))
    for t in (0.0, 0.25, 0.75):
        step = (0.0, 2.0, 0.0) if t > 0.5 else (0.0, 0.0, 0.0)
        np.testing.assert_allclose(a.velocity(t) - b.velocity(t), step, atol=1e-15)
