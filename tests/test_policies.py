"""One policy loader: it dispatches on the artifact's declared kind through a registry."""

from __future__ import annotations

import numpy as np
import pytest

from densnav_data.artifact import write_artifact
from densnav_data.errors import DensnavError
from densnav_data.geometry import Box
from estimation.dictionaries import make_dictionary
from synthesis import policies
from synthesis.absorbing import AbsorbingSet, StabilizedController
from synthesis.chain.controller import ChainController
from synthesis.chain.grid import CellGrid
from synthesis.controller import DensityController
from synthesis.policies import load_policy, register_policy_kind, save_policy


def _controller() -> DensityController:
    d = make_dictionary("legendre:2", Box.cube(2))
    rng = np.random.default_rng(0)
    rho = np.zeros(d.n_features)
    rho[0] = 1.0
    return DensityController(d, rho, rng.normal(size=(2, d.n_features)), 1e-3, 1.0)


def test_every_policy_kind_comes_back_from_its_own_artifact(tmp_path):
    ctrl = _controller()
    nset = AbsorbingSet(np.zeros(2), 0.3, 2.0, np.ones(2))
    stab = StabilizedController(ctrl.dictionary, ctrl.rho, ctrl.rho_bar, np.ones(2), 1e-3, nset)
    grid = CellGrid.from_cells(Box.cube(2), (6, 5))
    chain = ChainController(grid, np.random.default_rng(2).uniform(-1, 1, (grid.n_cells, 2)),
                            np.ones(2))
    X = Box.cube(2).sample(np.random.default_rng(1), 50)
    for policy, name in ((ctrl, "controller.npz"), (stab, "stabilized.npz"),
                         (chain, "chain.npz")):
        back = load_policy(save_policy(policy, tmp_path / name))
        assert type(back) is type(policy)
        np.testing.assert_array_equal(back(X), policy(X))


def test_a_new_kind_registers_with_one_line(tmp_path, monkeypatch):
    monkeypatch.setattr(policies, "POLICY_KINDS", dict(policies.POLICY_KINDS))
    path = write_artifact(tmp_path / "toy.npz", "toy_controller", {"gain": 2.0},
                          {"marker": np.zeros(1)})
    with pytest.raises(DensnavError, match="'toy_controller' is not a policy"):
        load_policy(path)
    register_policy_kind("toy_controller", lambda art: (lambda X, t=None: art.header["gain"] * X))
    assert load_policy(path)(np.ones((3, 2)))[0, 0] == 2.0
    other = write_artifact(tmp_path / "model.npz", "operator_model", {}, {"marker": np.zeros(1)})
    with pytest.raises(DensnavError, match="not a policy; policy kinds"):
        load_policy(other)
