"""Baselines on cases with known answers (synthesis/baselines.py)."""

from __future__ import annotations

import numpy as np
import pytest

from densnav.benchmark import SUITE_DIR
from densnav_data.errors import DensnavError
from densnav_data.geometry import Ball, Box
from estimation.operators import double_integrator, single_integrator
from synthesis.baselines import (
    DensityFeedbackPolicy,
    PotentialFieldPolicy,
    ProportionalPolicy,
    make_baseline,
    obstacles_from_problem,
    smooth_step,
    targets_from_problem,
)
from synthesis.problem import NavigationProblem
from synthesis.rollout import integrate_rk4, monte_carlo_objective


def _suite(name: str) -> NavigationProblem:
    return NavigationProblem.from_toml(SUITE_DIR / f"{name}.toml")


def _saturated_p_error(e0: np.ndarray, t: np.ndarray, k: float, u_max: float) -> np.ndarray:
    """Closed form of e' = -sat(k e) per coordinate: |e| falls at speed u_max until
    |e| = u_max / k (time t1 = (|e0| - u_max/k) / u_max), then decays as exp(-k (t - t1))."""
    a = np.abs(e0)[:, None, :]
    s = np.sign(e0)[:, None, :]
    tt = t[None, :, None]
    knee = u_max / k
    t1 = np.maximum(a - knee, 0.0) / u_max
    linear = a - u_max * tt
    expo = np.where(a > knee, knee, a) * np.exp(-k * np.maximum(tt - t1, 0.0))
    return s * np.where(tt < t1, linear, expo)


def test_proportional_matches_closed_form_objective():
    """Obstacle-free single integrator (Example 2, narrow delta_0): the objective of the RK4
    closed loop equals a quadrature of the analytic saturated-then-exponential trajectory."""
    p = _suite("example2-narrow")
    k, u_max = 5.0, float(p.u_max[0])
    pol = make_baseline("proportional", p, gain=k)
    assert isinstance(pol, ProportionalPolicy)
    c = targets_from_problem(p)[0]
    np.testing.assert_allclose(c, [0.5, -0.5])
    X0 = p.initial.sample(np.random.default_rng(3), 40)
    dt, T = 0.01, 30.0
    mc = monte_carlo_objective(p, pol, X0, dt=dt, horizon=T)
    # quadrature of the analytic trajectory on [0, T] (Simpson, 1e-3 s), exact tail beyond T
    # (by T = 30 s the state is at c to within e^{-140}, so b = 1 and int_T^inf w = e^{-lam T}/lam)
    tq = np.linspace(0.0, T, 30001)
    X = c - _saturated_p_error(c - X0, tq, k, u_max)
    m = np.exp(-2.0 * np.sum((X - c) ** 2, axis=2)) * np.exp(-0.01 * tq)[None, :]
    w = np.ones(tq.size)
    w[1:-1:2], w[2:-1:2] = 4.0, 2.0
    exact = (m @ w) * (tq[1] - tq[0]) / 3.0 + np.exp(-0.01 * T) / 0.01
    exact *= p.initial.mass
    # RK4 on the piecewise-smooth field: O(dt^2) position error near the saturation knee only,
    # so |dJ| <~ mass * dt^2 * k * (a few s of transient) ~ 1e-5 relative; Simpson in t is
    # O(dt^4). A relative tolerance of 1e-4 leaves an order of magnitude.
    np.testing.assert_allclose(mc.per_rollout, exact, rtol=1e-4)
    # the closed form itself is right: t1 and the knee are where |e| = u_max / k
    e = _saturated_p_error(np.array([[0.9, -0.1]]), np.array([0.0, 0.7, 0.7 + 0.2]), k, u_max)
    np.testing.assert_allclose(e[0, :, 0], [0.9, 0.2, 0.2 * np.exp(-1.0)])
    np.testing.assert_allclose(e[0, :, 1], -0.1 * np.exp(-k * np.array([0.0, 0.7, 0.9])))


