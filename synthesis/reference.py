"""Reference bound: the open-loop optimum of the navigation objective, per initial condition.

For every initial state ``x0`` the best trajectory under the same control bound
(componentwise ``|u_j| <= u_max``, as the program's ``|rho_bar_j| <= u_max rho``), the same
domain and the same hard safety constraints maximises

    J_ref(x0) = int_0^T sum_i w_i(t) b_i(x(t)) dt,           T = horizon (None: infinity).

No feedback can do better from ``x0`` (a feedback is one admissible open-loop input per
initial state), so ``J_achieved / J_reference`` is densnav's figure of merit (<= 1 up to
Monte-Carlo and quadrature error).

Two routes:

* **closed form** (single integrator ``x' = u``, every basis radially non-increasing about one
  common centre ``c`` with non-negative weights, trajectory clear of hard obstacles): the
  point of the reachable box ``x0 + [-t u_max, t u_max]^n`` closest to ``c`` is
  ``clip(c, x0 - t u_max, x0 + t u_max)``, and one trajectory (each coordinate at full speed
  towards ``c_j`` until it arrives) passes through all of them, so it maximises ``b(x(t))`` at
  every ``t`` simultaneously;
* **direct transcription** otherwise (any linear dynamics ``x' = A x + a + B u``): piecewise
  constant inputs on a graded time grid, exact discretisation, the objective by Gauss nodes per
  interval, box bounds on ``u`` handled by L-BFGS-B, domain and hard obstacles by a penalty
  continuation, several starts (zero input, straight to the objective's peak, detours round
  each hard obstacle). With obstacles the problem is nonconvex: the result is the best local
  optimum found (a feasible trajectory's value, i.e. a lower bound on the true open-loop
  optimum).

Probabilistic safety (``gamma > 0``) constrains the ensemble, not a single trajectory; dropping
it keeps the per-trajectory optimum an upper bound on what any ensemble can do, so only hard
obstacles (``gamma == 0``) enter the reference.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.linalg
import scipy.optimize

from densnav_data.errors import DensnavError
from synthesis.actuation import saturate

FieldsFn = Callable[[np.ndarray], np.ndarray]
Policy = Callable[[np.ndarray, float], np.ndarray]

__all__ = ["ReferenceResult", "reference_objective", "closed_form_single_integrator",
           "RelaxationBounds", "relaxation_bounds"]


@dataclass
class ReferenceResult:
    """Per-initial-condition reference values and how each was obtained.

    Attributes
    ----------
    values : (R,) open-loop optimum per initial condition.
    method : (R,) ``"closed_form"`` or ``"transcription"``.
    feasible : (R,) whether the returned trajectory satisfies the hard constraints
        (checked at every grid node; always True for the closed form).
    horizon : the horizon used (``inf`` for the infinite horizon).
    settings : solver settings recorded for provenance.
    """

    values: np.ndarray
    method: np.ndarray
    feasible: np.ndarray
    horizon: float
    settings: dict[str, Any] = field(default_factory=dict)


# --------------------------------------------------------------------------- problem access


def _terms(problem: Any) -> list[Any]:
    terms = list(getattr(problem, "terms", []))
    if not terms:
        raise DensnavError("reference: problem has no objective terms")
    return terms


def _basis(term: Any) -> Callable[[np.ndarray], np.ndarray]:
    return term.basis


def _weight(term: Any) -> Callable[[np.ndarray], np.ndarray]:
    return lambda t: np.asarray(term.weight.value(np.asarray(t, dtype=float)), dtype=float)


def _hard_regions(problem: Any) -> list[Any]:
    regions = getattr(problem, "unsafe", []) or []
    return [r for r in regions if float(getattr(r, "gamma", 0.0)) == 0.0]


def _attr(obj: Any, *names: str) -> Any:
    for nm in names:
        if obj is None:
            return None
        if isinstance(obj, dict) and nm in obj:
            return obj[nm]
        if hasattr(obj, nm) and not callable(getattr(obj, nm)):
            return getattr(obj, nm)
    return None


# --------------------------------------------------------------------------- dynamics


def _single_integrator_fields(n: int) -> FieldsFn:
    def fields(X: np.ndarray) -> np.ndarray:
        F = np.zeros((X.shape[0], n + 1, n))
        F[:, 1:, :] = np.eye(n)
        return F

    return fields


def _default_fields(problem: Any, fields_fn: FieldsFn | None) -> FieldsFn:
    if fields_fn is not None:
        return fields_fn
    if problem.robot_kind.order == 1:
        return _single_integrator_fields(problem.box.n)
    raise DensnavError(
        f"reference: robot {problem.robot!r} ({problem.robot_kind.name}) has no built-in model; "
        "pass fields_fn (X -> (N, m+1, n))"
    )


def _identify_linear(fields_fn: FieldsFn, box: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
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


def _is_single_integrator(A: np.ndarray, a: np.ndarray, B: np.ndarray) -> bool:
    n = A.shape[0]
    return (B.shape == (n, n) and np.allclose(A, 0) and np.allclose(a, 0)
            and np.allclose(B, np.eye(n)))


# --------------------------------------------------------------------------- time integrals


def _integral_of_weight(w: Callable, t0: np.ndarray, t1: float) -> np.ndarray:
    """``int_{t0}^{t1} w`` per entry of t0 (t1 may be inf: doubling segments until negligible)."""
    t0 = np.asarray(t0, dtype=float)
    s, gw = np.polynomial.legendre.leggauss(16)

    def seg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        mid, half = 0.5 * (a + b), 0.5 * (b - a)
        T = mid[:, None] + half[:, None] * s[None, :]
        return half * (w(T.ravel()).reshape(T.shape) @ gw)

    if np.isfinite(t1):
        total = np.zeros_like(t0)
        edges = np.linspace(0.0, 1.0, 65)
        for k in range(64):
            a = t0 + (t1 - t0) * edges[k]
            b = t0 + (t1 - t0) * edges[k + 1]
            total += seg(a, b)
        return total
    total = np.zeros_like(t0)
    a, length = t0.copy(), 1.0
    for _ in range(60):
        part = seg(a, a + length)
        total += part
        a = a + length
        if np.all(np.abs(part) <= 1e-13 * np.maximum(np.abs(total), 1e-300)) and length > 1e3:
            return total
        length *= 1.5
    raise DensnavError("reference: the objective weights do not decay; pass a finite horizon")


def _infinite_end(weights: list[Callable], rel: float = 1e-8) -> float:
    """A time after which every weight's remaining integral is below ``rel`` of its total."""
    ends = []
    for w in weights:
        total = float(_integral_of_weight(w, np.zeros(1), np.inf)[0])
        hi = 1.0
        while abs(float(_integral_of_weight(w, np.array([hi]), np.inf)[0])) > rel * abs(total):
            hi *= 2.0
            if hi > 1e8:
                raise DensnavError("reference: the objective weights decay too slowly")
        ends.append(hi)
    return max(ends)


