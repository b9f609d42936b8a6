"""Benchmark: build and solve time of the Example 2 program per solver, D = 45 .. 400.

Run: ``python tests/benchmarks/bench_synthesize.py [--quick] [--solvers highs,clarabel] [-k 2]``.
BLAS threads are pinned to 1 before numpy is imported (printed). Per case and solver, in one
process, best of k: ``full s`` = the one-shot solve with every grid row
(``solve(lp, "full")``), ``default s`` = the default path (``method="auto"``: the dense
interior-point method of :mod:`synthesis.dense_ipm`, accepted when its certificate on the full
LP holds, else constraint generation on its predicted rows, else the full solve), ``ratio`` =
default / full, ``path`` = which one
answered (``dense-ipm (verified)`` with its iterations and certificate, ``cutting`` with its
rounds and working rows, or ``full`` with the reason the fast paths were inconclusive),
``dJ`` = relative difference of the two objectives (both are optimal for the same full-grid
LP). Times are wall times of the solve (compile included), the figure the issue's targets
(D <= 100: 0.5 s, D = 400: 20 s) refer to. ``--cases`` and ``--full-k 1`` keep the D = 400
rows affordable (the full solve alone takes minutes there).
"""

from __future__ import annotations

import os

PINNED = {v: "1" for v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")}
os.environ.update(PINNED)
os.environ.setdefault("CI", "1")

import argparse  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

from estimation.dictionaries import make_dictionary  # noqa: E402
from estimation.operators import single_integrator  # noqa: E402
from synthesis import NavigationProblem  # noqa: E402
from synthesis.program import build_program  # noqa: E402
from synthesis.solve import solve  # noqa: E402

PROBLEM = Path(__file__).resolve().parents[2] / "synthesis" / "problems" / "example2-wide.toml"
CASES = [("legendre:8", 45), ("legendre:13", 105), ("ortho:rbf:grid=10,width=0.25", 101),
         ("legendre:27", 406), ("ortho:rbf:grid=20,width=0.125", 401)]


def _best(k: int, fn):
    best, out = float("inf"), None
    for _ in range(k):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="only D <= 105")
    ap.add_argument("--solvers", default="highs,clarabel")
    ap.add_argument("-k", type=int, default=2, help="best of k (default 2)")
    ap.add_argument("--cases", default="", help="';'-separated dictionary specs (default all)")
    ap.add_argument("--full-k", type=int, default=None,
                    help="best of this many full solves (default k; 1 for D = 400 saves minutes)")
    ap.add_argument("--time-limit", type=float, default=120.0,
                    help="seconds per solve (D = 400 took > 40 min on a loaded machine)")
    args = ap.parse_args()
    print("pinned:", ", ".join(f"{k}={os.environ[k]}" for k in PINNED))
    problem = NavigationProblem.from_toml(PROBLEM)
    ops = single_integrator()
    header = (f"{'dictionary':30s} {'D':>4s} {'vars':>5s} {'rows':>6s} {'solver':>8s} "
              f"{'build s':>7s} {'full s':>7s} {'default s':>9s} {'ratio':>6s} {'J':>9s} "
              f"{'dJ':>8s} path")
    print(header)
    print("-" * len(header))
    only = [c for c in args.cases.split(";") if c]
    for spec, _ in CASES:
        if only and spec not in only:
            continue
        dic = make_dictionary(spec, problem.box)
        if args.quick and dic.n_features > 110:
            continue
        for solver in args.solvers.split(","):
            prog = build_program(problem, ops, dic, split_bounds=(solver == "clarabel"))
            limit = ({"highs_options": {"solver": "ipm", "time_limit": args.time_limit}}
                     if solver == "highs" else {"time_limit": args.time_limit})
            t_full, full = _best(args.full_k or args.k, lambda p=prog, s=solver, o=limit:
                                 solve(p.lp, "full", solver=s, solver_options=o))
            t_def, sol = _best(args.k, lambda p=prog, s=solver, o=limit: solve(
                p.lp, solver=s, solver_options=o))
            J = f"{sol.objective:9.2f}" if sol.objective is not None else f"{'-':>9s}"
            dJ = (f"{abs(sol.objective - full.objective) / abs(full.objective):8.1e}"
                  if sol.objective is not None and full.objective else f"{'-':>8s}")
            path = (f"cutting ({sol.rounds} rounds, {sol.working_rows} rows)"
                    if sol.method == "cutting" else sol.method)
            if sol.method.startswith("dense-ipm"):
                path += f" {sol.predictor_iterations} it, {sol.certificate}"
            print(f"{spec:30s} {dic.n_features:4d} {prog.lp.n_variables:5d} "
                  f"{prog.lp.n_constraints:6d} {solver:>8s} {prog.build_seconds:7.3f} "
                  f"{t_full:7.3f} {t_def:9.3f} {t_def / t_full:6.2f} {J} {dJ} "
                  f"{sol.status}/{full.status} {path}", flush=True)
    print(f"load average at the end: {os.getloadavg()[0]:.2f} (2 cores shared)")


if __name__ == "__main__":
    main()
