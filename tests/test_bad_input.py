"""Bad input the fuzzing found (tests/test_fuzz.py), one plain case per bug class.

Each is refused with a one-line error naming where it came from and the key or value, before
anything flies; before the fixes each was a traceback from inside the package or a library, a
flight that started anyway, or a default silently taken for a typo.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from mpc_pinn.errors import ConfigError

BIG = 10**400  # a TOML integer Python's reader accepts, beyond a float and 64 bits


@pytest.fixture
def in_tmp(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """Run from ``tmp_path``: a command's fresh ``runs/`` folder lands there, not in the repo."""
    monkeypatch.chdir(tmp_path)
    return tmp_path


def _write(tmp_path: Path, text: str, name: str = "bad.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def _refused(path: Path, fragment: str) -> str:
    from mpc_pinn.world.scenario import load_scenario

    with pytest.raises(ConfigError) as err:
        load_scenario(path)
    msg = str(err.value)
    assert fragment in msg and str(path) in msg and "\n" not in msg, msg
    return msg


def _cli(argv: list[str], capsys: pytest.CaptureFixture[str], fragment: str) -> None:
    """``mpc-pinn ARGV`` exits 2 with one error line holding ``fragment``, and no traceback."""
    from mpc_pinn.cli import main

    assert main([*argv, "-q"]) == 2
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.startswith("mpc-pinn: error:")]
    assert len(lines) == 1 and fragment in lines[0] and "Traceback" not in err, err


# ---------------------------------------------------------------------------------------------
# The key-by-key converter (tables.py)
# ---------------------------------------------------------------------------------------------


def test_a_key_holding_a_newline_is_named_in_one_line(tmp_path: Path) -> None:
    # Was: the key printed raw inside quotes, so the message ran over two lines.
    msg = _refused(_write(tmp_path, '"dura\\ntion_s" = 3.0\n'), "unknown key 'dura\\ntion_s'")
    assert "\n" not in msg
    from mpc_pinn.experiments.registry import check_overrides

    with pytest.raises(ConfigError, match=r"has a setting 'mpc\.hor\\nizon'"):
        check_overrides({"mpc.hor\nizon": 3}, ["nominal"], "--set")


def test_an_integer_beyond_64_bits_is_refused_by_key(tmp_path: Path) -> None:
    # Was: OverflowError (int too large to convert to float) from the converter's finite check.
    _refused(
        _write(tmp_path, f"duration_s = {BIG}\n"),
        "'duration_s' is out of range (TOML integers have 64 bits), got 1000000000…0000 "
        "(401 digits)",
    )
    from mpc_pinn.experiments.registry import resolve_settings
    from mpc_pinn.tables import parse_assignment

    key, value = parse_assignment(f"learner.replay_capacity={BIG}")
    with pytest.raises(ConfigError, match=r"--set: 'learner\.replay_capacity' is out of range"):
        resolve_settings("pinn-online", overrides={key: value})
    from mpc_pinn.learning.config import LearnerConfig

    with pytest.raises(ConfigError, match=r"LearnerConfig\.replay_capacity must be finite"):
        LearnerConfig(replay_capacity=-BIG)  # from Python: no OverflowError either


def test_a_table_given_whole_is_checked_key_by_key() -> None:
    # Was: AttributeError ('MPCConfig' object has no attribute 'horizn').
    from mpc_pinn.experiments.registry import resolve_settings
    from mpc_pinn.tables import parse_assignment

    key, value = parse_assignment("mpc={horizn = 3}")
    with pytest.raises(ConfigError, match=r"--set: unknown setting 'mpc\.horizn' for MPCConfig"):
        resolve_settings("nominal", overrides={key: value})
    key, value = parse_assignment("mpc={weights = {pos = [1, 2, 3]}}")  # a right one still works
    assert resolve_settings("nominal", overrides={key: value}).mpc.weights.pos == (1.0, 2.0, 3.0)


