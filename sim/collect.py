"""Open-loop data collection with ``mujoco.rollout`` into a trajectory dataset.

Each episode starts at an initial state drawn from :class:`~sim.excitation.InitialStates`, holds
one excitation input per control period (zero-order hold over ``control_dt / timestep`` physics
steps) and records one row at the END of every period (``sampling = "end_of_hold"``): time
``t_k = (k + 1) dt``, the state ``x(t_k)``, ``xdot(t_k)`` (qvel, or (qvel, qacc) for a full-state
robot) and the input ``u_k`` held during the period, so that ``xdot_k ~ f(x_k, u_k)``.

Episodes run in batches through one ``mujoco.rollout.Rollout`` thread pool with one ``MjData`` per
thread. Episode ``k`` draws everything from its own RNG stream (``SeedSequence(seed)`` child
``k``), so the dataset is bit-identical whatever the thread count or batch size. An episode that
leaves the domain box is truncated before its first sample outside it (an episode whose first
sample is already outside is dropped and counted). Ctrl-C (SIGINT) stops after the current batch
and closes the store as a valid dataset (``status = "interrupted"``).

A robot in a flow (``robot.flow``) is stepped one physics step per ``rollout`` call, the
current's force recomputed between steps (:mod:`sim.flow`); a :class:`~sim.noise.NoiseModel`
adds sensor noise to the logged rows and input noise to what the actuators receive.
"""

from __future__ import annotations

import os
import signal
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import mujoco
import mujoco.rollout
import numpy as np

from densnav_data.dataset import CHUNK_ROWS, DatasetWriter
from densnav_data.errors import DensnavError, check_int
from densnav_data.geometry import Box
from densnav_data.progress import progress_bar
from densnav_data.provenance import provenance
from sim.excitation import Excitation, InitialStates, episode_rngs
from sim.flow import FLOW_CONTROL_SPEC, FlowForcing
from sim.noise import NoiseModel
from sim.robots import Robot, load_robot

DEFAULT_CONTROL_DT = 0.05
DEFAULT_BATCH = 128
FLOW_FORCING = (
    "qfrc_applied = c w(q + h/2 (u + w(q))) set before every physics step h (sim.flow)"
)


def available_cores() -> int:
    """CPU cores this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - non-Linux
        return max(1, os.cpu_count() or 1)


@dataclass
class CollectResult:
    """What :func:`collect` wrote."""

    path: Path
    n_episodes_requested: int
    n_episodes: int
    n_samples: int
    n_truncated: int
    n_dropped: int
    interrupted: bool
    seconds: float

    @property
    def samples_per_second(self) -> float:
        return self.n_samples / self.seconds if self.seconds > 0 else float("inf")


def default_excitation(robot: Robot, kind: str, tau: float = 0.5, std: float = 0.5) -> Excitation:
    """Excitation of ``kind`` over the robot's actuator ctrlrange (which must be finite)."""
    if not np.all(np.isfinite(robot.u_min)) or not np.all(np.isfinite(robot.u_max)):
        raise DensnavError(
            f"robot {robot.name}: actuators need a ctrlrange to be excited, got "
            f"{robot.u_min.tolist()}..{robot.u_max.tolist()}"
        )
    return Excitation(kind, tuple(robot.u_min), tuple(robot.u_max), tau=tau, std=std)


def substeps_for(robot: Robot, control_dt: float) -> int:
    """Physics steps per control period; ``control_dt`` must be a multiple of the timestep."""
    if not (isinstance(control_dt, int | float) and np.isfinite(control_dt) and control_dt > 0):
        raise DensnavError(f"control_dt must be a finite number > 0, got {control_dt!r}")
    h = robot.timestep
    s = int(round(control_dt / h))
    if s < 1 or abs(s * h - control_dt) > 1e-9 * max(control_dt, h):
        raise DensnavError(
            f"control_dt {control_dt:g} s must be a positive multiple of the physics timestep "
            f"{h:g} s of robot {robot.name}"
        )
    return s


class _StopFlag:
    """Turns the first SIGINT into a "stop after this batch" request (main thread only)."""

    def __init__(self) -> None:
        self.requested = False
        self._old = None

    def _handler(self, signum, frame) -> None:  # noqa: ARG002
        if self.requested:  # second Ctrl-C: abort now
            raise KeyboardInterrupt
        self.requested = True

    def __enter__(self) -> _StopFlag:
        if threading.current_thread() is threading.main_thread():
            self._old = signal.signal(signal.SIGINT, self._handler)
        return self

    def __exit__(self, *exc) -> None:
        if self._old is not None:
            signal.signal(signal.SIGINT, self._old)


