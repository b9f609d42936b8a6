"""The generator-EDMD fit over dask arrays: a map-reduce of per-block sufficient statistics.

Every dask block (made of whole episodes, see ``TrajectoryDataset.to_dask``) is turned into
:class:`~estimation.statistics.SufficientStatistics` on a worker (map); the statistics are
summed (reduce) and solved once. The same call runs on the local threaded scheduler or against
a ``dask.distributed`` scheduler address (``tcp://HOST:PORT``, ``densnav fit --scheduler``).

BLAS oversubscription: each block task limits BLAS to one thread (threadpoolctl when installed;
otherwise the worker must have been started with OPENBLAS_NUM_THREADS=1 / OMP_NUM_THREADS=1,
which :func:`pin_blas_threads` sets for processes started afterwards).
"""

from __future__ import annotations

import contextlib
import os
from typing import Any

import numpy as np

from densnav_data.dataset import TrajectoryDataset
from densnav_data.errors import DensnavError
from densnav_data.progress import progress_bar
from estimation.dictionaries import Dictionary, dictionary_from_dict
from estimation.edmd import GeneratorEDMD, check_samples
from estimation.episodes import (
    episode_ends_from_ids,
    episode_mask,
    finite_differences,
    pick_difference,
    select_episodes,
    uses_finite_differences,
)
from estimation.statistics import StatisticsAccumulator, SufficientStatistics

__all__ = ["block_statistics", "dask_statistics", "fit_dask", "pin_blas_threads"]

_BLAS_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def pin_blas_threads(n: int = 1) -> dict[str, Any]:
    """Limit BLAS to ``n`` threads in this process; returns what was pinned (for reports)."""
    for var in _BLAS_VARS:
        os.environ[var] = str(n)
    out: dict[str, Any] = {var: str(n) for var in _BLAS_VARS}
    try:
        from threadpoolctl import threadpool_limits

        threadpool_limits(n)
        out["threadpoolctl"] = True
    except ImportError:
        out["threadpoolctl"] = False
    return out


@contextlib.contextmanager
def _one_blas_thread():
    """Pin the worker's BLAS to one thread for good (no restore on exit).

    Restoring on exit races between the worker's threads: one task's exit would restore the
    previous limit while another task is inside a GEMM, whose rounding then depends on the
    schedule (measured: bitwise different fits of the same data). One BLAS thread per worker is
    the intended state anyway.
    """
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # env vars set at worker start are then what limits BLAS
        yield
        return
    threadpool_limits(1)
    yield


def block_statistics(
    dictionary: dict[str, Any], n_inputs: int, x: np.ndarray, u: np.ndarray,
    xdot: np.ndarray | None, ids: np.ndarray, *, scheme: str | None, dt: float | None,
    method: str = "auto", keep: np.ndarray | None = None,
) -> SufficientStatistics:
    """Statistics of one block (runs on a worker). ``scheme`` None = use xdot."""
    with _one_blas_thread():
        d = dictionary_from_dict(dictionary)
        acc = StatisticsAccumulator(d, n_inputs, method=method)
        ids, x, u, xdot = select_episodes(keep, ids, np.asarray(x), np.asarray(u), xdot)
        if len(x):
            x, u, xdot = check_samples(d, x, u, xdot, "dask block")
            if scheme is not None:
                x, u, xdot = finite_differences(x, u, episode_ends_from_ids(ids), dt, scheme)
            acc.update(x, u, xdot)
        return acc.statistics


def _sum(*parts: SufficientStatistics) -> SufficientStatistics:
    total = parts[0]
    for p in parts[1:]:
        total = total.merge(p)
    return total


