"""``densnav bench``: every method on every suite problem, from the same samples of delta_0.

Prints the table (objective with standard error, J / J_reference, unsafe entry fraction,
occupation against gamma, converged fraction, solve time) and writes ``table.txt``,
``results.json`` (rows + provenance) and ``figures/<problem>.png`` to ``--out``.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

from densnav.benchmark import (
    DEFAULT_METHODS,
    RESTRICTED_BY_DEFAULT,
    SuiteSettings,
    run_suite,
    write_suite,
)
from densnav.benchmark.output import is_bench_folder
from densnav.commands.options import add_dictionary_option, add_output_folder_options
from densnav_data.atomic import atomic_dir
from densnav_data.errors import DensnavError


def register(subparsers: argparse._SubParsersAction) -> None:
    d = SuiteSettings()
    p = subparsers.add_parser(
        "bench",
        help="run the navigation benchmark suite (densnav vs baselines vs the reference bound)",
        description=__doc__,
    )
    p.add_argument("--problems", nargs="+", metavar="P",
                   help="suite problem names or problem TOML files (default: the whole suite in "
                        "synthesis/problems/suite)")
    p.add_argument("--methods", nargs="+", metavar="M", default=list(DEFAULT_METHODS),
                   help=f"methods to run (default: {' '.join(DEFAULT_METHODS)}); also "
                        "paper-model and paper-concentrated. densnav, densnav-fine and the "
                        "paper methods use the shipped dataset's fitted operators (else an n/a "
                        "row); paper-absorbing needs K = 1 weights; by default paper-absorbing "
                        "skips problems with unsafe sets and paper-concentrated K > 1 weights "
                        "(slow there; see --all-problems)")
    p.add_argument("--rollouts", type=int, default=d.n_rollouts,
                   help=f"samples of delta_0 per problem, shared by all methods (default "
                        f"{d.n_rollouts})")
    p.add_argument("--reference-rollouts", type=int, default=d.n_reference,
                   help=f"how many of them the open-loop reference is computed on (default "
                        f"{d.n_reference}; 0 = all)")
    p.add_argument("--horizon", type=float, default=d.horizon,
                   help=f"closed-loop horizon in s (default {d.horizon:g}; tail beyond it "
                        "accounted for)")
    p.add_argument("--control-dt", type=float, default=d.control_dt,
                   help=f"control period in s (default {d.control_dt:g})")
    p.add_argument("--backend", choices=("mujoco", "rk4"), default=d.backend,
                   help="closed-loop evaluation: MuJoCo (default) or model-based RK4")
    p.add_argument("--dataset", default=d.dataset,
                   help="trajectory dataset for the data-driven methods (default the shipped "
                        "datasets/velocity-robot.zarr)")
    p.add_argument("--cells", type=int, default=None,
                   help="cells per axis of densnav's chain program (default: each problem's "
                        "[synthesis] cells, else 128 in 2-D; densnav-fine doubles it)")
    add_dictionary_option(p, None, "the paper program's dictionary spec (default: each "
                                   "problem's [synthesis] dictionary)")
    add_output_folder_options(p, "benchmark output folder", "runs/bench-<UTC time>")
    p.add_argument("--seed", type=int, default=d.seed, help="seed of the delta_0 samples")
    p.add_argument("--all-problems", action="store_true",
                   help="also run paper-absorbing on problems with unsafe sets (~40 s each; "
                        "infeasible on disk-hard) and paper-concentrated on K > 1 weights "
                        "(> 90 s on two-targets)")
    p.add_argument("--no-figures", action="store_true", help="skip the per-problem figures")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.rollouts < 2:
        raise DensnavError(f"--rollouts must be >= 2 (standard errors), got {args.rollouts}")
    if args.reference_rollouts is not None and args.reference_rollouts < 0:
        raise DensnavError(f"--reference-rollouts must be >= 0, got {args.reference_rollouts}")
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    settings = SuiteSettings(
        n_rollouts=args.rollouts, n_reference=args.reference_rollouts or None, seed=args.seed,
        horizon=args.horizon, control_dt=args.control_dt, backend=args.backend,
        dataset=args.dataset, dictionary=args.dictionary, cells=args.cells, quiet=args.quiet,
        method_options={m: {"all_problems": True} for m in RESTRICTED_BY_DEFAULT}
        if args.all_problems else {},
    )
    out = Path(args.out) if args.out else Path("runs") / time.strftime(
        "bench-%Y%m%dT%H%M%SZ", time.gmtime())
    t0 = time.perf_counter()
    with atomic_dir(out, overwrite=args.overwrite, is_ours=is_bench_folder,
                    what="a benchmark output") as staging:
        result = run_suite(args.problems, args.methods, settings)
        written = write_suite(result, staging, figures=not args.no_figures)
    paths = {k: out / v.relative_to(staging) for k, v in written.items()}
    print(result.table())
    print(f"\n{len(result.rows)} runs in {time.perf_counter() - t0:.1f} s; seed {args.seed}, "
          f"{args.rollouts} rollouts per problem ({settings.backend}), reference on "
          f"{settings.n_reference or args.rollouts}")
    print(f"table:   {paths['table']}\nresults: {paths['results']}")
    figs = [str(v) for k, v in paths.items() if k.startswith("figure:")]
    if figs:
        print(f"figures: {Path(figs[0]).parent}/ ({len(figs)} files)")
    return 0
