"""Deterministic hard-set viability for the force robot (``synthesis/chain/braking.py``) and
the closed-loop braking filter (``synthesis/chain/braking_filter.py``).

For ``q'' = u - q'`` braking with ``u = -a sign(v)`` (a = u_max) from ``v > 0`` gives
``v(t) = (v + a) e^{-t} - a``, at rest at ``t* = ln(1 + v / a)``, after

    d(v) = int_0^t* v(t) dt = v - a ln(1 + v / a)        (a = 1: v - ln(1 + v)).

The brakes are sampled: held for a period T, the deadbeat law ``u = -v (1 / T - 1)`` saturates
while ``|v| > v_s = a T / (1 - T)`` (exactly the bang-bang phase above) and below it shrinks v
by ``rho = e^{-T} - (1 / T - 1)(1 - e^{-T})`` per period, so the sampled stopping distance
lies in ``[d(v) - d(v_s), d(v) + v_s T / (1 - rho)]``.
"""

from __future__ import annotations

import copy
import math
from pathlib import Path

import numpy as np
import pytest

from densnav.evaluation import evaluate
from densnav_data.geometry import Box
from estimation.operators import double_integrator
from synthesis.chain import braking_filter
from synthesis.chain import build as chain_build
from synthesis.chain.braking import brakes_for, braking_cells, hard_regions, stopping_points
from synthesis.chain.braking_filter import LEVELS, STALL_MEMO, BrakingFilter, free_cells
from synthesis.chain.build import build_chain
from synthesis.chain.chain import Policy
from synthesis.chain.grid import CellGrid
from synthesis.chain.iteration import action_scores
from synthesis.chain.rates import RATE_TOL
from synthesis.chain.synthesize import synthesize_chain
from synthesis.problem import NavigationProblem
from synthesis.regions import parse_region

SUITE = Path(__file__).resolve().parents[1] / "synthesis" / "problems" / "suite"


def stopping_distance(v: np.ndarray, a: float) -> np.ndarray:
    """d(v) of the module docstring, for |v|."""
    v = np.abs(v)
    return v - a * np.log1p(v / a)


def sampled_bounds(v: np.ndarray, a: float, T: float) -> tuple[np.ndarray, np.ndarray]:
    """The bounds of the module docstring on the sampled law's stopping distance."""
    vs = a * T / (1.0 - T)
    rho = math.exp(-T) - (1.0 / T - 1.0) * (1.0 - math.exp(-T))
    d = stopping_distance(v, a)
    return d - stopping_distance(np.array(vs), a), d + vs * T / (1.0 - rho)


@pytest.fixture
def robot_1d():
    ops = double_integrator(1, damping=1.0)
    grid = CellGrid(Box((-1.0, -1.5), (1.0, 1.5)), (40, 21))
    return ops, grid


@pytest.mark.parametrize("u_max, period", [(1.0, 0.1), (0.5, 0.1), (1.0, 0.01)])
def test_braking_stops_at_the_analytic_distance(robot_1d, u_max, period):
    ops, grid = robot_1d
    brakes = brakes_for([None, 0], grid, np.zeros(2), np.array([u_max]), period)
    v = np.array([-1.5, -0.7, -0.2, 0.05, 0.3, 1.0, 1.5])
    X = np.stack([np.full(v.size, 0.2), v], axis=1)
    stop = stopping_points(ops.fields, brakes, X)
    travel = np.abs(stop[:, 0] - 0.2)
    lo, hi = sampled_bounds(v, u_max, period)
    assert np.all(np.sign(stop[:, 0] - 0.2) == np.sign(v))
    assert np.all(travel >= lo - 1e-9) and np.all(travel <= hi + 1e-9)
    assert np.all(np.abs(stop[:, 1]) <= brakes.tol[0])  # at rest
    # the bang-bang phase is exact: from 1.5 at u_max = 1 the distance is 1.5 - ln 2.5
    assert abs(stopping_distance(np.array(1.5), 1.0) - (1.5 - math.log(2.5))) < 1e-15