def dask_statistics(
    arrays: dict[str, Any],
    dictionary: Dictionary,
    *,
    derivatives: str = "xdot",
    scheme: str = "backward",
    dt: float | None = None,
    method: str = "auto",
    episodes: np.ndarray | None = None,
    scheduler: Any = None,
    progress: bool = False,
    split_every: int = 8,
) -> SufficientStatistics:
    """Map-reduce of per-block statistics over dask arrays.

    Parameters
    ----------
    arrays
        ``x, u`` (and ``xdot``), ``episode_ids``: dask arrays with the same row chunks, each
        block made of whole episodes (``TrajectoryDataset.to_dask()``).
    derivatives
        ``"xdot"`` or ``"finite_difference"`` (with ``scheme`` and ``dt``).
    episodes
        Optional boolean mask over episodes to use (training split; in :func:`fit_dask` also
        an index array).
    scheduler
        None (local threads), a ``distributed.Client``, or a scheduler address string.
    split_every
        Fan-in of the reduction tree.
    """
    import dask

    x, u = arrays["x"], arrays["u"]
    ids = arrays.get("episode_ids")
    if ids is None:
        raise DensnavError("dask fit: arrays need 'episode_ids' (blocks of whole episodes)")
    use_fd = derivatives == "finite_difference"
    xdot = None if use_fd else arrays.get("xdot")
    if not use_fd and xdot is None:
        raise DensnavError("dask fit: derivatives='xdot' but the store has no xdot")
    if x.shape[1] != dictionary.n_dims:
        raise DensnavError(
            f"dask fit: x has {x.shape[1]} columns but dictionary {dictionary.spec} is "
            f"{dictionary.n_dims}-dimensional"
        )
    n_inputs = int(u.shape[1])
    spec = dictionary.to_dict()
    rows = x.chunks[0]
    for name, a in (("u", u), ("xdot", xdot), ("episode_ids", ids)):
        if a is not None and a.chunks[0] != rows:
            raise DensnavError(f"dask fit: {name} row chunks {a.chunks[0][:3]}... differ from x")
    xb = x.rechunk({1: x.shape[1]}).to_delayed().ravel()
    ub = u.rechunk({1: u.shape[1]}).to_delayed().ravel()
    ib = ids.to_delayed().ravel()
    db = ([None] * len(xb) if xdot is None
          else xdot.rechunk({1: xdot.shape[1]}).to_delayed().ravel())
    keep = None if episodes is None else np.asarray(episodes, dtype=bool)
    block = dask.delayed(block_statistics, pure=True)
    parts = [
        block(spec, n_inputs, xi, ui, di, ii, scheme=scheme if use_fd else None, dt=dt,
              method=method, keep=keep)
        for xi, ui, di, ii in zip(xb, ub, db, ib, strict=True)
    ]
    client, own = _client(scheduler)
    bar = progress_bar(total=len(parts), unit="block", desc="fit (dask)", enabled=progress)
    try:
        if client is not None:
            from distributed import as_completed

            futures = client.compute(parts)
            position = {id(f): i for i, f in enumerate(futures)}
            done: dict[int, SufficientStatistics] = {}
            total, following = None, 0
            for fut in as_completed(futures):
                done[position[id(fut)]] = fut.result()
                fut.release()
                bar.update(1)
                while following in done:  # merge in block order: same data -> same bits
                    st = done.pop(following)
                    total = st if total is None else total.merge(st)
                    following += 1
            return total
        while len(parts) > 1:
            parts = [dask.delayed(_sum)(*parts[i:i + split_every])
                     for i in range(0, len(parts), split_every)]
        (total,) = dask.compute(parts[0], scheduler="threads")
        bar.update(bar.total)
        return total
    finally:
        bar.close()
        if own:
            client.close()


def _client(scheduler: Any) -> tuple[Any, bool]:
    if scheduler is None:
        return None, False
    if isinstance(scheduler, str):
        from distributed import Client

        try:
            return Client(scheduler, timeout="10s"), True
        except OSError as exc:
            raise DensnavError(f"dask scheduler {scheduler!r}: cannot connect ({exc})") from exc
    return scheduler, False


def fit_dask(
    estimator: GeneratorEDMD,
    dataset: TrajectoryDataset,
    *,
    episodes: np.ndarray | None = None,
    scheduler: Any = None,
    rows: int = 65536,
) -> GeneratorEDMD:
    """Fit ``estimator`` on a ``TrajectoryDataset`` through its dask arrays (see
    :func:`dask_statistics`); equals ``estimator.fit_dataset(dataset)`` to rounding."""
    dictionary = estimator.resolve_dictionary(dataset.box)
    use_fd = uses_finite_differences(estimator.derivatives, dataset.has_xdot)
    scheme = pick_difference(dataset.attrs, estimator.difference)
    episodes = episode_mask(episodes, dataset.n_episodes)
    stats = dask_statistics(
        dataset.to_dask(rows=rows), dictionary,
        derivatives="finite_difference" if use_fd else "xdot", scheme=scheme, dt=dataset.dt,
        method=estimator.method, episodes=episodes, scheduler=scheduler,
        progress=estimator.progress,
    )
    estimator.derivatives_ = scheme if use_fd else "xdot"
    return estimator.fit_statistics(stats, dictionary)
