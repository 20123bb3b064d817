"""Bad input, fuzzed (issue 14): scenario files, ``--set`` values and command lines.

Every malformed or out-of-range input must be refused with a one-line
:class:`~mpc_pinn.errors.MpcPinnError` that names where it came from (the file, ``--set``, the
option) and the bad key or value, never with a traceback from inside PyBullet, CasADi, OSQP,
torch or the standard library; a mistyped key is refused, never ignored.

The cases start from what is real: the shipped scenario files, mutated (a value replaced at a
key path by one of a wrong type, NaN, inf, a negative, zero or huge number, an empty string, a
table or a list; a key deleted; a key misspelt by one letter; a table's ``kind`` unknown), and
the real settings dataclasses' keys (and misspellings of them) with values written as a user
would type them, and command lines each with one bad option, run under a tripwire that fails
the case if anything starts to fly. Hypothesis profiles (tests/conftest.py) bound the default
run; the ``thorough`` one tries thousands of cases::

    HYPOTHESIS_PROFILE=thorough python -m pytest tests/test_fuzz.py

tests/test_bad_input.py holds, one plain case each, the bugs the fuzzing found.
"""

from __future__ import annotations

import copy
import datetime as dt
import inspect
import itertools
import math
import os
import string
import sys
import tomllib
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import Flew, tripwire
from hypothesis import HealthCheck, assume, event, given, note, settings
from hypothesis import strategies as st

from mpc_pinn.control.estimator import EstimatorConfig
from mpc_pinn.errors import MpcPinnError
from mpc_pinn.experiments.registry import CONTROLLERS
from mpc_pinn.experiments.runner import check_scenario
from mpc_pinn.tables import valid_keys
from mpc_pinn.vehicle.state import make_state
from mpc_pinn.world.catalog import shipped_scenarios
from mpc_pinn.world.scenario import Scenario, load_scenario
from mpc_pinn.world.trajectories import TRAJECTORIES

ROOT = Path(__file__).resolve().parents[1]


def examples(share: float) -> int:
    """This property's number of cases: ``share`` of the loaded profile's ``max_examples``."""
    return max(1, round(share * settings.default.max_examples))


# ---------------------------------------------------------------------------------------------
# A TOML writer (only what the mutated scenarios need; no writer is among the dependencies)
# ---------------------------------------------------------------------------------------------


