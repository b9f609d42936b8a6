"""The navigation benchmark suite: every method on every problem, from the same samples of delta_0.

Methods live in a registry (:data:`METHODS`, extend with :func:`register_method`); each builder
turns a problem into a :class:`MethodOutcome` (a policy ``U = policy(X, t)``, or per-rollout
objectives for the open-loop reference bound, plus solve time and status). Defaults:

* ``densnav-data``: the convex program on operators fitted from the shipped dataset
  (``datasets/velocity-robot.zarr``; generator EDMD, see :mod:`estimation`);
* ``densnav-model``: the same program on the analytic generators of the robot;
* ``densnav-concentrated``: the same data-driven operators, the program on the
  multi-resolution RBF dictionary of :mod:`estimation.adaptive`
  (:func:`synthesis.concentration.synthesize_concentrated`);
* ``densnav-absorbing``: the same data-driven operators, stabilisation mechanism (a) of
  :mod:`synthesis.stabilization` (absorbing ball + Rantzer multiplier eps = 0.01); 2-D velocity
  robot with K = 1 single-rate objectives only (by default densnav-absorbing skips problems
  with unsafe sets and densnav-concentrated K > 1 weights: :data:`RESTRICTED_BY_DEFAULT`);
* ``proportional``, ``potential-field``, ``density-feedback``: :mod:`synthesis.baselines`;
* ``reference``: the per-initial-condition open-loop optimum of :mod:`synthesis.reference`.

Every closed-loop method is evaluated on the same initial states ``X0`` (drawn once per
problem from ``problem.initial`` with the suite's seed) by one evaluation backend: ``mujoco``
(:func:`densnav_data.evaluation.evaluate`, batched MuJoCo closed loop) or ``rk4`` (the shared
model-based rollouts of :mod:`synthesis.rollout`, for fast tests). The table holds objective J
(mean +- standard error), J / J_reference, unsafe entry fraction, occupation of the unsafe sets
against gamma, converged fraction and solve time; :func:`write_suite` writes it as text and JSON
with provenance, plus one figure per problem with each method's trajectories side by side.
"""

from __future__ import annotations

import inspect
import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from densnav_data.errors import DensnavError

SUITE_DIR = Path(__file__).resolve().parent.parent / "synthesis" / "problems" / "suite"
DEFAULT_DATASET = Path(__file__).resolve().parent.parent / "datasets" / "velocity-robot.zarr"
DEFAULT_METHODS = (
    "densnav-data",
    "densnav-model",
    "densnav-concentrated",
    "densnav-absorbing",
    "proportional",
    "potential-field",
    "density-feedback",
    "proportional-barrier",
    "reference",
)
# methods restricted by default to the problems where they are fast, unless
# method_options[m]["all_problems"] is True (`densnav bench --all-problems`); measured:
# densnav-absorbing takes 37 s to an infeasible program on disk-hard (skips unsafe sets),
# densnav-concentrated > 90 s on two-targets (skips K > 1 weights; 9-19 s elsewhere)
RESTRICTED_BY_DEFAULT = ("densnav-absorbing", "densnav-concentrated")
# columns of the table whose values are wall-clock times (excluded from reproducibility checks)
TIMING_KEYS = ("solve_seconds", "eval_seconds")


# --------------------------------------------------------------------------------------------
# settings and method registry
# --------------------------------------------------------------------------------------------
@dataclass
class SuiteSettings:
    """Settings of one suite run (all recorded in the output's provenance).

    Parameters
    ----------
    n_rollouts
        Initial states drawn from delta_0 per problem (shared by every method).
    n_reference
        How many of them the reference bound is computed for (the first ``n_reference``; it is
        the expensive method). None: all.
    seed
        Seed of the initial-state draw; same seed, same table.
    horizon, control_dt
        Closed-loop horizon (s) and control period (s).
    backend
        ``"mujoco"`` or ``"rk4"``.
    dataset
        Trajectory dataset for ``densnav-data``.
    dictionary
        Synthesis dictionary spec; None: the problem's ``[synthesis]`` default.
    n_figure
        Trajectories drawn per method in the figures.
    """

    n_rollouts: int = 100
    n_reference: int | None = 10
    seed: int = 0
    horizon: float = 500.0
    control_dt: float = 0.1
    backend: str = "mujoco"
    dataset: str = str(DEFAULT_DATASET)
    dictionary: str | None = None
    n_figure: int = 25
    quiet: bool = False
    method_options: dict[str, dict[str, Any]] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


