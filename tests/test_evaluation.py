"""Metrics (densnav.metrics, densnav.evaluation) against closed forms (zero / constant policies)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from densnav.benchmark import SUITE_DIR
from densnav.evaluation import check_controller_matches, evaluate, reference_count
from densnav.metrics import METRIC_KEYS, read_metrics, write_metrics
from densnav.paths import default_problem_path
from densnav_data.errors import DensnavError
from synthesis.baselines import make_baseline
from synthesis.problem import NavigationProblem

REQUIRED = ("objective_mc", "objective_mc_stderr", "objective_predicted", "converged_fraction",
            "unsafe_entry_fraction", "max_abs_u", "n_rollouts")


def example2(**changes) -> NavigationProblem:
    d = NavigationProblem.from_toml(default_problem_path()).to_dict()
    d.update(changes)
    return NavigationProblem.from_dict(d)


def zero_policy(X, t):
    return np.zeros_like(X)


def test_zero_policy_objective_occupation_and_convergence_closed_form():
    # the robot never moves: J_i = b(x0) int_0^inf e^{-lambda t} dt = b(x0) / lambda exactly
    p = example2(unsafe=[{"kind": "disk", "center": [0.5, 0.0], "radius": 0.4, "gamma": 0.5,
                          "name": "wide disk"}])
    T, dt, R = 40.0, 0.1, 64
    res = evaluate(p, zero_policy, n_rollouts=R, horizon=T, control_dt=dt, seed=3,
                   progress=False, reference_rollouts=0, convergence_radius=0.6)
    m = res.metrics
    X0 = res.rollouts.X[:, 0]
    lam = 0.01
    b = p.bases(X0)[:, 0]
    mass = p.initial.mass
    assert m["objective_mc"] == pytest.approx(mass * np.mean(b) / lam, rel=1e-6)
    assert m["objective_mc_stderr"] == pytest.approx(mass * np.std(b / lam, ddof=1) / np.sqrt(R),
                                                     rel=1e-6)
    tail = mass * np.mean(b) * np.exp(-lam * T) / lam
    assert m["objective_tail_estimate"] == pytest.approx(tail, rel=1e-9)
    assert abs(m["objective_tail_estimate"]) <= m["objective_tail_bound"] * (1 + 1e-12)
    assert m["objective_mc"] == pytest.approx(m["objective_mc_truncated"] +
                                              m["objective_tail_estimate"], rel=1e-12)
    inside = p.unsafe[0].contains(X0)
    assert m["unsafe_entry_fraction"] == pytest.approx(inside.mean())
    u = m["unsafe"][0]
    assert u["name"] == "wide disk" and u["occupation"] == pytest.approx(mass * inside.mean() * T)
    disc = mass * inside.mean() * (1 - np.exp(-lam * T)) / lam
    assert u["occupation_discounted"] == pytest.approx(disc, rel=1e-5)
    assert u["satisfied"] == (u["occupation_discounted"] <= 0.5)
    near = np.linalg.norm(X0, axis=1) <= 0.6
    assert m["converged_fraction"] == pytest.approx(near.mean())
    if near.any():
        assert m["time_to_converge_median"] == 0.0
    assert m["max_abs_u"] == 0.0 and m["control_effort"] == 0.0
    assert m["n_rollouts"] == R and m["objective_predicted"] is None
    assert res.center_rollout is not None and np.allclose(res.center_rollout, [0.5, 0.5])


def test_constant_policy_effort_and_bound():
    p = example2()
    u = np.array([0.2, -0.1])
    res = evaluate(p, lambda X, t: np.tile(u, (X.shape[0], 1)), n_rollouts=16, horizon=2.0,
                   control_dt=0.1, progress=False, reference_rollouts=0)
    assert res.metrics["max_abs_u"] == pytest.approx(0.2)
    assert res.metrics["control_effort"] == pytest.approx(np.sum(u**2) * 2.0)
    # what reached the mean position: x0 + u T up to the servo lag
    disp = res.rollouts.X[:, -1] - res.rollouts.X[:, 0]
    assert np.allclose(disp, u * 2.0, atol=2e-4)


def test_saturated_p_control_against_reference_bound():
    # open-loop reference: no feedback beats it from the same initial state (ratio <= 1)
    p = example2()
    c = np.array([0.5, -0.5])
    res = evaluate(p, lambda X, t: np.clip(5 * (c - X), -1, 1), n_rollouts=64, horizon=500.0,
                   control_dt=0.1, progress=False, reference_rollouts=64, objective_predicted=230.)
    m = res.metrics
    assert m["reference_rollouts"] == 64
    assert m["optimality_ratio"] <= 1.0 + 1e-3
    assert m["optimality_ratio"] > 0.95  # P-control reaches the peak at full speed too
    assert m["objective_relative_gap"] == pytest.approx((m["objective_mc"] - 230.) / 230.)
    # Example 2 upper bound: int delta_0 * max b / lambda
    assert m["objective_mc"] <= p.initial.mass / 0.01
    assert m["converged_fraction"] == 0.0  # parks at c, far from the origin
    for key in REQUIRED:
        assert key in m and key in METRIC_KEYS


def test_force_robot_gets_a_reference_above_the_evaluated_policy():
    """A force robot's reference runs in the closed loop's accounting (held inputs, the
    analytic double integrator) and starts from the evaluated policy itself, so J_ref is at
    least that policy's value state by state up to the model-vs-MuJoCo difference (measured
    below 4e-5 relative for these controllers; 1e-3 allowed)."""
    p = NavigationProblem.from_toml(SUITE_DIR / "force-example2.toml")
    pd = make_baseline("proportional", p)
    res = evaluate(p, pd, n_rollouts=8, horizon=500.0, control_dt=0.1, progress=False,
                   reference_rollouts=3)
    m = res.metrics
    assert m["reference_rollouts"] == 3
    assert np.isfinite(m["optimality_ratio"])
    assert 0.98 < m["optimality_ratio"] <= 1.0 + 1e-3  # PD is near-optimal here (docs)


def test_metrics_json_roundtrip_and_table(tmp_path):
    p = example2()
    res = evaluate(p, zero_policy, n_rollouts=8, horizon=1.0, control_dt=0.1, progress=False,
                   reference_rollouts=0)
    path = write_metrics(tmp_path / "metrics.json", res.metrics, res.provenance)
    doc = json.loads(path.read_text())
    assert doc["schema"] == "densnav.metrics"
    assert set(doc["keys"]) <= set(METRIC_KEYS)
    assert read_metrics(tmp_path) == json.loads(json.dumps(doc["metrics"]))
    assert doc["provenance"]["settings"]["seed"] == 0
    table = res.table()
    assert "objective_mc" in table and "n_rollouts" in table
    # the velocity robot runs one physics step per period because it was measured exact
    assert doc["metrics"]["physics_exact_at_control_dt"] is True
    assert doc["metrics"]["substeps"] == 1 and "measured exact" in doc["keys"][
        "physics_exact_at_control_dt"] + doc["metrics"]["physics_resolution"]


def test_given_initial_states_are_used():
    p = example2()
    X0 = p.initial.sample(np.random.default_rng(9), 5)
    res = evaluate(p, zero_policy, X0=X0, horizon=0.3, control_dt=0.1, progress=False,
                   reference_rollouts=0)
    assert np.array_equal(res.rollouts.X[:, 0], X0) and res.metrics["n_rollouts"] == 5
    with pytest.raises(DensnavError, match="X0"):
        evaluate(p, zero_policy, X0=np.zeros((3, 3)), horizon=0.3, progress=False)


def test_same_seed_same_bits():
    p = example2()
    a = evaluate(p, zero_policy, n_rollouts=8, horizon=0.5, control_dt=0.1, seed=5,
                 progress=False, reference_rollouts=0)
    b = evaluate(p, zero_policy, n_rollouts=8, horizon=0.5, control_dt=0.1, seed=5,
                 progress=False, reference_rollouts=0)
    assert np.array_equal(a.rollouts.X, b.rollouts.X)


class _Foreign:
    """A controller stand-in synthesised for another problem."""

    def __init__(self, problem_dict):
        self.problem = problem_dict

    def __call__(self, X, t=None):
        return np.zeros_like(X)


def test_controller_for_another_problem_is_refused():
    p = example2()
    other = p.to_dict()
    other["objective"] = [{"basis": {"kind": "gaussian", "center": [-0.5, 0.5], "scale": 2.0},
                           "weight": {"kind": "exp", "rate": 0.01}}]
    with pytest.raises(DensnavError, match="another problem.*objective"):
        evaluate(p, _Foreign(other), n_rollouts=4, horizon=0.2, control_dt=0.1, progress=False)
    check_controller_matches(p, _Foreign(dict(p.to_dict(), name="renamed")))  # names may differ


def test_bad_settings():
    p = example2()
    with pytest.raises(DensnavError, match="n_rollouts"):
        evaluate(p, zero_policy, n_rollouts=1, horizon=1.0, progress=False)
    with pytest.raises(DensnavError, match="dimension"):
        evaluate(p, zero_policy, robot="force", n_rollouts=4, horizon=1.0, progress=False)


def test_reference_count_is_a_count_of_the_problem_not_of_the_clock():
    """The reference is computed on the requested number of initial states where the closed
    form applies, and on at most `transcribed` of them where the transcription is needed (hard
    obstacles, other dynamics): the same count on any machine and under any load."""
    wide = NavigationProblem.from_toml(default_problem_path())
    suite = Path(default_problem_path()).parent / "suite"
    hard = NavigationProblem.from_toml(suite / "disk-hard.toml")
    force = NavigationProblem.from_toml(suite / "force-example2.toml")
    assert reference_count(wide, 200, 10) == 200
    assert reference_count(hard, 200, 10) == reference_count(force, 200, 10) == 10
    assert reference_count(hard, 5, 10) == 5
