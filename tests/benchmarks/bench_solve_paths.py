"""Benchmark: which path synthesis.solve.solve takes on every LP densnav solves, and what it costs.

Run: ``python tests/benchmarks/bench_solve_paths.py [--full] [--problems NAME ...]``.
BLAS threads are pinned to 1 before numpy is imported. For every LP solved while synthesising
the suite's programs (the problem's own dictionary, the concentrated dictionary on the shipped
dataset's operators, the absorbing-ball stabiliser where it applies) and the Example 2
dictionaries, one row: inequality nonzeros, fill of the dense row blocks, dense bytes, whether
"auto" takes the dense path, the path that answered, the IPM's status / iterations / crossover
pivots, constraint-generation rounds, the path's wall time and (``--full``) the one-shot
library solve's time and the relative difference of the two objectives. These rows are what
the thresholds of synthesis/solve.py and synthesis/dense_ipm.py were chosen from
(``docs/solvers.md``): every choice there is a count or a size, so the same LP takes the same
path on any machine; the times here only say whether the choice pays.
"""

from __future__ import annotations

import os

PINNED = {v: "1" for v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")}
os.environ.update(PINNED)
os.environ.setdefault("CI", "1")

import argparse  # noqa: E402
import time  # noqa: E402

import synthesis.concentration as concentration_mod  # noqa: E402
import synthesis.dense_ipm as dense_ipm_mod  # noqa: E402
import synthesis.solve as solve_mod  # noqa: E402
import synthesis.stabilization as stabilization_mod  # noqa: E402
import synthesis.synthesizer as synthesizer_mod  # noqa: E402
from densnav.benchmark import DEFAULT_DATASET, fitted_operators, load_problem  # noqa: E402
from densnav_data.errors import DensnavError  # noqa: E402
from estimation.dictionaries import make_dictionary  # noqa: E402
from synthesis.actuation import analytic_operators  # noqa: E402
from synthesis.concentration import synthesize_concentrated  # noqa: E402
from synthesis.lp_solvers import solve_with_library  # noqa: E402
from synthesis.program import build_program  # noqa: E402
from synthesis.stabilization import DEFAULT_DICTIONARY, synthesize_absorbing  # noqa: E402
from synthesis.synthesizer import synthesize_paper  # noqa: E402

EXAMPLE2 = ("legendre:8", "legendre:13", "ortho:rbf:grid=10,width=0.25")
SUITE = ("example2-wide", "example2-narrow", "disk-hard", "disk-probabilistic", "u-trap",
         "two-targets", "force-example2")
ROWS: list[dict] = []


def _record(label: str, full: bool):
    """Wrap synthesis.solve.solve so that every call adds a row to ROWS."""
    inner = solve_mod.solve

    def solve(lp, method="auto", **kw):
        red, _ = lp.without_definitions()
        mats = red.matrices(kw.get("drop"))
        A = mats["A_ub"]
        cells = sum(b.shape[0] * (s.stop - s.start) for g, parts, b in red.row_groups("ub")
                    if g.name not in (kw.get("drop") or set()) for s, _ in parts)
        t0 = time.perf_counter()
        sol = inner(lp, method, **kw)
        row = {"label": label, "solver": kw.get("solver", "highs"), "nnz": A.nnz,
               "fill": A.nnz / max(cells, 1), "MB": 8e-6 * cells,
               "dense": solve_mod.dense_path_fits(red, mats, kw.get("drop")),
               "status": sol.status, "path": sol.method, "it": sol.predictor_iterations,
               "rounds": sol.rounds, "seconds": time.perf_counter() - t0, "J": sol.objective}
        if full:
            t0 = time.perf_counter()
            ref = solve_with_library(lp.matrices(kw.get("drop")), row["solver"])
            row["full_seconds"] = time.perf_counter() - t0
            row["dJ"] = (abs(sol.objective - ref.objective) / abs(ref.objective)
                         if sol.objective is not None and ref.objective else None)
        ROWS.append(row)
        return sol

    return solve


def _pivots():
    """Record the crossover's pivots of every dense IPM run (for the pivot cap)."""
    inner = dense_ipm_mod.crossover
    seen: list[tuple[str, int]] = []

    def crossover(*args, **kw):
        out = inner(*args, **kw)
        seen.append((out[0], out[3]))
        return out

    dense_ipm_mod.crossover = crossover
    return seen


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--full", action="store_true", help="also time the one-shot library solve")
    ap.add_argument("--problems", nargs="*", default=list(SUITE))
    args = ap.parse_args()
    pivots = _pivots()
    for spec in EXAMPLE2:
        p = load_problem("example2-wide")
        for solver, split in (("highs", False), ("clarabel", True)):
            prog = build_program(p, analytic_operators(p), make_dictionary(spec, p.box),
                                 split_bounds=split)
            _record(f"example2-wide {spec}", args.full)(prog.lp, solver=solver)
    ops = fitted_operators(str(DEFAULT_DATASET))[0]
    for name in args.problems:
        p = load_problem(name)
        runs = [("model", lambda p=p: synthesize_paper(p, analytic_operators(p), diagnose=False))]
        if p.n_dims == 2:
            runs.append(("concentrated", lambda p=p: synthesize_concentrated(p, ops)))
        if p.n_dims == 2 and p.max_order == 1 and not p.unsafe:
            runs.append(("absorbing", lambda p=p: synthesize_absorbing(p, ops,
                                                                       DEFAULT_DICTIONARY)))
        for what, run in runs:
            for mod in (synthesizer_mod, concentration_mod, stabilization_mod):
                mod.solve = _record(f"{name} {what}", args.full)
            try:
                run()
            except DensnavError as exc:
                print(f"{name} {what}: {str(exc).splitlines()[0][:90]}")
    print(f"{'program':34s} {'solver':>8s} {'nnz':>8s} {'fill':>5s} {'MB':>6s} {'auto':>5s} "
          f"{'it':>3s} {'rnd':>3s} {'s':>6s} {'full s':>6s} {'dJ':>7s} path")
    for r in ROWS:
        fs = f"{r['full_seconds']:6.2f}" if "full_seconds" in r else f"{'-':>6s}"
        dj = f"{r['dJ']:7.1e}" if r.get("dJ") is not None else f"{'-':>7s}"
        print(f"{r['label']:34s} {r['solver']:>8s} {r['nnz']:8d} {r['fill']:5.2f} "
              f"{r['MB']:6.1f} {'dense' if r['dense'] else 'full':>5s} {r['it'] or 0:3d} "
              f"{r['rounds']:3d} {r['seconds']:6.2f} {fs} {dj} {r['status']}: {r['path']}")
    print("crossover runs (status, pivots):", pivots)
    print(f"load average at the end: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
