"""Versioned PINN checkpoints: architecture, normalisation and weights, checked on load.

The hidden activation is stored under ``activation``; checkpoints written before networks had
a choice of activation have no such key and load as ReLU (what they were trained with); likewise
``context`` (the inputs after the thrusts), 0 when absent.

A checkpoint also carries the vehicle parameters it was trained for (``params``). The vehicle a
controller flies is the one the user configures (a scenario's ``[model]``), which may differ:
:func:`fit_to_vehicle` decides whether the network can serve that vehicle, and gives it the
configured vehicle's physics. The rule:

* The physics (nominal) part is always the configured vehicle's: a network never brings its
  own vehicle into a controller.
* ``residual``: the prediction is the nominal step F̄(x, u) plus G a(x, u), G depending only on
  the control period and the substeps (:func:`~mpc_pinn.learning.network.output_map`), a(x, u)
  an acceleration and angular acceleration (m/s², rad/s²) read off the network. So the network
  is used as a correction on top of the configured vehicle's nominal model: the same learned
  acceleration, added to the other vehicle's dynamics. It is added as it was learned, not
  rescaled by the mass ratio (the network does not say whether what it learned was a force or
  an acceleration; a drag force learned on a lighter vehicle is then too large by the mass
  ratio until online learning corrects it).
* The network's inputs are the physical state and thrusts (N), normalised by statistics stored
  with the weights (``in_mean``, ``in_std``: for the thrusts, the mean and spread of the thrusts
  it was fitted on, centred near the trained vehicle's hover thrust). The normalisation is part
  of the learned function and is kept: re-centring it on the configured hover thrust (thrust
  relative to hover) would change what the network computes at every thrust, and what it
  learned (drag, rotor effects, a thrust mismatch) depends on the absolute thrust. What a
  heavier or lighter vehicle changes is *where* the network is evaluated: it hovers at another
  thrust. A correction is refused when the configured hover thrust lies more than
  :data:`HOVER_SPAN_STD` of the checkpoint's thrust standard deviations from the mean thrust it
  was fitted on (a ReLU network extrapolates linearly from data that never went there). For
  the shipped residual checkpoint (mean 0.0662 N, std 0.0082 N) that admits a hover thrust of
  0.042 to 0.091 N per motor: a mass of about 0.017 to 0.037 kg at g = 9.8.
* ``full``: the network alone predicts the whole derivative of the vehicle it was trained for;
  there is no nominal part to replace. It is refused when a parameter of the rigid-body
  dynamics (:data:`DYNAMICS_FIELDS`) differs.
* A different control period or number of substeps changes G and the nominal step the network
  was trained against: refused for either structure (by the controller,
  :class:`~mpc_pinn.learning.pinn_mpc.LearnedModel`, which knows its period and substeps).
* The motor time constant (``motor_tau_s``) is not part of the rigid body a network predicts
  (the MPC models the motors with states of its own): it is never compared. Parameters that
  do not enter a prediction (``thrust_to_weight``: the thrust limits; the collision cylinder)
  are reported when they differ but never refused.
"""

from __future__ import annotations

import dataclasses
import json
import math
import warnings
from importlib import resources
from pathlib import Path
from typing import Any

import torch

from mpc_pinn.errors import ConfigError, MpcPinnError
from mpc_pinn.files import atomic_path
from mpc_pinn.learning.network import PINN, Activation, Structure
from mpc_pinn.vehicle.params import CrazyflieParams
from mpc_pinn.vehicle.state import NU, NX

#: Format tag stored in every checkpoint (kept from before the package layout changed, so
#: checkpoints written then still load).
FORMAT = "mpc_pinn.pinn"
VERSION = 1

#: The parameters of the rigid-body dynamics a network predicts (the nominal step depends on
#: these only: mass, inertia, gravity, and the mixer's arm and km / kf).
DYNAMICS_FIELDS = ("mass", "inertia", "arm", "kf", "km", "gravity")

