"""``densnav demo``: the whole pipeline on the paper's Example 2 (velocity robot).

Shipped dataset (or ``--collect``) -> generator EDMD fit -> the chain program -> MuJoCo
closed-loop evaluation -> run folder with metrics.json, recording.rrd (rerun) and figure.png.
"""

from __future__ import annotations

import argparse
import sys

from densnav.commands.options import (
    add_closed_loop_options,
    add_output_folder_options,
    command_parser,
)
from densnav.pipeline import PIPELINE_METHODS, fresh_run_dir, run_pipeline

EPILOG = """\
examples:
  densnav demo                       # run folder under runs/
  densnav demo --out runs/my-demo
  densnav demo --collect             # collect a fresh dataset first
  densnav demo --method paper        # the paper's program exactly as printed (legendre:8)
  densnav demo --problem synthesis/problems/suite/example2-wide-deadline.toml
                                     # converge by 450 s: the clock program, u(x, t)
  densnav replay runs/my-demo        # open the recording afterwards
"""


def register(subparsers: argparse._SubParsersAction) -> None:
    p = command_parser(subparsers, "demo",
                       "run the whole pipeline on the paper's Example 2 and write a run folder",
                       __doc__.splitlines()[0], EPILOG)
    p.add_argument("--problem", default=None,
                   help="problem TOML (default synthesis/problems/example2-wide.toml)")
    add_output_folder_options(p, "run folder", "a fresh folder under runs/")
    p.add_argument("--dataset", default=None,
                   help="trajectory dataset (default datasets/velocity-robot.zarr)")
    p.add_argument("--collect", action="store_true",
                   help="collect a fresh dataset into the run folder instead")
    p.add_argument("--method", choices=PIPELINE_METHODS, default="chain",
                   help="chain (default): the exact occupancy program on a Markov-chain "
                        "discretisation (the clock program, u(x, t), for a deadline, moving "
                        "sets or weights given in time); clock: that program on any problem; "
                        "paper: the paper's program as printed (legendre:8); "
                        "concentrated: the paper's program on RBFs refined on the objective's "
                        "peak")
    add_closed_loop_options(p)
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    out = args.out or fresh_run_dir()
    log = (lambda s: None) if args.quiet else (lambda s: print(s, file=sys.stderr, flush=True))
    res = run_pipeline(
        out, problem=args.problem, dataset=args.dataset, collect=args.collect,
        method=args.method, n_rollouts=args.rollouts, horizon=args.horizon,
        control_dt=args.control_dt, seed=args.seed, progress=not args.quiet, log=log,
        overwrite=args.overwrite,
    )
    print(res.evaluation.table())
    total = sum(res.timings.values())
    print(f"\ndemo finished in {total:.1f} s "
          + ", ".join(f"{k} {v:.1f} s" for k, v in res.timings.items()))
    print(f"run folder   {res.run_dir}")
    print(f"recording    {res.paths['recording']}")
    print(f"figure       {res.paths['figure']}")
    print(f"metrics      {res.paths['metrics']}")
    print(f"\nopen it:     densnav replay {res.run_dir}        (native rerun viewer)")
    print(f"             densnav replay {res.run_dir} --web  (web viewer on localhost)")
    print(f"             densnav replay {res.run_dir} --print (text summary)")
    return 0
