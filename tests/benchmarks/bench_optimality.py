"""Optimality and stabilisation benchmark on Example 2 (data-driven operators).

Prints, per dictionary kind and per stabilisation mechanism: D, predicted objective, the
Monte-Carlo objective (RK4, 500 draws of delta_0, T = 500; dt = 0.1 for the plain program,
dt = 0.25 for the stabilised feedbacks; dt 0.25 vs 0.1 changed the concentrated row by
0.05 %), the reference bound
(open-loop optimum, closed form), J_achieved / J_reference, the fraction of rollouts within
0.05 of the equilibrium at T, and the solve time (also as a ratio to the legendre:8 baseline
solved in the same process).

    python tests/benchmarks/bench_optimality.py [--quick]
"""

from __future__ import annotations

import os

PINNED = {v: "1" for v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")}
for _k, _v in PINNED.items():
    os.environ[_k] = _v
os.environ.setdefault("CI", "1")

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from densnav_data.dataset import TrajectoryDataset  # noqa: E402
from estimation.edmd import GeneratorEDMD  # noqa: E402
from estimation.model import OperatorModel  # noqa: E402
from synthesis.concentration import synthesize_concentrated  # noqa: E402
from synthesis.problem import NavigationProblem  # noqa: E402
from synthesis.reference import reference_objective  # noqa: E402
from synthesis.rollout import monte_carlo_objective  # noqa: E402
from synthesis.stabilization import stabilize  # noqa: E402
from synthesis.synthesizer import synthesize_paper  # noqa: E402


def _problem(name: str, stab: dict | None = None) -> NavigationProblem:
    d = NavigationProblem.from_toml(ROOT / f"synthesis/problems/suite/{name}.toml").to_dict()
    if stab is not None:
        d["stabilization"] = stab
    return NavigationProblem.from_dict(d)


def _row(label, name, D, res, p, ops, X0, ref, base_solve, horizon, dt):
    t = time.perf_counter()
    mc = monte_carlo_objective(p, res.controller, X0, dt=dt, horizon=horizon,
                               fields_fn=ops.fields)
    mc_s = time.perf_counter() - t
    conv = float(np.mean(np.linalg.norm(mc.final_states - p.equilibrium, axis=1) < 0.05))
    solve = res.solve_seconds + getattr(res, "compile_seconds", 0.0)
    print(f"| {name:15s} | {label:38s} | {D:4d} | {res.objective_predicted:8.2f} | "
          f"{mc.mean:8.2f} +- {mc.stderr:5.2f} | {ref:8.2f} | {mc.mean / ref:6.3f} | "
          f"{100 * conv:6.1f} | {solve:7.2f} | {solve / base_solve:6.2f} | {mc_s:5.1f} |",
          flush=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer rows (same horizon)")
    ap.add_argument("--samples", type=int, default=500)
    args = ap.parse_args()
    import numpy

    print(f"pinned BLAS threads: {PINNED}; numpy {numpy.__version__}")
    ds = TrajectoryDataset.open(ROOT / "datasets" / "velocity-robot.zarr")
    ops = OperatorModel.from_estimator(GeneratorEDMD("legendre:4").fit_dataset(ds)).operators()
    print("operators: GeneratorEDMD(legendre:4) vector fields from datasets/velocity-robot.zarr")
    header = ("| problem         | dictionary / mechanism                 |    D |   J_pred |"
              "        J_MC     |    J_ref |  ratio | conv % | solve s | x base | MC s  |")
    print(header)
    print("|" + "|".join("-" * (len(c)) for c in header.split("|")[1:-1]) + "|")
    dt, dt_plain = 0.25, 0.1
    base_solve = None  # legendre:8 on the wide problem, the speed baseline for every row
    for name in ("example2-wide", "example2-narrow"):
        p = _problem(name, {"kind": "none"})
        X0 = p.initial.sample(np.random.default_rng(0), args.samples)
        ref = float(reference_objective(p, X0).mean() * p.initial.mass)
        plain_T = 500.0
        try:
            base = synthesize_paper(p, ops, "legendre:8")
        except Exception as exc:  # noqa: BLE001 - polynomials are infeasible for narrow delta_0
            print(f"| {name:15s} | {'legendre:8':38s} | failed: {str(exc)[-90:]}")
        else:
            if base_solve is None:
                base_solve = base.solve_seconds + base.compile_seconds
            _row("legendre:8 (baseline)", name, 45, base, p, ops, X0, ref, base_solve, plain_T,
                 dt_plain)
        kinds = ["rbf:grid=10,width=0.25"]
        if not args.quick:
            kinds += ["legendre:12", "legendre:16", "rbf:grid=14,width=0.18"]
        for spec in kinds:
            try:
                r = synthesize_paper(p, ops, spec)
            except Exception as exc:  # noqa: BLE001 - report and continue
                print(f"| {name:15s} | {spec:38s} | failed: {str(exc)[:80]}")
                continue
            _row(spec, name, r.controller.dictionary.n_features, r, p, ops, X0, ref, base_solve,
                 plain_T, dt_plain)
        for levels, half in (((0.1, 0.05), 1),) + ((((0.12, 0.06), 2),) if not args.quick else ()):
            r = synthesize_concentrated(p, ops, levels=levels, half=half)
            lab = f"concentrated {'/'.join(map(str, levels))} half={half}"
            _row(lab, name, r.controller.dictionary.n_features, r, p, ops, X0, ref, base_solve,
                 plain_T, dt_plain)
        if name != "example2-wide":
            continue
        mechs = [
            ({"kind": "absorbing", "multiplier": 0.01}, "absorbing r=0.3 + multiplier 0.01"),
            ({"kind": "absorbing", "multiplier": 0.05}, "absorbing r=0.3 + multiplier 0.05"),
            ({"kind": "alternating", "budget": 60.0}, "alternating (b) budget 60 alpha 16"),
        ]
        if not args.quick:
            mechs[2:2] = [
                ({"kind": "absorbing", "multiplier": None, "budget": 3.0},
                 "absorbing r=0.3 + budget 3 (no mult.)"),
                ({"kind": "absorbing", "multiplier": 0.01, "budget": 30.0},
                 "absorbing + multiplier 0.01 + budget 30"),
            ]
            mechs.append(({"kind": "alternating", "budget": 60.0, "alpha": 4.0},
                          "alternating (b) budget 60 alpha 4"))
        for stab, lab in mechs:
            ps = _problem(name, stab)
            kw = {"grid": 20} if stab["kind"] == "absorbing" else {}
            dic = "ortho:rbf:grid=10,width=0.25"
            try:
                r = stabilize(ps, ops, dic, **kw)
            except Exception as exc:  # noqa: BLE001
                print(f"| {name:15s} | {lab:38s} | failed: {str(exc)[:80]}")
                continue
            _row(lab, name, 101, r, ps, ops, X0, ref, base_solve, 500.0, dt)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
