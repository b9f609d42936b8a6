"""Importing user logs (CSV, NPZ) into trajectory datasets, and every bad log."""

from __future__ import annotations

import numpy as np
import pytest

from densnav_data.dataset import TrajectoryDataset
from densnav_data.errors import DensnavError
from densnav_data.importers import import_csv, import_npz


def _log(seed=0, n_ep=3):
    rng = np.random.default_rng(seed)
    rows = []
    for ep in range(n_ep):
        T = 5 + ep
        x = rng.normal(size=(T, 2))
        u = rng.uniform(-1, 1, size=(T, 2))
        xd = rng.normal(size=(T, 2))
        t = 0.1 * np.arange(T)
        for k in range(T):
            rows.append([f"run{ep}", t[k], *x[k], *u[k], *xd[k]])
    return rows


def _write_csv(path, rows, header="episode,time,px,py,vx,vy,dpx,dpy"):
    lines = [header] + [",".join(str(v) for v in r) for r in rows]
    path.write_text("\n".join(lines) + "\n")
    return path


CSV_KW = dict(
    state_columns=["px", "py"],
    control_columns=["vx", "vy"],
    episode_column="episode",
    time_column="time",
)


def test_csv_round_trip(tmp_path):
    rows = _log()
    src = _write_csv(tmp_path / "log.csv", rows)
    out = import_csv(src, tmp_path / "log.zarr", xdot_columns=["dpx", "dpy"], **CSV_KW)
    ds = TrajectoryDataset.open(out)
    data = np.array([r[1:] for r in rows], dtype=float)
    assert ds.n_episodes == 3 and ds.episode_ends.tolist() == [5, 11, 18]
    assert ds.dt == pytest.approx(0.1, rel=1e-9) and ds.state_names == ["px", "py"]
    np.testing.assert_array_equal(ds.x, data[:, 1:3])
    np.testing.assert_array_equal(ds.u, data[:, 3:5])
    np.testing.assert_array_equal(ds.xdot, data[:, 5:7])
    np.testing.assert_array_equal(ds.t, data[:, 0])
    assert ds.sampling == "start_of_hold" and ds.attrs["imported_from"] == str(src)
    assert np.all(ds.box.contains(ds.x))


def test_csv_without_time_or_episodes(tmp_path):
    src = _write_csv(tmp_path / "log.csv", _log(n_ep=1))
    ds = TrajectoryDataset.open(
        import_csv(
            src,
            tmp_path / "a.zarr",
            state_columns=["px", "py"],
            control_columns=["vx", "vy"],
            dt=0.02,
            sampling="end_of_hold",
        )
    )
    assert ds.n_episodes == 1 and not ds.has_xdot and ds.dt == 0.02
    np.testing.assert_allclose(ds.t, 0.02 * np.arange(5))
    assert ds.sampling == "end_of_hold"


def test_csv_missing_column(tmp_path):
    src = _write_csv(tmp_path / "log.csv", _log())
    with pytest.raises(DensnavError, match=r"log.csv: missing column 'pz' \(columns: episode"):
        import_csv(src, tmp_path / "o.zarr", **(CSV_KW | {"state_columns": ["px", "pz"]}))
    assert not (tmp_path / "o.zarr").exists()


def test_csv_non_numeric_cell_names_line_and_column(tmp_path):
    rows = _log()
    rows[6][4] = "fast"  # data row 7 -> line 8 (header is line 1); column vx
    src = _write_csv(tmp_path / "log.csv", rows)
    with pytest.raises(DensnavError, match=r"log.csv: line 8, column 'vx': 'fast' is not a number"):
        import_csv(src, tmp_path / "o.zarr", **CSV_KW)


def test_csv_nan_cell_names_line(tmp_path):
    rows = _log()
    rows[2][2] = "nan"
    src = _write_csv(tmp_path / "log.csv", rows)
    with pytest.raises(DensnavError, match=r"x holds NaN or Inf \(line 4\)"):
        import_csv(src, tmp_path / "o.zarr", **CSV_KW)


