"""Running the benchmark suite: every method on every problem from the same samples of delta_0."""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from densnav.benchmark.backends import evaluate_policy
from densnav.benchmark.methods import with_barrier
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
                out = with_barrier(problem, out)
            row: dict[str, Any] = {"problem": problem.name, "method": method,
                                   "status": out.status, "solve_seconds": out.solve_seconds,
                                   "objective_predicted": out.objective_predicted,
                                   "info": jsonable(out.info)}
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
