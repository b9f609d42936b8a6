"""Benchmark: densnav's collection path (to a dataset on disk) against bare ``mujoco.rollout``.

Both run in this process on the same model, episodes, steps, control period, batch size and
thread count. The baseline is the bare ``Rollout.rollout`` call on pre-built initial states and
inputs (one MjData per thread, persistent pool); densnav's path is ``sim.collect.collect``
end to end (RNG streams, zero-order-hold inputs, rollout, state extraction, truncation check,
zarr writes with compression). A huge box is used so no episode is truncated and both paths
produce the same number of samples. Best of ``--repeats`` runs each, interleaved.

Usage: python tests/benchmarks/bench_collect.py [--episodes 1000] [--steps 200] [--threads N]
"""

from __future__ import annotations

import os

PINNED = {v: os.environ.setdefault(v, "1") for v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")}

import argparse  # noqa: E402
import shutil  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import mujoco  # noqa: E402
import mujoco.rollout  # noqa: E402
import numpy as np  # noqa: E402

from densnav_data.geometry import Box  # noqa: E402
from sim.collect import available_cores, collect, prepare_batch, substeps_for  # noqa: E402
from sim.excitation import Excitation, InitialStates  # noqa: E402
from sim.robots import load_robot  # noqa: E402


def bare_rollout(robot, X0, U, substeps, threads, batch) -> float:
    """Seconds for bare mujoco.rollout over all batches (inputs prepared beforehand)."""
    model = robot.model
    datas = [mujoco.MjData(model) for _ in range(threads)]
    S0 = robot.mj_from_state(X0)
    controls = [np.repeat(U[i : i + batch], substeps, axis=1) for i in range(0, len(X0), batch)]
    with mujoco.rollout.Rollout(nthread=threads if threads > 1 else 0) as pool:
        t0 = time.perf_counter()
        for j, i in enumerate(range(0, len(X0), batch)):
            pool.rollout(model, datas, S0[i : i + batch], controls[j])
        return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robot", default="velocity")
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--control-dt", type=float, default=0.05)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--batch", type=int, default=128)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()

    robot = load_robot(args.robot)
    threads = args.threads or available_cores()
    substeps = substeps_for(robot, args.control_dt)
    box = Box.cube(robot.n_state, 1e6)  # no truncation: both paths make the same samples
    exc = Excitation("uniform", tuple(robot.u_min), tuple(robot.u_max))
    init = InitialStates(robot.box)
    X0, U = prepare_batch(robot, exc, init, 0, 0, args.episodes, args.steps, args.control_dt)
    samples = args.episodes * args.steps

    tmp = Path(tempfile.mkdtemp(prefix="bench_collect_"))
    t_bare, t_dn = [], []
    try:
        for r in range(args.repeats):
            t_bare.append(bare_rollout(robot, X0, U, substeps, threads, args.batch))
            res = collect(
                tmp / f"run{r}.zarr",
                robot,
                n_episodes=args.episodes,
                n_steps=args.steps,
                control_dt=args.control_dt,
                excitation=exc,
                initial=init,
                box=box,
                seed=0,
                threads=threads,
                batch=args.batch,
                progress=False,
            )
            assert res.n_samples == samples, (res.n_samples, samples)
            t_dn.append(res.seconds)
        disk = sum(f.stat().st_size for f in (tmp / "run0.zarr").rglob("*") if f.is_file())
    finally:
        shutil.rmtree(tmp, ignore_errors=True)

    bare, dn = samples / min(t_bare), samples / min(t_dn)
    print(
        f"pinned: {', '.join(f'{k}={v}' for k, v in PINNED.items())}; mujoco {mujoco.__version__}"
    )
    print(
        f"model {robot.name} (timestep {robot.timestep:g} s, control dt {args.control_dt:g} s, "
        f"{substeps} substeps), episodes {args.episodes}, steps {args.steps}, "
        f"batch {args.batch}, threads {threads}, best of {args.repeats}"
    )
    print(f"{'path':<38} {'seconds':>9} {'samples/s':>12} {'physics steps/s':>16}")
    for name, t in (
        ("bare mujoco.rollout", min(t_bare)),
        ("densnav collect -> zarr on disk", min(t_dn)),
    ):
        print(f"{name:<38} {t:9.3f} {samples / t:12,.0f} {samples * substeps / t:16,.0f}")
    print(f"ratio densnav / bare = {dn / bare:.3f}  (target >= 0.7); dataset {disk / 1e6:.2f} MB")


if __name__ == "__main__":
    main()
