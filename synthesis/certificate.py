"""Optimality and unboundedness certificates of a candidate point, checked on the full LP.

Independent of whichever method produced the candidate: only the returned point (or ray), its
multipliers and the LP's original sparse matrices (:meth:`synthesis.lp.LinearProgram.matrices`)
are used (``docs/solvers.md``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

RAY_TOL = 1e-8  # largest row increase along a ray, relative to the objective's increase

__all__ = ["RAY_TOL", "Certificate", "certify", "certify_ray"]


@dataclass
class Certificate:
    """Optimality certificate of a primal-dual point for the full LP (see :func:`certify`)."""

    primal: float
    dual: float
    gap: float
    tol: float

    @property
    def ok(self) -> bool:
        return bool(max(self.primal, self.dual, self.gap) <= self.tol)

    def describe(self) -> str:
        return (f"primal {self.primal:.1e}, dual {self.dual:.1e}, gap {self.gap:.1e} "
                f"(tol {self.tol:.0e})")


def certify(mats: dict, x: np.ndarray, lam_ub: np.ndarray | None, y_eq: np.ndarray | None,
            tol: float = 1e-8) -> Certificate:
    """Check ``(x, lam_ub, y_eq)`` against the full LP ``max c.x, A_eq x = b_eq,
    A_ub x <= b_ub`` given as the sparse matrices of :meth:`LinearProgram.matrices`.

    Independent of the solver's iterate: only the returned point and multipliers and the
    original matrices are used. With rows measured in units of their Euclidean norm:

    * primal residual: largest violation of an inequality / equality row, over
      ``1 + max |b|`` (normalised);
    * dual residual: ``||c - A_ub^T lam - A_eq^T y||_inf / (1 + ||c||_inf)``, with negative
      multipliers ``lam`` counted as zero (dual feasibility ``lam >= 0``);
    * relative duality gap ``|c.x - (b_ub.lam + b_eq.y)| / (1 + |c.x| + |b_ub.lam + b_eq.y|)``.

    By weak duality the point is then optimal up to the gap plus the dual residual times
    ``||x'||_1`` for any feasible ``x'``.
    """
    c = np.asarray(mats["c"], dtype=float)
    A, b = mats["A_ub"], mats["b_ub"]
    E, e = mats["A_eq"], mats["b_eq"]
    inf = Certificate(np.inf, np.inf, np.inf, tol)
    if x is None or not np.all(np.isfinite(x)):
        return inf
    viol, scale = [0.0], [0.0]
    r_dual = c.copy()
    dobj = 0.0
    for M, rhs, mult, ineq in ((A, b, lam_ub, True), (E, e, y_eq, False)):
        if M is None or M.shape[0] == 0:
            continue
        if mult is None or not np.all(np.isfinite(mult)):
            return inf
        nrm = np.sqrt(np.asarray(M.multiply(M).sum(axis=1)).ravel())
        nrm = np.where(nrm > 0, nrm, 1.0)
        r = (M @ x - rhs) / nrm
        viol.append(float(np.max(r, initial=0.0) if ineq else np.abs(r).max(initial=0.0)))
        scale.append(float(np.abs(rhs / nrm).max(initial=0.0)))
        mult = np.maximum(mult, 0.0) if ineq else mult
        r_dual -= M.T @ mult
        dobj += float(rhs @ mult)
    pobj = float(c @ x)
    return Certificate(primal=max(viol) / (1.0 + max(scale)),
                       dual=float(np.abs(r_dual).max()) / (1.0 + float(np.abs(c).max())),
                       gap=abs(pobj - dobj) / (1.0 + abs(pobj) + abs(dobj)), tol=tol)


def certify_ray(mats: dict, ray: np.ndarray | None, tol: float = RAY_TOL) -> tuple[bool, str]:
    """Check an unboundedness certificate on the full LP: ``d`` with ``c.d > 0``,
    ``A_eq d = 0`` and ``A_ub d <= 0`` (rows in units of their Euclidean norm, d scaled to
    ``||d||_inf = 1``), each row's violation at most ``tol`` x ``c.d / ||c||_inf``. Then
    ``x + t d`` stays feasible (to that tolerance) for every t >= 0 from any feasible x while
    the objective grows without bound. Returns (ok, description)."""
    if ray is None or not np.all(np.isfinite(ray)) or not np.abs(ray).max(initial=0.0) > 0:
        return False, "no ray"
    d = ray / np.abs(ray).max()
    c = np.asarray(mats["c"], dtype=float)
    gain = float(c @ d) / max(float(np.abs(c).max()), 1e-300)
    viol = 0.0
    for M, ineq in ((mats["A_ub"], True), (mats["A_eq"], False)):
        if M is None or M.shape[0] == 0:
            continue
        nrm = np.sqrt(np.asarray(M.multiply(M).sum(axis=1)).ravel())
        r = (M @ d) / np.where(nrm > 0, nrm, 1.0)
        viol = max(viol, float(np.max(r, initial=0.0) if ineq else np.abs(r).max(initial=0.0)))
    ok = gain > 0 and viol <= tol * gain
    return ok, f"ray: objective gain {gain:.1e}, row violation {viol:.1e} (tol {tol:.0e} x gain)"