def test_csv_bad_time_and_episodes(tmp_path):
    rows = _log()
    rows[3][1] = 0.35  # non-uniform step inside episode run0
    src = _write_csv(tmp_path / "a.csv", rows)
    with pytest.raises(DensnavError, match="time steps are not uniform"):
        import_csv(src, tmp_path / "o.zarr", **CSV_KW)
    rows = _log()
    rows[2][1] = rows[1][1]
    src = _write_csv(tmp_path / "b.csv", rows)
    with pytest.raises(DensnavError, match="time does not increase at line 4"):
        import_csv(src, tmp_path / "o.zarr", **CSV_KW)
    rows = _log()
    rows.append(list(rows[0]))  # run0 again at the end
    src = _write_csv(tmp_path / "c.csv", rows)
    with pytest.raises(DensnavError, match="episode id 'run0' reappears at line 20"):
        import_csv(src, tmp_path / "o.zarr", **CSV_KW)
    src = _write_csv(tmp_path / "d.csv", _log())
    kw = CSV_KW | {"time_column": None}
    with pytest.raises(DensnavError, match="give dt or a time column"):
        import_csv(src, tmp_path / "o.zarr", **kw)
    with pytest.raises(DensnavError, match="dt must be a finite number > 0, got 0.0"):
        import_csv(src, tmp_path / "o.zarr", dt=0.0, **kw)
    with pytest.raises(DensnavError, match="dt must be a finite number > 0, got -0.1"):
        import_csv(src, tmp_path / "o.zarr", dt=-0.1, **kw)
    with pytest.raises(DensnavError, match="no such CSV file"):
        import_csv(tmp_path / "none.csv", tmp_path / "o.zarr", **CSV_KW)


def test_csv_refuses_existing_output(tmp_path):
    src = _write_csv(tmp_path / "log.csv", _log())
    import_csv(src, tmp_path / "o.zarr", **CSV_KW)
    with pytest.raises(DensnavError, match="already holds a dataset; pass --overwrite"):
        import_csv(src, tmp_path / "o.zarr", **CSV_KW)
    import_csv(src, tmp_path / "o.zarr", overwrite=True, **CSV_KW)


def test_npz_round_trip_with_ids_and_ends(tmp_path):
    rng = np.random.default_rng(1)
    x, u, xd = rng.normal(size=(30, 2)), rng.normal(size=(30, 2)), rng.normal(size=(30, 2))
    ids = np.repeat([7, 3, 9], [10, 12, 8])
    t = np.concatenate([0.5 * np.arange(n) for n in (10, 12, 8)])
    np.savez(tmp_path / "a.npz", x=x, u=u, xdot=xd, run=ids, t=t)
    ds = TrajectoryDataset.open(
        import_npz(tmp_path / "a.npz", tmp_path / "a.zarr", episode_key="run")
    )
    assert ds.episode_ends.tolist() == [10, 22, 30] and ds.dt == 0.5
    np.testing.assert_array_equal(ds.xdot, xd)
    np.savez(tmp_path / "b.npz", pos=x, vel=u, episode_ends=np.array([4, 30]), dt=0.25)
    ds = TrajectoryDataset.open(
        import_npz(
            tmp_path / "b.npz",
            tmp_path / "b.zarr",
            x_key="pos",
            u_key="vel",
            state_names=["a", "b"],
        )
    )
    assert ds.episode_ends.tolist() == [4, 30] and ds.dt == 0.25 and not ds.has_xdot
    assert ds.state_names == ["a", "b"] and ds.control_names == ["u0", "u1"]
    np.testing.assert_array_equal(ds.x, x)


def test_npz_errors(tmp_path):
    x = np.zeros((10, 2))
    np.savez(tmp_path / "a.npz", x=x, u=np.zeros((9, 2)))
    with pytest.raises(DensnavError, match=r"'u' has shape \(9, 2\), expected \(10, m\)"):
        import_npz(tmp_path / "a.npz", tmp_path / "o.zarr", dt=0.1)
    np.savez(tmp_path / "b.npz", x=x)
    with pytest.raises(DensnavError, match="missing key 'u'"):
        import_npz(tmp_path / "b.npz", tmp_path / "o.zarr", dt=0.1)
    bad = x.copy()
    bad[4, 0] = np.inf
    np.savez(tmp_path / "c.npz", x=bad, u=np.zeros((10, 1)))
    with pytest.raises(DensnavError, match=r"x holds NaN or Inf \(first at row 4\)"):
        import_npz(tmp_path / "c.npz", tmp_path / "o.zarr", dt=0.1)
    np.savez(tmp_path / "d.npz", x=x, u=x, episode_ends=np.array([6, 5, 10]))
    with pytest.raises(DensnavError, match="episode_ends must increase strictly and end at 10"):
        import_npz(tmp_path / "d.npz", tmp_path / "o.zarr", dt=0.1)
    np.savez(tmp_path / "e.npz", x=x, u=x)
    with pytest.raises(DensnavError, match="give dt or a time column"):
        import_npz(tmp_path / "e.npz", tmp_path / "o.zarr")
    (tmp_path / "f.npz").write_text("not an npz")
    with pytest.raises(DensnavError, match="not a readable .npz file"):
        import_npz(tmp_path / "f.npz", tmp_path / "o.zarr", dt=0.1)
