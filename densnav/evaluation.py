"""Honest evaluation of a navigation policy in MuJoCo closed loop.

Rollouts start from samples of delta_0 (normalised) and run on R copies of the robot in one
MuJoCo model (:func:`sim.batched.simulate_closed_loop`); :mod:`densnav.metrics` scores them
against the problem (objective with its tail, prediction, the open-loop reference bound of
:mod:`synthesis.reference` on a number of the initial states, safety, convergence, effort).
:meth:`EvaluationResult.save` writes the run folder: ``metrics.json``, the rerun recording and
the figure.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from densnav.figures import closed_loop_figure
from densnav.metrics import compute_metrics, format_metrics_table, write_metrics
from densnav.recording import write_recording
from densnav_data.artifact import read_artifact
from densnav_data.errors import DensnavError, check_int
from densnav_data.limits import MAX_ROLLOUTS, check_count, check_memory
from densnav_data.provenance import provenance
from sim.batched import simulate_closed_loop
from sim.robots import load_robot
from synthesis.actuation import analytic_operators
from synthesis.problem import NavigationProblem
from synthesis.reference import needs_transcription, reference_objective

#: initial states the reference is computed on, at most, when the problem needs the
#: transcription (seconds per state; the closed form takes all ``reference_rollouts``)
REFERENCE_TRANSCRIBED = 10


@dataclass
class EvaluationResult:
    """Metrics plus the rollouts they were computed from.

    Attributes
    ----------
    metrics
        JSON-able dict, keys in :data:`METRIC_KEYS`.
    rollouts
        :class:`sim.batched.ClosedLoopResult` of the R Monte-Carlo rollouts.
    series
        Time series (name -> (T + 1,) array) over ``rollouts.t`` for the recording.
    center_rollout
        (T + 1, n) trajectory from the centre of delta_0 (not part of the metrics), or None.
    problem, policy, robot
        What was evaluated.
    provenance
        Settings, seeds and versions.
    """

    metrics: dict[str, Any]
    rollouts: Any
    series: dict[str, np.ndarray]
    problem: Any
    policy: Any
    robot: Any
    center_rollout: np.ndarray | None = None
    provenance: dict[str, Any] = field(default_factory=dict)

    def table(self) -> str:
        """The metrics as an aligned text table."""
        return format_metrics_table(self.metrics)

    def save(
        self,
        run_dir: str | Path,
        *,
        recording: bool = True,
        figure: bool = True,
        extra_properties: dict[str, Any] | None = None,
    ) -> dict[str, Path]:
        """Write ``metrics.json``, ``recording.rrd`` and ``figure.png`` into ``run_dir``.

        Returns the paths written (keys ``metrics``, ``recording``, ``figure``).
        """
        run_dir = Path(run_dir)
        run_dir.mkdir(parents=True, exist_ok=True)
        out = {"metrics": write_metrics(run_dir / "metrics.json", self.metrics, self.provenance)}
        if recording:
            extra = dict(extra_properties or {})
            if extra.get("dataset") is None:
                extra["dataset"] = dataset_provenance(self.policy)
            out["recording"] = write_recording(run_dir / "recording.rrd", self,
                                               extra_properties=extra)
        if figure:
            out["figure"] = closed_loop_figure(self, run_dir / "figure.png")
        return out


# ----------------------------------------------------------------------------- helpers
def dataset_provenance(policy) -> dict[str, Any] | None:
    """The dataset summary behind a controller, if it can be traced.

    A ``DensityController`` records its operators as ``operator_model:PATH:mode`` in its
    provenance; the operator-model artifact at PATH holds the data summary (path, samples,
    episodes, dt, robot model hash, seed). None when there is no such trail (analytic model,
    baseline policy, moved file)."""
    prov = getattr(policy, "provenance", None) or {}
    ops = str((prov.get("settings") or {}).get("operators", ""))
    if not ops.startswith("operator_model:"):
        return {"operators": ops} if ops else None
    model_path = ops[len("operator_model:"):].rsplit(":", 1)[0]
    try:
        header = read_artifact(model_path, "operator_model").header
    except DensnavError:
        return {"operators": ops, "note": "operator-model file not found"}
    return {"operators": ops, **(header.get("data") or {})}


def _center_of(initial, box) -> np.ndarray | None:
    c = getattr(initial, "center", None)
    if c is None:
        spec = getattr(initial, "spec", {}) or {}
        c = spec.get("center")
    if c is None:
        return None
    c = np.asarray(c, dtype=float).reshape(-1)
    if c.shape[0] != box.n or not box.contains(c[None])[0]:
        return None
    return c


def problem_fingerprint(problem_dict: dict[str, Any]) -> dict[str, Any]:
    """The parts of a problem that decide what a controller was synthesised for."""
    keys = ("domain", "initial", "objective", "unsafe", "u_max", "equilibrium")
    return {k: problem_dict.get(k) for k in keys}


def check_controller_matches(problem, controller, *, where: str = "controller") -> None:
    """Raise :class:`DensnavError` if ``controller.problem`` differs from ``problem``.

    Compares the domain, delta_0, objective, unsafe sets, u_max and equilibrium (numbers
    compared with a relative tolerance of 1e-9); names and descriptions may differ.
    """
    theirs = getattr(controller, "problem", None)
    if theirs is None:
        return
    if hasattr(theirs, "to_dict"):
        theirs = theirs.to_dict()
    ours = problem.to_dict()
    if "equilibrium" not in ours:
        ours = dict(ours, equilibrium=list(map(float, problem.equilibrium)))
    if "equilibrium" not in theirs:
        theirs = dict(theirs, equilibrium=[0.0] * problem.box.n)
    a, b = problem_fingerprint(ours), problem_fingerprint(theirs)
    for key in a:
        if not _same(a[key], b[key]):
            raise DensnavError(
                f"{where}: was synthesised for another problem ({key}: {_short(b[key])} in the "
                f"controller, {_short(a[key])} in the problem file)"
            )


def _same(x: Any, y: Any) -> bool:
    if isinstance(x, dict) and isinstance(y, dict):
        return set(x) == set(y) and all(_same(x[k], y[k]) for k in x)
    if isinstance(x, (list, tuple)) and isinstance(y, (list, tuple)):
        return len(x) == len(y) and all(_same(a, b) for a, b in zip(x, y, strict=True))
    if isinstance(x, (int, float)) and isinstance(y, (int, float)) and not isinstance(x, bool):
        return math.isclose(float(x), float(y), rel_tol=1e-9, abs_tol=1e-12)
    if isinstance(x, dict) and isinstance(y, list) or isinstance(y, dict) and isinstance(x, list):
        a = x if isinstance(x, list) else [x]
        b = y if isinstance(y, list) else [y]
        return _same(a, b)
    return x == y


def _short(v: Any) -> str:
    s = json.dumps(v, sort_keys=True, default=str)
    return s if len(s) <= 80 else s[:77] + "..."


# ----------------------------------------------------------------------------- evaluate
def reference_count(problem: NavigationProblem, requested: int, transcribed: int) -> int:
    """How many initial states the reference is computed on: ``requested``, but at most
    ``transcribed`` when the problem needs the numerical transcription (seconds per state;
    :func:`synthesis.reference.needs_transcription`). A count, never a time budget."""
    return min(int(requested), int(transcribed)) if needs_transcription(problem) else int(
        requested)


def _reference_values(problem: NavigationProblem, X0: np.ndarray, n_ref: int, policy: Any,
                      control_dt: float, horizon: float
                      ) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Reference values on the first ``n_ref`` initial states, and their indices; (None,
    None) when there are none or the reference fails. Robots other than the single integrator
    get their analytic model's fields and the closed loop's accounting (inputs held for
    ``control_dt``, ``horizon`` plus the tail); the evaluated ``policy`` is one of the
    reference's starts, as in ``densnav bench``."""
    n_ref = min(int(n_ref), X0.shape[0])
    if n_ref <= 0:
        return None, None
    kwargs: dict[str, Any] = {"horizon": None, "start_policies": [policy],
                              "control_dt": float(control_dt), "eval_horizon": float(horizon)}
    if not problem.robot_kind.single_integrator:
        kwargs["fields_fn"] = analytic_operators(problem).fields
    try:
        vals = np.asarray(reference_objective(problem, X0[:n_ref], **kwargs), dtype=float)
    except DensnavError:
        return None, None
    if not np.all(np.isfinite(vals)):
        return None, None
    return vals, np.arange(vals.shape[0])