def test_viable_cells_are_those_whose_corners_stop_before_the_wall(robot_1d):
    """A wall at q >= 0.6: a cell is admissible iff its corner (q_hi, v_hi) brakes before it."""
    ops, grid = robot_1d
    wall = parse_region({"name": "wall", "kind": "box", "lo": [0.6, -5.0], "hi": [2.0, 5.0],
                         "gamma": 0.0}, Box((-1.0, -1.5), (1.0, 1.5)), "test", 0)
    period = 0.1
    brakes = brakes_for([None, 0], grid, np.zeros(2), np.ones(1), period)
    c = grid.centres()
    q_hi, v_hi = c[:, 0] + 0.5 * grid.h[0], c[:, 1] + 0.5 * grid.h[1]
    touching = q_hi >= 0.6
    bad = braking_cells([wall], ops.fields, grid, brakes, touching)
    lo, hi = sampled_bounds(np.maximum(v_hi, 0.0), 1.0, period)
    surely_safe = ~touching & (q_hi + hi < 0.6)
    surely_not = ~touching & (q_hi + lo > 0.6)
    assert not bad[surely_safe].any()
    assert bad[surely_not].all()
    assert not bad[touching].any()  # blocked already, not the brakes' business
    # the rule is not the diffusive chain's: cells moving at the wall from afar are admissible
    assert np.any(~bad & ~touching & (c[:, 1] > 0.5))


PILLAR = {
    "name": "pillar-small",
    "robot": "force",
    "u_max": 1.0,
    "domain": {"lo": [-1.0, -1.0, -1.5, -1.5], "hi": [1.0, 1.0, 1.5, 1.5]},
    # launched at the pillar: the robots must brake or turn
    "initial": {"kind": "uniform", "lo": [0.4, 0.5, -0.05, -0.6], "hi": [0.6, 0.6, 0.05, -0.4]},
    "objective": [{"basis": {"kind": "gaussian", "center": [0.5, -0.5, 0.0, 0.0], "scale": 2.0},
                   "weight": {"kind": "exp", "rate": 0.01}}],
    "unsafe": [{"name": "pillar", "kind": "box", "lo": [0.35, -0.15, -5.0, -5.0],
                "hi": [0.65, 0.15, 5.0, 5.0], "gamma": 0.0}],
}


@pytest.mark.slow
def test_the_force_robot_never_enters_a_hard_pillar_in_mujoco():
    p = NavigationProblem.from_dict(PILLAR)
    res = synthesize_chain(p, double_integrator(2, damping=1.0), cells=[10, 10, 11, 11])
    ctrl = res.controller
    assert ctrl.brakes is not None
    ev = evaluate(p, ctrl, n_rollouts=12, horizon=12.0, reference_rollouts=0, progress=False)
    assert ev.metrics["unsafe_entry_fraction"] == 0.0
    X = ev.rollouts.X.reshape(-1, 4)
    assert not p.unsafe[0].contains(X).any()
    # launched at it at 0.4-0.6 m/s, none is still heading for it at the end (on this coarse
    # grid some stall beside the pillar instead of going round: docs/markov-chain.md section 6)
    end = ev.rollouts.X[:, -1]
    assert np.all((end[:, 1] < -0.15) | (np.abs(end[:, 3]) < 0.05))


def test_the_filter_decides_each_robot_on_its_own_path():
    """A robot's filtered control does not depend on the other robots in the batch (a fast
    robot's chord once grew every robot's sets), and a held control whose path would enter
    the pillar is replaced."""
    p = NavigationProblem.from_dict(PILLAR)
    filt = synthesize_chain(p, double_integrator(2, damping=1.0),
                            cells=[10, 10, 11, 11]).controller.brakes
    rng = np.random.default_rng(3)
    X = np.column_stack([rng.uniform(0.2, 0.8, 24), rng.uniform(0.2, 0.8, 24),
                         rng.uniform(-0.6, 0.6, 24), rng.uniform(-1.2, 0.0, 24)])
    X[0] = [0.5, 0.2, 0.0, -1.4]  # fast, just above the pillar, heading down into it
    U = np.tile([0.0, -1.0], (24, 1))
    together = filt.filter(X, U)
    alone = np.vstack([filt.filter(X[i:i + 1], U[i:i + 1]) for i in range(24)])
    np.testing.assert_array_equal(together, alone)
    assert not filt.safe(X[:1], U[:1])[0] and together[0, 1] > -1.0
    # at rest 0.01 from the pillar's face: safe on its own, and still safe beside a robot
    # whose quarter-period chord (~0.035) is wider than that gap
    slow = np.array([[0.5, 0.16, 0.0, 0.0]])
    pair = filt.safe(np.vstack([X[:1], slow]), np.vstack([U[:1], [[0.0, 0.0]]]))
    assert filt.safe(slow, np.zeros((1, 2)))[0] and pair[1]


