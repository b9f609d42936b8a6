"""The paper's Example 1 in linear-feedback form (exact coefficient matching)."""

from __future__ import annotations

import numpy as np
import pytest

from estimation.dictionaries import total_degree_indices
from synthesis.examples import (
    OMEGA_DEFAULT,
    PAPER_H,
    Example1,
    example1,
    generator_matrix,
    is_hurwitz,
    monomial_coefficients,
)


def test_generator_matrix_is_minus_divergence():
    H = np.array([[-1.0, 2.0], [0.5, -3.0]])
    rng = np.random.default_rng(0)
    c = rng.normal(size=45)
    A = generator_matrix(H)
    X = rng.uniform(-1, 1, (30, 2))
    idx_pow = total_degree_indices(2, 8)

    def poly(coef, X):
        return np.prod(X[:, None, :] ** idx_pow[None], axis=2) @ coef

    h = 1e-6
    grad = np.stack([(poly(c, X + h * e) - poly(c, X - h * e)) / (2 * h) for e in np.eye(2)], 1)
    expect = -np.trace(H) * poly(c, X) - np.sum(grad * (X @ H.T), axis=1)
    np.testing.assert_allclose(poly(A @ c, X), expect, rtol=1e-6, atol=1e-6)


def test_coefficient_matching_is_exact_at_the_paper_H():
    ex = Example1()
    assert ex.residual(PAPER_H) < 1e-9
    assert is_hurwitz(PAPER_H)
    assert np.isfinite(ex.objective(PAPER_H))


def test_cos_density_against_the_scalar_formula():
    """H = -a I: A acts on homogeneous degree k as (k + 2) a, so rho_2 = -A/(A^2 + w^2) delta_0."""
    a, (w1, w2) = 3.0, OMEGA_DEFAULT
    ex = Example1()
    rho1, rho2, cert = ex.densities(-a * np.eye(2))
    deg = ex.idx.sum(axis=1)
    lam = (deg + 2) * a
    np.testing.assert_allclose(rho2, -lam / (lam**2 + w2**2) * ex.d0, atol=1e-12)
    np.testing.assert_allclose(rho1, w1 / (lam**2 + w1**2) * ex.d0, atol=1e-12)
    np.testing.assert_allclose(cert, -ex.d0 / lam, atol=1e-12)
    d0 = monomial_coefficients(lambda X: (1 - np.sum(X**2, 1) / 2) ** 4)
    np.testing.assert_allclose(d0, ex.d0)


@pytest.mark.slow
def test_linear_feedback_search_beats_or_matches_the_paper_H():
    r = example1(n_starts=3)
    assert r.hurwitz and r.paper_H_hurwitz
    assert np.max(np.linalg.eigvalsh(0.5 * (r.H + r.H.T))) <= -1.0 + 1e-9
    assert r.objective >= r.objective_paper_H - 1e-12
    assert r.residual < 1e-8
    assert r.summary()["omega"] == list(OMEGA_DEFAULT)
