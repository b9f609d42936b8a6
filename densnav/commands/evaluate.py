"""``densnav evaluate``: MuJoCo closed-loop evaluation of a controller on a problem.

``densnav evaluate --problem P.toml --controller CTRL --out RUN_DIR [--rollouts R]
[--horizon T] [--control-dt DT] [--seed S] [--robot NAME|MJCF] [--quiet]`` runs R rollouts from
samples of delta_0 on R copies of the robot in one MuJoCo model and writes ``metrics.json``,
``recording.rrd`` (rerun, with its blueprint) and ``figure.png`` into RUN_DIR. CTRL is a
controller artifact from ``densnav synthesize`` or ``baseline:NAME`` (synthesis.baselines).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from densnav.commands.options import (
    add_closed_loop_options,
    add_output_folder_options,
    command_parser,
)
from densnav.evaluation import (
    REFERENCE_TRANSCRIBED,
    check_controller_matches,
    dataset_provenance,
    evaluate,
    rollout_count,
)
from densnav.metrics import is_run_folder
from densnav_data.atomic import atomic_dir, check_replaceable
from densnav_data.errors import DensnavError
from sim.robots import load_robot
from synthesis.baselines import make_baseline
from synthesis.policies import load_policy
from synthesis.problem import NavigationProblem

EPILOG = """\
examples:
  densnav evaluate --problem synthesis/problems/example2-wide.toml --controller ctrl.npz \\
      --out runs/ex2
  densnav evaluate --problem P.toml --controller baseline:proportional --out runs/p --rollouts 200
  densnav replay runs/ex2          # open the recording

Defaults for --rollouts/--horizon/--control-dt come from the problem's [evaluation] section,
else 500 rollouts, T = 500 s (tail beyond T bounded and reported) and 0.1 s.
"""


def register(subparsers: argparse._SubParsersAction) -> None:
    p = command_parser(subparsers, "evaluate",
                       "evaluate a controller in MuJoCo closed loop (metrics, rerun, figure)",
                       __doc__.splitlines()[0], EPILOG)
    p.add_argument("--problem", required=True, help="problem TOML file")
    p.add_argument("--controller", required=True,
                   help="controller / stabilised-policy artifact (.npz) or baseline:NAME")
    add_output_folder_options(p, "run folder")
    add_closed_loop_options(p)
    p.add_argument("--robot", default=None,
                   help="robot name or MJCF path (default: the problem's robot)")
    p.add_argument("--substeps", type=int, default=None,
                   help="physics steps per control period (default: auto)")
    p.add_argument("--radius", type=float, default=None,
                   help="convergence radius around the equilibrium (default 5%% of the domain)")
    p.add_argument("--reference-rollouts", type=int, default=200,
                   help="initial states for the open-loop reference bound (0: skip)")
    p.add_argument("--reference-transcribed", type=int, default=REFERENCE_TRANSCRIBED,
                   help="at most this many of them when the reference needs the numerical "
                        "transcription (obstacles, other dynamics: seconds per state; default "
                        f"{REFERENCE_TRANSCRIBED})")
    p.add_argument("--no-recording", action="store_true", help="skip recording.rrd")
    p.add_argument("--no-figure", action="store_true", help="skip figure.png")
    p.add_argument("--json", action="store_true", help="print the metrics as one JSON object")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def policy_from_spec(spec: str, problem: NavigationProblem) -> Any:
    """``--controller``: ``baseline:NAME`` (:func:`synthesis.baselines.make_baseline`) or a
    policy artifact of any registered kind (:func:`synthesis.policies.load_policy`)."""
    if spec.startswith("baseline:"):
        return make_baseline(spec.split(":", 1)[1], problem)
    if not Path(spec).is_file():
        raise DensnavError(f"--controller {spec}: no such file (or use baseline:NAME)")
    return load_policy(spec)


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    check_replaceable(out, args.overwrite, is_run_folder, "a run folder")
    problem = NavigationProblem.from_toml(args.problem)
    policy = policy_from_spec(args.controller, problem)
    check_controller_matches(problem, policy, where=f"--controller {args.controller}")
    n = rollout_count(args.rollouts, problem)
    robot = load_robot(args.robot if args.robot is not None else problem.robot)
    check_learned_on(robot, policy, args)
    with atomic_dir(out, overwrite=args.overwrite, is_ours=is_run_folder,
                    what="a run folder") as staging:
        result = _evaluate(args, problem, policy, robot, n)
        saved = result.save(staging, recording=not args.no_recording,
                            figure=not args.no_figure)
    paths = {key: out / path.name for key, path in saved.items()}
    if args.json:
        print(json.dumps(result.metrics, default=str))
        return 0
    print(result.table())
    print()
    for key, path in paths.items():
        print(f"{key:<10} {path}")
    if "recording" in paths:
        print(f"\nopen the recording:  densnav replay {args.out}   (--web for the browser, "
              "--print for a summary)")
    return 0


def check_learned_on(robot: Any, policy: Any, args: argparse.Namespace) -> None:
    """Refuse to run the problem's robot when the controller was learned on another one (its
    operator model records the robot's model hash); with an explicit ``--robot``, warn."""
    data = dataset_provenance(policy) or {}
    learned = data.get("model_hash")
    if not learned or learned == robot.model_hash:
        return
    what = (f"--controller {args.controller} was learned on robot {data.get('robot')!r} (model "
            f"hash {str(learned)[:12]}, dataset {data.get('path')}), not on {robot.name!r} "
            f"(hash {robot.model_hash[:12]})")
    if args.robot is None:
        raise DensnavError(f"{what}; pass --robot with that robot's MJCF (or name) to evaluate "
                           "it, or fit a model on data of this robot")
    print(f"densnav evaluate: warning: {what}; evaluating on --robot {args.robot} as asked",
          file=sys.stderr)


def _evaluate(args: argparse.Namespace, problem: NavigationProblem, policy: Any, robot: Any,
              n: int) -> Any:
    """The closed-loop evaluation ``args`` ask for, its settings recorded in its provenance;
    a note on stderr when the physics timestep is not the one of the user's MJCF."""
    result = evaluate(
        problem, policy, robot=robot, n_rollouts=n, horizon=args.horizon,
        control_dt=args.control_dt, seed=args.seed, substeps=args.substeps,
        convergence_radius=args.radius, reference_rollouts=args.reference_rollouts,
        reference_transcribed=args.reference_transcribed,
        progress=not (args.quiet or args.json),
    )
    result.provenance["settings"].update({"problem_file": str(args.problem),
                                          "controller": str(args.controller)})
    used = float(result.rollouts.timestep)
    if robot.path is not None and not math.isclose(used, float(robot.timestep), rel_tol=1e-9):
        print(f"densnav evaluate: note: physics timestep {used:g} s, not the {robot.timestep:g} s"
              f" of {robot.path}: {result.rollouts.substeps} steps per control period of "
              f"{result.rollouts.control_dt:g} s (measured exact enough; --substeps sets the "
              "count)", file=sys.stderr)
    return result
