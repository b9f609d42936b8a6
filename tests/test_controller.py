"""Recovered feedback: saturation, artifacts, and Monte-Carlo accuracy against the program.

The Monte-Carlo checks integrate the feedback with RK4 on the analytic model from 500 draws of
delta_0, independently of the program (synthesis.rollout). Horizon 500 with lambda = 0.01
leaves a tail of at most e^{-5} / lambda per unit mass (< 1% of J); it is estimated
frozen-state (the controllers park) and its worst case is asserted to be below 1%.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest

from densnav_data.artifact import read_artifact
from densnav_data.dataset import TrajectoryDataset
from densnav_data.errors import DensnavError
from estimation.edmd import GeneratorEDMD
from estimation.model import OperatorModel
from estimation.operators import single_integrator
from synthesis import DensityController, NavigationProblem, synthesize_paper
from synthesis.rollout import integrate_rk4, monte_carlo_objective

ROOT = Path(__file__).resolve().parents[1]
PROBLEMS = ROOT / "synthesis" / "problems"
DATASET = ROOT / "datasets" / "velocity-robot.zarr"
N_MC, DT, T = 500, 0.25, 500.0


@pytest.fixture(scope="module")
def wide():
    p = NavigationProblem.from_toml(PROBLEMS / "example2-wide.toml")
    return p, synthesize_paper(p, single_integrator())


def test_saturated_and_finite_everywhere(wide):
    p, r = wide
    ctrl = r.controller
    X = np.concatenate([p.box.grid(61), p.box.sample(np.random.default_rng(0), 2000) * 1.2])
    U = ctrl(X)
    assert U.shape == (X.shape[0], 2) and np.all(np.isfinite(U))
    assert np.all(np.abs(U) <= p.u_max)
    rho, bar = ctrl.densities(X)
    inside = rho > 10 * ctrl.floor
    np.testing.assert_allclose(U[inside], np.clip(bar[inside] / rho[inside, None], -1, 1),
                               rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(ctrl(X[3]), U[3], atol=1e-12)
    with pytest.raises(DensnavError, match="NaN"):
        ctrl(np.array([[np.nan, 0.0]]))


def test_artifact_round_trip(wide, tmp_path):
    p, r = wide
    path = r.controller.save(tmp_path / "ctrl.npz")
    back = DensityController.load(path)
    X = p.box.sample(np.random.default_rng(2), 300)
    np.testing.assert_array_equal(back(X), r.controller(X))
    assert back.objective_predicted == r.objective_predicted
    assert back.problem == p.to_dict() and back.u_max == 1.0
    h = read_artifact(path, "controller").header
    assert h["dictionary_spec"] == "legendre:8" and h["floor"] == r.controller.floor
    assert "versions" in h["provenance"] and h["provenance"]["settings"]["solver"] == "highs"
    with pytest.raises(DensnavError, match="found 'densnav.controller'"):
        read_artifact(path, "operator_model")


def test_rollout_matches_a_linear_system_in_closed_form():
    """u = -k x, b = ||x||^2, w = exp(-lambda t): J = int delta_0 ||x||^2 / (lambda + 2 k)."""
    d = tomllib.loads((PROBLEMS / "example2-wide.toml").read_text())
    d["objective"][0]["basis"] = {"kind": "polynomial", "powers": [[2, 0], [0, 2]],
                                  "coefficients": [1.0, 1.0]}
    p = NavigationProblem.from_dict(d)
    X0 = p.initial.sample(np.random.default_rng(3), 200)
    k = 0.5
    mc = monte_carlo_objective(p, lambda X, t: -k * X, X0, dt=0.1, horizon=60.0)
    exact = p.initial.mass * np.sum(X0**2, 1) / (0.01 + 2 * k)
    np.testing.assert_allclose(mc.per_rollout, exact, rtol=1e-6)
    traj = integrate_rk4(single_integrator().fields, lambda X, t: -k * X, X0[:5], 0.1, 10)
    np.testing.assert_allclose(traj[:, -1], X0[:5] * np.exp(-k * 1.0), rtol=1e-6)


@pytest.mark.slow
def test_example2_prediction_within_3_percent_of_monte_carlo(wide):
    p, r = wide
    X0 = p.initial.sample(np.random.default_rng(10), N_MC)
    mc = monte_carlo_objective(p, r.controller, X0, dt=DT, horizon=T)
    assert mc.finite and mc.max_abs_u <= p.u_max.min()
    assert mc.tail_bound < 0.01 * mc.mean
    tol = 0.03 * mc.mean + 2 * mc.stderr
    assert abs(r.objective_predicted - mc.mean) <= tol, (r.objective_predicted, mc.mean, mc.stderr)


def _with_wall(name: str, gamma: float, radius: float) -> NavigationProblem:
    d = tomllib.loads((PROBLEMS / f"{name}.toml").read_text())
    d["unsafe"] = [{"kind": "disk", "center": [0.5, 0.0], "radius": radius, "gamma": gamma,
                    "name": "wall"}]
    return NavigationProblem.from_dict(d)


@pytest.mark.slow
def test_hard_obstacle_is_never_entered():
    p = _with_wall("example2-narrow", 0.0, 0.15)  # between c0 = (0.5, 0.5) and c = (0.5, -0.5)
    r = synthesize_paper(p, single_integrator())
    X0 = p.initial.sample(np.random.default_rng(11), N_MC)
    mc = monte_carlo_objective(p, r.controller, X0, dt=DT, horizon=T)
    assert mc.entered["wall"] == 0.0
    assert mc.finite and mc.max_abs_u <= p.u_max.min()
    assert abs(r.objective_predicted - mc.mean) <= 0.03 * mc.mean + 2 * mc.stderr


@pytest.mark.slow
def test_probabilistic_obstacle_occupation_within_gamma():
    gamma = 0.5
    p = _with_wall("example2-wide", gamma, 0.2)
    r = synthesize_paper(p, single_integrator())
    X0 = p.initial.sample(np.random.default_rng(12), N_MC)
    mc = monte_carlo_objective(p, r.controller, X0, dt=DT, horizon=T)
    occ, err = mc.occupation["wall"]
    assert occ <= gamma + 2 * err, (occ, err)
    assert mc.entered["wall"] > 0  # delta_0 overlaps the disk: the constraint is active
    assert mc.finite and mc.max_abs_u <= p.u_max.min()


@pytest.mark.slow
@pytest.mark.skipif(not DATASET.exists(), reason="shipped dataset missing")
def test_data_driven_example2_within_2_percent_of_model_based(wide):
    p, model_based = wide
    ds = TrajectoryDataset.open(DATASET)
    est = GeneratorEDMD("legendre:2").fit_dataset(ds)
    ops = OperatorModel.from_estimator(est).operators("fields")
    r = synthesize_paper(p, ops)
    assert r.objective_predicted == pytest.approx(model_based.objective_predicted, rel=0.02)
    X0 = p.initial.sample(np.random.default_rng(13), N_MC)
    mc = monte_carlo_objective(p, r.controller, X0, dt=DT, horizon=T)
    assert abs(mc.mean - model_based.objective_predicted) <= (
        0.03 * model_based.objective_predicted + 2 * mc.stderr)
