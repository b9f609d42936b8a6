"""The reference in the evaluator's accounting, for dynamics other than ``x' = u``.

Inputs are held for one control period ``dt`` (the closed loop's zero-order hold) over the
evaluator's horizon T, and a trajectory's value is what ``densnav.metrics`` computes for a
rollout: the trapezoid rule at the control instants plus the tail beyond T with the state
frozen at x(T) (``docs/evaluation.md``, ``docs/reference.md``). A feedback's held trajectory is
then a point of the optimised set with exactly its value, so the reference started from it is
never below it. The dynamics are ``x' = A x + a + B u`` (:func:`synthesis.reference.model.
identify_linear`), discretised exactly per control period.

The optimiser moves the inputs of the first ``n_window`` periods; after the window each start
keeps its own inputs (the states there are ``E^k x(window) + d_k``, linear in the window's
inputs, so the whole horizon enters the objective and the constraints). Box bounds on u by
L-BFGS-B; the domain and the hard sets by a penalty continuation; every value returned is an
admissible trajectory's value (checked at every control instant).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import scipy.optimize

from synthesis.actuation import saturate
from synthesis.reference.model import (
    FieldsFn,
    Policy,
    discretisation,
    hard_regions,
    linearise,
    objective_terms,
    rk4_step,
    weight_of,
    weighted_bases,
)
from synthesis.reference.starts import (
    instant_peaks,
    peak_of,
    polyline_tracking,
    tracking_policy,
    via_points,
    visibility_start,
)
from synthesis.reference.transcription import interval_cap, time_grid


def held_coefficients(terms: list[Any], dt: float, N: int, tail: bool = True) -> np.ndarray:
    """(I, N + 1) weight of ``b_i(x_k)`` in the evaluator's J: ``w_i(t_k)`` times the trapezoid
    weight at the control instants ``t_k = k dt``, plus (``tail``) ``int_T^inf w_i`` at
    ``k = N`` (the frozen-state tail; 0 for a weight without a finite tail, as the evaluator
    does)."""
    t = dt * np.arange(N + 1)
    trap = np.full(N + 1, dt)
    trap[[0, -1]] = 0.5 * dt
    C = np.stack([weight_of(tm)(t) * trap for tm in terms])
    for i, tm in enumerate(terms if tail else ()):
        rest = float(tm.weight.tail_integral(float(t[-1])))
        C[i, -1] += rest if np.isfinite(rest) else 0.0
    return C


Step = Callable[[np.ndarray, np.ndarray], np.ndarray]


def linear_step(E: np.ndarray, G: np.ndarray, g: np.ndarray) -> Step:
    """The exact held step ``x E^T + u G^T + g`` of linear dynamics (rows of samples)."""
    Et, Gt = E.T, G.T
    return lambda X, U: X @ Et + U @ Gt + g


def held_rollout(policy: Policy, step: Step, u_max: np.ndarray, X0: np.ndarray, dt: float,
                 N: int) -> tuple[np.ndarray, np.ndarray]:
    """A feedback in the closed loop's zero-order hold, ``u_k = sat(policy(x_k, t_k))`` held
    over ``[t_k, t_k + dt)`` (``step``: one period); returns the inputs (R, N, m) and the
    states (R, N + 1, n)."""
    R, m = X0.shape[0], u_max.shape[0]
    U = np.zeros((R, N, m))
    X = np.zeros((R, N + 1, X0.shape[1]))
    X[:, 0] = X0
    for k in range(N):
        u = saturate(np.asarray(policy(X[:, k], k * dt), dtype=float).reshape(R, m), u_max)
        U[:, k] = u
        X[:, k + 1] = step(X[:, k], u)
    return U, X


class HeldAccount:
    """The evaluator's accounting of a batch of trajectories (R, N + 1, n): value, admissibility
    (the domain and the hard sets at every control instant), the best value per state so far.

    Parameters
    ----------
    problem
        The navigation problem (box, u_max, terms, unsafe).
    R, m
        Initial states in the batch and inputs of the model.
    dt, horizon, tail
        The control period, the evaluator's horizon T (N = round(T / dt) periods) and whether
        the frozen-state tail beyond T counts (the infinite-horizon objective).
    """

    def __init__(self, problem: Any, R: int, m: int, dt: float, horizon: float,
                 tail: bool = True) -> None:
        self.box, self.R, self.m = problem.box, R, m
        self.n = self.box.n
        self.terms = objective_terms(problem)
        self.hard = hard_regions(problem)
        self.u_vec = problem.u_max_vector(m)
        self.dt = float(dt)
        self.N = max(1, int(round(horizon / dt)))
        self.C = held_coefficients(self.terms, self.dt, self.N, tail)
        self.best_val = np.full(R, -np.inf)  # admissible
        self.best_any = np.full(R, -np.inf)

    def admissible(self, X: np.ndarray) -> np.ndarray:
        """(R,) trajectories inside the domain and outside every hard set at every instant."""
        flat = X.reshape(-1, self.n)
        ok = self.box.contains(flat, grow=1e-6)
        for reg in self.hard:
            ok &= ~np.asarray(reg.contains(flat[:, :reg.shape.n]))
        return ok.reshape(self.R, -1).all(1)

    def value(self, X: np.ndarray) -> np.ndarray:
        """(R,) the evaluator's J of the trajectories X (R, N + 1, n)."""
        return weighted_bases(self.terms, X, self.C, grad=False)[0]

    def keep_better(self, X: np.ndarray) -> None:
        """Keep X's value per state where it beats the best so far (admissible and any)."""
        J, ok = self.value(X), self.admissible(X)
        self.best_val[:] = np.where(ok & (J > self.best_val), J, self.best_val)
        self.best_any[:] = np.maximum(J, self.best_any)

    def result(self) -> tuple[np.ndarray, np.ndarray]:
        """(values, feasible): the best admissible value per state, else the best value."""
        feas = np.isfinite(self.best_val)
        return np.where(feas, self.best_val, self.best_any), feas


