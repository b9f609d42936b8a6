"""Benchmark: the chain program under grid refinement, predicted beside achieved in MuJoCo.

For each problem and grid: the chain's predicted value (exact on the chain), the value the
held feedback achieves in the batched MuJoCo closed loop (the same initial states for every
grid), their relative gap, hard-set entries, the solve time (build included) and, where the
problem's reference has a closed form, the continuum optimum beside them.

    OPENBLAS_NUM_THREADS=1 python tests/benchmarks/bench_chain_convergence.py
        [--problems u-trap example2-wide] [--cells 32 64 128 256] [--rollouts 100]
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("CI", "1")

import argparse  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

from densnav.evaluation import evaluate  # noqa: E402
from synthesis.actuation import analytic_operators  # noqa: E402
from synthesis.chain.synthesize import synthesize_chain  # noqa: E402
from synthesis.problem import NavigationProblem  # noqa: E402

SUITE = Path(__file__).resolve().parents[2] / "synthesis" / "problems" / "suite"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--problems", nargs="+", default=["u-trap", "example2-wide"])
    ap.add_argument("--cells", nargs="+", type=int, default=[32, 64, 128, 256])
    ap.add_argument("--rollouts", type=int, default=100)
    ap.add_argument("--horizon", type=float, default=500.0)
    a = ap.parse_args()
    print(f"OPENBLAS_NUM_THREADS={os.environ['OPENBLAS_NUM_THREADS']}; MuJoCo closed loop, "
          f"{a.rollouts} rollouts (seed 0), held 0.1 s, horizon {a.horizon:g} s")
    head = (f"{'problem':16s} {'cells':>9s} {'h':>8s} {'predicted':>10s} {'achieved':>18s} "
            f"{'gap':>8s} {'entries':>7s} {'solve s':>8s}")
    print(head)
    print("-" * len(head))
    for name in a.problems:
        problem = NavigationProblem.from_toml(SUITE / f"{name}.toml")
        ops = analytic_operators(problem)
        for cells in a.cells:
            t0 = time.perf_counter()
            res = synthesize_chain(problem, ops, cells=cells)
            seconds = time.perf_counter() - t0
            ev = evaluate(problem, res.controller, n_rollouts=a.rollouts, horizon=a.horizon,
                          control_dt=0.1, seed=0, reference_rollouts=0, progress=False)
            m = ev.metrics
            h = float(res.grid.h[0])
            print(f"{name:16s} {cells:>4d}x{cells:<4d} {h:8.5f} {res.objective_predicted:10.5g} "
                  f"{m['objective_mc']:10.5g} +- {m['objective_mc_stderr']:.1g} "
                  f"{m['objective_relative_gap']:+8.4f} {m['unsafe_entry_fraction']:7.3f} "
                  f"{seconds:8.2f}")


if __name__ == "__main__":
    main()
