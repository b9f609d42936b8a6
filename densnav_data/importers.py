"""Import a user's own trajectory logs (CSV, NPZ) into a trajectory dataset, without MuJoCo.

Both importers take a column (CSV) or key (NPZ) mapping for the state ``x``, the input ``u``,
optional derivatives ``xdot``, an optional episode id (rows with the same id, contiguous, form an
episode; default: one episode) and either a sampling period ``dt`` or a time column (uniform
steps inside each episode; ``dt`` is then inferred, or checked if given too).
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from densnav_data.dataset import SAMPLINGS, DatasetWriter, prepare_output
from densnav_data.errors import DensnavError, check_finite
from densnav_data.geometry import Box
from densnav_data.provenance import provenance
from densnav_data.textfiles import read_utf8

DT_RTOL = 1e-6


def _loc(k: int, lines: np.ndarray | None) -> str:
    return f"line {int(lines[k])}" if lines is not None else f"row {k}"


def _episode_slices(ids: np.ndarray, where: str, lines: np.ndarray | None = None) -> list[slice]:
    """Contiguous runs of equal ids; an id reappearing later is an error naming the row/line."""
    if ids.size == 0:
        return []
    change = np.flatnonzero(ids[1:] != ids[:-1]) + 1
    starts = np.concatenate([[0], change])
    stops = np.concatenate([change, [ids.size]])
    seen: set = set()
    for a in starts:
        key = ids[a].item() if hasattr(ids[a], "item") else ids[a]
        if key in seen:
            raise DensnavError(
                f"{where}: episode id {key!r} reappears at {_loc(a, lines)}; "
                "rows of an episode must be contiguous"
            )
        seen.add(key)
    return [slice(int(a), int(b)) for a, b in zip(starts, stops, strict=True)]


def _resolve_dt(
    t: np.ndarray | None,
    episodes: list[slice],
    dt: float | None,
    where: str,
    lines: np.ndarray | None = None,
) -> float:
    if dt is not None and not (np.isfinite(dt) and dt > 0):
        raise DensnavError(f"{where}: dt must be a finite number > 0, got {dt!r}")
    if t is None:
        if dt is None:
            raise DensnavError(f"{where}: give dt or a time column")
        return float(dt)
    steps = []
    for s in episodes:
        d = np.diff(t[s])
        if d.size == 0:
            continue
        if np.any(d <= 0):
            k = int(np.flatnonzero(d <= 0)[0]) + s.start + 1
            raise DensnavError(
                f"{where}: time does not increase at {_loc(k, lines)} (t = {float(t[k])!r})"
            )
        steps.append(d)
    if not steps:
        if dt is None:
            raise DensnavError(f"{where}: episodes of one sample need an explicit dt")
        return float(dt)
    all_d = np.concatenate(steps)
    ref = float(np.median(all_d)) if dt is None else float(dt)
    bad = np.abs(all_d - ref) > DT_RTOL * ref + 1e-12
    if bad.any():
        raise DensnavError(
            f"{where}: time steps are not uniform (dt {ref:g}, found a step of {all_d[bad][0]:g})"
        )
    return ref


def write_log_dataset(
    out: str | Path,
    *,
    x: np.ndarray,
    u: np.ndarray,
    xdot: np.ndarray | None,
    t: np.ndarray | None,
    episodes: list[slice],
    dt: float,
    state_names: list[str],
    control_names: list[str],
    source: str,
    sampling: str,
    box: Box | None = None,
    overwrite: bool = False,
) -> Path:
    """Write already-parsed log arrays as a dataset (shared by the CSV and NPZ importers)."""
    if sampling not in SAMPLINGS:
        raise DensnavError(f"sampling must be one of {', '.join(SAMPLINGS)}, got {sampling!r}")
    for name, arr in (("x", x), ("u", u), ("xdot", xdot), ("t", t)):
        if arr is not None:
            check_finite(name, arr, where=source)
    if box is None and x.shape[0]:
        lo, hi = x.min(axis=0), x.max(axis=0)
        pad = np.where(hi > lo, 0.0, 1.0)
        box = Box(tuple(lo - pad), tuple(hi + pad))
    prepare_output(out, overwrite)
    settings = {"source": source, "dt": dt, "sampling": sampling}
    with DatasetWriter(
        out,
        state_names=state_names,
        control_names=control_names,
        dt=dt,
        has_xdot=xdot is not None,
        box=box,
        overwrite=True,
        attrs={
            "robot": None,
            "seed": None,
            "excitation": {"kind": "log"},
            "initial": {"kind": "log"},
            "sampling": sampling,
            "control_hold": "unknown",
            "xdot_source": "log" if xdot is not None else None,
            "imported_from": source,
            "domain_source": "data bounds" if box is not None else None,
            "provenance": provenance(**settings),
        },
    ) as w:
        for s in episodes:
            tt = t[s] if t is not None else np.arange(s.stop - s.start) * dt
            w.append_episode(x[s], u[s], None if xdot is None else xdot[s], tt)
    return Path(out)


def import_csv(
    path: str | Path,
    out: str | Path,
    *,
    state_columns: list[str],
    control_columns: list[str],
    xdot_columns: list[str] | None = None,
    episode_column: str | None = None,
    time_column: str | None = None,
    dt: float | None = None,
    sampling: str = "start_of_hold",
    box: Box | None = None,
    overwrite: bool = False,
) -> Path:
    """Import a CSV log (header row, one sample per line) into a dataset at ``out``.

    Parameters
    ----------
    path
        CSV file with a header naming the columns.
    out
        Output dataset path (refused if it exists unless ``overwrite``).
    state_columns, control_columns
        Columns of x (n) and u (m), in order.
    xdot_columns
        Optional columns of the state derivative (n).
    episode_column
        Optional episode id column (any text; contiguous rows form an episode).
    time_column
        Optional time column; steps must be uniform within episodes.
    dt
        Sampling period; required without a time column.
    sampling
        ``"start_of_hold"`` (u_k applied from t_k on, default for logs), ``"end_of_hold"`` or
        ``"unknown"``.
    box
        Domain recorded in the dataset (default: the bounding box of the logged states).

    Raises
    ------
    DensnavError
        Missing file or column (named), a non-numeric cell (file, line and column named), NaN/Inf,
        non-uniform time steps, dt <= 0.
    """
    p = Path(path)
    if not p.is_file():
        raise DensnavError(f"{p}: no such CSV file")
    if xdot_columns is not None and len(xdot_columns) != len(state_columns):
        raise DensnavError(
            f"{p}: {len(xdot_columns)} xdot columns for {len(state_columns)} state columns"
        )
    _check_column_roles(p, state_columns, control_columns, xdot_columns, time_column,
                        episode_column)
    reader = csv.reader(read_utf8(p, "CSV").splitlines())
    try:
        header = [h.strip() for h in next(reader)]
    except StopIteration:
        raise DensnavError(f"{p}: empty CSV file (no header row)") from None
    wanted = list(state_columns) + list(control_columns) + list(xdot_columns or [])
    wanted += [c for c in (time_column,) if c]
    for col in wanted + ([episode_column] if episode_column else []):
        if col not in header:
            raise DensnavError(f"{p}: missing column '{col}' (columns: {', '.join(header)})")
        if header.count(col) > 1:
            raise DensnavError(f"{p}: column '{col}' appears {header.count(col)} times in the "
                               "header")
    index = {c: header.index(c) for c in wanted}
    values: list[list[float]] = []
    ids: list[str] = []
    line_nums: list[int] = []
    for row in reader:
        line = reader.line_num
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != len(header):
            raise DensnavError(
                f"{p}: line {line} (a row) has {len(row)} cells, the header has {len(header)}"
            )
        values.append(_numbers(p, line, row, index))
        line_nums.append(line)
        if episode_column:
            ids.append(row[header.index(episode_column)].strip())
    if not values:
        raise DensnavError(f"{p}: no data rows")
    data = np.asarray(values, dtype=np.float64)
    n, m = len(state_columns), len(control_columns)
    x, u = data[:, :n], data[:, n : n + m]
    xdot = data[:, n + m : 2 * n + m] if xdot_columns else None
    t = data[:, len(wanted) - 1] if time_column else None
    lines = np.asarray(line_nums)
    for name, arr in (("x", x), ("u", u), ("xdot", xdot), ("t", t)):
        if arr is not None and not np.isfinite(arr).all():
            r = int(np.flatnonzero(~np.isfinite(arr.reshape(arr.shape[0], -1)).all(axis=1))[0])
            raise DensnavError(f"{p}: {name} holds NaN or Inf ({_loc(r, lines)})")
    id_arr = np.asarray(ids) if episode_column else np.zeros(x.shape[0], dtype=int)
    episodes = _episode_slices(id_arr, str(p), lines)
    dt = _resolve_dt(t, episodes, dt, str(p), lines)
    return write_log_dataset(
        out, x=x, u=u, xdot=xdot, t=t, episodes=episodes, dt=dt,
        state_names=list(state_columns), control_names=list(control_columns),
        source=str(p), sampling=sampling, box=box, overwrite=overwrite,
    )


def _check_column_roles(p: Path, state: list[str], control: list[str],
                        xdot: list[str] | None, time: str | None, episode: str | None) -> None:
    """Every column in one role only, and once in it."""
    seen: dict[str, str] = {}
    roles = [("state", state), ("control", control), ("xdot", xdot or []),
             ("time", [time] if time else []), ("episode", [episode] if episode else [])]
    for role, cols in roles:
        for col in cols:
            if col in seen:
                both = role if seen[col] == role else f"{seen[col]} and {role}"
                raise DensnavError(f"{p}: column '{col}' is given twice (as {both})")
            seen[col] = role


def _numbers(p: Path, line: int, row: list[str], index: dict[str, int]) -> list[float]:
    """The wanted cells of one CSV row as floats (a non-number names file, line and column)."""
    rec = []
    for col, k in index.items():
        cell = row[k].strip()
        try:
            rec.append(float(cell))
        except ValueError:
            raise DensnavError(f"{p}: line {line}, column '{col}': {cell!r} is not a number"
                               ) from None
    return rec


def import_npz(
    path: str | Path,
    out: str | Path,
    *,
    x_key: str = "x",
    u_key: str = "u",
    xdot_key: str | None = None,
    episode_key: str | None = None,
    episode_ends_key: str | None = None,
    time_key: str | None = None,
    dt: float | None = None,
    state_names: list[str] | None = None,
    control_names: list[str] | None = None,
    sampling: str = "start_of_hold",
    box: Box | None = None,
    overwrite: bool = False,
) -> Path:
    """Import an NPZ log into a dataset at ``out``.

    Parameters
    ----------
    path, x_key, u_key
        ``.npz`` file holding ``x (N, n)`` and ``u (N, m)`` under the keys ``x_key`` and
        ``u_key``.
    out, sampling, box, overwrite
        As in :func:`import_csv`.
    xdot_key
        Key of ``xdot (N, n)``; default: ``"xdot"`` if present.
    episode_key
        Key of per-row episode ids ``(N,)`` (contiguous runs form episodes); or
    episode_ends_key
        Key of ``episode_ends (E,)`` (defaults: ``"episode_ends"`` if present, else one episode).
    time_key
        Key of per-row times ``(N,)``; default ``"t"`` if present. Else ``dt`` (or a scalar
        ``dt`` entry in the file) is required.
    state_names, control_names
        Column names (default ``x0, x1, ...`` and ``u0, u1, ...``).

    Raises
    ------
    DensnavError
        Missing file or key (named), wrong shapes (named), NaN/Inf, non-uniform time, dt <= 0.
    """
    p = Path(path)
    x, u, xdot, t, ids, ends, dt = _read_npz(p, x_key, u_key, xdot_key, episode_key,
                                              episode_ends_key, time_key, dt)
    N = x.shape[0]
    if ids is not None:
        episodes = _episode_slices(ids, str(p))
    elif ends is not None:
        ends = np.asarray(ends).reshape(-1).astype(np.int64)
        steps = np.diff(np.concatenate([[0], ends]))
        if ends.size == 0 or np.any(steps <= 0) or ends[-1] != N:
            raise DensnavError(
                f"{p}: episode_ends must increase strictly and end at {N}, got {ends.tolist()[:8]}"
            )
        starts = np.concatenate([[0], ends[:-1]])
        episodes = [slice(int(a), int(b)) for a, b in zip(starts, ends, strict=True)]
    else:
        episodes = [slice(0, N)]
    for name, arr in (("x", x), ("u", u), ("xdot", xdot), ("t", t)):
        if arr is not None:
            check_finite(name, arr, where=str(p))
    dt = _resolve_dt(t, episodes, dt, str(p))
    n, m = x.shape[1], u.shape[1]
    return write_log_dataset(
        out, x=x, u=u, xdot=xdot, t=t, episodes=episodes, dt=dt,
        state_names=state_names or [f"x{i}" for i in range(n)],
        control_names=control_names or [f"u{j}" for j in range(m)],
        source=str(p), sampling=sampling, box=box, overwrite=overwrite,
    )


def _read_npz(p: Path, x_key: str, u_key: str, xdot_key: str | None, episode_key: str | None,
              episode_ends_key: str | None, time_key: str | None, dt: float | None) -> tuple:
    """The arrays of an NPZ log (named keys required, defaults optional), shapes checked:
    x (N, n), u (N, m), xdot (N, n) or None, t (N,) or None, episode ids (N,) or None, episode
    ends or None, and dt (a scalar ``dt`` entry when not given)."""
    if not p.is_file():
        raise DensnavError(f"{p}: no such NPZ file")
    try:
        npz = np.load(p, allow_pickle=False)
    except (OSError, ValueError, EOFError) as exc:
        raise DensnavError(f"{p}: not a readable .npz file ({exc})") from exc
    if not isinstance(npz, np.lib.npyio.NpzFile):
        raise DensnavError(f"{p}: a single .npy array, not an .npz archive of named arrays "
                           "(save with numpy.savez(path, x=..., u=...))")
    with npz:
        keys = set(npz.files)

        def get(key: str | None, required: bool = False) -> np.ndarray | None:
            if key is None:
                return None
            if key not in keys:
                if required:
                    raise DensnavError(
                        f"{p}: missing key '{key}' (keys: {', '.join(sorted(keys))})"
                    )
                return None
            try:
                arr = npz[key]
            except (ValueError, OSError, EOFError) as exc:  # object / pickled arrays, bad zip
                raise DensnavError(f"{p}: key '{key}' cannot be read without pickle ({exc})"
                                   ) from None
            if key != episode_key and (not np.issubdtype(arr.dtype, np.number)
                                       or np.iscomplexobj(arr)):
                what = "complex" if np.iscomplexobj(arr) else "not numeric"
                raise DensnavError(f"{p}: key '{key}' is {what} (dtype {arr.dtype})")
            return arr

        x = get(x_key, required=True).astype(np.float64)
        u = get(u_key, required=True).astype(np.float64)
        xdot = get(xdot_key, required=True) if xdot_key else get("xdot")
        t = get(time_key, required=True) if time_key else get("t")
        ids = get(episode_key, required=True) if episode_key else None
        ends = (
            get(episode_ends_key, required=True)
            if episode_ends_key
            else (get("episode_ends") if ids is None else None)
        )
        if dt is None and "dt" in keys:
            dt_arr = get("dt")
            if dt_arr.size != 1:
                raise DensnavError(f"{p}: key 'dt' must be one number, got shape {dt_arr.shape}")
            dt = float(dt_arr.reshape(-1)[0])
    if x.ndim == 1:
        x = x[:, None]
    if u.ndim == 1:
        u = u[:, None]
    N = x.shape[0]
    if N == 0:
        raise DensnavError(f"{p}: '{x_key}' has no rows (no samples to import)")
    if x.ndim != 2:
        raise DensnavError(f"{p}: '{x_key}' must be (N, n), got shape {x.shape}")
    if u.ndim != 2 or u.shape[0] != N:
        raise DensnavError(f"{p}: '{u_key}' has shape {u.shape}, expected ({N}, m)")
    if xdot is not None:
        xdot = np.asarray(xdot, dtype=np.float64)
        if xdot.ndim == 1:
            xdot = xdot[:, None]
        if xdot.shape != x.shape:
            raise DensnavError(f"{p}: xdot has shape {xdot.shape}, expected {x.shape}")
    if t is not None:
        t = np.asarray(t, dtype=np.float64).reshape(-1)
        if t.shape != (N,):
            raise DensnavError(f"{p}: time has shape {t.shape}, expected ({N},)")
    if ids is not None:
        ids = np.asarray(ids).reshape(-1)
        if ids.shape != (N,):
            raise DensnavError(f"{p}: episode ids have shape {ids.shape}, expected ({N},)")
    return x, u, xdot, t, ids, ends, dt
