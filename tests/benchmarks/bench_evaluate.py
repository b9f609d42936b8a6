"""Benchmark: batched MuJoCo closed loop (one MjModel, R copies) against a per-robot Python loop.

1,000 rollouts x 2,500 control steps of the velocity robot under the saturated proportional
policy u = sat(5 (c - x)) (control period 0.2 s, horizon 500 s), both in this process. The loop
baseline (one MjModel/MjData per robot, the policy called on one state per step) is timed on a
subset of the rollouts and scaled linearly to 1,000 (it is a per-robot loop, so its cost is
linear in R); the subset's trajectories are checked against the batched ones.

Usage: python tests/benchmarks/bench_evaluate.py [--rollouts R] [--steps S] [--loop-subset K]
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"
os.environ.setdefault("CI", "1")

import argparse  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from sim.batched import simulate_closed_loop, simulate_loop_reference  # noqa: E402
from sim.batched_robot import BatchedRobot  # noqa: E402
from sim.robots import load_robot  # noqa: E402
from synthesis.controller import DensityController  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rollouts", type=int, default=1000)
    ap.add_argument("--steps", type=int, default=2500)
    ap.add_argument("--control-dt", type=float, default=0.2)
    ap.add_argument("--loop-subset", type=int, default=40)
    ap.add_argument("--controller", default=None,
                    help="a controller artifact to use as the policy instead of P-control")
    args = ap.parse_args()

    pinned = {v: os.environ[v] for v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS",
                                          "MKL_NUM_THREADS")}
    print(f"BLAS threads pinned: {pinned}")
    print(f"python {platform.python_version()}, numpy {np.__version__}, mujoco {mujoco.__version__}"
          f", cores {os.cpu_count()}, load avg {os.getloadavg()[0]:.1f}")
    robot = load_robot("velocity")
    c = np.array([0.5, -0.5])

    def policy(X, t):
        return np.clip(5.0 * (c - X), -1.0, 1.0)

    name = "u = sat(5 (c - x))"
    if args.controller:

        policy = DensityController.load(args.controller)  # noqa: F811
        name = repr(policy)
    print(f"policy: {name}")

    R, S, dt = args.rollouts, args.steps, args.control_dt
    horizon = S * dt
    X0 = np.random.default_rng(0).uniform(-1, 1, (R, 2))

    t0 = time.perf_counter()
    build = BatchedRobot(robot, R).build_seconds
    t_build = time.perf_counter() - t0
    res = simulate_closed_loop(robot, policy, X0, horizon, dt, progress=False)
    t_batched = res.build_seconds + res.wall_seconds
    K = min(args.loop_subset, R)
    t0 = time.perf_counter()
    ref = simulate_loop_reference(robot, policy, X0[:K], horizon, dt, substeps=res.substeps)
    t_loop_subset = time.perf_counter() - t0
    t_loop = t_loop_subset * R / K
    err = float(np.max(np.abs(ref - res.X[:K])))

    print(f"\nclosed loop: {R} rollouts x {S} control steps (dt {dt} s, horizon {horizon:g} s), "
          f"{res.substeps} physics step(s) of {res.timestep:g} s per period (implicitfast, "
          f"servo tau {robot.time_constant:g} s)")
    print(f"model build (R copies via MjSpec): {build:.3f} s (separate timing {t_build:.3f} s)")
    print()
    print(f"{'method':<42} {'seconds':>10} {'us/robot-step':>14}")
    print("-" * 68)
    print(f"{'batched (1 MjModel, build + loop)':<42} {t_batched:>10.3f} "
          f"{1e6 * t_batched / (R * S):>14.3f}")
    print(f"{'per-robot Python loop (scaled from ' + str(K) + ')':<42} {t_loop:>10.3f} "
          f"{1e6 * t_loop / (R * S):>14.3f}")
    print("-" * 68)
    ratio = t_loop / t_batched
    print(f"speed-up {ratio:.1f}x   (target >= 10x; batched target <= 5 s: "
          f"{'met' if t_batched <= 5 else 'NOT met'})")
    print(f"max |X_batched - X_loop| on the subset: {err:.2e}")
    print(f"loop subset measured: {K} rollouts in {t_loop_subset:.3f} s, scaled x{R / K:g}")


if __name__ == "__main__":
    main()
