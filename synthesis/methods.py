"""``synthesize``: one entry for densnav's synthesis methods.

* ``"chain"`` (default): the exact occupancy program on a Markov-chain discretisation of the
  estimated PF generator (:func:`synthesis.chain.synthesize.synthesize_chain`,
  ``docs/markov-chain.md``); its controller is a
  :class:`~synthesis.chain.controller.ChainController`;
* ``"paper"``: the paper's weak-form polynomial / RBF program, Theorem 1 and Proposition 1
  (:func:`synthesis.synthesizer.synthesize_paper`, ``docs/program.md``); its controller is a
  :class:`~synthesis.controller.DensityController`;
* ``"clock"``: the time-expanded chain program, feedback u(x, t), for time-varying weights,
  moving sets and deadlines (:func:`synthesis.clock.synthesize.synthesize_clock`,
  ``docs/clock.md``); its controller is a
  :class:`~synthesis.clock.controller.ClockChainController`.

The method is the argument, else the problem's ``[synthesis] method``, else ``"chain"``.
Options are passed on to the method's function (its keyword arguments).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from densnav_data.errors import DensnavError
from synthesis.chain.build import one_discount
from synthesis.chain.synthesize import synthesize_chain
from synthesis.clock.synthesize import synthesize_clock
from synthesis.synthesizer import synthesize_paper

#: method name -> ``synthesize(problem, operators, **options)``
SYNTHESIS_METHODS: dict[str, Callable[..., Any]] = {
    "chain": synthesize_chain,
    "paper": synthesize_paper,
    "clock": synthesize_clock,
}
DEFAULT_METHOD = "chain"


def needs_clock(problem: Any) -> bool:
    """Whether only the clock program handles ``problem`` among densnav's exact programs: a
    deadline, a moving set, or weights other than ``a exp(-lambda t)`` with one rate (given in
    time, ``table`` or ``piecewise``, of order K > 1, or with several rates)."""
    return ((problem.stabilization or {}).get("kind") == "deadline"
            or any(getattr(r, "moving", False) for r in problem.unsafe)
            or not one_discount(problem))


def method_of(problem: Any, method: str | None = None) -> str:
    """The synthesis method to use: ``method``, else the problem's, else the default."""
    name = method or (problem.synthesis or {}).get("method") or (
        "clock" if needs_clock(problem) else DEFAULT_METHOD)
    if name not in SYNTHESIS_METHODS:
        raise DensnavError(f"synthesis method {name!r} is not one of {sorted(SYNTHESIS_METHODS)}")
    return str(name)


def synthesize(problem: Any, operators: Any, *, method: str | None = None, **options: Any
               ) -> Any:
    """Synthesise a feedback for ``problem`` from ``operators`` (see the module docstring).

    Returns the method's result: ``status``, ``objective_predicted``, ``controller``,
    ``notes``, ``solve_seconds`` and ``summary()`` are common to all of them.
    """
    return SYNTHESIS_METHODS[method_of(problem, method)](problem, operators, **options)
