"""Dual Perron-Frobenius generators and the weak-form matrices synthesis consumes.

For rho = c^T Psi and a test function psi_i, with zero normal flux on the boundary
(``docs/estimation.md``), ``int psi_i (A_{f_j} rho) dx = int (L_{f_j} psi_i) rho dx =
(L_j M c)_i``, so

* the weak-form matrix is ``W_j = L_j M`` (what ``GeneratorOperators.weak_form`` returns), and
* the PF generator in coefficients is ``P_j = M^{-1} L_j M`` (the M-adjoint of L_j): the density
  ``(P_j c)^T Psi`` is the Galerkin projection of ``A_{f_j} rho``.
"""

from __future__ import annotations

import numpy as np

from densnav_data.errors import DensnavError
from estimation.dictionaries import Dictionary
from estimation.quadrature import Quadrature, gram_matrix


def weak_form_matrices(generators: np.ndarray, gram: np.ndarray) -> np.ndarray:
    """``W_j = L_j M`` for generators (m+1, D, D) and the Gram matrix M (D, D)."""
    return np.einsum("jik,kl->jil", generators, gram)


def pf_generators(generators: np.ndarray, gram: np.ndarray) -> np.ndarray:
    """``P_j = M^{-1} L_j M`` (m+1, D, D)."""
    W = weak_form_matrices(generators, gram)
    D = gram.shape[0]
    sol = np.linalg.solve(gram, W.transpose(1, 0, 2).reshape(D, -1))
    return sol.reshape(D, W.shape[0], D).transpose(1, 0, 2)


class ProjectedOperators:
    """``GeneratorOperators`` from projected EDMD generators: ``W_j = L_j M``.

    Valid only on the dictionary the generators were estimated on (closure,
    ``docs/estimation.md``); asking for another dictionary raises :class:`DensnavError`.
    """

    def __init__(self, generators: np.ndarray, dictionary: Dictionary, name: str = "projected"):
        self.generators = np.asarray(generators, dtype=float)
        self.dictionary = dictionary
        self.n_dims = dictionary.n_dims
        self.n_inputs = self.generators.shape[0] - 1
        self.name = name

    def weak_form(self, dictionary: Dictionary, quad: Quadrature) -> np.ndarray:
        if dictionary.to_dict() != self.dictionary.to_dict():
            raise DensnavError(
                f"{self.name}: projected generators were estimated on {self.dictionary.spec} and "
                f"cannot be used with {dictionary.spec}; use mode='fields' (weak form by "
                "quadrature of the regressed vector fields) or synthesize on the same dictionary"
            )
        return weak_form_matrices(self.generators, gram_matrix(dictionary.eval, quad))
