"""Hostile inputs to ``densnav evaluate``, ``demo`` and ``replay``: refused with one line naming
the culprit, exit 2, no traceback, every file as it was (checksums, nothing added), before
any rollout runs. The base folder (conftest ``w``) holds a finished run folder ``run/`` that no
failed ``--overwrite`` may touch."""

from __future__ import annotations

import errno
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from helpers import assert_refused

import densnav.evaluation
from densnav.cli import main
from densnav_data.artifact import read_artifact, write_artifact
from densnav_data.atomic import usual_mode


def _foreign(w: Path) -> Path:
    (w / "mine").mkdir()
    (w / "mine" / "metrics.json").write_text('{"accuracy": 0.93}\n')
    return w / "mine"


def _controller_header(w: Path, **changes) -> None:
    art = read_artifact(w / "c.npz")
    header = {k: v for k, v in art.header.items() if k not in ("schema", "schema_version")}
    header.update(changes)
    write_artifact(w / "c.npz", art.kind, header, art.arrays)


def _controller_array(w: Path, name: str, value: np.ndarray) -> None:
    art = read_artifact(w / "c.npz")
    header = {k: v for k, v in art.header.items() if k not in ("schema", "schema_version")}
    write_artifact(w / "c.npz", art.kind, header, {**art.arrays, name: value})


#: id -> (setup(w) or None, options replacing / adding to the defaults, fragments)
EVALUATE = {
    "rollouts-zero": (None, ["--rollouts", "0"], ["rollouts", "2"]),
    "rollouts-one": (None, ["--rollouts", "1"], ["rollouts"]),
    "rollouts-huge": (None, ["--rollouts", "20000000"], ["rollouts", "100,000"]),
    "rollouts-memory": (None, ["--rollouts", "90000", "--horizon", "5000"],
                        ["needs about", "GiB", "limit"]),
    "seed-negative": (None, ["--seed", "-1"], ["seed"]),
    "reference-negative": (None, ["--reference-rollouts", "-3"], ["--reference-rollouts"]),
    "transcribed-negative": (None, ["--reference-transcribed", "-1"], ["--reference-transcribed"]),
    "horizon-zero": (None, ["--horizon", "0"], ["horizon"]),
    "horizon-nan": (None, ["--horizon", "nan"], ["horizon"]),
    "control-dt-negative": (None, ["--control-dt", "-1"], ["control_dt"]),
    "substeps-zero": (None, ["--substeps", "0"], ["substeps"]),
    "radius-negative": (None, ["--radius", "-1"], ["--radius"]),
    "out-run-folder": (None, ["--out", "run"], ["run", "--overwrite"]),
    "out-foreign-metrics": (_foreign, ["--out", "mine"], ["mine", "something else"]),
    "out-foreign-overwrite": (_foreign, ["--out", "mine", "--overwrite"], ["mine", "not a run"]),
    "out-a-file": (lambda w: (w / "f").write_text("x"), ["--out", "f", "--overwrite"], ["f"]),
    "out-under-a-file": (lambda w: (w / "f").write_text("x"), ["--out", "f/run"], ["f"]),
    "controller-missing": (None, ["--controller", "nope.npz"], ["nope.npz"]),
    "controller-is-model": (None, ["--controller", "m.npz"], ["m.npz", "not a policy"]),
    "controller-is-text": (lambda w: (w / "t.npz").write_text("hello"), ["--controller", "t.npz"],
                           ["t.npz"]),
    "controller-truncated": (lambda w: (w / "t.npz").write_bytes((w / "c.npz").read_bytes()[:300]),
                             ["--controller", "t.npz"], ["t.npz"]),
    "controller-header-list": (lambda w: _controller_header(w, grid=[1, 2]), [], ["c.npz"]),
    "controller-header-text": (lambda w: _controller_header(w, grid="fine"), [], ["c.npz"]),
    "controller-no-grid": (lambda w: _controller_header(w, grid=None), [], ["c.npz"]),
    "controller-problem-text": (lambda w: _controller_header(w, problem="p"), [], ["c.npz"]),
    "controller-other-problem": (
        lambda w: (w / "p.toml").write_text((w / "p.toml").read_text().replace(
            "center = [0.5, -0.5]", "center = [0.2, -0.5]")), [], ["another problem"]),
    "baseline-bogus": (None, ["--controller", "baseline:teleport"], ["teleport"]),
    "robot-tank": (None, ["--robot", "tank"], ["tank"]),
    "robot-force": (None, ["--robot", "force"], ["dimension"]),
    "robot-missing-xml": (None, ["--robot", "r.xml"], ["r.xml"]),
    "problem-missing": (None, ["--problem", "nope.toml"], ["nope.toml"]),
    "problem-binary": (lambda w: (w / "b.toml").write_bytes(b"\x00\x01"), ["--problem", "b.toml"],
                       ["b.toml"]),
}

