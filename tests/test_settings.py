"""Controller settings from outside the code: --set, scenario tables, checked key by key."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from mpc_pinn.cli import main
from mpc_pinn.errors import ConfigError
from mpc_pinn.experiments.fly import scenario_for
from mpc_pinn.experiments.registry import CONTROLLERS, check_overrides, resolve_settings
from mpc_pinn.learning.config import Mode
from mpc_pinn.tables import parse_assignment, valid_keys
from mpc_pinn.world.scenario import load_scenario, scenario_from_dict


@pytest.mark.parametrize(
    ("text", "key", "value"),
    [
        ("mpc.horizon=30", "mpc.horizon", 30),
        ("learner.lr=5e-4", "learner.lr", 5e-4),
        ("learner.mode=process", "learner.mode", "process"),
        ('pinn.checkpoint="my model.pt"', "pinn.checkpoint", "my model.pt"),
        ("pinn.checkpoint=/tmp/a.pt", "pinn.checkpoint", "/tmp/a.pt"),
        ("learner.cbp=false", "learner.cbp", False),
        ("mpc.weights.pos=[1, 2, 3.5]", "mpc.weights.pos", [1, 2, 3.5]),
        (" observer.gain = 0.5 ", "observer.gain", 0.5),
    ],
)
def test_assignments_are_read_as_toml_values(text: str, key: str, value: object) -> None:
    assert parse_assignment(text) == (key, value)


@pytest.mark.parametrize("text", ["mpc.horizon", "=3", "mpc.horizon="])
def test_a_malformed_assignment_is_refused(text: str) -> None:
    with pytest.raises(ConfigError, match="KEY=VALUE"):
        parse_assignment(text)


def test_overrides_reach_nested_settings_and_keep_the_rest() -> None:
    s = resolve_settings(
        "pinn-online-dob",
        overrides={"mpc.horizon": 30, "mpc.weights.pos": [1, 2, 3], "learner.mode": "process",
                   "observer.gain": 0.5, "observer_in_target": False},
    )  # fmt: skip
    assert s.mpc.horizon == 30 and s.mpc.weights.pos == (1.0, 2.0, 3.0)
    assert s.mpc.weights.vel == resolve_settings("nominal").mpc.weights.vel  # untouched
    assert s.learner.mode is Mode.PROCESS and s.learner.lr == 2e-4  # the hybrid's own default
    assert s.observer.gain == 0.5 and s.observer_in_target is False


def test_each_controller_starts_from_its_own_defaults() -> None:
    assert resolve_settings("pinn-online").learner.cbp is True
    assert resolve_settings("pinn-online-adam").learner.cbp is False
    assert resolve_settings("pinn-online-dob").learner.lr == 2e-4
    assert resolve_settings("pinn-online").learner.mode is Mode.EMULATED
    assert resolve_settings("dob").observer.gain == 0.9


@pytest.mark.parametrize(
    ("name", "overrides", "message"),
    [
        ("nominal", {"mpc.horizn": 3}, r"has a setting 'mpc\.horizn'; valid keys: .*mpc\.horizon"),
        ("nominal", {"mpc.horizon": "long"}, r"'mpc\.horizon' must be an integer, got 'long'"),
        ("nominal", {"mpc.horizon": 0}, r"--set: \[mpc\] MPCConfig\.horizon must be"),
        ("dob", {"observer.gain": 2.0}, r"ObserverConfig\.gain must be in \(0, 1\], got 2\.0"),
        ("pinn-online", {"learner.mode": "async"}, r"'learner\.mode' must be one of \['sync'"),
        ("pinn-online", {"pinn.jacobian": "half"}, r"'pinn\.jacobian' must be one of \['network'"),
        ("nominal", {"mpc.weights.pos": [1, 2]}, r"'mpc\.weights\.pos' must be a list of 3"),
    ],
)
def test_a_bad_key_or_value_is_refused_by_name(name: str, overrides: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        check_overrides(overrides, [name], "--set")
        resolve_settings(name, overrides=overrides)


def test_a_key_applies_where_a_controller_has_it_and_no_flown_controller_lacks_it_all() -> None:
    check_overrides({"observer.gain": 0.5}, ["nominal", "dob"], "--set")  # dob has it
    assert resolve_settings("nominal", overrides={"observer.gain": 0.5}) == resolve_settings(
        "nominal"
    )
    with pytest.raises(ConfigError, match=r"no controller here \(nominal, pid\) has a setting"):
        check_overrides({"observer.gain": 0.5}, ["nominal", "pid"], "--set")
    # Every registered controller's keys are listed without importing torch (test_layout).
    assert "learner.lr" in valid_keys(CONTROLLERS["pinn-online"].settings_class())


def _scenario(tables: dict) -> object:
    return scenario_from_dict({"duration_s": 3.0, **tables}, source="test.toml")


def test_scenario_tables_set_controllers_in_order() -> None:
    sc = _scenario({
        "controller": {"mpc": {"horizon": 25}, "observer": {"gain": 0.6}},
        "controllers": {"dob": {"observer": {"gain": 0.4}}},
    })  # fmt: skip
    assert resolve_settings("nominal", sc).mpc.horizon == 25  # observer.gain skipped for it
    dob = resolve_settings("dob", sc)
    assert dob.mpc.horizon == 25 and dob.observer.gain == 0.4  # its own table wins
    assert resolve_settings("dob", sc, {"observer.gain": 0.3}).observer.gain == 0.3  # --set last


@pytest.mark.parametrize(
    ("tables", "message"),
    [
        ({"controller": {"mpc": {"horizn": 3}}}, r"test\.toml \[controller\]: no controller"),
        ({"controllers": {"dobb": {}}}, r"\[controllers\.dobb\] is not a controller"),
        ({"controllers": {"nominal": {"observer": {"gain": 0.5}}}},
         r"test\.toml \[controllers\.nominal\]: unknown setting 'observer\.gain'"),
        ({"controllers": {"dob": {"observer": {"gain": "big"}}}},
         r"'observer\.gain' must be a number"),
        ({"controllers": {"dob": 3}}, r"one table per controller name"),
    ],
)  # fmt: skip
def test_bad_scenario_tables_are_refused_naming_file_and_key(tables: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        resolve_settings("dob", _scenario(tables))


def test_a_duration_shorter_than_the_metric_start_is_handled_and_said() -> None:
    sc = load_scenario("square_wind")
    short, notes = scenario_for(sc, duration_s=1.0)
    assert short.duration_s == 1.0 and short.metric_start_s == 0.0
    assert len(notes) == 1 and "a duration of 1 s" in notes[0] and "t = 0" in notes[0]
    same, notes = scenario_for(sc, duration_s=5.0)
    assert same.metric_start_s == sc.metric_start_s and not notes
    with pytest.raises(ConfigError, match=r"duration_s must be from one control step"):
        scenario_for(sc, duration_s=0.001)


def test_cli_set_reaches_the_flown_controller_and_its_provenance(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    out = tmp_path / "fly"
    argv = ["fly", "square_calm", "--controller", "nominal", "--duration", "1", "--out", str(out),
            "--no-plots", "--set", "mpc.horizon=12", "--set", "mpc.weights.pos=[300, 300, 500]",
            "-q"]  # fmt: skip
    assert main(argv) == 0
    s = json.loads((out / "summary.json").read_text())
    config = s["provenance"]["controller_config"]
    assert config["mpc"]["horizon"] == 12 and config["mpc"]["weights"]["pos"] == [300, 300, 500]
    assert s["provenance"]["scenario"]["metric_start_s"] == 0.0  # moved by the short duration
    assert s["horizon"] == 12  # the controller flew with it
    err = capsys.readouterr().err
    assert "metric start" in err and "t = 0" in err  # said, even with -q after the subcommand
    bad = ["fly", "square_calm", "--controller", "nominal", "--set", "mpc.horizon=abc", "-q"]
    assert main(bad) == 2
    assert "'mpc.horizon' must be an integer, got 'abc'" in capsys.readouterr().err


def test_verbosity_flags_work_before_and_after_the_subcommand() -> None:
    from mpc_pinn.cli import build_parser

    parser = build_parser()
    for argv in (["-v", "fly"], ["fly", "-v"], ["fly", "--verbose"]):
        args = parser.parse_args(argv)
        assert args.verbose is True and args.quiet is False
    args = parser.parse_args(["compare", "-q"])
    assert args.quiet is True and args.verbose is False


def test_compare_writes_a_fresh_folder_each_time(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    argv = ["compare", "square_calm", "--controllers", "pid", "--duration", "0.5", "-q"]
    assert main(argv) == 0 and main(argv) == 0
    folders = sorted((tmp_path / "runs").glob("compare-*"))
    assert len(folders) == 2  # the second run did not overwrite the first
    for folder in folders:
        summary = json.loads((folder / "summary.json").read_text())
        assert [r["controller"] for r in summary["runs"]] == ["pid"]
        p = summary["provenance"]
        assert p["command"] == ["mpc-pinn", *argv]
        assert p["git_commit"] is None or len(p["git_commit"]) == 40


def test_pinn_controllers_refuse_settings_they_cannot_honour() -> None:
    from mpc_pinn.experiments.registry import make_controller
    from mpc_pinn.vehicle.params import CRAZYFLIE
    from mpc_pinn.world.trajectories import Hover

    rk4 = resolve_settings("pinn-offline", overrides={"mpc.integrator": "rk4"})
    with pytest.raises(ConfigError, match=r"mpc\.integrator = 'rk4'"):
        make_controller("pinn-offline", Hover(), CRAZYFLIE, 1 / 48, rk4)
    with pytest.raises(ConfigError, match=r"predicts over 0\.0208333 s, the control period"):
        make_controller("pinn-offline", Hover(), CRAZYFLIE, 1 / 100)
    with pytest.raises(ConfigError, match="takes PINNOnlineSettings settings, got PINNSettings"):
        make_controller("pinn-online", Hover(), CRAZYFLIE, 1 / 48, resolve_settings("pinn-offline"))
    assert resolve_settings("nominal", overrides={"mpc.floor_z": 0.2}).mpc.floor_z == 0.2
    cleared = resolve_settings("nominal", overrides={"mpc.floor_z": "none"})
    assert cleared.mpc.floor_z is None