def test_a_negative_learning_seed_is_refused_by_name() -> None:
    # Was: numpy's ValueError (expected non-negative integer) when the learner was built.
    from mpc_pinn.experiments.registry import resolve_settings

    with pytest.raises(ConfigError, match=r"--set: \[learner\] LearnerConfig\.seed must be >= 0"):
        resolve_settings("pinn-online", overrides={"learner.seed": -1})
    from mpc_pinn.learning.training import TrainConfig

    with pytest.raises(ConfigError, match=r"TrainConfig\.seed must be >= 0, got -1"):
        TrainConfig(seed=-1)  # train --seed -1: the same ValueError, after the data flights


# ---------------------------------------------------------------------------------------------
# Scenario files
# ---------------------------------------------------------------------------------------------


def test_a_kind_that_is_a_list_or_table_is_refused(tmp_path: Path) -> None:
    # Was: TypeError (unhashable type) from the lookup of the kind.
    _refused(
        _write(tmp_path, "[[events]]\nkind = []\nat_s = 1.0\n"),
        "events[0].kind must be one of ['mass', 'wind', 'motor', 'sensor'], got []",
    )
    text = "[trajectory]\nkind = 'sequence'\nsegments = [{kind = {a = 1}}]\n"
    _refused(_write(tmp_path, text), "unknown trajectory {'a': 1}")


def test_a_run_too_long_or_too_finely_stepped_is_refused(tmp_path: Path) -> None:
    # Was: OverflowError (cannot convert float infinity to integer) counting the steps, and at a
    # physics rate of 1e30 Hz a LinAlgError from the turbulence filter (or a run never ending).
    _refused(
        _write(tmp_path, "duration_s = 1e308\n"),
        "duration_s in " + str(tmp_path / "bad.toml") + " must be at most 1e+07 control steps",
    )
    _refused(
        _write(tmp_path, "[sim]\nphysics_hz = 1e30\n[wind.dryden]\nw20 = 3.0\n"),
        "[sim] SimConfig.physics_hz (1e+30) must be at most 10000 × control_hz",
    )
    from mpc_pinn.experiments.fly import scenario_for

    with pytest.raises(
        ConfigError, match=r"duration_s must be from one control step .* to 1e\+07 steps"
    ):
        scenario_for("square_calm", duration_s=1e9)


def test_a_sensor_rate_or_turbulence_that_overflows_is_refused(tmp_path: Path) -> None:
    # Was: OverflowError (a sample interval of inf steps; log2 of an infinite filter norm).
    _refused(
        _write(tmp_path, "[sensors]\nkind = 'full'\nrate_hz = 5e-324\n"),
        "[sensors] SensorConfig.rate_hz (5e-324 Hz) must divide the physics rate",
    )
    _refused(
        _write(tmp_path, "[wind.dryden]\nw20 = 3.0\nairspeed = 1e308\n"),
        "[wind.dryden] DrydenTurbulence: cannot discretise channel v",
    )
    from mpc_pinn.world.dryden import DrydenTurbulence

    with pytest.raises(ConfigError, match="cannot discretise"):  # was a LinAlgError
        DrydenTurbulence((1.0, 1.0, 1.0), (10.0, 10.0, 10.0), 1.0, dt=1e-30)


@pytest.mark.parametrize(
    ("table", "fragment"),
    [
        ("kind = 'square'\nramp_s = 5e-324", "ramp_s = 5e-324 s asks for a snap of about 1e970"),
        ("kind = 'line'\nramp_s = 1e-40", "Line from start to end: speed = 0.5 m/s, ramp_s ="),
        ("kind = 'circle'\nperiod_s = 1e-300", "Circle: radius = 1.0 m, period_s = 1e-300 s"),
        ("kind = 'lemniscate'\nperiod_s = 5e-324", "Lemniscate: amplitude = [1.0, 0.5] m"),
        ("kind = 'sequence'\nramp_s = 1e-40", "TrajectorySequence: ramp_s = 1e-40 s asks"),
        ("kind = 'square'\ncorners = [[-1e308, 0], [1e308, 0], [0, 1]]", "too long to compute"),
    ],
)
def test_a_trajectory_whose_derivatives_overflow_is_refused(
    tmp_path: Path, table: str, fragment: str
) -> None:
    # Was: ZeroDivisionError or OverflowError evaluating it, or NaN positions.
    _refused(_write(tmp_path, f"[trajectory]\n{table}\n"), fragment)