class HeldTranscription(HeldAccount):
    """Linear dynamics in the evaluator's accounting (:class:`HeldAccount`): the window's
    states as a linear map of its inputs, the continuation after it, the penalty of leaving the
    domain or entering a hard set and the local optimiser.

    Parameters
    ----------
    problem, dt, horizon, tail
        As for :class:`HeldAccount`.
    X0
        (R, n) initial states.
    A, a, B
        The dynamics ``x' = A x + a + B u``.
    n_window
        Periods whose inputs the optimiser moves (capped at N).
    margin
        Clearance from the hard sets in the penalty.
    """

    def __init__(self, problem: Any, X0: np.ndarray, A: np.ndarray, a: np.ndarray,
                 B: np.ndarray, dt: float, horizon: float, n_window: int, margin: float,
                 tail: bool = True) -> None:
        super().__init__(problem, X0.shape[0], B.shape[1], dt, horizon, tail)
        self.X0, self.margin, n = X0, margin, self.n
        self.W = min(self.N, int(n_window))
        self.E, self.G, self.g = discretisation(A, a, B)(self.dt)
        self.pen_w = np.full(self.N + 1, self.dt)
        self._window_map()
        # E^k, k = 1 .. N - W: the states after the window from the state at its end
        Phi = np.empty((self.N - self.W, n, n))
        Pk = np.eye(n)
        for k in range(self.N - self.W):
            Pk = self.E @ Pk
            Phi[k] = Pk
        self.Phi = Phi

    def _window_map(self) -> None:
        """``x_k = free_k + S_k u`` for k = 1..W (S flattened to (W n, W m))."""
        n, m, W = self.n, self.m, self.W
        S = np.zeros((W, n, W * m))
        free = np.zeros((self.R, W, n))
        Sk, xk = np.zeros((n, W * m)), self.X0.copy()
        for k in range(W):
            Sk = self.E @ Sk
            Sk[:, k * m:(k + 1) * m] += self.G
            xk = xk @ self.E.T + self.g
            S[k], free[:, k] = Sk, xk
        self.S_flat = S.reshape(W * n, W * m)
        self.free = free.reshape(self.R, W * n)

    def continuation(self, U_tail: np.ndarray) -> np.ndarray:
        """(R, N - W, n) the states after the window driven by ``U_tail`` (R, N - W, m) from
        x(window) = 0; the states are then ``E^k x(window) + d_k``."""
        d = np.zeros((self.R, self.N - self.W, self.n))
        x = np.zeros((self.R, self.n))
        Et, Gt = self.E.T, self.G.T
        for k in range(self.N - self.W):
            x = x @ Et + U_tail[:, k] @ Gt + self.g
            d[:, k] = x
        return d

    def states(self, Uw: np.ndarray, d: np.ndarray, rows: slice = slice(None)) -> np.ndarray:
        """Window inputs (R', W m) and continuation d (R', N - W, n) of the batch's ``rows``
        -> states (R', N + 1, n)."""
        Xw = (self.free[rows] + Uw @ self.S_flat.T).reshape(Uw.shape[0], self.W, self.n)
        Xt = np.einsum("kij,rj->rki", self.Phi, Xw[:, -1]) + d
        return np.concatenate([self.X0[rows][:, None], Xw, Xt], axis=1)

    def violation(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-row penalty ``sum_k dt viol_k^2`` (domain, hard sets grown by the margin) and its
        gradient in X."""
        flat = X.reshape(-1, self.n)
        pw = np.tile(self.pen_w, X.shape[0])
        up = np.maximum(flat - self.box.hi_array, 0)
        dn = np.maximum(self.box.lo_array - flat, 0)
        val = pw * ((up**2).sum(1) + (dn**2).sum(1))
        g = 2 * pw[:, None] * (up - dn)
        for reg in self.hard:
            k = reg.shape.n
            depth, dg = reg.depth(flat[:, :k])
            v = np.maximum(depth + self.margin, 0.0)
            val += pw * v**2
            g[:, :k] += 2 * (pw * v)[:, None] * dg
        return val.reshape(X.shape[0], -1).sum(1), g.reshape(X.shape)

    def local_optimum(self, U0: np.ndarray, d: np.ndarray, mu: float, maxiter: int
                      ) -> np.ndarray:
        """L-BFGS-B from the window inputs U0 (R, W m) on -J + mu x penalty, |u_j| <= u_max,
        one initial state at a time (the states' problems are independent: a joint run would
        share one line search and one iteration budget among them)."""
        W, n = self.W, self.n
        bounds = list(zip(np.tile(-self.u_vec, W), np.tile(self.u_vec, W), strict=True))
        out = np.empty_like(U0)
        for r in range(self.R):
            rows = slice(r, r + 1)

            def f(z: np.ndarray, rows: slice = rows) -> tuple[float, np.ndarray]:
                X = self.states(z[None], d[rows], rows)
                J, gX = weighted_bases(self.terms, X, self.C)
                gX = -gX
                total = -J.sum()
                if mu > 0:
                    pv, gp = self.violation(X)
                    total += mu * pv.sum()
                    gX += mu * gp
                gw = gX[:, 1:W + 1].copy()
                gw[:, -1] += np.einsum("kij,rki->rj", self.Phi, gX[:, W + 1:])
                return float(total), (gw.reshape(1, W * n) @ self.S_flat).ravel()

            res = scipy.optimize.minimize(f, U0[r], jac=True, method="L-BFGS-B", bounds=bounds,
                                          options={"maxiter": maxiter, "ftol": 1e-15,
                                                   "gtol": 1e-10})
            out[r] = res.x
        return out

    def refine(self, U_full: np.ndarray, mus: Sequence[float], maxiter: int) -> None:
        """The penalty continuation from the held inputs U_full (R, N, m); keeps the start's
        and every stage's admissible values."""
        d = self.continuation(U_full[:, self.W:])
        U = U_full[:, :self.W].reshape(self.R, -1)
        self.keep_better(self.states(U, d))
        for mu in mus:
            U = self.local_optimum(U, d, mu, maxiter)
            self.keep_better(self.states(U, d))


def held_starts(A: np.ndarray, a: np.ndarray, B: np.ndarray, problem: Any, X0: np.ndarray,
                T: float, margin: float, start_policies: Sequence[Policy]) -> list[Policy]:
    """The feedbacks whose held trajectories start the optimiser: the zero input, the saturated
    LQR tracking of the instantaneous peak of m(x, t), with hard sets the LQR tracking of the
    fastest collision-free polylines to the objective's peak through <= 2 via points (two
    clearances, two speeds: 0.25 and 0.5 u_max per second), and every given feedback. The LQR
    laws are designed on ``x' = A x + a + B u`` (the dynamics, or their linearisation at the
    peak)."""
    box, terms, hard = problem.box, objective_terms(problem), hard_regions(problem)
    u_vec = problem.u_max_vector(B.shape[1])
    span = float(np.max(box.widths)) / float(u_vec.min())
    edges = time_grid(T, span, 30, 1.4, interval_cap(terms))
    peaks = instant_peaks(terms, box, 0.5 * (edges[:-1] + edges[1:]))
    policies: list[Policy | None] = [
        lambda X, t: np.zeros((X.shape[0], B.shape[1])),
        tracking_policy(A, a, B, u_vec, edges, peaks)]
    if hard:
        peak = peak_of(terms, box, T)
        V = via_points(box, hard, peak)
        for grow in (margin + 0.05, margin + 0.15):
            W = visibility_start(X0, peak, box, hard, np.ones(box.n), grow, V=V)
            points = np.concatenate([X0[:, None], W], axis=1)
            for speed in (0.25, 0.5):
                policies.append(polyline_tracking(A, a, B, u_vec, points,
                                                  speed * float(u_vec.min())))
    return [p for p in policies if p is not None] + list(start_policies)


def held_reference(problem: Any, X0: np.ndarray, fields_fn: FieldsFn,
                   linear: tuple[np.ndarray, np.ndarray, np.ndarray] | None, *, dt: float,
                   horizon: float, tail: bool, n_window: int, maxiter: int, margin: float,
                   start_policies: Sequence[Policy] = ()) -> tuple[np.ndarray, np.ndarray]:
    """Best admissible value per row of X0 in the evaluator's accounting (values, feasible).

    Every start (:func:`held_starts`) is run as the closed loop runs it and is a value itself.
    With ``linear = (A, a, B)`` (the exact dynamics) the best admissible start per state (else
    the best start) is refined by the penalty continuation mu = 1e2 .. 1e6 (without hard sets,
    where only the domain is penalised: 1e4, 1e6), L-BFGS-B with at most ``maxiter``
    iterations per stage. Without (nonlinear drift) the starts run by RK4 (4 steps per period)
    and the best of them is the value: no refinement."""
    T = horizon
    if linear is None:
        peak = peak_of(objective_terms(problem), problem.box, T)
        A, a, B = linearise(fields_fn, peak)
        acc = HeldAccount(problem, X0.shape[0], B.shape[1], dt, T, tail)
        step = rk4_step(fields_fn, acc.dt)
    else:
        A, a, B = linear
        acc = HeldTranscription(problem, X0, A, a, B, dt, T, n_window, margin, tail)
        step = linear_step(acc.E, acc.G, acc.g)
    best_U = np.zeros((acc.R, acc.N, acc.m))
    score = np.full(acc.R, -np.inf)
    for policy in held_starts(A, a, B, problem, X0, T, margin, start_policies):
        U, X = held_rollout(policy, step, acc.u_vec, X0, acc.dt, acc.N)
        J, ok = acc.value(X), acc.admissible(X)
        acc.keep_better(X)
        s = np.where(ok, J, J - 1e12)  # admissible starts first
        better = s > score
        best_U[better], score[better] = U[better], s[better]
    if isinstance(acc, HeldTranscription):
        acc.refine(best_U, [1e2, 1e3, 1e4, 1e5, 1e6] if acc.hard else [1e4, 1e6], maxiter)
    return acc.result()
