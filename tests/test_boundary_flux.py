"""The face condition decides whether a richer dictionary's prediction can be trusted.

Measured on Example 2 (wide delta_0, model-based, 500 RK4 rollouts, dt = 0.05 s like the
robot's control period): with the default face condition (no outflow, an inequality)
legendre:13 predicted 202.4 and achieved 182.2 +- 2.7 at every step size, because 10 % of the
rollouts leave the region the density covers (its tails) and park at the faces; with
``boundary_flux="zero"`` (the condition the weak form's dropped boundary term assumes) it
predicts 200.28 and achieves 200.38 +- 0.45 (with RK4 steps of 0.1 / 0.25 s the sharp feedback
lets 2 % / 5 % of the rollouts escape: 196.9 / 189.0). legendre:8 is the same either way
(174.33 / 174.6). "zero" is not the default because it makes the narrow-delta_0 suite problems
infeasible at legendre:6-12 (docs/program.md).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from estimation.operators import single_integrator
from synthesis import NavigationProblem, synthesize_paper
from synthesis.rollout import monte_carlo_objective

PROBLEMS = Path(__file__).resolve().parents[1] / "synthesis" / "problems"


@pytest.mark.slow
def test_zero_face_flux_makes_legendre13_prediction_hold() -> None:
    """Prediction within 3 % (+ 2 standard errors) of the Monte-Carlo objective at D = 105."""
    p = NavigationProblem.from_toml(PROBLEMS / "example2-wide.toml")
    r = synthesize_paper(p, single_integrator(), "legendre:13", boundary_flux="zero")
    X0 = p.initial.sample(np.random.default_rng(0), 160)
    mc = monte_carlo_objective(p, r.controller, X0, dt=0.05, horizon=500.0)
    assert mc.finite and mc.max_abs_u <= p.u_max.min()
    assert abs(r.objective_predicted - mc.mean) <= 0.03 * mc.mean + 2 * mc.stderr, (
        r.objective_predicted, mc.mean, mc.stderr)
    # and it is a better controller than the default face condition's (182 measured)
    assert mc.mean > 195.0
