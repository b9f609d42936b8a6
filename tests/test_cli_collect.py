"""``densnav collect`` end to end: success paths and a one-line error for every bad input."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from helpers import signal_when

from densnav.cli import main
from densnav_data.atomic import staging_dirs
from densnav_data.dataset import TrajectoryDataset

REPO = Path(__file__).resolve().parents[1]


def _run(capsys, *argv):
    rc = main(["collect", *map(str, argv)])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def _one_line_error(rc, err, *fragments):
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("densnav collect: error: ") and "Traceback" not in err
    for f in fragments:
        assert f in lines[0], (f, lines[0])


def test_help_documents_both_paths(capsys):
    with pytest.raises(SystemExit) as info:
        main(["collect", "--help"])
    assert info.value.code == 0
    out = capsys.readouterr().out
    for flag in (
        "--robot",
        "--episodes",
        "--steps",
        "--control-dt",
        "--excitation",
        "--initial",
        "--seed",
        "--threads",
        "--batch",
        "--overwrite",
        "--quiet",
        "--from-csv",
        "--from-npz",
        "end_of_hold",
    ):
        assert flag in out


def test_collect_and_summary(capsys, tmp_path):
    out = tmp_path / "d.zarr"
    rc, stdout, _ = _run(
        capsys,
        out,
        "--robot",
        "force",
        "--episodes",
        4,
        "--steps",
        20,
        "--excitation",
        "ou",
        "--initial",
        "gaussian:0,0,0.3",
        "--threads",
        1,
    )
    assert rc == 0 and "episodes" in stdout and "samples/s" in stdout
    ds = TrajectoryDataset.open(out)
    assert ds.attrs["excitation"]["kind"] == "ou" and ds.attrs["initial"]["kind"] == "gaussian"
    assert ds.n_state == 4
    rc, stdout, stderr = _run(capsys, out, "--episodes", 2, "--steps", 5, "--overwrite", "--quiet")
    assert rc == 0 and stdout == "" and stderr == ""
    assert TrajectoryDataset.open(out).robot_name == "velocity"


def test_existing_output_refused(capsys, tmp_path):
    out = tmp_path / "d.zarr"
    assert _run(capsys, out, "--episodes", 2, "--steps", 5, "--quiet")[0] == 0
    before = TrajectoryDataset.open(out).x.copy()
    rc, _, err = _run(capsys, out, "--episodes", 3, "--steps", 5, "--quiet", "--seed", 9)
    _one_line_error(rc, err, str(out), "already holds a dataset", "--overwrite")
    np.testing.assert_array_equal(TrajectoryDataset.open(out).x, before)  # nothing lost


def test_user_mjcf_without_two_slide_joints(capsys, tmp_path):
    xml = (REPO / "sim" / "models" / "velocity_robot.xml").read_text()
    bad = tmp_path / "hinge.xml"
    bad.write_text(xml.replace('name="y" type="slide"', 'name="y" type="hinge"'))
    rc, _, err = _run(capsys, tmp_path / "d.zarr", "--robot", bad)
    _one_line_error(rc, err, str(bad), "two slide joints", "1 hinge")
    assert not (tmp_path / "d.zarr").exists()


@pytest.mark.parametrize(
    ("args", "fragments"),
    [
        (["--episodes", "0"], ["episodes must be an integer >= 1, got 0"]),
        (["--steps", "-3"], ["steps must be an integer >= 1, got -3"]),
        (["--control-dt", "0"], ["control_dt must be a finite number > 0, got 0.0"]),
        (["--control-dt", "0.0123"], ["must be a positive multiple of the physics timestep"]),
        (["--threads", "0"], ["threads must be an integer >= 1"]),
        (["--seed", "-1"], ["seed must be a non-negative integer"]),
        (["--initial", "banana"], ["--initial 'banana'"]),
        (["--box-lo=-1,-1,-1"], ["--box-lo/--box-hi need 2 values"]),
        (["--robot", "nonexistent.xml"], ["'nonexistent.xml' is neither a built-in robot"]),
    ],
)
def test_bad_collect_options(capsys, tmp_path, args, fragments):
    rc, _, err = _run(capsys, tmp_path / "d.zarr", "--quiet", *args)
    _one_line_error(rc, err, *fragments)


def _csv(path, body):
    path.write_text("ep,t,x,y,ux,uy\n" + body)
    return path


GOOD = "0,0.0,0.1,0.2,1,0\n0,0.1,0.2,0.2,1,0\n1,0.0,0.5,0.5,0,1\n1,0.1,0.5,0.6,0,1\n"
IMPORT = ["--state-columns", "x,y", "--control-columns", "ux,uy", "--episode-column", "ep"]


def test_import_csv(capsys, tmp_path):
    src = _csv(tmp_path / "log.csv", GOOD)
    rc, out, _ = _run(capsys, tmp_path / "d.zarr", "--from-csv", src, *IMPORT, "--time-column", "t")
    assert rc == 0 and "2 episodes, 4 samples" in out
    ds = TrajectoryDataset.open(tmp_path / "d.zarr")
    assert ds.dt == pytest.approx(0.1) and ds.sampling == "start_of_hold"


@pytest.mark.parametrize(
    ("body", "extra", "fragments"),
    [
        (GOOD, ["--time-column", "time"], ["missing column 'time'"]),
        (
            GOOD.replace("0.6,0,1", "0.6,?,1"),
            ["--time-column", "t"],
            ["line 5, column 'ux': '?' is not a number"],
        ),
        (GOOD, ["--dt", "0"], ["dt must be a finite number > 0"]),
        (GOOD, ["--dt", "-0.5"], ["dt must be a finite number > 0"]),
        (
            GOOD.replace("0.1,0.2,0.2", "0.1,inf,0.2"),
            ["--dt", "0.1"],
            ["x holds NaN or Inf (line 3)"],
        ),
    ],
)
def test_bad_csv_import(capsys, tmp_path, body, extra, fragments):
    src = _csv(tmp_path / "log.csv", body)
    rc, _, err = _run(capsys, tmp_path / "d.zarr", "--from-csv", src, *IMPORT, *extra)
    _one_line_error(rc, err, str(src), *fragments)
    assert not (tmp_path / "d.zarr").exists()


def test_import_npz(capsys, tmp_path):
    np.savez(tmp_path / "a.npz", x=np.zeros((6, 2)), u=np.ones((6, 2)), dt=0.2)
    rc, out, _ = _run(capsys, tmp_path / "d.zarr", "--from-npz", tmp_path / "a.npz")
    assert rc == 0 and "1 episodes, 6 samples, dt = 0.2 s" in out


@pytest.mark.slow
def test_cli_ctrl_c_exit_status(tmp_path):
    """Ctrl-C through the console entry point: exit 130, valid interrupted dataset."""
    out = tmp_path / "d.zarr"
    env = os.environ | {"PYTHONPATH": str(REPO)}
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "densnav.cli",
            "collect",
            str(out),
            "--episodes",
            "100000",
            "--steps",
            "50",
            "--batch",
            "16",
            "--threads",
            "1",
            "--quiet",
        ],
        env=env,
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    err = signal_when(proc, lambda: any((d / "meta" / "episode_ends" / "zarr.json").exists()
                                        for d in staging_dirs(out)), signal.SIGINT, pause=0.5)
    assert proc.returncode == 130
    assert "valid dataset" in err.decode() and "Traceback" not in err.decode()
    ds = TrajectoryDataset.open(out)
    assert ds.status == "interrupted" and ds.attrs["episodes_attempted"] % 16 == 0


def test_user_mjcf_state_kind(capsys, tmp_path):
    src = tmp_path / "mine.xml"
    src.write_text((REPO / "sim" / "models" / "force_robot.xml").read_text())
    out = tmp_path / "d.zarr"
    rc, _, _ = _run(
        capsys,
        out,
        "--robot",
        src,
        "--state-kind",
        "position",
        "--episodes",
        2,
        "--steps",
        5,
        "--quiet",
    )
    assert rc == 0
    ds = TrajectoryDataset.open(out)
    assert ds.n_state == 2 and ds.attrs["robot"]["source"] == str(src)
    assert ds.attrs["xdot_source"] == "qvel"
