"""Synthesis: navigation problems, the paper's convex program, solvers and the recovered feedback.

``synthesize(problem, operators, dictionary=None, solver="highs", **options)`` builds the weak-form
program of Theorem 1 (:mod:`synthesis.program`), solves it (:func:`synthesis.solve.solve`) and
returns a :class:`~synthesis.synthesizer.SynthesisResult` whose ``controller`` is a
:class:`~synthesis.controller.DensityController`.
"""

from synthesis.controller import DensityController
from synthesis.problem import NavigationProblem
from synthesis.synthesizer import SynthesisResult, synthesize

__all__ = ["DensityController", "NavigationProblem", "SynthesisResult", "synthesize"]
