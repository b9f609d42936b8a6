"""The metrics of closed-loop rollouts, and ``metrics.json``.

From rollouts that start at samples of delta_0 (normalised), scored against the problem:

* the Monte-Carlo objective ``J = (int delta_0) E[ int_0^inf sum_i w_i(t) b_i(x(t)) dt ]``:
  the integral over the horizon by the trapezoid rule at the control instants, plus the tail
  beyond the horizon estimated with the state frozen at ``x(T)``
  (``sum_i b_i(x(T)) int_T^inf w_i``); the tail is also bounded,
  ``|tail| <= sum_i max|b_i| int_T^inf |w_i|``, so the truncated value +- this bound brackets the
  true one whatever the trajectories do after T;
* the program's predicted objective beside it, and the open-loop reference bound with the
  optimality ratio;
* safety per unsafe set: fraction of rollouts that enter it and the occupation of eq. (9),
  ``int_0^T int 1_{X_a}(phi_t(x)) delta_0(x) dx dt``, against its gamma;
* convergence: fraction within ``radius`` of the equilibrium at the horizon and the time to get
  there (first time after which the rollout stays inside);
* control effort ``E[int ||u||^2 dt]`` and ``max |u|``.

Metric keys written to ``metrics.json`` are documented in :data:`METRIC_KEYS`
(``docs/evaluation.md``). The orchestration (MuJoCo closed loop, reference, run folder) is
:mod:`densnav.evaluation`.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from densnav_data.errors import DensnavError
from densnav_data.jsonable import jsonable
from synthesis.problem import NavigationProblem

#: Documentation of every key of ``metrics.json`` (name -> meaning).
METRIC_KEYS: dict[str, str] = {
    "n_rollouts": "number of Monte-Carlo rollouts R (samples of delta_0 / int delta_0)",
    "horizon": "simulated time T (s)",
    "control_dt": "control period (s), zero-order hold",
    "physics_timestep": "MuJoCo timestep used (s)",
    "substeps": "physics steps per control period",
    "physics_exact_at_control_dt": "whether one physics step per control period was measured "
    "exact for this robot (sim.physics.physics_resolution; null when the caller set the "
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
    "objective_predicted_interval": "[lo, hi] 95 % bootstrap interval of the prediction (the "
    "controller's objective on each bootstrap replicate of the fit; null without replicates)",
    "objective_mc_in_interval": "lo <= objective_mc <= hi (null without an interval)",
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
    "deadline_fraction": "with [stabilization] kind = 'deadline': fraction of rollouts inside "
    "the deadline's ball at its time and at every later sample (null without a deadline)",
    "control_effort": "mean over rollouts of int_0^T ||u||^2 dt",
    "max_abs_u": "max |u_j| over all rollouts, times and inputs (as commanded by the policy)",
    "u_max": "the problem's control bound",
    "left_domain_fraction": "fraction of rollouts leaving the domain box (tolerance 1e-6)",
    "wall_seconds": "wall time of the batched closed loop (s)",
}


def write_metrics(path: Path, metrics: dict[str, Any], prov: dict[str, Any] | None = None) -> Path:
    """Write ``metrics.json`` (metrics, key documentation and provenance), atomically."""
    doc = {
        "schema": "densnav.metrics",
        "schema_version": 1,
        "metrics": jsonable(metrics),
        "keys": {k: METRIC_KEYS[k] for k in metrics if k in METRIC_KEYS},
        "provenance": jsonable(prov or {}),
    }
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(doc, indent=2, sort_keys=False, allow_nan=False) + "\n")
    tmp.replace(path)
    return path


def is_run_folder(path: Path) -> bool:
    """Whether the folder ``path`` is a densnav run folder: its ``metrics.json`` has the
    ``densnav.metrics`` schema (a foreign folder holding some metrics.json is not one)."""
    try:
        doc = json.loads((Path(path) / "metrics.json").read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return False
    return isinstance(doc, dict) and doc.get("schema") == "densnav.metrics"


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


def weight_tail_integrals(problem: NavigationProblem, T: float) -> np.ndarray:
    """``int_T^inf w_i(t) dt`` for every objective term (nan if a weight does not decay): the
    weight's ``tail_integral`` (for a linear ODE ``s' = F s``, ``w = e . s``:
    ``-e F^{-1} expm(F T) s0`` when F is Hurwitz)."""
    return np.asarray([float(term.weight.tail_integral(T)) for term in problem.terms])


def weight_tail_abs_bounds(problem: NavigationProblem, T: float) -> np.ndarray:
    """Upper bounds on ``int_T^inf |w_i(t)| dt`` (inf when a weight does not decay)."""
    return np.asarray([float(term.weight.tail_abs_bound(T)) for term in problem.terms])


def basis_max_abs(problem: NavigationProblem) -> np.ndarray:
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


def trajectory_objective(problem: NavigationProblem, t: np.ndarray, X: np.ndarray
                         ) -> tuple[np.ndarray, np.ndarray]:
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


def _stderr(v: np.ndarray) -> float:
    """Standard error of the mean of the rows of ``v`` (nan for one row)."""
    return float(np.std(v, ddof=1) / math.sqrt(v.shape[0])) if v.shape[0] > 1 else float("nan")


def _objective_metrics(problem: NavigationProblem, t: np.ndarray, X: np.ndarray,
                       objective_predicted: float | None, reference: np.ndarray | None,
                       reference_index: np.ndarray | None) -> dict[str, Any]:
    """The objective, its tail, the prediction and the reference keys of :data:`METRIC_KEYS`."""
    mass, T = float(problem.initial.mass), float(t[-1])
    trunc, tail = trajectory_objective(problem, t, X)
    total = trunc + tail
    tail_bound = float(np.sum(basis_max_abs(problem) * weight_tail_abs_bounds(problem, T)))
    tail_complete = bool(np.all(np.isfinite(weight_tail_integrals(problem, T))))
    out: dict[str, Any] = {
        "objective_mc": mass * float(np.mean(total)),
        "objective_mc_stderr": mass * _stderr(total),
        "objective_mc_truncated": mass * float(np.mean(trunc)),
        "objective_tail_estimate": mass * float(np.mean(tail)) if tail_complete else None,
        "objective_tail_bound": mass * tail_bound,
        "objective_predicted": None if objective_predicted is None else float(objective_predicted),
        "objective_relative_gap": None,
    }
    if objective_predicted is not None and float(objective_predicted) != 0:
        pred = float(objective_predicted)
        out["objective_relative_gap"] = (out["objective_mc"] - pred) / abs(pred)
    out["objective_reference"] = None
    out["optimality_ratio"] = None
    out["reference_rollouts"] = 0
    if reference is not None and reference_index is not None and len(reference_index):
        ref = np.asarray(reference, dtype=float)
        out["objective_reference"] = mass * float(np.mean(ref))
        out["reference_rollouts"] = int(len(reference_index))
        denom = float(np.sum(ref))
        if denom > 0:
            out["optimality_ratio"] = float(np.sum(total[reference_index]) / denom)
    return out


def _safety_metrics(problem: NavigationProblem, t: np.ndarray, X: np.ndarray
                    ) -> tuple[dict[str, Any], np.ndarray]:
    """Per unsafe set: entries and the eq. (9) occupations; and the fraction inside over t."""
    R, K, n = X.shape
    mass = float(problem.initial.mass)
    flat = X.reshape(-1, n)
    per_region = []
    any_entry = np.zeros(R, dtype=bool)
    occ_total = 0.0
    unsafe_series = np.zeros(K)
    W_all = problem.weights(t)
    w0 = W_all[:, 0] / W_all[0, 0] if W_all[0, 0] != 0 else np.ones_like(t)
    for region in problem.unsafe:
        inside = np.asarray(region.contains_at(flat, np.tile(t, R))).reshape(R, K)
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
            "occupation": occupation, "occupation_stderr": mass * _stderr(occ),
            "occupation_discounted": occupation_d,
            "satisfied": satisfied,
        })
        occ_total += occupation
        unsafe_series += inside.mean(axis=0)
    out = {"unsafe": per_region, "unsafe_entry_fraction": float(np.mean(any_entry)),
           "unsafe_occupation": occ_total,
           "safety_satisfied": all(r["satisfied"] for r in per_region)}
    return out, unsafe_series


def _convergence_metrics(problem: NavigationProblem, t: np.ndarray, X: np.ndarray,
                         radius: float | None) -> tuple[dict[str, Any], np.ndarray, np.ndarray]:
    """Converged fraction and times; and the (R, K) distance and inside-the-ball arrays."""
    eq = np.asarray(problem.equilibrium, dtype=float)
    st = problem.stabilization or {}
    deadline = st.get("kind") == "deadline"
    if radius is None:
        radius = (float(st["radius"]) if deadline
                  else 0.05 * float(np.max(problem.box.widths)))
    dist = np.linalg.norm(X - eq, axis=2)  # (R, K)
    inside_eq = dist <= radius
    t_conv = _first_stay_time(inside_eq, t)
    conv = inside_eq[:, -1]
    held = None
    if deadline:
        after = t >= float(st["time"]) - 1e-9
        held = float(np.mean(inside_eq[:, after].all(axis=1))) if after.any() else None
    out = {
        "deadline_fraction": held,
        "convergence_radius": float(radius),
        "converged_fraction": float(np.mean(conv)),
        "time_to_converge_median": float(np.median(t_conv[conv])) if conv.any() else None,
        "time_to_converge_mean": float(np.mean(t_conv[conv])) if conv.any() else None,
    }
    return out, dist, inside_eq


def _control_metrics(problem: NavigationProblem, X: np.ndarray, U: np.ndarray, dt: float
                     ) -> dict[str, Any]:
    """Control effort, the largest input, the bound and the rollouts leaving the domain."""
    R, K, n = X.shape
    sq = np.sum(U**2, axis=2)  # (R, T)
    inside = problem.box.contains(X.reshape(-1, n), grow=1e-6).reshape(R, K)
    return {
        "control_effort": float(np.mean(np.sum(sq, axis=1) * dt)),
        "max_abs_u": float(np.max(np.abs(U))) if U.size else 0.0,
        "u_max": problem.u_max_as_given,
        "left_domain_fraction": float(np.mean(~inside.all(axis=1))),
    }


def _series(problem: NavigationProblem, t: np.ndarray, X: np.ndarray, U: np.ndarray,
            unsafe: np.ndarray, dist: np.ndarray, inside_eq: np.ndarray) -> dict[str, np.ndarray]:
    """Time series over t (the recording plots them)."""
    R, K, n = X.shape
    W = problem.weights(t)
    B = problem.bases(X.reshape(-1, n)).reshape(R, K, -1)
    m_t = np.einsum("rki,ki->rk", B, W).mean(axis=0) * float(problem.initial.mass)
    running = np.concatenate([[0.0], np.cumsum(0.5 * (m_t[1:] + m_t[:-1]) * np.diff(t))])
    u_abs = np.concatenate([np.abs(U).max(axis=2).mean(axis=0), [np.nan]])
    u_abs[-1] = u_abs[-2] if K > 1 else 0.0
    return {
        "objective_rate": m_t,
        "objective_running": running,
        "unsafe_fraction": unsafe,
        "converged_fraction": inside_eq.mean(axis=0),
        "mean_distance_to_equilibrium": dist.mean(axis=0),
        "mean_abs_u": u_abs,
    }


def compute_metrics(
    problem: NavigationProblem,
    rollouts: Any,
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
        :class:`sim.batched.ClosedLoopResult` (``t``, ``X``, ``U``, ``control_dt``,
        ``timestep``, ``substeps``, ``wall_seconds``); ``X[:, 0]`` must be samples of
        delta_0 / mass.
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
    physics = (getattr(rollouts, "settings", None) or {}).get("physics") or {}
    metrics: dict[str, Any] = {
        "n_rollouts": X.shape[0],
        "horizon": float(t[-1]),
        "control_dt": float(rollouts.control_dt),
        "physics_timestep": float(rollouts.timestep),
        "substeps": int(rollouts.substeps),
        "physics_exact_at_control_dt": physics.get("exact_at_control_dt"),
        "physics_resolution": physics.get("reason"),
        "seed": seed,
        "initial_mass": float(problem.initial.mass),
    }
    metrics |= _objective_metrics(problem, t, X, objective_predicted, reference, reference_index)
    safety, unsafe_series = _safety_metrics(problem, t, X)
    metrics |= safety
    convergence, dist, inside_eq = _convergence_metrics(problem, t, X, convergence_radius)
    metrics |= convergence
    metrics |= _control_metrics(problem, X, U, float(rollouts.control_dt))
    metrics["wall_seconds"] = float(rollouts.wall_seconds)
    return metrics, _series(problem, t, X, U, unsafe_series, dist, inside_eq)
