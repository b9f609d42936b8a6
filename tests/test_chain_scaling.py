"""The chain program in 4-D and with error bars: the flow-ordered iterative solver against LU
and the bootstrap interval on the predicted objective (the memory refusal of 4-D grids is
tested with the 2-D one, in test_chain.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.sparse.csgraph import connected_components

import synthesis.chain.linalg as linalg
from densnav.evaluation import evaluate
from densnav_data.dataset import TrajectoryDataset
from estimation.bootstrap import bootstrap_dataset
from estimation.edmd import GeneratorEDMD
from estimation.model import OperatorModel
from estimation.operators import double_integrator, single_integrator
from sim.collect import collect
from sim.noise import NoiseModel
from synthesis.chain.build import build_chain
from synthesis.chain.grid import CellGrid
from synthesis.chain.iteration import greedy, policy_iteration
from synthesis.chain.synthesize import synthesize_chain
from synthesis.chain.uncertainty import controls_value
from synthesis.problem import NavigationProblem

SUITE = Path(__file__).resolve().parent.parent / "synthesis" / "problems" / "suite"


def suite(name: str) -> NavigationProblem:
    return NavigationProblem.from_toml(SUITE / f"{name}.toml")


@pytest.fixture(scope="module")
def force_chain():
    p = suite("force-example2")
    fields = double_integrator(2, damping=1.0, mass=1.0).fields
    return build_chain(p, fields, CellGrid.from_cells(p.box, 6), n_inputs=2)


def test_flow_order_makes_the_operator_block_upper_triangular(force_chain):
    chain = force_chain
    pi = policy_iteration(chain)
    A = chain.operator(pi.policy)
    p = linalg.flow_order(A, pi.evaluation.V[chain.live_cells])
    Ap = A[p][:, p].tocoo()
    G = A - sp.diags(A.diagonal())
    _, labels = connected_components(G, directed=True, connection="strong")
    lab = labels[p]
    below = Ap.row > Ap.col
    # every entry below the diagonal joins two cells of the same strongly connected component
    assert np.all(lab[Ap.row[below]] == lab[Ap.col[below]])
    assert np.array_equal(np.sort(p), np.arange(A.shape[0]))


def test_iterative_solves_equal_lu_and_policy_iteration_agrees(force_chain, monkeypatch):
    chain = force_chain
    policy = greedy(chain, chain.reward / chain.discount)
    A = chain.operator(policy)
    b = chain.reward[chain.live_cells]
    d = chain.initial[chain.live_cells]
    lu = spla.splu(A.tocsc())
    exact_v, exact_r = lu.solve(b), lu.solve(d, trans="T")
    direct = policy_iteration(chain)
    monkeypatch.setattr(linalg, "DIRECT_MAX_UNKNOWNS_HIGH_DIM", 0)
    S = linalg.ChainSolver(A, 4)
    assert not S.direct
    # A is row diagonally dominant by lambda: ||A^-1||_inf <= 1 / lambda, so the relative
    # error is at most cond_inf(A) <= ||A||_inf / lambda times the relative residual (and the
    # same in the 1-norm for A^T)
    cond = spla.norm(A, np.inf) / chain.discount
    tol = 1e3 * linalg.ITERATIVE_RTOL * cond
    v, r = S.solve(b), S.solve_transposed(d)
    assert np.abs(v - exact_v).max() <= tol * np.abs(exact_v).max()
    assert np.abs(r - exact_r).sum() <= tol * np.abs(exact_r).sum()
    # policy iteration on the iterative path ends at the same optimum, policy for policy
    iterative = policy_iteration(chain)
    assert iterative.evaluation.value == pytest.approx(direct.evaluation.value, rel=1e-9)
    assert np.array_equal(iterative.policy.indices()[chain.live],
                          direct.policy.indices()[chain.live])


def test_controls_value_is_the_policy_value_on_its_own_chain():
    # the bracketing-atom mixture of a cell's control has exactly that control's rates
    p = suite("u-trap")
    chain = build_chain(p, single_integrator(2).fields, CellGrid.from_cells(p.box, 32),
                        n_inputs=2)
    pi = policy_iteration(chain)
    got = controls_value(chain, chain.controls(pi.policy))
    assert got == pytest.approx(pi.evaluation.value, rel=1e-10)


@pytest.fixture(scope="module")
def noisy_velocity(tmp_path_factory):
    """The velocity robot with xdot sensor noise (the residuals of x' = u are the noise)."""
    path = tmp_path_factory.mktemp("chainboot") / "noisy.zarr"
    collect(path, "velocity", n_episodes=840, n_steps=20, seed=3, progress=False,
            noise=NoiseModel.build(2, 2, xdot_std=0.1))
    return TrajectoryDataset.open(path)


def test_objective_interval_shrinks_like_one_over_sqrt_episodes(noisy_velocity):
    """The bootstrap spread of the predicted objective falls like E^-1/2: from E = 200 to 800
    episodes (4x) the replicates' standard deviation halves. Each standard deviation has a
    relative Monte-Carlo error of about 1 / sqrt(2 (B - 1)) = 0.11 (B = 40), so the ratio is
    1/2 within 3 sqrt(2) x 0.11 = 0.48 of its value."""
    p = suite("example2-narrow")
    grid = CellGrid.from_cells(p.box, 32)
    spreads, values = [], []
    for E in (200, 800):
        eps = np.arange(E)
        est = GeneratorEDMD("legendre:2").fit_dataset(noisy_velocity, episodes=eps)
        boot = bootstrap_dataset(est, noisy_velocity, 40, seed=E, episodes=eps)
        ops = OperatorModel.from_estimator(est).operators("fields")
        res = synthesize_chain(p, ops, cells=32,
                               replicates=[boot.operators(b) for b in range(40)])
        assert res.grid == grid and res.interval is not None
        assert res.interval.lo <= res.interval.hi
        spreads.append(res.interval.to_dict()["std"])
        values.append(res.objective_predicted)
        assert res.controller.info["objective_interval"]["replicates"] == 40
    ratio = spreads[1] / spreads[0]
    assert abs(ratio - 0.5) <= 0.48 * 0.5, (ratio, spreads)


def test_force_robot_never_enters_the_hard_pillar_in_mujoco():
    """The 4-D chain's held feedback on the force robot (inertia: it cannot stop on the spot)
    in MuJoCo at the robot's own physics timestep, from samples of delta_0: no rollout enters
    the pillar (the grid is coarse, 10^2 x 9^2 cells: safety does not depend on resolution)."""
    p = suite("force-pillar")
    res = synthesize_chain(p, double_integrator(2, damping=1.0, mass=1.0),
                           cells=(10, 10, 9, 9))
    ev = evaluate(p, res.controller, n_rollouts=24, horizon=20.0, progress=False,
                  reference_rollouts=0)
    assert ev.metrics["physics_timestep"] == pytest.approx(0.005)
    assert ev.metrics["unsafe_entry_fraction"] == 0.0
    X = ev.rollouts.X
    pillar = p.unsafe[0]
    assert not np.any(pillar.contains(X.reshape(-1, 4)))


def test_4d_default_face_midpoints_are_exact_for_linear_fields():
    """In 4-D the faces are read at their midpoints (FACE_NODES_HIGH_DIM = 1): the force
    robot's fields are linear along every face, so the chain is the 2-point rule's to
    rounding."""
    p = suite("force-example2")
    ops = double_integrator(2, damping=1.0, mass=1.0)
    two = synthesize_chain(p, ops, cells=(8, 8, 7, 7), face_nodes=2).objective_predicted
    mid = synthesize_chain(p, ops, cells=(8, 8, 7, 7)).objective_predicted
    assert mid == pytest.approx(two, rel=1e-12)