# --------------------------------------------------------------------------- closed form


def _radial_center(term: Any, box: Any) -> np.ndarray | None:
    """Centre ``c`` if the term's basis is radially non-increasing about ``c`` (else None)."""
    b = _basis(term)
    cand = None
    for obj in (b, getattr(b, "__self__", None), term, _attr(term, "basis_spec", "spec")):
        c = _attr(obj, "center", "centre")
        if c is not None:
            cand = np.asarray(c, dtype=float).ravel()
            break
    if cand is None or cand.shape[0] != box.n:
        return None
    # numerical check: b(c + r v) depends on r only and does not increase with r
    rng = np.random.default_rng(7)
    r = np.linspace(0.0, float(np.max(box.widths)) * 1.5, 41)
    V = rng.normal(size=(6, box.n))
    V /= np.linalg.norm(V, axis=1, keepdims=True)
    P = cand[None, None, :] + r[None, :, None] * V[:, None, :]
    vals = np.asarray(b(P.reshape(-1, box.n)), dtype=float).reshape(6, r.size)
    scale = max(1e-12, float(np.abs(vals).max()))
    if np.abs(vals - vals[:1]).max() > 1e-9 * scale:
        return None
    if np.any(np.diff(vals, axis=1) > 1e-12 * scale):
        return None
    return cand


def closed_form_single_integrator(
    basis: Callable[[np.ndarray], np.ndarray],
    weight: Callable[[np.ndarray], np.ndarray],
    center: np.ndarray,
    u_max: float | np.ndarray,
    X0: np.ndarray,
    horizon: float | None = None,
    nodes: int = 24,
) -> np.ndarray:
    """``J_ref(x0) = int_0^T w(t) b(clip(c, x0 - t u_max, x0 + t u_max)) dt`` per row of X0.

    Valid for ``x' = u``, ``|u_j| <= u_max``, ``b`` radially non-increasing about ``c`` and
    ``w >= 0``. Integrated piecewise between the coordinates' arrival times with ``nodes``
    Gauss points per piece (the integrand is smooth there), then the parked tail exactly
    ``b(c) int_{t_arrive}^T w``.
    """
    X0 = np.atleast_2d(np.asarray(X0, dtype=float))
    c = np.asarray(center, dtype=float)
    T = np.inf if horizon is None else float(horizon)
    u_max = np.broadcast_to(np.asarray(u_max, dtype=float), c.shape)
    arrive = np.abs(c[None, :] - X0) / u_max  # (R, n)
    brk = np.sort(np.concatenate([np.zeros((X0.shape[0], 1)), arrive], axis=1), axis=1)
    brk = np.minimum(brk, T)
    s, gw = np.polynomial.legendre.leggauss(nodes)
    total = np.zeros(X0.shape[0])
    for k in range(brk.shape[1] - 1):
        a, b = brk[:, k], brk[:, k + 1]
        half = 0.5 * (b - a)
        t = 0.5 * (a + b)[:, None] + half[:, None] * s[None, :]  # (R, q)
        X = np.clip(c[None, None, :], X0[:, None, :] - t[..., None] * u_max,
                    X0[:, None, :] + t[..., None] * u_max)
        vals = np.asarray(basis(X.reshape(-1, c.size)), dtype=float).reshape(t.shape)
        wv = weight(t.ravel()).reshape(t.shape)
        total += half * ((wv * vals) @ gw)
    t_arr = brk[:, -1]
    bc = float(np.asarray(basis(c[None, :]), dtype=float)[0])
    live = t_arr < T
    if np.any(live):
        total[live] += bc * _integral_of_weight(weight, t_arr[live], T)
    return total


