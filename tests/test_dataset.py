"""Trajectory dataset format: round trip, chunked iteration, dask, and every invalid store."""

from __future__ import annotations

import numpy as np
import pytest
import zarr

from densnav_data.dataset import CHUNK_ROWS, SCHEMA, DatasetWriter, TrajectoryDataset
from densnav_data.errors import DensnavError
from densnav_data.geometry import Box


def _episodes(seed=0, n_ep=9, n=2, m=2):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n_ep):
        T = int(rng.integers(1, 40))
        out.append(
            {
                "x": rng.normal(size=(T, n)),
                "u": rng.normal(size=(T, m)),
                "xdot": rng.normal(size=(T, n)),
                "t": (np.arange(T) + 1) * 0.1,
            }
        )
    return out


def _write(path, episodes, chunk_rows=25, **kw):
    with DatasetWriter(
        path,
        state_names=["x", "y"],
        control_names=["ux", "uy"],
        dt=0.1,
        box=Box.cube(2),
        chunk_rows=chunk_rows,
        attrs={"seed": 3, "sampling": "end_of_hold"},
        **kw,
    ) as w:
        for ep in episodes:
            w.append_episode(**ep)
    return path


@pytest.fixture
def store(tmp_path):
    eps = _episodes()
    return _write(tmp_path / "d.zarr", eps), eps


def test_round_trip(store):
    path, eps = store
    ds = TrajectoryDataset.open(path)
    assert ds.attrs["schema"] == SCHEMA and ds.attrs["schema_version"] == 1
    assert ds.status == "complete" and ds.sampling == "end_of_hold" and ds.attrs["seed"] == 3
    assert ds.dt == 0.1 and ds.n_episodes == len(eps) and ds.has_xdot
    assert ds.n_samples == sum(len(e["x"]) for e in eps)
    assert ds.state_names == ["x", "y"] and ds.control_names == ["ux", "uy"]
    assert ds.box == Box.cube(2) and ds.robot_name is None
    for key in ("x", "u", "xdot", "t"):
        np.testing.assert_array_equal(getattr(ds, key), np.concatenate([e[key] for e in eps]))
    for k, ep in enumerate(eps):
        got = ds.episode(k)
        for key in ep:
            np.testing.assert_array_equal(got[key], ep[key])
    np.testing.assert_array_equal(ds.episode(-1)["x"], eps[-1]["x"])
    with pytest.raises(DensnavError, match="out of range"):
        ds.episode(len(eps))
    assert "9 episodes" in ds.summary()


@pytest.mark.parametrize("rows", [1, 30, 64, 10_000])
def test_iter_chunks_whole_episodes(store, rows):
    path, eps = store
    ds = TrajectoryDataset.open(path)
    lengths = ds.episode_lengths
    seen = []
    for chunk in ds.iter_chunks(rows=rows):
        ids = np.unique(chunk.episode_ids)
        seen.extend(ids.tolist())
        # whole episodes only, and never more than `rows` rows unless a single episode
        assert len(chunk) == lengths[ids].sum()
        assert len(chunk) <= rows or ids.size == 1
        np.testing.assert_array_equal(chunk.x, np.concatenate([eps[i]["x"] for i in ids]))
    assert seen == list(range(len(eps)))


def test_to_dask(store):
    path, eps = store
    ds = TrajectoryDataset.open(path)
    arrs = ds.to_dask(rows=50)
    np.testing.assert_array_equal(arrs["u"].compute(), ds.u)
    np.testing.assert_array_equal(arrs["xdot"].compute(), ds.xdot)
    ids = arrs["episode_ids"]
    # dask blocks hold whole episodes
    for block in ids.to_delayed():
        b = block.compute()
        assert np.all(np.isin(np.unique(b), b)) and len(b) == ds.episode_lengths[np.unique(b)].sum()
    assert arrs["x"].chunks[0] == ids.chunks[0]


def test_writer_refuses_existing_unless_overwrite(store, tmp_path):
    path, eps = store
    with pytest.raises(DensnavError, match="already holds a dataset; pass --overwrite"):
        _write(path, eps)
    _write(path, eps[:2], overwrite=True)
    assert TrajectoryDataset.open(path).n_episodes == 2
    other = tmp_path / "folder"
    other.mkdir()
    (other / "precious.txt").write_text("keep me")
    with pytest.raises(DensnavError, match="is not a dataset; refusing"):
        _write(other, eps, overwrite=True)
    assert (other / "precious.txt").exists()


def test_writer_rejects_bad_episodes(tmp_path):
    with pytest.raises(DensnavError, match="dt must be a finite number > 0"):
        DatasetWriter(tmp_path / "a.zarr", state_names=["x"], control_names=["u"], dt=0.0)
    w = DatasetWriter(tmp_path / "b.zarr", state_names=["x", "y"], control_names=["u"], dt=0.1)
    with pytest.raises(DensnavError, match=r"u must have shape \(3, 1\)"):
        w.append_episode(np.zeros((3, 2)), np.zeros((3, 2)), np.zeros((3, 2)))
    with pytest.raises(DensnavError, match="x holds NaN or Inf"):
        w.append_episode(np.full((3, 2), np.nan), np.zeros((3, 1)), np.zeros((3, 2)))
    with pytest.raises(DensnavError, match=r"shape \(T>0, 2\)"):
        w.append_episode(np.zeros((0, 2)), np.zeros((0, 1)), np.zeros((0, 2)))


