"""Synthesis: navigation problems, densnav's programs, solvers and the recovered feedback.

``synthesize(problem, operators, method=None, **options)`` (:mod:`synthesis.methods`) runs the
default ``"chain"`` method, the exact occupancy program on a Markov-chain discretisation of the
PF generator (:mod:`synthesis.chain`, ``docs/markov-chain.md``), or the paper's weak-form
program (``"paper"``, :func:`synthesis.synthesizer.synthesize_paper`, ``docs/program.md``).
"""

from synthesis.chain.controller import ChainController
from synthesis.chain.synthesize import ChainResult, synthesize_chain
from synthesis.controller import DensityController
from synthesis.methods import SYNTHESIS_METHODS, synthesize
from synthesis.problem import NavigationProblem
from synthesis.synthesizer import SynthesisResult, synthesize_paper

__all__ = ["SYNTHESIS_METHODS", "ChainController", "ChainResult", "DensityController",
           "NavigationProblem", "SynthesisResult", "synthesize", "synthesize_chain",
           "synthesize_paper"]
