"""The world's extension points: a new trajectory kind and a new wind model, by name in a file."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import ClassVar

import numpy as np
import pytest

from mpc_pinn.control.pid import PIDController
from mpc_pinn.errors import ConfigError, InputError
from mpc_pinn.experiments.runner import run
from mpc_pinn.world import trajectories, wind
from mpc_pinn.world.scenario import load_scenario, scenario_from_dict
from mpc_pinn.world.trajectories import (
    TRAJECTORIES,
    Circle,
    Trajectory,
    make_trajectory,
    register_trajectory,
)
from mpc_pinn.world.wind import WIND_MODELS, register_wind_model


class Bob(Trajectory):
    """Hover at (x0, 0, 1) m, bobbing up and down: z = 1 + h sin(ω t)."""

    name: ClassVar[str] = "test_bob"

    def __init__(self, x0: float = 0.0, height: float = 0.1, period_s: float = 4.0) -> None:
        self.x0, self.height, self.period_s = x0, height, period_s

    def _translation(self, t: np.ndarray) -> tuple[np.ndarray, ...]:
        w = 2 * np.pi / self.period_s
        out = [np.zeros((t.size, 3)) for _ in range(5)]
        out[0][:, 0] = self.x0
        out[0][:, 2] = 1.0 + self.height * np.sin(w * t)
        for k in range(1, 5):  # d^k/dt^k sin(wt) = w^k sin(wt + k pi/2)
            out[k][:, 2] = self.height * w**k * np.sin(w * t + k * np.pi / 2)
        return tuple(out)


class Breeze:
    """A steady wind of ``speed`` m/s along +x whose direction wobbles by a seeded phase."""

    def __init__(self, speed: float = 1.0) -> None:
        if speed < 0:
            raise ConfigError(f"Breeze speed must be >= 0 m/s, got {speed!r}")
        self.speed, self.phase = speed, 0.0

    def reset(self, rng: np.random.Generator) -> None:
        self.phase = float(rng.uniform(0, 2 * np.pi))

    def velocity(self, t: float) -> np.ndarray:
        a = 0.1 * np.sin(self.phase + t)
        return self.speed * np.array([np.cos(a), np.sin(a), 0.0])


class Broken(Breeze):
    def velocity(self, t: float) -> np.ndarray:
        return np.array([np.nan, 0.0, 0.0]) if t > 0.5 else super().velocity(t)


@pytest.fixture(autouse=True)
def registered() -> Iterator[None]:
    register_trajectory(Bob)
    register_wind_model("test_breeze", Breeze)
    register_wind_model("test_broken", Broken)
    yield
    # The registries are the process's: leave them as the other tests expect them.
    trajectories._KINDS.pop("test_bob", None)
    for name in ("test_breeze", "test_broken"):
        wind._MODELS.pop(name, None)


def test_a_registered_trajectory_is_a_kind_with_its_keyword_arguments() -> None:
    assert TRAJECTORIES["test_bob"] is Bob
    traj = make_trajectory("test_bob", x0=0.5, height=0.2)
    flat = traj.flat(np.array([0.0, 1.0]))  # a quarter period: the top
    np.testing.assert_allclose(flat.pos[1], [0.5, 0.0, 1.2])
    np.testing.assert_allclose(flat.vel[1], [0.0, 0.0, 0.0], atol=1e-12)
    with pytest.raises(ConfigError, match=r"'heigth'.*valid: x0, height, period_s"):
        make_trajectory("test_bob", heigth=0.2)


def test_registering_again_replaces_but_a_built_in_name_is_refused() -> None:
    class Bob2(Bob):
        name: ClassVar[str] = "test_bob"

    register_trajectory(Bob2)  # a rerun notebook cell
    assert TRAJECTORIES["test_bob"] is Bob2

    class MyCircle(Bob):
        name: ClassVar[str] = "circle"

    with pytest.raises(ConfigError, match="'circle' is a built-in"):
        register_trajectory(MyCircle)
    assert TRAJECTORIES["circle"] is Circle


@pytest.mark.parametrize(
    ("bad", "match"),
    [
        (dict, "concrete subclass of Trajectory"),
        (Trajectory, "concrete subclass"),  # abstract: no _translation
        (type("Nameless", (Bob,), {"name": None}), "own class attribute name"),
        (type("Inherits", (Bob,), {}), "own class attribute name"),  # Bob's name is Bob's
    ],
)
def test_register_trajectory_refuses_what_cannot_be_a_kind(bad: type, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        register_trajectory(bad)


def test_a_scenario_file_flies_the_new_kinds(tmp_path: Path) -> None:
    path = tmp_path / "bob_breeze.toml"
    path.write_text(
        'duration_s = 1.0\nmetric_start_s = 0.0\nseed = 3\n[trajectory]\nkind = "test_bob"\n'
        'height = 0.05\n[wind]\nsteady = [0.0, 0.5, 0.0]\n[[wind.models]]\nkind = "test_breeze"'
        "\nspeed = 2.0\n"
    )
    sc = load_scenario(path)
    assert sc.wind.models[0].kind == "test_breeze" and sc.wind.models[0].options == {"speed": 2.0}
    log = run(sc, PIDController)
    assert not log.crashed
    # The log's wind is the steady part plus the model, drawn from the scenario's seed.
    speed = np.linalg.norm(log.wind_velocity - [0.0, 0.5, 0.0], axis=1)
    np.testing.assert_allclose(speed, 2.0, rtol=1e-12)
    np.testing.assert_allclose(log.x_ref[:, 2], 1.0 + 0.05 * np.sin(np.pi / 2 * log.t), atol=1e-12)
    again = run(sc, PIDController)
    np.testing.assert_array_equal(log.wind_velocity, again.wind_velocity)
    other = run(sc.with_overrides(seed=4), PIDController)
    assert not np.allclose(log.wind_velocity, other.wind_velocity)  # the seed moves the phase


@pytest.mark.parametrize(
    ("models", "match"),
    [
        ([{"kind": "test_breez"}], r"\[\[wind.models\]\] #1 \('test_breez'\) unknown wind model"),
        ([{"kind": "test_breeze", "sped": 1.0}], "unknown argument 'sped'.*valid: speed"),
        ([{"kind": "test_breeze", "speed": -1.0}], "Breeze speed must be >= 0"),
        ([{"speed": 1.0}], "needs kind = 'NAME'"),
        ({"kind": "test_breeze"}, "array of tables"),
    ],
)
def test_a_bad_wind_model_table_is_refused_naming_the_file(models: object, match: str) -> None:
    with pytest.raises(ConfigError, match=match) as err:
        scenario_from_dict({"wind": {"models": models}}, source="mine.toml")
    assert "mine.toml" in str(err.value)


def test_a_wind_model_that_gives_nan_stops_the_run_naming_it() -> None:
    sc = scenario_from_dict(
        {"duration_s": 1.0, "metric_start_s": 0.0, "wind": {"models": [{"kind": "test_broken"}]}}
    )
    with pytest.raises(InputError, match="wind model 'test_broken' gave velocity"):
        run(sc, PIDController)


def test_register_wind_model_refuses_a_bad_name_or_factory() -> None:
    with pytest.raises(ConfigError, match="identifier"):
        register_wind_model("my breeze", Breeze)
    with pytest.raises(ConfigError, match="callable"):
        register_wind_model("breeze2", 3.0)  # type: ignore[arg-type]
    assert "breeze2" not in WIND_MODELS
