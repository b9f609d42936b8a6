"""``densnav synthesize``: solve a navigation problem's program and write the controller.

``densnav synthesize --problem P.toml --model MODEL --out CTRL [--method chain|paper]
[--cells N] [--solver S] [--dictionary SPEC] [--json] [--overwrite]``; MODEL is an
operator-model file or an analytic model (``analytic:single-integrator``,
``analytic:double-integrator``, ...).
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import sys
from typing import Any

import numpy as np

from densnav.commands.options import add_dictionary_option
from densnav_data.atomic import check_output_file
from densnav_data.errors import DensnavError
from estimation.model import OperatorModel, load_operators
from synthesis import NavigationProblem, synthesize
from synthesis.actuation import analytic_operators
from synthesis.chain.solve import SOLVERS as CHAIN_SOLVERS
from synthesis.methods import SYNTHESIS_METHODS, method_of
from synthesis.stabilization import check_stabilization_table
from synthesis.synthesizer import SOLVERS as PAPER_SOLVERS

DESCRIPTION = """\
Solve the navigation program of PROBLEM with the vector fields or generators of MODEL (an
operator-model file from `densnav fit`, or analytic:single-integrator) and write the feedback
as a controller artifact. Nothing is written when the program is infeasible.

methods:
  chain  (default) the exact occupancy program on a Markov-chain discretisation of the PF
         generator: a grid of --cells per axis, solved exactly (policy iteration; column
         generation with probabilistic sets) or as one LP in HiGHS (--solver lp)
  paper  the paper's weak-form program on a polynomial / RBF --dictionary, solved by
         --solver highs|clarabel|osqp; feedback u = rho_bar / max(rho, floor)
"""

EXAMPLES = """\
examples:
  densnav synthesize --problem synthesis/problems/suite/u-trap.toml \\
      --model analytic:single-integrator --out runs/u-trap.npz
  densnav synthesize --problem P.toml --model model.npz --cells 256 --out ctrl.npz
  densnav synthesize --problem P.toml --model model.npz --method paper --dictionary legendre:10 \\
      --out ctrl.npz