def test_uncommitted_tail_is_ignored(store):
    """A writer killed between data and episode_ends leaves extra rows: they are not episodes."""
    path, eps = store
    g = zarr.open_group(str(path), mode="r+")
    g.attrs["status"] = "writing"
    n = g["data/x"].shape[0]
    g["data/x"].resize((n + 7, 2))
    ds = TrajectoryDataset.open(path)
    assert ds.n_samples == n and ds.x.shape == (n, 2)


def test_grown_but_unwritten_episode_ends_are_ignored(store):
    """A writer killed between growing meta/episode_ends and writing the new ends into it (two
    files) leaves entries that read as the fill value 0: the store opens with the episodes
    committed before; a complete store with such entries is invalid."""
    path, eps = store
    g = zarr.open_group(str(path), mode="r+")
    ends = g["meta/episode_ends"][:]
    g["data/x"].resize((ends[-1] + 9, 2))  # the data rows of the lost episodes may be there
    g["meta/episode_ends"].resize((ends.size + 3,))
    assert np.array_equal(g["meta/episode_ends"][:], np.concatenate([ends, [0, 0, 0]]))
    with pytest.raises(DensnavError, match="strictly increasing and positive"):
        TrajectoryDataset.open(path)  # status complete: not a crash, a corrupt store
    g.attrs["status"] = "writing"
    ds = TrajectoryDataset.open(path)
    assert ds.n_episodes == ends.size and np.array_equal(ds.episode_ends, ends)
    np.testing.assert_array_equal(ds.episode(len(eps) - 1)["x"], eps[-1]["x"])


# ------------------------------------------------------------------ invalid stores
def _corrupt(path, how):
    g = zarr.open_group(str(path), mode="r+")
    if how == "version":
        g.attrs["schema_version"] = 2
    elif how == "schema":
        g.attrs["schema"] = "something.else"
    elif how in ("dt0", "dt-1"):
        g.attrs["dt"] = 0.0 if how == "dt0" else -1.0
    elif how == "decreasing":
        ends = g["meta/episode_ends"][:]
        ends[3], ends[4] = ends[4], ends[3]
        g["meta/episode_ends"][:] = ends
    elif how == "past_end":
        ends = g["meta/episode_ends"][:]
        ends[-1] += 5
        g["meta/episode_ends"][:] = ends
    elif how == "mismatch":
        n = g["data/u"].shape[0]
        g["data/u"].resize((n + 3, 2))
    elif how.startswith("nan_"):
        key = how[4:]
        a = g[f"data/{key}"]
        a[5, 1] = np.inf if key == "u" else np.nan
    elif how == "no_u":
        del g["data/u"]


@pytest.mark.parametrize(
    ("how", "message"),
    [
        ("version", "schema_version 2 is not supported"),
        ("schema", "not a densnav trajectory dataset"),
        ("dt0", "dt must be a finite number > 0, got 0.0"),
        ("dt-1", "dt must be a finite number > 0, got -1.0"),
        ("decreasing", "episode_ends must be strictly increasing and positive; entry 4 is"),
        ("past_end", "episode_ends reaches row .* but data/x has only"),
        ("mismatch", r"mismatched lengths \(data/x \d+, data/u \d+"),
        ("nan_x", r"data/x holds NaN or Inf \(first at row 5\)"),
        ("nan_u", r"data/u holds NaN or Inf \(first at row 5\)"),
        ("nan_xdot", r"data/xdot holds NaN or Inf \(first at row 5\)"),
        ("no_u", "missing array data/u"),
    ],
)
def test_invalid_store(store, how, message):
    path, _ = store
    _corrupt(path, how)
    with pytest.raises(DensnavError, match=message) as info:
        TrajectoryDataset.open(path)
    assert str(path) in str(info.value) and "\n" not in str(info.value)


def test_nan_beyond_the_first_read_chunk_names_its_global_row(tmp_path):
    """Validation reads in CHUNK_ROWS blocks; the reported row is the store's, not the block's."""

    T = 1000
    n_ep = CHUNK_ROWS // T + 3  # the last episodes lie in the second validation block
    rng = np.random.default_rng(1)
    eps = [{"x": rng.normal(size=(T, 2)), "u": rng.normal(size=(T, 2)), "xdot": np.zeros((T, 2)),
            "t": (np.arange(T) + 1) * 0.1} for _ in range(n_ep)]
    path = _write(tmp_path / "big.zarr", eps, chunk_rows=8192)
    bad_row = (n_ep - 1) * T + 17
    zarr.open_group(str(path), mode="r+")["data/u"][bad_row, 0] = np.nan
    with pytest.raises(DensnavError, match=rf"data/u holds NaN or Inf \(first at row {bad_row}\) "
                       rf"in episode {n_ep - 1}$"):
        TrajectoryDataset.open(path)


def test_missing_and_non_zarr_paths(tmp_path):
    with pytest.raises(DensnavError, match="no such dataset"):
        TrajectoryDataset.open(tmp_path / "nothing.zarr")
    folder = tmp_path / "plain"
    folder.mkdir()
    (folder / "a.txt").write_text("hi")
    with pytest.raises(DensnavError, match="not a zarr store"):
        TrajectoryDataset.open(folder)
    with pytest.raises(DensnavError, match="not a zarr store"):
        TrajectoryDataset.open(folder / "a.txt")
    zarr.open_group(str(tmp_path / "bare.zarr"), mode="w")
    with pytest.raises(DensnavError, match="not a densnav trajectory dataset"):
        TrajectoryDataset.open(tmp_path / "bare.zarr")