def test_saturation_and_no_nan_everywhere():
    """|u_j| <= u_max componentwise, finite, at the goal, inside obstacles and on the walls."""
    p = _suite("u-trap")
    X = np.vstack([p.box.grid(41), targets_from_problem(p), [[0.05, 0.0]], [[0.0, -0.5]]])
    for name in ("proportional", "potential-field", "density-feedback"):
        U = make_baseline(name, p)(X, 0.0)
        assert U.shape == X.shape
        assert np.isfinite(U).all()
        assert np.all(np.abs(U) <= p.u_max + 1e-15)


def test_smooth_step_and_density_gradient_are_analytic():
    tau = np.linspace(-0.2, 1.2, 1401)
    phi, dphi = smooth_step(tau)
    assert phi[0] == 0 and phi[-1] == 1 and np.all(np.diff(phi) >= 0)
    h = 1e-6
    inner = (tau > 0.01) & (tau < 0.99)
    fd = (smooth_step(tau + h)[0] - smooth_step(tau - h)[0]) / (2 * h)
    np.testing.assert_allclose(dphi[inner], fd[inner], rtol=1e-5, atol=1e-8)
    obstacles = [Ball((0.5, 0.0), 0.2), Box((-0.6, -0.6), (-0.3, -0.2))]
    pol = DensityFeedbackPolicy([(0.5, -0.5)], 1.0, obstacles, alpha=1.5, margin=0.3)
    goal = pol.targets[0]
    rng = np.random.default_rng(0)
    Q = rng.uniform(-1, 1, (400, 2))
    rho = pol.density(Q, goal)
    Q = Q[(rho > 1e-6) & np.isfinite(rho)]
    G, alive = pol.grad_log_density(Q, goal)
    assert alive.all()
    fd = np.stack([(np.log(pol.density(Q + h * e, goal)) - np.log(pol.density(Q - h * e, goal)))
                   / (2 * h) for e in np.eye(2)], axis=1)
    np.testing.assert_allclose(G, fd, rtol=1e-4, atol=1e-4)


@pytest.mark.slow
def test_potential_field_is_trapped_in_the_u():
    """The suite really contains a trap: from delta_0 the potential field stops at a local
    minimum inside the U's cavity (not at the goal, not in the unsafe set), and so does the
    gradient-based density feedback; the unconstrained P-control reaches the goal (so it is
    reachable) but only by crossing the U."""
    p = _suite("u-trap")
    X0 = p.initial.sample(np.random.default_rng(0), 60)
    goal = targets_from_problem(p)[0]
    fields = single_integrator(2).fields
    cavity = dict(lo=np.array([-0.45, -0.35]), hi=np.array([0.0, 0.35]))
    for name in ("potential-field", "density-feedback"):
        pol = make_baseline(name, p)
        X = integrate_rk4(fields, pol, X0, 0.05, 800)  # 40 s, 10x the straight-line time
        end = X[:, -1]
        assert np.all(np.linalg.norm(end - goal, axis=1) > 0.5), name
        assert np.all((end > cavity["lo"]) & (end < cavity["hi"])), name
        # a stable local minimum: the state no longer moves, and the commanded velocity points
        # back at it from both sides along the approach direction (towards and away from goal)
        assert np.max(np.abs(X[:, -1] - X[:, -101])) < 1e-6, name
        shift = np.array([0.05, 0.0])
        assert np.all(pol(end - shift, 40.0)[:, 0] > 0), name
        assert np.all(pol(end + shift, 40.0)[:, 0] < 0), name
        inside = np.zeros(X.shape[:2], dtype=bool)
        for r in p.unsafe:
            inside |= r.contains(X.reshape(-1, 2)).reshape(X.shape[:2])
        assert not inside.any(), name
    X = integrate_rk4(fields, make_baseline("proportional", p), X0, 0.05, 200)
    assert np.all(np.linalg.norm(X[:, -1] - goal, axis=1) < 1e-3)
    crossed = np.zeros(X.shape[0], dtype=bool)
    for r in p.unsafe:
        crossed |= r.contains(X.reshape(-1, 2)).reshape(X.shape[:2]).any(axis=1)
    assert crossed.all()


