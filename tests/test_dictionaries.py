"""Shared dictionaries and quadrature: orthonormality, gradients, specs, bad specs."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import central_differences

from densnav_data.errors import DensnavError
from densnav_data.geometry import Box
from estimation.dictionaries import dictionary_from_dict, make_dictionary
from estimation.quadrature import box_quadrature, gram_matrix, project_function

BOX = Box((-1.0, 0.5), (2.0, 1.5))
SPECS = ["legendre:8", "monomial:5", "rbf:grid=4,width=0.4", "ortho:monomial:4"]


def test_legendre_gram_is_identity():
    d = make_dictionary("legendre:8", BOX)
    assert d.n_features == 45
    M = gram_matrix(d.eval, box_quadrature(BOX, 9))  # degree 16 per axis: 9 nodes exact
    assert np.abs(M - np.eye(45)).max() < 1e-12
    assert make_dictionary("legendre:16", BOX).n_features == 153


def test_quadrature_exact_degree():
    q = 5
    quad = box_quadrature(BOX, q)
    lo, hi = np.asarray(BOX.lo), np.asarray(BOX.hi)
    p = 2 * q - 1  # x^p y^p integrated exactly
    exact = np.prod((hi ** (p + 1) - lo ** (p + 1)) / (p + 1))
    got = quad.integrate(np.prod(quad.points**p, axis=1))
    assert abs(got - exact) <= 1e-12 * abs(exact)
    d = make_dictionary("legendre:3", BOX)
    # projection of a dictionary function onto the orthonormal basis is a unit vector
    c = project_function(d.eval, lambda X: d.eval(X)[:, 4], box_quadrature(BOX, 4))
    assert np.abs(c - np.eye(d.n_features)[4]).max() < 1e-12


@pytest.mark.parametrize("spec", SPECS)
def test_gradients_match_finite_differences(spec):
    d = make_dictionary(spec, BOX)
    X = BOX.sample(np.random.default_rng(1), 20)
    G = d.grad(X)
    h = 1e-6
    FD = central_differences(d.eval, X, h)
    for j in range(2):
        fd = FD[..., j]
        # central differences: truncation O(h^2 |f'''|), rounding O(eps |f| / h)
        scale = max(np.abs(G[:, :, j]).max(), np.abs(d.eval(X)).max())
        assert np.abs(fd - G[:, :, j]).max() <= 1e-7 * scale


@pytest.mark.parametrize("spec", SPECS)
def test_spec_and_dict_round_trip(spec):
    d = make_dictionary(spec, BOX)
    X = BOX.sample(np.random.default_rng(2), 7)
    again = make_dictionary(d.spec, BOX)
    from_dict = dictionary_from_dict(d.to_dict())
    assert again.spec == d.spec
    np.testing.assert_array_equal(again.eval(X), d.eval(X))
    np.testing.assert_allclose(from_dict.eval(X), d.eval(X), rtol=0, atol=1e-12)


@pytest.mark.parametrize("bad", ["legendre", "legendre:x", "chebyshev:3", "rbf:grid=3",
                                 "rbf:grid=a,width=1", "rbf:grid=3,width=0", "ortho:nope"])
def test_bad_specs_raise(bad):
    with pytest.raises(DensnavError, match="spec|rbf|width") as info:
        make_dictionary(bad, BOX)
    msg = str(info.value)
    assert bad.removeprefix("ortho:") in msg and "\n" not in msg  # names the culprit, one line


def test_dimension_mismatch_raises():
    d = make_dictionary("legendre:3", BOX)
    with pytest.raises(DensnavError, match=r"\(N, 2\)"):
        d.eval(np.zeros((4, 3)))
