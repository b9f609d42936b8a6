"""The open-loop reference bound: the best trajectory per initial state (``docs/reference.md``).

For every initial state x0 the best trajectory under the same control bound (componentwise
``|u_j| <= u_max``, as the program's ``|rho_bar_j| <= u_max rho``), the same domain and the same
hard safety constraints maximises ``J_ref(x0) = int_0^T sum_i w_i(t) b_i(x(t)) dt`` (T = None:
infinity). No feedback can do better from x0, so ``J_achieved / J_reference`` is densnav's
figure of merit. The closed form where it applies (:mod:`synthesis.reference.closed_form`),
the direct transcription elsewhere (:mod:`synthesis.reference.transcription`; for dynamics
other than ``x' = u`` with inputs held per control period in the evaluator's accounting,
:mod:`synthesis.reference.held`). Probabilistic
safety (gamma > 0) constrains the ensemble, not one trajectory: only hard obstacles enter.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from densnav_data.errors import DensnavError
from synthesis.reference.closed_form import (
    closed_form_single_integrator,
    infinite_end,
    radial_center,
)
from synthesis.reference.held import held_reference
from synthesis.reference.model import (
    FieldsFn,
    Policy,
    basis_of,
    default_fields,
    hard_regions,
    identify_linear,
    is_single_integrator,
    objective_terms,
    weight_of,
)
from synthesis.reference.transcription import transcribe


@dataclass
class ReferenceResult:
    """Per-initial-condition reference values and how each was obtained.

    Attributes
    ----------
    values : (R,) open-loop optimum per initial condition.
    method : (R,) ``"closed_form"``, ``"transcription"`` or ``"held"`` (dynamics other than
        ``x' = u``, in the evaluator's accounting).
    feasible : (R,) whether the returned trajectory satisfies the hard constraints
        (checked at every grid node; always True for the closed form).
    horizon : the horizon used (``inf`` for the infinite horizon).
    settings : solver settings recorded for provenance.
    """

    values: np.ndarray
    method: np.ndarray
    feasible: np.ndarray
    horizon: float
    settings: dict[str, Any] = field(default_factory=dict)


def reference_objective(
    problem: Any,
    X0: np.ndarray,
    *,
    horizon: float | None = None,
    fields_fn: FieldsFn | None = None,
    method: str = "auto",
    n_fine: int = 30,
    growth: float = 1.4,
    n_gauss: int = 3,
    maxiter: int = 200,
    margin: float = 0.01,
    start_policies: Sequence[Policy] = (),
    control_dt: float = 0.1,
    eval_horizon: float = 500.0,
    n_window: int = 400,
    return_info: bool = False,
) -> np.ndarray | ReferenceResult:
    """Open-loop optimum of the problem's objective from each row of ``X0``.

    Parameters
    ----------
    problem
        A :class:`synthesis.problem.NavigationProblem` (uses ``box, u_max, robot, terms,
        unsafe``).
    X0
        (R, n) initial states.
    horizon
        Objective horizon T; ``None`` means infinite (weights must decay; for dynamics other
        than ``x' = u``: the evaluator's ``eval_horizon`` plus the frozen-state tail).
    fields_fn
        Vector fields ``X -> (N, m+1, n)`` of ``x' = f_0 + sum_j f_j u_j``; default: the single
        integrator for the ``velocity`` robot. Linear fields (``f_0`` affine, ``f_j``
        constant) are optimised; with nonlinear ones the reference is the best held start
        (:func:`synthesis.reference.held.held_reference`).
    method
        ``"auto"`` (closed form where valid, transcription elsewhere), ``"closed_form"``
        (error where it is not valid) or ``"transcription"`` (always transcribe; used to test
        one against the other).
    n_fine, growth, n_gauss, maxiter, margin
        Transcription settings: intervals in the fine initial phase (2.5 box-crossing times),
        growth factor of the later intervals, Gauss nodes per interval, L-BFGS-B iterations
        per penalty stage, clearance kept from hard obstacles.
    start_policies
        Feedbacks ``policy(X, t) -> U`` whose trajectories (on the transcription's interval
        grid, inputs averaged per interval) seed the optimiser besides the built-in starts
        (peak steering, obstacle detours, saturated LQR tracking of the instantaneous peak).
        The reference is then at least the best of them up to the interval discretisation.
    control_dt, eval_horizon, n_window
        Dynamics other than ``x' = u`` (:mod:`synthesis.reference.held`): the closed loop's
        control period (inputs held over it), its horizon (with ``horizon=None``) and the
        periods whose inputs the optimiser moves (each start keeps its inputs after them).
    return_info
        Return a :class:`ReferenceResult` instead of the bare values.

    Returns
    -------
    numpy.ndarray or ReferenceResult
        (R,) values ``J_ref(x0)``.

    Raises
    ------
    DensnavError
        Wrong shape of X0, unknown method, or non-decaying weights with an infinite horizon.
    """
    box = problem.box
    X0 = np.asarray(X0, dtype=float)
    if X0.ndim != 2 or X0.shape[1] != box.n:
        raise DensnavError(f"reference: X0 must have shape (R, {box.n}), got {X0.shape}")
    if method not in ("auto", "closed_form", "transcription"):
        raise DensnavError(f"reference: method {method!r} is not auto|closed_form|transcription")
    fields_fn = default_fields(problem, fields_fn)
    terms = objective_terms(problem)
    R = X0.shape[0]
    T = np.inf if horizon is None else float(horizon)
    values = np.full(R, np.nan)
    meth = np.full(R, "transcription", dtype=object)
    feas = np.ones(R, dtype=bool)
    c0 = None if method == "transcription" else closed_form_center(problem, fields_fn, T)
    todo = np.ones(R, dtype=bool)
    if c0 is not None:
        vals, clear = _closed_form_values(problem, fields_fn, c0, X0, horizon)
        values[clear] = vals[clear]
        meth[clear] = "closed_form"
        todo = ~clear
    elif method == "closed_form":
        raise DensnavError("reference: the closed form needs the single integrator, bases "
                           "radially non-increasing about one centre and weights >= 0")
    if np.any(todo):
        if method == "closed_form":
            raise DensnavError(f"reference: {int(todo.sum())} initial conditions meet a hard "
                               "obstacle on the straight path; the closed form does not apply")
        try:
            linear: tuple | None = identify_linear(fields_fn, box)
        except DensnavError:  # nonlinear drift or input fields: the held starts only
            linear = None
        if linear is not None and is_single_integrator(*linear):
            T_end = T if np.isfinite(T) else infinite_end([weight_of(tm) for tm in terms])
            v, ok, _ = transcribe(problem, X0[todo], T_end, fields_fn, n_fine, growth, n_gauss,
                                  maxiter, margin, start_policies)
        else:
            meth[todo] = "held"
            v, ok = held_reference(problem, X0[todo], fields_fn, linear, dt=control_dt,
                                   horizon=T if np.isfinite(T) else eval_horizon,
                                   tail=not np.isfinite(T), n_window=n_window, maxiter=maxiter,
                                   margin=margin, start_policies=start_policies)
        values[todo] = v
        feas[todo] = ok
    if not return_info:
        return values
    return ReferenceResult(values=values, method=meth.astype(str), feasible=feas, horizon=T,
                           settings={"method": method, "n_fine": n_fine, "growth": growth,
                                     "n_gauss": n_gauss, "maxiter": maxiter, "margin": margin,
                                     "control_dt": control_dt, "eval_horizon": eval_horizon,
                                     "n_window": n_window})


def closed_form_center(problem: Any, fields_fn: FieldsFn, T: float = np.inf
                       ) -> np.ndarray | None:
    """The common centre c when the closed form applies to the problem's structure (the single
    integrator, every basis radially non-increasing about one centre in the domain, weights
    >= 0 on [0, min(T, 1e4)]), else None."""
    box = problem.box
    terms = objective_terms(problem)
    try:
        if not is_single_integrator(*identify_linear(fields_fn, box)):
            return None
    except DensnavError:  # not linear
        return None
    centers = [radial_center(tm, box) for tm in terms]
    if any(c is None for c in centers):
        return None
    c0 = centers[0]
    if not (all(np.allclose(c, c0) for c in centers) and box.contains(c0[None])[0]):
        return None
    tgrid = np.linspace(0.0, min(T, 1e4), 2001)
    return c0 if all(np.all(weight_of(tm)(tgrid) >= 0) for tm in terms) else None


def _closed_form_values(problem: Any, fields_fn: FieldsFn, c0: np.ndarray, X0: np.ndarray,
                        horizon: float | None) -> tuple[np.ndarray, np.ndarray]:
    """Closed-form values per row of X0, and where they hold (the clip path must avoid the
    hard obstacles)."""
    box, R = problem.box, X0.shape[0]
    u_max = problem.u_max_vector(identify_linear(fields_fn, box)[2].shape[1])
    vals = np.zeros(R)
    for tm in objective_terms(problem):
        vals += closed_form_single_integrator(basis_of(tm), weight_of(tm), c0, u_max, X0,
                                              horizon)
    clear = np.ones(R, dtype=bool)
    hard = hard_regions(problem)
    if hard:
        tt = np.linspace(0.0, 2.0 * float(np.max(box.widths)) / float(u_max.min()), 401)
        P = np.clip(c0[None, None, :], X0[:, None, :] - tt[None, :, None] * u_max,
                    X0[:, None, :] + tt[None, :, None] * u_max).reshape(-1, box.n)
        for reg in hard:
            clear &= ~np.asarray(reg.contains(P)).reshape(R, -1).any(1)
    return vals, clear


def needs_transcription(problem: Any, fields_fn: FieldsFn | None = None,
                        horizon: float | None = None) -> bool:
    """Whether the reference of ``problem`` may need the numerical transcription (seconds per
    initial state): the closed form does not apply to its structure, or hard obstacles may
    block the straight paths. A property of the problem, not of its initial states."""
    if hard_regions(problem) or (fields_fn is None and not problem.robot_kind.single_integrator):
        return True
    T = np.inf if horizon is None else float(horizon)
    return closed_form_center(problem, default_fields(problem, fields_fn), T) is None
