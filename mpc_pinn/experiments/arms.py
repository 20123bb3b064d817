"""The continual-learning study's arms: what each flies or learns with, and their variants.

Light on purpose (the command line lists the arms in its help): it imports nothing heavy.

* :data:`LOOP_ARMS`: the closed loop's controller configurations
  (:mod:`~mpc_pinn.experiments.loop_study`);
* :data:`STREAM_ARMS`: the stream's learner configurations
  (:mod:`~mpc_pinn.experiments.stream_study`);
* a swept setting makes a variant of each arm that has it, labelled
  ``"cbp learner.maturity=50"`` (:func:`setting_grid`, :func:`variant_label`).
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from mpc_pinn.errors import ConfigError

_RECORD = {"record_prediction_error": True}
_NO_GATE = {"learner.gate": False, "learner.monitor": False}


@dataclass(frozen=True)
class LoopArm:
    """One controller configuration of the closed loop.

    Attributes:
        controller: Registry name.
        overrides: Settings by dotted key (as ``--set``), over the study's.
        reset: Restart the learner from the frozen network at the scenario's event times
            (``learner.reset_at_s``).
    """

    controller: str
    overrides: Mapping[str, Any] = field(default_factory=dict)
    reset: bool = False


#: The closed loop's arms by label. ``frozen``, ``cbp``, ``adam``, ``reset`` and the gate-off
#: pair are the continual-learning comparison; the hybrids and the non-learning baselines
#: ``dob``, ``offset-free`` and ``pinn-offline-dob`` (the frozen PINN with the observer, the
#: learning hybrid without its learning) are there for the tracking comparison.
LOOP_ARMS: dict[str, LoopArm] = {
    "frozen": LoopArm("pinn-offline", _RECORD),
    "cbp": LoopArm("pinn-online", _RECORD),
    "adam": LoopArm("pinn-online-adam", _RECORD),
    "reset": LoopArm("pinn-online", _RECORD, reset=True),
    "cbp-nogate": LoopArm("pinn-online", _RECORD | _NO_GATE),
    "adam-nogate": LoopArm("pinn-online-adam", _RECORD | _NO_GATE),
    "pinn-online-dob": LoopArm("pinn-online-dob", _RECORD),
    "pinn-online-kf": LoopArm("pinn-online-kf", _RECORD),
    "dob": LoopArm("dob"),
    "offset-free": LoopArm("offset-free"),
    "pinn-offline-dob": LoopArm("pinn-offline-dob", _RECORD),
}


@dataclass(frozen=True)
class StreamArm:
    """One learner configuration of the stream.

    Attributes:
        learns: Whether it learns (False: the frozen network predicts throughout).
        overrides: :class:`~mpc_pinn.learning.config.LearnerConfig` fields changed.
        reset: Restart from the frozen network at every regime change of the stream (each
            flight's start and each of its events).
    """

    learns: bool = True
    overrides: Mapping[str, Any] = field(default_factory=dict)
    reset: bool = False


_STREAM_NO_GATE = {"gate": False, "monitor": False}
#: The stream's arms by label: each learning rule with the gate (and monitor) on, and off.
STREAM_ARMS: dict[str, StreamArm] = {
    "frozen": StreamArm(learns=False),
    "cbp": StreamArm(),
    "adam": StreamArm(overrides={"cbp": False}),
    "reset": StreamArm(reset=True),
    "cbp-nogate": StreamArm(overrides=_STREAM_NO_GATE),
    "adam-nogate": StreamArm(overrides={"cbp": False, **_STREAM_NO_GATE}),
    "reset-nogate": StreamArm(overrides=_STREAM_NO_GATE, reset=True),
}

#: (CBP arm, Adam arm) pairs of the verdicts.
VERDICT_PAIRS = (("cbp", "adam"), ("cbp-nogate", "adam-nogate"))


def check_arms(names: Sequence[str], known: Mapping[str, Any], name: str) -> list[str]:
    """``names`` as a list, refusing an empty list, an unknown name or a repeated one.

    Raises:
        ConfigError: Starting with ``name`` (the parameter that gave the arms).
    """
    names = list(names)
    if not names:
        raise ConfigError(f"{name}: no arms given; available: {', '.join(known)}")
    for arm in names:
        if arm not in known:
            raise ConfigError(f"{name}: unknown arm {arm!r}; available: {', '.join(known)}")
    if len(set(names)) < len(names):
        raise ConfigError(f"{name} names an arm twice: {','.join(names)}")
    return names


def setting_grid(keys: Sequence[str], swept: Mapping[str, Sequence[Any]]) -> list[dict[str, Any]]:
    """Every combination of the swept ``keys``' values (one empty one without keys)."""
    keys = sorted(keys)
    return [dict(zip(keys, values, strict=True)) for values in
            itertools.product(*(swept[k] for k in keys))]  # fmt: skip


def variant_label(arm: str, values: Mapping[str, Any]) -> str:
    """An arm's variant by its swept values: ``"cbp learner.maturity=50"``."""
    from mpc_pinn.experiments.sweep import spelled

    return " ".join([arm, *(f"{k}={spelled(v)}" for k, v in sorted(values.items()))])


def learns(controller: str) -> bool:
    """Whether the registered ``controller`` learns online (its settings have a learner)."""
    from mpc_pinn.experiments.registry import entry
    from mpc_pinn.tables import has_key

    return has_key(entry(controller).settings_class(), "learner.lr")
