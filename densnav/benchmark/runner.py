"""Running the benchmark suite: every method on every problem from the same samples of delta_0."""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from densnav.benchmark.backends import evaluate_policy
from densnav.benchmark.registry import (
    DEFAULT_METHODS,
    METHODS,
    SUITE_DIR,
    BenchContext,
    SuiteSettings,
)
from densnav.benchmark.table import format_table
from densnav_data.errors import DensnavError
from densnav_data.jsonable import jsonable
from densnav_data.progress import progress_bar
from synthesis.problem import NavigationProblem


def suite_problems() -> list[Path]:
    """The shipped suite's problem files, sorted by name."""
    return sorted(SUITE_DIR.glob("*.toml"))


def load_problem(spec: Any):
    """A NavigationProblem from a problem object, a path, or a suite problem name."""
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


def admissible_states(problem: Any, X: np.ndarray | None, metrics: dict[str, Any]
                      ) -> np.ndarray:
    """(R,) rollouts whose values may stand for the reference: no hard set entered on the
    rollout, and every probabilistic set's bound met by the method's ensemble."""
    if X is None:
        return np.zeros(0, dtype=bool)
    R, K, n = X.shape
    ok = np.ones(R, dtype=bool)
    flat = X.reshape(-1, n)
    times = np.tile(np.linspace(0.0, float(metrics.get("horizon") or 0.0), K), R)
    for region in problem.unsafe:
        if float(region.gamma) == 0.0:
            inside = region.contains_at(flat[:, :region.shape.n], times)  # moving sets at t
            ok &= ~np.asarray(inside).reshape(R, K).any(axis=1)
    if not all(u.get("satisfied", True) for u in metrics.get("unsafe") or []
               if float(u["gamma"]) > 0):
        ok[:] = False
    return ok


def run_suite(
    problems: Sequence[Any] | None = None,
    methods: Sequence[str] | None = None,
    settings: SuiteSettings | None = None,
) -> SuiteResult:
    """Run ``methods`` (default :data:`DEFAULT_METHODS`) on ``problems`` (default the suite).

    The reference runs after every other method of a problem: it starts the open-loop optimiser
    from every admissible closed-loop policy, and :func:`finish_problem_rows` takes per initial
    state the best of its value and every admissible rollout's."""
    settings = settings or SuiteSettings()
    methods = list(methods or DEFAULT_METHODS)
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise DensnavError(f"benchmark: unknown method(s) {unknown}; choose from {sorted(METHODS)}")
    methods = [m for m in methods if m != "reference"] + (
        ["reference"] if "reference" in methods else [])
    specs = list(problems) if problems else suite_problems()
    if not specs:
        raise DensnavError(f"benchmark: no problems given and none found in {SUITE_DIR}")
    ctx = BenchContext(settings)
    rows: list[dict[str, Any]] = []
    trajs: dict[tuple[str, str], np.ndarray] = {}
    loaded: dict[str, Any] = {}
    bar = progress_bar(total=len(specs) * len(methods), enabled=not settings.quiet, desc="bench",
               unit="run")
    for spec in specs:
        problem = load_problem(spec)
        loaded[problem.name] = problem
        prows = _run_problem(problem, methods, ctx, trajs, bar)
        rows.extend(prows)
    bar.close()
    return SuiteResult(rows=rows, trajectories=trajs, problems=loaded, settings=settings)


def _run_problem(problem: Any, methods: list[str], ctx: BenchContext,
                 trajs: dict[tuple[str, str], np.ndarray], bar: Any) -> list[dict[str, Any]]:
    """Every method on one problem, from the same initial states (see :func:`run_suite`)."""
    settings = ctx.settings
    X0 = initial_states(problem, settings.n_rollouts, settings.seed)
    n_ref = min(settings.n_reference or X0.shape[0], X0.shape[0])
    prows: list[dict[str, Any]] = []
    starts: list[Any] = []
    achieved: dict[str, np.ndarray] = {}
    ctx.cache[("reference_starts", problem.name)] = starts
    for method in methods:
        bar.set_postfix_str(f"{problem.name}:{method}")
        out = METHODS[method](problem, X0, ctx)
        row: dict[str, Any] = {"problem": problem.name, "method": method,
                               "status": out.status, "solve_seconds": out.solve_seconds,
                               "objective_predicted": out.objective_predicted,
                               "info": jsonable(out.info)}
        if out.status == "ok" and out.policy is not None:
            t0 = time.perf_counter()
            ev = evaluate_policy(problem, out.policy, X0, settings, out.objective_predicted)
            row["eval_seconds"] = time.perf_counter() - t0
            row.update(ev.metrics)
            row["_per_ref_subset"] = ev.per_rollout[:n_ref]
            ok = admissible_states(problem, ev.X, ev.metrics)
            if ok.any():
                starts.append(out.policy)
                achieved[method] = np.where(ok[:n_ref], ev.per_rollout[:n_ref], np.nan)
            if ev.X is not None:
                trajs[(problem.name, method)] = ev.X[: settings.n_figure]
        elif out.status == "ok" and out.per_rollout is not None:
            per = out.per_rollout
            row.update({"objective_mc": float(per.mean()), "objective_mc_stderr": _stderr(per)})
            row["_per_ref_subset"] = per
        row["n_rollouts"] = int(X0.shape[0]) if method != "reference" else n_ref
        prows.append(row)
        bar.update(1)
    finish_problem_rows(prows, achieved)
    return prows


def finish_problem_rows(prows: list[dict[str, Any]],
                        achieved: dict[str, np.ndarray] | None = None) -> None:
    """J / J_reference for every row of one problem, on the same initial states.

    J_reference per initial state is the best of the open-loop optimiser's value and every
    admissible closed-loop rollout's from that state (``achieved``: method -> values, NaN where
    not admissible), so no admissible method exceeds it (no ratios without the reference
    method). Each method's ratio is its mean
    objective on exactly those states over the reference's mean. The reference row records
    which methods attain the reference and how often."""
    achieved = achieved or {}
    ref = next((r for r in prows if r["method"] == "reference" and r["status"] == "ok"), None)
    ref_states = None if ref is None else np.asarray(ref["_per_ref_subset"], dtype=float)
    if achieved and ref_states is not None:
        best = np.nanmax(np.stack(list(achieved.values())), axis=0)
        attained = {m: float(np.mean(v >= np.fmax(ref_states, best) - 1e-12 * np.abs(v)))
                    for m, v in achieved.items()}
        ref["info"] = {**(ref.get("info") or {}), "open_loop": float(np.mean(ref_states)),
                       "attained_by": attained}
        ref_states = np.fmax(ref_states, best)
    ref_mean = None if ref_states is None else float(np.mean(ref_states))
    if ref is not None and ref_states is not None:
        ref["_per_ref_subset"] = ref_states
        ref["objective_mc"] = ref_mean
        ref["objective_mc_stderr"] = _stderr(ref_states)
    for row in prows:
        sub = row.pop("_per_ref_subset", None)
        row["objective_reference"] = ref_mean
        ok = ref_mean is not None and sub is not None and ref_mean != 0
        row["objective_on_reference_states"] = float(np.mean(sub)) if sub is not None else None
        row["optimality_ratio"] = float(np.mean(sub)) / ref_mean if ok else None
