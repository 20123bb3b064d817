"""The world's extension points: a new trajectory kind and a new wind model, by name in a file."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import ClassVar

import numpy as np
import pytest

from mpc_pinn.control.pid import PIDController
from mpc_pinn.errors import ConfigError, InputError
from mpc_pinn.experiments.metrics import summarize
from mpc_pinn.experiments.provenance import jsonable, provenance
from mpc_pinn.experiments.runner import run
from mpc_pinn.experiments.sweep import expand_grid, sweep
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


def _bob_cell() -> type[Trajectory]:
    """A notebook cell defining the class: each run makes a new class of one definition."""

    class Rerun(Bob):
        name: ClassVar[str] = "test_bob"

    return Rerun


def test_the_same_definition_registers_again_but_another_needs_replace() -> None:
    first, second = _bob_cell(), _bob_cell()
    assert first is not second
    register_trajectory(first, replace=True)  # takes the name from Bob
    register_trajectory(second)  # the cell run again
    assert TRAJECTORIES["test_bob"] is second

    class Other(Bob):
        name: ClassVar[str] = "test_bob"

    with pytest.raises(ConfigError, match=r"'test_bob' is taken by .*Rerun.*replace=True"):
        register_trajectory(Other)
    assert TRAJECTORIES["test_bob"] is second
    register_trajectory(Other, replace=True)
    assert TRAJECTORIES["test_bob"] is Other

    class MyCircle(Bob):
        name: ClassVar[str] = "circle"

    with pytest.raises(ConfigError, match="'circle' is a built-in"):
        register_trajectory(MyCircle, replace=True)
    assert TRAJECTORIES["circle"] is Circle


def test_a_registered_trajectory_that_fails_is_refused_naming_the_file() -> None:
    class Fussy(Bob):
        name: ClassVar[str] = "test_fussy"

        def __init__(self, radius: float) -> None:
            if radius < 0:
                raise ValueError("radius must be >= 0")
            super().__init__()

    class Misshapen(Bob):
        name: ClassVar[str] = "test_misshapen"

        def _translation(self, t: np.ndarray) -> tuple[np.ndarray, ...]:
            return tuple(np.zeros((t.size, 2)) for _ in range(5))

    register_trajectory(Fussy)
    register_trajectory(Misshapen)
    try:
        cases = [
            ({"kind": "test_fussy"}, "TypeError.*radius"),  # a required argument missing
            ({"kind": "test_fussy", "radius": -1.0}, "ValueError: radius must be >= 0"),
            ({"kind": "test_misshapen"}, r"flat\(t = \[0.0\]\) failed.*shape"),
        ]
        for table, match in cases:
            with pytest.raises(ConfigError, match=match) as err:
                scenario_from_dict({"trajectory": table}, source="mine.toml")
            assert "mine.toml" in str(err.value) and table["kind"] in str(err.value)
    finally:
        for name in ("test_fussy", "test_misshapen"):
            trajectories._KINDS.pop(name, None)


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


def test_register_wind_model_refuses_a_bad_name_or_factory_or_a_taken_name() -> None:
    with pytest.raises(ConfigError, match="identifier"):
        register_wind_model("my breeze", Breeze)
    with pytest.raises(ConfigError, match="callable"):
        register_wind_model("breeze2", 3.0)  # type: ignore[arg-type]
    assert "breeze2" not in WIND_MODELS
    register_wind_model("test_breeze", Breeze)  # the same definition again
    with pytest.raises(ConfigError, match=r"'test_breeze' is taken by .*Breeze"):
        register_wind_model("test_breeze", Broken)
    assert WIND_MODELS["test_breeze"] is Breeze


def test_a_wind_model_without_arguments_refuses_any_key() -> None:
    register_wind_model("test_calm", lambda: Breeze(0.0))
    try:
        with pytest.raises(ConfigError, match=r"unknown argument 'speed'.*valid: none"):
            scenario_from_dict({"wind": {"models": [{"kind": "test_calm", "speed": 1.0}]}})
    finally:
        wind._MODELS.pop("test_calm", None)


def test_an_added_model_leaves_the_shipped_wind_as_it_was() -> None:
    # The model's generator is spawned after the others': square_wind's turbulence is the same.
    base = load_scenario("square_wind")
    calm = {"kind": "test_breeze", "speed": 0.0}
    raw = {"wind": {"steady": list(base.wind.steady), "dryden": {"w20": 3.0}, "models": [calm]}}
    added = scenario_from_dict(raw | {"name": "square_wind_plus"})
    t = np.arange(0, 2.0, 1 / 240)
    winds = []
    for sc in (base, added):
        w, _, _ = sc.build_disturbances()
        w.reset(np.random.default_rng(7))
        winds.append(np.array([w.velocity(ti) for ti in t]))
    np.testing.assert_array_equal(winds[0], winds[1])
    assert np.ptp(winds[0][:, 0]) > 0.1  # the turbulence is there to compare


def test_a_registered_kind_flies_in_a_sweep_in_this_process(tmp_path: Path) -> None:
    path = tmp_path / "bob.toml"
    path.write_text(
        'duration_s = 0.5\nmetric_start_s = 0.0\n[trajectory]\nkind = "test_bob"\n'
        '[[wind.models]]\nkind = "test_breeze"\nspeed = 1.5\n'
    )
    tasks = expand_grid([str(path)], ["pid"], [1])
    rows = sweep(tasks, tmp_path / "out", workers=0)
    assert list(rows["status"]) == ["ok"], rows.get("error")
    log = run(load_scenario(path).with_overrides(seed=1), PIDController)
    assert rows["pos_rmse_m"].iloc[0] == pytest.approx(summarize(log)["pos_rmse_m"], rel=1e-9)
    # The provenance records the added kinds and their options, as plain JSON.
    record = jsonable(provenance(scenario=load_scenario(path)))
    assert record["scenario"]["wind"]["models"] == [
        {"kind": "test_breeze", "options": {"speed": 1.5}}
    ]
    assert record["scenario"]["trajectory"]["kind"] == "test_bob"
