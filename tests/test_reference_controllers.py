"""Stored reference runs: every registered controller flies as it did when recorded.

Each controller flies 3 s of ``square_real`` (noisy motion capture, the Kalman filter, a plant
that is not the model, seed 1) and of ``lemniscate_wind`` (ideal world, seed 1) with its
default settings, which are deterministic (no wall-clock QP cap, a fixed learner latency): on
one machine a flight repeats bit for bit. The reference keeps each flight's tracking numbers,
its QP iterations and fallbacks, and the learners' counts.

Tolerances. On a machine like the one that made the reference (same architecture, torch CPU
capability and library versions: the ``machine`` entry) every number must match exactly: the
flights are deterministic. Elsewhere float rounding differs (torch's kernels for AVX2 and
AVX-512 sum in other orders), and a learner's gate, testing candidates on noisy data, may then
take other decisions, so there:

* the controllers without a learner keep their counts exactly and their tracking to a
  relative 1e-4 (rounding moves a flight by some 1e-12; a 1% change of one cost weight moves
  the nominal MPC's RMSE by more than 1e-3);
* the learners make the same number of updates (it depends on the samples alone), still
  accept one where they did, and track within 30% of the reference.

Regenerate only after a deliberate change of behaviour, and say why in the commit::

    python tests/test_reference_controllers.py --regenerate
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
from importlib.metadata import version
from pathlib import Path
from typing import Any

import pytest

import mpc_pinn as mp

REFERENCE = Path(__file__).resolve().parent / "data" / "reference_controllers.json"
FLIGHTS = (("square_real", 1, 3.0), ("lemniscate_wind", 1, 3.0))
FLOATS = ("pos_rmse_m", "pos_max_m")
COUNTS = (
    "crashed", "fallbacks", "qp_failures", "qp_iter_p50", "learner_updates", "learner_accepted",
    "learner_rejected", "learner_applied", "head_updates", "model_fallbacks",
)  # fmt: skip
RTOL = 1e-4
LEARNER_RTOL = 0.3
VERSIONS = ("numpy", "casadi", "osqp", "pybullet", "torch")


def machine() -> str:
    """What decides the float rounding of a flight: architecture, torch's CPU kernels, versions."""
    import torch

    parts = [platform.machine(), torch.backends.cpu.get_cpu_capability()]
    return " ".join(parts + [f"{name}=={version(name)}" for name in VERSIONS])


def measure(log: Any) -> dict[str, Any]:
    """What the reference keeps of one flight."""
    s = log.summary()
    return {k: s[k] for k in (*FLOATS, *COUNTS) if k in s}


def _cases() -> list[tuple[str, str, int, float]]:
    return [(n, sc, seed, d) for sc, seed, d in FLIGHTS for n in mp.controllers()]


@pytest.fixture(scope="module")
def reference() -> dict[str, Any]:
    if not REFERENCE.is_file():
        pytest.fail(f"{REFERENCE} is missing; make it with: python {__file__} --regenerate")
    return json.loads(REFERENCE.read_text())


@pytest.mark.parametrize(("name", "scenario", "seed", "duration_s"), _cases())
def test_controller_flies_its_stored_reference(
    reference: dict[str, Any], flown: Any, name: str, scenario: str, seed: int, duration_s: float
) -> None:
    want = reference["flights"][f"{scenario}/{name}"]
    got = measure(flown(scenario, name, seed, duration_s))
    assert set(got) == set(want)
    if reference["machine"] == machine():  # deterministic: the very same digits
        assert got == want
    elif "learner_updates" not in want:
        for key in COUNTS:
            if key in want:
                assert got[key] == want[key], (key, got[key], want[key])
        for key in FLOATS:
            assert math.isclose(got[key], want[key], rel_tol=RTOL), (key, got[key], want[key])
    else:
        assert got["crashed"] == want["crashed"] and got["fallbacks"] == want["fallbacks"]
        assert got["learner_updates"] == want["learner_updates"]
        assert (got["learner_accepted"] > 0) == (want["learner_accepted"] > 0)
        for key in FLOATS:
            assert math.isclose(got[key], want[key], rel_tol=LEARNER_RTOL), (key, got, want)


def test_the_reference_covers_every_controller(reference: dict[str, Any]) -> None:
    assert {k.split("/")[1] for k in reference["flights"]} == set(mp.controllers())


def main() -> None:
    """``--regenerate``: fly every case and write the reference (otherwise write nothing)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--regenerate", action="store_true")
    args = parser.parse_args()
    if not args.regenerate:
        parser.error("nothing to do without --regenerate")
    flights = {
        f"{sc}/{n}": measure(mp.fly(sc, n, seed=seed, duration_s=d)) for n, sc, seed, d in _cases()
    }
    out = {"machine": machine(), "flights": flights}
    REFERENCE.write_text(json.dumps(out, indent=1, sort_keys=True) + "\n")
    print(f"wrote {REFERENCE} ({len(flights)} flights)", file=sys.stderr)


if __name__ == "__main__":
    main()