_FILES = ("--controller", "--out", "--problem")


@pytest.mark.parametrize("case", sorted(EVALUATE))
def test_hostile_evaluate(capsys, w, case):
    setup, extra, fragments = EVALUATE[case]
    if setup:
        setup(w)
    opts = {"--problem": "p.toml", "--controller": "c.npz", "--out": "new",
            "--reference-rollouts": "0"}
    flags = []
    k = 0
    while k < len(extra):
        if extra[k].startswith("--") and k + 1 < len(extra) and not extra[k + 1].startswith("--"):
            opts[extra[k]] = extra[k + 1]
            k += 2
        else:
            flags.append(extra[k])
            k += 1
    argv = ["evaluate", "--quiet", *flags]
    for key, value in opts.items():
        keep = value.startswith("baseline:") or key not in _FILES
        argv += [key, value if keep else str(w / value)]
    assert_refused(capsys, w, argv, *fragments)


def test_controller_learned_on_another_robot_is_refused(capsys, w):
    """A model fitted on the force robot's data: evaluate refuses the problem's velocity robot
    (the operator model records the robot's model hash) instead of running it silently."""
    art = read_artifact(w / "m.npz")
    header = {k: v for k, v in art.header.items() if k not in ("schema", "schema_version")}
    header["data"] = dict(header["data"], robot="force", model_hash="0123456789abcdef")
    write_artifact(w / "m.npz", art.kind, header, art.arrays)
    assert main(["synthesize", "--problem", str(w / "p.toml"), "--model", str(w / "m.npz"),
                 "--cells", "8", "--out", str(w / "learned.npz")]) == 0
    assert_refused(capsys, w, ["evaluate", "--problem", str(w / "p.toml"), "--controller",
                               str(w / "learned.npz"), "--out", str(w / "new"), "--quiet"],
                   "learned on robot 'force'", "--robot")


def test_no_recording_overwrite_leaves_no_stale_recording(capsys, w):
    """--overwrite replaces the whole run folder: no recording.rrd of the old run stays."""
    assert (w / "run" / "recording.rrd").is_file()
    assert main(["evaluate", "--problem", str(w / "p.toml"), "--controller",
                 "baseline:proportional", "--out", str(w / "run"), "--overwrite",
                 "--no-recording", "--no-figure", "--reference-rollouts", "0", "--quiet"]) == 0
    assert sorted(p.name for p in (w / "run").iterdir()) == ["metrics.json"]
    assert sorted(p.name for p in w.iterdir() if p.name.startswith(".")) == []


DEMO = {
    "rollouts-zero": (None, ["--rollouts", "0"], ["rollouts"]),
    "problem-missing": (None, ["--problem", "nope.toml"], ["nope.toml"]),
    "dataset-missing": (None, ["--dataset", "nope.zarr"], ["nope.zarr"]),
    "dataset-deleted-chunk": (lambda w: (w / "d.zarr/data/x/c/0/0").unlink(),
                              ["--dataset", "d.zarr"], ["data/x", "missing"]),
    "out-foreign": (_foreign, ["--out", "mine"], ["mine"]),
    "out-run-folder": (None, ["--out", "run"], ["run", "--overwrite"]),
    "seed-negative": (None, ["--seed", "-1"], ["seed"]),
}


