"""Dual PF generators P = M^-1 L M and the weak form L M."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import uniform_samples

from densnav_data.errors import DensnavError
from densnav_data.geometry import Box
from estimation.dictionaries import make_dictionary
from estimation.duality import ProjectedOperators, pf_generators, weak_form_matrices
from estimation.edmd import GeneratorEDMD
from estimation.operators import single_integrator
from estimation.quadrature import box_quadrature, gram_matrix

BOX = Box((-1.0, -0.5), (1.0, 1.5))


@pytest.mark.parametrize("spec", ["monomial:6", "legendre:6"])
def test_duality_identity(spec):
    """int (L_j psi . a) rho_c = int (a . Psi) (P_j rho_c) for random a, c (quadrature)."""
    rng = np.random.default_rng(0)
    X, U = uniform_samples(rng, 3000, BOX)
    A = np.array([[-0.4, 0.7], [-0.6, -0.2]])
    d = make_dictionary(spec, BOX)
    L = GeneratorEDMD(d).fit(X, U, X @ A.T + U + 0.3 * X**2).generators_  # any estimate
    quad = box_quadrature(BOX, 8)  # integrands of degree <= 12 per axis: exact
    M = gram_matrix(d.eval, quad)
    P = pf_generators(L, M)
    Psi = d.eval(quad.points)
    for j in range(3):
        a, c = rng.normal(size=d.n_features), rng.normal(size=d.n_features)
        lhs = quad.integrate((Psi @ L[j].T @ a) * (Psi @ c))
        rhs = quad.integrate((Psi @ a) * (Psi @ (P[j] @ c)))
        scale = quad.integrate(np.abs(Psi @ L[j].T @ a) * np.abs(Psi @ c))
        assert abs(lhs - rhs) <= 1e-10 * scale


def test_weak_form_equals_analytic_on_exact_fit():
    rng = np.random.default_rng(1)
    X, U = uniform_samples(rng, 3000, BOX)
    d = make_dictionary("monomial:5", BOX)
    L = GeneratorEDMD(d).fit(X, U, U).generators_
    quad = box_quadrature(BOX, 7)
    W = weak_form_matrices(L, gram_matrix(d.eval, quad))
    W_true = single_integrator().weak_form(d, quad)
    assert np.abs(W - W_true).max() <= 1e-8 * np.abs(W_true).max()
    ops = ProjectedOperators(L, d)
    np.testing.assert_allclose(ops.weak_form(d, quad), W, rtol=0, atol=1e-12 * np.abs(W).max())
    with pytest.raises(DensnavError, match="cannot be used with legendre:5"):
        ops.weak_form(make_dictionary("legendre:5", BOX), quad)