@dataclass
class MethodOutcome:
    """What a method builder returns.

    ``policy`` for closed-loop methods; ``per_rollout`` (R_ref,) objectives for open-loop
    bounds; ``status`` "ok" or a one-line reason the method does not apply / failed."""

    policy: Callable[[np.ndarray, float], np.ndarray] | None = None
    per_rollout: np.ndarray | None = None
    solve_seconds: float = 0.0
    objective_predicted: float | None = None
    status: str = "ok"
    info: dict[str, Any] = field(default_factory=dict)


class BenchContext:
    """Shared state of one suite run: settings and caches (e.g. fitted operator models)."""

    def __init__(self, settings: SuiteSettings) -> None:
        self.settings = settings
        self.cache: dict[str, Any] = {}

    def options(self, method: str) -> dict[str, Any]:
        return dict(self.settings.method_options.get(method, {}))


MethodBuilder = Callable[[Any, np.ndarray, BenchContext], MethodOutcome]
METHODS: dict[str, MethodBuilder] = {}


def register_method(name: str) -> Callable[[MethodBuilder], MethodBuilder]:
    """Decorator adding ``builder(problem, X0, context) -> MethodOutcome`` as method ``name``."""

    def deco(fn: MethodBuilder) -> MethodBuilder:
        METHODS[name] = fn
        return fn

    return deco


# --------------------------------------------------------------------------------------------
# the built-in methods
# --------------------------------------------------------------------------------------------
def _robot_name(problem: Any) -> str:
    return str(getattr(problem, "robot", "velocity") or "velocity")


def _is_force(problem: Any) -> bool:
    return problem.box.n == 4 or "force" in _robot_name(problem)


