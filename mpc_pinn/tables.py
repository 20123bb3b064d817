"""Settings dataclasses from TOML tables and ``KEY=VALUE`` overrides, checked key by key.

One converter serves the scenario files (:mod:`mpc_pinn.world.scenario`) and the controllers'
settings (``--set mpc.horizon=30``, a scenario's ``[controller]`` table): a value is converted
to its field's type hint, and an unknown key or a value of the wrong type is refused with a
:class:`~mpc_pinn.errors.ConfigError` naming the key, where it came from and the valid keys.
A field whose type is an :class:`enum.Enum` (the settings that are one of a few words) takes
one of its members' values, checked here for files and overrides and by :func:`check_enums`
(from the dataclass's ``__post_init__``) for objects built in Python. A dataclass's own
``__post_init__`` checks (a range) run as the object is rebuilt, and their errors are prefixed
with the same key and source.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import inspect
import math
import tomllib
import types
import typing
from collections.abc import Callable, Mapping
from typing import Any

from mpc_pinn.errors import ConfigError


class Word(enum.StrEnum):
    """A setting that is one of a few words: compares, prints and reprs as the word itself.

    ``repr`` gives the quoted word (``'rk4'``, not ``<Integrator.RK4: 'rk4'>``), so messages
    that quote a value with ``!r`` read the same for a member as for the string it came from.
    """

    def __repr__(self) -> str:
        return repr(self.value)


#: TOML's integers are 64-bit signed: a larger one (which Python's reader still accepts) is
#: refused, so that no field meets an integer beyond what numpy, C and a float can hold.
INT_MIN, INT_MAX = -(2**63), 2**63 - 1


def build(
    cls: type, table: Any, prefix: str, source: str, skip: frozenset[str] = frozenset()
) -> Any:
    """Field values for dataclass ``cls`` from a TOML table, checked key by key.

    Args:
        cls: The dataclass.
        table: The parsed table (a dict).
        prefix: Dotted path of the table (``""`` at the top, else ending in ``"."``).
        source: Where the table came from, for messages (a file, ``--set``).
        skip: Fields the caller fills itself.

    Returns:
        At the top (``prefix == ""``) the dict of converted field values; below it an instance.
    """
    if not isinstance(table, dict):
        raise ConfigError(f"{source}: {prefix.rstrip('.')!r} must be a table, got {table!r}")
    hints = typing.get_type_hints(cls)
    known = {f.name for f in dataclasses.fields(cls) if f.init} - set(skip)
    unknown = sorted(set(table) - known)
    if unknown:
        raise ConfigError(
            f"{source}: unknown key {prefix + unknown[0]!r} (valid keys here: {sorted(known)})"
        )
    out = {
        key: convert(hints[key], value, f"{prefix}{key}", source) for key, value in table.items()
    }
    if prefix == "":
        return out
    try:
        return cls(**out)
    except (ConfigError, TypeError) as err:  # TypeError: a required field is missing
        raise ConfigError(f"{source}: [{prefix.rstrip('.')}] {err}") from err


def convert(hint: Any, value: Any, key: str, source: str) -> Any:
    """``value`` converted to type ``hint`` (float, int, bool, str, tuples, dataclasses).

    Keys are quoted with ``repr`` in the messages, so that a key holding a newline or a quote
    (TOML allows any quoted key) still gives a one-line message.
    """
    where = f"{source}: {key!r}"
    if isinstance(value, int) and not isinstance(value, bool) and not INT_MIN <= value <= INT_MAX:
        raise ConfigError(
            f"{where} is out of range (TOML integers have 64 bits), got {_short(value)}"
        )
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin in (types.UnionType, typing.Union):
        inner = [a for a in args if a is not type(None)]
        if value == "none" and inner[0] is not str:  # TOML has no null: "none" clears it
            return None
        return convert(inner[0], value, key, source)
    if dataclasses.is_dataclass(hint):
        return build(hint, value, f"{key}.", source)
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            if not isinstance(value, list):
                raise ConfigError(f"{where} must be a list, got {value!r}")
            return tuple(convert(args[0], v, f"{key}[{i}]", source) for i, v in enumerate(value))
        if not isinstance(value, list) or len(value) != len(args):
            raise ConfigError(f"{where} must be a list of {len(args)} numbers, got {value!r}")
        return tuple(
            convert(a, v, f"{key}[{i}]", source)
            for i, (a, v) in enumerate(zip(args, value, strict=True))
        )
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where} must be a number, got {value!r}")
        if not math.isfinite(value):
            raise ConfigError(f"{where} must be finite, got {value!r}")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where} must be an integer, got {value!r}")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where} must be true or false, got {value!r}")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where} must be a string, got {value!r}")
        return value
    if isinstance(hint, type) and issubclass(hint, enum.Enum):
        return _member(hint, value, where)
    raise ConfigError(f"{where} has an unsupported type {hint!r}")  # pragma: no cover


def _member(kind: type[enum.Enum], value: Any, where: str) -> Any:
    """The member of ``kind`` whose value is ``value`` (a member passes as it is)."""
    if isinstance(value, kind):
        return value
    try:
        return kind(value)
    except (ValueError, TypeError):
        choices = [m.value for m in kind]
        raise ConfigError(f"{where} must be one of {choices}, got {value!r}") from None


@functools.cache
def _enum_fields(cls: type) -> tuple[tuple[str, type[enum.Enum]], ...]:
    hints = typing.get_type_hints(cls)
    return tuple(
        (f.name, hints[f.name])
        for f in dataclasses.fields(cls)
        if isinstance(hints[f.name], type) and issubclass(hints[f.name], enum.Enum)
    )


def check_enums(obj: Any) -> None:
    """Turn the enum fields of frozen dataclass ``obj`` given as words into their members.

    For ``__post_init__``: a settings object built in Python (``LearnerConfig(mode="sync")``)
    holds the member, and a word that is none of the members is refused naming the field
    (``LearnerConfig.mode must be one of ['sync', ...], got 'async'``).
    """
    for name, kind in _enum_fields(type(obj)):
        where = f"{type(obj).__name__}.{name}"
        object.__setattr__(obj, name, _member(kind, getattr(obj, name), where))


def _short(value: int) -> str:
    """A huge integer for a message: its first and last digits and how many there are."""
    text = str(value)
    return text if len(text) <= 24 else f"{text[:10]}…{text[-4:]} ({len(text.lstrip('-'))} digits)"


# ---------------------------------------------------------------------------------------------
# Dotted overrides of a settings object
# ---------------------------------------------------------------------------------------------


def parse_assignment(text: str) -> tuple[str, Any]:
    """``"mpc.horizon=30"`` -> ``("mpc.horizon", 30)``; the value is read as TOML.

    A value that is not valid TOML (``learner.mode=process``) is taken as a string, so strings
    need no quotes; lists are written as in TOML (``mpc.weights.pos=[400, 400, 600]``).
    """
    key, sep, raw = text.partition("=")
    key, raw = key.strip(), raw.strip()
    if not sep or not key or not raw:
        raise ConfigError(f"--set takes KEY=VALUE (e.g. mpc.horizon=30), got {text!r}")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return key, value


def has_key(cls: type, key: str) -> bool:
    """Whether the dotted ``key`` names a field (or a table of fields) of dataclass ``cls``."""
    for part in key.split("."):
        if not dataclasses.is_dataclass(cls):
            return False
        fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
        if part not in fields:
            return False
        cls = _dataclass_of(typing.get_type_hints(cls)[part])
    return True


def valid_keys(cls: type, prefix: str = "") -> list[str]:
    """Every dotted leaf key of dataclass ``cls`` (for messages and ``--help``)."""
    out = []
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        inner = _dataclass_of(hints[f.name])
        if inner is not None:
            out += valid_keys(inner, f"{prefix}{f.name}.")
        else:
            out.append(f"{prefix}{f.name}")
    return out


def apply_overrides(obj: Any, overrides: Mapping[str, Any], source: str) -> Any:
    """A copy of settings dataclass ``obj`` with dotted keys replaced, each value converted.

    Raises:
        ConfigError: A key is not a field of ``obj`` (the message lists the valid keys), a value
            has the wrong type, or the rebuilt object refuses it; the message names the key and
            ``source``.
    """
    nested: dict[str, Any] = {}
    for key, value in overrides.items():
        if not has_key(type(obj), key):
            raise ConfigError(
                f"{source}: unknown setting {key!r} for {type(obj).__name__}; valid keys: "
                f"{', '.join(valid_keys(type(obj)))}"
            )
        parts = key.split(".")
        node = nested
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ConfigError(f"{source}: {key!r} sets a field inside a value set whole")
        node[parts[-1]] = value
    return _replace(obj, nested, "", source)


def _replace(obj: Any, table: dict[str, Any], prefix: str, source: str) -> Any:
    hints = typing.get_type_hints(type(obj))
    known = {f.name for f in dataclasses.fields(obj) if f.init}
    changes = {}
    for key, value in table.items():
        if key not in known:  # a key inside a table given whole: --set 'mpc={horizn = 3}'
            raise ConfigError(
                f"{source}: unknown setting {prefix + key!r} for {type(obj).__name__}; valid "
                f"keys: {', '.join(prefix + k for k in valid_keys(type(obj)))}"
            )
        current = getattr(obj, key)
        if isinstance(value, dict) and dataclasses.is_dataclass(current):
            changes[key] = _replace(current, value, f"{prefix}{key}.", source)
        else:
            changes[key] = convert(hints[key], value, f"{prefix}{key}", source)
    try:
        return dataclasses.replace(obj, **changes)
    except ConfigError as err:
        where = f"[{prefix.rstrip('.')}] " if prefix else ""
        raise ConfigError(f"{source}: {where}{err}") from err


def flatten(table: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """A nested table as dotted keys: ``{"mpc": {"horizon": 30}}`` -> ``{"mpc.horizon": 30}``."""
    out: dict[str, Any] = {}
    for key, value in table.items():
        if isinstance(value, dict):
            out.update(flatten(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def _dataclass_of(hint: Any) -> type | None:
    """The dataclass a field's type hint names (through ``X | None``), or None."""
    if typing.get_origin(hint) in (types.UnionType, typing.Union):
        inner = [a for a in typing.get_args(hint) if a is not type(None)]
        hint = inner[0] if len(inner) == 1 else None
    return hint if isinstance(hint, type) and dataclasses.is_dataclass(hint) else None


