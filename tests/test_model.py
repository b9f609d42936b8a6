"""Operator-model artifact, operators(mode), load_operators."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import uniform_samples

import estimation
import estimation.edmd
import estimation.model
from densnav_data.errors import DensnavError
from densnav_data.geometry import Box
from estimation.dictionaries import make_dictionary
from estimation.edmd import GeneratorEDMD
from estimation.model import OperatorModel, load_operators
from estimation.operators import VectorFieldOperators, single_integrator
from estimation.quadrature import box_quadrature

BOX = Box.cube(2)


@pytest.fixture(scope="module")
def model():
    rng = np.random.default_rng(0)
    X, U = uniform_samples(rng, 3000)
    est = GeneratorEDMD(make_dictionary("legendre:4", BOX)).fit(X, U, U)
    return OperatorModel.from_estimator(est, data={"n_samples": 3000}, diagnostics={"x": 1.0},
                                        settings={"ridge": 0.0})


def test_save_load_round_trip(model, tmp_path):
    path = model.save(tmp_path / "m.npz")
    back = OperatorModel.load(path)
    np.testing.assert_array_equal(back.generators_, model.generators_)
    np.testing.assert_array_equal(back.gram_, model.gram_)
    np.testing.assert_array_equal(back.fields_, model.fields_)
    np.testing.assert_array_equal(back.statistics.G, model.statistics.G)
    assert back.dictionary.to_dict() == model.dictionary.to_dict()
    assert back.data["n_samples"] == 3000 and "versions" in back.provenance
    assert np.abs(back.gram_ - np.eye(15)).max() < 1e-12  # Legendre: M = I
    with pytest.raises(DensnavError, match="already exists"):
        model.save(path, overwrite=False)


def test_operators_modes(model, tmp_path):
    quad = box_quadrature(BOX, 30)
    rbf = make_dictionary("rbf:grid=5,width=0.4", BOX)
    W_true = single_integrator().weak_form(rbf, quad)
    W_fields = model.operators("fields").weak_form(rbf, quad)  # any synthesis dictionary
    assert np.abs(W_fields - W_true).max() <= 1e-8 * np.abs(W_true).max()
    W_proj = model.operators("projected").weak_form(model.dictionary, quad)
    np.testing.assert_allclose(W_proj, model.weak_form_, rtol=0, atol=1e-12)
    with pytest.raises(DensnavError, match="mode='fields'"):
        model.operators("projected").weak_form(rbf, quad)
    with pytest.raises(DensnavError, match="mode must be"):
        model.operators("bogus")
    np.testing.assert_allclose(model.pf_generators_, model.generators_, atol=1e-10)  # M = I


def test_load_operators(model, tmp_path):
    assert isinstance(load_operators("analytic:single-integrator"), VectorFieldOperators)
    assert load_operators("analytic:double-integrator").n_dims == 4
    path = model.save(tmp_path / "m.npz")
    ops = load_operators(path)
    assert (ops.n_dims, ops.n_inputs) == (2, 2)
    with pytest.raises(DensnavError, match="unknown analytic model"):
        load_operators("analytic:unicycle")
    with pytest.raises(DensnavError, match="no such file"):
        load_operators(str(tmp_path / "missing.npz"))


def test_package_exports_resolve():
    for name in estimation.__all__:
        assert getattr(estimation, name) is not None, name
    assert estimation.GeneratorEDMD is estimation.edmd.GeneratorEDMD
    assert estimation.load_operators is estimation.model.load_operators
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        estimation.nope  # noqa: B018
