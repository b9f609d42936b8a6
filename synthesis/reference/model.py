"""The problem as the reference bound sees it: objective terms, hard obstacles, linear dynamics.

The transcription needs linear dynamics ``x' = A x + a + B u``; :func:`identify_linear` reads
them off the vector fields (an error names what is not linear), and :func:`discretisation`
gives the exact step under a constant input.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import scipy.linalg

from densnav_data.errors import DensnavError
from estimation.operators import single_integrator

FieldsFn = Callable[[np.ndarray], np.ndarray]
Policy = Callable[[np.ndarray, float], np.ndarray]


def objective_terms(problem: Any) -> list[Any]:
    terms = list(getattr(problem, "terms", []))
    if not terms:
        raise DensnavError("reference: problem has no objective terms")
    return terms


def basis_of(term: Any) -> Callable[[np.ndarray], np.ndarray]:
    return term.basis


def weight_of(term: Any) -> Callable[[np.ndarray], np.ndarray]:
    return lambda t: np.asarray(term.weight.value(np.asarray(t, dtype=float)), dtype=float)


def hard_regions(problem: Any) -> list[Any]:
    """The fixed hard sets. Moving sets are left out: the reference is then the optimum
    without them, an upper bound on what any policy avoiding them achieves."""
    regions = getattr(problem, "unsafe", []) or []
    return [r for r in regions if float(getattr(r, "gamma", 0.0)) == 0.0
            and not getattr(r, "moving", False)]


def attribute(obj: Any, *names: str) -> Any:
    for nm in names:
        if obj is None:
            return None
        if isinstance(obj, dict) and nm in obj:
            return obj[nm]
        if hasattr(obj, nm) and not callable(getattr(obj, nm)):
            return getattr(obj, nm)
    return None


def default_fields(problem: Any, fields_fn: FieldsFn | None) -> FieldsFn:
    """``fields_fn``, else the single integrator's for a velocity robot."""
    if fields_fn is not None:
        return fields_fn
    if problem.robot_kind.single_integrator:
        return single_integrator(problem.box.n).fields
    raise DensnavError(
        f"reference: robot {problem.robot!r} ({problem.robot_kind.name}) has no built-in model; "
        "pass fields_fn (X -> (N, m+1, n))"
    )


def identify_linear(fields_fn: FieldsFn, box: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``x' = A x + a + B u`` from the vector fields (DensnavError if not of that form)."""
    rng = np.random.default_rng(12345)
    Xs = box.sample(rng, 24) if hasattr(box, "sample") else rng.uniform(box.lo, box.hi, (24, box.n))
    F = np.asarray(fields_fn(Xs), dtype=float)
    N, m1, n = F.shape
    B = F[0, 1:, :].T  # (n, m)
    scale = max(1.0, float(np.abs(F).max()))
    if np.abs(F[:, 1:, :] - F[:1, 1:, :]).max() > 1e-8 * scale:
        raise DensnavError("reference: input fields are not constant; the transcription needs "
                           "linear dynamics x' = A x + a + B u")
    Z = np.hstack([Xs, np.ones((N, 1))])
    coef, *_ = np.linalg.lstsq(Z, F[:, 0, :], rcond=None)
    if np.abs(Z @ coef - F[:, 0, :]).max() > 1e-8 * scale:
        raise DensnavError("reference: drift is not affine; the transcription needs linear "
                           "dynamics x' = A x + a + B u")
    return coef[:n].T, coef[n], B


def is_single_integrator(A: np.ndarray, a: np.ndarray, B: np.ndarray) -> bool:
    n = A.shape[0]
    return (B.shape == (n, n) and np.allclose(A, 0) and np.allclose(a, 0)
            and np.allclose(B, np.eye(n)))


def discretisation(A: np.ndarray, a: np.ndarray, B: np.ndarray
                    ) -> Callable[[float], tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """``tau -> (E, G, g)``: the exact step ``x(tau) = E x + G u + g`` of ``x' = A x + a + B u``
    under a constant input (one matrix exponential of the augmented system)."""
    n, m = B.shape
    aug = np.zeros((n + m + 1, n + m + 1))
    aug[:n, :n], aug[:n, n:n + m], aug[:n, n + m] = A, B, a

    def disc(tau: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        E = scipy.linalg.expm(aug * tau)
        return E[:n, :n], E[:n, n:n + m], E[:n, n + m]

    return disc


def basis_value_grad(b: Callable[[np.ndarray], np.ndarray], X: np.ndarray,
                     fd_step: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """``b(X)`` (N,) and its gradient (N, n): in closed form for a Gaussian basis
    (``amplitude exp(-scale ||x - c||^2)``), else by central differences of step ``fd_step``."""
    val = np.asarray(b(X), dtype=float)
    if getattr(b, "kind", None) == "gaussian":
        return val, -2.0 * float(b.scale) * (X - b.center) * val[:, None]
    g = np.empty_like(X)
    for j in range(X.shape[1]):
        e = np.zeros(X.shape[1])
        e[j] = fd_step
        g[:, j] = (np.asarray(b(X + e), dtype=float) - np.asarray(b(X - e), dtype=float)) / (
            2 * fd_step)
    return val, g


def weighted_bases(terms: list[Any], X: np.ndarray, C: np.ndarray, grad: bool = True,
                   fd_step: float = 1e-6) -> tuple[np.ndarray, np.ndarray | None]:
    """Per-row ``sum_i sum_q C[i, q] b_i(X[:, q])`` and its gradient in X
    (:func:`basis_value_grad`; None when ``grad`` is False); X (R, Q, n), C (I, Q)."""
    R, Q, n = X.shape
    flat = X.reshape(-1, n)
    val = np.zeros(R * Q)
    g = np.zeros((R * Q, n)) if grad else None
    for term, c in zip(terms, C, strict=True):
        w = np.tile(c, R)
        if g is None:
            val += w * np.asarray(basis_of(term)(flat), dtype=float)
            continue
        v, gb = basis_value_grad(basis_of(term), flat, fd_step)
        val += w * v
        g += w[:, None] * gb
    J = val.reshape(R, Q).sum(axis=1)
    return J, None if g is None else g.reshape(R, Q, n)


def linearise(fields_fn: FieldsFn, x: np.ndarray, eps: float = 1e-6
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``x' ~ A x + a + B u`` about the point x (n,) (central differences of the drift; the
    input fields at x); exact for linear dynamics."""
    n = x.shape[0]
    P = np.vstack([x, x + eps * np.eye(n), x - eps * np.eye(n)])
    F = np.asarray(fields_fn(P), dtype=float)
    A = ((F[1:n + 1, 0, :] - F[n + 1:, 0, :]) / (2 * eps)).T
    return A, F[0, 0, :] - A @ x, F[0, 1:, :].T


def rk4_step(fields_fn: FieldsFn, dt: float, substeps: int = 4
             ) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """``(X (R, n), U (R, m)) -> X(t + dt)`` under the held input by ``substeps`` RK4 steps of
    ``x' = f_0(x) + sum_j f_j(x) u_j``."""
    h = dt / substeps

    def f(X: np.ndarray, U: np.ndarray) -> np.ndarray:
        F = np.asarray(fields_fn(X), dtype=float)
        return F[:, 0] + np.einsum("rj,rjn->rn", U, F[:, 1:])

    def step(X: np.ndarray, U: np.ndarray) -> np.ndarray:
        for _ in range(substeps):
            k1 = f(X, U)
            k2 = f(X + 0.5 * h * k1, U)
            k3 = f(X + 0.5 * h * k2, U)
            X = X + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + f(X + h * k3, U))
        return X

    return step
