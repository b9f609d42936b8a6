"""Mechanism (b): the paper's Example 2 route, u parameterised directly.

The feedback is ``u(x) = Theta phi(x)`` in a small polynomial dictionary phi (the paper: degree
4), saturated at u_max, with the local stabiliser of an absorbing neighbourhood N of the
equilibrium (as in mechanism (a)). Given u, the densities are LINEAR: on Omega = X minus N
(weak form, with the flux into N),

    (A_u - lambda) rho  = -delta_0      discounted occupancy   -> objective
     A_u      rho' = -delta_0           the paper's certificate (Lemma 1), undiscounted

and ``A_u = A_0 + sum_{j,p} Theta_jp T_jp`` is linear in Theta. The certificate is made
quantitative by the budget ``int_Omega rho' <= budget * mass`` (the expected time to reach N,
exact here because rho' uses the SAME u, unlike the relaxation where rho' has its own
controller). Given rho and rho', u enters linearly; instead of alternating the two blocks
(which stalls: with rho fixed the objective is fixed), each step solves ONE convex LP in the
step dTheta of the linearisation of (rho, rho') about the current u (the adjoint gives the
gradients), with the exact linear constraints on u (|u_j| <= u_max on a grid, no outflow on
the faces, inflow into N, and Rantzer's condition div F - alpha (x - x_e).F / |x - x_e|^2 >= eps
on u itself, which forbids attractors outside N) and a trust region; the step is accepted when
the exactly re-solved objective improves, the budget holds and rho, rho' stay (numerically)
nonnegative (sequential linear programming).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import scipy.linalg
import scipy.optimize

from densnav_data.errors import DensnavError
from densnav_data.provenance import provenance
from estimation.dictionaries import Dictionary, dictionary_from_dict, make_dictionary
from estimation.operators import GeneratorOperators
from estimation.quadrature import Quadrature, box_quadrature
from synthesis.absorbing import (
    AbsorbingSet,
    StabilizationResult,
    check_velocity_model,
    continuation_value,
    model_divergence,
    model_fields,
    save_stabilized,
)
from synthesis.actuation import saturate
from synthesis.problem import NavigationProblem
from synthesis.program import boundary_points

ALTERNATING_KEYS = ("kind", "u_dictionary", "radius", "gain", "budget", "iterations", "trust",
                    "circle_points", "disk_nodes", "quadrature_nodes", "grid", "initial_gain",
                    "diffusion", "positivity_tol", "multiplier", "alpha")

__all__ = ["PolynomialFeedback", "synthesize_alternating", "ALTERNATING_KEYS"]


class PolynomialFeedback:
    """``u = sat(Theta phi(x))`` outside N, the local stabiliser inside N (a densnav policy)."""

    def __init__(self, u_dictionary: Dictionary, theta: np.ndarray, u_max: np.ndarray,
                 nset: AbsorbingSet, objective_predicted: float = float("nan"),
                 problem: dict[str, Any] | None = None,
                 provenance: dict[str, Any] | None = None) -> None:
        self.u_dictionary = u_dictionary
        self.theta = np.asarray(theta, float)  # (m, P)
        self.u_max = np.asarray(u_max, float)
        self.nset = nset
        self.objective_predicted = float(objective_predicted)
        self.problem = problem or {}
        self.provenance = dict(provenance or {})

    def raw(self, X: np.ndarray) -> np.ndarray:
        return self.u_dictionary.eval(np.atleast_2d(X)) @ self.theta.T

    def __call__(self, X: np.ndarray, t: float | None = None) -> np.ndarray:
        X = np.atleast_2d(np.asarray(X, float))
        U = saturate(self.raw(X), self.u_max)
        inside = self.nset.contains(X)
        if np.any(inside):
            U[inside] = self.nset.local(X[inside])
        return U

    def to_dict(self) -> dict[str, Any]:
        return {"kind": "polynomial_feedback", "u_dictionary": self.u_dictionary.to_dict(),
                "theta": self.theta.tolist(), "u_max": self.u_max.tolist(),
                "absorbing": self.nset.to_dict(), "objective_predicted": self.objective_predicted,
                "problem": self.problem}

    def save(self, path: str | Path, overwrite: bool = True) -> Path:
        """Write the policy artifact (kind ``"stabilized_controller"``)."""
        return save_stabilized(self, path, overwrite)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PolynomialFeedback:
        ns = d["absorbing"]
        nset = AbsorbingSet(np.asarray(ns["center"]), ns["radius"], ns["gain"],
                            np.asarray(ns["u_max"]))
        return cls(dictionary_from_dict(d["u_dictionary"]), np.asarray(d["theta"]),
                   np.asarray(d["u_max"]), nset, d.get("objective_predicted", float("nan")),
                   d.get("problem"))


class _Model:
    """Weak-form pieces of the u-parameterised program (all linear in Theta)."""

    def __init__(self, problem: NavigationProblem, operators: GeneratorOperators,
                 dictionary: Dictionary, u_dict: Dictionary, nset: AbsorbingSet, rate: float,
                 w0: float, quadrature_nodes: int, disk_nodes: int, circle_points: int,
                 diffusion: float, grid_points: np.ndarray) -> None:
        box = problem.box
        qb = box_quadrature(box, quadrature_nodes)
        qN = nset.quadrature(disk_nodes)
        q = Quadrature(np.concatenate([qb.points, qN.points]),
                       np.concatenate([qb.weights, -qN.weights]))
        Psi, G = dictionary.eval(q.points), dictionary.grad(q.points)
        F = model_fields(operators, q.points)
        phi = u_dict.eval(q.points)
        m, P, D = F.shape[1] - 1, phi.shape[1], Psi.shape[1]
        S, a, nu = nset.circle(circle_points)
        PS, FS, phiS = dictionary.eval(S), model_fields(operators, S), u_dict.eval(S)
        fnu = np.einsum("ljn,ln->lj", FS, nu)  # (L, m+1)
        Lpsi = np.einsum("qdn,qjn->jqd", G, F)  # (m+1, Q, D)
        wq = q.weights
        K = np.einsum("qdn,q,qkn->dk", G, wq, G, optimize=True)  # int grad psi_i . grad psi_k
        self.A0 = ((Lpsi[0] * wq[:, None]).T @ Psi - PS.T @ ((a * fnu[:, 0])[:, None] * PS)
                   - diffusion * K)
        self.PG = dictionary.eval(grid_points)
        T = np.empty((m, P, D, D))
        for j in range(m):
            for p in range(P):
                T[j, p] = ((Lpsi[j + 1] * (wq * phi[:, p])[:, None]).T @ Psi
                           - PS.T @ ((a * fnu[:, j + 1] * phiS[:, p])[:, None] * PS))
        self.T = T
        self.M = (Psi * wq[:, None]).T @ Psi
        self.d = Psi.T @ (wq * problem.initial.pdf(q.points))
        b = np.sum([t.basis(q.points) for t in problem.terms], axis=0)
        self.beta = w0 * (Psi.T @ (wq * b))
        self.ones = Psi.T @ wq
        self.V = continuation_value(problem, operators, nset, S, rate, w0)
        self.PS, self.a, self.fnu, self.phiS = PS, a, fnu, phiS
        self.rate = rate
        self.m, self.P, self.D = m, P, D
        VN = continuation_value(problem, operators, nset, qN.points, rate, w0)
        self.const = float(qN.integrate(problem.initial.pdf(qN.points) * VN))

    def A(self, theta: np.ndarray) -> np.ndarray:
        return self.A0 + np.tensordot(theta, self.T, axes=([0, 1], [0, 1]))

    def inflow(self, theta: np.ndarray) -> np.ndarray:
        """(f . nu)(s_l) under u = Theta phi, (L,)."""
        return self.fnu[:, 0] + np.einsum("lj,jp,lp->l", self.fnu[:, 1:], theta, self.phiS)

    def evaluate(self, theta: np.ndarray, grads: bool = True) -> dict[str, Any]:
        A = self.A(theta)
        lu = scipy.linalg.lu_factor(A - self.rate * self.M)
        lu0 = scipy.linalg.lu_factor(A)
        c = scipy.linalg.lu_solve(lu, -self.d)
        cp = scipy.linalg.lu_solve(lu0, -self.d)
        vin = self.inflow(theta)
        rhoS = self.PS @ c
        J = float(self.beta @ c + np.sum(self.a * self.V * rhoS * vin)) + self.const
        budget = float(self.ones @ cp)
        out = {"J": J, "budget": budget, "c": c, "cp": cp}
        if grads:
            g = self.beta + self.PS.T @ (self.a * self.V * vin)
            y = scipy.linalg.lu_solve(lu, g, trans=1)
            y0 = scipy.linalg.lu_solve(lu0, self.ones, trans=1)
            Tc = np.einsum("jpik,k->jpi", self.T, c)
            Tcp = np.einsum("jpik,k->jpi", self.T, cp)
            dJ = -np.einsum("i,jpi->jp", y, Tc) + np.einsum(
                "l,lj,lp->jp", self.a * self.V * rhoS, self.fnu[:, 1:], self.phiS)
            dB = -np.einsum("i,jpi->jp", y0, Tcp)
            # Jacobians of rho, rho' on the grid: d c / d Theta_jp = -(A - lambda M)^{-1} T_jp c
            Jc = -scipy.linalg.lu_solve(lu, Tc.reshape(-1, self.D).T)  # (D, mP)
            Jcp = -scipy.linalg.lu_solve(lu0, Tcp.reshape(-1, self.D).T)
            out.update(dJ=dJ, dB=dB, dRho=self.PG @ Jc, dRhop=self.PG @ Jcp)
        out["rho_grid"], out["rhop_grid"] = self.PG @ c, self.PG @ cp
        return out


def _linear_constraints(problem: NavigationProblem, operators: GeneratorOperators,
                        u_dict: Dictionary, mod: _Model, nset: AbsorbingSet, Gp: np.ndarray,
                        u_max: np.ndarray, grid: int, multiplier: float | None, alpha: float
                        ) -> tuple[np.ndarray, np.ndarray]:
    """The exact linear constraints on Theta: |u| <= u_max on the grid, no outflow on the
    faces, inflow into N, and Rantzer's condition on u itself (``multiplier``: eps, or None)."""
    m, P = mod.m, mod.P
    phiG = u_dict.eval(Gp)
    Xb, Nb = boundary_points(problem.box, 2 * grid)
    fb = np.einsum("bjn,bn->bj", model_fields(operators, Xb), Nb)
    phib = u_dict.eval(Xb)
    rows, rhs = [], []
    for j in range(m):
        for sgn in (1.0, -1.0):
            R = np.zeros((Gp.shape[0], m, P))
            R[:, j, :] = sgn * phiG
            rows.append(R.reshape(Gp.shape[0], -1))
            rhs.append(np.full(Gp.shape[0], u_max[j]))
    rows.append(np.einsum("bj,bp->bjp", fb[:, 1:], phib).reshape(Xb.shape[0], -1))
    rhs.append(-fb[:, 0])
    rows.append(-np.einsum("lj,lp->ljp", mod.fnu[:, 1:], mod.phiS).reshape(mod.fnu.shape[0], -1))
    rhs.append(mod.fnu[:, 0])
    if multiplier is not None:
        y = Gp - nset.center
        r2 = np.einsum("ij,ij->i", y, y)
        FG = model_fields(operators, Gp)
        divF = model_divergence(operators, Gp)
        gphi = u_dict.grad(Gp)  # (G, P, n)
        Rm = np.empty((Gp.shape[0], m, P))
        for j in range(m):
            radial = np.einsum("gn,gn->g", y, FG[:, j + 1, :]) / r2
            Rm[:, j, :] = -(np.einsum("gpn,gn->gp", gphi, FG[:, j + 1, :])
                            + u_dict.eval(Gp) * (divF[:, j + 1] - alpha * radial)[:, None])
        rad0 = np.einsum("gn,gn->g", y, FG[:, 0, :]) / r2
        rows.append(Rm.reshape(Gp.shape[0], -1))
        rhs.append(divF[:, 0] - alpha * rad0 - float(multiplier))
    return np.concatenate(rows), np.concatenate(rhs)