def test_density_feedback_avoids_the_hard_disk_and_converges():
    p = _suite("disk-hard")
    obs = obstacles_from_problem(p)
    assert len(obs) == 1 and isinstance(obs[0], Ball)
    X0 = p.initial.sample(np.random.default_rng(1), 300)
    goal = targets_from_problem(p)[0]
    fields = single_integrator(2).fields
    X = integrate_rk4(fields, make_baseline("density-feedback", p), X0, 0.02, 1000)
    dist = np.linalg.norm(X - np.asarray(obs[0].center), axis=2)
    assert dist.min() > obs[0].radius  # 0 of 300 rollouts enter the hard disk
    assert np.mean(np.linalg.norm(X[:, -1] - goal, axis=1) < 1e-3) >= 0.99
    # the same geometry is crossed by the proportional law (the obstacle is really in the way)
    Xp = integrate_rk4(fields, make_baseline("proportional", p), X0, 0.02, 200)
    entered = (np.linalg.norm(Xp - np.asarray(obs[0].center), axis=2) <= obs[0].radius).any(1)
    assert entered.mean() > 0.9


def test_potential_field_avoids_the_hard_disk():
    p = _suite("disk-hard")
    X0 = p.initial.sample(np.random.default_rng(2), 200)
    X = integrate_rk4(single_integrator(2).fields, make_baseline("potential-field", p), X0,
                      0.02, 1000)
    assert not p.unsafe[0].contains(X.reshape(-1, 2)).any()


def test_highest_weight_target_switches_with_time():
    """two-targets: w1 = e^{-lam t} cos^2(w t/2), w2 = e^{-lam t} sin^2(w t/2)."""
    p = _suite("two-targets")
    T = targets_from_problem(p)
    assert T.shape == (2, 2)
    pol = make_baseline("proportional", p)
    x = np.array([[0.0, 0.0]])
    omega = 0.2
    np.testing.assert_allclose(pol(x, 0.0), np.sign(T[0] - x))  # saturated towards target 1
    np.testing.assert_allclose(pol(x, np.pi / omega), np.sign(T[1] - x))  # w1 = 0: target 2
    # the swap happens where the weights cross, t = pi / (2 omega)
    t_cross = np.pi / (2 * omega)
    np.testing.assert_array_equal(pol.target(t_cross - 0.01), T[0])
    np.testing.assert_array_equal(pol.target(t_cross + 0.01), T[1])


def test_force_robot_pd_reaches_the_target_at_rest():
    p = _suite("force-example2")
    pol = make_baseline("proportional", p)
    assert pol.force_actuated
    X0 = p.initial.sample(np.random.default_rng(0), 50)
    X = integrate_rk4(double_integrator(2, damping=1.0).fields, pol, X0, 0.02, 1500)
    np.testing.assert_allclose(X[:, -1, :2], np.tile([0.5, -0.5], (50, 1)), atol=1e-3)
    np.testing.assert_allclose(X[:, -1, 2:], 0.0, atol=1e-3)
    U = pol(X.reshape(-1, 4), 0.0)
    assert np.max(np.abs(U)) <= 1.0


def test_bad_settings_raise_one_line_errors():
    with pytest.raises(DensnavError, match="gain"):
        ProportionalPolicy([(0.0, 0.0)], 1.0, gain=-1.0)
    with pytest.raises(DensnavError, match="u_max"):
        PotentialFieldPolicy([(0.0, 0.0)], 0.0)
    with pytest.raises(DensnavError, match="robot kind 'walking'"):
        ProportionalPolicy([(0.0, 0.0)], 1.0, robot_kind="walking")
    with pytest.raises(DensnavError, match="unknown baseline"):
        make_baseline("nope", _suite("example2-wide"))
    with pytest.raises(DensnavError, match=r"\(N, 2\)"):
        ProportionalPolicy([(0.0, 0.0)], 1.0)(np.zeros((4, 3)), 0.0)
