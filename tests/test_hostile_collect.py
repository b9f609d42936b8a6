"""Hostile inputs to ``densnav collect``: every case is refused with one line naming the
culprit, exit 2, no traceback, and leaves every file as it was (checksums, nothing added).

The base folder (conftest ``w``) holds a valid dataset ``d.zarr`` that no failed
``--overwrite`` may touch."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest
from helpers import assert_refused

from densnav.cli import main
from densnav_data.dataset import TrajectoryDataset

CSV = "t,x,y,ux,uy\n0,0.1,0.2,1,0\n0.1,0.2,0.2,1,0\n0.2,0.3,0.2,1,0\n"
IMPORT = ["--state-columns", "x,y", "--control-columns", "ux,uy", "--time-column", "t"]


def _write(w: Path, name: str, data: bytes | str) -> str:
    path = w / name
    path.write_bytes(data.encode() if isinstance(data, str) else data)
    return str(path)


def _npz(w: Path, name: str = "in.npz", **arrays) -> str:
    np.savez(w / name, **arrays)
    return str(w / name)


GOOD_X, GOOD_U = np.zeros((6, 2)), np.ones((6, 2))

#: id -> (setup(w) -> source path or None, extra argv (SRC = the source), fragments)
CSV_CASES = {
    "utf16": (lambda w: _write(w, "a.csv", CSV.encode("utf-16")), [], ["a.csv", "UTF-8"]),
    "binary": (lambda w: _write(w, "a.csv", bytes(range(256)) * 4), [], ["a.csv"]),
    "latin1-header": (lambda w: _write(w, "a.csv", CSV.replace("ux", "\xfcx").encode("latin-1")),
                      [], ["a.csv", "UTF-8"]),
    "column-twice": (lambda w: _write(w, "a.csv", CSV.replace("uy", "x")), [], ["a.csv", "x"]),
    "state-is-control": (lambda w: _write(w, "a.csv", CSV),
                         ["--control-columns", "x,uy"], ["x", "state and control"]),
    "long-row": (lambda w: _write(w, "a.csv", CSV + "0.3,0.4,0.2,1,0,9\n"), [], ["a.csv", "row"]),
    "short-row": (lambda w: _write(w, "a.csv", CSV + "0.3,0.4\n"), [], ["a.csv", "row"]),
    "missing-column": (lambda w: _write(w, "a.csv", CSV.replace("uy", "uz")), [], ["uy"]),
    "empty-file": (lambda w: _write(w, "a.csv", ""), [], ["a.csv"]),
    "header-only": (lambda w: _write(w, "a.csv", CSV.splitlines()[0] + "\n"), [], ["a.csv"]),
    "text-cell": (lambda w: _write(w, "a.csv", CSV.replace("0.2,0.2", "abc,0.2", 1)), [],
                  ["a.csv", "abc"]),
    "nan-cell": (lambda w: _write(w, "a.csv", CSV.replace("0.2,0.2", "nan,0.2", 1)), [],
                 ["a.csv", "NaN"]),
    "inf-control": (lambda w: _write(w, "a.csv", CSV.replace(",1,0\n", ",inf,0\n", 1)), [],
                    ["a.csv", "NaN or Inf"]),
    "time-backwards": (lambda w: _write(w, "a.csv", CSV.replace("0.2,0.3", "0.05,0.3")), [],
                       ["a.csv", "t"]),
    "missing-file": (lambda w: str(w / "nope.csv"), [], ["nope.csv"]),
    "a-directory": (lambda w: str(w / "d.zarr"), [], ["d.zarr"]),
    "empty-state-list": (lambda w: _write(w, "a.csv", CSV), ["--state-columns", ","],
                         ["column list"]),
}

NPZ_CASES = {
    "npy-file": (lambda w: (np.save(w / "a.npy", GOOD_X), str(w / "a.npy"))[1], [], ["a.npy"]),
    "object-array": (lambda w: _npz(w, x=np.array([None] * 6, dtype=object), u=GOOD_U), [],
                     ["in.npz", "x"]),
    "pickle-file": (lambda w: _write(w, "in.npz", pickle.dumps({"x": 1})), [], ["in.npz"]),
    "complex": (lambda w: _npz(w, x=GOOD_X + 1j, u=GOOD_U, dt=0.1), [], ["in.npz", "complex"]),
    "no-x": (lambda w: _npz(w, u=GOOD_U, dt=0.1), [], ["in.npz", "x"]),
    "empty-npz": (lambda w: _npz(w), [], ["in.npz"]),
    "x-3d": (lambda w: _npz(w, x=np.zeros((6, 2, 1)), u=GOOD_U, dt=0.1), [], ["in.npz", "x"]),
    "u-rows": (lambda w: _npz(w, x=GOOD_X, u=np.ones((5, 2)), dt=0.1), [], ["in.npz", "u"]),
    "zero-rows": (lambda w: _npz(w, x=np.zeros((0, 2)), u=np.zeros((0, 2)), dt=0.1), [],
                  ["in.npz"]),
    "text-garbage": (lambda w: _write(w, "in.npz", "x,u\n1,2\n"), [], ["in.npz"]),
    "negative-dt": (lambda w: _npz(w, x=GOOD_X, u=GOOD_U, dt=-0.1), [], ["dt"]),
    "string-dt": (lambda w: _npz(w, x=GOOD_X, u=GOOD_U, dt="fast"), [], ["dt"]),
    "nan-x": (lambda w: _npz(w, x=GOOD_X * np.nan, u=GOOD_U, dt=0.1), [], ["NaN"]),
    "bool-x": (lambda w: _npz(w, x=GOOD_X > 0, u=GOOD_U, dt=0.1), [], ["in.npz", "x"]),
}


IMPORT_CASES = {f"csv-{k}": v for k, v in CSV_CASES.items()} | {
    f"npz-{k}": v for k, v in NPZ_CASES.items()}


@pytest.mark.parametrize("overwrite", [False, True], ids=["new", "overwrite"])
@pytest.mark.parametrize("case", sorted(IMPORT_CASES))
def test_hostile_import(capsys, w, case, overwrite):
    """A bad log refused; with --overwrite the old dataset d.zarr stays byte-identical."""
    setup, extra, fragments = IMPORT_CASES[case]
    src = setup(w)
    out = w / "d.zarr" if overwrite else w / "new.zarr"
    if case.startswith("csv-"):
        source = ["--from-csv", src, *IMPORT]
    else:  # a dt in the file is read only without --dt
        source = ["--from-npz", src] + ([] if case.endswith("-dt") else ["--dt", "0.1"])
    argv = ["collect", str(out), *source, *extra, "--quiet"]
    assert_refused(capsys, w, argv + (["--overwrite"] if overwrite else []), *fragments)


MUJOCO_CASES = {
    "seed-negative": (["--seed", "-1"], ["seed"]),
    "episodes-zero": (["--episodes", "0"], ["episodes"]),
    "steps-negative": (["--steps", "-1"], ["steps"]),
    "control-dt-zero": (["--control-dt", "0"], ["control_dt"]),
    "control-dt-off-grid": (["--control-dt", "0.0123"], ["0.0123"]),
    "batch-zero": (["--batch", "0"], ["batch"]),
    "threads-zero": (["--threads", "0"], ["threads"]),
    "box-text": (["--box-lo=a,b"], ["--box-lo"]),
    "box-three": (["--box-lo=-1,-1,-1"], ["--box-lo"]),
    "box-inverted": (["--box-lo=1,1", "--box-hi=-1,-1"], ["lo"]),
    "robot-tank": (["--robot", "tank"], ["tank"]),
    "robot-missing-xml": (["--robot", "nope.xml"], ["nope.xml"]),
    "initial-bad": (["--initial", "gaussian:x"], ["gaussian:x"]),
    "initial-missing-problem": (["--initial", "problem:nope.toml"], ["nope.toml"]),
    "noise-text": (["--noise-x", "abc"], ["--noise-x"]),
    "ou-tau-negative": (["--excitation", "ou", "--ou-tau", "-1"], ["tau"]),
}


@pytest.mark.parametrize("overwrite", [False, True], ids=["new", "overwrite"])
@pytest.mark.parametrize("case", sorted(MUJOCO_CASES))
def test_hostile_collect_settings(capsys, w, case, overwrite):
    extra, fragments = MUJOCO_CASES[case]
    out = w / "d.zarr" if overwrite else w / "new.zarr"
    argv = ["collect", str(out), "--episodes", "2", "--steps", "3", "--quiet", *extra]
    assert_refused(capsys, w, argv + (["--overwrite"] if overwrite else []), *fragments)


def _foreign(w: Path) -> Path:
    (w / "mine").mkdir()
    (w / "mine" / "thesis.tex").write_text("keep me")
    return w / "mine"


OUT_CASES = {
    "existing-dataset": (lambda w: w / "d.zarr", [], ["d.zarr", "--overwrite"]),
    "foreign-folder": (_foreign, [], ["mine", "something else"]),
    "foreign-folder-overwrite": (_foreign, ["--overwrite"], ["mine", "not a dataset"]),
    "a-file": (lambda w: Path(_write(w, "f.zarr", "x")), ["--overwrite"], ["f.zarr"]),
    "under-a-file": (lambda w: Path(_write(w, "f", "x")) / "d.zarr", [], ["f"]),
}


@pytest.mark.parametrize("case", sorted(OUT_CASES))
def test_hostile_output(capsys, w, case):
    setup, extra, fragments = OUT_CASES[case]
    out = setup(w)
    argv = ["collect", str(out), "--episodes", "2", "--steps", "3", "--quiet", *extra]
    assert_refused(capsys, w, argv, *fragments)


def test_utf8_bom_is_stripped(capsys, tmp_path):
    src = _write(tmp_path, "excel.csv", "\ufeff" + CSV)
    assert main(["collect", str(tmp_path / "d.zarr"), "--from-csv", src, *IMPORT,
                 "--quiet"]) == 0
    assert TrajectoryDataset.open(tmp_path / "d.zarr").n_samples == 3


def test_dropped_episodes_are_reported(capsys, tmp_path):
    """Episodes starting outside the box are dropped: the summary warns with the remedy."""
    rc = main(["collect", str(tmp_path / "d.zarr"), "--episodes", "8", "--steps", "20",
               "--initial", "gaussian:0.995,0.995,0.002", "--threads", "1"])
    err = capsys.readouterr().err
    assert rc == 0
    assert "dropped" in err and "--initial" in err and "--box-lo" in err