def _slp(mod: _Model, theta: np.ndarray, ev: dict[str, Any], A_lin: np.ndarray,
         b_lin: np.ndarray, budget: float, mass: float, iterations: int, trust: float,
         positivity_tol: float, progress: bool
         ) -> tuple[np.ndarray, dict[str, Any], list[float], float]:
    """Sequential linear programming in Theta with a trust region: each step solves one LP in
    the step of the linearisation about the current u, accepted when the exactly re-solved
    objective improves, the budget (per unit mass) holds and rho, rho' stay
    (numerically) nonnegative. Returns theta, its evaluation, the accepted objectives and the
    LP solve time."""
    history = [ev["J"]]
    delta = float(trust)
    t_solve = 0.0
    # Galerkin transport densities dip slightly below zero; do not let that grow beyond
    # max(positivity_tol, 1.5 x the initial dip) of the maximum
    tol_r = max(positivity_tol,
                -1.5 * float(np.min(ev["rho_grid"]) / np.max(np.abs(ev["rho_grid"]))))
    tol_p = max(positivity_tol,
                -1.5 * float(np.min(ev["rhop_grid"]) / np.max(np.abs(ev["rhop_grid"]))))

    def floor_of(e: dict[str, Any]) -> tuple[float, float]:
        return (-tol_r * float(np.max(np.abs(e["rho_grid"]))),
                -tol_p * float(np.max(np.abs(e["rhop_grid"]))))

    def positive(e: dict[str, Any]) -> bool:
        f1, f2 = floor_of(e)
        return bool(np.min(e["rho_grid"]) >= f1 and np.min(e["rhop_grid"]) >= f2)

    for it in range(iterations):
        f1, f2 = floor_of(ev)
        A_ub = np.vstack([A_lin, ev["dB"].ravel()[None, :], -ev["dRho"], -ev["dRhop"]])
        b_ub = np.concatenate([b_lin - A_lin @ theta.ravel(), [budget * mass - ev["budget"]],
                               np.maximum(ev["rho_grid"] - f1, 0.0),
                               np.maximum(ev["rhop_grid"] - f2, 0.0)])
        ts = time.perf_counter()
        res = scipy.optimize.linprog(-ev["dJ"].ravel(), A_ub=A_ub, b_ub=b_ub,
                                     bounds=[(-delta, delta)] * theta.size, method="highs")
        t_solve += time.perf_counter() - ts
        if res.status != 0 or res.x is None:
            delta *= 0.5
            if delta < 1e-4:
                break
            continue
        step = res.x.reshape(theta.shape)
        cand = theta + step
        ev_c = mod.evaluate(cand)
        ok = (ev_c["J"] > ev["J"] and 0 <= ev_c["budget"] <= budget * mass * (1 + 1e-9)
              and positive(ev_c))
        if progress:
            print(f"iter {it}: J {ev['J']:.3f} -> {ev_c['J']:.3f}, time "
                  f"{ev_c['budget'] / mass:.2f}, trust {delta:.3g}, {'accept' if ok else 'reject'}")
        if ok:
            gain_pred = float(ev["dJ"].ravel() @ step.ravel())
            ratio = (ev_c["J"] - ev["J"]) / max(gain_pred, 1e-300)
            theta, ev = cand, ev_c
            history.append(ev["J"])
            if ratio > 0.5:
                delta *= 1.5
            if abs(history[-1] - history[-2]) < 1e-6 * abs(history[-1]):
                break
        else:
            delta *= 0.4
            if delta < 1e-4:
                break
    return theta, ev, history, t_solve