@pytest.mark.parametrize("case", sorted(DEMO))
def test_hostile_demo(capsys, w, case):
    """An early failure of the demo leaves no run folder behind (complete or absent)."""
    setup, extra, fragments = DEMO[case]
    if setup:
        setup(w)
    opts = {"--out": "new", "--problem": "p.toml"}
    for k in range(0, len(extra), 2):
        opts[extra[k]] = extra[k + 1]
    argv = ["demo", "--quiet"]
    for key, value in opts.items():
        path_like = key in ("--out", "--problem", "--dataset")
        argv += [key, str(w / value) if path_like else value]
    assert_refused(capsys, w, argv, *fragments)


@pytest.mark.parametrize("port", ["0", "-5", "70000"])
def test_hostile_replay_port(capsys, w, port):
    assert_refused(capsys, w, ["replay", str(w / "run"), "--web", "--port", port], "--port")


def test_metrics_json_is_a_run_folder_marker(w):
    """What --overwrite accepts as a run folder: a metrics.json of densnav's schema."""
    doc = json.loads((w / "run" / "metrics.json").read_text())
    assert doc["schema"] == "densnav.metrics"
    shutil.rmtree(w / "run")


def test_outputs_get_the_usual_permissions(w):
    """Artifacts and run folders are not left 0600 / 0700 by their temporary names."""
    assert (w / "c.npz").stat().st_mode & 0o777 == usual_mode()
    assert (w / "m.npz").stat().st_mode & 0o777 == usual_mode()
    assert (w / "run").stat().st_mode & 0o777 == usual_mode(directory=True)
    assert (w / "d.zarr").stat().st_mode & 0o777 == usual_mode(directory=True)


def _os_error(errno_code: int):
    def fail(*args, **kwargs):
        raise OSError(errno_code, os.strerror(errno_code), "disk-or-permission")
    return fail


@pytest.mark.parametrize("where,code", [
    ("write_metrics", errno.ENOSPC), ("write_recording", errno.EACCES),
    ("closed_loop_figure", errno.EROFS)], ids=["disk-full", "permission", "read-only"])
def test_os_error_while_saving_is_one_line(capsys, w, monkeypatch, where, code):
    """An OS error in the save phase (tests run as root, so it is injected): one line naming
    the file and the reason, exit 2, and the old run folder intact."""
    monkeypatch.setattr(densnav.evaluation, where, _os_error(code))
    assert_refused(capsys, w, ["evaluate", "--problem", str(w / "p.toml"), "--controller",
                               str(w / "c.npz"), "--out", str(w / "run"), "--overwrite",
                               "--reference-rollouts", "0", "--quiet"],
                   "disk-or-permission", os.strerror(code))


def _bench_output(w: Path) -> Path:
    (w / "bench").mkdir()
    (w / "bench" / "results.json").write_text('{"schema": "densnav.benchmark_suite"}\n')
    (w / "bench" / "table.txt").write_text("old table\n")
    return w / "bench"


@pytest.mark.parametrize("extra,fragments", [
    ([], ["bench", "--overwrite"]),
    (["--overwrite", "--problems", "nowhere"], ["nowhere"]),
    (["--overwrite", "--rollouts", "1"], ["--rollouts"]),
], ids=["exists", "overwrite-bad-problem", "overwrite-bad-rollouts"])
def test_hostile_bench_output(capsys, w, extra, fragments):
    """An earlier suite output is refused, and survives a failed --overwrite run whole."""
    out = _bench_output(w)
    assert_refused(capsys, w, ["bench", "--out", str(out), "--quiet", *extra], *fragments)