def _analytic_operators(problem: Any):
    """Model-based operators of the problem's robot (damping of the force robot from MJCF)."""
    from estimation.operators import double_integrator, single_integrator

    if not _is_force(problem):
        return single_integrator(problem.box.n)
    damping, mass = 1.0, 1.0
    try:
        from sim.robots import load_robot

        robot = load_robot(_robot_name(problem))
        damping = float(robot.model.dof_damping[0])
        mass = float(robot.model.body_mass[1])
    except Exception:  # noqa: BLE001 - the documented built-in values are the fallback
        pass
    return double_integrator(problem.box.n // 2, damping=damping, mass=mass)


def _synthesize(problem: Any, operators: Any, ctx: BenchContext, method: str,
                opts: dict[str, Any] | None = None) -> MethodOutcome:
    from synthesis import synthesize

    opts = ctx.options(method) if opts is None else dict(opts)
    if ctx.settings.dictionary is not None:
        opts.setdefault("dictionary", ctx.settings.dictionary)
    # report the status only: the culprit search re-solves once per constraint group (minutes on
    # the 4-D problem); `densnav synthesize` on the problem names the culprit
    opts.setdefault("diagnose", False)
    t0 = time.perf_counter()
    try:
        res = synthesize(problem, operators, **opts)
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


@register_method("densnav-model")
def _densnav_model(problem: Any, X0: np.ndarray, ctx: BenchContext) -> MethodOutcome:
    return _synthesize(problem, _analytic_operators(problem), ctx, "densnav-model")


def fitted_operators(dataset: str, ctx: BenchContext | None = None,
                     dictionary: str = "legendre:8", fit_drift: bool = False):
    """Operators estimated from ``dataset`` by generator EDMD (cached per dataset in ``ctx``).

    Generator EDMD (:class:`estimation.edmd.GeneratorEDMD`) with logged qvel as derivatives,
    wrapped in an :class:`estimation.model.OperatorModel`, whose robust ``"fields"`` operators
    (vector fields regressed in ``dictionary``, weak form by quadrature on the synthesis
    dictionary) feed the program. ``fit_drift=False`` states the known structure of the
    velocity robot (no drift), as DESIGN section 5 recommends.

    Returns ``(operators, fit_seconds, robot_name)``."""
    key = f"fitted:{dataset}:{dictionary}:{fit_drift}"
    if ctx is not None and key in ctx.cache:
        return ctx.cache[key]
    from densnav_data.dataset import TrajectoryDataset
    from estimation.edmd import GeneratorEDMD
    from estimation.model import OperatorModel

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


@register_method("densnav-data")
def _densnav_data(problem: Any, X0: np.ndarray, ctx: BenchContext) -> MethodOutcome:
    opts = ctx.options("densnav-data")
    dataset = opts.pop("dataset", ctx.settings.dataset)
    if not Path(dataset).exists():
        return MethodOutcome(status=f"n/a: dataset {dataset} not found")
    fit_kw = {k: opts.pop(k) for k in ("fit_dictionary", "fit_drift") if k in opts}
    if "fit_dictionary" in fit_kw:
        fit_kw["dictionary"] = fit_kw.pop("fit_dictionary")
    ops, fit_seconds, robot = fitted_operators(dataset, ctx, **fit_kw)
    if int(ops.n_dims) != problem.box.n or (robot and robot not in _robot_name(problem)):
        return MethodOutcome(
            status=f"n/a: dataset robot {robot!r} (n={ops.n_dims}) is not the problem's robot "
            f"{_robot_name(problem)!r} (n={problem.box.n})"
        )
    out = _synthesize(problem, ops, ctx, "densnav-data", opts)
    out.info["fit_seconds"] = fit_seconds
    return out


def _data_operators(problem: Any, ctx: BenchContext,
                    opts: dict[str, Any]) -> tuple[Any, str]:
    """Fitted operators of the shipped dataset for ``problem`` (the densnav-data fit), or
    ``(None, "n/a: <reason>")`` when the dataset does not fit the problem."""
    dataset = opts.pop("dataset", ctx.settings.dataset)
    if not Path(dataset).exists():
        return None, f"n/a: dataset {dataset} not found"
    ops, _, robot = fitted_operators(dataset, ctx)
    if int(ops.n_dims) != problem.box.n or (robot and robot not in _robot_name(problem)):
        return None, (f"n/a: dataset robot {robot!r} (n={ops.n_dims}) is not the problem's robot "
                      f"{_robot_name(problem)!r} (n={problem.box.n})")
    return ops, "ok"


def _one_line(exc: Exception) -> str:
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


@register_method("densnav-concentrated")
def _densnav_concentrated(problem: Any, X0: np.ndarray, ctx: BenchContext) -> MethodOutcome:
    """Data-driven program on the concentrated multi-resolution RBF dictionary (opt)."""
    opts = ctx.options("densnav-concentrated")
    if problem.box.n != 2:
        return MethodOutcome(status=f"n/a: the concentrated RBF dictionary is built for 2-D "
                                    f"states (n={problem.box.n})")
    skip = _skip_slow(problem, opts, unsafe=False, higher_order=True)
    if skip:  # (fast with obstacles: disk-hard 9 s, u-trap 19 s)
        return MethodOutcome(status=skip)
    ops, why = _data_operators(problem, ctx, opts)
    if ops is None:
        return MethodOutcome(status=why)
    from synthesis.concentration import synthesize_concentrated

    t0 = time.perf_counter()
    try:
        res = synthesize_concentrated(problem, ops, **opts)
    except Exception as exc:  # noqa: BLE001 - a failed method is a row, never a crashed suite
        return MethodOutcome(status=f"failed: {_one_line(exc)}",
                             solve_seconds=time.perf_counter() - t0)
    return _stabilized_outcome(res, time.perf_counter() - t0)


@register_method("densnav-absorbing")
def _densnav_absorbing(problem: Any, X0: np.ndarray, ctx: BenchContext) -> MethodOutcome:
    """Data-driven stabilising synthesis, mechanism (a) defaults (absorbing ball r = 0.3,
    Rantzer multiplier eps = 0.01)."""
    opts = ctx.options("densnav-absorbing")
    if problem.box.n != 2 or _is_force(problem):
        return MethodOutcome(status=f"n/a: mechanism (a) needs the 2-D velocity robot "
                                    f"(robot {_robot_name(problem)!r}, n={problem.box.n})")
    if int(getattr(problem, "max_order", 1)) != 1:
        return MethodOutcome(status=f"n/a: mechanism (a) needs K = 1 objective weights "
                                    f"(K = {problem.max_order})")
    skip = _skip_slow(problem, opts, unsafe=True, higher_order=False)
    if skip:
        return MethodOutcome(status=skip)
    ops, why = _data_operators(problem, ctx, opts)
    if ops is None:
        return MethodOutcome(status=why)
    from synthesis.stabilization import DEFAULT_DICTIONARY, stabilize, synthesize_absorbing

    t0 = time.perf_counter()
    try:
        if (problem.stabilization or {}).get("kind") == "absorbing":
            res = stabilize(problem, ops, **opts)
        else:
            res = synthesize_absorbing(problem, ops, opts.pop("dictionary", DEFAULT_DICTIONARY),
                                       **opts)
    except Exception as exc:  # noqa: BLE001 - a failed method is a row, never a crashed suite
        reason = _one_line(exc)
        kind = "n/a" if reason.startswith("stabilization (absorbing):") else "failed"
        return MethodOutcome(status=f"{kind}: {reason}", solve_seconds=time.perf_counter() - t0)
    return _stabilized_outcome(res, time.perf_counter() - t0)


def _baseline_builder(name: str) -> MethodBuilder:
    def build(problem: Any, X0: np.ndarray, ctx: BenchContext) -> MethodOutcome:
        from synthesis.baselines import make_baseline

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
    return (not _is_force(problem)
            and any(float(r.gamma) == 0.0 for r in (problem.unsafe or [])))


def _with_barrier(problem: Any, outcome: MethodOutcome) -> MethodOutcome:
    """densnav's controllers on problems with hard unsafe sets run behind the control-barrier
    filter of :mod:`synthesis.safety` (the program guarantees hard safety only at collocation
    points); the table row says so in ``info["safety_filter"]``."""
    if outcome.status != "ok" or outcome.policy is None or not _hard_velocity_problem(problem):
        return outcome
    from synthesis.safety import BarrierFilter

    filt = BarrierFilter(outcome.policy, problem)
    outcome.policy = filt
    outcome.info = {**(outcome.info or {}),
                    "safety_filter": {k: v for k, v in filt.describe().items() if k != "policy"}}
    return outcome


@register_method("proportional-barrier")
def _proportional_barrier(problem: Any, X0: np.ndarray, ctx: BenchContext) -> MethodOutcome:
    """The proportional baseline behind the same barrier filter densnav uses on hard obstacles
    (so the table separates what the filter does from what the density program does)."""
    if not _hard_velocity_problem(problem):
        return MethodOutcome(status="n/a: no hard unsafe set (identical to proportional)")
    from synthesis.baselines import make_baseline
    from synthesis.safety import BarrierFilter

    t0 = time.perf_counter()
    policy = BarrierFilter(make_baseline("proportional", problem,
                                         **ctx.options("proportional")), problem)
    return MethodOutcome(policy=policy, solve_seconds=time.perf_counter() - t0,
                         info=policy.describe())


@register_method("reference")
def _reference(problem: Any, X0: np.ndarray, ctx: BenchContext) -> MethodOutcome:
    """Open-loop optimum per initial state (infinite horizon, like eval's tail-corrected J)."""
    from synthesis.reference import reference_objective

    n_ref = min(ctx.settings.n_reference or X0.shape[0], X0.shape[0])
    t0 = time.perf_counter()
    kwargs: dict[str, Any] = {"horizon": None, **ctx.options("reference")}
    if _is_force(problem):
        kwargs.setdefault("fields_fn", _analytic_operators(problem).fields)
    if "start_policies" not in kwargs:  # the reference starts from every baseline's trajectory
        from synthesis.baselines import make_baseline

        kwargs["start_policies"] = [make_baseline(b, problem, **ctx.options(b))
                                    for b in ("proportional", "potential-field",
                                              "density-feedback")]
    try:
        J = np.asarray(reference_objective(problem, X0[:n_ref], **kwargs), dtype=float)
    except DensnavError as exc:
        return MethodOutcome(status=f"failed: {exc}", solve_seconds=time.perf_counter() - t0)
    return MethodOutcome(per_rollout=_mass(problem) * J, solve_seconds=time.perf_counter() - t0)


# --------------------------------------------------------------------------------------------
# evaluation backends
# --------------------------------------------------------------------------------------------
@dataclass
class Evaluation:
    """One method on one problem: per-rollout objectives and eval's metrics."""

    per_rollout: np.ndarray  # (R,) mass x objective of each rollout (their mean is J)
    metrics: dict[str, Any]
    X: np.ndarray | None = None  # (R, T+1, n) trajectories (for figures)


def _mass(problem: Any) -> float:
    return float(problem.initial.mass)


def _per_rollout(problem: Any, t: np.ndarray, X: np.ndarray) -> np.ndarray:
    from densnav_data.evaluation import trajectory_objective

    trunc, tail = trajectory_objective(problem, t, X)
    return _mass(problem) * (trunc + tail)


@dataclass
class _Rollouts:
    """The fields of :class:`sim.batched.ClosedLoopResult` that eval's metrics read."""

    t: np.ndarray
    X: np.ndarray
    U: np.ndarray
    control_dt: float
    timestep: float
    substeps: int = 1
    wall_seconds: float = 0.0


def _evaluate_rk4(problem: Any, policy: Any, X0: np.ndarray, s: SuiteSettings,
                  predicted: float | None) -> Evaluation:
    from densnav_data.evaluation import compute_metrics
    from synthesis.rollout import integrate_rk4

    fields = _analytic_operators(problem).fields
    n_steps = int(round(s.horizon / s.control_dt))
    t0 = time.perf_counter()
    X = integrate_rk4(fields, policy, X0, s.control_dt, n_steps)
    t = np.arange(n_steps + 1) * s.control_dt
    U = np.stack([policy(X[:, k], float(t[k])) for k in range(n_steps)], axis=1)
    ro = _Rollouts(t, X, U, s.control_dt, s.control_dt, 1, time.perf_counter() - t0)
    metrics, _ = compute_metrics(problem, ro, objective_predicted=predicted, seed=s.seed)
    return Evaluation(per_rollout=_per_rollout(problem, t, X), metrics=metrics, X=X)


def _evaluate_mujoco(problem: Any, policy: Any, X0: np.ndarray, s: SuiteSettings,
                     predicted: float | None) -> Evaluation:
    from densnav_data.evaluation import evaluate

    kwargs: dict[str, Any] = {}
    if "X0" in inspect.signature(evaluate).parameters:
        kwargs["X0"] = X0  # exactly the suite's states (else: same seed, same sampler)
    res = evaluate(problem, policy, n_rollouts=X0.shape[0], horizon=s.horizon,
                   control_dt=s.control_dt, seed=s.seed, objective_predicted=predicted,
                   reference_rollouts=0, progress=False, **kwargs)
    X, t = np.asarray(res.rollouts.X), np.asarray(res.rollouts.t)
    if X.shape[0] != X0.shape[0] or not np.allclose(X[:, 0, :], X0, atol=1e-6):
        raise DensnavError("benchmark: the evaluation did not start from the suite's samples X0 "
                           "(same seed, same delta_0 sampler expected)")
    return Evaluation(per_rollout=_per_rollout(problem, t, X), metrics=dict(res.metrics), X=X)


def evaluate_policy(problem: Any, policy: Any, X0: np.ndarray, settings: SuiteSettings,
                    predicted: float | None = None) -> Evaluation:
    """Closed-loop evaluation of ``policy`` from exactly the states ``X0``."""
    if settings.backend == "rk4":
        return _evaluate_rk4(problem, policy, X0, settings, predicted)
    if settings.backend == "mujoco":
        return _evaluate_mujoco(problem, policy, X0, settings, predicted)
    raise DensnavError(f"benchmark: backend {settings.backend!r} is not 'mujoco' or 'rk4'")


# --------------------------------------------------------------------------------------------
# running the suite
# --------------------------------------------------------------------------------------------
def suite_problems() -> list[Path]:
    """The shipped suite's problem files, sorted by name."""
    return sorted(SUITE_DIR.glob("*.toml"))


def load_problem(spec: Any):
    """A NavigationProblem from a problem object, a path, or a suite problem name."""
    from synthesis.problem import NavigationProblem

    if isinstance(spec, NavigationProblem):
        return spec
    path = Path(str(spec))
    if not path.exists():
        cand = SUITE_DIR / f"{spec}.toml"
        if not cand.exists():
            names = [p.stem for p in suite_problems()]
            raise DensnavError(f"benchmark: no problem file {spec!r}; suite problems: {names}")
        path = cand
    return NavigationProblem.from_toml(path)


def initial_states(problem: Any, n: int, seed: int) -> np.ndarray:
    """The suite's shared samples of delta_0 for ``problem`` (depends only on the seed)."""
    return np.asarray(problem.initial.sample(np.random.default_rng(seed), n), dtype=float)


@dataclass
class SuiteResult:
    """Rows of the table (one per problem x method), trajectories for figures, provenance."""

    rows: list[dict[str, Any]]
    trajectories: dict[tuple[str, str], np.ndarray]
    problems: dict[str, Any]
    settings: SuiteSettings

    def table(self) -> str:
        return format_table(self.rows)


def _stderr(x: np.ndarray) -> float:
    return float(np.std(x, ddof=1) / math.sqrt(x.size)) if x.size > 1 else 0.0


def run_suite(
    problems: Sequence[Any] | None = None,
    methods: Sequence[str] | None = None,
    settings: SuiteSettings | None = None,
) -> SuiteResult:
    """Run ``methods`` (default :data:`DEFAULT_METHODS`) on ``problems`` (default the suite)."""
    settings = settings or SuiteSettings()
    methods = list(methods or DEFAULT_METHODS)
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise DensnavError(f"benchmark: unknown method(s) {unknown}; choose from {sorted(METHODS)}")
    specs = list(problems) if problems else suite_problems()
    if not specs:
        raise DensnavError(f"benchmark: no problems given and none found in {SUITE_DIR}")
    ctx = BenchContext(settings)
    rows: list[dict[str, Any]] = []
    trajs: dict[tuple[str, str], np.ndarray] = {}
    loaded: dict[str, Any] = {}
    from tqdm.auto import tqdm

    jobs = [(p, m) for p in specs for m in methods]
    bar = tqdm(total=len(jobs), disable=settings.quiet, desc="bench", unit="run")
    for spec in specs:
        problem = load_problem(spec)
        loaded[problem.name] = problem
        X0 = initial_states(problem, settings.n_rollouts, settings.seed)
        n_ref = min(settings.n_reference or X0.shape[0], X0.shape[0])
        prows: list[dict[str, Any]] = []
        for method in methods:
            bar.set_postfix_str(f"{problem.name}:{method}")
            out = METHODS[method](problem, X0, ctx)
            if method.startswith("densnav"):
                out = _with_barrier(problem, out)
            row: dict[str, Any] = {"problem": problem.name, "method": method,
                                   "status": out.status, "solve_seconds": out.solve_seconds,
                                   "objective_predicted": out.objective_predicted,
                                   "info": _jsonable(out.info)}
            if out.status == "ok" and out.policy is not None:
                t0 = time.perf_counter()
                ev = evaluate_policy(problem, out.policy, X0, settings, out.objective_predicted)
                row["eval_seconds"] = time.perf_counter() - t0
                per = ev.per_rollout
                row.update(ev.metrics)
                row["_per_ref_subset"] = per[:n_ref]
                if ev.X is not None:
                    trajs[(problem.name, method)] = ev.X[: settings.n_figure]
            elif out.status == "ok" and out.per_rollout is not None:
                per = out.per_rollout
                row.update({"objective_mc": float(per.mean()), "objective_mc_stderr": _stderr(per)})
                row["_per_ref_subset"] = per
            row["n_rollouts"] = int(X0.shape[0]) if method != "reference" else n_ref
            prows.append(row)
            bar.update(1)
        finish_problem_rows(prows)
        rows.extend(prows)
    bar.close()
    return SuiteResult(rows=rows, trajectories=trajs, problems=loaded, settings=settings)


def finish_problem_rows(prows: list[dict[str, Any]]) -> None:
    """J / J_reference for every row of one problem, on the same initial states.

    The reference bound is computed on the first ``n_reference`` of the shared samples; each
    method's ratio is its mean objective on exactly those samples over the reference's mean."""
    ref = next((r for r in prows if r["method"] == "reference" and r["status"] == "ok"), None)
    ref_mean = float(np.mean(ref["_per_ref_subset"])) if ref is not None else None
    for row in prows:
        sub = row.pop("_per_ref_subset", None)
        row["objective_reference"] = ref_mean
        ok = ref_mean is not None and sub is not None and ref_mean != 0
        row["objective_on_reference_states"] = float(np.mean(sub)) if sub is not None else None
        row["optimality_ratio"] = float(np.mean(sub)) / ref_mean if ok else None


# --------------------------------------------------------------------------------------------
# output
# --------------------------------------------------------------------------------------------
_COLUMNS = (
    ("problem", "problem", "{}"),
    ("method", "method", "{}"),
    ("J", "objective", None),
    ("J/J_ref", "optimality_ratio", "{:.3f}"),
    ("unsafe entry", "unsafe_entry_fraction", "{:.3f}"),
    ("occupation / gamma", "occupation", None),
    ("converged", "converged_fraction", "{:.3f}"),
    ("solve s", "solve_seconds", "{:.2f}"),
)


def _hard_violation(row: dict[str, Any]) -> bool:
    """A gamma = 0 set was entered by some rollout."""
    return any(u["gamma"] == 0 and u["entry_fraction"] > 0 for u in row.get("unsafe") or [])


def _cell(row: dict[str, Any], key: str, fmt: str | None) -> str:
    if row.get("status", "ok") != "ok" and key not in ("problem", "method"):
        return row["status"].split(":")[0] + " (see notes)" if key == "objective" else ""
    if key == "objective":
        if row.get("objective_mc") is None:
            return "-"
        return f"{row['objective_mc']:.4g} +- {row['objective_mc_stderr']:.2g}"
    if key == "occupation":
        parts = [f"{u['occupation']:.2g}/{u['gamma']:g}" for u in row.get("unsafe", [])]
        return ", ".join(parts) if parts else "-"
    value = row.get(key)
    if value is None:
        return "-"
    text = fmt.format(value)
    if key == "optimality_ratio" and _hard_violation(row):
        text += " (unsafe)"
    return text


def format_table(rows: Sequence[dict[str, Any]]) -> str:
    """The suite table as aligned text (one line per problem x method), with notes below
    naming every method that did not run (n/a or failed) and why."""
    header = [c[0] for c in _COLUMNS]
    body = [[_cell(r, key, fmt) for _, key, fmt in _COLUMNS] for r in rows]
    widths = [max(len(h), *(len(b[i]) for b in body)) for i, h in enumerate(header)]
    line = "  ".join(h.ljust(w) for h, w in zip(header, widths, strict=True))
    out = [line, "-" * len(line)]
    prev = None
    for r, b in zip(rows, body, strict=True):
        if prev is not None and r["problem"] != prev:
            out.append("")
        prev = r["problem"]
        out.append("  ".join(c.ljust(w) for c, w in zip(b, widths, strict=True)).rstrip())
    notes = [f"  {r['problem']} / {r['method']}: {r['status']}" for r in rows
             if r.get("status", "ok") != "ok"]
    out.append("")
    out.append("J: (int delta_0) E[int_0^inf m(x(t), t) dt] (MC, tail beyond the horizon "
               "included); J/J_ref on the reference's initial states; (unsafe): enters a "
               "gamma = 0 set, so the ratio is not comparable; occupation: eq. (9) over the "
               "horizon / gamma.")
    if notes:
        out.append("not run:")
        out.extend(notes)
    return "\n".join(out)


def _jsonable(v: Any) -> Any:
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def plot_problem(result: SuiteResult, problem_name: str, path: Path) -> Path:
    """One figure: each method's trajectories side by side over m(x, 0) and the unsafe sets."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle, Rectangle

    from synthesis.baselines import obstacles_from_problem, position_dims, targets_from_problem

    problem = result.problems[problem_name]
    methods = [m for (p, m) in result.trajectories if p == problem_name]
    if not methods:
        return path
    p = position_dims(problem)
    lo, hi = problem.box.lo_array, problem.box.hi_array
    g = np.linspace(0, 1, 121)
    G1, G2 = np.meshgrid(lo[0] + g * (hi[0] - lo[0]), lo[1] + g * (hi[1] - lo[1]), indexing="xy")
    Xg = np.zeros((G1.size, problem.box.n))
    Xg[:, 0], Xg[:, 1] = G1.ravel(), G2.ravel()
    M = np.asarray(problem.objective_density(Xg, 0.0), dtype=float).reshape(G1.shape)
    fig, axes = plt.subplots(1, len(methods), figsize=(3.2 * len(methods), 3.4), squeeze=False)
    for ax, method in zip(axes[0], methods, strict=True):
        ax.imshow(M, origin="lower", extent=(lo[0], hi[0], lo[1], hi[1]), cmap="Greens",
                  alpha=0.6)
        for obs in obstacles_from_problem(problem):
            if hasattr(obs, "radius"):
                ax.add_patch(Circle(obs.center[:2], obs.radius, color="tab:red", alpha=0.5))
            else:
                ax.add_patch(Rectangle(obs.lo[:2], obs.hi[0] - obs.lo[0], obs.hi[1] - obs.lo[1],
                                       color="tab:red", alpha=0.5))
        X = result.trajectories[(problem_name, method)]
        for k in range(X.shape[0]):
            ax.plot(X[k, :, 0], X[k, :, 1], lw=0.7, color="tab:blue", alpha=0.7)
        ax.plot(X[:, 0, 0], X[:, 0, 1], ".", ms=3, color="k")
        T = targets_from_problem(problem)
        ax.plot(T[:, 0], T[:, 1], "*", ms=10, color="gold", mec="k")
        eq = np.asarray(problem.equilibrium)[:p]
        ax.plot(eq[0], eq[1], "+", ms=9, color="k")
        row = next(r for r in result.rows if r["problem"] == problem_name and r["method"] == method)
        J = row.get("objective_mc")
        ax.set_title(f"{method}\nJ = {J:.2f}" if J is not None else method, fontsize=9)
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_aspect("equal")
        ax.tick_params(labelsize=7)
    fig.suptitle(problem_name, fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_suite(
    result: SuiteResult, out_dir: str | Path, *, figures: bool = True
) -> dict[str, Path]:
    """Write ``table.txt``, ``results.json`` (rows + provenance) and ``figures/<problem>.png``."""
    from densnav_data.provenance import provenance

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"table": out / "table.txt", "results": out / "results.json"}
    paths["table"].write_text(result.table() + "\n")
    doc = {
        "schema": "densnav.benchmark_suite",
        "schema_version": 1,
        "provenance": provenance(**result.settings.to_dict()),
        "rows": _jsonable(result.rows),
    }
    paths["results"].write_text(json.dumps(doc, indent=2, sort_keys=True) + "\n")
    if figures:
        for name in result.problems:
            fp = plot_problem(result, name, out / "figures" / f"{name}.png")
            if fp.exists():
                paths[f"figure:{name}"] = fp
    return paths


def comparable(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """The rows without wall-clock timings (keys ``*_seconds`` at any depth): what must be
    identical for a fixed seed."""

    def strip(v: Any) -> Any:
        if isinstance(v, dict):
            return {k: strip(x) for k, x in v.items()
                    if k not in TIMING_KEYS and not str(k).endswith("_seconds")}
        if isinstance(v, list):
            return [strip(x) for x in v]
        return v

    return [strip(r) for r in _jsonable(list(rows))]
