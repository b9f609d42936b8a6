"""A dense interior-point method for the navigation LP, with polish and crossover.

Mehrotra predictor-corrector with Gondzio correctors in numpy, on ``max c.x  s.t.
A_eq x = b_eq, A_ub x <= b_ub`` with the inequality rows given as dense blocks
(:class:`~synthesis.dense_rows.DenseRowBlocks`). The equalities are eliminated once by an
orthonormal null-space basis (every iterate satisfies them), the rows are normalised, and the
normal matrix ``(A N)^T S^-1 Lam (A N)`` is one BLAS syrk per iteration with a regularised
Cholesky and iterative refinement. Work is capped by counts (iterations, stall window,
crossover pivots), never by a clock, so the same LP takes the same path on any machine
(``docs/solvers.md``). Its point is a candidate only: :func:`synthesis.certificate.certify`
checks it on the full LP.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla
import scipy.linalg.blas as blas
from threadpoolctl import threadpool_limits

from synthesis.certificate import RAY_TOL
from synthesis.crossover import CROSSOVER_PIVOTS, crossover
from synthesis.dense_rows import DenseRowBlocks

REG = 1e-10  # primal regularisation of the normal matrix (rows have unit norm)
REFINE = 3  # refinement steps of each Newton direction against the dual equation ...
REFINE_FROM = 1e-3  # ... once the IPM's merit is below this (one step before)
POLISH_FROM = 1e-5  # a failed IPM run is still polished below this merit
GONDZIO = 2  # centrality correctors per iteration
RAY_FROM = 1e3  # a non-converged iterate this much larger than the start is tested as a ray
MAX_ITER = 80  # iteration cap (measured: 20 - 33 iterations where it converges on the suite)
STALL = 5  # stall window: no halving over this many iterations after the first 6 (4 stalled
#           RBF D = 101 in the split form under 2-thread BLAS rounding of the program, 5 does not)
# rows with slack below this (x (1 + max |b|)) start the crossover's working set; the next
# value is tried when the vertex found fails the internal checks
CROSSOVER_ACT = (1e-9, 0.0)
HARRIS = 1e-10  # feasibility tolerance of the crossover's ratio test (x (1 + max |b|))

__all__ = ["IPMResult", "MAX_ITER", "dense_ipm"]


@dataclass
class IPMResult:
    """Outcome of :func:`dense_ipm`.

    ``lam``/``slack`` are in the row-normalised scaling of ``rows``; ``lam_ub`` and ``y_eq``
    are the multipliers of the *original* rows (``A_ub^T lam_ub + A_eq^T y_eq = c`` at a dual
    feasible point), which :func:`~synthesis.certificate.certify` checks.
    """

    status: str  # "optimal" | "unbounded" | "stalled" | "max_iter" | "numerical"
    #              | "dual residual"
    x: np.ndarray
    slack: np.ndarray
    lam: np.ndarray
    iterations: int
    lam_ub: np.ndarray | None = None
    y_eq: np.ndarray | None = None
    ray: np.ndarray | None = None  # improving recession direction when status "unbounded"
    pivots: int = 0  # crossover pivots (0: the IPM's own point)


@dataclass
class _Reduced:
    """The LP on the null space of the equalities: ``min qr.w  s.t.  B w <= br`` with
    ``x = x0 + N w``; the factors to map multipliers back, and the scales of the tests."""

    B: np.ndarray
    br: np.ndarray
    qr: np.ndarray
    N: np.ndarray
    x0: np.ndarray
    q: np.ndarray
    q0: float
    Q1: np.ndarray
    R1: np.ndarray
    en: np.ndarray
    nb: float
    nq: float

    @property
    def k(self) -> int:
        return self.N.shape[1]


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


def _reduce(c: np.ndarray, A_eq: np.ndarray | None, b_eq: np.ndarray | None,
            rows: DenseRowBlocks) -> _Reduced:
    """Eliminate the (row-normalised) equalities; LinAlgError if they are rank deficient."""
    n = c.shape[0]
    E = np.zeros((0, n)) if A_eq is None else np.asarray(A_eq, dtype=float)
    e = np.zeros(0) if b_eq is None else np.asarray(b_eq, dtype=float)
    en = np.linalg.norm(E, axis=1)
    en = np.where(en > 0, en, 1.0)
    E, e = E / en[:, None], e / en
    q = -np.asarray(c, dtype=float)
    N, x0, Q1, R1 = _null_space(E, e, n)
    br = rows.b - rows.matvec(x0)
    return _Reduced(B=rows.times(N), br=br, qr=N.T @ q, N=N, x0=x0, q=q, q0=float(q @ x0),
                    Q1=Q1, R1=R1, en=en, nb=1.0 + np.abs(br).max(initial=0.0),
                    nq=1.0 + np.abs(q).max(initial=0.0))


def _weighted_gram(B: np.ndarray, w: np.ndarray) -> np.ndarray:
    """``B^T diag(w) B`` (upper triangle valid) with one BLAS syrk."""
    Bw = B * np.sqrt(w)[:, None]
    return blas.dsyrk(1.0, Bw.T, trans=0)


def _factor(H: np.ndarray) -> tuple:
    """Cholesky of ``H + delta I``, delta raised 100-fold until it factors (6 tries)."""
    delta = REG
    k = H.shape[0]
    for _ in range(6):
        try:
            K = H.copy()
            K[np.diag_indices(k)] += delta
            return sla.cho_factor(K, lower=False, check_finite=False)
        except (np.linalg.LinAlgError, ValueError):
            delta *= 100.0
    raise np.linalg.LinAlgError("normal matrix not factorable")


def _start(red: _Reduced) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mehrotra's starting point: least-squares w and lam, shifted into the interior and
    balanced (``docs/solvers.md``: it stalls sooner than a flat start on thin feasible sets,
    which is what makes the fallback cheap)."""
    B, br, m = red.B, red.br, red.B.shape[0]
    cf0 = _factor(_weighted_gram(B, np.ones(m)))
    w = sla.cho_solve(cf0, B.T @ br, check_finite=False)
    s = br - B @ w
    lam = -B @ sla.cho_solve(cf0, red.qr, check_finite=False)
    s = np.maximum(s + max(-1.5 * float(s.min(initial=0.0)), 0.0), 1e-8)
    lam = np.maximum(lam + max(-1.5 * float(lam.min(initial=0.0)), 0.0), 1e-8)
    sl = float(s @ lam)
    s = s + 0.5 * sl / float(lam.sum())
    lam = lam + 0.5 * sl / float(s.sum())
    return w, s, lam


