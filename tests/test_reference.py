"""Reference bound: closed form for the single integrator against the direct transcription."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import scipy.integrate
import scipy.sparse
import scipy.sparse.linalg

from densnav_data.errors import DensnavError
from estimation.operators import double_integrator, single_integrator
from synthesis.actuation import analytic_operators
from synthesis.baselines import make_baseline
from synthesis.problem import NavigationProblem
from synthesis.reference import (
    closed_form_single_integrator,
    reference_objective,
    relaxation_bounds,
)
from synthesis.reference.held import held_reference
from synthesis.reference.model import identify_linear
from synthesis.reference.transcription import interval_cap as _interval_cap
from synthesis.reference.transcription import time_grid as _time_grid
from synthesis.rollout import integrate_rk4, monte_carlo_objective
from synthesis.synthesizer import synthesize_paper


def _example2(unsafe: list | None = None, rate: float = 0.01) -> NavigationProblem:
    d = {
        "name": "example2-test",
        "equilibrium": [0.0, 0.0],
        "u_max": 1.0,
        "domain": {"lo": [-1.0, -1.0], "hi": [1.0, 1.0]},
        "initial": {"kind": "bump", "center": [0.5, 0.5], "radius": 8.0**0.5},
        "objective": [{"basis": {"kind": "gaussian", "center": [0.5, -0.5], "scale": 2.0},
                       "weight": {"kind": "exp", "rate": rate}}],
    }
    if unsafe:
        d["unsafe"] = unsafe
    return NavigationProblem.from_dict(d)


@pytest.fixture(scope="module")
def x0() -> np.ndarray:
    return np.random.default_rng(3).uniform(-1.0, 1.0, (12, 2))


def test_closed_form_matches_hand_computed_cases() -> None:
    """Starting at c: b = 1 throughout, J = 1/lambda; one coordinate off by d: exact integral."""
    p = _example2()
    c = np.array([[0.5, -0.5]])
    np.testing.assert_allclose(reference_objective(p, c), 1.0 / 0.01, rtol=1e-9)
    # x0 = c + (d, 0): x1(t) = c1 + d - t until t = d, so b = exp(-2 (d - t)^2) on [0, d]
    d = 0.6
    lam = 0.01
    t = np.linspace(0.0, d, 200001)
    head = np.trapezoid(np.exp(-lam * t) * np.exp(-2.0 * (d - t) ** 2), t)
    expect = head + np.exp(-lam * d) / lam
    got = reference_objective(p, c + np.array([[d, 0.0]]))
    np.testing.assert_allclose(got, expect, rtol=1e-8)


def test_transcription_matches_closed_form(x0: np.ndarray) -> None:
    """Direct transcription (no closed-form knowledge) reaches the closed-form optimum.

    The transcription is a feasible piecewise-constant input, so it is at most the optimum;
    its discretisation gap is second order in the early interval length (0.17 s), i.e.
    below 1e-4 of J (measured 1e-5).
    """
    p = _example2()
    cf = reference_objective(p, x0, return_info=True)
    assert set(cf.method) == {"closed_form"}
    tr = reference_objective(p, x0, method="transcription", return_info=True)
    assert tr.feasible.all()
    rel = tr.values / cf.values - 1.0
    assert np.all(rel <= 1e-6), rel.max()
    assert np.all(rel > -1e-4), rel.min()


def test_finite_horizon_and_vector_bound(x0: np.ndarray) -> None:
    p = _example2()
    short = reference_objective(p, x0, horizon=20.0)
    full = reference_objective(p, x0)
    # the horizon removes the tail e^{-0.2} / lambda * b(c) at most
    assert np.all(short < full)
    assert np.all(full - short <= np.exp(-0.2) / 0.01 + 1e-9)
    tr = reference_objective(p, x0[:4], horizon=20.0, method="transcription")
    np.testing.assert_allclose(tr, short[:4], rtol=1e-4)
    v = closed_form_single_integrator(p.terms[0].basis, p.terms[0].weight.value,
                                      np.array([0.5, -0.5]), np.array([1.0, 1.0]), x0)
    np.testing.assert_allclose(v, full, rtol=1e-12)


def test_hard_obstacle_forces_a_detour() -> None:
    """A disk on the straight path: the reference goes round it, loses a little, stays out."""
    p = _example2([{"kind": "disk", "center": [0.5, 0.0], "radius": 0.2, "gamma": 0.0}])
    free = _example2()
    X0 = np.array([[0.5, 0.5], [0.45, 0.7], [-0.5, 0.5]])
    r = reference_objective(p, X0, return_info=True)
    f = reference_objective(free, X0)
    assert r.feasible.all()
    assert list(r.method) == ["transcription", "transcription", "closed_form"]
    assert np.all(r.values[:2] < f[:2]) and r.values[2] == f[2]
    # the detour is at most ~ a semicircle round the disk (pi * 0.21 extra path at speed 1),
    # costing less than that time times the integrand (<= 1)
    assert np.all(f[:2] - r.values[:2] < np.pi * 0.21 + 0.1)


def test_probabilistic_obstacle_is_not_a_per_trajectory_constraint() -> None:
    p = _example2([{"kind": "disk", "center": [0.5, 0.0], "radius": 0.2, "gamma": 0.5}])
    X0 = np.array([[0.5, 0.5]])
    np.testing.assert_allclose(reference_objective(p, X0), reference_objective(_example2(), X0))


def test_bad_input() -> None:
    p = _example2()
    with pytest.raises(DensnavError, match="X0"):
        reference_objective(p, np.zeros((3, 3)))
    with pytest.raises(DensnavError, match="method"):
        reference_objective(p, np.zeros((1, 2)), method="magic")


def test_relaxation_bounds_bracket_the_single_feedback_optimum() -> None:
    """Two terms with different rates: each has its own density and rho_bar in the program
    (the paper's relaxation), so its optimum bounds the recovered feedback's objective above."""

    d = _example2().to_dict()
    d["objective"] = [
        {"basis": {"kind": "gaussian", "center": [0.5, -0.5], "scale": 2.0},
         "weight": {"kind": "exp", "rate": 0.05}},
        {"basis": {"kind": "gaussian", "center": [-0.5, -0.5], "scale": 2.0},
         "weight": {"kind": "exp", "rate": 0.5}},
    ]
    p = NavigationProblem.from_dict(d)
    res = synthesize_paper(p, single_integrator(), "legendre:6")
    X0 = p.initial.sample(np.random.default_rng(0), 200)
    mc = monte_carlo_objective(p, res.controller, X0, dt=0.1, horizon=150.0)
    b = relaxation_bounds(res, mc.mean, mc.stderr)
    assert b.relaxed
    assert b.upper >= b.lower - 3 * b.lower_stderr - mc.tail_bound
    assert b.gap == pytest.approx((b.upper - b.lower) / b.upper)
    # and the open-loop reference bounds both
    ref = reference_objective(p, X0[:20]) * p.initial.mass  # transcription (two centres)
    sub = mc.per_rollout[:20]
    assert ref.mean() >= sub.mean() - 3 * sub.std(ddof=1) / np.sqrt(20)


def _rk4_objective(problem: NavigationProblem, fields, policy, X0: np.ndarray, T: float,
                   dt: float = 0.01) -> np.ndarray:
    """Per-state objective of a feedback by RK4 (trapezoid in time), independent of the
    transcription."""

    n_steps = int(round(T / dt))
    X = integrate_rk4(fields, policy, X0, dt, n_steps)
    t = np.arange(n_steps + 1) * dt
    m = np.zeros(X.shape[:2])
    for term in problem.terms:
        m += term.weight.value(t)[None, :] * term.basis(X.reshape(-1, X.shape[2])).reshape(
            X.shape[:2])
    return 0.5 * dt * (m[:, :-1] + m[:, 1:]).sum(axis=1)


SUITE = Path(__file__).resolve().parents[1] / "synthesis" / "problems" / "suite"


@pytest.mark.parametrize("name, horizon, dt", [("two-targets", 400.0, 0.025)])
def test_reference_is_not_below_the_proportional_feedback(name: str, horizon: float,
                                                          dt: float) -> None:
    """A feedback is one admissible open-loop input per state, so the reference must not fall
    below it. Regression: with 100 s input intervals the two-target reference (10.2 per state)
    could not follow the swapping weights and sat 35 % below sat(5 (c(t) - x)) (15.7) (the
    force robot: :func:`test_held_reference_is_not_below_its_starts`). The tolerance is
    the tail beyond the RK4 horizon (< 1e-6 relative), RK4's error and the zero-order hold of
    0.05 s the reference runs feedbacks with (measured: the reference is above, by 0.1-0.2 %)."""

    p = NavigationProblem.from_toml(SUITE / f"{name}.toml")
    X0 = p.initial.sample(np.random.default_rng(0), 3)
    ops = double_integrator(2, damping=1.0) if p.box.n == 4 else single_integrator(2)
    J_p = _rk4_objective(p, ops.fields, make_baseline("proportional", p), X0, horizon, dt)
    J_ref = reference_objective(p, X0, fields_fn=ops.fields)
    assert np.all(J_ref >= J_p * (1 - 2e-3)), (J_ref, J_p)


def test_interval_cap_resolves_the_fastest_weight() -> None:
    p = NavigationProblem.from_toml(SUITE / "two-targets.toml")
    cap = _interval_cap(p.terms)
    assert cap == pytest.approx(2 * np.pi / (0.2 * 24), rel=1e-12)
    edges = _time_grid(500.0, 2.0, 30, 1.4, cap)
    assert np.diff(edges).max() <= cap * (1 + 1e-12) and edges[-1] == pytest.approx(500.0)
    assert _interval_cap(_example2().terms) == np.inf


# ----------------------------------------------------------------- other dynamics (held inputs)
def _damped_di_problem(objective: list, lo: list, hi: list) -> NavigationProblem:
    return NavigationProblem.from_dict({
        "name": "damped-di", "robot": "velocity", "equilibrium": [0.0] * len(lo), "u_max": 1.0,
        "domain": {"lo": lo, "hi": hi},
        "initial": {"kind": "uniform", "lo": [-0.1] * len(lo), "hi": [0.1] * len(lo)},
        "objective": objective})


@pytest.mark.parametrize("dt", [0.1, 0.05])
def test_held_reference_is_the_bang_bang_optimum_of_a_linear_objective(dt: float) -> None:
    """q'' = u - q', |u| <= 1, J = int_0^10 w(t) q(t) dt with w = 4 e^{-t} - e^{-t/2}: J is
    linear in the held inputs, J = J_free + sum_k g_k u_k, so the held optimum is
    u_k = sign(g_k) (here +1 then -1 from t = 0.8 s) and J* = J_free + sum_k |g_k|, with
    g_k = sum_j c_j dq_j/du_k from the closed-form step response
    dq_j/du_k = dt - e^{-(t_j - t_k)} (e^{dt} - 1) (j > k) and c_j the trapezoid weights
    times w(t_j). The reference must reach it up to rounding. Against the continuous-time
    optimum J_cont = J_free + int |g(s)| ds, the held one errs at second order in dt
    (trapezoid rule and the switch inside one period): the gap is at most dt^2 (measured
    0.011 dt^2)."""
    lin = {"kind": "polynomial", "powers": [[1, 0]], "coefficients": [1.0]}
    p = _damped_di_problem([{"basis": lin, "weight": {"kind": "exp", "rate": 0.5,
                                                      "amplitude": -1.0}},
                            {"basis": lin, "weight": {"kind": "exp", "rate": 1.0,
                                                      "amplitude": 4.0}}],
                           [-20.0, -1.5], [20.0, 1.5])
    T, q0 = 10.0, 0.3
    t = dt * np.arange(int(round(T / dt)) + 1)

    def w(s: np.ndarray) -> np.ndarray:
        return 4.0 * np.exp(-s) - np.exp(-0.5 * s)

    c = w(t) * dt
    c[[0, -1]] *= 0.5
    lag = t[None, :] - t[:-1, None]
    g = np.where(lag > 1e-12, dt - np.exp(-lag) * np.expm1(dt), 0.0) @ c
    assert g[0] > 0 > g[-1]  # the optimum switches
    J_held = q0 * c.sum() + np.abs(g).sum()
    r = reference_objective(p, np.array([[q0, 0.0]]), horizon=T, control_dt=dt,
                            fields_fn=double_integrator(1, damping=1.0).fields,
                            return_info=True)
    assert list(r.method) == ["held"] and r.feasible.all()
    np.testing.assert_allclose(r.values, J_held, rtol=1e-12)

    def g_cont(s: float) -> float:
        return scipy.integrate.quad(lambda x: w(x) * -np.expm1(-(x - s)), s, T)[0]

    J_cont = (q0 * scipy.integrate.quad(w, 0.0, T)[0]
              + scipy.integrate.quad(lambda s: abs(g_cont(s)), 0.0, T, points=[0.5, 1.0])[0])
    assert abs(J_cont - J_held) <= dt**2


def _held_value(problem: NavigationProblem, fields, policy, X0: np.ndarray, dt: float,
                T: float, substeps: int = 4, tail: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """The evaluator's J of a feedback held for dt: RK4 (``substeps`` per period), trapezoid
    at the control instants up to T, the frozen-state tail beyond (``tail``); independent of the
    reference's exact discretisation. Returns J (R,) and whether each rollout stayed out of
    the hard sets at the control instants."""
    n_steps = int(round(T / dt))
    h = dt / substeps
    X, t = X0.copy(), dt * np.arange(n_steps + 1)
    m = np.zeros((X0.shape[0], n_steps + 1))

    def f(x: np.ndarray, u: np.ndarray) -> np.ndarray:
        F = fields(x)
        return F[:, 0] + np.einsum("rj,rjn->rn", u, F[:, 1:])

    def integrand(x: np.ndarray, k: int) -> np.ndarray:
        return sum(tm.weight.value(t[k:k + 1])[0] * tm.basis(x) for tm in problem.terms)

    m[:, 0] = integrand(X, 0)
    clear = np.ones(X0.shape[0], dtype=bool)
    for k in range(n_steps):
        u = np.clip(policy(X, t[k]), -1.0, 1.0)
        for _ in range(substeps):
            k1 = f(X, u)
            k2 = f(X + 0.5 * h * k1, u)
            k3 = f(X + 0.5 * h * k2, u)
            k4 = f(X + h * k3, u)
            X = X + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        m[:, k + 1] = integrand(X, k + 1)
        for reg in problem.unsafe:
            clear &= ~reg.contains(X)
    rest = sum(float(tm.weight.tail_integral(T)) * tm.basis(X) for tm in problem.terms)
    return np.trapezoid(m, t, axis=1) + (rest if tail else 0.0), clear


def test_held_reference_at_rest_on_the_target_is_staying() -> None:
    """From rest at the peak c of force-example2 the optimum is to stay: b = 1 throughout, so
    J_ref is the trapezoid sum of e^{-0.01 t} at dt = 0.1 over 500 s plus e^{-5} / 0.01, which
    is 1 / 0.01 up to the trapezoid rule's relative error (0.01 dt)^2 / 12 = 8.3e-8."""
    p = NavigationProblem.from_toml(SUITE / "force-example2.toml")
    c = np.array([[0.5, -0.5, 0.0, 0.0]])
    r = reference_objective(p, c, fields_fn=double_integrator(2, damping=1.0).fields,
                            return_info=True)
    t = 0.1 * np.arange(5001)
    expect = np.trapezoid(np.exp(-0.01 * t), t) + np.exp(-5.0) / 0.01
    np.testing.assert_allclose(r.values, expect, rtol=1e-12)
    assert abs(r.values[0] - 100.0) <= 100.0 * (0.01 * 0.1) ** 2 / 12 * 1.01


@pytest.mark.parametrize("name", ["force-example2", "force-pillar"])
def test_held_reference_is_not_below_its_starts(name: str) -> None:
    """The reference is >= the evaluator's value of every feedback it was started from (the
    baselines, whose held trajectories it runs exactly), to RK4's error (< 1e-9 relative at
    0.01 s on this linear model); round the pillar every baseline that avoids it counts and
    the reference is an admissible trajectory (it was 37 per state before, stuck behind the
    pillar, where the detour costs ~0.1 % of the 98.6 of going straight). RK4 at 0.025 s errs
    by < 1e-9 relative on this linear model (global error ~ T h^4 / 120 per unit of J)."""
    p = NavigationProblem.from_toml(SUITE / f"{name}.toml")
    X0 = p.initial.sample(np.random.default_rng(0), 2)
    ops = double_integrator(2, damping=1.0)
    pols = [make_baseline(b, p) for b in ("proportional", "potential-field",
                                           "density-feedback")]
    r = reference_objective(p, X0, fields_fn=ops.fields, start_policies=pols,
                            return_info=True)
    assert r.feasible.all()
    assert np.all(r.values > 97.0)
    for policy in pols:
        J, clear = _held_value(p, ops.fields, policy, X0, 0.1, 500.0)
        assert np.all(r.values[clear] >= J[clear] * (1 - 1e-9)), (r.values, J, clear)


def test_held_reference_with_nonlinear_drift_is_its_best_start() -> None:
    """Nonlinear drift (the vortex current, x' = w(x) + u): no refinement, the value is the
    best held start, so >= the proportional law's evaluator value (the test's own RK4 at 8
    steps per period against the reference's 4: RK4 errs by < 1e-7 relative at 0.025 s on
    this smooth field). The same route on a linear model (force-example2) stays below the
    refined one, which only adds to its starts. Over [0, 100 s] (the flow problems' horizon;
    ``horizon=100``: no tail) to keep the RK4 loops short."""
    p = NavigationProblem.from_toml(SUITE / "flow-vortex.toml")
    X0 = p.initial.sample(np.random.default_rng(0), 2)
    ops = analytic_operators(p)
    pd = make_baseline("proportional", p)
    r = reference_objective(p, X0, horizon=100.0, fields_fn=ops.fields, start_policies=[pd],
                            return_info=True)
    assert list(r.method) == ["held", "held"] and r.feasible.all()
    J_pd, _ = _held_value(p, ops.fields, pd, X0, 0.1, 100.0, substeps=8, tail=False)
    assert np.all(r.values >= J_pd * (1 - 1e-7)), (r.values, J_pd)

    p = NavigationProblem.from_toml(SUITE / "force-example2.toml")
    X0 = p.initial.sample(np.random.default_rng(0), 2)
    fields = double_integrator(2, damping=1.0).fields
    pd = make_baseline("proportional", p)
    kw = {"dt": 0.1, "horizon": 100.0, "tail": False, "n_window": 400, "maxiter": 200,
          "margin": 0.01, "start_policies": [pd]}
    starts_only, _ = held_reference(p, X0, fields, None, **kw)
    refined, _ = held_reference(p, X0, fields, identify_linear(fields, p.box), **kw)
    J_pd, _ = _held_value(p, fields, pd, X0, 0.1, 100.0, tail=False)
    assert np.all(starts_only >= J_pd * (1 - 1e-9))
    assert np.all(refined >= starts_only * (1 - 1e-9))


def _policy_iteration_value(dt: float, lam: float, scale: float, nq: int, nv: int,
                            levels: int = 41) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Discounted DP of ``q'' = u - q'`` on (q, v) in [-1, 1] x [-1.5, 1.5], held inputs on
    ``levels`` values in [-1, 1], reward ``dt exp(-scale (q^2 + v^2))`` per period, discount
    e^{-lam dt}, bilinear interpolation on an nq x nv grid; policy iteration to a fixed point.
    Returns the grids and V (nq, nv) = max sum_k e^{-lam t_k} dt b(x_k)."""
    qg, vg = np.linspace(-1.0, 1.0, nq), np.linspace(-1.5, 1.5, nv)
    P = np.stack(np.meshgrid(qg, vg, indexing="ij"), axis=-1).reshape(-1, 2)
    E = np.array([[1.0, -np.expm1(-dt)], [0.0, np.exp(-dt)]])  # exact held step
    G = np.array([dt + np.expm1(-dt), -np.expm1(-dt)])
    b = np.exp(-scale * (P**2).sum(1))

    def interp(X: np.ndarray) -> scipy.sparse.csr_matrix:
        fq = (np.clip(X[:, 0], -1, 1) + 1) / 2 * (nq - 1)
        fv = (np.clip(X[:, 1], -1.5, 1.5) + 1.5) / 3 * (nv - 1)
        i, j = np.minimum(fq.astype(int), nq - 2), np.minimum(fv.astype(int), nv - 2)
        a, c = fq - i, fv - j
        cols = np.stack([i * nv + j, (i + 1) * nv + j, i * nv + j + 1, (i + 1) * nv + j + 1], 1)
        w = np.stack([(1 - a) * (1 - c), a * (1 - c), (1 - a) * c, a * c], 1)
        return scipy.sparse.csr_matrix((w.ravel(), (np.repeat(np.arange(len(X)), 4),
                                                    cols.ravel())), shape=(len(X), nq * nv))

    Ms = [interp(P @ E.T + u * G) for u in np.linspace(-1.0, 1.0, levels)]
    pol = np.full(len(P), levels // 2)
    eye = scipy.sparse.identity(len(P), format="csr")
    for _ in range(50):
        Pm = sum(scipy.sparse.diags((pol == k).astype(float)) @ M for k, M in enumerate(Ms))
        V = scipy.sparse.linalg.spsolve((eye - np.exp(-lam * dt) * Pm).tocsc(), dt * b)
        cand = np.stack([M @ V for M in Ms], axis=1)
        rows = np.arange(len(P))
        new = np.where(cand.max(1) > cand[rows, pol] + 1e-12, cand.argmax(1), pol)
        if np.array_equal(new, pol):
            break
        pol = new
    return qg, vg, V.reshape(nq, nv)


def test_held_reference_matches_dynamic_programming_on_the_1d_force_robot() -> None:
    """The 1-D force robot from rest at q0 = 1 and 0.5 to b = exp(-2 (q^2 + v^2)),
    w = e^{-0.01 t}: the open-loop optimum is the DP value (deterministic), here by policy
    iteration on a 201 x 151 grid. J = V(x0) - dt b(x0) / 2 (the trapezoid's half weight at
    t = 0); the held accounting's 500 s plus frozen tail differs from the infinite sum by
    e^{-5} (0.01 dt / 2) / 0.01 = 3e-4 (3e-6 relative). The DP's bilinear error, measured by
    halving the grid spacing (401 x 301): +1.2e-5 relative at q0 = 1 (the interpolation
    smooths the optimum away, so DP converges from below); measured, the reference is above
    this DP by 1.7e-5 and above the 401 x 301 one by 5e-6 (q0 = 1). Tolerance 1e-4 relative,
    both ways."""
    qg, vg, V = _policy_iteration_value(0.1, 0.01, 2.0, 201, 151)
    gauss = {"kind": "gaussian", "center": [0.0, 0.0], "scale": 2.0}
    p = _damped_di_problem([{"basis": gauss, "weight": {"kind": "exp", "rate": 0.01}}],
                           [-1.0, -1.5], [1.0, 1.5])
    q0 = np.array([1.0, 0.5])
    J_dp = np.interp(q0, qg, V[:, vg.size // 2]) - 0.05 * np.exp(-2.0 * q0**2)
    r = reference_objective(p, np.stack([q0, np.zeros(2)], axis=1),
                            fields_fn=double_integrator(1, damping=1.0).fields)
    np.testing.assert_allclose(r, J_dp, rtol=1e-4)
