"""Starts of the transcription: the objective's peaks, steering, detours round hard obstacles,
and feedback trajectories (LQR tracking of the instantaneous peak, given policies).

A held-input trajectory of any feedback is an admissible open-loop trajectory, so its value is
a valid value for the reference: the reference is never below a feedback it was shown.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import scipy.linalg

from synthesis.actuation import saturate
from synthesis.reference.closed_form import integral_of_weight
from synthesis.reference.model import (
    Policy,
    attribute,
    basis_of,
    discretisation,
    weight_of,
)


def candidate_points(terms: list[Any], box: Any) -> np.ndarray:
    """A grid of the box (about 40,000 points at most) plus every basis centre inside it."""
    per_dim = max(5, min(41, int(40000 ** (1.0 / box.n))))
    pts = [box.grid(per_dim)]
    for term in terms:
        c = attribute(basis_of(term), "center", "centre")
        if c is not None:
            c = np.asarray(c, dtype=float).ravel()
            if c.shape[0] == box.n and box.contains(c[None])[0]:
                pts.append(c[None])
    return np.vstack(pts)


def best_candidates(terms: list[Any], box: Any, weights: np.ndarray) -> np.ndarray:
    """(T, n): per row of ``weights`` (T, I), the candidate point maximising
    ``sum_i weights[t, i] b_i(x)``."""
    C = candidate_points(terms, box)
    Bv = np.stack([np.asarray(basis_of(tm)(C), dtype=float) for tm in terms], axis=1)  # (C, I)
    return C[np.argmax(np.atleast_2d(weights) @ Bv.T, axis=1)]


def instant_peaks(terms: list[Any], box: Any, times: np.ndarray) -> np.ndarray:
    """(len(times), n): the candidate point maximising ``m(x, t) = sum_i w_i(t) b_i(x)``."""
    return best_candidates(terms, box, np.stack([weight_of(tm)(times) for tm in terms], axis=1))


def peak_of(terms: list[Any], box: Any, T: float) -> np.ndarray:
    """Candidate argmax of the time-integrated objective sum_i (int_0^T w_i) b_i."""
    wint = [float(integral_of_weight(weight_of(tm), np.zeros(1), T)[0]) for tm in terms]
    return best_candidates(terms, box, np.asarray(wint))[0]


def lqr_gain(A: np.ndarray, B: np.ndarray, gain: float = 5.0) -> np.ndarray | None:
    """(m, n) the LQR gain of ``x' = A x + B u`` with Q = I, R = I / gain^2 (None when the
    pair is not stabilisable)."""
    n, m = B.shape
    try:
        P = scipy.linalg.solve_continuous_are(A, B, np.eye(n), np.eye(m) / gain**2)
    except (np.linalg.LinAlgError, ValueError):
        return None
    return gain**2 * B.T @ P  # R^{-1} B^T P


def holding_input(A: np.ndarray, a: np.ndarray, B: np.ndarray, P: np.ndarray) -> np.ndarray:
    """(K, m) the input holding each row of P (least squares where it is no equilibrium)."""
    return np.linalg.lstsq(B, -(P @ A.T + a).T, rcond=None)[0].T


def tracking_policy(A: np.ndarray, a: np.ndarray, B: np.ndarray, u_max: np.ndarray,
                     edges: np.ndarray, peaks: np.ndarray, gain: float = 5.0
                     ) -> Policy | None:
    """Saturated LQR tracking of the per-interval peak (``x' = A x + a + B u``); None when the
    pair is not stabilisable. For the single integrator it is ``u = sat(gain (c(t) - x))``."""
    Kfb = lqr_gain(A, B, gain)
    if Kfb is None:
        return None
    U_ff = holding_input(A, a, B, peaks)

    def policy(X: np.ndarray, t: float) -> np.ndarray:
        k = int(np.clip(np.searchsorted(edges, t, side="right") - 1, 0, len(peaks) - 1))
        return saturate(U_ff[k] - (X - peaks[k]) @ Kfb.T, u_max)

    return policy


def polyline_tracking(A: np.ndarray, a: np.ndarray, B: np.ndarray, u_max: np.ndarray,
                      points: np.ndarray, speed: float, gain: float = 5.0) -> Policy | None:
    """Saturated LQR tracking of a point moving at ``speed`` along each row's polyline
    ``points`` (R, P, n) (then parked at its end); rows are the batch's initial states in
    order. None when the pair is not stabilisable."""
    Kfb = lqr_gain(A, B, gain)
    if Kfb is None:
        return None
    Bp = np.linalg.pinv(B)  # the holding input of a point, least squares
    seg = np.diff(points, axis=1)  # (R, P - 1, n)
    cum = np.concatenate([np.zeros((points.shape[0], 1)),
                          np.cumsum(np.linalg.norm(seg, axis=2), axis=1)], axis=1)
    rows = np.arange(points.shape[0])

    def policy(X: np.ndarray, t: float) -> np.ndarray:
        s = np.minimum(speed * t, cum[:, -1])
        k = np.clip((cum[:, 1:] < s[:, None]).sum(1), 0, seg.shape[1] - 1)
        length = cum[rows, k + 1] - cum[rows, k]
        frac = np.where(length > 0, (s - cum[rows, k]) / np.where(length > 0, length, 1), 0.0)
        target = points[rows, k] + np.clip(frac, 0, 1)[:, None] * seg[rows, k]
        return saturate(-(target @ A.T + a) @ Bp.T - (X - target) @ Kfb.T, u_max)

    return policy


def via_points(box: Any, hard: list[Any], peak: np.ndarray, per_dim: int = 11,
               max_points: int = 150) -> np.ndarray:
    """Candidate via points of detours round the hard sets: a grid of the coordinates in which
    some hard set is narrower than the domain (``per_dim`` per axis, fewer when the grid would
    exceed ``max_points``), the other coordinates at the peak's values."""
    axes = np.zeros(box.n, dtype=bool)
    for reg in hard:
        k = reg.shape.n
        bb = reg.bounding_box(box.leading(k))
        axes[:k] |= bb.widths < box.widths[:k] * (1 - 1e-9)
    n_axes = int(axes.sum())
    if n_axes == 0:
        return peak[None].copy()
    per_dim = max(3, min(per_dim, int(round(max_points ** (1.0 / n_axes)))))
    sub = np.linspace(box.lo_array[axes], box.hi_array[axes], per_dim)  # (per_dim, n_axes)
    mesh = np.stack(np.meshgrid(*sub.T, indexing="ij"), axis=-1).reshape(-1, n_axes)
    V = np.repeat(peak[None], mesh.shape[0], axis=0)
    V[:, axes] = mesh
    return V


def feedback_rollout(policy: Policy, A: np.ndarray, a: np.ndarray, B: np.ndarray,
                      u_max: np.ndarray, X0: np.ndarray, edges: np.ndarray,
                      terms: list[Any], admissible: Callable[[np.ndarray], np.ndarray],
                      dt_max: float = 0.05, dt_late: float = 0.2, t_late: float = np.inf
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Run a feedback with a zero-order hold of at most ``dt_max`` (``dt_late`` after
    ``t_late``; any hold gives an admissible trajectory, the longer one only saves time once the
    transients are over) in the exact discretisation.

    Returns the piecewise-constant inputs (R, K, m) on the interval grid ``edges`` (each
    interval's input is the feedback's mean over it: |mean| <= u_max, and for ``x' = B u`` the
    interval-end states are the feedback's exactly), the objective of the held-input trajectory
    itself (two Gauss nodes per hold, up to ``edges[-1]``) and whether it stayed admissible.
    The held-input trajectory is an admissible open-loop trajectory, so its objective is a
    valid value for the reference.
    """
    m = B.shape[1]
    R, K = X0.shape[0], edges.size - 1
    gauss = 0.5 * (1.0 + np.array([-1.0, 1.0]) / np.sqrt(3.0))
    cache: dict[float, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {}
    exact = discretisation(A, a, B)

    def disc(tau: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # row-vector form
        E, G, g = exact(tau)
        return E.T, G.T, g

    weights = [weight_of(tm) for tm in terms]
    bases = [basis_of(tm) for tm in terms]

    U = np.zeros((R, K, m))
    J = np.zeros(R)
    ok = np.asarray(admissible(X0), dtype=bool).copy()
    x = X0.copy()
    for k in range(K):
        h = edges[k + 1] - edges[k]
        hold = dt_max if edges[k] < t_late else dt_late
        steps = max(1, int(np.ceil(h / hold - 1e-9)))
        dt = h / steps
        key = round(dt, 12)
        if key not in cache:
            cache[key] = [disc(dt)] + [disc(f * dt) for f in gauss]
        (Et, Gt, g), *nodes = cache[key]
        t_nodes = edges[k] + dt * (np.arange(steps)[:, None] + gauss[None, :])  # (steps, 2)
        w_nodes = np.stack([w(t_nodes.ravel()).reshape(t_nodes.shape) for w in weights])
        acc = np.zeros((R, m))
        for i in range(steps):
            u = saturate(np.asarray(policy(x, edges[k] + i * dt), dtype=float).reshape(R, m),
                         u_max)
            Xn = np.concatenate([x @ En + u @ Gn + gn for En, Gn, gn in nodes])  # (2R, n)
            for w_i, b in zip(w_nodes, bases, strict=True):
                vals = np.asarray(b(Xn), dtype=float).reshape(len(nodes), R)
                J += 0.5 * dt * (w_i[i] @ vals)
            x = x @ Et + u @ Gt + g
            ok &= np.asarray(admissible(x), dtype=bool)
            acc += u
        U[:, k] = acc / steps
    return U, J, ok


def steer_controls(X0: np.ndarray, waypoints: list[np.ndarray] | np.ndarray,
                    edges: np.ndarray, u_max: float | np.ndarray) -> np.ndarray:
    """Single-integrator inputs (R, K, n): full speed to each waypoint in turn.

    ``waypoints`` is a list of (n,) points shared by all rows or an (R, P, n) array."""
    R, n = X0.shape
    K = edges.size - 1
    U = np.zeros((R, K, n))
    x = X0.copy()
    W = np.asarray(waypoints, dtype=float)
    if W.ndim == 2:
        W = np.broadcast_to(W[None], (R,) + W.shape)
    stage = np.zeros(R, dtype=int)
    rows = np.arange(R)
    for k in range(K):
        h = edges[k + 1] - edges[k]
        target = W[rows, stage]
        u = saturate((target - x) / h, u_max)
        U[:, k] = u
        x = x + h * u
        done = np.max(np.abs(target - x), axis=1) < 1e-9
        stage = np.where(done & (stage < W.shape[1] - 1), stage + 1, stage)
    return U


def free_segments(A: np.ndarray, B: np.ndarray, hard: list[Any], grow: float,
                   samples: int = 48) -> np.ndarray:
    """(len(A), len(B)) True where the segment A_i -> B_k avoids every (grown) hard region."""
    s = np.linspace(0.0, 1.0, samples)
    P = A[:, None, None, :] + s[None, None, :, None] * (B[None, :, None, :] - A[:, None, None, :])
    flat = P.reshape(-1, A.shape[1])
    hit = np.zeros(flat.shape[0], dtype=bool)
    for reg in hard:
        hit |= reg.contains(flat[:, :reg.shape.n], grow)
    return ~hit.reshape(A.shape[0], B.shape[0], samples).any(axis=2)


def visibility_start(X0: np.ndarray, peak: np.ndarray, box: Any, hard: list[Any],
                      u_max: np.ndarray, grow: float, per_dim: int = 11,
                      V: np.ndarray | None = None) -> np.ndarray:
    """Per row the fastest collision-free polyline x0 -> (<= 2 via points) -> peak, as
    waypoints (R, 3, n) (padded with the peak); rows with no free polyline go straight.
    Travel time ``max_j |dx_j| / u_max_j`` (u_max (n,)); via points V (default the box's grid
    of ``per_dim`` points per axis)."""
    V = box.grid(per_dim) if V is None else V
    ok = np.ones(V.shape[0], dtype=bool)
    for reg in hard:
        ok &= ~reg.contains(V[:, :reg.shape.n], 2 * grow)
    V = V[ok]
    R = X0.shape[0]

    def tt(A: np.ndarray, B: np.ndarray) -> np.ndarray:  # travel time, (len(A), len(B))
        return np.max(np.abs(A[:, None, :] - B[None, :, :]) / u_max, axis=2)

    pk = peak[None, :]
    f0p = free_segments(X0, pk, hard, grow)[:, 0]
    f0v = free_segments(X0, V, hard, grow)
    fvp = free_segments(V, pk, hard, grow)[:, 0]
    fvv = free_segments(V, V, hard, grow)
    t0v, tvp, tvv = tt(X0, V), tt(V, pk)[:, 0], tt(V, V)
    big = np.inf
    direct = np.where(f0p, tt(X0, pk)[:, 0], big)
    one = np.where(f0v & fvp[None, :], t0v + tvp[None, :], big)  # (R, V)
    two = np.where(f0v[:, :, None] & fvv[None] & fvp[None, None, :],
                   t0v[:, :, None] + tvv[None] + tvp[None, None, :], big)  # (R, V, V)
    W = np.repeat(np.repeat(pk[None], 3, axis=1), R, axis=0)  # (R, 3, n)
    best1 = np.argmin(one, axis=1)
    flat2 = two.reshape(R, -1)
    best2 = np.argmin(flat2, axis=1)
    c1 = one[np.arange(R), best1]
    c2 = flat2[np.arange(R), best2]
    use1 = (c1 < direct) & (c1 <= c2)
    use2 = (c2 < direct) & (c2 < c1)
    W[use1, 0] = V[best1[use1]]
    i2, j2 = np.divmod(best2, V.shape[0])
    W[use2, 0] = V[i2[use2]]
    W[use2, 1] = V[j2[use2]]
    return W
