"""Fast exact paths for the navigation LP: a verified dense interior-point method, and
constraint generation on the rows it predicts.

The program of :mod:`synthesis.program` has ~5 G dense grid rows (control bound, positivity,
envelope, no-outflow) over ~3 D columns, of which only ~n - n_eq are active at a vertex
(measured, legendre:13 on example2-wide: 222 of 2700). General sparse solvers spend their time
on the dense rows (HiGHS 2.0 s, Clarabel 2.6 s there). This module solves the same LP as follows:

1. **Dense IPM** (:func:`dense_ipm`): Mehrotra predictor-corrector with Gondzio correctors in
   numpy on the full LP. The equalities are eliminated once by an orthonormal null-space basis
   (every iterate satisfies them), the rows are normalised, and the normal matrix
   ``(A N)^T S^-1 Lam (A N)`` is one BLAS syrk per iteration with a regularised Cholesky
   (``scipy.linalg.cho_factor``) and iterative refinement. It fails fast (stall detection
   after a few iterations, a time budget) and detects unboundedness (an improving ray).
   On thin, degenerate optima (RBF D = 101: multipliers ~1e4, the normal equations cannot
   resolve the dual residual below ~1e-6) its primal feasible, complementary point is
   **crossed over** to an optimal vertex (:func:`_crossover`, a dense primal active-set
   method with Harris's ratio test; measured 6 pivots, ~10 ms there).
2. **Certificate** (:func:`certify`, :func:`certify_ray`): the IPM's point and multipliers are
   checked on the original sparse full-grid matrices, independently of the iterate: relative
   primal residual, dual residual and duality gap <= 1e-8 make the point optimal for the full
   LP (weak duality), and it is returned as the solution. A ray with ``c.d > 0``,
   ``A_eq d = 0``, ``A_ub d <= 0`` proves the LP unbounded.
3. Otherwise, when the IPM converged but was not verified, **constraint generation**: the
   user's solver (HiGHS / Clarabel) on all equality rows plus the IPM's predicted active
   inequality rows and every small row group (safety integrals); every full-grid row is
   evaluated at the working solution; rows violated by more than ``feas_tol`` (relative to the
   row's largest coefficient) are added and the working LP re-solved, until none is.

Exactness of 3: the working LP is a relaxation of the full-grid LP (a subset of its rows). Its
optimum z* also satisfies every full-grid row, so z* is feasible for the full LP and at least
as good as any full-LP point: it is optimal for the full-grid LP, to the solver's and
``feas_tol``'s tolerance. Anything inconclusive (IPM stalled, unbounded or failed working LP,
too many rounds) falls back to the one-shot full solve, so statuses and infeasibility hints
are the solver's.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla
import scipy.linalg.blas as blas

from synthesis.lp import LinearProgram

REG = 1e-10  # primal regularisation of the normal matrix (rows have unit norm)
REFINE = 3  # refinement steps of each Newton direction against the dual equation ...
REFINE_FROM = 1e-3  # ... once the IPM's merit is below this (one step before)
POLISH_FROM = 1e-5  # a failed IPM run is still polished below this merit
GONDZIO = 2  # centrality correctors per iteration
RAY_FROM = 1e3  # a non-converged iterate this much larger than the start is tested as a ray
RAY_TOL = 1e-8  # largest row increase along a ray, relative to the objective's increase
SMALL_GROUP = 8  # row groups with at most this many rows are always in the working set
# rows with slack below this (x (1 + max |b|)) start the crossover's working set; the next
# value is tried when the vertex found fails the internal checks
CROSSOVER_ACT = (1e-9, 0.0)
HARRIS = 1e-10  # feasibility tolerance of the crossover's ratio test (x (1 + max |b|))
CROSSOVER_PIVOTS = 600  # pivot cap of the crossover (measured: 16 pivots on RBF D = 101)


@dataclass
class DenseRowBlocks:
    """The inequality rows of a program as dense per-group, per-block parts (row-normalised).

    ``parts[g]`` is a list of ``(column slice, (R_g, width) array)``; rows of group g occupy
    ``rows[g]`` of the stacked ``A_ub`` (the order of :meth:`LinearProgram.matrices`). Each
    row is divided by its Euclidean norm (``norms``), so slacks are distances in z.
    """

    n: int
    rows: list[slice]
    parts: list[list[tuple[slice, np.ndarray]]]
    b: np.ndarray
    norms: np.ndarray
    names: list[str]

    @classmethod
    def from_program(cls, lp: LinearProgram, drop: set[str] | None = None) -> DenseRowBlocks:
        drop = drop or set()
        rows, parts, bs, norms, names = [], [], [], [], []
        start = 0
        for g, gparts, b in lp.row_groups("ub"):
            if g.name in drop:
                continue
            dense = [(s, np.asarray(Mb.toarray(), dtype=float)) for s, Mb in gparts]
            nrm = np.sqrt(sum(np.einsum("ij,ij->i", M, M) for _, M in dense))
            nrm = np.where(nrm > 0, nrm, 1.0)
            parts.append([(s, M / nrm[:, None]) for s, M in dense])
            rows.append(slice(start, start + b.shape[0]))
            start += b.shape[0]
            bs.append(b / nrm)
            norms.append(nrm)
            names.append(g.name)
        b = np.concatenate(bs) if bs else np.zeros(0)
        return cls(lp.n_variables, rows, parts, b, np.concatenate(norms) if norms else b, names)

    @property
    def n_rows(self) -> int:
        return int(self.b.shape[0])

    def matvec(self, x: np.ndarray) -> np.ndarray:
        out = np.zeros(self.n_rows)
        for r, gparts in zip(self.rows, self.parts, strict=True):
            for s, M in gparts:
                out[r] += M @ x[s]
        return out

    def rmatvec(self, y: np.ndarray) -> np.ndarray:
        out = np.zeros(self.n)
        for r, gparts in zip(self.rows, self.parts, strict=True):
            for s, M in gparts:
                out[s] += M.T @ y[r]
        return out

    def times(self, N: np.ndarray) -> np.ndarray:
        """``A_ub @ N`` (dense, row-normalised) for an (n, k) matrix N."""
        out = np.zeros((self.n_rows, N.shape[1]))
        for r, gparts in zip(self.rows, self.parts, strict=True):
            for s, M in gparts:
                out[r] += M @ N[s]
        return out


@dataclass
class IPMResult:
    """Outcome of :func:`dense_ipm`.

    ``lam``/``slack`` are in the row-normalised scaling of ``rows``; ``lam_ub`` and ``y_eq``
    are the multipliers of the *original* rows (``A_ub^T lam_ub + A_eq^T y_eq = c`` at a dual
    feasible point), which :func:`certify` checks.
    """

    status: str  # "optimal" | "unbounded" | "stalled" | "max_iter" | "numerical" | "budget"
    #              | "dual residual"
    x: np.ndarray
    slack: np.ndarray
    lam: np.ndarray
    iterations: int
    lam_ub: np.ndarray | None = None
    y_eq: np.ndarray | None = None
    ray: np.ndarray | None = None  # improving recession direction when status "unbounded"
    seconds: float = 0.0
    pivots: int = 0  # crossover pivots (0: the IPM's own point)


def _null_space(E: np.ndarray, e: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray,
                                                                  np.ndarray, np.ndarray]:
    """Orthonormal null-space basis N of E, the least-norm x0 with E x0 = e, and the QR
    factors ``E^T = Q1 R`` (to recover the equality multipliers)."""
    if E.shape[0] == 0:
        return np.eye(n), np.zeros(n), np.zeros((n, 0)), np.zeros((0, 0))
    Q, R = np.linalg.qr(E.T, mode="complete")
    meq = E.shape[0]
    d = np.abs(np.diag(R[:meq, :meq]))
    if d.min(initial=np.inf) <= 1e-10 * d.max(initial=0.0):
        raise np.linalg.LinAlgError("rank-deficient equality rows")
    Q1, R1 = Q[:, :meq], R[:meq, :meq]
    x0 = Q1 @ sla.solve_triangular(R1, e, trans="T")
    return Q[:, meq:], x0, Q1, R1


def _weighted_gram(B: np.ndarray, w: np.ndarray) -> np.ndarray:
    """``B^T diag(w) B`` (upper triangle valid) with one BLAS syrk."""
    Bw = B * np.sqrt(w)[:, None]
    return blas.dsyrk(1.0, Bw.T, trans=0)


def dense_ipm(c: np.ndarray, A_eq: np.ndarray | None, b_eq: np.ndarray | None,
              rows: DenseRowBlocks, *, tol: float = 1e-9, max_iter: int = 80,
              budget: float | None = None, stall: int | None = 4,
              crossover: bool = True, verbose: bool = False) -> IPMResult:
    """Mehrotra predictor-corrector for ``max c.x  s.t.  A_eq x = b_eq, A_ub x <= b_ub``.

    The equalities are eliminated once: ``x = x0 + N w`` with an orthonormal null-space basis
    N of the (row-normalised) ``A_eq``, so every iterate satisfies them to rounding and the
    Newton system is the SPD normal matrix ``(A N)^T S^-1 Lam (A N) + delta I`` (one dense BLAS
    syrk, Cholesky by ``scipy.linalg.cho_factor``, refined against the unregularised matrix;
    ``delta`` is absolute, 1e-10 on unit-norm rows, raised only if the factorisation fails).
    Infeasible-start primal-dual method on ``A x + s = b, s >= 0``.

    Convergence: relative primal residual and gap below ``tol``, then the dual residual
    below ``tol`` directly or after :func:`_polish` (an active-set correction of the
    multipliers; near a thin optimum the normal equations cannot resolve the dual residual
    below ~1e-6, measured). A run that stopped early is polished too when it got below
    ``POLISH_FROM``. When the polish fails too (status "dual residual") and ``crossover``,
    :func:`_crossover` pivots the point to a vertex, accepted when it is primal feasible,
    complementary and dual feasible to ``tol`` (``IPMResult.pivots`` > 0). The point is a
    candidate only: :func:`certify` checks it on the full LP.

    Centring: ``sigma = max((mu_aff / mu)^3, (1 - alpha_aff)^3)`` (short affine steps centre
    more; RBF D = 101: 44 -> 34 iterations, legendre:13 unchanged at 20).

    Fails fast: ``"stalled"`` when neither the worse of the relative primal residual and gap
    nor the primal residual alone has halved over ``stall`` iterations after the first 6
    (measured: RBF D = 101 given in the split-bounds form, with the auxiliary variables left
    in, stalls at iteration 13; :func:`synthesis.solve.solve_program` therefore hands it the
    LP with defined blocks substituted away, where the primal residual keeps halving through
    the slow iterations 5-20 and it converges), ``"budget"`` when ``budget`` seconds are
    exceeded.
    Equality multipliers are recovered from the QR of ``A_eq^T`` at the end.
    """
    t_start = time.perf_counter()
    n = c.shape[0]
    E = np.zeros((0, n)) if A_eq is None else np.asarray(A_eq, dtype=float)
    e = np.zeros(0) if b_eq is None else np.asarray(b_eq, dtype=float)
    en = np.linalg.norm(E, axis=1)
    en = np.where(en > 0, en, 1.0)
    E, e = E / en[:, None], e / en
    m = rows.n_rows
    q = -np.asarray(c, dtype=float)
    try:
        N, x0, Q1, R1 = _null_space(E, e, n)
    except np.linalg.LinAlgError:
        return IPMResult("numerical", np.zeros(n), np.ones(m), np.ones(m), 0,
                         seconds=time.perf_counter() - t_start)
    B = rows.times(N)  # (m, k): the inequality rows on the null space
    br = rows.b - rows.matvec(x0)
    qr = N.T @ q
    k = N.shape[1]

    def factor(H: np.ndarray) -> tuple:
        delta = REG
        for _ in range(6):
            try:
                K = H.copy()
                K[np.diag_indices(k)] += delta
                return sla.cho_factor(K, lower=False, check_finite=False)
            except (np.linalg.LinAlgError, ValueError):
                delta *= 100.0
        raise np.linalg.LinAlgError("normal matrix not factorable")

    # Mehrotra's starting point: least-squares w and lam, shifted into the interior and
    # balanced. (Measured against a flat start s = max |b - A w|, lam = 1: that one converges
    # further on thin feasible sets (RBF D = 101, to a merit of 1e-6) but then stalls after
    # ~27 iterations instead of 9, which makes the fallback to the full solve 20-30 % slower.)
    try:
        cf0 = factor(_weighted_gram(B, np.ones(m)))
    except np.linalg.LinAlgError:
        return IPMResult("numerical", x0, np.ones(m), np.ones(m), 0,
                         seconds=time.perf_counter() - t_start)
    w = sla.cho_solve(cf0, B.T @ br, check_finite=False)
    s = br - B @ w
    lam = -B @ sla.cho_solve(cf0, qr, check_finite=False)
    s = np.maximum(s + max(-1.5 * float(s.min(initial=0.0)), 0.0), 1e-8)
    lam = np.maximum(lam + max(-1.5 * float(lam.min(initial=0.0)), 0.0), 1e-8)
    sl = float(s @ lam)
    s = s + 0.5 * sl / float(lam.sum())
    lam = lam + 0.5 * sl / float(s.sum())
    nb = 1.0 + np.abs(br).max(initial=0.0)
    nq = 1.0 + np.abs(q).max(initial=0.0)
    q0 = float(q @ x0)

    def max_step(v: np.ndarray, dv: np.ndarray) -> float:
        neg = dv < 0
        return float(min(1.0, np.min(-v[neg] / dv[neg]))) if neg.any() else 1.0

    history: list[float] = []
    sizes: list[float] = []
    pivots = 0
    r_hist: list[float] = []
    w_scale = 1.0 + float(np.abs(w).max(initial=0.0))
    ray = None
    status, it, alpha = "max_iter", 0, 1.0
    for it in range(max_iter):
        rd = qr + B.T @ lam
        ru = B @ w + s - br
        gap = float(s @ lam)
        pobj = float(qr @ w) + q0
        merit = max(np.abs(ru).max(initial=0.0) / nb, gap / (1.0 + abs(pobj)))
        history.append(merit)
        r_hist.append(np.abs(ru).max(initial=0.0) / nb)
        if verbose:
            print(f"ipm {it:3d} obj {-pobj:.10g} gap {gap:.2e} rd "
                  f"{np.abs(rd).max(initial=0):.2e} ru {np.abs(ru).max(initial=0):.2e} "
                  f"|w| {np.abs(w).max(initial=0):.2e} step {alpha:.2e}")
        if not np.isfinite(merit) or np.abs(w).max(initial=0.0) > 1e12:
            status = "numerical"
            break
        if merit < tol:
            # primal feasible, complementary: the dual residual is left to the polish (near a
            # thin optimum the normal equations cannot resolve it below ~1e-6, measured)
            status = "optimal" if np.abs(rd).max(initial=0.0) < tol * nq else "polish"
            break
        size = float(np.abs(w).max(initial=0.0))
        sizes.append(size)
        if size > RAY_FROM * w_scale:
            # diverging iterate: is w / |w| an improving recession direction (B d <= 0,
            # qr . d < 0)? Then the LP is unbounded (checked again by certify_ray on the full
            # LP). Measured: legendre:27 on example2-wide, a clean ray after ~20 iterations.
            d = w / np.linalg.norm(w)
            if float(qr @ d) < 0 and np.max(B @ d, initial=0.0) <= 0.1 * RAY_TOL * -float(qr @ d):
                status, ray = "unbounded", N @ d
                break
        # fail fast: no halving of the primal residual / gap over `stall` iterations, unless
        # the iterate is running off along a ray (|w| doubled over the window)
        if (stall and it >= max(6, stall) and merit > 0.5 * history[-1 - stall]
                and r_hist[-1] > 0.5 * r_hist[-1 - stall]
                and not size > 2.0 * sizes[-1 - stall] > RAY_FROM * w_scale / 2.0):
            status = "stalled"
            break
        if budget is not None and time.perf_counter() - t_start > budget:
            status = "budget"
            break
        H = _weighted_gram(B, lam / s)
        try:
            cf = factor(H)
        except np.linalg.LinAlgError:
            status = "numerical"
            break

        # far from the optimum one refinement of the dual equation is enough (measured on
        # RBF D = 101: 34 -> 32-33 iterations, 15 % less time; legendre:13 unchanged at 20)
        def newton(comp: np.ndarray, st: tuple = (H, cf, rd, ru, lam, s),
                   n_refine: int = REFINE if merit < REFINE_FROM else 1) -> tuple:
            return _newton(B, *st, comp, 1e-3 * tol * nq, n_refine)

        mu = gap / m
        dw, ds, dlam = newton(lam * s)
        ap, ad = max_step(s, ds), max_step(lam, dlam)
        mu_aff = float((s + ap * ds) @ (lam + ad * dlam)) / m
        sigma = min(1.0, (mu_aff / mu) ** 3) if mu > 0 else 0.0
        # short affine steps (a badly centred iterate, thin feasible sets): centre more.
        # Measured on RBF D = 101: 44 -> 34 iterations; legendre:13 unchanged (20)
        sigma = max(sigma, (1.0 - min(ap, ad)) ** 3)
        target = sigma * mu
        dw, ds, dlam = newton(lam * s + ds * dlam - target)
        ap, ad = max_step(s, ds), max_step(lam, dlam)
        for _ in range(GONDZIO):
            # Gondzio's centrality corrector (cheap: the factorisation is reused): aim at a
            # longer step, pull the outlying products of the trial point into [0.1, 10] x target
            a_t = min(1.0, 1.5 * min(ap, ad) + 0.1)
            v = (s + a_t * ds) * (lam + a_t * dlam)
            corr = np.maximum(np.clip(v, 0.1 * target, 10.0 * target) - v, -10.0 * target)
            cw, cs, cl = newton(lam * s + ds * dlam - target - corr)
            cap, cad = max_step(s, cs), max_step(lam, cl)
            if min(cap, cad) < 1.01 * min(ap, ad):
                break
            dw, ds, dlam, ap, ad = cw, cs, cl, cap, cad
        ap, ad = 0.99 * ap, 0.99 * ad
        alpha = min(ap, ad)
        w = w + ap * dw
        s = s + ap * ds
        lam = lam + ad * dlam
        if not (np.all(np.isfinite(w)) and np.all(s > 0) and np.all(lam > 0)):
            status = "numerical"
            break
    finite = bool(np.all(np.isfinite(w)) and np.all(np.isfinite(lam)) and np.all(np.isfinite(s))
                  and status != "unbounded")
    if finite and (status == "polish" or (status in ("stalled", "numerical", "max_iter", "budget")
                                          and history and min(history) < POLISH_FROM)):
        try:
            w_p, s_p, lam_p = _polish(B, br, qr, w, s, lam)
        except np.linalg.LinAlgError:
            w_p, s_p, lam_p = w, s, lam
        rd = qr + B.T @ lam_p
        merit = max(np.abs(np.minimum(s_p, 0.0)).max(initial=0.0) / nb,
                    np.abs(rd).max(initial=0.0) / nq,
                    float(np.maximum(s_p, 0.0) @ lam_p) / (1.0 + abs(float(qr @ w_p) + q0)))
        if verbose:
            print(f"polish: {int(np.sum(lam > s))} active rows, {k} columns, merit {merit:.1e}")
        if merit < tol:
            status, w, s, lam = "optimal", w_p, s_p, lam_p
        elif status == "polish":
            status = "dual residual"
    if crossover and status == "dual residual":
        # primal feasible and complementary, but the multipliers are not resolved (thin,
        # degenerate optimum: RBF D = 101 has multipliers summing to 1.5e4 and a dual
        # residual stuck at 1e-6): move the primal point to an optimal vertex by pivots
        # the crossover may cost at most as much again as the IPM did (a pivot is one LU of
        # the k x k working rows: cheap at D = 100, ~30 ms at D = 400)
        deadline = time.perf_counter() + max(0.1, time.perf_counter() - t_start)
        for act in CROSSOVER_ACT:
            xo_status, w_x, lam_x, n_piv = _crossover(B, br, qr, w, act_tol=act * nb,
                                                      harris=HARRIS * nb, deadline=deadline)
            pivots += n_piv
            ok = xo_status == "optimal" and lam_x is not None
            if ok:
                # the vertex must be primal feasible and complementary (else a nearly
                # dependent working set was projected badly: retry with another start)
                s_x = br - B @ w_x
                obj = 1.0 + abs(float(qr @ w_x) + q0)
                ok = (float(s_x.min(initial=0.0)) >= -tol * nb
                      and abs(float(lam_x @ s_x)) <= 1e-2 * tol * obj
                      and np.abs(qr + B.T @ lam_x).max(initial=0.0) <= tol * nq)
            if verbose:
                print(f"crossover (start slack {act:.0e}): {xo_status} after {n_piv} pivots, "
                      f"{'accepted' if ok else 'rejected'}")
            if ok:
                status, w, lam, s = "optimal", w_x, lam_x, s_x
                break
    x = x0 + N @ w
    lam_ub = lam / rows.norms
    y_eq = None
    if E.shape[0]:
        # q + E^T y + A^T lam = 0 (row-normalised): y from E^T = Q1 R1
        y = -sla.solve_triangular(R1, Q1.T @ (q + rows.rmatvec(lam)))
        y_eq = y / en
    return IPMResult(status, x, s, lam, it, lam_ub=lam_ub, y_eq=y_eq, ray=ray,
                     seconds=time.perf_counter() - t_start, pivots=pivots)


def _newton(B: np.ndarray, H: np.ndarray, cf: tuple, rd: np.ndarray, ru: np.ndarray,
            lam: np.ndarray, s: np.ndarray, comp: np.ndarray,
            res_tol: float, refine: int = REFINE) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Newton direction of ``B^T dlam = -rd, B dw + ds = -ru, s dlam + lam ds = -comp``:
    eliminate ``ds``, ``dlam``, solve the normal equations with the factored ``H + delta I``,
    refined against the unregularised H and then against the dual equation itself (whose
    rounding error is eps |B| |dlam|, where the normal matrix's is eps |H| |dw|, and |H| ~ 1e20
    near a thin optimum)."""
    r1 = -rd - B.T @ ((lam * ru - comp) / s)
    dw = sla.cho_solve(cf, r1, check_finite=False)
    for _ in range(2):
        dw = dw + sla.cho_solve(cf, r1 - blas.dsymv(1.0, H, dw, lower=0), check_finite=False)
    ds = -ru - B @ dw
    dlam = (-comp - lam * ds) / s
    for _ in range(refine):
        res = -rd - B.T @ dlam
        if np.abs(res).max(initial=0.0) <= res_tol:
            break
        dw = dw + sla.cho_solve(cf, res, check_finite=False)
        ds = -ru - B @ dw
        dlam = (-comp - lam * ds) / s
    return dw, ds, dlam


