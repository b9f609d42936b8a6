"""Benchmark: build and solve time of the Example 2 program per solver, D = 45 .. 400.

Run: ``python tests/benchmarks/bench_synthesize.py [--quick] [--solvers highs,clarabel]``.
BLAS threads are pinned to 1 before numpy is imported. Times: ``build`` = quadrature, weak form
and sparse matrices; ``compile`` = cvxpy canonicalisation (wall minus the solver's own time);
``solve`` = wall time of ``Problem.solve`` (compile included), the figure the issue's targets
(D <= 100: 0.5 s, D = 400: 20 s) refer to. ``ratio`` = solve / baseline, where the baseline is
``scipy.optimize.linprog(method="highs-ipm")`` on the same sparse matrices in the same process.
"""

from __future__ import annotations

import os

PINNED = {v: "1" for v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")}
os.environ.update(PINNED)
os.environ.setdefault("CI", "1")

import argparse  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

from scipy.optimize import linprog  # noqa: E402

from estimation.dictionaries import make_dictionary  # noqa: E402
from estimation.operators import single_integrator  # noqa: E402
from synthesis import NavigationProblem  # noqa: E402
from synthesis.program import build_program  # noqa: E402
from synthesis.solve import solve_program  # noqa: E402

PROBLEM = Path(__file__).resolve().parents[2] / "synthesis" / "problems" / "example2-wide.toml"
CASES = [("legendre:8", 45), ("legendre:13", 105), ("ortho:rbf:grid=10,width=0.25", 101),
         ("legendre:27", 406), ("ortho:rbf:grid=20,width=0.125", 401)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="only D <= 105")
    ap.add_argument("--solvers", default="highs,clarabel")
    ap.add_argument("--time-limit", type=float, default=120.0,
                    help="seconds per solve (D = 400 took > 40 min on a loaded machine)")
    args = ap.parse_args()
    print("pinned:", ", ".join(f"{k}={v}" for k, v in PINNED.items()))
    problem = NavigationProblem.from_toml(PROBLEM)
    ops = single_integrator()
    header = (f"{'dictionary':32s} {'D':>4s} {'vars':>5s} {'rows':>6s} {'solver':>8s} "
              f"{'build s':>8s} {'compile s':>9s} {'solve s':>8s} {'base s':>7s} {'ratio':>6s} "
              f"{'J':>9s} status")
    print(header)
    print("-" * len(header))
    for spec, _ in CASES:
        dic = make_dictionary(spec, problem.box)
        if args.quick and dic.n_features > 110:
            continue
        for solver in args.solvers.split(","):
            prog = build_program(problem, ops, dic, split_bounds=(solver == "clarabel"))
            mats = prog.lp.matrices()
            t0 = time.perf_counter()
            linprog(-mats["c"], A_ub=mats["A_ub"], b_ub=mats["b_ub"], A_eq=mats["A_eq"],
                    b_eq=mats["b_eq"], bounds=(None, None), method="highs-ipm",
                    options={"time_limit": args.time_limit})
            base = time.perf_counter() - t0
            limit = ({"highs_options": {"solver": "ipm", "time_limit": args.time_limit}}
                     if solver == "highs" else {"time_limit": args.time_limit})
            sol = solve_program(prog, solver, solver_options=limit)
            J = f"{sol.objective:9.2f}" if sol.objective is not None else f"{'-':>9s}"
            print(f"{spec:32s} {dic.n_features:4d} {prog.lp.n_variables:5d} "
                  f"{prog.lp.n_constraints:6d} {solver:>8s} {prog.build_seconds:8.3f} "
                  f"{sol.compile_seconds:9.3f} {sol.solve_seconds:8.3f} {base:7.3f} "
                  f"{sol.solve_seconds / base:6.2f} {J} {sol.status}", flush=True)
    print(f"load average at the end: {os.getloadavg()[0]:.2f} (2 cores shared)")


if __name__ == "__main__":
    main()
