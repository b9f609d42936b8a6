"""The built-in paper-program and baseline methods of the benchmark suite (registered in the
method registry; densnav's chain methods are in :mod:`densnav.benchmark.chain_methods`).

* ``paper``: the paper's weak-form program on operators fitted from the shipped dataset
  (``datasets/velocity-robot.zarr``; generator EDMD, see :mod:`estimation`);
* ``paper-model``: the same program on the analytic generators of the robot;
* ``paper-concentrated``: the same data-driven operators, the program on the
  multi-resolution RBF dictionary (:func:`synthesis.concentration.synthesize_concentrated`);
* ``paper-absorbing``: the same data-driven operators, stabilisation mechanism (a) of
  :mod:`synthesis.stabilization` (absorbing ball + Rantzer multiplier eps = 0.01); 2-D velocity
  robot with K = 1 single-rate objectives only (by default paper-absorbing skips problems
  with unsafe sets and paper-concentrated K > 1 weights: :data:`RESTRICTED_BY_DEFAULT`);
* ``proportional``, ``potential-field``, ``density-feedback``: :mod:`synthesis.baselines`;
* ``proportional-barrier``: the proportional baseline behind the barrier filter;
* ``reference``: the per-initial-condition open-loop optimum of :mod:`synthesis.reference`.

On problems with hard unsafe sets the paper program's controllers run behind the
control-barrier filter of :mod:`synthesis.safety` (:func:`with_barrier`): that program keeps
rho = 0 only at collocation points.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from densnav.benchmark.registry import (
    DEFAULT_DATASET,
    BenchContext,
    MethodBuilder,
    MethodOutcome,
    register_method,
)
from densnav_data.dataset import TrajectoryDataset
from densnav_data.errors import DensnavError
from estimation.edmd import GeneratorEDMD
from estimation.model import OperatorModel
from synthesis.actuation import analytic_operators
from synthesis.baselines import make_baseline
from synthesis.concentration import synthesize_concentrated
from synthesis.reference import reference_objective
from synthesis.safety import BarrierFilter
from synthesis.stabilization import DEFAULT_DICTIONARY, stabilize, synthesize_absorbing
from synthesis.synthesizer import synthesize_paper


def _synthesize(problem: Any, operators: Any, ctx: BenchContext, method: str,
                opts: dict[str, Any] | None = None) -> MethodOutcome:
    """The paper program on ``operators`` as a row (behind the barrier filter on hard sets)."""
    return with_barrier(problem, _synthesize_paper(problem, operators, ctx, method, opts))


def _synthesize_paper(problem: Any, operators: Any, ctx: BenchContext, method: str,
                      opts: dict[str, Any] | None = None) -> MethodOutcome:
    opts = ctx.options(method) if opts is None else dict(opts)
    if ctx.settings.dictionary is not None:
        opts.setdefault("dictionary", ctx.settings.dictionary)
    # report the status only: the culprit search re-solves once per constraint group (minutes on
    # the 4-D problem); `densnav synthesize` on the problem names the culprit
    opts.setdefault("diagnose", False)
    t0 = time.perf_counter()
    try:
        res = synthesize_paper(problem, operators, **opts)
    except DensnavError as exc:
        return MethodOutcome(status=f"failed: {exc}", solve_seconds=time.perf_counter() - t0)
    seconds = float(getattr(res, "build_seconds", 0.0) or 0.0) + float(
        getattr(res, "solve_seconds", 0.0) or 0.0
    )
    return MethodOutcome(
        policy=res.controller,
        solve_seconds=seconds or time.perf_counter() - t0,
        objective_predicted=float(res.objective_predicted),
        info={"status": str(res.status), "n_variables": int(getattr(res, "n_variables", 0))},
    )


@register_method("paper-model")
def _paper_model(problem: Any, X0: np.ndarray, ctx: BenchContext) -> MethodOutcome:
    return _synthesize(problem, analytic_operators(problem), ctx, "paper-model")


def fitted_operators(dataset: str, ctx: BenchContext | None = None,
                     dictionary: str = "legendre:8", fit_drift: bool = False):
    """Operators estimated from ``dataset`` by generator EDMD (cached per dataset in ``ctx``).

    Generator EDMD (:class:`estimation.edmd.GeneratorEDMD`) with logged qvel as derivatives,
    wrapped in an :class:`estimation.model.OperatorModel`, whose robust ``"fields"`` operators
    (vector fields regressed in ``dictionary``, weak form by quadrature on the synthesis
    dictionary) feed the program. ``fit_drift=False`` states the known structure of the
    velocity robot (no drift; a spurious drift is what the program exploits most:
    ``docs/estimation.md``).

    Returns ``(operators, fit_seconds, robot_name)``."""
    key = f"fitted:{dataset}:{dictionary}:{fit_drift}"
    if ctx is not None and key in ctx.cache:
        return ctx.cache[key]
    t0 = time.perf_counter()
    ds = TrajectoryDataset.open(dataset)
    est = GeneratorEDMD(dictionary, fit_drift=fit_drift, derivatives="xdot").fit_dataset(ds)
    model = OperatorModel.from_estimator(est, settings={"dataset": str(dataset),
                                                        "dictionary": dictionary,
                                                        "fit_drift": fit_drift})
    out = (model.operators("fields"), time.perf_counter() - t0, str(ds.robot_name or ""))
    if ctx is not None:
        ctx.cache[key] = out
    return out


@register_method("paper")
def _paper_data(problem: Any, X0: np.ndarray, ctx: BenchContext) -> MethodOutcome:
    opts = ctx.options("paper")
    dataset = opts.pop("dataset", ctx.settings.dataset)
    if not Path(dataset).exists():
        return MethodOutcome(status=f"n/a: dataset {dataset} not found")
    fit_kw = {k: opts.pop(k) for k in ("fit_dictionary", "fit_drift") if k in opts}
    if "fit_dictionary" in fit_kw:
        fit_kw["dictionary"] = fit_kw.pop("fit_dictionary")
    ops, fit_seconds, robot = fitted_operators(dataset, ctx, **fit_kw)
    if int(ops.n_dims) != problem.box.n or (robot and robot != problem.robot):
        return MethodOutcome(
            status=f"n/a: dataset robot {robot!r} (n={ops.n_dims}) is not the problem's robot "
            f"{problem.robot!r} (n={problem.box.n})"
        )
    out = _synthesize(problem, ops, ctx, "paper", opts)
    out.info["fit_seconds"] = fit_seconds
    return out


#: the shipped dataset and fit dictionary of the robots other than the default velocity robot
#: (drift fitted; datasets/README.md measures the fits): used when the suite runs on the
#: default dataset
ROBOT_DATASETS = {"force": ("force-robot.zarr", "legendre:3"),
                  "flow": ("flow-robot.zarr", "legendre:12")}


def data_operators(problem: Any, ctx: BenchContext,
                    opts: dict[str, Any]) -> tuple[Any, str]:
    """Fitted operators of the shipped dataset for ``problem`` (the fit every data-driven
    method shares), or ``(None, "n/a: <reason>")`` when the dataset does not fit the problem."""
    dataset = opts.pop("dataset", ctx.settings.dataset)
    dictionary, fit_drift = "legendre:8", False
    shipped = ROBOT_DATASETS.get(str(problem.robot))
    if shipped is not None and Path(dataset) == Path(DEFAULT_DATASET):
        name, dictionary = shipped
        dataset, fit_drift = str(Path(DEFAULT_DATASET).parent / name), True
    if not Path(dataset).exists():
        return None, f"n/a: dataset {dataset} not found"
    ops, _, robot = fitted_operators(dataset, ctx, dictionary=dictionary, fit_drift=fit_drift)
    if int(ops.n_dims) != problem.box.n or (robot and robot != problem.robot):
        return None, (f"n/a: dataset robot {robot!r} (n={ops.n_dims}) is not the problem's robot "
                      f"{problem.robot!r} (n={problem.box.n})")
    return ops, "ok"


def one_line(exc: Exception) -> str:
    text = str(exc).strip().splitlines()
    line = text[0] if text else ""
    return line if isinstance(exc, DensnavError) else f"{type(exc).__name__}: {line}"


def _stabilized_outcome(res: Any, seconds: float) -> MethodOutcome:
    return MethodOutcome(
        policy=res.controller, solve_seconds=seconds,
        objective_predicted=float(res.objective_predicted),
        info={"status": str(res.status), "n_variables": int(getattr(res, "n_variables", 0))},
    )


def _skip_slow(problem: Any, opts: dict[str, Any], *, unsafe: bool, higher_order: bool
               ) -> str | None:
    """Default restriction of the slower densnav variants (:data:`RESTRICTED_BY_DEFAULT`) to the
    problems where they are fast; ``method_options[m]["all_problems"] = True`` (``densnav bench
    --all-problems``) lifts it."""
    if opts.pop("all_problems", False):
        return None
    if unsafe and problem.unsafe:
        return ("n/a: skipped by default on problems with unsafe sets (slow); "
                "densnav bench --all-problems runs it")
    if higher_order and int(problem.max_order) > 1:
        return (f"n/a: skipped by default on K > 1 weights (K = {problem.max_order}; slow); "
                "densnav bench --all-problems runs it")
    return None


@register_method("paper-concentrated")
def _paper_concentrated(problem: Any, X0: np.ndarray, ctx: BenchContext) -> MethodOutcome:
    """Data-driven program on the concentrated multi-resolution RBF dictionary (opt)."""
    opts = ctx.options("paper-concentrated")
    if problem.box.n != 2:
        return MethodOutcome(status=f"n/a: the concentrated RBF dictionary is built for 2-D "
                                    f"states (n={problem.box.n})")
    skip = _skip_slow(problem, opts, unsafe=False, higher_order=True)
    if skip:  # (fast with obstacles: disk-hard 9 s, u-trap 19 s)
        return MethodOutcome(status=skip)
    return _data_driven(problem, ctx, opts,
                        lambda ops: synthesize_concentrated(problem, ops, **opts))


@register_method("paper-absorbing")
def _paper_absorbing(problem: Any, X0: np.ndarray, ctx: BenchContext) -> MethodOutcome:
    """Data-driven stabilising synthesis, mechanism (a) defaults (absorbing ball r = 0.3,
    Rantzer multiplier eps = 0.01)."""
    opts = ctx.options("paper-absorbing")
    if problem.box.n != 2 or not problem.robot_kind.single_integrator:
        return MethodOutcome(status=f"n/a: mechanism (a) needs the 2-D velocity robot "
                                    f"(robot {problem.robot!r}, n={problem.box.n})")
    if int(getattr(problem, "max_order", 1)) != 1:
        return MethodOutcome(status=f"n/a: mechanism (a) needs K = 1 objective weights "
                                    f"(K = {problem.max_order})")
    skip = _skip_slow(problem, opts, unsafe=True, higher_order=False)
    if skip:
        return MethodOutcome(status=skip)

    def run(ops: Any) -> Any:
        if (problem.stabilization or {}).get("kind") == "absorbing":
            return stabilize(problem, ops, **opts)
        return synthesize_absorbing(problem, ops, opts.pop("dictionary", DEFAULT_DICTIONARY),
                                    **opts)

    return _data_driven(problem, ctx, opts, run, not_applicable="stabilization (absorbing):")


def _data_driven(problem: Any, ctx: BenchContext, opts: dict[str, Any], run: Any,
                 not_applicable: str | None = None) -> MethodOutcome:
    """``run(operators)`` on the shipped dataset's fitted operators, as a row: a failure is the
    row's status ("n/a" when its message starts with ``not_applicable``), never a crash."""
    ops, why = data_operators(problem, ctx, opts)
    if ops is None:
        return MethodOutcome(status=why)
    t0 = time.perf_counter()
    try:
        res = run(ops)
    except Exception as exc:  # noqa: BLE001 - a failed method is a row, never a crashed suite
        reason = one_line(exc)
        kind = "n/a" if not_applicable and reason.startswith(not_applicable) else "failed"
        return MethodOutcome(status=f"{kind}: {reason}", solve_seconds=time.perf_counter() - t0)
    return with_barrier(problem, _stabilized_outcome(res, time.perf_counter() - t0))


