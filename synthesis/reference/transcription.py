"""The reference by direct transcription: piecewise constant inputs on a graded time grid.

Exact discretisation of ``x' = A x + a + B u``, the objective by Gauss nodes per interval, box
bounds on u handled by L-BFGS-B, domain and hard obstacles by a penalty continuation, several
starts (:mod:`synthesis.reference.starts`). With obstacles the problem is nonconvex: the
result is the best local optimum found (a feasible trajectory's value).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.optimize

from synthesis.reference.model import (
    FieldsFn,
    Policy,
    discretisation,
    hard_regions,
    identify_linear,
    is_single_integrator,
    objective_terms,
    weight_of,
    weighted_bases,
)
from synthesis.reference.starts import (
    feedback_rollout,
    instant_peaks,
    peak_of,
    steer_controls,
    tracking_policy,
    visibility_start,
)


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


def time_grid(T: float, span: float, n_fine: int, growth: float,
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


def build_transcription(A: np.ndarray, a: np.ndarray, B: np.ndarray, edges: np.ndarray,
                         n_gauss: int) -> _Transcription:
    n, m = B.shape
    K = edges.size - 1
    s, gw = np.polynomial.legendre.leggauss(n_gauss)
    frac = 0.5 * (s + 1.0)
    disc = discretisation(A, a, B)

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


def objective_and_grad(terms: list[Any], X: np.ndarray, t: np.ndarray, a: np.ndarray,
                        fd_step: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """Per-row value sum_q a_q m(X_q, t_q) and dJ/dX; X (R, Q, n)."""
    C = np.stack([weight_of(tm)(t) * a for tm in terms])
    return weighted_bases(terms, X, C, fd_step=fd_step)


def interval_cap(terms: list[Any], per_period: int = 24) -> float:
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


class _Transcribed:
    """One batch of initial states on one interval grid: the states as linear maps of the
    inputs, the penalty of leaving the domain or entering a hard obstacle, the local optimiser,
    and the best value found per state so far."""

    def __init__(self, problem: Any, X0: np.ndarray, T_end: float, fields_fn: FieldsFn,
                 n_fine: int, growth: float, n_gauss: int, margin: float) -> None:
        self.problem, self.box, self.X0, self.margin = problem, problem.box, X0, margin
        self.terms = objective_terms(problem)
        self.A, self.a, self.B = identify_linear(fields_fn, self.box)
        n, m = self.B.shape
        self.n, self.m, self.R = n, m, X0.shape[0]
        self.u_vec = problem.u_max_vector(m)
        self.u_max = self.u_vec if m == n else float(self.u_vec.min())
        self.span = float(np.max(self.box.widths)) / float(self.u_vec.min())
        self.edges = time_grid(T_end, self.span, n_fine, growth, interval_cap(self.terms))
        self.K = self.edges.size - 1
        self.tr = build_transcription(self.A, self.a, self.B, self.edges, n_gauss)
        self.hard = hard_regions(problem)
        self.Q = self.tr.n_q
        self.pen_w = np.concatenate([self.tr.a_nodes, np.full(self.K, self.tr.a_nodes.mean())])
        # ((Q + K) n, K m): states and gradients as GEMMs
        self.S_flat = self.tr.S.reshape(-1, self.K * m)
        self.free = (np.einsum("qij,rj->rqi", self.tr.P, X0) + self.tr.r[None]).reshape(
            self.R, -1)
        self.best_val = np.full(self.R, -np.inf)
        self.best_feas = np.zeros(self.R, dtype=bool)
        self.best_U = np.zeros((self.R, self.K * m))

    def states(self, U: np.ndarray) -> np.ndarray:
        """U (R, K m) -> states (R, Q + K, n) at the Gauss nodes and the interval ends."""
        return (self.free + U @ self.S_flat.T).reshape(self.R, -1, self.n)

    def violation(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-row penalty sum pen_w * viol^2 and its gradient in X."""
        flat = X.reshape(-1, self.n)
        pw = np.tile(self.pen_w, self.R)
        g = np.zeros_like(flat)
        up = np.maximum(flat - self.box.hi_array, 0)
        dn = np.maximum(self.box.lo_array - flat, 0)
        val = pw * ((up**2).sum(1) + (dn**2).sum(1))
        g += 2 * pw[:, None] * (up - dn)
        for reg in self.hard:
            depth, dg = reg.depth(flat)
            v = np.maximum(depth + self.margin, 0.0)
            val += pw * v**2
            g += 2 * (pw * v)[:, None] * dg
        return val.reshape(self.R, -1).sum(1), g.reshape(X.shape)

    def local_optimum(self, U0: np.ndarray, mu: float, maxiter: int) -> np.ndarray:
        """L-BFGS-B from U0 on -J + mu x penalty, inputs in the box |u_j| <= u_max."""
        R, K, m, Q, tr = self.R, self.K, self.m, self.Q, self.tr

        def f(z: np.ndarray) -> tuple[float, np.ndarray]:
            U = z.reshape(R, K * m)
            X = self.states(U)
            J, gJ = objective_and_grad(self.terms, X[:, :Q], tr.t_nodes, tr.a_nodes)
            gX = np.zeros_like(X)
            gX[:, :Q] = -gJ
            total = -J.sum()
            if mu > 0:
                pv, gp = self.violation(X)
                total += mu * pv.sum()
                gX += mu * gp
            gU = gX.reshape(R, -1) @ self.S_flat
            return float(total), gU.ravel()

        res = scipy.optimize.minimize(
            f, U0.ravel(), jac=True, method="L-BFGS-B",
            bounds=list(zip(np.tile(-self.u_vec, R * K), np.tile(self.u_vec, R * K),
                            strict=True)),
            options={"maxiter": maxiter, "ftol": 1e-13, "gtol": 1e-9},
        )
        return res.x.reshape(R, K * m)

    def admissible(self, X: np.ndarray) -> np.ndarray:
        ok = self.box.contains(X, grow=1e-6)
        for reg in self.hard:
            ok &= ~np.asarray(reg.contains(X))
        return ok

    def keep_better(self, U: np.ndarray, J: np.ndarray | None = None,
                    ok: np.ndarray | None = None) -> None:
        """Keep U's value per state where it beats the best so far (feasible first)."""
        if J is None or ok is None:
            X = self.states(U)
            J, _ = objective_and_grad(self.terms, X[:, :self.Q], self.tr.t_nodes,
                                      self.tr.a_nodes)
            ok = self.admissible(X.reshape(-1, self.n)).reshape(self.R, -1).all(1)
        better = (ok & ~self.best_feas) | ((ok == self.best_feas) & (J > self.best_val))
        self.best_val[:] = np.where(better, J, self.best_val)
        self.best_feas[:] = np.where(better, ok, self.best_feas)
        self.best_U[better] = U[better]

    def starts(self, T_end: float, start_policies: Sequence[Policy]) -> list[np.ndarray]:
        """Straight to the objective's peak; with hard obstacles also the fastest
        collision-free polyline through <= 2 via points of a grid (visibility start); the
        best of the feedback starts (the saturated LQR tracking of the instantaneous peak of
        m(x, t) and every feedback in start_policies, each a value itself); the zero input for
        dynamics other than x' = u."""
        R, box, X0, edges = self.R, self.box, self.X0, self.edges
        A, a, B = self.A, self.a, self.B
        peak = peak_of(self.terms, box, T_end)
        si = is_single_integrator(A, a, B)
        starts = [] if si else [np.zeros((R, self.K * self.m))]
        if si:
            starts.append(steer_controls(X0, [peak], edges, self.u_max).reshape(R, -1))
            for per_dim in (7, 11) if self.hard else ():
                W = visibility_start(X0, peak, box, self.hard, self.u_vec, self.margin + 0.02,
                                     per_dim)
                starts.append(steer_controls(X0, W, edges, self.u_max).reshape(R, -1))
        peaks = instant_peaks(self.terms, box, 0.5 * (edges[:-1] + edges[1:]))
        policies = list(start_policies)
        tracking = tracking_policy(A, a, B, self.u_vec, edges, peaks)
        if tracking is not None:
            policies.insert(0, tracking)
        # the optimiser refines only the best feedback start (the others would cost a full
        # penalty continuation each for nothing)
        best_fb, best_fb_score = None, -np.inf
        for policy in policies:
            U_fb, J_fb, ok_fb = feedback_rollout(policy, A, a, B, self.u_vec, X0, edges,
                                                 self.terms, self.admissible,
                                                 t_late=4.0 * self.span)
            self.keep_better(U_fb.reshape(R, -1), J_fb, ok_fb)
            score = float(np.mean(np.where(ok_fb, J_fb, -np.inf)))
            if best_fb is None or score > best_fb_score:
                best_fb, best_fb_score = U_fb.reshape(R, -1), score
        if best_fb is not None:
            starts.append(best_fb)
        return starts


def transcribe(problem: Any, X0: np.ndarray, T_end: float, fields_fn: FieldsFn,
               n_fine: int, growth: float, n_gauss: int, maxiter: int,
               margin: float, start_policies: Sequence[Policy] = ()
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Best local open-loop optimum per row of X0; returns (values, feasible, U (R, K, m)).

    From every start (:meth:`_Transcribed.starts`) a penalty continuation (mu = 10 .. 1e5 x
    the crossing time; none without obstacles for x' = u) of L-BFGS-B runs; the best
    admissible value per state is kept (a start may beat the local optimum reached from it).
    """
    t = _Transcribed(problem, X0, T_end, fields_fn, n_fine, growth, n_gauss, margin)
    mus = ([0.0] if not t.hard and is_single_integrator(t.A, t.a, t.B)
           else [1e1, 1e2, 1e3, 1e4, 1e5])
    for U0 in t.starts(T_end, start_policies):
        t.keep_better(U0)
        U = U0
        for mu in mus:
            U = t.local_optimum(U, mu * max(1.0, t.span), maxiter)
        t.keep_better(U)
    return t.best_val, t.best_feas, t.best_U.reshape(t.R, t.K, t.m)
