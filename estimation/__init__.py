"""Estimation: dictionaries, generator / discrete EDMD with control, PF duals, operator models.

The main names are importable from the package; each is loaded on first use (PEP 562), so
``import estimation`` stays cheap and submodules never import each other through it.
"""

from __future__ import annotations

from densnav_data.lazy import lazy_exports

_EXPORTS = {
    "Dictionary": "estimation.dictionaries",
    "make_dictionary": "estimation.dictionaries",
    "dictionary_from_dict": "estimation.dictionaries",
    "box_quadrature": "estimation.quadrature",
    "gram_matrix": "estimation.quadrature",
    "GeneratorOperators": "estimation.operators",
    "VectorFieldOperators": "estimation.operators",
    "ANALYTIC_MODELS": "estimation.operators",
    "analytic_model": "estimation.operators",
    "analytic_for_robot": "estimation.operators",
    "flow_operators": "estimation.operators",
    "field_error": "estimation.diagnostics",
    "coverage": "estimation.diagnostics",
    "Bootstrap": "estimation.bootstrap",
    "bootstrap_dataset": "estimation.bootstrap",
    "SufficientStatistics": "estimation.statistics",
    "GeneratorEDMD": "estimation.edmd",
    "IllConditionedWarning": "estimation.edmd",
    "finite_differences": "estimation.edmd",
    "DiscreteEDMD": "estimation.discrete",
    "pf_generators": "estimation.duality",
    "weak_form_matrices": "estimation.duality",
    "generator_error": "estimation.diagnostics",
    "fit_dask": "estimation.distributed",
    "OperatorModel": "estimation.model",
    "load_operators": "estimation.model",
}

__all__ = sorted(_EXPORTS)


__getattr__, __dir__ = lazy_exports("estimation", globals(), _EXPORTS)
