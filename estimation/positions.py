"""Derivatives from positions only: the state (q, q') and its derivative (q', q'') of a
mechanical system from logged positions and inputs, by central differences matched to the
sampling convention.

For a log of positions q_k (a CSV of positions and inputs; for the force robot the velocities
are not logged either) the state of the 2 n_q-dimensional system is reconstructed at every
interior row k of an episode (sample interval h):

    v_k = (q_{k+1} - q_{k-1}) / (2 h),   a_k = (q_{k+1} - 2 q_k + q_{k-1}) / h^2,
    x_k = (q_k, v_k),                    xdot_k = (v_k, a_k),

paired with the input that acted on the stencil. Under a zero-order hold the acceleration jumps
at the sample instants (q is C^1, q'' piecewise smooth), and the second difference is the mean
of q'' under the hat kernel over [t_{k-1}, t_{k+1}], half of it on each side of t_k; by control
affinity it matches the mean of the two inputs that acted there:

* ``end_of_hold`` (MuJoCo collection: u_k held over (t_{k-1}, t_k]): ``(u_k + u_{k+1}) / 2``;
* ``start_of_hold`` (u_k applied from t_k on): ``(u_{k-1} + u_k) / 2``;
* ``unknown`` (inputs smooth in time): ``u_k``.

Order. With a smooth input the stencils are second order. Under a zero-order hold the kink of
v at t_k (a jump ``B du``, du = u_{k+1} - u_k) leaves first-order terms in each sample,
``v_k + B du h / 4`` and in the kernel mean of the drift ``f(x_k) + df/dv B du h / 6``, but du
is uncorrelated with the mean input and, for i.i.d. excitation, correlated with v only through
O(h) terms, so the regressed fields carry O(h^2) bias (measured on the force robot in the fit
report's ``positions_vs_qvel``). Differentiating positions amplifies sensor noise by 1/h^2: for
noisy logs prefer logged velocities.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from densnav_data.errors import DensnavError
from densnav_data.geometry import Box
from estimation.episodes import finite_difference_rows

PAIRINGS = {"end_of_hold": "next", "start_of_hold": "previous", "unknown": "same"}


def position_split(X: np.ndarray, n_dims: int, who: str) -> np.ndarray:
    """The positions q (N, n_dims / 2) of rows that hold either q or (q, v)."""
    X = np.asarray(X, dtype=float)
    if n_dims % 2 or X.ndim != 2 or X.shape[1] not in (n_dims // 2, n_dims):
        raise DensnavError(
            f"{who}: positions-only derivatives need a (q, v) dictionary of even dimension and "
            f"rows of q (n/2 columns) or (q, v) (n columns); dictionary dimension {n_dims}, "
            f"rows of shape {X.shape}"
        )
    return X[:, : n_dims // 2]


def position_differences(
    Q: np.ndarray,
    U: np.ndarray,
    episode_ends: np.ndarray,
    dt: float,
    sampling: str = "end_of_hold",
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """States, inputs and derivatives of a second-order system from positions (see the module
    docstring).

    Parameters
    ----------
    Q
        (N, n_q) positions, rows of whole episodes.
    U
        (N, m) inputs.
    episode_ends
        Exclusive row ends of the episodes in Q.
    dt
        Sample interval (s).
    sampling
        ``end_of_hold``, ``start_of_hold`` or ``unknown``.

    Returns
    -------
    X, U_s, Xdot, rows
        (K, 2 n_q), (K, m), (K, 2 n_q) samples and the rows (K,) of Q they sit at.

    Raises
    ------
    DensnavError
        Bad dt or sampling, or no episode with 3 rows.
    """
    if sampling not in PAIRINGS:
        raise DensnavError(
            f"positions-only derivatives: sampling must be one of {', '.join(PAIRINGS)}, got "
            f"{sampling!r}"
        )
    if not (np.isfinite(dt) and dt > 0):
        raise DensnavError(f"positions-only derivatives: dt must be positive, got {dt!r}")
    ends = np.asarray(episode_ends, dtype=np.int64)
    lengths = np.diff(np.concatenate([[0], ends]))
    if lengths.size == 0 or lengths.max() < 3:
        longest = int(lengths.max()) if lengths.size else 0
        raise DensnavError(
            "positions-only derivatives need episodes of >= 3 rows (central differences); "
            f"the longest has {longest}"
        )
    k = finite_difference_rows(int(ends[-1]), ends, "central")  # interior rows
    q0, q1, q2 = Q[k - 1], Q[k], Q[k + 1]
    v = (q2 - q0) / (2.0 * dt)
    a = (q2 - 2.0 * q1 + q0) / (dt * dt)
    pairing = PAIRINGS[sampling]
    if pairing == "next":
        u = 0.5 * (U[k] + U[k + 1])
    elif pairing == "previous":
        u = 0.5 * (U[k - 1] + U[k])
    else:
        u = U[k]
    return np.hstack([q1, v]), u, np.hstack([v, a]), k


def positions_sampling(attrs: dict[str, Any] | None) -> str:
    """The sampling convention a dataset's attributes declare (``unknown`` if none)."""
    s = (attrs or {}).get("sampling", "unknown")
    return s if s in PAIRINGS else "unknown"


def logs_full_state(robot: dict | None) -> bool:
    """Whether a dataset's rows hold (q, v) (a full-state robot) rather than positions only."""
    return bool(robot) and robot.get("state_kind") == "full"


def positions_box(box: Box, robot: dict | None, velocity_bound: float | None) -> Box:
    """The (q, v) box of a positions-only fit: the dataset's own box when its rows hold (q, v),
    else its (position) box times ``[-V, V]`` per axis, V = ``velocity_bound``.

    Raises
    ------
    DensnavError
        A positions-only dataset without a velocity bound, or a bound that is not > 0.
    """
    if logs_full_state(robot):
        return box
    if velocity_bound is None:
        raise DensnavError(
            f"positions-only log ({box.n} position columns): give --velocity-bound V, the "
            "velocity box [-V, V] of the (q, v) fit"
        )
    if not (np.isfinite(velocity_bound) and velocity_bound > 0):
        raise DensnavError(f"--velocity-bound must be a number > 0, got {velocity_bound!r}")
    v = float(velocity_bound)
    return Box(box.lo + (-v,) * box.n, box.hi + (v,) * box.n)