def _baseline_builder(name: str) -> MethodBuilder:
    def build(problem: Any, X0: np.ndarray, ctx: BenchContext) -> MethodOutcome:
        t0 = time.perf_counter()
        policy = make_baseline(name, problem, **ctx.options(name))
        return MethodOutcome(policy=policy, solve_seconds=time.perf_counter() - t0,
                             info=policy.describe())

    return build


for _name in ("proportional", "potential-field", "density-feedback"):
    register_method(_name)(_baseline_builder(_name))


def _hard_velocity_problem(problem: Any) -> bool:
    """Whether the problem has hard unsafe sets and a velocity robot (the barrier filter's
    case)."""
    return (problem.robot_kind.single_integrator
            and any(float(r.gamma) == 0.0 for r in (problem.unsafe or [])))


def with_barrier(problem: Any, outcome: MethodOutcome) -> MethodOutcome:
    """The paper program's controllers on problems with hard unsafe sets run behind the
    control-barrier filter of :mod:`synthesis.safety` (the program guarantees hard safety only
    at collocation points); the table row says so in ``info["safety_filter"]``."""
    if outcome.status != "ok" or outcome.policy is None or not _hard_velocity_problem(problem):
        return outcome
    filt = BarrierFilter(outcome.policy, problem)
    outcome.policy = filt
    outcome.info = {**(outcome.info or {}),
                    "safety_filter": {k: v for k, v in filt.describe().items() if k != "policy"}}
    return outcome


