"""Concentrated (multi-resolution RBF) dictionaries: structure, round trip, and the optimality
ratio J_achieved / J_reference >= 0.95 on Example 2 (wide and narrow delta_0), data-driven."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from densnav_data.dataset import TrajectoryDataset
from estimation.adaptive import objective_peaks, refined_points, refined_quadrature
from estimation.dictionaries import OrthonormalDictionary, dictionary_from_dict
from estimation.edmd import GeneratorEDMD
from estimation.model import OperatorModel
from estimation.quadrature import box_quadrature, gram_matrix
from estimation.rbf import multiresolution_rbf, parse_mrrbf_spec
from synthesis.concentration import concentrated_dictionary, synthesize_concentrated
from synthesis.problem import NavigationProblem
from synthesis.reference import reference_objective
from synthesis.rollout import monte_carlo_objective

ROOT = Path(__file__).resolve().parents[1]
SUITE = ROOT / "synthesis" / "problems" / "suite"


def _problem(name: str) -> NavigationProblem:
    return NavigationProblem.from_toml(SUITE / f"{name}.toml")


@pytest.fixture(scope="module")
def operators():
    """Operators from the shipped MuJoCo dataset (vector fields regressed in legendre:4)."""

    ds = TrajectoryDataset.open(ROOT / "datasets" / "velocity-robot.zarr")
    est = GeneratorEDMD("legendre:4").fit_dataset(ds)
    return OperatorModel.from_estimator(est).operators("fields")


def test_peaks_and_levels() -> None:
    p = _problem("example2-wide")
    integrated = lambda X: p.terms[0].basis(X)  # noqa: E731
    peak = objective_peaks(integrated, p.box)
    np.testing.assert_allclose(peak[0], [0.5, -0.5], atol=2.0 / 80 / 20 + 1e-12)
    d = concentrated_dictionary(p, orthonormal=False)
    # coarse 10 x 10 grid + two 3 x 3 patches + constant
    assert d.n_features == 1 + 100 + 9 + 9
    assert np.isclose(d.widths.min(), 0.05)
    fine = d.centers[d.widths == 0.05]
    assert np.max(np.abs(fine - [0.5, -0.5])) <= 0.05 + 1e-12


def test_round_trip_and_orthonormality() -> None:
    p = _problem("example2-narrow")
    d = concentrated_dictionary(p)
    assert isinstance(d, OrthonormalDictionary)
    back = dictionary_from_dict(d.to_dict())
    X = p.box.sample(np.random.default_rng(1), 50)
    np.testing.assert_allclose(back.eval(X), d.eval(X), rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(back.grad(X), d.grad(X), rtol=1e-9, atol=1e-8)
    # the spec string parses back too (for make_dictionary, see the notes)
    again = parse_mrrbf_spec(d.base.spec, p.box)
    np.testing.assert_allclose(again.eval(X), d.base.eval(X), rtol=1e-12)
    # the Gram matrix on an independent fine rule is the identity (to quadrature accuracy)
    q = refined_quadrature(p.box, np.array([[0.5, -0.5]]), finest=0.05)
    M = gram_matrix(d.eval, q)
    assert np.max(np.abs(M - np.eye(d.n_features))) < 1e-3


def test_finest_function_captures_the_peak() -> None:
    """For b = exp(-2|x - c|^2), a Gaussian of std sigma at c captures
    int b psi / int psi = 1 / (1 + 4 sigma^2) (2-D); sigma = 0.05 gives 0.990."""
    p = _problem("example2-wide")
    d = multiresolution_rbf(p.box, np.array([[0.5, -0.5]]), levels=(0.05,), half=0)
    k = 1 + int(np.flatnonzero(d.widths == 0.05)[0])
    q = refined_quadrature(p.box, np.array([[0.5, -0.5]]), finest=0.05)
    psi = d.eval(q.points)[:, k]
    ratio = q.integrate(p.terms[0].basis(q.points) * psi) / q.integrate(psi)
    assert ratio == pytest.approx(1.0 / (1.0 + 4 * 0.05**2), rel=1e-6)
    # and the refined points resolve it: spacing <= width / 2 around the narrow centres
    P = refined_points(p.box, d)
    near = P[np.max(np.abs(P - [0.5, -0.5]), axis=1) < 0.1]
    steps = np.diff(np.unique(np.round(near[:, 0], 9)))
    assert steps.max() <= 0.05 / 2 + 1e-9


def test_refined_quadrature_is_exact_for_smooth_functions() -> None:
    p = _problem("example2-wide")
    q = refined_quadrature(p.box, np.array([[0.5, -0.5]]), finest=0.05)
    ref = box_quadrature(p.box, 200)
    f = lambda X: np.exp(-50 * np.sum((X - [0.5, -0.5]) ** 2, axis=1)) + X[:, 0] ** 4  # noqa: E731
    assert q.integrate(f(q.points)) == pytest.approx(ref.integrate(f(ref.points)), rel=1e-10)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["example2-wide", "example2-narrow"])
def test_optimality_ratio_data_driven(name: str, operators) -> None:
    """J_achieved / J_reference >= 0.95 with the concentrated dictionary, operators from the
    shipped dataset. J_achieved: RK4 Monte Carlo from 200 draws of delta_0 over T = 500
    (the parked mass creeps at |u| ~ 2e-3, so a short horizon with a frozen-state tail would
    overstate J by ~2 %; beyond T = 500 the tail is at most e^{-5} of the parking value)."""

    p = _problem(name)
    res = synthesize_concentrated(p, operators)
    X0 = p.initial.sample(np.random.default_rng(0), 200)
    mc = monte_carlo_objective(p, res.controller, X0, dt=0.25, horizon=500.0,
                               fields_fn=operators.fields)
    assert mc.finite and mc.max_abs_u <= 1.0 + 1e-12
    ref = reference_objective(p, X0) * p.initial.mass
    ratio = mc.mean / ref.mean()
    assert ratio - mc.tail_bound / ref.mean() >= 0.95, (ratio, mc.mean, ref.mean())
    assert ratio <= 1.0 + 3 * mc.stderr / ref.mean()
    # the program's prediction is honest (within 3 %)
    assert abs(res.objective_predicted - mc.mean) <= 0.03 * res.objective_predicted