#: Parameters never compared between a checkpoint and the configured vehicle: the motor lag and
#: the command delay are not part of the rigid body (``control.mpc.rigid_params``).
UNCOMPARED_FIELDS = ("motor_tau_s", "command_delay_s")

#: How far (in the checkpoint's thrust input standard deviations) the configured vehicle's hover
#: thrust may lie from the mean thrust the network was fitted on, for the network to serve as a
#: correction of that vehicle (:func:`fit_to_vehicle`).
HOVER_SPAN_STD = 3.0


class CheckpointError(MpcPinnError):
    """A checkpoint file is missing, corrupt, of another version or of another shape."""


def save_checkpoint(net: PINN, path: str | Path, info: dict[str, Any] | None = None) -> Path:
    """Write ``net`` (architecture, normalisation, weights) and ``info`` to ``path``."""
    path = Path(path)
    blob = {
        "format": FORMAT,
        "version": VERSION,
        "structure": str(net.structure),
        "hidden": net.hidden,
        "layers": net.n_layers,
        "activation": str(net.activation),
        "context": net.context,
        "dt": net.dt,
        "substeps": net.substeps,
        "params": {
            f.name: getattr(net.params, f.name) for f in dataclasses.fields(net.params) if f.init
        },
        "state_dict": net.state_dict(),
        # Plain JSON types only, so that loading needs no pickled objects.
        "info": json.loads(json.dumps(info or {})),
    }
    with atomic_path(path) as tmp:  # an interrupted save never leaves half a checkpoint
        torch.save(blob, tmp)
    return path


def load_checkpoint(path: str | Path) -> tuple[PINN, dict[str, Any]]:
    """Read a checkpoint written by :func:`save_checkpoint`; returns the network and its info.

    Raises:
        CheckpointError: The file is unreadable, not a PINN checkpoint, of another version, or
            its tensors do not fit the architecture it declares.
    """
    path = Path(path)
    try:
        # weights_only: a file that would run code when unpickled is refused, not run. Torch
        # warns about pickle protocols of foreign files; the error below says what matters.
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            blob = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise CheckpointError(f"{path}: no such checkpoint file") from None
    except Exception as err:  # torch raises many types for a damaged file
        first = (str(err).strip().splitlines() or [""])[0]  # torch's advice runs to paragraphs
        raise CheckpointError(
            f"{path}: not a readable checkpoint ({type(err).__name__}: {first})"
        ) from err
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not an mpc_pinn PINN checkpoint")
    if blob.get("version") != VERSION:
        raise CheckpointError(
            f"{path}: checkpoint version {blob.get('version')!r}; this mpc_pinn reads {VERSION}"
        )
    try:
        raw = dict(blob["params"])
        raw["inertia"] = tuple(raw["inertia"])
        params = CrazyflieParams(**raw)
        net = PINN(
            blob["structure"],
            blob["hidden"],
            blob["layers"],
            blob["dt"],
            blob["substeps"],
            params,
            blob.get("activation", Activation.RELU),
            blob.get("context", 0),
        )
    except (KeyError, TypeError, ValueError) as err:  # ConfigError is a ValueError
        raise CheckpointError(f"{path}: bad architecture fields ({err})") from err
    state = blob.get("state_dict")
    if not isinstance(state, dict):
        raise CheckpointError(f"{path}: no weights in the checkpoint")
    expected = net.state_dict()
    for key, value in expected.items():
        if key not in state:
            raise CheckpointError(f"{path}: missing tensor {key!r}")
        if tuple(state[key].shape) != tuple(value.shape):
            raise CheckpointError(
                f"{path}: tensor {key!r} has shape {tuple(state[key].shape)}, the declared "
                f"architecture needs {tuple(value.shape)}"
            )
    extra = sorted(set(state) - set(expected))
    if extra:
        raise CheckpointError(f"{path}: unexpected tensors {extra[:3]}")
    net.load_state_dict(state)
    for key, value in net.state_dict().items():
        if value.is_floating_point() and not torch.all(torch.isfinite(value)):
            raise CheckpointError(f"{path}: tensor {key!r} has non-finite values")
    return net, dict(blob.get("info", {}))


