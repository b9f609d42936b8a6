"""Section IV-A of the paper: trajectory-dependent densities with a linear g, in weak form.

The weight of the objective is driven by the trajectory (eq. 17):
``sum_{i,k} alpha_{i,k}(x) d^{k-1} w_i / dt^{k-1} = g(phi_t(x)) = K_t g(x)``. This adds
``sigma(x) = int_0^inf K_t g(x) P_t delta_0(x) dt`` to the right-hand side of Theorem 1's
constraint (16): ``C^T rho = v + sigma``. For g in the span of stable Koopman eigenfunctions,
``g = r . theta`` with ``f . grad theta_i = lambda_i theta_i``, ``lambda_i < 0``::

    sigma = sum_i r_i theta_i sigma_{lambda_i},   (A + lambda_i) sigma_{lambda_i} = -delta_0.

For a *linear* g (the case the paper calls linear and convex) theta is the identity map, so the
closed loop must be ``f(x) = diag(lambda) x`` (its coordinates are its eigenfunctions) and r
is g's coefficient vector. Implemented here for K = 1 and one basis function b, with the
paper's Assumption 2 coefficients chosen as ``a_{0,2} = 1 / b`` and ``a_{0,1} = -a_0 / b``
(b > 0), i.e. ``w' - a_0 w = g(phi_t(x)) / b``: then ``alpha_1 = -a_0``, ``alpha_2 = 1``,
``C^T rho = -(A + a_0) rho``, ``v = w_0 delta_0`` and the constraint reads
``(A + a_0) rho = -w_0 delta_0 - sigma`` with objective ``int b rho`` (``docs/program.md``).

Everything is in the weak form of the paper program (``synthesis.program``): rho = c . Psi,
``[A rho]_i = (G c)_i`` with ``G_ik = int (f . grad psi_i) psi_k`` and ``d_i = int psi_i
delta_0``. For a linear closed loop and a polynomial dictionary ``f . grad`` keeps the degree
of every polynomial, so the moments of degree <= p of every density here are exact whenever b
has degree <= p and the dictionary's degree is at least p + 1 (theta_i psi_k must stay in it).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from densnav_data.errors import DensnavError
from estimation.dictionaries import Dictionary
from estimation.quadrature import Quadrature, gram_matrix

Field = Callable[[np.ndarray], np.ndarray]


@dataclass
class TrajectoryDensityValue:
    """The section IV-A program's densities and value for one closed loop.

    Attributes
    ----------
    value
        ``int b rho``, the predicted objective.
    rho, sigma_lambda
        Coefficients of rho (D,) and of every sigma_{lambda_i} (n, D).
    source
        ``int psi_k sigma`` (D,), the trajectory term added to the constraint.
    """

    value: float
    rho: np.ndarray
    sigma_lambda: np.ndarray
    source: np.ndarray


def closed_loop_generator(dictionary: Dictionary, quad: Quadrature, field: Field) -> np.ndarray:
    """Weak-form generator of the closed loop ``x' = field(x)``: ``G_ik = int (f . grad psi_i)
    psi_k`` (D, D), so that ``int psi_i A rho = (G c)_i`` for rho = c . Psi carried inside the
    box (zero boundary flux)."""
    X = quad.points
    lie = np.einsum("qdn,qn->qd", dictionary.grad(X), field(X))  # f . grad psi_i at nodes
    return (lie * quad.weights[:, None]).T @ dictionary.eval(X)


def check_linear_eigenfunctions(quad: Quadrature, field: Field, lam: np.ndarray,
                                tol: float = 1e-9) -> None:
    """Raise unless ``field(x) = diag(lam) x`` on the nodes, each lam < 0 (theta = identity)."""
    X = quad.points
    err = float(np.abs(field(X) - X * lam[None, :]).max())
    if err > tol * max(1.0, float(np.abs(X).max())) or np.any(lam >= 0):
        raise DensnavError(f"section IV-A with linear g needs a closed loop diag(lambda) x with "
                           f"lambda < 0 (misfit {err:.1e}, lambda {lam.tolist()})")


def trajectory_density_value(
    dictionary: Dictionary, quad: Quadrature, field: Field, delta0: np.ndarray,
    b: Callable[[np.ndarray], np.ndarray], *, lam: np.ndarray, r: np.ndarray,
    w0: float, a0: float,
) -> TrajectoryDensityValue:
    """Section IV-A's reformulation for a linear ``g(x) = r . x`` and K = 1, N = 1.

    Parameters
    ----------
    dictionary, quad
        The paper program's dictionary Psi and quadrature on the box.
    field
        The closed loop ``f(x)`` (N, n) at points (N, n); must equal ``diag(lam) x``.
    delta0
        delta_0 at the quadrature nodes (N,), so that ``d = int Psi delta_0``.
    b
        The objective's basis function b(x) > 0.
    lam, r
        The eigenvalues (n,) of the coordinates and g's coefficients (n,).
    w0, a0
        ``w(0)`` and the rate of ``w' - a_0 w = g(phi_t(x)) / b`` (a_0 < 0).

    Returns
    -------
    TrajectoryDensityValue
        rho solving ``(A + a_0) rho = -w_0 delta_0 - sigma``, the sigma_{lambda_i}
        (``(A + lambda_i) sigma_{lambda_i} = -delta_0``) and ``int b rho``.
    """
    lam, r = np.asarray(lam, dtype=float), np.asarray(r, dtype=float)
    check_linear_eigenfunctions(quad, field, lam)
    if not a0 < 0:
        raise DensnavError(f"the weight's rate a_0 must be negative, got {a0}")
    P = dictionary.eval(quad.points)
    M = gram_matrix(dictionary.eval, quad)
    G = closed_loop_generator(dictionary, quad, field)
    d = quad.integrate(P * delta0[:, None])
    sig = np.array([np.linalg.solve(G + li * M, -d) for li in lam])  # (n, D)
    theta_sigma = (P @ sig.T) * quad.points  # theta_i(x) sigma_{lambda_i}(x), theta = identity
    source = quad.integrate(P * (theta_sigma @ r)[:, None])
    rho = np.linalg.solve(G + a0 * M, -w0 * d - source)
    value = float(quad.integrate((P @ rho) * b(quad.points)))
    return TrajectoryDensityValue(value=value, rho=rho, sigma_lambda=sig, source=source)
