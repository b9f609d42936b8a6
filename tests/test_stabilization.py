"""Quantitative stabilisation on Example 2 (wide delta_0), data-driven operators:
>= 99 % of the rollouts within 0.05 of the equilibrium at T = 500 with each mechanism, the
paper's Fig. 1 behaviour from (0.5, 0.5), and the objective cost reported."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from densnav_data.dataset import TrajectoryDataset
from densnav_data.errors import DensnavError
from estimation.edmd import GeneratorEDMD
from estimation.model import OperatorModel
from synthesis.absorbing import StabilizedController
from synthesis.policies import load_policy, save_policy
from synthesis.problem import NavigationProblem
from synthesis.rollout import integrate_rk4, monte_carlo_objective
from synthesis.stabilization import stabilize

ROOT = Path(__file__).resolve().parents[1]
C = np.array([0.5, -0.5])
# the straight line from (0.5, 0.5) to the origin passes c at distance |0.5 + 0.5| / sqrt(2)
STRAIGHT = 1.0 / np.sqrt(2.0)


def _problem(stab: dict) -> NavigationProblem:
    d = NavigationProblem.from_toml(ROOT / "synthesis/problems/suite/example2-wide.toml").to_dict()
    d["stabilization"] = stab
    return NavigationProblem.from_dict(d)


@pytest.fixture(scope="module")
def operators():
    ds = TrajectoryDataset.open(ROOT / "datasets" / "velocity-robot.zarr")
    return OperatorModel.from_estimator(GeneratorEDMD("legendre:4").fit_dataset(ds)).operators()


@pytest.fixture(scope="module")
def x0() -> np.ndarray:
    p = _problem({"kind": "none"})
    return p.initial.sample(np.random.default_rng(0), 500)


def _check(problem, result, operators, x0):
    mc = monte_carlo_objective(problem, result.controller, x0, dt=0.25, horizon=500.0,
                               fields_fn=operators.fields)
    assert mc.finite and mc.max_abs_u <= 1.0 + 1e-12
    conv = float(np.mean(np.linalg.norm(mc.final_states - problem.equilibrium, axis=1) < 0.05))
    assert conv >= 0.99, conv
    # Fig. 1: from (0.5, 0.5) first towards c (closer than the straight path to the origin
    # would pass it), then to the origin
    tr = integrate_rk4(operators.fields, result.controller, np.array([[0.5, 0.5]]), 0.1,
                       5000)[0]
    dist = np.linalg.norm(tr - C, axis=1)
    k = int(np.argmin(dist))
    assert dist[k] < 0.85 * STRAIGHT, dist[k]
    assert np.linalg.norm(tr[-1]) < 0.05
    assert np.linalg.norm(tr[k]) > 0.3  # the closest approach to c happens before N is reached
    return mc, conv


@pytest.mark.slow
def test_absorbing_with_multiplier(operators, x0, tmp_path) -> None:
    p = _problem({"kind": "absorbing", "radius": 0.3, "gain": 2.0, "multiplier": 0.01})
    res = stabilize(p, operators, "ortho:rbf:grid=10,width=0.25", grid=20)
    assert isinstance(res.controller, StabilizedController)
    mc, _ = _check(p, res, operators, x0)
    # reported cost: the objective is below the parking value (trivial bound) and the program
    # predicts it within 3 %
    assert mc.mean < p.initial.mass / 0.01
    assert abs(res.objective_predicted - mc.mean) <= 0.03 * mc.mean
    back = StabilizedController.from_dict(res.controller.to_dict())
    np.testing.assert_allclose(back(x0[:20]), res.controller(x0[:20]))
    path = save_policy(res.controller, str(tmp_path / "stab.npz"))
    np.testing.assert_allclose(load_policy(path)(x0[:20]), res.controller(x0[:20]))


@pytest.mark.slow
def test_alternating_polynomial_feedback(operators, x0, tmp_path) -> None:
    p = _problem({"kind": "alternating", "budget": 60.0})
    res = stabilize(p, operators)
    assert res.status == "optimal"
    mc, _ = _check(p, res, operators, x0)
    # the SLP improved on its start u = -0.5 x and its Galerkin prediction is close (5 %)
    assert abs(res.objective_predicted - mc.mean) <= 0.05 * mc.mean
    assert res.objective_predicted > res.settings["settings"]["initial_objective"]
    back = load_policy(save_policy(res.controller, str(tmp_path / "poly.npz")))
    np.testing.assert_allclose(back(x0[:20]), res.controller(x0[:20]))


def test_stabilization_table_errors(operators) -> None:
    with pytest.raises(DensnavError, match="stabilization.kind"):
        stabilize(_problem({"kind": "magic"}), operators)
    with pytest.raises(DensnavError, match="unknown key"):
        stabilize(_problem({"kind": "absorbing", "radiu": 0.3}), operators)
    with pytest.raises(DensnavError, match="radius"):
        stabilize(_problem({"kind": "absorbing", "radius": -1.0}), operators)
