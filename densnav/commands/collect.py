"""``densnav collect``: record MuJoCo episodes, or import your own logs, into a dataset."""

from __future__ import annotations

import argparse
import sys

from densnav_data import importers
from densnav_data.dataset import TrajectoryDataset
from densnav_data.errors import DensnavError
from densnav_data.geometry import Box
from sim.collect import collect, default_excitation
from sim.excitation import InitialStates, parse_initial
from sim.noise import NoiseModel, parse_std
from sim.robots import load_robot
from synthesis.problem import NavigationProblem

EPILOG = """\
examples:
  densnav collect data.zarr                                  # velocity robot, 100 x 200 steps
  densnav collect data.zarr --robot force --excitation ou --episodes 500 --steps 400
  densnav collect data.zarr --robot my_robot.xml --initial gaussian:0.5,0.5,0.2
  densnav collect data.zarr --robot flow --flow river:speed=0.8   # the boat in a current
  densnav collect data.zarr --noise-x 1% --noise-xdot 0.02 --noise-u 0.05   # noisy logs
  densnav collect logs.zarr --from-csv logs.csv --state-columns x,y --control-columns ux,uy \\
      --episode-column run --time-column t
  densnav collect logs.zarr --from-npz logs.npz --dt 0.05      # keys x, u [, xdot, episode, t]

Collection records one row per control period at its END (sampling "end_of_hold"): x(t_k),
xdot(t_k) = qvel (or (qvel, qacc) for the force robot) and the input u_k held during the period.
Episodes that leave the domain box are truncated there. Ctrl-C stops after the current batch and
leaves a valid dataset. Same seed and settings give identical arrays whatever --threads/--batch.
"""


def _names(text: str | None) -> list[str] | None:
    if text is None:
        return None
    names = [s.strip() for s in text.split(",") if s.strip()]
    if not names:
        raise DensnavError(f"empty column list {text!r}")
    return names


