"""The control-barrier safety filter: exact projection, and no entry into hard obstacles."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from densnav_data.errors import DensnavError
from estimation.operators import single_integrator
from synthesis.baselines import make_baseline
from synthesis.problem import NavigationProblem
from synthesis.rollout import integrate_rk4
from synthesis.safety import BarrierFilter, project_box_halfspaces

SUITE = Path(__file__).resolve().parents[1] / "synthesis" / "problems" / "suite"


def test_projection_matches_a_convex_solver() -> None:
    """Projection onto a box and two half-spaces against the same QP solved by cvxpy: Dykstra
    converges to the unique projection, and every iterate stays in the box."""
    import cvxpy as cp

    rng = np.random.default_rng(0)
    u_max = np.array([1.0, 0.7])
    U = rng.uniform(-2.0, 2.0, (20, 2))
    N = rng.normal(size=(20, 2, 2))
    b = rng.uniform(-0.8, 0.1, (20, 2))
    P = project_box_halfspaces(U, u_max, N, b, iterations=2000)
    for i in range(20):
        x = cp.Variable(2)
        cp.Problem(cp.Minimize(cp.sum_squares(x - U[i])),
                   [cp.abs(x) <= u_max, N[i] @ x >= b[i]]).solve(solver="CLARABEL")
        assert np.all(np.abs(P[i]) <= u_max + 1e-12)
        np.testing.assert_allclose(P[i], x.value, atol=1e-5)


def test_filter_keeps_the_proportional_controller_out_of_the_disk() -> None:
    """sat(5 (c - x)) drives straight through disk-hard's obstacle; filtered, no state of any
    of 200 rollouts comes within the margin's erosion of the disk, and far from the obstacle
    the nominal input is returned unchanged."""
    p = NavigationProblem.from_toml(SUITE / "disk-hard.toml")
    X0 = p.initial.sample(np.random.default_rng(1), 200)
    nominal = make_baseline("proportional", p)
    fields = single_integrator(2).fields
    c, r = np.array([0.5, 0.0]), 0.15
    X_raw = integrate_rk4(fields, nominal, X0, 0.05, 200)
    hit_raw = (np.linalg.norm(X_raw - c, axis=2) < r).any(axis=1).mean()
    assert hit_raw > 0.5  # the obstacle really is in the way
    filt = BarrierFilter(nominal, p, alpha=5.0, margin=0.01)
    X = integrate_rk4(fields, filt, X0, 0.05, 200)
    dist = np.linalg.norm(X - c, axis=2) - r
    assert dist.min() > 0.0
    # the filtered robot still reaches the target (slides round the disk)
    assert np.median(np.linalg.norm(X[:, -1] - [0.5, -0.5], axis=1)) < 0.05
    far = np.array([[-0.8, -0.8], [0.9, 0.9]])
    np.testing.assert_array_equal(filt(far, 0.0), nominal(far, 0.0))


def test_filter_refuses_the_force_robot() -> None:
    p = NavigationProblem.from_toml(SUITE / "force-example2.toml")
    with pytest.raises(DensnavError, match="velocity robot"):
        BarrierFilter(make_baseline("proportional", p), p)