def shipped_checkpoint(structure: str = "full") -> Path:
    """Path of the offline checkpoint shipped with the package for ``structure``."""
    return Path(str(resources.files("mpc_pinn").joinpath(f"assets/pinn_offline_{structure}.pt")))


def vehicle_differences(
    trained: CrazyflieParams, configured: CrazyflieParams
) -> dict[str, tuple[Any, Any]]:
    """The parameters that differ, by name: (the checkpoint's value, the configured one).

    In field order; :data:`UNCOMPARED_FIELDS` (the motor lag) left out. Values equal to a
    relative 1e-9 (a value written to a file and read back) count as equal.
    """
    out: dict[str, tuple[Any, Any]] = {}
    for f in dataclasses.fields(CrazyflieParams):
        if not f.init or f.name in UNCOMPARED_FIELDS:
            continue
        a, b = getattr(trained, f.name), getattr(configured, f.name)
        pairs = zip(a, b, strict=True) if isinstance(a, tuple) else ((a, b),)
        if not all(math.isclose(x, y, rel_tol=1e-9, abs_tol=0.0) for x, y in pairs):
            out[f.name] = (a, b)
    return out


def describe_differences(differences: dict[str, tuple[Any, Any]]) -> str:
    """``"mass 0.027 (checkpoint) vs 0.03 (configured), ..."``, for messages."""
    return ", ".join(
        f"{name} {a!r} (checkpoint) vs {b!r} (configured)" for name, (a, b) in differences.items()
    )


def fit_to_vehicle(
    net: PINN, params: CrazyflieParams, source: str = "PINN checkpoint"
) -> tuple[PINN, dict[str, tuple[Any, Any]]]:
    """``net`` for the configured vehicle ``params``, and how its own parameters differed.

    The network returned has ``params``' physics (:meth:`PINN.for_vehicle`) and the same
    weights and normalisation; the rule for when that is allowed is the module's docstring's.
    Give ``params`` without a motor lag (the rigid body the network's nominal part steps).

    Args:
        net: A network as loaded (its ``params`` are those it was trained for).
        params: The configured vehicle.
        source: What to name in messages (the checkpoint's path).

    Raises:
        ConfigError: ``net`` is ``full`` and a parameter of :data:`DYNAMICS_FIELDS` differs, or
            ``residual`` and the configured hover thrust lies outside the thrusts it was fitted
            on (:data:`HOVER_SPAN_STD`); the message names the differing parameters.
    """
    differences = vehicle_differences(net.params, params)
    dynamics = {k: v for k, v in differences.items() if k in DYNAMICS_FIELDS}
    if dynamics and net.structure is Structure.FULL:
        raise ConfigError(
            f"{source} is a 'full' PINN: it predicts the whole motion of the vehicle it was "
            f"trained for, with no physics part to replace, and the configured vehicle differs: "
            f"{describe_differences(dynamics)}; train a checkpoint for this vehicle, or use a "
            "'residual' one (the configured vehicle's physics plus its learned correction)"
        )
    trained_hover, hover = net.params.hover_thrust, params.hover_thrust
    if not math.isclose(trained_hover, hover, rel_tol=1e-9, abs_tol=0.0):
        mean = net.in_mean[NX : NX + NU].numpy()
        std = net.in_std[NX : NX + NU].numpy()
        off = float(max(abs(hover - mean) / std))
        if off > HOVER_SPAN_STD:
            hover_fields = {k: v for k, v in differences.items() if k in ("mass", "gravity")}
            raise ConfigError(
                f"{source} cannot correct the configured vehicle: "
                f"{describe_differences(hover_fields)} put its hover thrust at {hover:.4g} N "
                f"per motor, {off:.1f} standard deviations from the mean thrust the network was "
                f"fitted on ({float(mean.mean()):.4g} N, std {float(std.mean()):.2g} N; at most "
                f"{HOVER_SPAN_STD:g} allowed); train a checkpoint for this vehicle"
            )
    return net.for_vehicle(params), differences