def _crossover(B: np.ndarray, br: np.ndarray, qr: np.ndarray, w: np.ndarray, *,
               act_tol: float, harris: float = 0.0, max_pivots: int = CROSSOVER_PIVOTS,
               deadline: float | None = None) -> tuple[str, np.ndarray, np.ndarray | None, int]:
    """Primal active-set (simplex) method for ``min qr.w  s.t.  B w <= br`` from a primal
    feasible, near-optimal w (the IPM's point): a crossover to an optimal vertex.

    Working set W: linearly independent rows held at equality, started from the rows with
    slack <= ``act_tol`` (pivoted QR, w projected onto them). While ``|W| < k`` the point moves
    along the projected steepest descent direction of its face; at a vertex the multipliers
    ``B_W^T lam = -qr`` are solved (LU), the row of the most negative one leaves and the
    point moves along the edge ``B_W p = -e_j``. The ratio test over all rows picks the
    entering row (ties: the fastest-rising). Optimal when every working multiplier is
    >= -1e-12 x the largest; the returned point and multipliers are then checked on the full
    LP by :func:`certify` (nothing here is trusted). Returns (status, w, lam, pivots) with
    status "optimal" | "unbounded" | "singular" | "max_pivots" (also when ``deadline``, a
    ``time.perf_counter()`` value, has passed).
    """
    m, k = B.shape
    s = br - B @ w
    cand = np.flatnonzero(s <= act_tol)
    work: list[int] = []
    if cand.size:
        _, R, piv = sla.qr(B[cand].T, mode="economic", pivoting=True)
        d = np.abs(np.diag(R))
        work = [int(i) for i in cand[piv[:int(np.sum(d > 1e-9 * d[0]))]]]
        BW = B[work]
        w = w + np.linalg.lstsq(BW, br[work] - BW @ w, rcond=None)[0]
        s = br - B @ w
    pivots = 0
    while pivots < max_pivots:
        if deadline is not None and time.perf_counter() > deadline:
            break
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
                if lam_w[j] >= -1e-12 * max(1.0, float(np.abs(lam_w).max())):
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
            if lam_w[j] >= -1e-12 * max(1.0, float(np.abs(lam_w).max())):
                lam = np.zeros(m)
                lam[work] = lam_w
                return "optimal", w, lam, pivots
            e = np.zeros(k)
            e[j] = 1.0
            p = -sla.lu_solve(lu, e, check_finite=False)
            drop = j
        Bp = B @ p
        inside = np.zeros(m, dtype=bool)
        inside[work] = True
        rising = np.flatnonzero((Bp > 1e-12 * np.linalg.norm(p)) & ~inside)
        if rising.size == 0:
            return "unbounded", w, None, pivots
        # Harris's two-pass ratio test: the largest pivot among the rows that block within
        # the feasibility tolerance `harris` (near-parallel rows, thin sets: the smallest
        # ratio alone picks nearly singular bases)
        sr = np.maximum(s[rising], 0.0)
        t_cap = float(np.min((sr + harris) / Bp[rising]))
        ok_rows = np.flatnonzero(sr / Bp[rising] <= t_cap)
        pick = ok_rows[int(np.argmax(Bp[rising][ok_rows]))]
        enter = int(rising[pick])
        tmin = float(sr[pick] / Bp[rising][pick])
        w = w + tmin * p
        if drop is None:
            work.append(enter)
        else:
            work[drop] = enter
        s = br - B @ w
        pivots += 1
    return "max_pivots", w, None, pivots