def test_a_scenario_file_that_is_not_utf8_is_refused(tmp_path: Path) -> None:
    # Was: UnicodeDecodeError from reading the file.
    path = tmp_path / "latin1.toml"
    path.write_bytes("description = 'café'\n".encode("latin-1"))
    _refused(path, "not valid TOML: not UTF-8 text (invalid continuation byte at byte 18)")


# ---------------------------------------------------------------------------------------------
# Command lines: refused before anything flies
# ---------------------------------------------------------------------------------------------


@pytest.mark.usefixtures("no_flight", "in_tmp")
def test_an_output_folder_that_cannot_be_made_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # Was: FileExistsError / NotADirectoryError from mkdir.
    file = _write(tmp_path, "", "file.txt")
    _cli(["fly", "square_calm", "--out", str(file)], capsys,
         f"output folder {str(file)!r} cannot be made: a file is in the way")  # fmt: skip
    _cli(["fly", "square_calm", "--out", str(file / "sub")], capsys,
         f"output folder {str(file / 'sub')!r} cannot be made: Not a directory")  # fmt: skip


@pytest.mark.usefixtures("no_flight", "in_tmp")
@pytest.mark.parametrize(
    ("argv", "fragment"),
    [
        (["bench", "--motor-tau-ms", "0"], "--motor-tau-ms must be a finite number > 0, got 0.0"),
        (["lagcheck", "--plant-tau-ms", "0,-30"],
         "--plant-tau-ms takes comma-separated finite numbers >= 0, got '0,-30'"),
        (["lagcheck", "--factors", "inf"], "--factors takes comma-separated finite numbers"),
        (["lagcheck", "--duration", "1e-9"], "--duration: duration_s must be from one control"),
        (["lagcheck", "--out", "<file>"], "cannot be made: a file is in the way"),
        (["cadence", "square_calm", "--out", "<file>"], "cannot be made: a file is in the way"),
        (["ablation", "square_calm", "--out", "<file>"], "cannot be made: a file is in the way"),
        (["train", "--max-iterations", "0"], "TrainConfig.max_iterations must be >= 1, got 0"),
        (["estimate", "--online-s", "nan"],
         "--online-s: online_s = nan s: duration_s must be > 0 s"),
        (["estimate", "--flight-s", "1e-9"],
         "--flight-s: flight_s = 1e-09 s: duration_s must cover"),
        (["modelcheck", "--samples", "0"], "--samples: n (samples) must be an integer >= 1, got 0"),
        (["modelcheck", "--seed", "-1"], "--seed: seed must be >= 0, got -1"),
        (["sweep", "square_calm", "--workers", "0", "--duration", "-1"],
         "--duration: duration_s must be from one control step"),
        (["sweep", "square_calm", "--workers", "-1"], "--workers: workers must be >= 0, got -1"),
        (["continual", "square_calm", "--stream-min", "1e9"],
         "--stream-min: stream_min 1000000000.0 of 60 s is more than 1e+07 control steps"),
        (["continual", "square_calm", "--minute-s", "1e-3"],
         "--minute-s: minute_s must be at least one control step"),
        (["continual", "--no-loop", "--workers", "-1"], "--workers: workers must be >= 0, got -1"),
        (["continual", "--stream-min", "1e-9"], "leaves a last flight of 6e-08 s, shorter than"),
        (["continual", "--duration", "59.99", "--stream-min", "1"], "last flight of 0.01 s"),
    ],
)  # fmt: skip
def test_a_bad_option_is_refused_before_the_first_flight(
    argv: list[str], fragment: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # Was: the flights started (minutes of them, or all of bench's) before the check, or none
    # came at all (modelcheck printed a table of zeros; a negative seed was numpy's ValueError).
    file = _write(tmp_path, "", "file.txt")
    _cli([str(file) if a == "<file>" else a for a in argv], capsys, fragment)
    if argv[0] not in ("estimate", "sweep"):  # these two make their folder first (--out)
        assert [p.name for p in tmp_path.iterdir()] == ["file.txt"]  # no folder left behind


@pytest.mark.usefixtures("no_flight", "in_tmp")
@pytest.mark.parametrize(
    ("argv", "fragment"),
    [
        (["compare", "--seeds", ""], "--seeds takes comma-separated integers or ranges"),
        (["compare", "--seeds", "0-99999999999"], "--seeds names more than 10000 seeds"),
        (["continual", "--stream-seeds", "x"], "--stream-seeds takes comma-separated integers"),
        (["compare", "--controllers", ""], "--controllers takes comma-separated names, got ''"),
        (["lagcheck", "--controllers", "pid,,dob"], "--controllers takes comma-separated names"),
        (["continual", "--arms", ""], "--arms takes comma-separated names, got ''"),
        (["sweep", "--also", ","], "--also takes comma-separated names, got ','"),
        (["lagcheck", "--controllers", "pid,pid"], "--controllers names 'pid' twice: 'pid,pid'"),
    ],
)
def test_an_empty_or_repeated_list_is_refused_not_taken_for_the_default(
    argv: list[str], fragment: str, capsys: pytest.CaptureFixture[str]
) -> None:
    # Was: "" flew the defaults (all controllers, all arms, the scenario's seed), "pid,pid"
    # flew pid twice, and a typed range of 1e11 seeds was listed until the memory ran out.
    _cli(argv, capsys, fragment)


# ---------------------------------------------------------------------------------------------
# Found by the fuzzing in the MPC's, the estimator's and the simulator's settings
# ---------------------------------------------------------------------------------------------


def test_a_control_rate_near_zero_is_refused() -> None:
    from mpc_pinn.world.simulator import SimConfig

    with pytest.raises(ConfigError, match="control_hz"):
        SimConfig(control_hz=5e-324)  # physics_hz / control_hz = inf, then round(inf)


def test_an_estimator_noise_whose_square_overflows_is_refused() -> None:
    from mpc_pinn.experiments.runner import check_scenario
    from mpc_pinn.world.scenario import scenario_from_dict

    sc = scenario_from_dict(
        {"sensors": {"kind": "full"}, "estimator": {"kind": "kalman", "accel_noise": 1e308}},
        source="test.toml",
    )
    with pytest.raises(ConfigError, match="accel_noise"):
        check_scenario(sc)  # accel_noise ** 2 overflows


def test_mpc_weights_near_the_largest_float_are_refused() -> None:
    from mpc_pinn.experiments.registry import resolve_settings

    # Was: OSQP's OSQPException when the QP was set up.
    for key, value in (("mpc.weights.terminal_scale", 4e307), ("mpc.floor_z", 1e308)):
        with pytest.raises(ConfigError, match=re.escape(key.split(".")[-1])):
            resolve_settings("nominal", overrides={key: value})


def test_a_huge_number_of_model_substeps_is_refused() -> None:
    from mpc_pinn.experiments.registry import resolve_settings

    # Accepted, and then building the MPC's model never ends (50 substeps took 43 s to compile).
    with pytest.raises(ConfigError, match="model_substeps"):
        resolve_settings("nominal", overrides={"mpc.model_substeps": 10**6})
