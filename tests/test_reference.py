"""Reference bound: closed form for the single integrator against the direct transcription."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from densnav_data.errors import DensnavError
from estimation.operators import double_integrator, single_integrator
from synthesis.baselines import make_baseline
from synthesis.problem import NavigationProblem
from synthesis.reference import (
    closed_form_single_integrator,
    reference_objective,
    relaxation_bounds,
)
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


@pytest.mark.parametrize("name, horizon, dt", [("two-targets", 400.0, 0.025),
                                               ("force-example2", 1500.0, 0.05)])
def test_reference_is_not_below_the_proportional_feedback(name: str, horizon: float,
                                                          dt: float) -> None:
    """A feedback is one admissible open-loop input per state, so the reference must not fall
    below it. Regression: with 100 s input intervals the two-target reference (10.2 per state)
    could not follow the swapping weights and sat 35 % below sat(5 (c(t) - x)) (15.7); on the
    force robot the zero start left it at the initial state (15.5 vs 98.6). The tolerance is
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