# --------------------------------------------------------------------------- transcription


@dataclass
class _Transcription:
    """Linear maps from (x0, U) to the states at the Gauss nodes and interval ends."""

    t_nodes: np.ndarray  # (Q,)
    a_nodes: np.ndarray  # (Q,) quadrature weights (time)
    P: np.ndarray  # (Q + K, n, n)   node/end states = P x0 + S u + r
    S: np.ndarray  # (Q + K, n, K m)
    r: np.ndarray  # (Q + K, n)
    edges: np.ndarray  # (K + 1,)
    n_q: int  # number of Gauss nodes (first n_q rows), then K ends


def _time_grid(T: float, span: float, n_fine: int, growth: float,
               h_cap: float = np.inf) -> np.ndarray:
    """Interval edges: ``n_fine`` equal intervals over 2.5 crossing times, then growing by
    ``growth`` per interval but never longer than ``h_cap`` (the weights' time scale)."""
    t_fine_end = min(T, 2.5 * span)
    n_first = max(n_fine, int(np.ceil(t_fine_end / h_cap)))
    edges = list(np.linspace(0.0, t_fine_end, n_first + 1))
    h = t_fine_end / n_first
    while edges[-1] < T * (1 - 1e-12):
        h = min(h * growth, h_cap)
        edges.append(min(T, edges[-1] + h))
    if (len(edges) > 3 and T - edges[-2] < 0.25 * (edges[-2] - edges[-3])
            and T - edges[-3] <= h_cap):
        edges.pop(-2)
    return np.asarray(edges)


