"""Honest evaluation of a navigation policy in MuJoCo closed loop.

Rollouts start from samples of delta_0 (normalised), run on R copies of the robot in one MuJoCo
model (:func:`sim.batched.simulate_closed_loop`) and are scored against the problem:

* the Monte-Carlo objective ``J = (int delta_0) E[ int_0^inf sum_i w_i(t) b_i(x(t)) dt ]``:
  the integral over the horizon by the trapezoid rule at the control instants, plus the tail
  beyond the horizon estimated with the state frozen at ``x(T)``
  (``sum_i b_i(x(T)) int_T^inf w_i``); the tail is also bounded,
  ``|tail| <= sum_i max|b_i| int_T^inf |w_i|``, so the truncated value +- this bound brackets the
  true one whatever the trajectories do after T;
* the program's predicted objective beside it, and the open-loop reference bound
  (``synthesis.reference``, when that module is available) with the optimality ratio;
* safety per unsafe set: fraction of rollouts that enter it and the occupation of eq. (9),
  ``int_0^T int 1_{X_a}(phi_t(x)) delta_0(x) dx dt``, against its gamma;
* convergence: fraction within ``radius`` of the equilibrium at the horizon and the time to get
  there (first time after which the rollout stays inside);
* control effort ``E[int ||u||^2 dt]`` and ``max |u|``.

Metric keys written to ``metrics.json`` are documented in :data:`METRIC_KEYS`.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import scipy.linalg

from densnav_data.errors import DensnavError
from densnav_data.provenance import provenance

#: Documentation of every key of ``metrics.json`` (name -> meaning).
METRIC_KEYS: dict[str, str] = {
    "n_rollouts": "number of Monte-Carlo rollouts R (samples of delta_0 / int delta_0)",
    "horizon": "simulated time T (s)",
    "control_dt": "control period (s), zero-order hold",
    "physics_timestep": "MuJoCo timestep used (s)",
    "substeps": "physics steps per control period",
    "physics_exact_at_control_dt": "whether one physics step per control period was measured "
    "exact for this robot (sim.batched.physics_resolution; null when the caller set the "
    "resolution); if not, the physics runs at the robot's own MJCF timestep",
    "physics_resolution": "why the physics runs at physics_timestep (the probe's measured "
    "deviations, or the caller's choice)",
    "seed": "seed of the initial-state sampling",
    "initial_mass": "int delta_0 dx (the objective is mass x mean per-rollout value)",
    "objective_mc": "Monte-Carlo objective: truncated integral + frozen-state tail estimate",
    "objective_mc_stderr": "standard error of objective_mc (mass x std / sqrt(R))",
    "objective_mc_truncated": "Monte-Carlo objective over [0, T] only",
    "objective_tail_estimate": "tail beyond T with the state frozen at x(T) (part of objective_mc)",
    "objective_tail_bound": "bound on |tail beyond T| (mass x sum_i max|b_i| int_T^inf |w_i|); "
    "null (infinite) when a weight does not decay, and objective_tail_estimate is then null and "
    "objective_mc holds the decaying terms' tails only",
    "objective_predicted": "objective predicted by the program (null if unknown)",
    "objective_relative_gap": "(objective_mc - objective_predicted) / |objective_predicted|",
    "objective_reference": "open-loop reference bound (mass x mean per-rollout optimum), "
    "if synthesis.reference is available",
    "optimality_ratio": "sum of achieved / sum of reference values on the same initial states",
    "reference_rollouts": "number of initial states the reference was computed on",
    "unsafe": "per unsafe set: name, gamma, entry_fraction, occupation (eq. 9 over [0, T], "
    "undiscounted), occupation_stderr, occupation_discounted (weighted by w_1(t) / w_1(0), the "
    "measure the program's rho constrains), satisfied (occupation_discounted <= gamma, and "
    "entry_fraction == 0 when gamma = 0)",
    "unsafe_entry_fraction": "fraction of rollouts entering any unsafe set",
    "unsafe_occupation": "sum over unsafe sets of the eq. (9) occupation",
    "safety_satisfied": "every unsafe set satisfied",
    "convergence_radius": "radius of the ball around the equilibrium counted as converged",
    "converged_fraction": "fraction of rollouts within the radius at the horizon",
    "time_to_converge_median": "median over converged rollouts of the time after which they stay "
    "inside the radius (null if none converged)",
    "time_to_converge_mean": "mean of the same (null if none converged)",
    "control_effort": "mean over rollouts of int_0^T ||u||^2 dt",
    "max_abs_u": "max |u_j| over all rollouts, times and inputs (as commanded by the policy)",
    "u_max": "the problem's control bound",
    "left_domain_fraction": "fraction of rollouts leaving the domain box (tolerance 1e-6)",
    "wall_seconds": "wall time of the batched closed loop (s)",
}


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
            from densnav_data.recording import write_recording

            extra = dict(extra_properties or {})
            if extra.get("dataset") is None:
                extra["dataset"] = dataset_provenance(self.policy)
            out["recording"] = write_recording(run_dir / "recording.rrd", self,
                                               extra_properties=extra)
        if figure:
            from densnav_data.figures import closed_loop_figure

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
        from densnav_data.artifact import read_artifact

        header = read_artifact(model_path, "operator_model").header
    except DensnavError:
        return {"operators": ops, "note": "operator-model file not found"}
    return {"operators": ops, **(header.get("data") or {})}


def _json_number(v: Any) -> Any:
    if isinstance(v, (np.floating, float)):
        return float(v) if math.isfinite(float(v)) else None
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, (np.bool_,)):
        return bool(v)
    if isinstance(v, dict):
        return {k: _json_number(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_json_number(x) for x in v]
    return v


def write_metrics(path: Path, metrics: dict[str, Any], prov: dict[str, Any] | None = None) -> Path:
    """Write ``metrics.json`` (metrics, key documentation and provenance), atomically."""
    doc = {
        "schema": "densnav.metrics",
        "schema_version": 1,
        "metrics": _json_number(metrics),
        "keys": {k: METRIC_KEYS[k] for k in metrics if k in METRIC_KEYS},
        "provenance": _json_number(prov or {}),
    }
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(doc, indent=2, sort_keys=False, allow_nan=False) + "\n")
    tmp.replace(path)
    return path


def read_metrics(path: str | Path) -> dict[str, Any]:
    """The ``metrics`` mapping of a ``metrics.json`` file (or of a run folder)."""
    path = Path(path)
    if path.is_dir():
        path = path / "metrics.json"
    if not path.is_file():
        raise DensnavError(f"{path}: no metrics.json")
    try:
        doc = json.loads(path.read_text())
        return doc["metrics"]
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise DensnavError(f"{path}: not a densnav metrics file ({exc})") from exc


def format_metrics_table(metrics: dict[str, Any]) -> str:
    """Aligned ``key  value`` lines; unsafe sets get one line each."""
    lines = []
    width = max(len(k) for k in metrics) if metrics else 10
    for key, value in metrics.items():
        if key == "unsafe":
            for u in value:
                ok = "ok" if u.get("satisfied") else "VIOLATED"
                lines.append(
                    f"{'unsafe ' + str(u['name']):<{width}}  entry {u['entry_fraction']:.4f}  "
                    f"occupation {_fmt(u['occupation'])} (gamma {u['gamma']:g}) {ok}"
                )
            continue
        lines.append(f"{key:<{width}}  {_fmt(value)}")
    return "\n".join(lines)


def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return str(v)
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        v = float(v)
        if not math.isfinite(v):
            return str(v)
        return f"{v:.6g}"
    return str(v)


def weight_tail_integrals(problem, T: float) -> np.ndarray:
    """``int_T^inf w_i(t) dt`` for every objective term (state-space closed form; nan if growing).

    With ``s' = F s``, ``w = e . s``: ``int_T^inf w = -e F^{-1} expm(F T) s0`` when F is Hurwitz.
    """
    out = []
    for term in problem.terms:
        w = term.weight
        F, s0, e = np.asarray(w.F), np.asarray(w.s0), np.asarray(w.e)
        if np.max(np.linalg.eigvals(F).real) >= 0:
            out.append(np.nan)
            continue
        sT = scipy.linalg.expm(F * T) @ s0
        out.append(float(-e @ np.linalg.solve(F, sT)))
    return np.asarray(out)


def weight_tail_abs_bounds(problem, T: float) -> np.ndarray:
    """Upper bounds on ``int_T^inf |w_i(t)| dt`` (inf when a weight does not decay)."""
    return np.asarray([float(term.weight.tail_abs_bound(T)) for term in problem.terms])


def basis_max_abs(problem) -> np.ndarray:
    """``max |b_i|`` per term: the basis' own bound, else a fine grid on the domain."""
    out = []
    grid = None
    for term in problem.terms:
        bound = getattr(term.basis, "max_abs", None)
        if bound is None or not math.isfinite(float(bound)):
            if grid is None:
                grid = problem.box.grid(101 if problem.box.n <= 2 else 15)
            bound = float(np.max(np.abs(term.basis(grid))))
        out.append(float(bound))
    return np.asarray(out)