def _toml_string(text: str) -> str:
    out = []
    for ch in text:
        if ch in '"\\':
            out.append("\\" + ch)
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:  # control characters: escaped, as TOML needs
            out.append(f"\\u{ord(ch):04x}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def toml_value(value: Any) -> str:
    """``value`` as a TOML value (tables inline)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return _toml_string(value)
    if isinstance(value, dt.datetime | dt.date | dt.time):
        return value.isoformat()
    if isinstance(value, list | tuple):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return (
            "{" + ", ".join(f"{_toml_string(k)} = {toml_value(v)}" for k, v in value.items()) + "}"
        )
    raise TypeError(f"no TOML for {value!r}")


def toml_dumps(doc: dict[str, Any]) -> str:
    """A TOML document whose top-level keys are ``doc``'s, every table written inline."""
    return "".join(f"{_toml_string(k)} = {toml_value(v)}\n" for k, v in doc.items())


def test_the_writer_round_trips_the_shipped_scenarios() -> None:
    for doc in SHIPPED.values():
        assert tomllib.loads(toml_dumps(doc)) == doc


# ---------------------------------------------------------------------------------------------
# The real inputs: shipped scenarios and the keys they may hold
# ---------------------------------------------------------------------------------------------


def _shipped_files() -> dict[str, Path]:
    """The shipped scenario files of this checkout (else of the installed package)."""
    files = sorted((ROOT / "sims").glob("*.toml"))
    if files:
        return {f.stem: f for f in files}
    return {name: Path(str(f)) for name, f in shipped_scenarios().items()}


SHIPPED: dict[str, dict[str, Any]] = {
    name: tomllib.loads(path.read_text()) for name, path in _shipped_files().items()
}

Path_ = tuple[str | int, ...]

#: Scenario fields that scenario_from_dict reads apart from the key-by-key converter.
_APART = ("trajectory", "source", "controller", "controllers", "events", "estimator")


def _schema_paths() -> list[Path_]:
    """Every key a scenario file may hold (beside those the shipped files hold)."""
    out: list[Path_] = []
    for key in valid_keys(Scenario):
        if key.split(".")[0] in _APART or key.startswith("wind.models"):
            continue
        out.append(tuple(key.split(".")))
    out.append(("trajectory", "kind"))
    for cls in set(TRAJECTORIES.values()):
        for name in inspect.signature(cls).parameters:
            out.append(("trajectory", name))
    out += [("estimator", f.name) for f in fields(EstimatorConfig)]
    controller_keys = {k for e in CONTROLLERS.values() for k in valid_keys(e.settings_class())}
    out += [("controller", *k.split(".")) for k in sorted(controller_keys)]
    out += [("events", 0, k) for k in ("at_s", "kind", "mass_factor", "steady")]
    out += [("wind", "gusts", 0, k) for k in ("start_s", "duration_s", "amplitude")]
    out += [("wind", "models", 0, "kind")]
    return out


SCHEMA_PATHS = _schema_paths()


def _leaf_paths(node: Any, prefix: Path_ = ()) -> Iterator[Path_]:
    """Every key path of a parsed document, tables and leaves (list items by index)."""
    if isinstance(node, dict):
        for key, value in node.items():
            yield (*prefix, key)
            yield from _leaf_paths(value, (*prefix, key))
    elif isinstance(node, list) and node and all(isinstance(v, dict) for v in node):
        for i, value in enumerate(node):
            yield from _leaf_paths(value, (*prefix, i))


def _get(doc: Any, path: Path_) -> Any:
    for part in path:
        try:
            doc = doc[part]
        except (KeyError, IndexError, TypeError):
            return None
    return doc


def _parent(doc: dict[str, Any], path: Path_) -> Any:
    """The container holding ``path[-1]``, made (tables, or an array of one table) as needed."""
    node: Any = doc
    for part, nxt in itertools.pairwise(path):
        if isinstance(part, int):
            if not isinstance(node, list):
                return None
            while len(node) <= part:
                node.append({})
            child = node[part]
        else:
            if not isinstance(node, dict):
                return None
            child = node.setdefault(part, [] if isinstance(nxt, int) else {})
        if not isinstance(child, dict | list):
            return None
        node = child
    return node


# ---------------------------------------------------------------------------------------------
# Mutations
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Mutation:
    """One change of a document: ``op`` is "set", "delete" or "rename" (to ``value``)."""

    op: str
    path: Path_
    value: Any = None

    def apply(self, doc: dict[str, Any]) -> dict[str, Any] | None:
        """The document changed, or None when the path cannot be reached."""
        doc = copy.deepcopy(doc)  # _parent makes tables on the way: none when this fails
        return doc if self._apply(doc) else None

    def _apply(self, doc: dict[str, Any]) -> bool:
        parent = _parent(doc, self.path)
        last = self.path[-1]
        if isinstance(parent, list) and isinstance(last, int) and last < len(parent):
            if self.op == "set":
                parent[last] = self.value
                return True
            if self.op == "delete":
                del parent[last]
                return True
            return False
        if not isinstance(parent, dict) or isinstance(last, int):
            return False
        if self.op == "set":
            parent[last] = self.value
        elif self.op == "delete":
            if last not in parent:
                return False
            del parent[last]
        else:  # rename: a misspelt key keeps the value
            if last not in parent or self.value in parent:
                return False
            parent[self.value] = parent.pop(last)
        return True

    def tokens(self) -> list[str]:
        """What a message about this change may name: a key along the path, or the value."""
        out = [p for p in self.path if isinstance(p, str)]
        out += [p[:-1] for p in out if p.endswith("s")]  # "the sensor's", "event"
        out.append(".".join(str(p) for p in self.path))
        if self.op == "rename":
            out.append(str(self.value))
        elif self.op == "set":
            out += _value_tokens(self.value)
        return out


def _value_tokens(value: Any) -> list[str]:
    if isinstance(value, dict):
        return [str(k) for k in value] + [t for v in value.values() for t in _value_tokens(v)]
    if isinstance(value, list):
        return [repr(value)] + [t for v in value for t in _value_tokens(v)]
    return [repr(value), str(value)]


SPECIAL_NUMBERS = [
    math.nan, math.inf, -math.inf, 0, 0.0, -0.0, -1, -1.0, 1, 1e308, -1e308, 5e-324, 1e-300,
    10**30, -(10**30), 10**400, 2**63, 2**64 + 1,
]  # fmt: skip
SPECIAL_STRINGS = ["", " ", "none", "nan", "inf", "-1", "0", "true", "square", "linear", "x"]

special = st.sampled_from(SPECIAL_NUMBERS) | st.sampled_from(SPECIAL_STRINGS)
scalars = st.one_of(
    special,
    st.booleans(),
    st.integers(),
    st.floats(),
    st.text(max_size=12),
    st.dates(),
    st.datetimes(timezones=st.none() | st.just(dt.UTC)),
    st.times(),
)
#: Any TOML value; the special numbers and strings most often (one_of picks a branch evenly).
values = st.one_of(
    special,
    special,
    scalars,
    st.lists(special | scalars, max_size=4),
    st.lists(st.sampled_from(SPECIAL_NUMBERS), min_size=2, max_size=4),  # a vector's length
    st.dictionaries(st.text(min_size=1, max_size=8), scalars, max_size=3),
)


def near_values(original: Any) -> st.SearchStrategy[Any]:
    """Values near the original: scaled, sign-flipped, a list one longer or shorter."""
    if isinstance(original, bool):
        return st.just(not original)
    if isinstance(original, int | float):
        factors = [-1, 0, 1e-9, 1e-3, 0.5, 2, 10, 1e3, 1e9, 1e300]
        if abs(original) > 1e300:  # a huge integer drawn before: scaling it would overflow
            return st.sampled_from([original + 1, -original, 0])
        return st.sampled_from(factors).map(lambda f: type(original)(original * f)) | st.just(
            float(original)
        )
    if isinstance(original, list) and original:
        return st.one_of(
            st.just(original[:-1]),
            st.just([*original, original[-1]]),
            st.integers(0, len(original) - 1).flatmap(
                lambda i: near_values(original[i]).map(
                    lambda v: [*original[:i], v, *original[i + 1 :]]
                )
            ),
        )
    if isinstance(original, str):
        return misspellings(original) if original else st.just("x")
    return values


def misspellings(key: str) -> st.SearchStrategy[str]:
    """``key`` with one letter changed, dropped, doubled or two swapped (never ``key``)."""
    letters = string.ascii_lowercase + "_"

    def one(data: tuple[int, str, int]) -> str:
        i, ch, how = data
        i %= max(len(key), 1)
        if how == 0:
            return key[:i] + ch + key[i + 1 :]
        if how == 1 and len(key) > 1:
            return key[:i] + key[i + 1 :]
        if how == 2:
            return key[:i] + key[i] + key[i:]
        return key[:i] + ch + key[i:]

    return (
        st.tuples(st.integers(0, 99), st.sampled_from(letters), st.integers(0, 3))
        .map(one)
        .filter(lambda k: k != key and k != "")
    )


@st.composite
def mutations(draw: st.DrawFn, doc: dict[str, Any]) -> Mutation:
    present = list(_leaf_paths(doc))
    path = draw(
        st.sampled_from(present)
        if present and draw(st.booleans())
        else st.sampled_from(SCHEMA_PATHS)
    )
    op = draw(st.sampled_from(["set", "set", "set", "near", "delete", "rename", "kind"]))
    original = _get(doc, path)
    if op == "near":
        return Mutation(
            "set", path, draw(near_values(original) if original is not None else values)
        )
    if op == "kind":  # an unknown kind in a table that has one
        tables = [p[:-1] for p in present if p and p[-1] == "kind"] or [("trajectory",)]
        table = draw(st.sampled_from(tables))
        kind = _get(doc, (*table, "kind"))
        bad = draw(misspellings(kind) if isinstance(kind, str) and kind else st.text(max_size=8))
        return Mutation("set", (*table, "kind"), bad)
    if op == "delete":
        return Mutation("delete", path)
    if op == "rename":
        last = path[-1]
        if isinstance(last, str):
            return Mutation("rename", path, draw(misspellings(last)))
    return Mutation("set", path, draw(values))


@st.composite
def mutated_scenarios(draw: st.DrawFn) -> tuple[str, dict[str, Any], list[Mutation]]:
    name = draw(st.sampled_from(sorted(SHIPPED)))
    doc = copy.deepcopy(SHIPPED[name])
    done = []
    for _ in range(draw(st.integers(1, 3))):
        m = draw(mutations(doc))
        changed = m.apply(doc)
        if changed is not None:
            doc = changed
            done.append(m)
    assume(done)
    return name, doc, done


# ---------------------------------------------------------------------------------------------
# The property of a refusal
# ---------------------------------------------------------------------------------------------


def assert_refusal(err: BaseException, source: str, tokens: list[str]) -> None:
    """A refusal is an MpcPinnError of one line naming ``source`` and one of ``tokens``."""
    msg = str(err)
    assert isinstance(err, MpcPinnError), f"{type(err).__name__} is not a refusal: {msg}"
    assert "\n" not in msg, f"not one line: {msg!r}"
    assert source in msg, f"{source!r} not named in {msg!r}"
    assert any(t and t in msg for t in tokens), f"none of {tokens} named in {msg!r}"


@contextmanager
def _chdir(path: Path) -> Iterator[None]:
    old = Path.cwd()
    os.chdir(path)
    try:
        yield
    finally:
        os.chdir(old)


def _build_all(sc: Scenario) -> None:
    """Build what a run builds from a scenario (no flight) and check its values are finite."""
    traj = sc.build_trajectory()
    flat = traj.flat(np.linspace(0.0, sc.duration_s, 5))
    assert np.all(np.isfinite(flat.pos)), f"trajectory positions not finite: {flat.pos}"
    t = np.linspace(0.0, min(sc.duration_s, 0.1), 3)  # the turbulence steps there from t = 0
    wind, drag, force = sc.build_disturbances()
    rng = np.random.default_rng(sc.seed)
    if wind is not None:
        wind.reset(rng)
        for ti in t:
            assert np.all(np.isfinite(wind.velocity(float(ti))))
    if drag is not None:  # at hover thrust in a 1 m/s airspeed
        assert np.all(
            np.isfinite(drag.force(np.eye(3), np.array([1.0, 0.0, 0.0]), np.full(4, 0.066)))
        )
    if force is not None:
        force.reset(rng)
        assert np.all(np.isfinite(force.force(0.0)))
    assert sc.n_steps >= 1
    check_scenario(sc)
    for name in CONTROLLERS:
        from mpc_pinn.experiments.registry import resolve_settings

        resolve_settings(name, sc)
    if sc.sim.gui:  # no window from a test
        return
    sim = sc.build_sim()
    try:
        x = sim.reset(sc.seed, make_state(pos=flat.pos[0]))
        assert np.all(np.isfinite(x))
    finally:
        sim.close()


@settings(max_examples=examples(4.0))
@given(case=mutated_scenarios())
def test_a_mutated_scenario_loads_and_builds_or_is_refused_by_key_and_file(
    case: tuple[str, dict[str, Any], list[Mutation]], tmp_path_factory: pytest.TempPathFactory
) -> None:
    name, doc, done = case
    note(f"from {name}: {done}")
    path = tmp_path_factory.mktemp("scenario") / f"{name}.toml"
    path.write_text(toml_dumps(doc))
    tokens = [t for m in done for t in m.tokens()]
    try:
        sc = load_scenario(path)
        _build_all(sc)
    except Exception as err:
        event(f"refused: {type(err).__name__}")
        assert_refusal(err, str(path), tokens)
    else:
        event("loaded and built")


@st.composite
def damaged_files(draw: st.DrawFn) -> tuple[str, bytes]:
    """A shipped file's bytes cut short, or with a few bytes changed, inserted or removed."""
    name = draw(st.sampled_from(sorted(SHIPPED)))
    data = bytearray(_shipped_files()[name].read_bytes())
    for _ in range(draw(st.integers(1, 3))):
        i = draw(st.integers(0, max(len(data) - 1, 0)))
        how = draw(st.sampled_from(["cut", "set", "insert", "delete"]))
        byte = draw(st.integers(0, 255) | st.sampled_from(list(b'"=[]{}\n#.\x00\xff\xc3')))
        if how == "cut":
            del data[i:]
        elif how == "set" and data:
            data[i] = byte
        elif how == "insert":
            data.insert(i, byte)
        elif data:
            del data[i]
    return name, bytes(data)


@settings(max_examples=examples(1.0))
@given(case=damaged_files())
def test_a_damaged_scenario_file_loads_or_is_refused_naming_the_file(
    case: tuple[str, bytes], tmp_path_factory: pytest.TempPathFactory
) -> None:
    name, data = case
    path = tmp_path_factory.mktemp("damaged") / f"{name}.toml"
    path.write_bytes(data)
    try:
        sc = load_scenario(path)
        _build_all(sc)
    except Exception as err:  # the damage is anywhere: the message names the file
        event(f"refused: {type(err).__name__}")
        assert_refusal(err, str(path), [str(path)])
    else:
        event("loaded and built")


# ---------------------------------------------------------------------------------------------
# --set KEY=VALUE over every controller's settings
# ---------------------------------------------------------------------------------------------

SETTING_KEYS: dict[str, list[str]] = {
    name: valid_keys(e.settings_class()) for name, e in CONTROLLERS.items()
}
ALL_SETTING_KEYS = sorted({k for keys in SETTING_KEYS.values() for k in keys})
#: Tables set whole (``--set mpc.weights=...``) and a key below a leaf (``mpc.horizon.x``).
TABLE_KEYS = sorted({k.rsplit(".", 1)[0] for k in ALL_SETTING_KEYS if "." in k})

VALUE_TEXTS = [
    "nan", "inf", "-inf", "-1", "0", "1", "2", "-0.5", "0.5", "1e308", "-1e308", "5e-324",
    "1e400", "1" + "0" * 30, "9223372036854775808", "-9223372036854775809", "true", "false",
    "[1,2]", "[1, 2, 3]", "[1, 2, 3, 4]", "[]", "[nan, 0, 0]", "[1e308, 1e308, 1e308]",
    "[-1, -1, -1]", '""', "''", "none", "process", "thread", "sync", "emulated", "rk4", "plant",
    "exact_relu", "torch_func", "network", "velocity", "{a = 1}", "1979-05-27", "07:32:00",
    "[[1]]", "0x10", "1_000", "+5", "1.5", "abc", "/", "/nonexistent/model.pt", "[0.5, 1.0]",
]  # fmt: skip

value_texts = st.one_of(
    st.sampled_from(VALUE_TEXTS),
    st.sampled_from(VALUE_TEXTS),
    st.integers().map(str),
    st.floats().map(lambda f: toml_value(f)),
    st.text(string.printable, min_size=1, max_size=10),
)


@st.composite
def setting_cases(draw: st.DrawFn) -> tuple[str, list[str], list[str]]:
    """A controller, ``--set`` texts for it, and what a refusal may name."""
    name = draw(st.sampled_from(sorted(CONTROLLERS)))
    texts, tokens = [], []
    for _ in range(draw(st.integers(1, 2))):
        kind = draw(st.sampled_from(["own"] * 6 + ["misspelt", "any", "table"]))
        if kind == "own":
            key = draw(st.sampled_from(SETTING_KEYS[name]))
        elif kind == "misspelt":
            key = draw(st.sampled_from(SETTING_KEYS[name]).flatmap(misspellings))
        elif kind == "any":
            key = draw(st.sampled_from(ALL_SETTING_KEYS))
        else:
            key = draw(st.sampled_from(TABLE_KEYS)) + draw(st.sampled_from(["", ".x"]))
        default = _default(name, key)
        if kind == "own" and default is not None and draw(st.booleans()):
            text = toml_value(draw(near_values(default)))  # near what works, to get past it
        else:
            text = draw(value_texts)
        texts.append(f"{key}={text}")
        tokens += [key, text.strip(), *key.split(".")]
    return name, texts, tokens


def _default(name: str, key: str) -> Any:
    """Controller ``name``'s default value of dotted ``key`` as TOML would hold it, or None."""
    import enum

    value: Any = CONTROLLERS[name].settings_class()()
    for part in key.split("."):
        value = getattr(value, part, None)
    if isinstance(value, enum.Enum):
        return value.value
    if isinstance(value, tuple):
        return list(value)
    return value if isinstance(value, bool | int | float | str | list) else None


_BUILT: dict[str, bool] = {}


def _cheap(settings: Any) -> Any | None:
    """The settings as built here, or None when building would take too long.

    The MPC is built without compiling its model (a compile per new discretisation takes
    seconds to minutes; jit is a speed switch, checked as a value like the others), and a
    learner trains in-process (a child process takes seconds to start; mode is checked).
    """
    import dataclasses

    mpc = getattr(settings, "mpc", None)
    if mpc is not None:
        if mpc.model_substeps > 10:  # slow to build (50, the most taken, took 43 s)
            return None
        settings = dataclasses.replace(settings, mpc=dataclasses.replace(mpc, jit=False))
    learner = getattr(settings, "learner", None)
    if learner is not None and learner.mode in ("thread", "process"):
        settings = dataclasses.replace(settings, learner=dataclasses.replace(learner, mode="sync"))
    return settings


def _build_controller(name: str, settings: Any) -> None:
    """Build (and close) controller ``name``, once per distinct settings."""
    from mpc_pinn.experiments.registry import make_controller
    from mpc_pinn.vehicle.params import CRAZYFLIE
    from mpc_pinn.world.trajectories import Hover

    cheap = _cheap(settings)
    if cheap is None:
        event("not built: too slow to build")
        return
    if repr((name, cheap)) in _BUILT:
        return
    torch = sys.modules.get("torch")  # imported by the PINN controllers only
    threads = torch.get_num_threads() if torch is not None else None
    try:
        make_controller(name, Hover(), CRAZYFLIE, 1 / 48, cheap).close()
    finally:
        torch = sys.modules.get("torch")
        if torch is not None:  # learner.torch_threads sets the process's: keep the suite's
            torch.set_num_threads(threads or 1)
    _BUILT[repr((name, cheap))] = True


@settings(max_examples=examples(1.2))
@given(case=setting_cases())
def test_a_set_value_is_accepted_and_builds_or_is_refused_by_key(
    case: tuple[str, list[str], list[str]],
) -> None:
    from mpc_pinn.experiments.registry import check_overrides, resolve_settings
    from mpc_pinn.tables import parse_assignment

    name, texts, tokens = case
    try:
        overrides = dict(parse_assignment(t) for t in texts)
        check_overrides(overrides, [name], "--set")
        settings_ = resolve_settings(name, None, overrides)
    except Exception as err:  # refused as given: the message says --set
        event("refused")
        assert_refusal(err, "--set", tokens)
        return
    try:
        _build_controller(name, settings_)
    except Exception as err:  # refused when built (a checkpoint file): key or value named
        event("refused when built")
        assert_refusal(err, "", tokens)
    else:
        event("accepted and built")


# ---------------------------------------------------------------------------------------------
# Command lines
# ---------------------------------------------------------------------------------------------


#: Placeholders for files the CLI cases name, made once per session (``cli_files``).
FILE, DIR, BAD_TOML, NOT_UTF8, BAD_SCENARIO, UNDER_FILE = (
    "<file>", "<dir>", "<bad.toml>", "<latin1.toml>", "<bad-key.toml>", "<file>/sub",
)  # fmt: skip

BAD_SCENARIOS = [
    "no_such_scenario", "square_cal", "square_calm.tom", "/nonexistent/x.toml", "",
    DIR, BAD_TOML, NOT_UTF8, BAD_SCENARIO, FILE,
]  # fmt: skip
BAD_SEEDS = [
    "", "a", "1-", "-1", "3-1", "1,1", "1.5", ",", "1,,2", "1--2", "0x1", "0-99999999999",
    "0-9,5", "1 2", "-", "9-9-9",
]  # fmt: skip
BAD_NUMBERS = ["nan", "inf", "-inf", "-1", "0", "-0", "abc", "", "--1"]
#: Durations: also shorter than a control step, or longer than a run may be.
BAD_FLOATS = [*BAD_NUMBERS, "1e-9", "1e308", "1e9"]
BAD_COUNTS = ["-1", "-5", "abc", "1.5", "", "1e3"]
BAD_CONTROLLERS = ["", ",", "pid,,nominal", "foo", "pid,foo", "PID", "pid,pid", "pinn_online"]
BAD_SETS = [
    "mpc.horizn=3", "mpc.horizon=abc", "mpc.horizon=", "=3", "x", "mpc.horizon=0",
    "learner.lr=nan", "observer.gain=2", "mpc.weights.pos=[1,2]", "pid.kp_pos=-1",
]  # fmt: skip


def _bad(option: str | None, values: list[str]) -> st.SearchStrategy[tuple[str | None, str]]:
    return st.sampled_from(values).map(lambda v: (option, v))


def _letters() -> st.SearchStrategy[str]:
    return st.text(string.ascii_letters + "._;:/", min_size=1, max_size=6)


#: Per command: its bad options (one is given) and good ones (some are given).
COMMANDS: dict[str, tuple[list[st.SearchStrategy[tuple[str | None, str]]], list[list[str]]]] = {
    "fly": (
        [_bad(None, BAD_SCENARIOS), _bad("--duration", BAD_FLOATS),
         _bad("--seed", ["-1", "abc", "1.5", ""]), _bad("--controller", BAD_CONTROLLERS),
         _bad("--set", BAD_SETS), _bad("--out", [FILE, UNDER_FILE])],
        [["square_calm"], ["--controller", "nominal"], ["--duration", "0.5"], ["--seed", "3"],
         ["--no-plots"]],
    ),
    "compare": (
        [_bad(None, BAD_SCENARIOS), _bad("--seeds", BAD_SEEDS),
         _letters().map(lambda v: ("--seeds", v)), _bad("--duration", BAD_FLOATS),
         _bad("--workers", BAD_COUNTS), _bad("--controllers", BAD_CONTROLLERS),
         _bad("--set", BAD_SETS), _bad("--out", [FILE, UNDER_FILE])],
        [["square_calm"], ["--controllers", "pid"], ["--seeds", "1"], ["--duration", "0.5"],
         ["--workers", "0"]],
    ),
    "sweep": (
        [_bad(None, BAD_SCENARIOS), _bad("--seeds", BAD_SEEDS), _bad("--duration", BAD_FLOATS),
         _bad("--workers", BAD_COUNTS), _bad("--controllers", BAD_CONTROLLERS),
         _bad("--set", [*BAD_SETS, "mpc.horizon=10,abc", "observer.gain=0.5,,2"]),
         _bad("--baseline", ["nosuch", "", "pid observer.gain=0.5"]),
         _bad("--also", ["nosuch", ",", "pid,nosuch"]), _bad("--out", [FILE, UNDER_FILE])],
        [["square_calm"], ["--controllers", "pid,nominal"], ["--seeds", "1-2"],
         ["--duration", "0.5"], ["--workers", "0"]],
    ),
    "cadence": (
        [_bad(None, BAD_SCENARIOS), _bad("--seeds", BAD_SEEDS), _bad("--duration", BAD_FLOATS),
         _bad("--workers", BAD_COUNTS), _bad("--out", [FILE, UNDER_FILE])],
        [["square_calm"], ["--seeds", "1"], ["--duration", "0.5"], ["--workers", "0"]],
    ),
    "ablation": (
        [_bad(None, BAD_SCENARIOS), _bad("--seeds", BAD_SEEDS), _bad("--duration", BAD_FLOATS),
         _bad("--workers", BAD_COUNTS), _bad("--out", [FILE, UNDER_FILE])],
        [["square_calm"], ["--seeds", "1"], ["--duration", "0.5"], ["--workers", "0"]],
    ),
    "tune-observers": (
        [_bad(None, BAD_SCENARIOS), _bad("--seeds", BAD_SEEDS), _bad("--duration", BAD_FLOATS),
         _bad("--workers", BAD_COUNTS), _bad("--out", [FILE, UNDER_FILE])],
        [["square_calm"], ["--seeds", "1"], ["--duration", "0.5"], ["--workers", "0"]],
    ),
    "report": ([_bad(None, ["/nonexistent/sweep", DIR, FILE])], []),
    "bench": (
        [_bad("--scenario", BAD_SCENARIOS), _bad("--duration", BAD_FLOATS),
         _bad("--controllers", BAD_CONTROLLERS), _bad("--motor-tau-ms", BAD_NUMBERS),
         _bad("--set", BAD_SETS), _bad("--out", [FILE, UNDER_FILE])],
        [["--scenario", "square_calm"], ["--duration", "0.5"], ["--controllers", "pid"]],
    ),
    "lagcheck": (
        [_bad(None, BAD_SCENARIOS), _bad("--controllers", BAD_CONTROLLERS),
         _bad("--plant-tau-ms", ["a", "-5", "nan", "inf", "", "1,,2", "0,-30"]),
         _bad("--factors", ["-1", "nan", "a", "", "1,,2", "inf"]),
         _bad("--duration", BAD_FLOATS), _bad("--set", BAD_SETS),
         _bad("--out", [FILE, UNDER_FILE])],
        [["square_calm"], ["--controllers", "pid"], ["--plant-tau-ms", "0"],
         ["--factors", "1"], ["--duration", "0.5"]],
    ),
    "train": (
        [_bad("--max-iterations", ["0", "-1", "abc", "1.5"]),
         _bad("--flight-s", BAD_FLOATS), _bad("--seed", ["-1", "abc"]),
         _bad("--out", [FILE, UNDER_FILE]), _bad("--structure", ["half", ""])],
        [["--max-iterations", "2"], ["--flight-s", "0.5"], ["--structure", "residual"]],
    ),
    "estimate": (
        [_bad("--online-s", BAD_FLOATS), _bad("--flight-s", BAD_FLOATS),
         _bad("--seed", ["-1", "abc"]), _bad("--checkpoint-full", [FILE, DIR, "/no/such.pt"]),
         _bad("--checkpoint-residual", [FILE, DIR, "/no/such.pt"]),
         _bad("--out", [FILE, UNDER_FILE])],
        [["--online-s", "1"], ["--flight-s", "0.5"]],
    ),
    "modelcheck": (
        [_bad("--samples", ["-1", "0", "abc", "1.5"]), _bad("--seed", ["-1", "abc"])],
        [["--samples", "3"]],
    ),
    "continual": (
        [_bad(None, BAD_SCENARIOS), _bad("--seeds", BAD_SEEDS), _bad("--stream-seeds", BAD_SEEDS),
         _bad("--arms", ["foo", "", "cbp,foo", ","]), _bad("--stream-arms", ["foo", "cbp,,adam"]),
         _bad("--duration", BAD_FLOATS), _bad("--stream-min", BAD_FLOATS),
         _bad("--minute-s", BAD_FLOATS), _bad("--last-minutes", ["0", "-1", "abc", "1000"]),
         _bad("--probe-every-s", ["-1", "nan", "inf", "abc"]),
         _bad("--stream-controller", ["foo", "pinn-online", ""]),
         _bad("--set", [*BAD_SETS, "learner.lr=1e-3,abc"]),
         _bad("--workers", BAD_COUNTS), _bad("--out", [FILE, UNDER_FILE])],
        [["square_calm"], ["--seeds", "1"], ["--duration", "0.5"], ["--stream-min", "1"],
         ["--workers", "0"], ["--no-loop"], ["--arms", "frozen"]],
    ),
}  # fmt: skip


#: Good options that make another one moot (its value then unread, rightly).
CONFLICTS = {"--no-loop": ("--arms",)}


@st.composite
def command_lines(draw: st.DrawFn) -> tuple[list[str], str | None, str]:
    """``argv`` with exactly one bad value (and some good options), the option and value."""
    command = draw(st.sampled_from(sorted(COMMANDS)))
    bads, goods = COMMANDS[command]
    option, value = draw(st.one_of(*bads))
    argv = [command, "-q"]
    chosen = [g for g in goods if draw(st.booleans())]
    for good in chosen:
        if good[0] == option or (option is None and not good[0].startswith("-")):
            continue  # the bad value takes this option's (or the positional's) place
        if option in CONFLICTS.get(good[0], ()):
            continue  # the good option would switch the bad one off
        argv += good
    argv += [value] if option is None else [option, value]
    return argv, option, value


@pytest.fixture(scope="session")
def cli_files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    """The files behind the placeholders: a file, a folder, broken scenario files."""
    root = tmp_path_factory.mktemp("cli")
    (root / "file.txt").write_text("not a folder\n")
    (root / "folder").mkdir()
    (root / "bad.toml").write_text("duration_s = \n")
    (root / "latin1.toml").write_bytes("description = 'caf\xe9'\n".encode("latin-1"))
    (root / "bad-key.toml").write_text("duraton_s = 3.0\n")
    return {
        FILE: str(root / "file.txt"), DIR: str(root / "folder"), BAD_TOML: str(root / "bad.toml"),
        NOT_UTF8: str(root / "latin1.toml"), BAD_SCENARIO: str(root / "bad-key.toml"),
        UNDER_FILE: str(root / "file.txt" / "sub"), "root": str(root),
    }  # fmt: skip


@settings(max_examples=examples(1.5), suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(case=command_lines())
def test_a_bad_command_line_is_refused_in_one_line_before_anything_flies(
    case: tuple[list[str], str | None, str],
    cli_files: dict[str, str],
    capsys: pytest.CaptureFixture[str],
) -> None:
    from mpc_pinn.cli import main

    argv, option, value = case
    argv = [cli_files.get(a, a) for a in argv]
    value = cli_files.get(value, value)
    note(f"argv: {argv}")
    capsys.readouterr()
    with _chdir(Path(cli_files["root"])), tripwire():
        try:
            status = main(argv)
        except SystemExit as exit_:  # argparse: usage, then "mpc-pinn ...: error: ..."
            status = exit_.code
        except Flew:
            pytest.fail(f"{argv}: flew (or started workers) with the bad value {value!r}")
    err = capsys.readouterr().err
    assert status == 2, f"{argv}: exit status {status}, stderr {err!r}"
    assert "Traceback" not in err
    errors = [line for line in err.splitlines() if "error:" in line]
    assert len(errors) == 1, f"not one error line: {err!r}"
    tokens = [option, repr(value), value, Path(value).name, *value.split(","), *value.split("=")]
    try:  # a number is named as read: "1e-9" as 1e-09
        tokens += [repr(float(value)), f"{float(value):g}"]
    except ValueError:
        pass
    tokens = [t for t in tokens if t]
    assert any(t in errors[0] for t in tokens), f"neither {tokens} named in {errors[0]!r}"