def _max_step(v: np.ndarray, dv: np.ndarray) -> float:
    neg = dv < 0
    return float(min(1.0, np.min(-v[neg] / dv[neg]))) if neg.any() else 1.0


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


def _step(red: _Reduced, w: np.ndarray, s: np.ndarray, lam: np.ndarray, rd: np.ndarray,
          ru: np.ndarray, gap: float, merit: float, tol: float
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """One predictor-corrector step with Gondzio correctors; the new iterate and step length.

    Centring ``sigma = max((mu_aff / mu)^3, (1 - alpha_aff)^3)``: short affine steps (a badly
    centred iterate, thin feasible sets) centre more. Far from the optimum one refinement of
    the dual equation is enough (``docs/solvers.md``: RBF D = 101 34 -> 32-33 iterations)."""
    B, m = red.B, red.B.shape[0]
    H = _weighted_gram(B, lam / s)
    cf = _factor(H)
    n_refine = REFINE if merit < REFINE_FROM else 1

    def newton(comp: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return _newton(B, H, cf, rd, ru, lam, s, comp, 1e-3 * tol * red.nq, n_refine)

    mu = gap / m
    dw, ds, dlam = newton(lam * s)
    ap, ad = _max_step(s, ds), _max_step(lam, dlam)
    mu_aff = float((s + ap * ds) @ (lam + ad * dlam)) / m
    sigma = min(1.0, (mu_aff / mu) ** 3) if mu > 0 else 0.0
    sigma = max(sigma, (1.0 - min(ap, ad)) ** 3)
    target = sigma * mu
    dw, ds, dlam = newton(lam * s + ds * dlam - target)
    ap, ad = _max_step(s, ds), _max_step(lam, dlam)
    for _ in range(GONDZIO):
        # Gondzio's centrality corrector (cheap: the factorisation is reused): aim at a
        # longer step, pull the outlying products of the trial point into [0.1, 10] x target
        a_t = min(1.0, 1.5 * min(ap, ad) + 0.1)
        v = (s + a_t * ds) * (lam + a_t * dlam)
        corr = np.maximum(np.clip(v, 0.1 * target, 10.0 * target) - v, -10.0 * target)
        cw, cs, cl = newton(lam * s + ds * dlam - target - corr)
        cap, cad = _max_step(s, cs), _max_step(lam, cl)
        if min(cap, cad) < 1.01 * min(ap, ad):
            break
        dw, ds, dlam, ap, ad = cw, cs, cl, cap, cad
    ap, ad = 0.99 * ap, 0.99 * ad
    return w + ap * dw, s + ap * ds, lam + ad * dlam, min(ap, ad)


@dataclass
class _Run:
    """What the iterations leave: status, iterate, history of the merit, an unbounded ray."""

    status: str
    w: np.ndarray
    s: np.ndarray
    lam: np.ndarray
    iterations: int
    history: list[float]
    ray: np.ndarray | None = None


def _iterate(red: _Reduced, w: np.ndarray, s: np.ndarray, lam: np.ndarray, *, tol: float,
             max_iter: int, stall: int | None, verbose: bool) -> _Run:
    """Predictor-corrector iterations until the primal residual and gap are below ``tol``
    (status "optimal", or "polish" when the dual residual is not), a ray shows the LP
    unbounded, the iterate stalls (no halving of the merit nor of the primal residual over
    ``stall`` iterations after the first 6, unless it runs off along a ray), turns
    non-finite ("numerical") or ``max_iter`` is reached."""
    B, br, qr, nb, nq = red.B, red.br, red.qr, red.nb, red.nq
    history: list[float] = []
    r_hist: list[float] = []
    sizes: list[float] = []
    w_scale = 1.0 + float(np.abs(w).max(initial=0.0))
    alpha = 1.0
    for it in range(max_iter):
        rd = qr + B.T @ lam
        ru = B @ w + s - br
        gap = float(s @ lam)
        pobj = float(qr @ w) + red.q0
        merit = max(np.abs(ru).max(initial=0.0) / nb, gap / (1.0 + abs(pobj)))
        history.append(merit)
        r_hist.append(np.abs(ru).max(initial=0.0) / nb)
        if verbose:
            print(f"ipm {it:3d} obj {-pobj:.10g} gap {gap:.2e} rd "
                  f"{np.abs(rd).max(initial=0):.2e} ru {np.abs(ru).max(initial=0):.2e} "
                  f"|w| {np.abs(w).max(initial=0):.2e} step {alpha:.2e}")
        if not np.isfinite(merit) or np.abs(w).max(initial=0.0) > 1e12:
            return _Run("numerical", w, s, lam, it, history)
        if merit < tol:
            # primal feasible, complementary: the dual residual is left to the polish (near a
            # thin optimum the normal equations cannot resolve it below ~1e-6, measured)
            ok = np.abs(rd).max(initial=0.0) < tol * nq
            return _Run("optimal" if ok else "polish", w, s, lam, it, history)
        size = float(np.abs(w).max(initial=0.0))
        sizes.append(size)
        if size > RAY_FROM * w_scale:
            # diverging iterate: is w / |w| an improving recession direction (B d <= 0,
            # qr . d < 0)? certify_ray checks it again on the full LP
            d = w / np.linalg.norm(w)
            if float(qr @ d) < 0 and np.max(B @ d, initial=0.0) <= 0.1 * RAY_TOL * -float(qr @ d):
                return _Run("unbounded", w, s, lam, it, history, ray=red.N @ d)
        if (stall and it >= max(6, stall) and merit > 0.5 * history[-1 - stall]
                and r_hist[-1] > 0.5 * r_hist[-1 - stall]
                and not size > 2.0 * sizes[-1 - stall] > RAY_FROM * w_scale / 2.0):
            return _Run("stalled", w, s, lam, it, history)
        try:
            w, s, lam, alpha = _step(red, w, s, lam, rd, ru, gap, merit, tol)
        except np.linalg.LinAlgError:
            return _Run("numerical", w, s, lam, it, history)
        if not (np.all(np.isfinite(w)) and np.all(s > 0) and np.all(lam > 0)):
            return _Run("numerical", w, s, lam, it, history)
    return _Run("max_iter", w, s, lam, max_iter - 1, history)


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


def _polished(red: _Reduced, run: _Run, tol: float, verbose: bool) -> None:
    """Polish a converged (or nearly converged) run in place: "optimal" when the polished
    point passes, "dual residual" when a converged run does not."""
    finite = bool(np.all(np.isfinite(run.w)) and np.all(np.isfinite(run.lam))
                  and np.all(np.isfinite(run.s)) and run.status != "unbounded")
    if not finite or not (run.status == "polish" or (
            run.status in ("stalled", "numerical", "max_iter") and run.history
            and min(run.history) < POLISH_FROM)):
        return
    B, br, qr, nb, nq = red.B, red.br, red.qr, red.nb, red.nq
    try:
        w_p, s_p, lam_p = _polish(B, br, qr, run.w, run.s, run.lam)
    except np.linalg.LinAlgError:
        w_p, s_p, lam_p = run.w, run.s, run.lam
    rd = qr + B.T @ lam_p
    merit = max(np.abs(np.minimum(s_p, 0.0)).max(initial=0.0) / nb,
                np.abs(rd).max(initial=0.0) / nq,
                float(np.maximum(s_p, 0.0) @ lam_p) / (1.0 + abs(float(qr @ w_p) + red.q0)))
    if verbose:
        print(f"polish: {int(np.sum(run.lam > run.s))} active rows, {red.k} columns, "
              f"merit {merit:.1e}")
    if merit < tol:
        run.status, run.w, run.s, run.lam = "optimal", w_p, s_p, lam_p
    elif run.status == "polish":
        run.status = "dual residual"


def _crossed(red: _Reduced, run: _Run, tol: float, max_pivots: int, verbose: bool) -> int:
    """Cross a primal feasible, complementary point with unresolved multipliers (status
    "dual residual") over to a vertex, accepted when it is primal feasible, complementary and
    dual feasible to ``tol`` (else retried from the next start slack). Returns the pivots."""
    B, br, qr, nb, nq = red.B, red.br, red.qr, red.nb, red.nq
    pivots = 0
    for act in CROSSOVER_ACT:
        status, w_x, lam_x, n_piv = crossover(B, br, qr, run.w, act_tol=act * nb,
                                              harris=HARRIS * nb, max_pivots=max_pivots)
        pivots += n_piv
        ok = status == "optimal" and lam_x is not None
        if ok:
            # the vertex must be primal feasible and complementary (else a nearly dependent
            # working set was projected badly: retry with another start)
            s_x = br - B @ w_x
            obj = 1.0 + abs(float(qr @ w_x) + red.q0)
            ok = (float(s_x.min(initial=0.0)) >= -tol * nb
                  and abs(float(lam_x @ s_x)) <= 1e-2 * tol * obj
                  and np.abs(qr + B.T @ lam_x).max(initial=0.0) <= tol * nq)
        if verbose:
            print(f"crossover (start slack {act:.0e}): {status} after {n_piv} pivots, "
                  f"{'accepted' if ok else 'rejected'}")
        if ok:
            run.status, run.w, run.lam, run.s = "optimal", w_x, lam_x, s_x
            break
    return pivots


def dense_ipm(c: np.ndarray, A_eq: np.ndarray | None, b_eq: np.ndarray | None,
              rows: DenseRowBlocks, *, tol: float = 1e-9, max_iter: int = MAX_ITER,
              stall: int | None = STALL, crossover: bool = True,
              max_pivots: int = CROSSOVER_PIVOTS, verbose: bool = False) -> IPMResult:
    """Mehrotra predictor-corrector for ``max c.x  s.t.  A_eq x = b_eq, A_ub x <= b_ub``.

    Infeasible-start primal-dual method on ``A x + s = b, s >= 0`` after eliminating the
    equalities (``x = x0 + N w``, N an orthonormal null-space basis of the row-normalised
    ``A_eq``); the Newton system is the SPD normal matrix ``(A N)^T S^-1 Lam (A N) + delta I``
    (``delta`` = 1e-10 on unit-norm rows, raised only if the factorisation fails).

    Convergence: relative primal residual and gap below ``tol``, then the dual residual below
    ``tol`` directly or after an active-set polish of the multipliers. A run that stopped
    early is polished too when it got below ``POLISH_FROM``. When the polish fails (status
    "dual residual") and ``crossover``, the point is pivoted to a vertex (at most
    ``max_pivots``; ``IPMResult.pivots`` > 0). Fails fast ("stalled", see :func:`_iterate`).
    Equality multipliers are recovered from the QR of ``A_eq^T`` at the end. BLAS runs on one
    thread here: its rounding then does not depend on the machine's thread count, and on thin
    feasible sets that rounding decides between converging and stalling (``docs/solvers.md``).
    """
    with threadpool_limits(limits=1, user_api="blas"):
        return _dense_ipm(c, A_eq, b_eq, rows, tol=tol, max_iter=max_iter, stall=stall,
                          crossover=crossover, max_pivots=max_pivots, verbose=verbose)


def _dense_ipm(c: np.ndarray, A_eq: np.ndarray | None, b_eq: np.ndarray | None,
               rows: DenseRowBlocks, *, tol: float, max_iter: int, stall: int | None,
               crossover: bool, max_pivots: int, verbose: bool) -> IPMResult:
    n, m = c.shape[0], rows.n_rows
    try:
        red = _reduce(c, A_eq, b_eq, rows)
    except np.linalg.LinAlgError:
        return IPMResult("numerical", np.zeros(n), np.ones(m), np.ones(m), 0)
    try:
        w, s, lam = _start(red)
    except np.linalg.LinAlgError:
        return IPMResult("numerical", red.x0, np.ones(m), np.ones(m), 0)
    run = _iterate(red, w, s, lam, tol=tol, max_iter=max_iter, stall=stall, verbose=verbose)
    _polished(red, run, tol, verbose)
    pivots = _crossed(red, run, tol, max_pivots, verbose) if (
        crossover and run.status == "dual residual") else 0
    x = red.x0 + red.N @ run.w
    lam_ub = run.lam / rows.norms
    y_eq = None
    if red.Q1.shape[1]:
        # q + E^T y + A^T lam = 0 (row-normalised): y from E^T = Q1 R1
        y = -sla.solve_triangular(red.R1, red.Q1.T @ (red.q + rows.rmatvec(run.lam)))
        y_eq = y / red.en
    return IPMResult(run.status, x, run.s, run.lam, run.iterations, lam_ub=lam_ub, y_eq=y_eq,
                     ray=run.ray, pivots=pivots)
