"""Section IV-A (trajectory-dependent densities, linear g): the weak-form prediction against an
RK4 closed loop."""

from __future__ import annotations

import numpy as np
import pytest

from densnav_data.errors import DensnavError
from densnav_data.geometry import Box
from estimation.dictionaries import make_dictionary
from estimation.quadrature import box_quadrature
from synthesis.trajectory import trajectory_density_value

LAM = np.array([-1.0, -0.6])  # closed loop x' = diag(LAM) x, e.g. x' = u with u = diag(LAM) x
R = np.array([0.8, -0.5])  # g(x) = R . x
W0, A0 = 1.0, -0.5


def field(X: np.ndarray) -> np.ndarray:
    return X * LAM[None, :]


def b(X: np.ndarray) -> np.ndarray:
    return 1.0 + 0.5 * X[:, 0] + 0.3 * X[:, 1] ** 2


def delta0(X: np.ndarray) -> np.ndarray:
    return np.exp(-((X[:, 0] - 0.5) ** 2 + (X[:, 1] + 0.3) ** 2) / (2 * 0.2 ** 2))


def simulated_value(nodes: np.ndarray, mass: np.ndarray, h: float) -> float:
    """``sum_q mass_q [w0 F(x_q) + int_0^inf F(phi_t x_q) g(phi_2t x_q) dt]`` with
    ``F(y) = int_0^inf e^{a0 s} b(phi_s y) ds``: what ``int b rho`` means for
    ``rho = int e^{a0 s} P_s (w0 delta0 + sigma) ds`` and ``int h sigma = int int
    h(phi_t x) g(phi_t phi_t x) delta0(x) dx dt``. RK4 paths, trapezoid rules in s and t."""
    n_t, n_s = int(20.0 / h), int(40.0 / h)
    X = [nodes]
    for _ in range(2 * n_t + n_s):
        x = X[-1]
        k1 = field(x)
        k2 = field(x + h / 2 * k1)
        k3 = field(x + h / 2 * k2)
        k4 = field(x + h * k3)
        X.append(x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4))
    path = np.array(X)  # (steps, Q, n)
    bk = np.array([b(x) for x in path])  # (steps, Q)
    S = np.zeros_like(bk)  # S_j = sum_i e^{a0 i h} b_{i+j}, by backward recursion
    S[-1] = bk[-1]
    for j in range(len(bk) - 2, -1, -1):
        S[j] = bk[j] + np.exp(A0 * h) * S[j + 1]
    F = h * (S - bk / 2)  # trapezoid of int_0^inf e^{a0 s} b(phi_{s+t_j} x) ds
    g2 = path[: 2 * n_t + 1 : 2] @ R  # g(phi_{2 t_j} x), j = 0..n_t
    inner = F[: n_t + 1] * g2
    traj = h * (inner.sum(axis=0) - inner[0] / 2)
    return float(mass @ (W0 * F[0] + traj))


@pytest.fixture(scope="module")
def setup():
    box = Box((-1.0, -1.0), (1.0, 1.0))
    return make_dictionary("legendre:4", box), box_quadrature(box, 12)


def test_section_iva_prediction_matches_rk4_closed_loop(setup):
    """The paper's ``(A + a0) rho = -w0 delta0 - r . diag(sigma_lambda) theta`` predicts
    ``int b rho``; the RK4 closed loop, Richardson-extrapolated over h and h/2 (trapezoid error
    c h^2 + O(h^4)), agrees within the h^2 term's size |J_h - J_h/2|."""
    dic, quad = setup
    d0 = delta0(quad.points)
    res = trajectory_density_value(dic, quad, field, d0, b, lam=LAM, r=R, w0=W0, a0=A0)
    mass = quad.weights * d0
    j1, j2 = simulated_value(quad.points, mass, 0.04), simulated_value(quad.points, mass, 0.02)
    richardson = (4 * j2 - j1) / 3
    print(f"predicted {res.value:.10f} rk4 h=0.04 {j1:.10f} h=0.02 {j2:.10f} "
          f"extrapolated {richardson:.10f}")
    assert abs(richardson - res.value) <= abs(j1 - j2)
    # the trajectory term matters: without it (r = 0) the value moves by far more than that
    base = trajectory_density_value(dic, quad, field, d0, b, lam=LAM, r=0 * R, w0=W0, a0=A0)
    assert abs(base.value - res.value) > 1e3 * abs(j1 - j2)
    # int x_i sigma_lambda_i closed form: (2 lambda_i) int x_i sigma = -int x_i delta0
    P = dic.eval(quad.points)
    for i in range(2):
        got = quad.integrate((P @ res.sigma_lambda[i]) * quad.points[:, i])
        np.testing.assert_allclose(got, -(mass @ quad.points[:, i]) / (2 * LAM[i]), rtol=1e-10)


def test_section_iva_refuses_a_nonlinear_closed_loop(setup):
    dic, quad = setup
    with pytest.raises(DensnavError, match="diag\\(lambda\\) x"):
        trajectory_density_value(dic, quad, lambda X: X ** 3 * LAM, delta0(quad.points), b,
                                 lam=LAM, r=R, w0=W0, a0=A0)
