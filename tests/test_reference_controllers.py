"""Stored reference runs: every registered controller flies as it did when recorded.

Each controller flies 3 s of ``square_real`` (noisy motion capture, the Kalman filter, a plant
that is not the model, seed 1) and of ``lemniscate_wind`` (ideal world, seed 1) with its
default settings, which are deterministic (no wall-clock QP cap, a fixed learner latency): on
one machine a flight repeats bit for bit. The reference keeps each flight's tracking numbers,
its QP iterations and fallbacks, and the learners' counts.

Tolerances: the counts must match exactly, the tracking numbers to a relative 1e-4. On one
machine they match exactly; 1e-4 leaves room for another machine's float rounding in the
learners' float32 networks, while a change of behaviour moves them by far more (a 1% change of
one cost weight moves the nominal MPC's position RMSE here by more than 1e-3 relative;
``tests/test_reference_run.py`` holds the nominal MPC's states far tighter).

Regenerate only after a deliberate change of behaviour, and say why in the commit::

    python tests/test_reference_controllers.py --regenerate
"""

from __future__ import annotations

import argparse
import json
import math
import sys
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


def measure(name: str, scenario: str, seed: int, duration_s: float) -> dict[str, Any]:
    """What the reference keeps of one flight."""
    s = mp.fly(scenario, name, seed=seed, duration_s=duration_s).summary()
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
    reference: dict[str, Any], name: str, scenario: str, seed: int, duration_s: float
) -> None:
    want = reference[f"{scenario}/{name}"]
    got = measure(name, scenario, seed, duration_s)
    assert set(got) == set(want)
    for key in COUNTS:
        if key in want:
            assert got[key] == want[key], (key, got[key], want[key])
    for key in FLOATS:
        assert math.isclose(got[key], want[key], rel_tol=RTOL), (key, got[key], want[key])


def test_the_reference_covers_every_controller(reference: dict[str, Any]) -> None:
    assert {k.split("/")[1] for k in reference} == set(mp.controllers())


def main() -> None:
    """``--regenerate``: fly every case and write the reference (otherwise write nothing)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--regenerate", action="store_true")
    args = parser.parse_args()
    if not args.regenerate:
        parser.error("nothing to do without --regenerate")
    out = {f"{sc}/{n}": measure(n, sc, seed, d) for n, sc, seed, d in _cases()}
    REFERENCE.write_text(json.dumps(out, indent=1, sort_keys=True) + "\n")
    print(f"wrote {REFERENCE} ({len(out)} flights)", file=sys.stderr)


if __name__ == "__main__":
    main()
