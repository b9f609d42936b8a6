"""The least-squares solve of generator EDMD from its sufficient statistics.

``L = H (G + ridge N I)^-1`` and the vector-field coefficients from ``Hx``, Jacobi-scaled and
solved by a symmetric eigendecomposition, with the rank and condition number reported
(``docs/estimation.md``).
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np

from densnav_data.errors import DensnavError
from estimation.statistics import SufficientStatistics

__all__ = ["IllConditionedWarning", "solve_generators"]


class IllConditionedWarning(UserWarning):
    """G (the regressor Gram matrix) is ill-conditioned; a ridge is suggested."""


def solve_generators(
    stats: SufficientStatistics,
    ridge: float = 0.0,
    fit_drift: bool = True,
    cond_warn: float = 1e12,
    who: str = "EDMD",
) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """Solve ``L = H (G + ridge N I)^-1`` (and the field coefficients) from statistics.

    The ridge is relative to the per-sample statistics G / N, so it does not depend on N.
    Internally the system is Jacobi-scaled before the symmetric eigen-solve. With
    ``cond_warn = inf`` the unscaled spectrum is skipped and ``condition_number`` is that of the
    Jacobi-scaled G / N (one eigen-solve instead of two).

    Returns
    -------
    generators (m+1, D, D), fields (m+1, n, D), info
        ``fields[j, k] @ Psi(x) ~ f_j,k(x)`` (regression of xdot on z); info holds ``rank``,
        ``condition_number`` (of G / N on the regressors used), ``n_regressors``.
    """
    D, n, m, N = stats.n_features, stats.n_dims, stats.n_inputs, stats.n_samples
    P = D * (m + 1)
    cols = np.arange(P) if fit_drift else np.arange(D, P)
    p = cols.size
    if N == 0:
        raise DensnavError(f"{who}: no samples to fit")
    if not (np.isfinite(ridge) and ridge >= 0):
        raise DensnavError(f"{who}: ridge must be a finite number >= 0, got {ridge!r}")
    A = stats.G[np.ix_(cols, cols)] / N
    Bt = np.vstack([stats.H[:, cols], stats.Hx[:, cols]]).T / N  # (p, D + n)
    diag = np.diag(A).copy()
    scale = np.where(diag > 0, 1.0 / np.sqrt(np.where(diag > 0, diag, 1.0)), 1.0)
    As = A * scale[:, None] * scale[None, :]
    lam, V = np.linalg.eigh(As)
    lam_max = float(max(lam[-1], 0.0))
    tol = lam_max * p * np.finfo(float).eps * 10
    rank = int(np.sum(lam > tol))
    # cond_warn = inf (bootstrap replicates): no unscaled spectrum, the scaled one's ratio
    ends = np.linalg.eigvalsh(A)[[0, -1]] if np.isfinite(cond_warn) else lam[[0, -1]]
    cond = float(ends[1] / ends[0]) if ends[0] > 0 else float("inf")
    if rank < p and ridge <= 0:
        raise DensnavError(
            f"{who}: too few informative samples: G has rank {rank} < {p} = D(m+1) regressors "
            f"(D = {D}, m = {m}, N = {N} samples); need at least {p} samples with varied states "
            "and inputs, or a ridge > 0"
        )
    if cond > cond_warn and ridge == 0:
        suggestion = float(ends[1]) / 1e10
        warnings.warn(
            f"{who}: G is ill-conditioned (condition number {cond:.3g}); consider ridge="
            f"{suggestion:.1e} (largest eigenvalue of G/N over 1e10) or an orthonormal dictionary",
            IllConditionedWarning,
            stacklevel=3,
        )
    if ridge > 0:
        lam, V = np.linalg.eigh(As + ridge * np.diag(scale**2))
    Xs = V @ ((V.T @ (Bt * scale[:, None])) / lam[:, None])
    sol = (Xs * scale[:, None]).T  # (D + n, p)
    L = np.zeros((D, P))
    F = np.zeros((n, P))
    L[:, cols] = sol[:D]
    F[:, cols] = sol[D:]
    generators = L.reshape(D, m + 1, D).transpose(1, 0, 2).copy()
    fields = F.reshape(n, m + 1, D).transpose(1, 0, 2).copy()
    return generators, fields, {"rank": rank, "condition_number": cond, "n_regressors": p}