"""


#: ``--model`` naming the analytic model of the problem's own robot
ROBOT_MODEL = "analytic:robot"


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``synthesize`` parser."""
    p = subparsers.add_parser(
        "synthesize", help="solve the navigation program for a problem and write the feedback",
        description=DESCRIPTION, epilog=EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--problem", required=True, help="problem TOML file")
    p.add_argument("--model", required=True,
                   help="operator-model file, analytic:robot (the analytic model of the "
                        "problem's robot: its damping, mass or current), "
                        "analytic:single-integrator, analytic:double-integrator (q'' = u; "
                        "analytic:double-integrator:damping=D,mass=M), analytic:flow-vortex, "
                        "analytic:flow-river or analytic:flow-SPEC (a current, e.g. "
                        "flow-vortex:strength=1.5)")
    p.add_argument("--out", required=True, help="controller artifact to write (.npz)")
    p.add_argument("--method", default=None, choices=sorted(SYNTHESIS_METHODS),
                   help="synthesis method (default: the problem's [synthesis] method, else "
                        "chain)")
    p.add_argument("--cells", type=int, nargs="+", default=None, metavar="N",
                   help="chain: cells per axis, one number or one per axis (default: the "
                        "problem's [synthesis] cells, else 128 in 2-D, 21 in 4-D)")
    p.add_argument("--interpolation", default=None, choices=("multilinear", "cell"),
                   help="chain: how the controller reads the per-cell controls (default "
                        "multilinear)")
    p.add_argument("--hold", type=float, default=None,
                   help="chain: control period the feedback is held for (default: the "
                        "problem's [evaluation] control_dt, else 0.1 s; 0: continuous time)")
    p.add_argument("--solver", default=None,
                   choices=sorted(set(CHAIN_SOLVERS) | set(PAPER_SOLVERS)),
                   help=f"chain: {' or '.join(CHAIN_SOLVERS)} (default exact); paper: "
                        f"{', '.join(PAPER_SOLVERS)} (default: the problem's, else highs)")
    add_dictionary_option(p, None, "paper: dictionary spec (default: the problem's [synthesis] "
                                   "dictionary or legendre:8)")
    p.add_argument("--mode", default="fields", choices=("fields", "projected"),
                   help="how an operator-model file gives the operators (default fields; the "
                        "chain method needs fields)")
    p.add_argument("--no-interval", action="store_true",
                   help="chain: skip the bootstrap interval of the predicted objective (by "
                        "default computed when the model file holds bootstrap replicates, "
                        "densnav fit --bootstrap B: one chain build and solve per replicate)")
    p.add_argument("--json", action="store_true",
                   help="print the result summary as one JSON object")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out file")
    p.set_defaults(func=run)


def method_options(args: argparse.Namespace, method: str) -> dict[str, Any]:
    """The keyword arguments of the method's function from the command line, each checked to
    belong to the method."""
    chain_only = {"cells": args.cells, "interpolation": args.interpolation, "hold": args.hold}
    paper_only = {"dictionary": args.dictionary}
    if method == "clock":  # the clock program: cells and hold
        chain_only, paper_only = ({"cells": args.cells, "hold": args.hold},
                                  {"dictionary": args.dictionary,
                                   "interpolation": args.interpolation, "solver": args.solver})
    mine, other = (paper_only, chain_only) if method == "paper" else (chain_only, paper_only)
    given = [f"--{k}" for k, v in other.items() if v is not None]
    if given:
        raise DensnavError(f"{', '.join(given)}: not an option of method {method!r}")
    solvers = CHAIN_SOLVERS if method == "chain" else PAPER_SOLVERS
    if args.solver is not None and method != "clock" and args.solver not in solvers:
        raise DensnavError(f"--solver {args.solver}: method {method!r} solves with one of "
                           f"{list(solvers)}")
    out = {k: v for k, v in mine.items() if v is not None}
    if "hold" in out and not (math.isfinite(out["hold"]) and out["hold"] > 0):
        raise DensnavError(f"--hold must be a finite number > 0 (s), got {out['hold']:g}")
    if args.solver is not None:
        out["solver"] = args.solver
    if method in ("chain", "clock") and args.cells is not None and len(args.cells) == 1:
        out["cells"] = args.cells[0]
    return out


def describe(result: Any, method: str) -> str:
    """One line on the result (and its notes)."""
    s = result.summary()
    if method == "clock":
        what = (f"{'x'.join(map(str, s['cells']))} cells x {s['steps']:,} steps of "
                f"{s['delta']:.4g} s, {s['events']:,} policy changes, peak memory "
                f"{s['peak_rss_mib']:.0f} MiB")
    elif method == "chain":
        size = "x".join(map(str, s["cells"]))
        what = (f"{size} cells ({s['n_viable_cells']:,} viable), {s['solver']}, "
                f"upper bound {s['objective_upper_bound']:.4g}")
    else:
        what = f"{s['n_variables']} variables, {s['n_constraints']} constraints"
    interval = getattr(result, "interval", None)
    band = "" if interval is None else f" {interval.text()}"
    return (f"status {result.status}, predicted objective {result.objective_predicted:.6g}{band} "
            f"({what}; {result.solve_seconds:.2f} s, peak memory {peak_megabytes():.0f} MB)")


def peak_megabytes() -> float:
    """The process's peak resident memory so far (MB)."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 2**20 if sys.platform == "darwin" else peak / 2**10


def replicates_of(model: str, mode: str) -> list[Any] | None:
    """The bootstrap replicates' operators of an operator-model file (None for an analytic
    model or a model fitted without ``--bootstrap``)."""
    if model.startswith("analytic:") or mode != "fields":
        return None
    fitted = OperatorModel.load(model)
    return fitted.replicate_operators() if fitted.bootstrap is not None else None


def operators_for(model: str, mode: str, problem: Any) -> Any:
    """The operators of ``--model``: ``analytic:robot`` is the problem's robot's analytic
    model; another analytic model that is not that robot's dynamics is used as asked, with a
    warning on stderr (its controller is then for other dynamics than the robot's)."""
    if model == ROBOT_MODEL:
        return analytic_operators(problem)
    operators = load_operators(model, mode)
    if model.startswith("analytic:") and int(operators.n_dims) == problem.box.n:
        robot = analytic_operators(problem)
        gap = fields_gap(operators, robot, problem)
        if gap > 1e-9:
            print(f"warning: {model} is not the dynamics of the problem's robot ({robot.name}): "
                  f"the fields differ by {gap:.3g} (RMS relative over the box); "
                  f"--model {ROBOT_MODEL} uses the robot's", file=sys.stderr)
    return operators


def fields_gap(a: Any, b: Any, problem: Any, n: int = 256) -> float:
    """RMS of ``a.fields - b.fields`` over ``n`` seeded points of the problem's box, relative
    to the RMS of ``b.fields`` (inf when the shapes differ)."""
    X = np.random.default_rng(0).uniform(problem.box.lo, problem.box.hi,
                                         (n, problem.box.n))
    Fa, Fb = a.fields(X), b.fields(X)
    if Fa.shape != Fb.shape:
        return float("inf")
    return float(np.sqrt(np.mean((Fa - Fb) ** 2) / max(np.mean(Fb ** 2), 1e-300)))


def run(args: argparse.Namespace) -> int:
    """Run ``densnav synthesize``."""
    out = check_output_file(args.out, args.overwrite)
    problem = NavigationProblem.from_toml(args.problem)
    if check_stabilization_table(problem) != "none":
        raise DensnavError(
            f"{args.problem}: [stabilization] kind {problem.stabilization['kind']!r} is applied "
            "by `densnav demo` (synthesis.stabilization.stabilize); `densnav synthesize` solves "
            "the plain program: set kind = \"none\" or drop the table"
        )
    method = method_of(problem, args.method)
    options = method_options(args, method)
    operators = operators_for(args.model, args.mode, problem)
    if method == "chain" and not args.no_interval:
        replicates = replicates_of(args.model, args.mode)
        if replicates:
            options["replicates"] = replicates
    result = synthesize(problem, operators, method=method, **options)
    result.controller.info["model"] = args.model
    result.controller.save(out, overwrite=args.overwrite)
    summary = result.summary() | {"method": method, "out": str(out), "problem": problem.name,
                                  "model": args.model, "peak_memory_mb": peak_megabytes()}
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"{problem.name}: {describe(result, method)} -> {out}")
        for note in result.notes:
            print(f"  note: {note}")
    return 0
