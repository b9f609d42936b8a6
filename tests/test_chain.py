"""The Markov-chain occupancy program: rates, exactness on the chain, solvers, convergence."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.interpolate import RegularGridInterpolator

from densnav.evaluation import evaluate
from densnav_data.dataset import TrajectoryDataset
from densnav_data.errors import DensnavError
from densnav_data.geometry import Box
from estimation.edmd import GeneratorEDMD
from estimation.model import OperatorModel
from estimation.operators import VectorFieldOperators, double_integrator, single_integrator
from estimation.quadrature import box_quadrature
from synthesis.chain.build import build_chain
from synthesis.chain.constrained import solve_constrained
from synthesis.chain.controller import ChainController
from synthesis.chain.grid import CellGrid, slot
from synthesis.chain.iteration import greedy, policy_iteration
from synthesis.chain.lp import solve_occupancy_lp
from synthesis.chain.rates import upwind_rates
from synthesis.chain.synthesize import synthesize_chain
from synthesis.problem import NavigationProblem
from synthesis.reference import closed_form_single_integrator

ROOT = Path(__file__).resolve().parent.parent
SUITE = ROOT / "synthesis" / "problems" / "suite"


def suite(name: str) -> NavigationProblem:
    return NavigationProblem.from_toml(SUITE / f"{name}.toml")


def chain_of(name: str, cells: int, hold: float = 0.0):
    p = suite(name)
    return p, build_chain(p, single_integrator(2).fields, CellGrid.from_cells(p.box, cells),
                          n_inputs=2, hold=hold)


def test_single_integrator_rates_are_the_analytic_upwind_rates():
    grid = CellGrid.from_cells(Box.cube(2), (8, 10))
    r = upwind_rates(single_integrator(2).fields, grid, np.array([1.0, 0.5]), n_inputs=2)
    assert r.principal == [0, 1]
    assert np.all(r.fixed == 0)
    for j, (inp, um) in enumerate(zip(r.inputs, (1.0, 0.5), strict=True)):
        np.testing.assert_allclose(inp.atoms, np.tile([-um, 0.0, um], (grid.n_cells, 1)))
        assert sorted(inp.slots.tolist()) == [slot(j, 1), slot(j, -1)]
        up, down = list(inp.slots).index(slot(j, 1)), list(inp.slots).index(slot(j, -1))
        h = grid.h[j]
        # atom +u_max moves mass up axis j at u_max / h, atom -u_max down, atom 0 nowhere
        np.testing.assert_allclose(inp.rates[:, 2, up], um / h, rtol=1e-14)
        np.testing.assert_allclose(inp.rates[:, 0, down], um / h, rtol=1e-14)
        assert np.all(inp.rates[:, 1, :] == 0) and np.all(inp.rates[:, 2, down] == 0)


def test_drift_rates_split_faces_where_the_field_changes_sign():
    # x' = (-y, x) + u: a vortex; the faces through the axes see the drift change sign
    def fields(X):
        F = np.zeros((X.shape[0], 3, 2))
        F[:, 0, 0], F[:, 0, 1] = -X[:, 1], X[:, 0]
        F[:, 1:, :] = np.eye(2)
        return F

    grid = CellGrid.from_cells(Box.cube(2), 9)  # odd: cells straddle the axes
    r = upwind_rates(fields, grid, np.ones(2), n_inputs=2, face_nodes=2)
    assert r.split_faces > 0
    # with u = 0 the net outflow of each cell equals the divergence of the drift (zero)
    # integrated over the cell: sum over faces of (outward rate) - (inward rates) = 0 exactly
    # for this linear field; check the centre cell's out-rates are the face averages of |v|/2
    inp = r.inputs[0]
    centre = grid.n_cells // 2
    zero = np.argmin(np.abs(inp.atoms[centre]))
    s_up = list(inp.slots).index(slot(0, 1))
    h = grid.h[0]
    # the upper x-face of the centre cell is at x = h / 2, y in [-h/2, h/2]: v_x = -y changes
    # sign there; the split positive part averages |y| / 2 = h / 8 (two Gauss points)
    g = 0.5 / np.sqrt(3.0)
    np.testing.assert_allclose(inp.rates[centre, zero, s_up], 0.5 * g * h / h, rtol=1e-12)


def test_lp_equals_policy_iteration_and_its_policy_realises_its_occupancy():
    _, chain = chain_of("u-trap", 32)
    pi = policy_iteration(chain)
    lp = solve_occupancy_lp(chain)
    assert lp.objective == pytest.approx(pi.evaluation.value, rel=1e-9)
    ev = chain.evaluate(lp.policy)  # one sparse solve with the recovered policy
    live = chain.live
    scale = np.nanmax(lp.rho)
    assert np.max(np.abs(ev.rho[live] - lp.rho[live])) / scale < 1e-8
    assert ev.value == pytest.approx(lp.objective, rel=1e-8)
    # the warm start from the optimal policy's basis needs no pivot
    warm = solve_occupancy_lp(chain, warm=pi.policy)
    assert warm.iterations == 0 and warm.objective == pytest.approx(pi.evaluation.value,
                                                                    rel=1e-12)


@pytest.mark.parametrize("hold", [0.0, 0.1])
def test_column_generation_equals_the_lp_with_an_occupation_row(hold):
    _, chain = chain_of("disk-probabilistic", 32, hold)
    lp = solve_occupancy_lp(chain)
    cg = solve_constrained(chain, greedy(chain, chain.reward / chain.discount))
    assert cg.value == pytest.approx(lp.objective, rel=1e-9)
    gamma = chain.constraints[0].gamma
    assert chain.occupation(cg.policy, cg.rho)[0] == pytest.approx(gamma, rel=1e-8)
    assert cg.multipliers[0] == pytest.approx(lp.multipliers[0], rel=1e-5)
    # the bound binds: without it the chain would spend more time in the disk
    free = policy_iteration(chain, ignore_constraints=True)
    assert chain.occupation(free.policy, free.evaluation.rho)[0] > 2 * gamma


def test_occupancy_conserves_mass():
    _, chain = chain_of("u-trap", 32)
    ev = policy_iteration(chain).evaluation
    # the box reflects and nothing leaves: sum_i rho_i = (sum_i d_i) / lambda
    assert np.nansum(ev.rho) == pytest.approx(chain.initial.sum() / chain.discount, rel=1e-10)
    assert np.all(np.isnan(ev.rho[chain.blocked]))  # blocked cells are never visited


def test_refining_the_grid_converges_to_the_closed_form_optimum():
    p = suite("example2-narrow")
    term = p.terms[0]
    q = box_quadrature(Box((0.2, 0.2), (0.8, 0.8)), 60)
    J = closed_form_single_integrator(term.basis, term.weight.value, np.array([0.5, -0.5]), 1.0,
                                      q.points)
    exact = float(q.weights @ (p.initial.pdf(q.points) * J))
    values = [synthesize_chain(p, single_integrator(2), cells=n, hold=0.0).objective_predicted
              for n in (16, 32, 64)]
    errors = [(exact - v) / exact for v in values]
    # the chain's value rises monotonically towards the continuum optimum from below, and the
    # error shrinks at second order (measured ratios 3.9, 3.8)
    assert values[0] < values[1] < values[2] < exact
    assert errors[0] / errors[1] > 3.0 and errors[1] / errors[2] > 3.0
    assert errors[2] < 2e-3


def test_refining_the_grid_moves_u_trap_monotonically():
    p = suite("u-trap")
    values = [synthesize_chain(p, single_integrator(2), cells=n, hold=0.0).objective_predicted
              for n in (32, 64, 128)]
    assert values[0] < values[1] < values[2]
    assert values[2] - values[1] < values[1] - values[0]
    assert values[2] <= p.initial.mass / 0.01  # the trivial bound (max b = 1)


@pytest.mark.parametrize(("name", "model", "cells", "estimate"), [
    ("example2-wide", single_integrator(2), 20000,
     r"20000x20000 = 400,000,000 cells needs about .* GiB"),
    ("force-example2", double_integrator(2), 64,
     r"64x64x64x64 = 16,777,216 cells needs about [0-9.]+ GiB, over the limit of 4.0 GiB"),
], ids=["2d", "4d"])
def test_a_grid_too_large_is_refused_before_allocating(name, model, cells, estimate):
    # in 2-D and in 4-D, with its estimate
    with pytest.raises(DensnavError, match=estimate):
        synthesize_chain(suite(name), model, cells=cells)


def test_a_model_of_another_dimension_is_named():
    p = suite("u-trap")
    with pytest.raises(DensnavError, match=r"^model analytic:double-integrator: state dimension 4 "
                                           r"does not match the problem 'u-trap'"):
        synthesize_chain(p, double_integrator(2), cells=16)


def test_a_model_without_vector_fields_is_named():
    class Projected:
        name = "operator_model:m.npz:projected"
        n_dims, n_inputs = 2, 2

    with pytest.raises(DensnavError, match="m.npz:projected: gives no vector fields"):
        synthesize_chain(suite("u-trap"), Projected(), cells=16)


def test_held_feedback_never_enters_a_hard_set_on_the_model():
    p = suite("u-trap")
    res = synthesize_chain(p, single_integrator(2), cells=64, hold=0.1)
    X = p.initial.sample(np.random.default_rng(3), 300)
    inside = np.zeros(X.shape[0], dtype=bool)
    for _ in range(60):  # 6 s: every rollout has rounded the U by then
        U = res.controller(X)
        for s in np.linspace(0.0, 1.0, 11)[1:]:  # the straight chord of each held period
            inside |= np.any([r.contains(X + 0.1 * s * U) for r in p.unsafe], axis=0)
        X = X + 0.1 * U
    assert not inside.any()
    assert np.linalg.norm(X - p.equilibrium, axis=1).max() < 0.15


def test_controller_artifact_round_trip(tmp_path):
    p = suite("disk-hard")
    res = synthesize_chain(p, single_integrator(2), cells=32)
    path = res.controller.save(tmp_path / "ctrl.npz")
    back = ChainController.load(path)
    X = p.box.sample(np.random.default_rng(0), 200)
    np.testing.assert_array_equal(back(X), res.controller(X))
    assert back.objective_predicted == res.objective_predicted
    assert back.grid == res.controller.grid and back.interpolation == "multilinear"


def test_vector_fields_with_nan_are_refused():
    ops = VectorFieldOperators(lambda X: np.full((X.shape[0], 3, 2), np.nan), 2, 2, name="bad")
    with pytest.raises(DensnavError, match="NaN or Inf at the cell (faces|centres)"):
        synthesize_chain(suite("u-trap"), ops, cells=16)


@pytest.mark.parametrize("name", ["u-trap", "example2-wide"])
def test_data_driven_value_is_within_half_a_percent_of_the_model(name):
    """The chain on the vector fields fitted from the shipped MuJoCo dataset (legendre:8, drift
    fitted too) predicts the analytic model's value to 0.5 % (the target; measured 2e-15: the
    velocity actuator's logged qvel is u to rounding, so the fit recovers x' = u exactly)."""
    ds = TrajectoryDataset.open(ROOT / "datasets" / "velocity-robot.zarr")
    est = GeneratorEDMD("legendre:8", fit_drift=True, derivatives="xdot").fit_dataset(ds)
    fitted = OperatorModel.from_estimator(est).operators("fields")
    p = suite(name)
    data = synthesize_chain(p, fitted, cells=64, hold=0.0)
    model = synthesize_chain(p, single_integrator(2), cells=64, hold=0.0)
    rel = abs(data.objective_predicted - model.objective_predicted) / model.objective_predicted
    assert rel <= 5e-3


@pytest.mark.slow
@pytest.mark.parametrize("name", ["u-trap", "narrow-gap"])
def test_no_mujoco_rollout_enters_a_hard_set(name):
    """The held chain feedback in the MuJoCo closed loop (no safety filter) around a U and
    through a gap: no rollout enters a hard set."""
    p = suite(name)
    res = synthesize_chain(p, single_integrator(2), cells=64, hold=0.1)
    ev = evaluate(p, res.controller, n_rollouts=60, horizon=15.0, control_dt=0.1,
                  reference_rollouts=0, progress=False)
    assert ev.metrics["n_rollouts"] == 60
    assert ev.metrics["unsafe_entry_fraction"] == 0.0


@pytest.mark.parametrize("name", ["example2-wide", "u-trap"])
def test_lookahead_control_is_at_least_as_good_as_every_clear_candidate(name):
    """The held control chosen in the lookahead zone (the summit landing where it applies,
    else the candidate search) ends where V is no lower than at the end of any admissible
    control of a 9 x 9 grid whose chord avoids the hard sets."""
    p = suite(name)
    c = synthesize_chain(p, single_integrator(2), cells=64, hold=0.1).controller
    la = c.lookahead
    rng = np.random.default_rng(5)
    X = p.box.sample(rng, 4000)
    X = X[la.zone[c.grid.cell_of(X)]][:300]
    u_max = c.u_max_vector
    chosen = la.controls(X, np.zeros_like(X), u_max)
    assert np.all(np.abs(chosen) <= u_max + 1e-12)
    V_chosen = c.grid.interpolate(la.values, np.clip(X + 0.1 * chosen, c.grid.lo, c.grid.hi))
    levels = np.linspace(-1.0, 1.0, 9)
    for ux in levels:
        for uy in levels:
            u = np.array([ux, uy]) * u_max
            chords = [X + 0.1 * s * u for s in np.linspace(0.0, 1.0, 21)[1:]]
            blocked = np.any([la.blocked[c.grid.cell_of(P)] | ~np.all((P >= c.grid.lo)
                              & (P <= c.grid.hi), axis=1) for P in chords], axis=0)
            V = c.grid.interpolate(la.values, np.clip(X + 0.1 * u, c.grid.lo, c.grid.hi))
            assert np.all(V_chosen[~blocked] >= V[~blocked] - 1e-9 * np.abs(V[~blocked]))


@pytest.mark.parametrize("shape", [(7, 5), (4, 5, 3, 6)])
def test_grid_interpolation_is_multilinear_between_centres(shape):
    """CellGrid.interpolate is scipy's multilinear interpolation on the cell centres, linear
    extrapolation in the outer half cells included; without extrapolation it holds the edge."""
    n = len(shape)
    g = CellGrid.from_cells(Box(lo=[-1.0] * n, hi=[2.0] * n), shape)
    rng = np.random.default_rng(0)
    V = rng.normal(size=(g.n_cells, 3))
    X = rng.uniform(-1.0, 2.0, size=(400, n))
    ref = RegularGridInterpolator(g.axes(), V.reshape(*shape, 3), method="linear",
                                  bounds_error=False, fill_value=None)(X)
    np.testing.assert_allclose(g.interpolate(V, X), ref, rtol=0, atol=1e-13)
    cells, w = g.stencil(X, extrapolate=False)
    held = np.einsum("rc,rck->rk", w, V[cells])
    inner = np.clip(X, [a[0] for a in g.axes()], [a[-1] for a in g.axes()])
    np.testing.assert_allclose(held, g.interpolate(V, inner), rtol=0, atol=1e-13)