def synthesize_alternating(
    problem: NavigationProblem,
    operators: GeneratorOperators,
    dictionary: Dictionary | str = "ortho:rbf:grid=10,width=0.25",
    *,
    u_dictionary: str = "legendre:4",
    radius: float = 0.3,
    gain: float = 2.0,
    budget: float = 60.0,
    iterations: int = 60,
    trust: float = 0.25,
    circle_points: int = 96,
    disk_nodes: int = 24,
    quadrature_nodes: int = 60,
    grid: int = 21,
    initial_gain: float = 0.5,
    diffusion: float = 1e-3,
    positivity_tol: float = 1e-3,
    multiplier: float | None = 0.0,
    alpha: float = 16.0,
    progress: bool = False,
) -> StabilizationResult:
    """Mechanism (b): u = Theta phi(x), densities linear given u, SLP in Theta.

    Parameters
    ----------
    problem, operators
        Navigation problem (K = 1, one exponential rate) and operators carrying ``fields``.
    dictionary
        Dictionary of rho and rho'.
    u_dictionary
        Dictionary of each input (the paper: degree-4 polynomials).
    radius, gain
        Absorbing ball around the equilibrium and its local stabiliser.
    budget
        Bound on the expected time to reach N, ``int_Omega rho' / mass``.
    iterations, trust
        SLP iterations and initial trust radius (max-norm on Theta).
    circle_points, disk_nodes, quadrature_nodes, grid
        Discretisation (boundary of N, disk rule, box rule per axis, constraint grid per axis).
    initial_gain
        Start from u = -initial_gain (x - x_e) (feasible for any budget above the time it needs).
    diffusion
        Artificial diffusion eps (weak form of eps Laplace rho) that makes the u-given Galerkin
        transport solve well posed (pure Galerkin advection is unstable: densities oscillate and
        the expected time can come out negative).
    positivity_tol
        rho, rho' >= -tol * max on the grid (linearised in each step, checked exactly).
    multiplier, alpha
        Rantzer's condition on u itself, ``div F - alpha (x - x_e).F / |x - x_e|^2 >= eps``
        on the grid outside N (F the closed-loop field; exactly linear in Theta; None: off).
        It forbids attractors outside N, which the Galerkin estimate of the expected time can
        miss (measured without it: budget 150 gave a stagnation point near c and 52 %
        convergence; budget 60 gave 96-100 % depending on the operator source). A larger
        alpha leaves more room for lingering at the objective's peak (measured with budget 60:
        alpha 4 / 8 / 16 gives J 99 / 105 / 112, all 100 % converged).
    progress
        Print one line per iteration.
    """
    t0 = time.perf_counter()
    if multiplier is False:  # TOML has no null: multiplier = false turns it off
        multiplier = None
    if problem.n_dims != 2:
        raise DensnavError(f"stabilization (alternating): needs a 2-D state, problem "
                           f"{problem.name!r} has {problem.n_dims}")
    if isinstance(dictionary, str):
        dictionary = make_dictionary(dictionary, problem.box)
    u_dict = make_dictionary(u_dictionary, problem.box)
    check_velocity_model(operators, problem)
    rates = {round(-float(t.weight.coefficients[0]), 12) for t in problem.terms
             if t.weight.order == 1}
    w0s = {float(t.weight.derivatives_at_zero()[0]) for t in problem.terms}
    if len(rates) != 1 or len(w0s) != 1 or any(t.weight.order != 1 for t in problem.terms):
        raise DensnavError("stabilization (alternating): needs K = 1 objective terms sharing one "
                           "exponential weight")
    rate, w0 = rates.pop(), w0s.pop()
    m = int(operators.n_inputs)
    u_max = problem.u_max_vector(m)
    nset = AbsorbingSet(np.asarray(problem.equilibrium, float), float(radius), float(gain), u_max)
    Gp = problem.box.grid(grid)
    Gp = Gp[~nset.contains(Gp)]
    mod = _Model(problem, operators, dictionary, u_dict, nset, rate, w0, quadrature_nodes,
                 disk_nodes, circle_points, diffusion, Gp)
    mass = problem.initial.mass
    A_lin, b_lin = _linear_constraints(problem, operators, u_dict, mod, nset, Gp, u_max, grid,
                                       multiplier, alpha)
    # start: u = -k (x - x_e), least squares in phi on the grid
    target = -initial_gain * (Gp - nset.center)
    theta = np.linalg.lstsq(u_dict.eval(Gp), target, rcond=None)[0].T  # (m, P)
    ev = mod.evaluate(theta)
    if np.any(A_lin @ theta.ravel() > b_lin + 1e-9):
        raise DensnavError("stabilization (alternating): the initial feedback u = -initial_gain "
                           "(x - x_e) violates the linear constraints (u_max, multiplier)")
    if ev["budget"] > budget * mass:
        raise DensnavError(f"stabilization (alternating): the initial feedback needs expected time "
                           f"{ev['budget'] / mass:.3g} > budget {budget:g}; raise the budget")
    initial_objective = ev["J"]
    theta, ev, history, t_solve = _slp(mod, theta, ev, A_lin, b_lin, budget, mass,
                                       int(iterations), float(trust), positivity_tol, progress)
    ctrl = PolynomialFeedback(u_dict, theta, u_max, nset, ev["J"], problem.to_dict())
    settings = {"kind": "alternating", "u_dictionary": u_dictionary, "radius": radius,
                "gain": gain, "budget": budget, "iterations": iterations, "trust": trust,
                "multiplier": multiplier, "alpha": alpha, "diffusion": diffusion,
                "dictionary": dictionary.spec, "quadrature_nodes": quadrature_nodes,
                "grid": grid, "initial_objective": initial_objective}
    notes = [f"SLP: {len(history) - 1} accepted steps, J {history[0]:.4g} -> {history[-1]:.4g}, "
             f"expected time to N {ev['budget'] / mass:.3g} (budget {budget:g})"]
    total = time.perf_counter() - t0
    return StabilizationResult("optimal" if len(history) > 1 else "no_progress", ev["J"], ctrl,
                               theta.size, A_lin.shape[0] + 1, total - t_solve, t_solve,
                               {"theta": theta, "rho": ev["c"], "certificate": ev["cp"]},
                               provenance(**settings), notes)
