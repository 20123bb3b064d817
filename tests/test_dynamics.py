"""The CasADi and torch forms of the nominal dynamics agree; basic physics holds."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation
from torch.func import jacrev, vmap

from mpc_pinn.vehicle.dynamics_casadi import ca_continuous, ca_quat_to_rotmat, casadi_function
from mpc_pinn.vehicle.dynamics_torch import TorchDynamics, th_quat_to_rotmat
from mpc_pinn.vehicle.params import CRAZYFLIE, CrazyflieParams
from mpc_pinn.vehicle.state import make_state, quat_to_rotmat

DT = 1.0 / 48.0
N = 1000


def random_states(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Random states over the flight envelope and thrusts in [0, F_max]."""
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    x = np.concatenate(
        [
            rng.uniform(-2, 2, (n, 3)),
            q,
            rng.uniform(-3, 3, (n, 3)),
            rng.uniform(-8, 8, (n, 3)),
        ],
        axis=1,
    )
    u = rng.uniform(0.0, CRAZYFLIE.max_thrust, (n, 4))
    return x, u


def rel_err(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))


@pytest.mark.parametrize(("kind", "substeps"), [("continuous", 1), ("rk4", 1), ("plant", 5)])
def test_casadi_and_torch_agree_in_value_and_jacobian(kind: str, substeps: int) -> None:
    rng = np.random.default_rng(0)
    x, u = random_states(rng, N)
    f = casadi_function(CRAZYFLIE, kind, dt=DT, substeps=substeps)
    xs, us = ca.SX.sym("x", 13), ca.SX.sym("u", 4)
    y = f(xs, us)
    jac = ca.Function("j", [xs, us], [ca.jacobian(y, xs), ca.jacobian(y, us)]).map(N)
    y_ca = np.asarray(f.map(N)(x.T, u.T)).T
    jx_ca, ju_ca = (np.asarray(j) for j in jac(x.T, u.T))
    jx_ca = jx_ca.reshape(13, N, 13).transpose(1, 0, 2)
    ju_ca = ju_ca.reshape(13, N, 4).transpose(1, 0, 2)

    dyn = TorchDynamics(CRAZYFLIE)

    def step(xt: torch.Tensor, ut: torch.Tensor) -> torch.Tensor:
        if kind == "continuous":
            return dyn.continuous(xt, ut)
        if kind == "rk4":
            return dyn.rk4(xt, ut, DT)
        return dyn.plant(xt, ut, DT, substeps)

    xt = torch.tensor(x, dtype=torch.float64)
    ut = torch.tensor(u, dtype=torch.float64)
    y_th = step(xt, ut).numpy()
    jx_th, ju_th = vmap(jacrev(step, argnums=(0, 1)))(xt, ut)

    # Measured: at most 6.7e-16 (values and Jacobians, all three kinds): the same formulas in
    # another order of operations. 1e-12 leaves over 1000 times that for other kernels or CPUs.
    assert rel_err(y_th, y_ca) <= 1e-12
    assert rel_err(jx_th.numpy(), jx_ca) <= 1e-12
    assert rel_err(ju_th.numpy(), ju_ca) <= 1e-12