def trajectory_objective(problem, t: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-rollout objective over [0, T] (trapezoid) and the frozen-state tail estimate.

    Parameters
    ----------
    problem
        The navigation problem.
    t
        (T + 1,) sample times.
    X
        (R, T + 1, n) states at ``t``.

    Returns
    -------
    truncated, tail
        Each (R,). Terms whose weight does not decay have no finite tail and contribute 0 to
        ``tail`` (``compute_metrics`` then reports the tail as unbounded).
    """
    R, K, n = X.shape
    W = problem.weights(t)  # (K, n_terms)
    B = problem.bases(X.reshape(-1, n)).reshape(R, K, -1)  # (R, K, n_terms)
    m = np.einsum("rki,ki->rk", B, W)
    truncated = np.trapezoid(m, t, axis=1)
    tails = weight_tail_integrals(problem, float(t[-1]))
    # non-decaying weights (no finite tail): their tail is left out, see compute_metrics
    tail = B[:, -1, :] @ np.nan_to_num(tails, nan=0.0)
    return truncated, tail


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


def _first_stay_time(inside: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Per row, the first time after which ``inside`` stays True to the end (nan if not at end)."""
    R, K = inside.shape
    # index of the last False; stays inside from the next sample on
    rev = inside[:, ::-1]
    n_tail_true = np.where(rev.all(axis=1), K, np.argmin(rev, axis=1))
    first = K - n_tail_true
    out = np.full(R, np.nan)
    ok = n_tail_true > 0
    out[ok] = t[np.minimum(first[ok], K - 1)]
    return out


# ----------------------------------------------------------------------------- metrics
def compute_metrics(
    problem,
    rollouts,
    *,
    objective_predicted: float | None = None,
    convergence_radius: float | None = None,
    reference: np.ndarray | None = None,
    reference_index: np.ndarray | None = None,
    seed: int | None = None,
) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Metrics (see :data:`METRIC_KEYS`) and time series from closed-loop rollouts.

    Parameters
    ----------
    problem
        The navigation problem.
    rollouts
        :class:`sim.batched.ClosedLoopResult`; ``X0`` must be samples of delta_0 / mass.
    objective_predicted
        The program's prediction (or None).
    convergence_radius
        Radius around the equilibrium (default 5% of the largest domain width).
    reference, reference_index
        Per-initial-state reference values and the rollout indices they belong to.
    seed
        Recorded.
    """
    t, X, U = rollouts.t, rollouts.X, rollouts.U
    R, K, n = X.shape
    mass = float(problem.initial.mass)
    dt = float(rollouts.control_dt)
    T = float(t[-1])
    sqrtR = math.sqrt(R)

    def stderr(v: np.ndarray) -> float:
        return float(np.std(v, ddof=1) / sqrtR) if R > 1 else float("nan")

    physics = (getattr(rollouts, "settings", None) or {}).get("physics") or {}
    trunc, tail = trajectory_objective(problem, t, X)
    total = trunc + tail
    tail_bound = float(np.sum(basis_max_abs(problem) * weight_tail_abs_bounds(problem, T)))
    tail_complete = bool(np.all(np.isfinite(weight_tail_integrals(problem, T))))
    metrics: dict[str, Any] = {
        "n_rollouts": R,
        "horizon": T,
        "control_dt": dt,
        "physics_timestep": float(rollouts.timestep),
        "substeps": int(rollouts.substeps),
        "physics_exact_at_control_dt": physics.get("exact_at_control_dt"),
        "physics_resolution": physics.get("reason"),
        "seed": seed,
        "initial_mass": mass,
        "objective_mc": mass * float(np.mean(total)),
        "objective_mc_stderr": mass * stderr(total),
        "objective_mc_truncated": mass * float(np.mean(trunc)),
        "objective_tail_estimate": mass * float(np.mean(tail)) if tail_complete else None,
        "objective_tail_bound": mass * tail_bound,
        "objective_predicted": None if objective_predicted is None else float(objective_predicted),
        "objective_relative_gap": None,
    }
    if objective_predicted is not None and float(objective_predicted) != 0:
        pred = float(objective_predicted)
        metrics["objective_relative_gap"] = (metrics["objective_mc"] - pred) / abs(pred)
    metrics["objective_reference"] = None
    metrics["optimality_ratio"] = None
    metrics["reference_rollouts"] = 0
    if reference is not None and reference_index is not None and len(reference_index):
        ref = np.asarray(reference, dtype=float)
        metrics["objective_reference"] = mass * float(np.mean(ref))
        metrics["reference_rollouts"] = int(len(reference_index))
        denom = float(np.sum(ref))
        if denom > 0:
            metrics["optimality_ratio"] = float(np.sum(total[reference_index]) / denom)

    # safety
    flat = X.reshape(-1, n)
    per_region = []
    any_entry = np.zeros(R, dtype=bool)
    occ_total = 0.0
    unsafe_series = np.zeros(K)
    W_all = problem.weights(t)
    w0 = W_all[:, 0] / W_all[0, 0] if W_all[0, 0] != 0 else np.ones_like(t)
    for region in problem.unsafe:
        inside = np.asarray(region.contains(flat)).reshape(R, K)
        entered = inside.any(axis=1)
        any_entry |= entered
        occ = np.trapezoid(inside.astype(float), t, axis=1)  # time inside, per rollout
        occ_d = np.trapezoid(inside * w0, t, axis=1)  # discounted like the program's rho
        occupation = mass * float(np.mean(occ))
        occupation_d = mass * float(np.mean(occ_d))
        gamma = float(region.gamma)
        satisfied = bool(occupation_d <= gamma + 1e-12) and (gamma > 0 or not entered.any())
        per_region.append({
            "name": str(region.name), "gamma": gamma,
            "entry_fraction": float(np.mean(entered)),
            "occupation": occupation, "occupation_stderr": mass * stderr(occ),
            "occupation_discounted": occupation_d,
            "satisfied": satisfied,
        })
        occ_total += occupation
        unsafe_series += inside.mean(axis=0)
    metrics["unsafe"] = per_region
    metrics["unsafe_entry_fraction"] = float(np.mean(any_entry))
    metrics["unsafe_occupation"] = occ_total
    metrics["safety_satisfied"] = all(r["satisfied"] for r in per_region)

    # convergence
    eq = np.asarray(problem.equilibrium, dtype=float)
    if convergence_radius is None:
        convergence_radius = 0.05 * float(np.max(problem.box.widths))
    dist = np.linalg.norm(X - eq, axis=2)  # (R, K)
    inside_eq = dist <= convergence_radius
    t_conv = _first_stay_time(inside_eq, t)
    conv = inside_eq[:, -1]
    metrics["convergence_radius"] = float(convergence_radius)
    metrics["converged_fraction"] = float(np.mean(conv))
    metrics["time_to_converge_median"] = float(np.median(t_conv[conv])) if conv.any() else None
    metrics["time_to_converge_mean"] = float(np.mean(t_conv[conv])) if conv.any() else None

    # control
    sq = np.sum(U**2, axis=2)  # (R, T)
    metrics["control_effort"] = float(np.mean(np.sum(sq, axis=1) * dt))
    metrics["max_abs_u"] = float(np.max(np.abs(U))) if U.size else 0.0
    um = np.asarray(problem.u_max, dtype=float)
    metrics["u_max"] = float(um) if um.ndim == 0 else um.tolist()
    metrics["left_domain_fraction"] = float(
        np.mean(~problem.box.contains(flat, tol=1e-6).reshape(R, K).all(axis=1))
    )
    metrics["wall_seconds"] = float(rollouts.wall_seconds)

    # time series over t
    W = problem.weights(t)
    B = problem.bases(flat).reshape(R, K, -1)
    m_t = np.einsum("rki,ki->rk", B, W).mean(axis=0) * mass
    running = np.concatenate([[0.0], np.cumsum(0.5 * (m_t[1:] + m_t[:-1]) * np.diff(t))])
    u_abs = np.concatenate([np.abs(U).max(axis=2).mean(axis=0), [np.nan]])
    u_abs[-1] = u_abs[-2] if K > 1 else 0.0
    series = {
        "objective_rate": m_t,
        "objective_running": running,
        "unsafe_fraction": unsafe_series,
        "converged_fraction": inside_eq.mean(axis=0),
        "mean_distance_to_equilibrium": dist.mean(axis=0),
        "mean_abs_u": u_abs,
    }
    return metrics, series


# ----------------------------------------------------------------------------- evaluate
def _reference_values(problem, X0: np.ndarray, n_ref: int, budget_seconds: float):
    """Reference values on the first rollouts' initial states, within a time budget.

    The closed form (single integrator, radial objective) is instant; the transcription
    (obstacles) costs seconds per initial state, so after timing the first two the count is cut
    to what fits in ``budget_seconds``. Returns (values, indices) or (None, None) when the
    reference module is absent or fails."""
    import time

    try:
        from synthesis.reference import reference_objective
    except ImportError:
        return None, None
    n_ref = min(int(n_ref), X0.shape[0])
    if n_ref <= 0:
        return None, None
    try:
        t0 = time.perf_counter()
        first = np.asarray(reference_objective(problem, X0[:2], horizon=None), dtype=float)
        per = (time.perf_counter() - t0) / 2
        n_ref = max(2, min(n_ref, int(budget_seconds / max(per, 1e-6))))
        rest = (np.asarray(reference_objective(problem, X0[2:n_ref], horizon=None), dtype=float)
                if n_ref > 2 else np.zeros(0))
    except DensnavError:
        return None, None
    vals = np.concatenate([first, rest])[:n_ref]
    if not np.all(np.isfinite(vals)):
        return None, None
    return vals, np.arange(vals.shape[0])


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
    reference_seconds: float = 20.0,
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
    reference_rollouts, reference_seconds
        The open-loop reference is computed on the first ``reference_rollouts`` initial states
        (0: skip), fewer if they do not fit in ``reference_seconds`` (obstacles need a numerical
        transcription, seconds per state); ``reference_rollouts`` in the metrics says how many.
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
    from sim.batched import simulate_closed_loop
    from sim.robots import load_robot

    ev = getattr(problem, "evaluation", {}) or {}
    horizon = float(horizon if horizon is not None else ev.get("horizon", 500.0))
    control_dt = float(control_dt if control_dt is not None else ev.get("control_dt", 0.1))
    if int(n_rollouts) < 2:
        raise DensnavError(f"n_rollouts must be >= 2 for a standard error, got {n_rollouts}")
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
    ref, ref_idx = _reference_values(problem, X0, int(reference_rollouts),
                                      float(reference_seconds))
    metrics, series = compute_metrics(
        problem, sim, objective_predicted=objective_predicted,
        convergence_radius=convergence_radius, reference=ref, reference_index=ref_idx, seed=seed,
    )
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
