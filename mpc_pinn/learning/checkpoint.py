"""Versioned PINN checkpoints: architecture, normalisation and weights, checked on load.

The hidden activation is stored under ``activation``; checkpoints written before networks had
a choice of activation have no such key and load as ReLU (what they were trained with); likewise
``context`` (the inputs after the thrusts), 0 when absent.
"""

from __future__ import annotations

import dataclasses
import json
import warnings
from importlib import resources
from pathlib import Path
from typing import Any

import torch

from mpc_pinn.errors import MpcPinnError
from mpc_pinn.files import atomic_path
from mpc_pinn.learning.network import PINN, Activation
from mpc_pinn.vehicle.params import CrazyflieParams

#: Format tag stored in every checkpoint (kept from before the package layout changed, so
#: checkpoints written then still load).
FORMAT = "mpc_pinn.pinn"
VERSION = 1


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
