"""Estimation: dictionaries, generator / discrete EDMD with control, PF duals, operator models.

The main names are importable from the package. Submodules import each other directly, never
through the package.
"""

from estimation.diagnostics import generator_error
from estimation.dictionaries import Dictionary, dictionary_from_dict, make_dictionary
from estimation.discrete import DiscreteEDMD
from estimation.distributed import fit_dask
from estimation.duality import pf_generators, weak_form_matrices
from estimation.edmd import GeneratorEDMD, IllConditionedWarning, finite_differences
from estimation.model import OperatorModel, load_operators
from estimation.operators import ANALYTIC_MODELS, GeneratorOperators, VectorFieldOperators
from estimation.quadrature import box_quadrature, gram_matrix
from estimation.statistics import SufficientStatistics

__all__ = ["ANALYTIC_MODELS", "Dictionary", "DiscreteEDMD", "GeneratorEDMD", "GeneratorOperators",
           "IllConditionedWarning", "OperatorModel", "SufficientStatistics",
           "VectorFieldOperators", "box_quadrature", "dictionary_from_dict", "finite_differences",
           "fit_dask", "generator_error", "gram_matrix", "load_operators", "make_dictionary",
           "pf_generators", "weak_form_matrices"]
