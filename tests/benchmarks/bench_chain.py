"""Benchmark: the chain program's solvers against scipy's HiGHS on the same LP.

For each problem and grid, in one child process per row (so that its peak memory is its own):
densnav's exact method (coarse-to-fine policy iteration, column generation for probabilistic
sets; build included), densnav's occupancy LP in HiGHS warm-started from the policy-iteration
basis, and ``scipy.optimize.linprog(method="highs")`` cold on the very same LP (the baseline,
run in the same process). Prints wall seconds, the ratio to the baseline, the values (they
must agree) and the peak resident memory.

    OPENBLAS_NUM_THREADS=1 python tests/benchmarks/bench_chain.py [--cells 64 128 256]
        [--problems u-trap disk-probabilistic] [--scipy-limit 600]
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import resource  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import scipy.sparse as sp  # noqa: E402
from scipy.optimize import linprog  # noqa: E402

from estimation.operators import single_integrator  # noqa: E402
from synthesis.chain.build import build_chain  # noqa: E402
from synthesis.chain.grid import CellGrid  # noqa: E402
from synthesis.chain.lp import build_occupancy_lp  # noqa: E402
from synthesis.chain.solve import solve_chain  # noqa: E402
from synthesis.problem import NavigationProblem  # noqa: E402

SUITE = Path(__file__).resolve().parents[2] / "synthesis" / "problems" / "suite"


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def child(problem: str, cells: int, what: str, scipy_limit: float) -> dict:
    """One row, run in this (child) process."""
    p = NavigationProblem.from_toml(SUITE / f"{problem}.toml")
    fields = single_integrator(2).fields

    def build(g):
        return build_chain(p, fields, g, n_inputs=2, hold=0.0)

    grid = CellGrid.from_cells(p.box, cells)
    out = {"problem": problem, "cells": cells, "what": what}
    t0 = time.perf_counter()
    if what == "exact":
        sol = solve_chain(build, grid)
        out["value"] = sol.evaluation.value
        out["method"] = sol.method
    elif what == "lp-warm":
        sol = solve_chain(build, grid, solver="lp")
        out["value"] = sol.lp_objective
        out["method"] = "highs simplex, warm"
    else:
        chain = build(grid)
        lp = build_occupancy_lp(chain)
        t0 = time.perf_counter()
        n_eq = lp.n_live
        A = sp.csr_matrix(lp.A)
        res = linprog(lp.c, A_ub=A[n_eq:] if A.shape[0] > n_eq else None,
                      b_ub=lp.row_hi[n_eq:] if A.shape[0] > n_eq else None,
                      A_eq=A[:n_eq], b_eq=lp.row_hi[:n_eq], bounds=(0, None), method="highs",
                      options={"time_limit": scipy_limit})
        out["value"] = (float(-res.fun) * lp.mass_scale * lp.reward_scale
                        if res.status == 0 else None)
        out["method"] = f"scipy linprog highs ({res.message.split('.')[0]})"
        out["lp_size"] = f"{lp.n_rows} x {lp.n_columns}, nnz {lp.A.nnz}"
    out["seconds"] = time.perf_counter() - t0
    out["peak_mb"] = _peak_mb()
    return out


def run_child(args: list[str]) -> dict:
    res = subprocess.run([sys.executable, __file__, "--child", *args], capture_output=True,
                         text=True, check=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--cells", nargs="+", type=int, default=[64, 128, 256])
    ap.add_argument("--problems", nargs="+", default=["u-trap", "disk-probabilistic"])
    ap.add_argument("--scipy-limit", type=float, default=600.0)
    ap.add_argument("--scipy-max-cells", type=int, default=128,
                    help="largest grid the scipy baseline is run on")
    ap.add_argument("--child", nargs=4, metavar=("PROBLEM", "CELLS", "WHAT", "LIMIT"))
    a = ap.parse_args()
    if a.child:
        print(json.dumps(child(a.child[0], int(a.child[1]), a.child[2], float(a.child[3]))))
        return
    print(f"OPENBLAS_NUM_THREADS={os.environ['OPENBLAS_NUM_THREADS']} "
          f"OMP_NUM_THREADS={os.environ['OMP_NUM_THREADS']}; one child process per row")
    head = f"{'problem':20s} {'cells':>9s} {'method':44s} {'wall s':>8s} {'x scipy':>8s} " \
           f"{'value':>12s} {'peak MB':>8s}"
    print(head)
    print("-" * len(head))
    for problem in a.problems:
        for cells in a.cells:
            rows = []
            if cells <= a.scipy_max_cells:
                rows.append(run_child([problem, str(cells), "scipy", str(a.scipy_limit)]))
            rows.append(run_child([problem, str(cells), "exact", "0"]))
            rows.append(run_child([problem, str(cells), "lp-warm", "0"]))
            base = rows[0]["seconds"] if rows[0]["what"] == "scipy" else None
            for r in rows:
                ratio = "-" if base is None else f"{r['seconds'] / base:.3f}"
                val = "-" if r["value"] is None else f"{r['value']:.6f}"
                print(f"{problem:20s} {cells:>4d}x{cells:<4d} {r['method'][:44]:44s} "
                      f"{r['seconds']:8.2f} {ratio:>8s} {val:>12s} {r['peak_mb']:8.0f}")
            if "lp_size" in rows[0]:
                print(f"{'':20s} {'':9s} LP: {rows[0]['lp_size']}")


if __name__ == "__main__":
    main()