def test_rotation_matrices_agree_across_backends() -> None:
    rng = np.random.default_rng(1)
    q = rng.normal(size=(50, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    qs = ca.SX.sym("q", 4)
    f = ca.Function("r", [qs], [ca_quat_to_rotmat(qs)])
    r_ca = np.stack([np.asarray(f(qi)) for qi in q])
    r_th = th_quat_to_rotmat(torch.tensor(q)).numpy()
    np.testing.assert_allclose(r_th, r_ca, atol=1e-14)
    np.testing.assert_allclose(quat_to_rotmat(q), r_ca, atol=1e-14)
    # The written-out numpy form against scipy, on quaternions of any norm, one and many.
    raw = 3.0 * rng.normal(size=(2, 25, 4))
    want = Rotation.from_quat(raw.reshape(-1, 4), scalar_first=True).as_matrix()
    np.testing.assert_allclose(quat_to_rotmat(raw).reshape(-1, 3, 3), want, atol=1e-14)
    np.testing.assert_allclose(quat_to_rotmat(raw[1, 3]), want[28], atol=1e-14)


def test_hover_is_an_equilibrium() -> None:
    x = make_state(pos=[0.3, -0.2, 1.0])
    u = CRAZYFLIE.hover_input()
    f = casadi_function(CRAZYFLIE)
    assert np.all(np.asarray(f(x, u)).ravel() == 0.0)
    for kind in ("rk4", "plant"):
        g = casadi_function(CRAZYFLIE, kind, dt=DT, substeps=5)
        np.testing.assert_array_equal(np.asarray(g(x, u)).ravel(), x)
    # A heavier vehicle is not at equilibrium at the default hover thrust: the test can fail.
    heavy = casadi_function(CrazyflieParams(mass=0.03))
    assert np.asarray(heavy(x, u)).ravel()[9] < -0.5


def test_mixing_matrix_maps_known_torques() -> None:
    m = CRAZYFLIE.mixing_matrix
    f = np.array([0.0, 0.0, 1.0, 1.0])  # motors 2, 3 sit at +y: positive roll torque
    assert m[1] @ f > 0 and abs(m[2] @ f) < 1e-15
    f = np.array([0.0, 1.0, 1.0, 0.0])  # motors 1, 2 sit at -x: positive pitch torque
    assert m[2] @ f > 0 and abs(m[1] @ f) < 1e-15
    np.testing.assert_allclose(m[0], 1.0)


def test_rk4_keeps_unit_quaternion_over_one_second() -> None:
    """Renormalised RK4 keeps |q| = 1; plain RK4 drifts measurably, so renormalising matters."""
    x0 = make_state(pos=[0, 0, 1], omega=[6.0, -4.0, 3.0])
    u = CRAZYFLIE.hover_input() + np.array([0.01, -0.01, 0.005, -0.002])
    step = casadi_function(CRAZYFLIE, "rk4", dt=DT)
    xs, us = ca.SX.sym("x", 13), ca.SX.sym("u", 4)
    h = DT
    k1 = ca_continuous(xs, us, CRAZYFLIE)
    k2 = ca_continuous(xs + h / 2 * k1, us, CRAZYFLIE)
    k3 = ca_continuous(xs + h / 2 * k2, us, CRAZYFLIE)
    k4 = ca_continuous(xs + h * k3, us, CRAZYFLIE)
    raw = ca.Function("raw", [xs, us], [xs + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)])
    x, y = x0, x0
    for _ in range(48):
        x = np.asarray(step(x, u)).ravel()
        y = np.asarray(raw(y, u)).ravel()
        assert abs(np.linalg.norm(x[3:7]) - 1.0) <= 1e-13  # 1.1e-16 measured: rounding only
    # Plain RK4's drift is its truncation error, not rounding: 1.4265e-4 after one second,
    # reproducible to many digits, so 1% pins it while staying clear of any machine effect.
    drift = abs(np.linalg.norm(y[3:7]) - 1.0)
    assert drift == pytest.approx(1.4265e-4, rel=0.01)


def test_rk4_and_plant_steps_converge_to_each_other() -> None:
    """Both discretisations approach the exact flow: their gap shrinks with the step."""
    rng = np.random.default_rng(3)
    x, u = random_states(rng, 1)
    x, u = x[0], u[0]
    gaps = []
    for dt in (DT, DT / 4):
        a = np.asarray(casadi_function(CRAZYFLIE, "rk4", dt=dt)(x, u)).ravel()
        b = np.asarray(casadi_function(CRAZYFLIE, "plant", dt=dt, substeps=5)(x, u)).ravel()
        gaps.append(np.max(np.abs(a - b)))
    assert gaps[1] < gaps[0] / 3.0


def test_numpy_quaternion_helpers_equal_the_casadi_forms() -> None:
    from mpc_pinn.vehicle.dynamics_casadi import ca_quat_exp, ca_quat_mul
    from mpc_pinn.vehicle.state import quat_conj, quat_exp, quat_log, quat_mul

    rng = np.random.default_rng(5)
    a_s, b_s, phi_s = ca.SX.sym("a", 4), ca.SX.sym("b", 4), ca.SX.sym("phi", 3)
    mul = ca.Function("mul", [a_s, b_s], [ca_quat_mul(a_s, b_s)])
    exp = ca.Function("exp", [phi_s], [ca_quat_exp(phi_s)])
    for scale in (1e-6, 0.3, 2.5):  # the series branch near zero, and beyond
        a, b = rng.normal(size=4), rng.normal(size=4)
        phi = scale * rng.normal(size=3)
        np.testing.assert_allclose(quat_mul(a, b), np.asarray(mul(a, b)).ravel(), atol=1e-14)
        np.testing.assert_allclose(quat_exp(phi), np.asarray(exp(phi)).ravel(), atol=1e-14)
        # The log takes the shorter way round: back to phi while |phi| < π.
        short = phi if np.linalg.norm(phi) < np.pi else phi * (1 - 2 * np.pi / np.linalg.norm(phi))
        np.testing.assert_allclose(quat_log(quat_exp(phi)), short, rtol=1e-9, atol=1e-15)
        q = a / np.linalg.norm(a)
        np.testing.assert_allclose(quat_mul(q, quat_conj(q)), [1, 0, 0, 0], atol=1e-15)
