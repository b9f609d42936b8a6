"""The navigation benchmark suite: every method on every problem, from the same samples of delta_0.

``run_suite(problems, methods, settings)`` runs the registered methods
(:mod:`densnav.benchmark.registry`, built-ins in :mod:`densnav.benchmark.chain_methods` and
:mod:`densnav.benchmark.methods`) on the
suite's problems (``synthesis/problems/suite``), evaluates every closed-loop method on the same
initial states by one backend (:mod:`densnav.benchmark.backends`: MuJoCo or model-based RK4)
and relates each to the open-loop reference bound on the same states
(:mod:`densnav.benchmark.runner`). The table holds objective J (mean +- standard error),
J / J_reference, unsafe entry fraction, occupation against gamma, converged fraction and solve
time (:mod:`densnav.benchmark.table`); :func:`write_suite` writes it as text and JSON with
provenance, plus one figure per problem (:mod:`densnav.benchmark.output`,
:mod:`densnav.benchmark.plots`). Same seed, same table up to timings (:func:`comparable`).
"""

from densnav.benchmark.backends import Evaluation, evaluate_policy
from densnav.benchmark.chain_methods import chain_outcome
from densnav.benchmark.methods import fitted_operators, with_barrier
from densnav.benchmark.output import comparable, write_suite
from densnav.benchmark.plots import plot_problem
from densnav.benchmark.registry import (
    DEFAULT_DATASET,
    DEFAULT_METHODS,
    METHODS,
    RESTRICTED_BY_DEFAULT,
    SUITE_DIR,
    TIMING_KEYS,
    BenchContext,
    MethodOutcome,
    SuiteSettings,
    register_method,
)
from densnav.benchmark.runner import (
    SuiteResult,
    finish_problem_rows,
    initial_states,
    load_problem,
    run_suite,
    suite_problems,
)
from densnav.benchmark.table import format_table

__all__ = ["DEFAULT_DATASET", "DEFAULT_METHODS", "METHODS", "RESTRICTED_BY_DEFAULT", "SUITE_DIR",
           "TIMING_KEYS", "BenchContext", "Evaluation", "MethodOutcome", "SuiteResult",
           "SuiteSettings", "chain_outcome", "comparable", "evaluate_policy", "finish_problem_rows",
           "fitted_operators", "format_table", "initial_states", "load_problem", "plot_problem",
           "register_method", "run_suite", "suite_problems", "with_barrier", "write_suite"]
