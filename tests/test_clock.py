"""The clock program: time-expanded chain, deadlines, moving sets, the u(x, t) controller."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from densnav.cli import main
from densnav.evaluation import evaluate
from densnav_data.errors import DensnavError
from synthesis.actuation import analytic_operators
from synthesis.baselines import make_baseline
from synthesis.chain.synthesize import synthesize_chain
from synthesis.clock.deadline import BISECTIONS
from synthesis.clock.synthesize import synthesize_clock
from synthesis.methods import method_of
from synthesis.policies import load_policy
from synthesis.problem import NavigationProblem

SUITE = Path(__file__).resolve().parent.parent / "synthesis" / "problems" / "suite"


def suite(name: str, **changes) -> NavigationProblem:
    p = NavigationProblem.from_toml(SUITE / f"{name}.toml")
    if not changes:
        return p
    spec = p.to_dict()
    for key, value in changes.items():
        spec[key] = value
    return NavigationProblem.from_dict(spec)


def test_time_expanded_value_is_the_stationary_value_as_the_steps_refine():
    # a stationary problem (one weight exp(-lambda t)): the clock's value at t = 0 with the
    # stationary tail after T is the stationary chain's value up to the time step's error,
    # O(lambda delta) relative, which halves with the step
    p = suite("example2-narrow")
    ops = analytic_operators(p)
    stationary = synthesize_chain(p, ops, cells=24, hold=0.0).objective_predicted
    lam = 0.01
    errors = []
    for substeps in (1, 2, 4):
        res = synthesize_clock(p, ops, cells=24, horizon=20.0, substeps=substeps)
        errors.append(abs(res.objective_predicted - stationary) / stationary)
        assert errors[-1] <= lam * res.report["delta"]
    assert errors[2] < errors[1] < errors[0]


def test_deadline_holds_in_the_chain_and_costs_objective():
    st = {"kind": "deadline", "time": 4.0, "radius": 0.1}
    p = suite("example2-narrow", stabilization=st)
    ops = analytic_operators(p)
    free = synthesize_clock(suite("example2-narrow"), ops, cells=32, horizon=4.0)
    res = synthesize_clock(p, ops, cells=32)
    assert method_of(p) == "clock"
    assert res.report["chain_outside_fraction"] <= 1e-6
    assert res.objective_predicted < free.objective_predicted
    # the cost of the deadline against the stationary chain program without it (same grid)
    assert res.report["objective_without_deadline"] > res.objective_predicted
    assert 0 < res.report["deadline_cost_relative"] < 1
    # the time it needs: from the far corner of delta_0's support (0.8, 0.8) - h/2 to the ball
    assert 0.5 < res.report["minimum_travel_time"] < 1.0


def test_deadline_fraction_is_met_by_the_multiplier_and_prices_between_hard_and_free():
    # fraction < 1: the smallest multiplier found by bisection (one sweep per evaluation)
    # leaves at most 1 - fraction of the mass outside the ball at T_c; relaxing the deadline
    # raises the objective, which stays below the program's without the deadline
    st = {"kind": "deadline", "time": 4.0, "radius": 0.1}
    ops = analytic_operators(suite("example2-narrow"))
    hard = synthesize_clock(suite("example2-narrow", stabilization=st), ops, cells=32)
    soft = synthesize_clock(suite("example2-narrow", stabilization=dict(st, fraction=0.9)),
                            ops, cells=32)
    outside = soft.report["chain_outside_fraction"]
    # measured: hard 2.16030 (outside 7e-7), fraction 0.9: 2.18126 (outside 0.0986,
    # mu 0.376, 22 sweeps), without the deadline 5.60143
    assert outside <= 0.1
    assert outside > 100 * hard.report["chain_outside_fraction"]  # the fraction is used
    assert (hard.objective_predicted < soft.objective_predicted
            < soft.report["objective_without_deadline"])
    assert soft.report["deadline_sweeps"] <= 2 + BISECTIONS
    # the LP optimum at the jump (the two bracketing policies mixed to exactly 0.1 outside,
    # measured 2.18129 at share 0.179) is at least the feasible policy's value, and below the
    # value without the deadline
    mixed = soft.report["objective_mixture"]
    assert 0 < soft.report["mixture_share"] < 1
    assert soft.objective_predicted <= mixed < soft.report["objective_without_deadline"]


def test_a_deadline_shorter_than_the_travel_time_is_refused_with_that_time():
    p = suite("example2-narrow", stabilization={"kind": "deadline", "time": 0.2,
                                                "radius": 0.1})
    with pytest.raises(DensnavError, match=r"shorter than the minimum travel time 0\.\d+ s"):
        synthesize_clock(p, analytic_operators(p), cells=32)


def test_moving_region_positions_and_entries_at_time():
    p = suite("moving-disk")
    disk = p.unsafe[0]
    assert disk.moving and disk.motion.speed() == pytest.approx(1.0)
    X = np.array([[0.0, 0.0], [0.0, 0.6]])
    assert disk.contains_at(X, 0.6).tolist() == [True, False]
    assert disk.contains_at(X, 0.0).tolist() == [False, True]
    spec = p.to_dict()
    spec["unsafe"] = [dict(spec["unsafe"][0])]
    del spec["unsafe"][0]["velocity"]
    spec["unsafe"][0]["path"] = {"times": [0.0, 1.0, 2.0],
                                 "points": [[0.0, 0.6], [0.0, 0.0], [0.5, 0.0]]}
    q = NavigationProblem.from_dict(spec)
    assert np.allclose(q.unsafe[0].offset([0.5, 1.5, 9.0]),
                       [[0.0, -0.3], [0.25, -0.6], [0.5, -0.6]])
    with pytest.raises(DensnavError, match="moves; the stationary chain"):
        synthesize_chain(p, analytic_operators(p), cells=16)


@pytest.mark.slow
def test_moving_hard_set_is_never_entered_in_mujoco(tmp_path):
    p = suite("moving-disk")
    res = synthesize_clock(p, analytic_operators(p), cells=32)
    assert res.report["chain_moving_occupation"] <= 1e-9
    path = res.controller.save(tmp_path / "clock.npz")
    ctl = load_policy(path)
    X = np.array([[-0.5, 0.1], [0.3, -0.2]])
    for t in (0.0, 0.55, 3.0, 25.0):
        assert np.array_equal(ctl(X, t), res.controller(X, t))
    ev = evaluate(p, ctl, n_rollouts=40, horizon=4.0, progress=False, reference_rollouts=0)
    assert ev.metrics["unsafe_entry_fraction"] == 0.0
    # the recording draws the set where it is at each frame, the figure reads the clock
    paths = ev.save(tmp_path / "run")
    assert paths["recording"].stat().st_size > 0 and paths["figure"].exists()


@pytest.mark.slow
def test_deadline_holds_in_mujoco_rollouts():
    st = {"kind": "deadline", "time": 4.0, "radius": 0.1}
    p = suite("example2-narrow", stabilization=st)
    res = synthesize_clock(p, analytic_operators(p), cells=32)
    ev = evaluate(p, res.controller, n_rollouts=100, horizon=6.0, progress=False,
                  reference_rollouts=0)
    assert ev.metrics["deadline_fraction"] >= 0.99
    assert ev.metrics["converged_fraction"] >= 0.99


def _with_weight(weight: dict) -> NavigationProblem:
    spec = suite("example2-narrow").to_dict()
    spec["objective"] = [dict(spec["objective"][0], weight=weight)]
    return NavigationProblem.from_dict(spec)


def test_table_and_piecewise_weights_follow_the_weight_they_sample():
    exp = {"kind": "exp", "rate": 0.01}
    ops = analytic_operators(_with_weight(exp))
    ref = synthesize_clock(_with_weight(exp), ops, cells=16, horizon=10.0).objective_predicted
    # a piecewise weight made of the same exponential twice is that exponential (same tail)
    pw = _with_weight({"kind": "piecewise", "times": [4.0], "pieces": [exp, exp]})
    assert method_of(pw) == "clock"
    assert synthesize_clock(pw, ops, cells=16, horizon=10.0).objective_predicted == (
        pytest.approx(ref, rel=1e-12))
    # a table sampling it every second: linear interpolation of exp(-0.01 t) errs by at most
    # (0.01 * 1)^2 / 8 relative; after the table, the same exponential (not a tail term, so
    # the program runs to the horizon where the tail is exp-weighted: use a long horizon)
    times = np.arange(0.0, 41.0)
    table = _with_weight({"kind": "table", "times": times.tolist(),
                          "values": np.exp(-0.01 * times).tolist(), "rate": 0.01})
    assert table.terms[0].weight.tail_integral(40.0) == pytest.approx(np.exp(-0.4) / 0.01)
    res = synthesize_clock(table, ops, cells=16, horizon=40.0)
    full = synthesize_clock(_with_weight(exp), ops, cells=16, horizon=40.0)
    dropped = res.report["dropped_tail_bound"]
    assert dropped == pytest.approx(np.exp(-0.4) / 0.01 * float(table.initial.mass), rel=0.05)
    tail_value = full.objective_predicted - res.objective_predicted
    assert 0 < tail_value < dropped
    with pytest.raises(DensnavError, match="never decays"):
        _with_weight({"kind": "table", "times": [0.0, 1.0], "values": [1.0, 1.0]})
    with pytest.raises(DensnavError, match="only the clock program"):
        synthesize_chain(table, ops, cells=16)


def test_cli_synthesizes_a_moving_set_problem_with_the_clock(tmp_path, capsys):
    out = tmp_path / "clock.npz"
    assert main(["synthesize", "--problem", str(SUITE / "moving-disk.toml"), "--model",
                 "analytic:single-integrator", "--cells", "16", "--out", str(out),
                 "--json"]) == 0
    assert '"method": "clock"' in capsys.readouterr().out
    ctl = load_policy(out)
    assert ctl.deadline is None and ctl.tail is not None
    assert ctl(np.array([[-0.6, 0.0]]), 30.0).shape == (1, 2)


@pytest.mark.slow
def test_two_targets_clock_feedback_achieves_its_prediction_and_the_clock_baseline():
    # the clock program follows the swapping weights; held at 0.1 s in MuJoCo its feedback
    # achieves the chain's prediction within the 2 % and at least the clock-reading
    # proportional baseline (sat(5 (c(t) - x)), towards the instantaneous peak); on 64 x 64
    # cells: the robot parks on a cell centre, h / sqrt(2) from a target (32 x 32 loses 0.8 %)
    p = suite("two-targets")
    res = synthesize_clock(p, analytic_operators(p), cells=64, horizon=120.0)
    X0 = p.initial.sample(np.random.default_rng(0), 40)
    ev = evaluate(p, res.controller, X0=X0, horizon=120.0, progress=False,
                  reference_rollouts=0)
    base = evaluate(p, make_baseline("proportional", p), X0=X0, horizon=120.0,
                    progress=False, reference_rollouts=0, check_problem=False)
    J, pred = ev.metrics["objective_mc"], res.objective_predicted
    assert abs(J - pred) <= 0.02 * pred
    assert J >= base.metrics["objective_mc"] - 2 * base.metrics["objective_mc_stderr"]
