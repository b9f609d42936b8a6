"""densnav's own methods in the benchmark suite: the chain program (:mod:`synthesis.chain`).

* ``densnav``: the chain program on the vector fields fitted from the shipped dataset (the
  product: data in, feedback out); no safety filter;
* ``densnav-model``: the same program on the analytic vector fields of the problem's robot;
* ``densnav-fine``: ``densnav`` on a grid twice as fine per axis (a measure of the grid's
  effect in closed loop, and one more start and candidate for the reference);
* ``densnav-clock``, ``densnav-clock-model``: the clock program (:mod:`synthesis.clock`,
  feedback u(x, t)) on the fitted and on the analytic vector fields. On problems only the
  clock program handles (a deadline, a moving set) ``densnav`` and ``densnav-model`` are the
  clock program too (:func:`synthesis.methods.needs_clock`).

Each row records the grid, the solver path, the chain's predicted value and the trivial upper
bound ``mass0 max b / lambda`` in its ``info``.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from densnav.benchmark.methods import data_operators, one_line
from densnav.benchmark.registry import BenchContext, MethodOutcome, register_method
from densnav_data.errors import DensnavError
from synthesis.actuation import analytic_operators
from synthesis.chain.synthesize import default_cells, synthesize_chain
from synthesis.clock.synthesize import synthesize_clock
from synthesis.methods import needs_clock


def _cells(problem: Any, ctx: BenchContext, factor: int = 1) -> int | list[int]:
    base = ctx.settings.cells or problem.synthesis.get("cells") or default_cells(problem.n_dims)
    return ([factor * int(c) for c in base] if isinstance(base, list | tuple)
            else factor * int(base))


def chain_outcome(problem: Any, operators: Any, ctx: BenchContext, method: str,
                  factor: int = 1, clock: bool = False) -> MethodOutcome:
    """The chain program (or the clock program) on ``operators`` as a row (a failure is the
    row's status)."""
    opts = ctx.options(method)
    opts.setdefault("cells", _cells(problem, ctx, factor))
    opts.setdefault("hold", ctx.settings.control_dt)
    t0 = time.perf_counter()
    clock = clock or needs_clock(problem)
    try:
        res = (synthesize_clock if clock else synthesize_chain)(problem, operators, **opts)
    except DensnavError as exc:
        return MethodOutcome(status=f"failed: {one_line(exc)}",
                             solve_seconds=time.perf_counter() - t0)
    if clock:
        return MethodOutcome(policy=res.controller, solve_seconds=res.solve_seconds,
                             objective_predicted=res.objective_predicted,
                             info={"program": "clock", **res.summary()})
    s = res.summary()
    info = {k: s[k] for k in ("cells", "solver", "objective_upper_bound", "occupation",
                              "multipliers", "notes")}
    info["objective_chain"] = res.objective_predicted
    return MethodOutcome(policy=res.controller, solve_seconds=res.solve_seconds,
                         objective_predicted=res.objective_predicted, info=info)


@register_method("densnav")
def _densnav(problem: Any, X0: np.ndarray, ctx: BenchContext) -> MethodOutcome:
    ops, why = data_operators(problem, ctx, ctx.options("densnav"))
    return MethodOutcome(status=why) if ops is None else chain_outcome(problem, ops, ctx,
                                                                         "densnav")


@register_method("densnav-model")
def _densnav_model(problem: Any, X0: np.ndarray, ctx: BenchContext) -> MethodOutcome:
    return chain_outcome(problem, analytic_operators(problem), ctx, "densnav-model")


@register_method("densnav-fine")
def _densnav_fine(problem: Any, X0: np.ndarray, ctx: BenchContext) -> MethodOutcome:
    ops, why = data_operators(problem, ctx, ctx.options("densnav-fine"))
    return MethodOutcome(status=why) if ops is None else chain_outcome(problem, ops, ctx,
                                                                         "densnav-fine", 2)


@register_method("densnav-clock")
def _densnav_clock(problem: Any, X0: np.ndarray, ctx: BenchContext) -> MethodOutcome:
    ops, why = data_operators(problem, ctx, ctx.options("densnav-clock"))
    return MethodOutcome(status=why) if ops is None else chain_outcome(
        problem, ops, ctx, "densnav-clock", clock=True)


@register_method("densnav-clock-model")
def _densnav_clock_model(problem: Any, X0: np.ndarray, ctx: BenchContext) -> MethodOutcome:
    return chain_outcome(problem, analytic_operators(problem), ctx, "densnav-clock-model",
                         clock=True)