def prepare_batch(
    robot: Robot,
    excitation: Excitation,
    initial: InitialStates,
    seed: int,
    first: int,
    count: int,
    n_steps: int,
    control_dt: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Initial states ``X0 (count, n)`` and inputs ``U (count, n_steps, m)`` of episodes
    ``first .. first + count - 1``, each from its own RNG stream (initial state drawn first)."""
    X0 = np.empty((count, robot.n_state))
    U = np.empty((count, n_steps, robot.n_inputs))
    for i, rng in enumerate(episode_rngs(seed, count, start=first)):
        X0[i] = initial.sample(rng)
        U[i] = excitation.sample(rng, n_steps, control_dt)
    return X0, U


def rollout_periods(
    pool: mujoco.rollout.Rollout,
    robot: Robot,
    datas: list,
    S0: np.ndarray,
    U: np.ndarray,
    substeps: int,
) -> np.ndarray:
    """Full states (count, n_steps, n_full) at the end of each control period.

    Inputs ``U (count, n_steps, m)`` are held over ``substeps`` physics steps each. Without a
    current: one ``rollout`` call for the whole batch. With ``robot.flow``: one call per physics
    step, ``qfrc_applied`` recomputed in between by :class:`~sim.flow.FlowForcing`.
    """
    model = robot.model
    warmstart = np.zeros((1, model.nv))
    if robot.flow is None:
        control = np.repeat(U, substeps, axis=1)
        state, _ = pool.rollout(model, datas, S0, control, initial_warmstart=warmstart)
        return state[:, substeps - 1 :: substeps, :]
    forcing = FlowForcing.for_robot(robot)
    qpos = robot.slices["qpos"]
    count, n_steps, m = U.shape
    out = np.empty((count, n_steps, S0.shape[1]))
    control = np.empty((count, 1, m + model.nv))
    step = np.empty((count, 1, S0.shape[1]))
    S = S0
    for k in range(n_steps):
        control[:, 0, :m] = U[:, k]
        for _ in range(substeps):
            control[:, 0, m:] = forcing.qfrc(S[:, qpos], U[:, k], robot.timestep)
            pool.rollout(model, datas, S, control, control_spec=FLOW_CONTROL_SPEC,
                         initial_warmstart=warmstart, state=step)
            S = step[:, 0].copy()
        out[:, k] = S
    return out


def collect(
    out: str | Path,
    robot: Robot | str = "velocity",
    *,
    n_episodes: int = 100,
    n_steps: int = 200,
    control_dt: float = DEFAULT_CONTROL_DT,
    excitation: Excitation | str = "uniform",
    initial: InitialStates | None = None,
    box: Box | None = None,
    seed: int = 0,
    threads: int | None = None,
    batch: int = DEFAULT_BATCH,
    overwrite: bool = False,
    progress: bool = True,
    chunk_rows: int = CHUNK_ROWS,
    noise: NoiseModel | None = None,
) -> CollectResult:
    """Collect ``n_episodes`` open-loop episodes of ``n_steps`` control periods into ``out``.

    Parameters
    ----------
    out
        Output zarr store; refused if it exists unless ``overwrite``.
    robot
        A :class:`~sim.robots.Robot`, a built-in name or an MJCF path.
    n_episodes, n_steps
        Number of episodes and of control periods (recorded rows) per episode.
    control_dt
        Control period (s); a multiple of the robot's physics timestep.
    excitation
        An :class:`~sim.excitation.Excitation` or a kind (``uniform``, ``ou``, ``zero``) over the
        actuator ctrlrange.
    initial
        Initial-state sampler; default uniform in ``box``.
    box
        Domain (default ``robot.box``); episodes are truncated where they leave it.
    seed
        Non-negative integer; same seed and settings give identical arrays.
    threads
        Rollout threads (default: all available cores). One ``MjData`` per thread.
    batch
        Episodes per ``mujoco.rollout`` call (and per Ctrl-C check).
    overwrite
        Replace an existing dataset at ``out``.
    progress
        Show a tqdm progress bar.
    chunk_rows
        Rows per zarr chunk / writer buffer.
    noise
        Sensor and input noise (:class:`~sim.noise.NoiseModel`; default none), seeded by
        ``seed`` per episode.

    Returns
    -------
    CollectResult

    Length: one loop over batches holds the writer, the stop flag and the SIGINT handler
    together, so that an interrupt always leaves a valid store; it is not split.
    """
    t_start = time.perf_counter()
    if not isinstance(robot, Robot):
        robot = load_robot(robot)
    check_int("seed", seed)
    for name, val in (("episodes", n_episodes), ("steps", n_steps), ("batch", batch)):
        if not isinstance(val, int | np.integer) or isinstance(val, bool) or val < 1:
            raise DensnavError(f"{name} must be an integer >= 1, got {val!r}")
    threads = available_cores() if threads is None else threads
    if not isinstance(threads, int | np.integer) or threads < 1:
        raise DensnavError(f"threads must be an integer >= 1, got {threads!r}")
    substeps = substeps_for(robot, control_dt)
    box = robot.box if box is None else box
    box.check_dim(robot.n_state, "collect box")
    if isinstance(excitation, str):
        excitation = default_excitation(robot, excitation)
    if excitation.m != robot.n_inputs:
        raise DensnavError(f"excitation has {excitation.m} inputs, robot has {robot.n_inputs}")
    initial = InitialStates(box) if initial is None else initial
    initial.box.check_dim(robot.n_state, "initial states box")
    noise = NoiseModel() if noise is None else noise
    for name, std, width in (("x_std", noise.x_std, robot.n_state),
                             ("xdot_std", noise.xdot_std, robot.n_state),
                             ("u_std", noise.u_std, robot.n_inputs)):
        if std is not None and len(std) != width:
            raise DensnavError(f"noise: {name} has {len(std)} values, robot has {width} columns")

    settings = {
        "n_episodes": int(n_episodes),
        "n_steps": int(n_steps),
        "control_dt": float(control_dt),
        "physics_timestep": robot.timestep,
        "substeps": substeps,
        "seed": int(seed),
        "batch": int(batch),
        "threads": int(threads),
    }
    xdot_source = "qvel" if robot.state_kind == "position" else "qvel,qacc(mj_forward)"
    writer = DatasetWriter(
        out,
        state_names=robot.state_names,
        control_names=robot.control_names,
        state_units=robot.state_units,
        control_units=robot.control_units,
        dt=float(control_dt),
        has_xdot=True,
        box=box,
        chunk_rows=chunk_rows,
        overwrite=overwrite,
        attrs={
            "robot": robot.describe(),
            "excitation": excitation.to_dict(),
            "initial": initial.to_dict(),
            "seed": int(seed),
            "sampling": "end_of_hold",
            "control_hold": "zero_order",
            "xdot_source": xdot_source,
            "truncation": "episodes end before their first sample outside the domain (of the "
            "true state)",
            "noise": noise.to_dict() if noise.active else None,
            "flow_forcing": None if robot.flow is None else FLOW_FORCING,
            "collection": settings,
            "provenance": provenance(**settings),
        },
    )

    model = robot.model
    datas = [mujoco.MjData(model) for _ in range(threads)]
    n_trunc = n_drop = 0
    interrupted = False
    done = 0
    bar = progress_bar(total=n_episodes, unit="episode", enabled=progress, desc="collect")
    try:
        with (
            _StopFlag() as stop,
            mujoco.rollout.Rollout(nthread=threads if threads > 1 else 0) as pool,
        ):
            while done < n_episodes:
                count = min(batch, n_episodes - done)
                X0, U = prepare_batch(
                    robot, excitation, initial, seed, done, count, n_steps, control_dt
                )
                S0 = robot.mj_from_state(X0)
                Ua = noise.applied_inputs(U, seed, done, robot.u_min, robot.u_max)
                S = rollout_periods(pool, robot, datas, S0, Ua, substeps)
                X = robot.state_from_mj(S)
                if robot.state_kind == "position":
                    Xdot = robot.qvel_from_mj(S)
                else:
                    Xdot = robot.xdot_from_mj(
                        S.reshape(-1, S.shape[-1]), Ua.reshape(-1, Ua.shape[-1])
                    ).reshape(X.shape)
                inside = box.contains(X.reshape(-1, robot.n_state)).reshape(count, n_steps)
                for i in range(count):
                    length = n_steps if inside[i].all() else int(np.argmin(inside[i]))
                    if length < n_steps:
                        n_trunc += 1
                    if length == 0:
                        n_drop += 1
                        continue
                    x, xd = noise.sensor(X[i, :length], Xdot[i, :length], seed, done + i)
                    writer.append_episode(x, U[i, :length], xd)
                done += count
                bar.update(count)
                if stop.requested and done < n_episodes:
                    interrupted = True
                    break
    except BaseException:  # an error, or a second Ctrl-C: the old store (or none) stays
        writer.abort()
        bar.close()
        raise
    bar.close()
    if writer.n_appended == 0:
        writer.abort()
        raise DensnavError(
            f"{out}: all {done} episodes left the domain box lo={list(box.lo)} "
            f"hi={list(box.hi)} at their first step and were dropped "
            "(give --box-lo/--box-hi or --initial inside it)"
        )
    try:
        writer.close("interrupted" if interrupted else "complete", episodes_attempted=done,
                     n_truncated=n_trunc, n_dropped=n_drop)
    except BaseException:  # Ctrl-C while publishing: the old store (or none) stays
        writer.abort()
        raise
    return CollectResult(
        path=writer.path,
        n_episodes_requested=int(n_episodes),
        n_episodes=writer.n_episodes,
        n_samples=writer.n_rows,
        n_truncated=n_trunc,
        n_dropped=n_drop,
        interrupted=interrupted,
        seconds=time.perf_counter() - t_start,
    )
