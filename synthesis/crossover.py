"""A crossover from a near-optimal interior point to an optimal vertex (dense, primal).

On thin, degenerate optima the interior-point method reaches a primal feasible,
complementary point whose multipliers it cannot resolve (``docs/solvers.md``); a few pivots of
a primal active-set method from that point give a vertex whose multipliers are exact. Nothing
here is trusted: :func:`synthesis.certificate.certify` checks the result on the full LP.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg as sla

#: pivot cap of the crossover (a count, never a clock; measured 5 - 19 pivots on the suite's
#: programs: ``docs/solvers.md``)
CROSSOVER_PIVOTS = 200

__all__ = ["CROSSOVER_PIVOTS", "crossover"]


def _initial_working_set(B: np.ndarray, br: np.ndarray, w: np.ndarray, act_tol: float
                         ) -> tuple[list[int], np.ndarray]:
    """Linearly independent rows with slack <= ``act_tol`` (pivoted QR) and w projected onto
    them."""
    s = br - B @ w
    cand = np.flatnonzero(s <= act_tol)
    if not cand.size:
        return [], w
    _, R, piv = sla.qr(B[cand].T, mode="economic", pivoting=True)
    d = np.abs(np.diag(R))
    work = [int(i) for i in cand[piv[:int(np.sum(d > 1e-9 * d[0]))]]]
    BW = B[work]
    return work, w + np.linalg.lstsq(BW, br[work] - BW @ w, rcond=None)[0]


def _ratio_test(B: np.ndarray, s: np.ndarray, p: np.ndarray, work: list[int], harris: float
                ) -> tuple[int, float] | None:
    """The entering row and step length along p (None: no row blocks, the LP is unbounded).

    Harris's two-pass ratio test: the largest pivot among the rows that block within the
    feasibility tolerance ``harris`` (near-parallel rows, thin sets: the smallest ratio alone
    picks nearly singular bases)."""
    m = B.shape[0]
    Bp = B @ p
    inside = np.zeros(m, dtype=bool)
    inside[work] = True
    rising = np.flatnonzero((Bp > 1e-12 * np.linalg.norm(p)) & ~inside)
    if rising.size == 0:
        return None
    sr = np.maximum(s[rising], 0.0)
    t_cap = float(np.min((sr + harris) / Bp[rising]))
    ok_rows = np.flatnonzero(sr / Bp[rising] <= t_cap)
    pick = ok_rows[int(np.argmax(Bp[rising][ok_rows]))]
    return int(rising[pick]), float(sr[pick] / Bp[rising][pick])


def _optimal(lam_w: np.ndarray) -> bool:
    return bool(lam_w.min() >= -1e-12 * max(1.0, float(np.abs(lam_w).max())))


def crossover(B: np.ndarray, br: np.ndarray, qr: np.ndarray, w: np.ndarray, *,
              act_tol: float, harris: float = 0.0, max_pivots: int = CROSSOVER_PIVOTS
              ) -> tuple[str, np.ndarray, np.ndarray | None, int]:
    """Primal active-set (simplex) method for ``min qr.w  s.t.  B w <= br`` from a primal
    feasible, near-optimal w (the IPM's point): a crossover to an optimal vertex.

    Working set W: linearly independent rows held at equality, started from the rows with
    slack <= ``act_tol``. While ``|W| < k`` the point moves along the projected steepest
    descent direction of its face; at a vertex the multipliers ``B_W^T lam = -qr`` are solved
    (LU), the row of the most negative one leaves and the point moves along the edge
    ``B_W p = -e_j``. The ratio test over all rows picks the entering row. Optimal when every
    working multiplier is >= -1e-12 x the largest. Returns (status, w, lam, pivots) with status
    "optimal" | "unbounded" | "singular" | "max_pivots".
    """
    m, k = B.shape
    work, w = _initial_working_set(B, br, w, act_tol)
    s = br - B @ w
    pivots = 0
    while pivots < max_pivots:
        BW = B[work]
        drop: int | None = None
        if len(work) < k:
            if work:
                Q, _ = np.linalg.qr(BW.T)
                p = -(qr - Q @ (Q.T @ qr))
            else:
                p = -qr.copy()
            if np.linalg.norm(p) <= 1e-12 * (1.0 + np.linalg.norm(qr)):
                lam_w = np.linalg.lstsq(BW.T, -qr, rcond=None)[0]
                j = int(np.argmin(lam_w))
                if _optimal(lam_w):
                    lam = np.zeros(m)
                    lam[work] = lam_w
                    return "optimal", w, lam, pivots
                work.pop(j)  # leave the face of row j (its multiplier is negative)
                pivots += 1
                continue
        else:
            try:
                lu = sla.lu_factor(BW, check_finite=False)
            except (np.linalg.LinAlgError, ValueError):
                return "singular", w, None, pivots
            # the vertex itself from its rows (drift of the incremental steps would break
            # complementarity: the multipliers are ~1e4 on thin sets)
            w = sla.lu_solve(lu, br[work], check_finite=False)
            s = br - B @ w
            lam_w = sla.lu_solve(lu, -qr, trans=1, check_finite=False)
            if not (np.all(np.isfinite(lam_w)) and np.all(np.isfinite(w))):
                return "singular", w, None, pivots
            j = int(np.argmin(lam_w))
            if _optimal(lam_w):
                lam = np.zeros(m)
                lam[work] = lam_w
                return "optimal", w, lam, pivots
            e = np.zeros(k)
            e[j] = 1.0
            p = -sla.lu_solve(lu, e, check_finite=False)
            drop = j
        step = _ratio_test(B, s, p, work, harris)
        if step is None:
            return "unbounded", w, None, pivots
        enter, tmin = step
        w = w + tmin * p
        if drop is None:
            work.append(enter)
        else:
            work[drop] = enter
        s = br - B @ w
        pivots += 1
    return "max_pivots", w, None, pivots