@register_method("proportional-barrier")
def _proportional_barrier(problem: Any, X0: np.ndarray, ctx: BenchContext) -> MethodOutcome:
    """The proportional baseline behind the same barrier filter the paper program uses on hard
    obstacles (so the table separates what the filter does from what the program does)."""
    if not _hard_velocity_problem(problem):
        why = ("the control-barrier filter is built for the velocity robot x' = u (robot "
               f"{problem.robot!r})" if any(float(r.gamma) == 0.0 for r in problem.unsafe)
               else "no hard unsafe set (identical to proportional)")
        return MethodOutcome(status=f"n/a: {why}")
    t0 = time.perf_counter()
    policy = BarrierFilter(make_baseline("proportional", problem,
                                         **ctx.options("proportional")), problem)
    return MethodOutcome(policy=policy, solve_seconds=time.perf_counter() - t0,
                         info=policy.describe())


@register_method("reference")
def _reference(problem: Any, X0: np.ndarray, ctx: BenchContext) -> MethodOutcome:
    """Open-loop optimum per initial state (infinite horizon, like eval's tail-corrected J),
    started from every baseline's trajectory and from every admissible closed-loop policy the
    suite evaluated before it on this problem (the runner runs the reference last)."""
    n_ref = min(ctx.settings.n_reference or X0.shape[0], X0.shape[0])
    t0 = time.perf_counter()
    kwargs: dict[str, Any] = {"horizon": None, **ctx.options("reference")}
    if not problem.robot_kind.single_integrator:
        kwargs.setdefault("fields_fn", analytic_operators(problem).fields)
    # other dynamics are optimised in the closed loop's accounting (docs/reference.md)
    kwargs.setdefault("control_dt", ctx.settings.control_dt)
    kwargs.setdefault("eval_horizon", ctx.settings.horizon)
    if "start_policies" not in kwargs:  # from every baseline's and admissible method's path
        kwargs["start_policies"] = [make_baseline(b, problem, **ctx.options(b))
                                    for b in ("proportional", "potential-field",
                                              "density-feedback")]
        kwargs["start_policies"] += list(ctx.cache.get(("reference_starts", problem.name), []))
    try:
        J = np.asarray(reference_objective(problem, X0[:n_ref], **kwargs), dtype=float)
    except DensnavError as exc:
        return MethodOutcome(status=f"failed: {exc}", solve_seconds=time.perf_counter() - t0)
    return MethodOutcome(per_rollout=float(problem.initial.mass) * J,
                         solve_seconds=time.perf_counter() - t0)
