"""The operator-model artifact (kind ``"operator_model"``) and :func:`load_operators`.

An :class:`OperatorModel` holds what an estimator produced: the dictionary (exact ``to_dict``),
the generators L_j (contract convention), the Gram matrix M, the coefficients of the regressed
vector fields, the sufficient statistics (so a model can be refitted with another ridge or
merged with more data), a data summary, diagnostics and provenance.

``operators(mode)`` turns it into a ``GeneratorOperators`` for synthesis:

* ``"fields"`` (default, robust): the vector fields ``f_j,k(x) ~ fields[j, k] @ Psi(x)``
  regressed from the same statistics (for a polynomial dictionary these are the rows of L_j
  for the coordinate functions, ``a_k^T L_j``), and then the weak form on ANY synthesis
  dictionary by quadrature (``VectorFieldOperators``). Synthesis dictionaries that are not
  closed under the generator (RBFs) cannot exploit a projection error this way.
* ``"projected"``: ``W_j = L_j M``, valid only on the estimation dictionary.

A model fitted with an episode bootstrap (``densnav fit --bootstrap B``) also holds the B
replicates' field coefficients and multinomial counts (:class:`~estimation.bootstrap.Bootstrap`,
arrays ``bootstrap_*``): ``model.replicate_operators()`` gives one ``GeneratorOperators`` per
replicate for synthesis to solve the program per replicate.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from densnav_data.artifact import header_fields, read_artifact, write_artifact
from densnav_data.errors import DensnavError
from densnav_data.jsonable import jsonable
from densnav_data.provenance import provenance as make_provenance
from estimation.bootstrap import Bootstrap
from estimation.diagnostics import quadrature_nodes
from estimation.dictionaries import Dictionary, dictionary_from_dict
from estimation.discrete import DiscreteEDMD
from estimation.duality import ProjectedOperators, pf_generators, weak_form_matrices
from estimation.edmd import GeneratorEDMD
from estimation.operators import GeneratorOperators, VectorFieldOperators, analytic_model
from estimation.quadrature import box_quadrature, gram_matrix
from estimation.statistics import SufficientStatistics

__all__ = ["KIND", "MODES", "OperatorModel", "jsonable", "load_operators"]

KIND = "operator_model"
MODES = ("fields", "projected")


class OperatorModel:
    """Estimated generators with their dictionary, ready for synthesis.

    Parameters
    ----------
    dictionary
        Estimation dictionary.
    generators
        (m+1, D, D) L_0..L_m.
    fields
        (m+1, n, D) vector-field coefficients (``f_j,k ~ fields[j, k] @ Psi``).
    gram
        (D, D) M = int Psi Psi^T (computed by quadrature when None).
    statistics
        Optional sufficient statistics.
    data, diagnostics, settings
        JSON-able summaries recorded in the header.
    bootstrap
        Optional episode-bootstrap replicates (:class:`~estimation.bootstrap.Bootstrap`).
    """

    def __init__(
        self,
        dictionary: Dictionary,
        generators: np.ndarray,
        fields: np.ndarray,
        gram: np.ndarray | None = None,
        statistics: SufficientStatistics | None = None,
        data: dict[str, Any] | None = None,
        diagnostics: dict[str, Any] | None = None,
        settings: dict[str, Any] | None = None,
        provenance: dict[str, Any] | None = None,
        path: str | None = None,
        bootstrap: Bootstrap | None = None,
    ) -> None:
        self.dictionary = dictionary
        self.generators_ = np.asarray(generators, dtype=float)
        self.fields_ = np.asarray(fields, dtype=float)
        if gram is None:
            quad = box_quadrature(dictionary.box, quadrature_nodes(dictionary))
            gram = gram_matrix(dictionary.eval, quad)
        self.gram_ = np.asarray(gram, dtype=float)
        self.statistics = statistics
        self.data = dict(data or {})
        self.diagnostics = dict(diagnostics or {})
        self.settings = dict(settings or {})
        self.provenance = provenance or make_provenance(**self.settings)
        self.path = path
        self.bootstrap = bootstrap
        D = dictionary.n_features
        if self.generators_.ndim != 3 or self.generators_.shape[1:] != (D, D):
            raise DensnavError(
                f"operator model: generators shape {self.generators_.shape} != (m+1, {D}, {D})"
            )

    @classmethod
    def from_estimator(
        cls,
        estimator: GeneratorEDMD | DiscreteEDMD,
        data: dict[str, Any] | None = None,
        diagnostics: dict[str, Any] | None = None,
        settings: dict[str, Any] | None = None,
    ) -> OperatorModel:
        """Wrap a fitted GeneratorEDMD / DiscreteEDMD."""
        return cls(estimator.dictionary_, estimator.generators_, estimator.fields_,
                   statistics=getattr(estimator, "statistics_", None), data=data,
                   diagnostics=diagnostics, settings=settings)

    @property
    def n_dims(self) -> int:
        return self.dictionary.n_dims

    @property
    def n_inputs(self) -> int:
        return self.generators_.shape[0] - 1

    @property
    def pf_generators_(self) -> np.ndarray:
        """P_j = M^{-1} L_j M."""
        return pf_generators(self.generators_, self.gram_)

    @property
    def weak_form_(self) -> np.ndarray:
        """L_j M on the estimation dictionary."""
        return weak_form_matrices(self.generators_, self.gram_)

    def fields(self, X: np.ndarray) -> np.ndarray:
        """Regressed vector fields (N, m+1, n) at the rows of X."""
        return np.einsum("jkd,nd->njk", self.fields_, self.dictionary.eval(X), optimize=True)

    def operators(self, mode: str = "fields") -> GeneratorOperators:
        """A ``GeneratorOperators`` for synthesis (see the module docstring)."""
        name = f"operator_model:{self.path or self.dictionary.spec}"
        if mode == "fields":
            return VectorFieldOperators(
                self.fields, self.n_dims, self.n_inputs, name=f"{name}:fields"
            )
        if mode == "projected":
            return ProjectedOperators(self.generators_, self.dictionary, name=f"{name}:projected")
        raise DensnavError(f"operator model: mode must be one of {MODES}, got {mode!r}")

    def replicate_operators(self) -> list[GeneratorOperators]:
        """One fields-mode ``GeneratorOperators`` per bootstrap replicate.

        Raises
        ------
        DensnavError
            The model was fitted without ``--bootstrap``.
        """
        if self.bootstrap is None:
            raise DensnavError(
                f"operator model {self.path or self.dictionary.spec}: has no bootstrap "
                "replicates (fit with --bootstrap B)"
            )
        return [self.bootstrap.operators(b) for b in range(self.bootstrap.n_replicates)]

    # -- persistence -------------------------------------------------------------------------
    def save(self, path: str | os.PathLike, overwrite: bool = True) -> str:
        """Write the artifact (``.npz``); returns the path."""
        arrays = {"generators": self.generators_, "fields": self.fields_, "gram": self.gram_}
        if self.statistics is not None:
            arrays |= self.statistics.to_arrays()
        if self.bootstrap is not None:
            arrays |= self.bootstrap.to_arrays()
        header = {
            "dictionary": self.dictionary.to_dict(),
            "dictionary_spec": self.dictionary.spec,
            "n_dims": self.n_dims,
            "n_inputs": self.n_inputs,
            "n_features": self.dictionary.n_features,
            "convention": "L_j[i,k]: (grad psi_i . f_j) ~ sum_k L_j[i,k] psi_k; W_j = L_j M",
            "data": jsonable(self.data, "string"),
            "diagnostics": jsonable(self.diagnostics, "string"),
            "settings": jsonable(self.settings, "string"),
            "provenance": jsonable(self.provenance, "string"),
            "bootstrap": None if self.bootstrap is None else jsonable(
                {"replicates": self.bootstrap.n_replicates, "seed": self.bootstrap.seed,
                 "episodes": int(self.bootstrap.counts.shape[1]),
                 "arrays": "bootstrap_fields (B, m+1, n, D), bootstrap_counts (B, E), "
                           "bootstrap_episodes (E,), bootstrap_seed"}, "string"),
        }
        out = write_artifact(path, KIND, header, arrays, overwrite=overwrite)
        self.path = str(out)
        return str(out)

    @classmethod
    def load(cls, path: str | os.PathLike) -> OperatorModel:
        """Read an operator-model artifact."""
        art = read_artifact(path, KIND)
        with header_fields(path, KIND):
            return cls._from_artifact(art, path)

    @classmethod
    def _from_artifact(cls, art: Any, path: str | os.PathLike) -> OperatorModel:
        h = art.header
        try:
            dictionary = dictionary_from_dict(h["dictionary"])
        except KeyError as exc:
            raise DensnavError(f"{path}: operator model header lacks {exc}") from exc
        for key in ("data", "diagnostics", "settings", "provenance"):
            if not isinstance(h.get(key) or {}, dict):
                raise DensnavError(f"{path}: operator model header field {key!r} must be an "
                                   f"object, got {type(h[key]).__name__}")
        stats = None
        if "stats_G" in art.arrays:
            stats = SufficientStatistics.from_arrays(art.arrays)
        boot = None
        if "bootstrap_fields" in art.arrays:
            boot = Bootstrap.from_arrays(dictionary, art.arrays)
        return cls(dictionary, art.array("generators"), art.array("fields"), art.array("gram"),
                   statistics=stats, data=h.get("data"), diagnostics=h.get("diagnostics"),
                   settings=h.get("settings"), provenance=h.get("provenance"), path=str(path),
                   bootstrap=boot)


def load_operators(model: str, mode: str = "fields") -> GeneratorOperators:
    """Operators from an analytic model (``'analytic:single-integrator'``,
    ``'analytic:double-integrator'``, ``'analytic:flow-vortex'``, ``'analytic:flow-SPEC'``; see
    :func:`estimation.operators.analytic_model`) or from an operator-model file (``mode``
    ``"fields"`` or ``"projected"``)."""
    if model.startswith("analytic:"):
        return analytic_model(model)
    return OperatorModel.load(model).operators(mode)
