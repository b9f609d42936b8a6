"""Estimation: dictionaries, generator / discrete EDMD with control, PF duals, operator models.

The main names are importable from the package. Submodules import each other directly, never
through the package.
"""

from estimation.bootstrap import Bootstrap, bootstrap_dataset
from estimation.diagnostics import coverage, field_error, generator_error
from estimation.dictionaries import Dictionary, dictionary_from_dict, make_dictionary
from estimation.discrete import DiscreteEDMD
from estimation.distributed import fit_dask
from estimation.duality import pf_generators, weak_form_matrices
from estimation.edmd import GeneratorEDMD, IllConditionedWarning
from estimation.episodes import finite_differences
from estimation.model import OperatorModel, load_operators
from estimation.operators import (
    ANALYTIC_MODELS,
    GeneratorOperators,
    VectorFieldOperators,
    analytic_model,
    flow_operators,
)
from estimation.quadrature import box_quadrature, gram_matrix
from estimation.statistics import SufficientStatistics

__all__ = ["ANALYTIC_MODELS", "Bootstrap", "Dictionary", "DiscreteEDMD", "GeneratorEDMD",
           "GeneratorOperators", "IllConditionedWarning", "OperatorModel", "SufficientStatistics",
           "VectorFieldOperators", "analytic_model", "bootstrap_dataset", "box_quadrature",
           "coverage", "dictionary_from_dict", "field_error", "finite_differences", "fit_dask",
           "flow_operators", "generator_error", "gram_matrix", "load_operators",
           "make_dictionary", "pf_generators", "weak_form_matrices"]
