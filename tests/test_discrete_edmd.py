"""Discrete bilinear EDMD and the generators derived from it."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import write_dataset, zoh_single_integrator

from densnav_data.dataset import TrajectoryDataset
from densnav_data.errors import DensnavError
from densnav_data.geometry import Box
from estimation.diagnostics import analytic_generators, generator_error
from estimation.dictionaries import make_dictionary
from estimation.discrete import DiscreteEDMD
from estimation.operators import single_integrator

BOX = Box.cube(2)


def _pairs(rng, N, dt):
    """N independent one-step episodes of x' = u (x uniform, u i.i.d. uniform)."""
    X0 = BOX.sample(rng, N)
    U = rng.uniform(-1, 1, (N, 2))
    X = np.empty((2 * N, 2))
    UU = np.zeros((2 * N, 2))
    X[0::2], X[1::2], UU[1::2] = X0, X0 + dt * U, U
    return X, UU, np.arange(2, 2 * N + 1, 2)


@pytest.mark.parametrize("generator", ["first_order", "second_order"])
def test_affine_dictionary_is_exact(generator):
    """On degree-1 functions L(u)^2 = 0, so K(u) = I + dt L(u) exactly."""
    X, U, ends = _pairs(np.random.default_rng(0), 500, 0.05)
    d = make_dictionary("legendre:1", BOX)
    est = DiscreteEDMD(d, generator=generator).fit(X, U, dt=0.05, episode_ends=ends)
    assert generator_error(est.generators_, d, "analytic:single-integrator")["max"] <= 1e-10
    assert est.koopman_.shape == (3, 3, 3)


def test_second_order_removes_spurious_drift():
    """First order leaves the drift dt/2 sum_ij S_ij L_i L_j (S = E[u u^T] = I/3): predicted to
    the percent; the second-order inversion removes it."""
    dt = 0.04
    X, U, ends = _pairs(np.random.default_rng(1), 20000, dt)
    d = make_dictionary("legendre:3", BOX)
    Lt = analytic_generators(single_integrator(), d)
    ref = np.mean([np.linalg.norm(Lt[j]) for j in (1, 2)])
    predicted = dt / 2 * np.linalg.norm((Lt[1] @ Lt[1] + Lt[2] @ Lt[2]) / 3) / ref
    first = DiscreteEDMD(d, generator="first_order").fit(X, U, dt=dt, episode_ends=ends)
    second = DiscreteEDMD(d).fit(X, U, dt=dt, episode_ends=ends)
    e1 = generator_error(first.generators_, d, "analytic:single-integrator")["per_operator"]
    e2 = generator_error(second.generators_, d, "analytic:single-integrator")["per_operator"]
    assert abs(e1[0] - predicted) <= 0.05 * predicted
    assert e2[0] <= 0.1 * predicted
    assert max(e2[1:]) <= 0.1 * predicted  # input generators unaffected at this order


def test_dataset_fit_matches_arrays(tmp_path):
    rng = np.random.default_rng(2)
    X, U, _, ends = zoh_single_integrator(rng, 30, 50, 0.02)
    path = write_dataset(tmp_path / "d.zarr", X, U, None, ends, 0.02, chunk_rows=400)

    d = make_dictionary("legendre:3", BOX)
    a = DiscreteEDMD(d).fit(X, U, dt=0.02, episode_ends=ends)
    b = DiscreteEDMD("legendre:3").fit_dataset(TrajectoryDataset.open(path))
    assert b.n_samples_ == a.n_samples_ == 30 * 49
    np.testing.assert_allclose(b.generators_, a.generators_, rtol=0,
                               atol=1e-10 * np.abs(a.generators_).max())
    c = DiscreteEDMD(d, fit_drift=False).fit(X, U, dt=0.02, episode_ends=ends)
    assert np.all(c.generators_[0] == 0)


def test_discrete_bad_input():
    d = make_dictionary("legendre:2", BOX)
    X = np.zeros((5, 2))
    with pytest.raises(DensnavError, match="episodes too short"):
        DiscreteEDMD(d).fit(X, np.zeros((5, 2)), dt=0.1, episode_ends=np.arange(1, 6))
    with pytest.raises(DensnavError, match="generator must be"):
        X, U, ends = _pairs(np.random.default_rng(3), 100, 0.1)
        DiscreteEDMD(d, generator="logm").fit(X, U, dt=0.1, episode_ends=ends)


def test_discrete_bad_input_names_the_culprit():
    d = make_dictionary("legendre:2", BOX)
    X, U, ends = _pairs(np.random.default_rng(4), 100, 0.1)
    with pytest.raises(DensnavError, match=r"u must be \(N, m\) with N = 200, got shape \(200,\)"):
        DiscreteEDMD(d).fit(X, U[:, 0], dt=0.1, episode_ends=ends)
    for dt in (0.0, -0.1, float("nan")):
        with pytest.raises(DensnavError, match="dt must be a finite number > 0"):
            DiscreteEDMD(d).fit(X, U, dt=dt, episode_ends=ends)
    bad = X.copy()
    bad[7, 0] = np.inf
    with pytest.raises(DensnavError, match="x holds NaN or Inf.*row 7"):
        DiscreteEDMD(d).fit(bad, U, dt=0.1, episode_ends=ends)
    est = DiscreteEDMD(d).fit(X, U, dt=0.1, episode_ends=ends)
    with pytest.raises(DensnavError, match="u has 1 columns, earlier data had 2"):
        est.partial_fit(X, U[:, :1], dt=0.1, episode_ends=ends)
    with pytest.raises(DensnavError, match="3 columns but dictionary legendre:2 is 2-dimensional"):
        DiscreteEDMD(d).fit(np.zeros((200, 3)), U, dt=0.1, episode_ends=ends)