def _floats(text: str | None, what: str) -> list[float] | None:
    if text is None:
        return None
    try:
        return [float(v) for v in text.split(",")]
    except ValueError as exc:
        raise DensnavError(f"{what}: expected comma-separated numbers, got {text!r}") from exc


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``collect`` parser."""
    p = subparsers.add_parser(
        "collect", epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter,
        help="collect MuJoCo episodes (or import CSV/NPZ logs) into a zarr trajectory dataset",
        description="Collect open-loop MuJoCo episodes of a planar robot with mujoco.rollout "
        "into a zarr trajectory dataset, or import your own logs (--from-csv / --from-npz).")
    p.add_argument("out", help="output dataset (a new .zarr directory)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing dataset at OUT")
    p.add_argument("--quiet", action="store_true", help="no progress bar, no summary")
    _collection_arguments(p.add_argument_group("MuJoCo collection"))
    _noise_arguments(p.add_argument_group("noisy logs (seeded by --seed, recorded in the dataset)"))
    _import_arguments(p.add_argument_group("import your own logs (no MuJoCo needed)"))
    p.set_defaults(func=run)


def _collection_arguments(g: argparse._ArgumentGroup) -> None:
    g.add_argument(
        "--robot",
        default="velocity",
        help="velocity (default, x' = u) | force (double integrator) | flow (the velocity "
        "robot in a current, x' = w(x) + u; flow:SPEC) | PATH to an MJCF "
        "with two slide joints and two actuators",
    )
    g.add_argument(
        "--flow",
        default=None,
        help="current for a velocity-servo robot: vortex (default of --robot flow) | river | "
        "KIND:name=value,.. e.g. vortex:strength=1.5,core=0.4 or river:speed=0.8,half_width=1",
    )
    g.add_argument(
        "--state-kind",
        choices=("position", "full"),
        default=None,
        help="state of a user MJCF: position (x = qpos, xdot = qvel) or full (x = (qpos, qvel)); "
        "default: position for velocity servos, full otherwise",
    )
    g.add_argument("--episodes", type=int, default=100, help="number of episodes (default 100)")
    g.add_argument("--steps", type=int, default=200,
                   help="control periods (recorded rows) per episode (default 200)")
    g.add_argument("--control-dt", type=float, default=0.05,
                   help="control period in s, a multiple of the physics timestep (default 0.05; "
                        "built-in robots: timestep 0.005)")
    g.add_argument("--excitation", default="uniform", choices=("uniform", "ou", "zero"),
                   help="uniform: i.i.d. uniform in ctrlrange per period (default); ou: smooth "
                        "Ornstein-Uhlenbeck; zero")
    g.add_argument("--ou-tau", type=float, default=0.5, help="OU correlation time in s (0.5)")
    g.add_argument("--ou-std", type=float, default=0.5,
                   help="OU stationary std as a fraction of the half ctrlrange (0.5)")
    g.add_argument(
        "--initial",
        default="uniform",
        help="initial states: uniform (in the box, default) | gaussian:C1,..,STD | "
        "problem:PATH.toml (the problem's delta_0, by rejection)",
    )
    g.add_argument(
        "--box-lo",
        help="domain lower corner, comma-separated, e.g. --box-lo=-1,-1 (default: robot box)",
    )
    g.add_argument("--box-hi", help="domain upper corner, comma-separated (default robot box)")
    g.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    g.add_argument(
        "--threads",
        type=int,
        default=None,
        help="rollout threads, one MjData each (default: all cores)",
    )
    g.add_argument("--batch", type=int, default=128, help="episodes per rollout batch (128)")


def _noise_arguments(n: argparse._ArgumentGroup) -> None:
    n.add_argument("--noise-x", metavar="STD",
                   help="sensor noise on the logged x: S, S1,S2,.. (state units) or P%% of the "
                        "domain width per column")
    n.add_argument("--noise-xdot", metavar="STD",
                   help="sensor noise on the logged xdot: S or S1,S2,.. (units of xdot)")
    n.add_argument("--noise-u", metavar="STD",
                   help="input noise: the actuators receive clip(u + e), e ~ N(0, S^2), the log "
                        "holds u: S, S1,S2,.. or P%% of the ctrlrange width")


def _import_arguments(i: argparse._ArgumentGroup) -> None:
    src = i.add_mutually_exclusive_group()
    src.add_argument("--from-csv", metavar="FILE", help="import a CSV file with a header row")
    src.add_argument("--from-npz", metavar="FILE", help="import an NPZ file")
    i.add_argument(
        "--state-columns",
        help="CSV: comma-separated state columns (required); "
        "NPZ: key of the (N, n) state array (default x)",
    )
    i.add_argument("--control-columns", help="CSV: control columns (required); NPZ: key (u)")
    i.add_argument("--xdot-columns", help="CSV: derivative columns; NPZ: key (xdot if present)")
    i.add_argument("--episode-column", help="episode id column / key (default: one episode)")
    i.add_argument("--time-column", help="time column / key (uniform steps within episodes)")
    i.add_argument("--dt", type=float, help="sampling period in s (or give --time-column)")
    i.add_argument(
        "--sampling",
        default="start_of_hold",
        choices=("start_of_hold", "end_of_hold", "unknown"),
        help="what u_k is: the input applied from t_k on (start_of_hold, default) or "
        "the input held up to t_k (end_of_hold)",
    )


def _box(args: argparse.Namespace, robot):
    lo = _floats(args.box_lo, "--box-lo")
    hi = _floats(args.box_hi, "--box-hi")
    if lo is None and hi is None:
        return robot.box
    lo = list(robot.box.lo) if lo is None else lo
    hi = list(robot.box.hi) if hi is None else hi
    if len(lo) != robot.n_state or len(hi) != robot.n_state:
        raise DensnavError(
            f"--box-lo/--box-hi need {robot.n_state} values for robot {robot.name}, got "
            f"{len(lo)} and {len(hi)}"
        )
    try:
        return Box(tuple(lo), tuple(hi))
    except DensnavError as exc:
        raise DensnavError(f"--box-lo/--box-hi: {exc}") from None


def initial_states(spec: str, box: Box) -> InitialStates:
    """``--initial``: :func:`sim.excitation.parse_initial`'s specs, or ``problem:PATH.toml``
    (the ``[initial]`` density delta_0 of a navigation problem file, sampled by rejection)."""
    spec = spec.strip()
    if not spec.startswith("problem:"):
        return parse_initial(spec, box)
    path = spec.split(":", 1)[1]
    problem = NavigationProblem.from_toml(path)
    problem.box.check_dim(box.n, f"--initial {spec}")
    return InitialStates(box, problem.initial.pdf, name="problem", settings={"problem": str(path)})


def _run_import(args: argparse.Namespace) -> int:
    if args.from_csv:
        if not args.state_columns or not args.control_columns:
            raise DensnavError("--from-csv needs --state-columns and --control-columns")
        importers.import_csv(
            args.from_csv,
            args.out,
            state_columns=_names(args.state_columns),
            control_columns=_names(args.control_columns),
            xdot_columns=_names(args.xdot_columns),
            episode_column=args.episode_column,
            time_column=args.time_column,
            dt=args.dt,
            sampling=args.sampling,
            overwrite=args.overwrite,
        )
    else:
        importers.import_npz(
            args.from_npz,
            args.out,
            x_key=args.state_columns or "x",
            u_key=args.control_columns or "u",
            xdot_key=args.xdot_columns,
            episode_key=args.episode_column,
            time_key=args.time_column,
            dt=args.dt,
            sampling=args.sampling,
            overwrite=args.overwrite,
        )
    if not args.quiet:
        print(TrajectoryDataset.open(args.out).summary())
    return 0


def run(args: argparse.Namespace) -> int:
    """Execute ``densnav collect``; returns the exit status (130 if interrupted)."""
    if args.from_csv or args.from_npz:
        return _run_import(args)
    robot = load_robot(args.robot, state_kind=args.state_kind, flow=args.flow)
    box = _box(args, robot)
    noise = NoiseModel.build(
        robot.n_state, robot.n_inputs,
        x_std=parse_std(args.noise_x, box.widths, "--noise-x"),
        xdot_std=parse_std(args.noise_xdot, None, "--noise-xdot"),
        u_std=parse_std(args.noise_u, robot.u_max - robot.u_min, "--noise-u"),
    )
    excitation = default_excitation(robot, args.excitation, tau=args.ou_tau, std=args.ou_std)
    result = collect(
        args.out,
        robot,
        n_episodes=args.episodes,
        n_steps=args.steps,
        control_dt=args.control_dt,
        excitation=excitation,
        initial=initial_states(args.initial, box),
        box=box,
        seed=args.seed,
        threads=args.threads,
        batch=args.batch,
        overwrite=args.overwrite,
        progress=not args.quiet,
        noise=noise,
    )
    if not args.quiet:
        print(TrajectoryDataset.open(result.path).summary())
        print(
            f"  {result.n_truncated} episodes truncated at the box, {result.n_dropped} dropped; "
            f"{result.samples_per_second:,.0f} samples/s"
        )
    if result.n_dropped:
        print(
            f"densnav collect: warning: {result.n_dropped} of "
            f"{result.n_dropped + result.n_episodes} episodes were dropped: their first step "
            f"left the domain box lo={list(box.lo)} "
            f"hi={list(box.hi)}; widen it with --box-lo/--box-hi (for a full-state robot, the "
            "velocity bounds too) or start inside it with --initial",
            file=sys.stderr,
        )
    if result.interrupted:
        print(
            f"densnav collect: interrupted after {result.n_episodes} episodes; {result.path} is a "
            "valid dataset of the finished episodes",
            file=sys.stderr,
        )
        return 130
    return 0
