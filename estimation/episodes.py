"""Rows of whole episodes: which episodes a fit uses, the dataset's blocks of them, and the
derivative samples of their rows by finite differences (the ZOH-aware schemes of
:func:`finite_differences`, row semantics in CONTRACT.md).
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np

from densnav_data.dataset import TrajectoryDataset
from densnav_data.errors import DensnavError
from densnav_data.progress import progress_bar

__all__ = [
    "dataset_chunks",
    "episode_ends_from_ids",
    "episode_mask",
    "finite_difference_rows",
    "finite_differences",
    "pick_difference",
    "select_episodes",
    "uses_finite_differences",
]


def finite_differences(
    X: np.ndarray, U: np.ndarray, episode_ends: np.ndarray, dt: float, scheme: str = "backward"
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Derivative samples from positions inside episodes (never across an episode boundary).

    Row semantics (CONTRACT.md): row k holds x(t_k) at the END of hold period k and the input
    u_k held during it.

    * ``"backward"``: ``(x_k - x_{k-1}) / dt`` is the mean velocity over period k, i.e. it
      matches u_k exactly for any excitation; it is paired with the midpoint
      ``(x_{k-1} + x_k) / 2`` (second-order in the state) and u_k.
    * ``"central"``: ``(x_{k+1} - x_{k-1}) / (2 dt)`` averages periods k and k+1; by control
      affinity it matches the mean input ``(u_k + u_{k+1}) / 2``, which is what it is paired with
      (at x_k). Second order for smooth excitation.

    Returns
    -------
    (X_s, U_s, Xdot_s)
        Samples usable for the regression.

    Raises
    ------
    DensnavError
        If no episode is long enough (2 rows for backward/forward, 3 for central).
    """
    need = 3 if scheme == "central" else 2
    if scheme not in ("backward", "forward", "central"):
        raise DensnavError(
            f"finite differences: scheme must be backward|forward|central, got {scheme!r}"
        )
    if not (np.isfinite(dt) and dt > 0):
        raise DensnavError(f"finite differences: dt must be positive, got {dt!r}")
    ends = np.asarray(episode_ends, dtype=np.int64)
    starts = np.concatenate([[0], ends[:-1]])
    lengths = ends - starts
    if lengths.size == 0 or lengths.max() < need:
        longest = int(lengths.max()) if lengths.size else 0
        raise DensnavError(
            f"no xdot and episodes too short for {scheme} finite differences: longest episode has "
            f"{longest} rows, need >= {need}"
        )
    k = finite_difference_rows(X.shape[0], ends, scheme)
    if scheme == "backward":
        Xs = 0.5 * (X[k] + X[k - 1])
        return Xs, U[k], (X[k] - X[k - 1]) / dt
    if scheme == "forward":
        return 0.5 * (X[k] + X[k + 1]), U[k], (X[k + 1] - X[k]) / dt
    return X[k], 0.5 * (U[k] + U[k + 1]), (X[k + 1] - X[k - 1]) / (2.0 * dt)


def finite_difference_rows(n_rows: int, episode_ends: np.ndarray, scheme: str) -> np.ndarray:
    """The rows k the samples of :func:`finite_differences` sit at (its row semantics)."""
    ends = np.asarray(episode_ends, dtype=np.int64)
    starts = np.concatenate([[0], ends[:-1]])
    valid = np.ones(int(n_rows), dtype=bool)
    if scheme in ("backward", "central"):
        valid[starts] = False  # first row of every episode has no predecessor
    if scheme in ("forward", "central"):
        valid[ends - 1] = False  # last row of every episode has no successor
    return np.flatnonzero(valid)


def pick_difference(attrs: dict[str, Any] | None, difference: str = "auto") -> str:
    """Finite-difference scheme from the dataset's sampling convention.

    ``backward`` for end-of-hold logs (MuJoCo collection), ``forward`` for start-of-hold logs
    (u_k applied from t_k on, the usual convention of imported logs), else ``central``.
    """
    if difference != "auto":
        return difference
    attrs = attrs or {}
    if attrs.get("sampling") == "end_of_hold" or attrs.get("control_hold") == "zero_order":
        return "backward"
    if attrs.get("sampling") == "start_of_hold":
        return "forward"
    return "central"


def episode_ends_from_ids(ids: np.ndarray) -> np.ndarray:
    """Local episode ends (exclusive row indices) of a run of per-row episode ids."""
    ids = np.asarray(ids)
    if ids.size == 0:
        return np.zeros(0, dtype=np.int64)
    return np.append(np.flatnonzero(np.diff(ids) != 0) + 1, ids.size).astype(np.int64)


def episode_mask(episodes: np.ndarray | None, n_episodes: int) -> np.ndarray | None:
    """Boolean mask (E,) over episodes from indices or a mask; None (all episodes) stays None.

    Raises
    ------
    DensnavError
        A mask of the wrong length or an index outside ``0 .. n_episodes - 1``.
    """
    if episodes is None:
        return None
    episodes = np.asarray(episodes)
    if episodes.dtype == bool:
        if episodes.shape != (n_episodes,):
            raise DensnavError(
                f"episodes: boolean mask has shape {episodes.shape}, the dataset has "
                f"{n_episodes} episodes"
            )
        return episodes.copy()
    idx = episodes.astype(np.int64).ravel()
    if idx.size and (idx.min() < 0 or idx.max() >= n_episodes):
        raise DensnavError(
            f"episodes: index {int(idx.min() if idx.min() < 0 else idx.max())} out of range for "
            f"{n_episodes} episodes"
        )
    mask = np.zeros(n_episodes, dtype=bool)
    mask[idx] = True
    return mask


def select_episodes(
    keep: np.ndarray | None, ids: np.ndarray, *arrays: np.ndarray | None
) -> tuple[np.ndarray | None, ...]:
    """``(ids, *arrays)`` restricted to the rows whose episode is kept (``keep`` None: all)."""
    ids = np.asarray(ids)
    if keep is None:
        return (ids, *arrays)
    sel = keep[ids]
    return (ids[sel], *(None if a is None else np.asarray(a)[sel] for a in arrays))


def dataset_chunks(
    dataset: TrajectoryDataset, rows: int, keep: np.ndarray | None = None, progress: bool = False
) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray]]:
    """Non-empty ``(x, u, xdot | None, episode_ids)`` blocks of whole kept episodes, with a tqdm
    bar over the dataset's rows (shared by the estimators' ``fit_dataset``)."""
    with progress_bar(total=int(dataset.n_samples), unit="rows", desc="fit",
                      enabled=progress) as bar:
        for chunk in dataset.iter_chunks(rows=rows):
            ids, x, u, xd = select_episodes(keep, chunk.episode_ids, chunk.x, chunk.u, chunk.xdot)
            if len(ids):
                yield x, u, xd, ids
            bar.update(len(chunk.x))


def uses_finite_differences(derivatives: str, has_xdot: bool) -> bool:
    """Whether the ``derivatives`` setting (``xdot|finite_difference|auto``) differentiates x."""
    return derivatives == "finite_difference" or (derivatives == "auto" and not has_xdot)