def test_free_cells_are_safe_by_the_full_path_check():
    """The filter's shortcut (:func:`free_cells`: every held control is safe for a period)
    agrees with the held-path check it skips, at random states and controls of the free
    cells; it covers cells far from the pillar and none touching it or the box's faces."""
    p = NavigationProblem.from_dict(PILLAR)
    filt = synthesize_chain(p, double_integrator(2, damping=1.0),
                            cells=[10, 10, 11, 11]).controller.brakes
    grid = filt.grid
    free = np.flatnonzero(filt.free)
    assert 0 < free.size < np.count_nonzero(filt.admissible)
    assert not filt.free[filt.hard].any()
    index = grid.multi_index(free)
    assert np.all((index > 0) & (index < np.asarray(grid.shape) - 1))
    rng = np.random.default_rng(5)
    cells = rng.choice(free, 400)
    X = grid.centres(cells) + rng.uniform(-0.5, 0.5, (400, 4)) * grid.h
    U = rng.choice([-1.0, 0.0, 1.0], (400, 2))  # the control box's corners and centre
    looking = copy.copy(filt)
    looking.free = np.zeros_like(filt.free)  # every row takes the held-path check
    assert looking.safe(X, U).all()
    # and the shortcut is the speed bound's: a filter with a faster model frees fewer cells
    fast = free_cells(grid, 3.0 * filt.fields, filt.admissible, filt.brakes)
    assert np.count_nonzero(fast) < free.size and not fast[~filt.free].any()