def _polish(B: np.ndarray, br: np.ndarray, qr: np.ndarray, w: np.ndarray, s: np.ndarray,
            lam: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Active-set polish of a near-optimal interior point (a crossover without pivots).

    Active rows: ``lam > s``. The primal point is moved by the least-norm correction onto
    the active rows (``B_A w = b_A``), the multipliers of the inactive rows are set to zero
    and those of the active rows corrected by the least-norm solution of
    ``B_A^T lam_A = -qr`` (negative entries clipped). Exact when the active set is the
    optimal one and nondegenerate; the certificate on the full LP decides.
    """
    act = np.flatnonzero(lam > s)
    if act.size == 0:
        return w, s, lam
    BA = B[act]
    w = w + np.linalg.lstsq(BA, br[act] - BA @ w, rcond=None)[0]
    out = np.zeros_like(lam)
    out[act] = lam[act]
    out[act] += np.linalg.lstsq(BA.T, -(qr + BA.T @ out[act]), rcond=None)[0]
    return w, br - B @ w, np.maximum(out, 0.0)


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


def predicted_rows(rows: DenseRowBlocks, pred: IPMResult, n_free: int, *,
                   ratio: float = 1e-2, factor: float = 1.5) -> np.ndarray:
    """Rows the predictor sees as active: ``lam_i >= ratio * s_i``, and at least the
    ``factor * n_free`` rows of largest ``lam_i / s_i`` (a vertex has ``n_free`` = n - n_eq
    active rows), plus every small group."""
    score = np.divide(pred.lam, pred.slack, out=np.full_like(pred.lam, np.inf),
                      where=pred.slack > 0)
    keep = score >= ratio
    k = min(rows.n_rows, int(np.ceil(factor * max(n_free, 1))))
    keep[np.argsort(-score)[:k]] = True
    for r in rows.rows:
        if r.stop - r.start <= SMALL_GROUP:
            keep[r] = True
    return np.flatnonzero(keep)


def violated_rows(rows: DenseRowBlocks, z: np.ndarray, working: np.ndarray,
                  feas_tol: float) -> tuple[np.ndarray, float]:
    """Rows outside ``working`` violated at z by more than ``feas_tol`` x the row's largest
    coefficient (and the largest such relative violation over all rows)."""
    scale = np.zeros(rows.n_rows)
    for r, gparts in zip(rows.rows, rows.parts, strict=True):
        scale[r] = np.max([np.abs(M).max(axis=1) for _, M in gparts], axis=0)
    viol = (rows.matvec(z) - rows.b) / np.where(scale > 0, scale, 1.0)
    inside = np.zeros(rows.n_rows, dtype=bool)
    inside[working] = True
    bad = np.flatnonzero((viol > feas_tol) & ~inside)
    return bad, float(np.max(viol, initial=0.0))