def _discretisation(A: np.ndarray, a: np.ndarray, B: np.ndarray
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


def _build_transcription(A: np.ndarray, a: np.ndarray, B: np.ndarray, edges: np.ndarray,
                         n_gauss: int) -> _Transcription:
    n, m = B.shape
    K = edges.size - 1
    s, gw = np.polynomial.legendre.leggauss(n_gauss)
    frac = 0.5 * (s + 1.0)
    disc = _discretisation(A, a, B)

    Q = K * n_gauss
    P = np.zeros((Q + K, n, n))
    S = np.zeros((Q + K, n, K * m))
    r = np.zeros((Q + K, n))
    Pk, Sk, rk = np.eye(n), np.zeros((n, K * m)), np.zeros(n)
    t_nodes, a_nodes = np.zeros(Q), np.zeros(Q)
    for k in range(K):
        h = edges[k + 1] - edges[k]
        cols = slice(k * m, (k + 1) * m)
        for q in range(n_gauss):
            E, G, g = disc(frac[q] * h)
            row = k * n_gauss + q
            P[row], S[row], r[row] = E @ Pk, E @ Sk, E @ rk + g
            S[row][:, cols] += G
            t_nodes[row] = edges[k] + frac[q] * h
            a_nodes[row] = 0.5 * h * gw[q]
        E, G, g = disc(h)
        Pk, Sk, rk = E @ Pk, E @ Sk, E @ rk + g
        Sk[:, cols] += G
        P[Q + k], S[Q + k], r[Q + k] = Pk, Sk, rk
    return _Transcription(t_nodes, a_nodes, P, S, r, edges, Q)


def _objective_and_grad(terms: list[Any], X: np.ndarray, t: np.ndarray, a: np.ndarray,
                        fd_step: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """Per-row value sum_q a_q m(X_q, t_q) and dJ/dX; X (R, Q, n)."""
    R, Q, n = X.shape
    flat = X.reshape(-1, n)
    val = np.zeros(R * Q)
    grad = np.zeros((R * Q, n))
    tt = np.tile(t, R)
    for term in terms:
        w = _weight(term)(tt)
        b = _basis(term)
        val += w * np.asarray(b(flat), dtype=float)
        for j in range(n):
            e = np.zeros(n)
            e[j] = fd_step
            grad[:, j] += w * (np.asarray(b(flat + e), dtype=float)
                               - np.asarray(b(flat - e), dtype=float)) / (2 * fd_step)
    aa = np.tile(a, R)
    J = (aa * val).reshape(R, Q).sum(axis=1)
    return J, (aa[:, None] * grad).reshape(R, Q, n)


def _interval_cap(terms: list[Any], per_period: int = 24) -> float:
    """Longest admissible input interval: ``per_period`` intervals per period of the fastest
    oscillation among the weights (inf for non-oscillating weights). A piecewise-constant
    input on longer intervals cannot follow a target whose weight swaps (measured: two-targets
    reference 10.2 per state with 100 s intervals, below the proportional controller's 15.7)."""
    omega = 0.0
    for term in terms:
        eig = getattr(term.weight, "eigenvalues", None)
        if eig is not None and len(eig):
            omega = max(omega, float(np.max(np.abs(np.imag(eig)))))
    return np.inf if omega <= 0 else 2.0 * np.pi / (omega * per_period)


def _candidate_points(terms: list[Any], box: Any) -> np.ndarray:
    """A grid of the box (about 40,000 points at most) plus every basis centre inside it."""
    per_dim = max(5, min(41, int(40000 ** (1.0 / box.n))))
    pts = [box.grid(per_dim)]
    for term in terms:
        c = _attr(_basis(term), "center", "centre")
        if c is not None:
            c = np.asarray(c, dtype=float).ravel()
            if c.shape[0] == box.n and box.contains(c[None])[0]:
                pts.append(c[None])
    return np.vstack(pts)


def _best_candidates(terms: list[Any], box: Any, weights: np.ndarray) -> np.ndarray:
    """(T, n): per row of ``weights`` (T, I), the candidate point maximising
    ``sum_i weights[t, i] b_i(x)``."""
    C = _candidate_points(terms, box)
    Bv = np.stack([np.asarray(_basis(tm)(C), dtype=float) for tm in terms], axis=1)  # (C, I)
    return C[np.argmax(np.atleast_2d(weights) @ Bv.T, axis=1)]


def _instant_peaks(terms: list[Any], box: Any, times: np.ndarray) -> np.ndarray:
    """(len(times), n): the candidate point maximising ``m(x, t) = sum_i w_i(t) b_i(x)``."""
    return _best_candidates(terms, box, np.stack([_weight(tm)(times) for tm in terms], axis=1))


def _tracking_policy(A: np.ndarray, a: np.ndarray, B: np.ndarray, u_max: np.ndarray,
                     edges: np.ndarray, peaks: np.ndarray, gain: float = 5.0
                     ) -> Policy | None:
    """Saturated LQR tracking of the per-interval peak (``x' = A x + a + B u``); None when the
    pair is not stabilisable. For the single integrator it is ``u = sat(gain (c(t) - x))``."""
    n, m = B.shape
    try:
        P = scipy.linalg.solve_continuous_are(A, B, np.eye(n), np.eye(m) / gain**2)
    except (np.linalg.LinAlgError, ValueError):
        return None
    Kfb = gain**2 * B.T @ P  # R^{-1} B^T P
    # feedforward holding each peak (least squares where it is not an equilibrium)
    U_ff = np.linalg.lstsq(B, -(peaks @ A.T + a).T, rcond=None)[0].T  # (K, m)

    def policy(X: np.ndarray, t: float) -> np.ndarray:
        k = int(np.clip(np.searchsorted(edges, t, side="right") - 1, 0, len(peaks) - 1))
        return saturate(U_ff[k] - (X - peaks[k]) @ Kfb.T, u_max)

    return policy


def _feedback_rollout(policy: Policy, A: np.ndarray, a: np.ndarray, B: np.ndarray,
                      u_max: np.ndarray, X0: np.ndarray, edges: np.ndarray,
                      terms: list[Any], admissible: Callable[[np.ndarray], np.ndarray],
                      dt_max: float = 0.05, dt_late: float = 0.2, t_late: float = np.inf
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Run a feedback with a zero-order hold of at most ``dt_max`` (``dt_late`` after
    ``t_late``; any hold gives an admissible trajectory, the longer one only saves time once the
    transients are over) in the exact discretisation.

    Returns the piecewise-constant inputs (R, K, m) on the interval grid ``edges`` (each
    interval's input is the feedback's mean over it: |mean| <= u_max, and for ``x' = B u`` the
    interval-end states are the feedback's exactly), the objective of the held-input trajectory
    itself (two Gauss nodes per hold, up to ``edges[-1]``) and whether it stayed admissible.
    The held-input trajectory is an admissible open-loop trajectory, so its objective is a
    valid value for the reference.
    """
    m = B.shape[1]
    R, K = X0.shape[0], edges.size - 1
    gauss = 0.5 * (1.0 + np.array([-1.0, 1.0]) / np.sqrt(3.0))
    cache: dict[float, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {}
    exact = _discretisation(A, a, B)

    def disc(tau: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # row-vector form
        E, G, g = exact(tau)
        return E.T, G.T, g

    weights = [_weight(tm) for tm in terms]
    bases = [_basis(tm) for tm in terms]

    U = np.zeros((R, K, m))
    J = np.zeros(R)
    ok = np.asarray(admissible(X0), dtype=bool).copy()
    x = X0.copy()
    for k in range(K):
        h = edges[k + 1] - edges[k]
        hold = dt_max if edges[k] < t_late else dt_late
        steps = max(1, int(np.ceil(h / hold - 1e-9)))
        dt = h / steps
        key = round(dt, 12)
        if key not in cache:
            cache[key] = [disc(dt)] + [disc(f * dt) for f in gauss]
        (Et, Gt, g), *nodes = cache[key]
        t_nodes = edges[k] + dt * (np.arange(steps)[:, None] + gauss[None, :])  # (steps, 2)
        w_nodes = np.stack([w(t_nodes.ravel()).reshape(t_nodes.shape) for w in weights])
        acc = np.zeros((R, m))
        for i in range(steps):
            u = saturate(np.asarray(policy(x, edges[k] + i * dt), dtype=float).reshape(R, m),
                         u_max)
            Xn = np.concatenate([x @ En + u @ Gn + gn for En, Gn, gn in nodes])  # (2R, n)
            for w_i, b in zip(w_nodes, bases, strict=True):
                vals = np.asarray(b(Xn), dtype=float).reshape(len(nodes), R)
                J += 0.5 * dt * (w_i[i] @ vals)
            x = x @ Et + u @ Gt + g
            ok &= np.asarray(admissible(x), dtype=bool)
            acc += u
        U[:, k] = acc / steps
    return U, J, ok


def _peak(terms: list[Any], box: Any, T: float) -> np.ndarray:
    """Candidate argmax of the time-integrated objective sum_i (int_0^T w_i) b_i."""
    wint = [float(_integral_of_weight(_weight(tm), np.zeros(1), T)[0]) for tm in terms]
    return _best_candidates(terms, box, np.asarray(wint))[0]


def _steer_controls(X0: np.ndarray, waypoints: list[np.ndarray] | np.ndarray,
                    edges: np.ndarray, u_max: float | np.ndarray) -> np.ndarray:
    """Single-integrator inputs (R, K, n): full speed to each waypoint in turn.

    ``waypoints`` is a list of (n,) points shared by all rows or an (R, P, n) array."""
    R, n = X0.shape
    K = edges.size - 1
    U = np.zeros((R, K, n))
    x = X0.copy()
    W = np.asarray(waypoints, dtype=float)
    if W.ndim == 2:
        W = np.broadcast_to(W[None], (R,) + W.shape)
    stage = np.zeros(R, dtype=int)
    rows = np.arange(R)
    for k in range(K):
        h = edges[k + 1] - edges[k]
        target = W[rows, stage]
        u = saturate((target - x) / h, u_max)
        U[:, k] = u
        x = x + h * u
        done = np.max(np.abs(target - x), axis=1) < 1e-9
        stage = np.where(done & (stage < W.shape[1] - 1), stage + 1, stage)
    return U


def _free_segments(A: np.ndarray, B: np.ndarray, hard: list[Any], grow: float,
                   samples: int = 48) -> np.ndarray:
    """(len(A), len(B)) True where the segment A_i -> B_k avoids every (grown) hard region."""
    s = np.linspace(0.0, 1.0, samples)
    P = A[:, None, None, :] + s[None, None, :, None] * (B[None, :, None, :] - A[:, None, None, :])
    flat = P.reshape(-1, A.shape[1])
    hit = np.zeros(flat.shape[0], dtype=bool)
    for reg in hard:
        hit |= reg.contains(flat, grow)
    return ~hit.reshape(A.shape[0], B.shape[0], samples).any(axis=2)


def _visibility_start(X0: np.ndarray, peak: np.ndarray, box: Any, hard: list[Any],
                      u_max: np.ndarray, grow: float, per_dim: int = 11) -> np.ndarray:
    """Per row the fastest collision-free polyline x0 -> (<= 2 via points) -> peak, as
    waypoints (R, 3, n) (padded with the peak); rows with no free polyline go straight."""
    V = box.grid(per_dim)
    ok = np.ones(V.shape[0], dtype=bool)
    for reg in hard:
        ok &= ~reg.contains(V, 2 * grow)
    V = V[ok]
    R = X0.shape[0]

    def tt(A: np.ndarray, B: np.ndarray) -> np.ndarray:  # travel time, (len(A), len(B))
        return np.max(np.abs(A[:, None, :] - B[None, :, :]) / u_max, axis=2)

    pk = peak[None, :]
    f0p = _free_segments(X0, pk, hard, grow)[:, 0]
    f0v = _free_segments(X0, V, hard, grow)
    fvp = _free_segments(V, pk, hard, grow)[:, 0]
    fvv = _free_segments(V, V, hard, grow)
    t0v, tvp, tvv = tt(X0, V), tt(V, pk)[:, 0], tt(V, V)
    big = np.inf
    direct = np.where(f0p, tt(X0, pk)[:, 0], big)
    one = np.where(f0v & fvp[None, :], t0v + tvp[None, :], big)  # (R, V)
    two = np.where(f0v[:, :, None] & fvv[None] & fvp[None, None, :],
                   t0v[:, :, None] + tvv[None] + tvp[None, None, :], big)  # (R, V, V)
    W = np.repeat(np.repeat(pk[None], 3, axis=1), R, axis=0)  # (R, 3, n)
    best1 = np.argmin(one, axis=1)
    flat2 = two.reshape(R, -1)
    best2 = np.argmin(flat2, axis=1)
    c1 = one[np.arange(R), best1]
    c2 = flat2[np.arange(R), best2]
    use1 = (c1 < direct) & (c1 <= c2)
    use2 = (c2 < direct) & (c2 < c1)
    W[use1, 0] = V[best1[use1]]
    i2, j2 = np.divmod(best2, V.shape[0])
    W[use2, 0] = V[i2[use2]]
    W[use2, 1] = V[j2[use2]]
    return W


def _transcribe(problem: Any, X0: np.ndarray, T_end: float, fields_fn: FieldsFn,
                n_fine: int, growth: float, n_gauss: int, maxiter: int,
                margin: float, start_policies: Sequence[Policy] = ()
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Best local open-loop optimum per row of X0; returns (values, feasible, U)."""
    box = problem.box
    terms = _terms(problem)
    A, a, B = _identify_linear(fields_fn, box)
    n, m = B.shape
    u_vec = problem.u_max_vector(m)
    u_max = u_vec if m == n else float(u_vec.min())
    span = float(np.max(box.widths)) / float(u_vec.min())
    edges = _time_grid(T_end, span, n_fine, growth, _interval_cap(terms))
    K = edges.size - 1
    tr = _build_transcription(A, a, B, edges, n_gauss)
    R = X0.shape[0]
    lo, hi = box.lo_array, box.hi_array
    hard = _hard_regions(problem)
    Q = tr.n_q
    pen_w = np.concatenate([tr.a_nodes, np.full(K, tr.a_nodes.mean())])

    S_flat = tr.S.reshape(-1, K * m)  # ((Q + K) n, K m): states and gradients as GEMMs
    free = (np.einsum("qij,rj->rqi", tr.P, X0) + tr.r[None]).reshape(R, -1)

    def states(U: np.ndarray) -> np.ndarray:  # U (R, K m) -> (R, Q + K, n)
        return (free + U @ S_flat.T).reshape(R, -1, n)

    def violation(X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-row penalty sum pen_w * viol^2 and its gradient in X."""
        flat = X.reshape(-1, n)
        pw = np.tile(pen_w, R)
        g = np.zeros_like(flat)
        up, dn = np.maximum(flat - hi, 0), np.maximum(lo - flat, 0)
        val = pw * ((up**2).sum(1) + (dn**2).sum(1))
        g += 2 * pw[:, None] * (up - dn)
        for reg in hard:
            depth, dg = reg.depth(flat)
            v = np.maximum(depth + margin, 0.0)
            val += pw * v**2
            g += 2 * (pw * v)[:, None] * dg
        return val.reshape(R, -1).sum(1), g.reshape(X.shape)

    def solve(U0: np.ndarray, mu: float) -> np.ndarray:
        def f(z: np.ndarray) -> tuple[float, np.ndarray]:
            U = z.reshape(R, K * m)
            X = states(U)
            J, gJ = _objective_and_grad(terms, X[:, :Q], tr.t_nodes, tr.a_nodes)
            gX = np.zeros_like(X)
            gX[:, :Q] = -gJ
            total = -J.sum()
            if mu > 0:
                pv, gp = violation(X)
                total += mu * pv.sum()
                gX += mu * gp
            gU = gX.reshape(R, -1) @ S_flat
            return float(total), gU.ravel()

        res = scipy.optimize.minimize(
            f, U0.ravel(), jac=True, method="L-BFGS-B",
            bounds=list(zip(np.tile(-u_vec, R * K), np.tile(u_vec, R * K), strict=True)),
            options={"maxiter": maxiter, "ftol": 1e-13, "gtol": 1e-9},
        )
        return res.x.reshape(R, K * m)

    # starts: straight to the objective's peak; with hard obstacles also the fastest
    # collision-free polyline through <= 2 via points of a grid (visibility start); for any
    # linear dynamics the saturated LQR tracking of the instantaneous peak of m(x, t) and every
    # feedback in start_policies (run on the same interval grid), so the reference is never
    # below a feedback it was shown; the zero input for dynamics other than x' = u
    peak = _peak(terms, box, T_end)
    si = _is_single_integrator(A, a, B)
    starts = [] if si else [np.zeros((R, K * m))]
    if si:
        starts.append(_steer_controls(X0, [peak], edges, u_max).reshape(R, -1))
        for per_dim in (7, 11) if hard else ():
            W = _visibility_start(X0, peak, box, hard, u_vec, margin + 0.02, per_dim)
            starts.append(_steer_controls(X0, W, edges, u_max).reshape(R, -1))
    peaks = _instant_peaks(terms, box, 0.5 * (edges[:-1] + edges[1:]))
    policies = list(start_policies)
    tracking = _tracking_policy(A, a, B, u_vec, edges, peaks)
    if tracking is not None:
        policies.insert(0, tracking)
    mus = [0.0] if not hard and si else [1e1, 1e2, 1e3, 1e4, 1e5]
    best_val = np.full(R, -np.inf)
    best_feas = np.zeros(R, dtype=bool)
    best_U = np.zeros((R, K * m))

    def admissible(X: np.ndarray) -> np.ndarray:
        ok = box.contains(X, grow=1e-6)
        for reg in hard:
            ok &= ~np.asarray(reg.contains(X))
        return ok

    def keep_better(U: np.ndarray, J: np.ndarray | None = None,
                    ok: np.ndarray | None = None) -> None:
        if J is None or ok is None:
            X = states(U)
            J, _ = _objective_and_grad(terms, X[:, :Q], tr.t_nodes, tr.a_nodes)
            ok = admissible(X.reshape(-1, n)).reshape(R, -1).all(1)
        better = (ok & ~best_feas) | ((ok == best_feas) & (J > best_val))
        best_val[:] = np.where(better, J, best_val)
        best_feas[:] = np.where(better, ok, best_feas)
        best_U[better] = U[better]

    # feedback starts: each held-input trajectory is itself a value; the optimiser refines
    # only the best of them (the others cost a full penalty continuation each for nothing)
    best_fb, best_fb_score = None, -np.inf
    for policy in policies:
        U_fb, J_fb, ok_fb = _feedback_rollout(policy, A, a, B, u_vec, X0, edges, terms,
                                              admissible, t_late=4.0 * span)
        keep_better(U_fb.reshape(R, -1), J_fb, ok_fb)
        score = float(np.mean(np.where(ok_fb, J_fb, -np.inf)))
        if best_fb is None or score > best_fb_score:
            best_fb, best_fb_score = U_fb.reshape(R, -1), score
    if best_fb is not None:
        starts.append(best_fb)
    for U0 in starts:
        keep_better(U0)  # a start may already beat the local optimum reached from it
        U = U0
        for mu in mus:
            U = solve(U, mu * max(1.0, span))
        keep_better(U)
    return best_val, best_feas, best_U.reshape(R, K, m)


# --------------------------------------------------------------------------- public entry


def reference_objective(
    problem: Any,
    X0: np.ndarray,
    *,
    horizon: float | None = None,
    fields_fn: FieldsFn | None = None,
    method: str = "auto",
    n_fine: int = 30,
    growth: float = 1.4,
    n_gauss: int = 3,
    maxiter: int = 200,
    margin: float = 0.01,
    start_policies: Sequence[Policy] = (),
    return_info: bool = False,
) -> np.ndarray | ReferenceResult:
    """Open-loop optimum of the problem's objective from each row of ``X0``.

    Parameters
    ----------
    problem
        A :class:`synthesis.problem.NavigationProblem` (uses ``box, u_max, robot, terms,
        unsafe``).
    X0
        (R, n) initial states.
    horizon
        Objective horizon T; ``None`` means infinite (weights must decay).
    fields_fn
        Vector fields ``X -> (N, m+1, n)`` of ``x' = f_0 + sum_j f_j u_j``; default: the single
        integrator for the ``velocity`` robot. The transcription needs them linear
        (``f_0`` affine, ``f_j`` constant).
    method
        ``"auto"`` (closed form where valid, transcription elsewhere), ``"closed_form"``
        (error where it is not valid) or ``"transcription"`` (always transcribe; used to test
        one against the other).
    n_fine, growth, n_gauss, maxiter, margin
        Transcription settings: intervals in the fine initial phase (2.5 box-crossing times),
        growth factor of the later intervals, Gauss nodes per interval, L-BFGS-B iterations
        per penalty stage, clearance kept from hard obstacles.
    start_policies
        Feedbacks ``policy(X, t) -> U`` whose trajectories (on the transcription's interval
        grid, inputs averaged per interval) seed the optimiser besides the built-in starts
        (peak steering, obstacle detours, saturated LQR tracking of the instantaneous peak).
        The reference is then at least the best of them up to the interval discretisation.
    return_info
        Return a :class:`ReferenceResult` instead of the bare values.

    Returns
    -------
    numpy.ndarray or ReferenceResult
        (R,) values ``J_ref(x0)``.

    Raises
    ------
    DensnavError
        Wrong shape of X0, unknown method, non-linear dynamics for the transcription, or
        non-decaying weights with an infinite horizon.
    """
    box = problem.box
    X0 = np.asarray(X0, dtype=float)
    if X0.ndim != 2 or X0.shape[1] != box.n:
        raise DensnavError(f"reference: X0 must have shape (R, {box.n}), got {X0.shape}")
    if method not in ("auto", "closed_form", "transcription"):
        raise DensnavError(f"reference: method {method!r} is not auto|closed_form|transcription")
    fields_fn = _default_fields(problem, fields_fn)
    terms = _terms(problem)
    R = X0.shape[0]
    T = np.inf if horizon is None else float(horizon)
    values = np.full(R, np.nan)
    meth = np.full(R, "transcription", dtype=object)
    feas = np.ones(R, dtype=bool)

    A, a, B = _identify_linear(fields_fn, box)
    u_max = problem.u_max_vector(B.shape[1])
    closed_ok = method != "transcription" and _is_single_integrator(A, a, B)
    centers = [_radial_center(tm, box) for tm in terms] if closed_ok else [None]
    closed_ok = closed_ok and all(c is not None for c in centers)
    if closed_ok:
        c0 = centers[0]
        closed_ok = all(np.allclose(c, c0) for c in centers) and box.contains(c0[None])[0]
        tgrid = np.linspace(0.0, min(T, 1e4), 2001)
        closed_ok = closed_ok and all(np.all(_weight(tm)(tgrid) >= 0) for tm in terms)
    todo = np.ones(R, dtype=bool)
    if closed_ok:
        vals = np.zeros(R)
        for tm in terms:
            vals += closed_form_single_integrator(_basis(tm), _weight(tm), c0, u_max, X0, horizon)
        # the clip path must avoid hard obstacles
        hard = _hard_regions(problem)
        clear = np.ones(R, dtype=bool)
        if hard:
            tt = np.linspace(0.0, 2.0 * float(np.max(box.widths)) / float(u_max.min()), 401)
            P = np.clip(c0[None, None, :], X0[:, None, :] - tt[None, :, None] * u_max,
                        X0[:, None, :] + tt[None, :, None] * u_max).reshape(-1, box.n)
            for reg in hard:
                clear &= ~np.asarray(reg.contains(P)).reshape(R, -1).any(1)
        values[clear] = vals[clear]
        meth[clear] = "closed_form"
        todo = ~clear
    elif method == "closed_form":
        raise DensnavError("reference: the closed form needs the single integrator, bases "
                           "radially non-increasing about one centre and weights >= 0")
    if np.any(todo):
        if method == "closed_form":
            raise DensnavError(f"reference: {int(todo.sum())} initial conditions meet a hard "
                               "obstacle on the straight path; the closed form does not apply")
        T_end = T if np.isfinite(T) else _infinite_end([_weight(tm) for tm in terms])
        v, ok, _ = _transcribe(problem, X0[todo], T_end, fields_fn, n_fine, growth, n_gauss,
                               maxiter, margin, start_policies)
        values[todo] = v
        feas[todo] = ok
    if not return_info:
        return values
    return ReferenceResult(values=values, method=meth.astype(str), feasible=feas, horizon=T,
                           settings={"method": method, "n_fine": n_fine, "growth": growth,
                                     "n_gauss": n_gauss, "maxiter": maxiter, "margin": margin})


# --------------------------------------------------------------------------- relaxed cases


@dataclass
class RelaxationBounds:
    """Bracket of the best single-feedback objective when the program is a relaxation.

    Attributes
    ----------
    upper : the program's optimum (several densities each with their own rho_bar: an upper
        bound on what one feedback achieves when ``relaxed``; a prediction otherwise).
    lower : the achieved (Monte-Carlo) objective of the recovered feedback, a lower bound on
        the best single feedback (up to its standard error ``lower_stderr``).
    relaxed : whether the program relaxes one shared u (K > 1, or several densities).
    gap : ``(upper - lower) / |upper|``.
    """

    upper: float
    lower: float
    lower_stderr: float
    relaxed: bool
    gap: float

    def to_dict(self) -> dict[str, Any]:
        return {"upper": self.upper, "lower": self.lower, "lower_stderr": self.lower_stderr,
                "relaxed": self.relaxed, "gap": self.gap}


def relaxation_bounds(result: Any, achieved: float, achieved_stderr: float = 0.0
                      ) -> RelaxationBounds:
    """Report the relaxation optimum (upper) beside the achieved objective (lower).

    Parameters
    ----------
    result
        A ``SynthesisResult`` (uses ``objective_predicted`` and ``program.relaxation``; a
        result without a program counts as relaxed when it has several controller densities).
    achieved, achieved_stderr
        Monte-Carlo objective of its controller and its standard error.
    """
    upper = float(result.objective_predicted)
    prog = getattr(result, "program", None)
    relaxed = bool(getattr(prog, "relaxation", False)) or (
        prog is not None and sum(b.role in ("objective", "chain")
                                 for b in getattr(prog, "densities", [])) > 1)
    gap = (upper - float(achieved)) / max(abs(upper), 1e-300)
    return RelaxationBounds(upper, float(achieved), float(achieved_stderr), relaxed, float(gap))
