"""``densnav synthesize``: solve a navigation problem's program and write the controller.

``densnav synthesize --problem P.toml --model MODEL --out CTRL [--dictionary SPEC]
[--solver highs|clarabel|osqp] [--json] [--overwrite]``; MODEL is an operator-model file or
``analytic:single-integrator`` / ``analytic:double-integrator``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from densnav_data.errors import DensnavError
from estimation.model import load_operators
from synthesis import NavigationProblem, synthesize


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``synthesize`` parser."""
    p = subparsers.add_parser(
        "synthesize",
        help="solve the navigation program for a problem and write the feedback controller",
        description=(
            "Build the paper's weak-form convex program for PROBLEM with the generators of MODEL "
            "(an operator-model file from `densnav fit`, or analytic:single-integrator), solve it "
            "and write the recovered feedback u = rho_bar / max(rho, floor) as a controller "
            "artifact. Nothing is written when the program is infeasible or unbounded."),
    )
    p.add_argument("--problem", required=True, help="problem TOML file")
    p.add_argument("--model", required=True,
                   help="operator-model file, analytic:single-integrator, "
                        "analytic:double-integrator, analytic:flow-vortex, analytic:flow-river "
                        "or analytic:flow-SPEC (a current, e.g. flow-vortex:strength=1.5)")
    p.add_argument("--out", required=True, help="controller artifact to write (.npz)")
    p.add_argument("--dictionary", default=None,
                   help="dictionary spec (default: the problem's [synthesis] dictionary or "
                        "legendre:8), e.g. legendre:10, rbf:grid=10,width=0.25")
    p.add_argument("--solver", default=None, choices=("highs", "clarabel", "osqp"),
                   help="LP solver (default: the problem's, else highs); osqp solves the ridge QP")
    p.add_argument("--mode", default="fields", choices=("fields", "projected"),
                   help="how an operator-model file gives the weak form (default fields)")
    p.add_argument("--json", action="store_true",
                   help="print the result summary as one JSON object")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out file")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run ``densnav synthesize``."""
    out = Path(args.out)
    if out.exists() and not args.overwrite:
        raise DensnavError(f"--out {out}: already exists (pass --overwrite)")
    problem = NavigationProblem.from_toml(args.problem)
    operators = load_operators(args.model, args.mode)
    result = synthesize(problem, operators, dictionary=args.dictionary, solver=args.solver)
    result.controller.info["model"] = args.model
    result.controller.save(out, overwrite=args.overwrite)
    summary = result.summary() | {"out": str(out), "problem": problem.name, "model": args.model}
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"{problem.name}: status {result.status}, predicted objective "
              f"{result.objective_predicted:.4g} ({result.n_variables} variables, "
              f"{result.n_constraints} constraints; build {result.build_seconds:.2f} s, solve "
              f"{result.solve_seconds:.2f} s) -> {out}")
        for note in result.notes:
            print(f"  note: {note}")
    return 0