def _positive(name: str, value: Any) -> float:
    """``value`` as a finite float > 0, or a :class:`DensnavError` naming ``name``."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        v = float("nan")
    if not (math.isfinite(v) and v > 0):
        raise DensnavError(f"{name} must be a finite number > 0, got {value!r}")
    return v


def rollout_count(requested: int | None, problem: NavigationProblem) -> int:
    """``--rollouts``: the requested count, else the problem's ``[evaluation] n_rollouts``,
    else 500 (0 is refused, not taken as "the default")."""
    if requested is None:
        requested = (getattr(problem, "evaluation", {}) or {}).get("n_rollouts", 500)
    n = check_int("rollouts", requested, minimum=2)
    check_count("rollouts", n, MAX_ROLLOUTS, "evaluate in several runs with different --seed")
    return n


def check_rollouts(n_rollouts: int, horizon: float, control_dt: float, n: int, m: int) -> None:
    """Refuse ``n_rollouts`` below 2 (no standard error) or above the limits of
    :mod:`densnav_data.limits` (count, and memory of the trajectories and their metrics)."""
    check_int("n_rollouts", n_rollouts, minimum=2)
    check_count("n_rollouts", n_rollouts, MAX_ROLLOUTS)
    steps = max(1, round(horizon / control_dt)) + 1
    # states and inputs of every rollout, and about two copies of them in the metrics
    check_memory(f"evaluation of {n_rollouts:,} rollouts x {steps:,} steps",
                 3.0 * 8 * n_rollouts * steps * (n + m),
                 "use fewer --rollouts, a shorter --horizon or a longer --control-dt")


def interval_metrics(policy: Any, achieved: float) -> dict[str, Any]:
    """``objective_predicted_interval`` and ``objective_mc_in_interval`` from the bootstrap
    interval a controller records in ``info["objective_interval"]`` (null without one)."""
    interval = (getattr(policy, "info", None) or {}).get("objective_interval")
    if not interval:
        return {"objective_predicted_interval": None, "objective_mc_in_interval": None}
    lo, hi = float(interval["lo"]), float(interval["hi"])
    return {"objective_predicted_interval": [lo, hi],
            "objective_mc_in_interval": bool(lo <= achieved <= hi)}


def evaluate(
    problem,
    policy,
    *,
    robot=None,
    n_rollouts: int = 500,
    horizon: float | None = None,
    control_dt: float | None = None,
    seed: int = 0,
    objective_predicted: float | None = None,
    convergence_radius: float | None = None,
    reference_rollouts: int = 200,
    reference_transcribed: int = REFERENCE_TRANSCRIBED,
    substeps: int | None = None,
    timestep: float | None = None,
    progress: bool = True,
    check_problem: bool = True,
    X0: np.ndarray | None = None,
) -> EvaluationResult:
    """Evaluate ``policy`` on ``problem`` in MuJoCo closed loop from samples of delta_0.

    Parameters
    ----------
    problem
        A :class:`synthesis.problem.NavigationProblem`.
    policy
        Any ``policy(X (N, n), t) -> U (N, m)``; a ``DensityController`` also provides
        ``objective_predicted`` and ``problem`` (checked against ``problem``).
    robot
        A :class:`sim.robots.Robot`, a robot name/path, or None for ``problem.robot``.
    n_rollouts
        R, the number of samples of delta_0.
    horizon, control_dt
        Simulated time and control period; default the problem's ``[evaluation]`` section, else
        T = 500 (tail e^{-5} for lambda = 0.01, and bounded) and 0.1 s.
    seed
        Seed of the initial-state sampling (same seed, same bits).
    objective_predicted
        Overrides ``policy.objective_predicted``.
    convergence_radius
        Ball around the equilibrium counted as converged (default 5% of the largest width).
    reference_rollouts, reference_transcribed
        The open-loop reference is computed on the first ``reference_rollouts`` initial states
        (0: skip), on at most ``reference_transcribed`` of them when the problem needs the
        numerical transcription (obstacles, other dynamics: seconds per state);
        ``reference_rollouts`` in the metrics says how many.
    substeps, timestep
        Physics resolution (see :func:`sim.batched.simulate_closed_loop`; default ``auto``).
    progress
        Progress bars.
    check_problem
        Raise if ``policy.problem`` differs from ``problem``.
    X0
        (R, n) initial states to use instead of sampling delta_0 (they must be draws from
        delta_0 / mass for the objective to be unbiased); ``n_rollouts`` is then ignored.

    Returns
    -------
    EvaluationResult
    """
    ev = getattr(problem, "evaluation", {}) or {}
    horizon = _positive("horizon", horizon if horizon is not None else ev.get("horizon", 500.0))
    control_dt = _positive("control_dt",
                           control_dt if control_dt is not None else ev.get("control_dt", 0.1))
    check_int("seed (--seed)", seed)
    if convergence_radius is not None:
        _positive("convergence radius (--radius)", convergence_radius)
    if substeps is not None:
        check_int("substeps (--substeps)", substeps, minimum=1)
    check_int("reference rollouts (--reference-rollouts)", reference_rollouts)
    check_int("reference transcribed (--reference-transcribed)", reference_transcribed)
    if X0 is None:
        check_rollouts(n_rollouts, horizon, control_dt, problem.box.n, len(problem.u_max))
    if robot is None or isinstance(robot, (str, Path)):
        robot = load_robot(str(robot) if robot is not None else problem.robot)
    if robot.n_state != problem.box.n:
        raise DensnavError(
            f"robot {robot.name}: state dimension {robot.n_state} does not match the problem's "
            f"domain dimension {problem.box.n}"
        )
    if check_problem:
        check_controller_matches(problem, policy)
    if objective_predicted is None:
        objective_predicted = getattr(policy, "objective_predicted", None)
    if X0 is None:
        rng = np.random.default_rng(seed)
        X0 = np.asarray(problem.initial.sample(rng, int(n_rollouts)), dtype=float)
    else:
        X0 = np.array(X0, dtype=float, ndmin=2)
        if X0.ndim != 2 or X0.shape[1] != problem.box.n or X0.shape[0] < 2:
            raise DensnavError(f"X0: expected shape (R >= 2, {problem.box.n}), got {X0.shape}")
        n_rollouts = X0.shape[0]
    center = _center_of(problem.initial, problem.box)
    X0_all = X0 if center is None else np.vstack([X0, center[None]])
    sim = simulate_closed_loop(
        robot, policy, X0_all, horizon, control_dt, progress=progress,
        substeps=substeps, timestep=timestep,
    )
    center_traj = None
    if center is not None:
        center_traj = sim.X[-1].copy()
        sim.X = sim.X[:-1]
        sim.U = sim.U[:-1]
    ref, ref_idx = _reference_values(
        problem, X0, reference_count(problem, reference_rollouts, reference_transcribed),
        policy, control_dt, horizon)
    metrics, series = compute_metrics(
        problem, sim, objective_predicted=objective_predicted,
        convergence_radius=convergence_radius, reference=ref, reference_index=ref_idx, seed=seed,
    )
    metrics |= interval_metrics(policy, metrics["objective_mc"])
    prov = provenance(
        problem=problem.name, robot=robot.name, robot_model_hash=robot.model_hash,
        n_rollouts=int(n_rollouts), horizon=horizon, control_dt=control_dt, seed=int(seed),
        substeps=sim.substeps, physics_timestep=sim.timestep,
        policy=type(policy).__name__,
    )
    return EvaluationResult(
        metrics=metrics, rollouts=sim, series=series, problem=problem, policy=policy,
        robot=robot, center_rollout=center_traj, provenance=prov,
    )