def call_with_table(factory: Callable[..., Any], options: Mapping[str, Any], what: str) -> Any:
    """``factory(**options)`` for a table of a scenario file, its keys checked first.

    A key the factory does not take is refused naming the valid ones (unless the factory takes
    ``**kwargs``); any error of the call but a :class:`ConfigError` is re-raised as one naming
    ``what``, so that a user's class fails as the shipped ones do, not with a bare TypeError.

    Args:
        factory: A class or function taking keyword arguments.
        options: The table's keys and values.
        what: What is built, for the messages (e.g. ``"trajectory 'saddle'"``).

    Raises:
        ConfigError: An unknown key, or the call failed.
    """
    try:
        params = list(inspect.signature(factory).parameters.values())
    except (TypeError, ValueError):  # no signature to read (a builtin): the call decides
        params = None
    if params is not None and not any(p.kind is p.VAR_KEYWORD for p in params):
        allowed = [p.name for p in params if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)]
        for key in options:
            if key not in allowed:
                raise ConfigError(
                    f"unknown argument {key!r} for {what}; valid: {', '.join(allowed) or 'none'}"
                )
    try:
        return factory(**options)
    except ConfigError:
        raise
    except Exception as err:
        raise ConfigError(f"{what}: {type(err).__name__}: {err}") from err


def _origin(obj: Any) -> str:
    """``module:qualname`` of a class or function, for messages."""
    return f"{getattr(obj, '__module__', '?')}:{getattr(obj, '__qualname__', repr(obj))}"


def _same_definition(a: Any, b: Any) -> bool:
    """Whether ``a`` and ``b`` are one definition (the same object, or a cell run again)."""
    return a is b or _origin(a) == _origin(b)


def claim(registry: dict[str, Any], name: str, obj: Any, replace: bool, who: str) -> None:
    """Put ``obj`` in ``registry`` under ``name``; another definition there needs ``replace``.

    Raises:
        ConfigError: ``name`` holds another definition (not the same object, nor one of the
            same module and qualified name: a cell run again) and ``replace`` is off; ``who``
            names the caller in the message.
    """
    if name in registry and not replace and not _same_definition(registry[name], obj):
        raise ConfigError(
            f"{who}: {name!r} is taken by {_origin(registry[name])}; choose another name, or "
            "pass replace=True"
        )
    registry[name] = obj