def test_greedy_scores_are_the_operators_on_a_braked_chain_with_cross_terms():
    """Policy iteration's action scores are the generator its evaluation uses: on viable cells,
    ``score(a) - score(b) = (Q_a V - Q_b V)_i`` for every pair of allowed actions. A fitted
    model's input fields have small cross terms on the positions; rates below the rate
    tolerance into non-viable cells are allowed and dropped by the operator, and once scored
    against the filled (very low) values of those cells they made policy iteration cycle on
    a noisy fit of ``force-pillar``. And the viability fixpoint iterates with brakes (it once
    stopped after one pass, leaving actions into cells that lost viability for want of
    admissible actions allowed, their rates silently reflected by the operator)."""
    p = NavigationProblem.from_dict(PILLAR)
    base = double_integrator(2, damping=1.0).fields

    def fields(X):
        F = np.array(base(X), dtype=float)
        F[:, 1:, :2] += 1e-13  # minor rates of every input on both positions, below RATE_TOL
        return F

    grid = CellGrid.from_cells(p.box, [10, 10, 11, 11])
    chain = build_chain(p, fields, grid, n_inputs=2)
    assert chain.brakes is not None
    live = chain.live_cells
    # the chain's own rule: no allowed atom of a viable cell moves mass into a non-viable one
    # (beyond the rate tolerance), also where a cell lost viability for want of actions
    tol = RATE_TOL * chain.rates.max_rate()
    A = chain.allowed.reshape(-1, *chain.action_shape)
    for j, inp in enumerate(chain.rates.inputs):
        nb = chain.neighbours[:, inp.slots]
        dead = (nb >= 0) & ~chain.live[np.maximum(nb, 0)]
        atom_ok = A.any(axis=tuple(a + 1 for a in range(chain.n_inputs) if a != j))
        into = np.where(dead[:, None, :] & atom_ok[:, :, None], inp.rates, 0.0)[live]
        assert into.max() <= tol
    rng = np.random.default_rng(0)
    V = np.full(grid.n_cells, np.nan)
    V[live] = rng.uniform(0.0, 1.0, live.size)
    S = action_scores(chain, V)
    edge = live[chain.braked_rate[live] > 0]  # viable cells beside non-viable ones
    assert edge.size > 0
    actions = [0, chain.n_actions // 2, chain.n_actions - 1]
    QV = {}
    for a in actions:
        A = chain.operator(Policy.from_indices(np.full(grid.n_cells, a), chain.n_actions))
        QV[a] = chain.discount * V[live] - A @ V[live]  # (Q_a V) on the viable cells
    pos = chain.position
    for a in actions[1:]:
        both = edge[chain.allowed[edge, a] & chain.allowed[edge, actions[0]]]
        assert both.size > 0
        want = QV[a][pos[both]] - QV[actions[0]][pos[both]]
        np.testing.assert_allclose(S[both, a] - S[both, actions[0]], want, rtol=0,
                                   atol=1e-14 * np.abs(want).max())


def test_a_chain_given_its_braking_set_skips_the_test_and_is_the_same_chain(monkeypatch):
    """A bootstrap replicate's chain takes the nominal chain's braking set (the controller's
    filter keeps the robot in the nominal admissible cells): given it, ``build_chain`` runs
    no braking test and builds the chain the test would have given."""
    p = NavigationProblem.from_dict(PILLAR)
    fields = double_integrator(2, damping=1.0).fields
    grid = CellGrid.from_cells(p.box, [10, 10, 11, 11])
    tested = build_chain(p, fields, grid, n_inputs=2)

    def no_test(*args, **kwargs):
        raise AssertionError("the braking test ran")

    monkeypatch.setattr(chain_build, "braking_cells", no_test)
    given = build_chain(p, fields, grid, n_inputs=2, braking=tested.braking)
    np.testing.assert_array_equal(given.live, tested.live)
    np.testing.assert_array_equal(given.allowed, tested.allowed)
    np.testing.assert_array_equal(given.fixed, tested.fixed)


def test_without_hard_sets_the_stall_rule_moves_resting_robots_onto_the_target():
    """A robot with inertia gets the braking filter in a sampled loop even where there is no
    hard set: from rest a period moves the positions by ``u dt^2 / 2``, below what the
    multilinear V resolves, so the lookahead holds robots at rest off the target; the stall
    rule moves them. On ``force-example2`` at 10^2 x 11^2 cells (MuJoCo, 10 rollouts, 60 s)
    the robots end within a cell of the target instead of about one and a half away, and the
    objective rises by far more than its Monte-Carlo error (~1e-3)."""
    p = NavigationProblem.from_toml(SUITE / "force-example2.toml")
    assert not hard_regions(p.unsafe)
    ctrl = synthesize_chain(p, double_integrator(2, damping=1.0), cells=[10, 10, 11, 11]
                            ).controller
    assert ctrl.brakes is not None
    bare = copy.copy(ctrl)
    bare.brakes = None  # the same chain controller and lookahead, no filter
    runs = [evaluate(p, c, n_rollouts=10, horizon=60.0, reference_rollouts=0, progress=False)
            for c in (ctrl, bare)]
    J = [ev.metrics["objective_mc"] for ev in runs]
    miss = [np.linalg.norm(ev.rollouts.X[:, -1, :2] - [0.5, -0.5], axis=1) for ev in runs]
    h = 2.0 / 10
    assert J[0] > J[1] + 0.02
    assert np.all(miss[0] < 0.5 * np.sqrt(2) * h) and np.all(miss[1] > miss[0].max())


def test_remembered_stall_searches_give_the_same_rollouts(monkeypatch):
    """The filter remembers its stall searches per state (on the suite grid a robot the search
    keeps at rest is at the same state next period: 95 % of the searches repeat): the MuJoCo
    rollouts are the same to the bit with and without the memory, and a state seen before is
    answered from it, with the control a fresh filter computes."""
    p = NavigationProblem.from_toml(SUITE / "force-example2.toml")
    seen = []
    search = BrakingFilter.search

    def recorded(self, X, brake, settle, levels=LEVELS):
        if settle:
            seen.append(X.copy())
        return search(self, X, brake, settle, levels)

    monkeypatch.setattr(BrakingFilter, "search", recorded)

    def controller():
        return synthesize_chain(p, double_integrator(2, damping=1.0),
                                cells=[10, 10, 11, 11]).controller

    runs = []
    for memo in (STALL_MEMO, 0, 3):  # 3: the memory fills and is emptied again and again
        monkeypatch.setattr(braking_filter, "STALL_MEMO", memo)
        ctrl = controller()
        ev = evaluate(p, ctrl, n_rollouts=6, horizon=60.0, reference_rollouts=0,
                      progress=False)
        runs.append((ctrl, ev.rollouts.X, ev.rollouts.U))
    for other in runs[1:]:
        np.testing.assert_array_equal(runs[0][1], other[1])
        np.testing.assert_array_equal(runs[0][2], other[2])
    monkeypatch.setattr(braking_filter, "STALL_MEMO", STALL_MEMO)
    stalled = np.concatenate(seen)
    assert stalled.shape[0] > 0
    seen.clear()
    remembered = runs[0][0](stalled)
    assert not seen  # every stalled state was answered from memory
    np.testing.assert_array_equal(remembered, controller()(stalled))
    assert seen  # a fresh filter searched them
    # a batch of remembered and new states that overflows the memory (emptied mid-call)
    monkeypatch.setattr(braking_filter, "STALL_MEMO", 2)
    small = controller()
    small(stalled[:2])
    np.testing.assert_array_equal(small(stalled[:4]), remembered[:4])
