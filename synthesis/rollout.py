"""Fast model-based closed-loop rollouts (RK4) and the Monte-Carlo objective.

Independent of the program: used to check a controller's predicted objective against what it
achieves on the model (tests, "opt", "suite"). MuJoCo closed loop is ``sim.batched``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from densnav_data.errors import DensnavError
from estimation.operators import single_integrator
from synthesis.problem import NavigationProblem

FieldsFn = Callable[[np.ndarray], np.ndarray]
Policy = Callable[[np.ndarray, float], np.ndarray]


def _rhs(fields_fn: FieldsFn, policy: Policy, X: np.ndarray, t: float) -> np.ndarray:
    F = np.asarray(fields_fn(X))  # (R, m+1, n)
    U = np.asarray(policy(X, t), dtype=float).reshape(X.shape[0], F.shape[1] - 1)
    return F[:, 0, :] + np.einsum("rjn,rj->rn", F[:, 1:, :], U)


def rk4_step(fields_fn: FieldsFn, policy: Policy, X: np.ndarray, t: float, dt: float
             ) -> np.ndarray:
    """One classical Runge-Kutta step of x' = f_0(x) + sum_j f_j(x) u_j(x, t)."""
    k1 = _rhs(fields_fn, policy, X, t)
    k2 = _rhs(fields_fn, policy, X + 0.5 * dt * k1, t + 0.5 * dt)
    k3 = _rhs(fields_fn, policy, X + 0.5 * dt * k2, t + 0.5 * dt)
    k4 = _rhs(fields_fn, policy, X + dt * k3, t + dt)
    return X + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)


def integrate_rk4(fields_fn: FieldsFn, policy: Policy, X0: np.ndarray, dt: float,
                  n_steps: int) -> np.ndarray:
    """Trajectories (R, n_steps + 1, n) from X0 (R, n) with fixed-step RK4.

    Parameters
    ----------
    fields_fn
        ``fields_fn(X) -> (R, m+1, n)``: drift and input fields
        (e.g. ``single_integrator().fields``).
    policy
        ``policy(X, t) -> (R, m)``.
    """
    X = np.array(X0, dtype=float, ndmin=2)
    out = np.empty((X.shape[0], int(n_steps) + 1, X.shape[1]))
    out[:, 0] = X
    for k in range(int(n_steps)):
        X = rk4_step(fields_fn, policy, X, k * dt, dt)
        out[:, k + 1] = X
    return out


@dataclass
class MonteCarloObjective:
    """Monte-Carlo estimate of the objective from R rollouts (see :func:`monte_carlo_objective`).

    ``mean`` / ``per_rollout`` include the frozen-state tail estimate b(x_T) int_T^inf w;
    ``tail_bound`` bounds |true tail| of any rollout (so the truncated part is exact up to the
    quadrature in t); ``occupation`` maps each unsafe region to the mean discounted occupation
    (same time weight as the first objective term, normalised by its w(0)); ``entered`` to the
    fraction of rollouts that ever entered it; ``max_abs_u`` and ``finite`` summarise the run.
    """

    mean: float
    stderr: float
    per_rollout: np.ndarray
    tail_bound: float
    truncated_mean: float
    occupation: dict[str, tuple[float, float]]
    entered: dict[str, float]
    max_abs_u: float
    finite: bool
    final_states: np.ndarray


def monte_carlo_objective(
    problem: NavigationProblem,
    policy: Policy,
    X0: np.ndarray,
    *,
    dt: float = 0.1,
    horizon: float = 500.0,
    fields_fn: FieldsFn | None = None,
) -> MonteCarloObjective:
    """Objective int_0^T sum_i w_i(t) b_i(x(t)) dt per rollout (Simpson in t), times the mass
    of delta_0 (X0 are draws from delta_0 / mass), plus the tail beyond T (frozen-state
    estimate, with the worst-case bound reported).

    Parameters
    ----------
    problem
        Gives m(x, t), the unsafe sets and the mass of delta_0.
    policy
        ``policy(X, t) -> U``.
    X0
        (R, n) initial states, draws from delta_0 / mass.
    dt, horizon
        RK4 step and horizon T (the number of steps is rounded to an even number).
    fields_fn
        Vector fields; default the single integrator x' = u of the problem's dimension.
    """
    X = np.array(X0, dtype=float, ndmin=2)
    if X.shape[1] != problem.n_dims:
        raise DensnavError(f"monte_carlo_objective: X0 has {X.shape[1]} columns, problem "
                           f"{problem.name!r} has dimension {problem.n_dims}")
    fields_fn = fields_fn or single_integrator(problem.n_dims).fields
    n_steps = int(np.ceil(horizon / dt / 2.0)) * 2
    t = np.arange(n_steps + 1) * dt
    Wt = problem.weights(t)  # (T+1, n_terms)
    simpson = np.ones(n_steps + 1)
    simpson[1:-1:2], simpson[2:-1:2] = 4.0, 2.0
    simpson *= dt / 3.0
    w_occ = Wt[:, 0] / Wt[0, 0] if Wt[0, 0] != 0 else np.ones_like(t)
    R = X.shape[0]
    acc = np.zeros(R)
    occ = {r.name: np.zeros(R) for r in problem.unsafe}
    entered = {r.name: np.zeros(R, dtype=bool) for r in problem.unsafe}
    max_u, finite = 0.0, True

    def accumulate(k: int, Xk: np.ndarray) -> None:
        acc[:] += simpson[k] * (problem.bases(Xk) @ Wt[k])
        for r in problem.unsafe:
            inside = r.contains(Xk)
            occ[r.name] += simpson[k] * w_occ[k] * inside
            entered[r.name] |= inside

    def tracked(Xs: np.ndarray, ts: float) -> np.ndarray:
        nonlocal max_u
        U = np.asarray(policy(Xs, ts), dtype=float)
        max_u = max(max_u, float(np.max(np.abs(U))) if U.size else 0.0)
        return U

    accumulate(0, X)
    for k in range(n_steps):
        X = rk4_step(fields_fn, tracked, X, t[k], dt)
        if not np.all(np.isfinite(X)):
            finite = False
            X = np.nan_to_num(X)
        accumulate(k + 1, X)
    mass = problem.initial.mass
    T = t[-1]
    tail_est = np.zeros(R)
    tail_bound = 0.0
    B_T = problem.bases(X)
    for i, term in enumerate(problem.terms):
        w = term.weight
        tail_w = w.integral() - float(np.sum(simpson * w.value(t)))  # int_T^inf w
        tail_est += B_T[:, i] * tail_w
        tail_bound += term.basis.max_abs * w.tail_abs_bound(T)
    per = mass * (acc + tail_est)
    return MonteCarloObjective(
        mean=float(per.mean()), stderr=float(per.std(ddof=1) / np.sqrt(R)) if R > 1 else 0.0,
        per_rollout=per, tail_bound=float(mass * tail_bound),
        truncated_mean=float(mass * acc.mean()),
        occupation={k: (float(mass * v.mean()), float(mass * v.std(ddof=1) / np.sqrt(max(R, 2))))
                    for k, v in occ.items()},
        entered={k: float(v.mean()) for k, v in entered.items()},
        max_abs_u=max_u, finite=finite, final_states=X)
