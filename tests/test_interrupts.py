"""Ctrl-C at several moments of every writing command leaves the old state or the new one.

A real SIGINT is sent to the test process itself at a chosen moment (just before a chosen
function runs: the rollouts, each file of the run folder, the rename that publishes it, the
write of an artifact, an episode of an import); Python turns it into KeyboardInterrupt there,
the command exits 130, and the destination holds exactly what it held before (checksums) with
no staging folder or temporary file left beside it. A collection's first Ctrl-C is its
documented "stop after this batch": it publishes a valid dataset of the finished episodes
(the new state). The subprocess test at the end interrupts ``densnav evaluate`` from outside.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from helpers import checksums, signal_when

import densnav.evaluation
import densnav.pipeline
import densnav_data.artifact
import densnav_data.atomic
import densnav_data.dataset_writer
from densnav.cli import main
from densnav_data.dataset import TrajectoryDataset

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def python_sigint_handler():
    """Python's own SIGINT handler for each test (an earlier test's library may have left
    another disposition, e.g. SIG_IGN, which a subprocess would also inherit)."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)


def _sigint_before(monkeypatch, module, name: str) -> None:
    """Replace ``module.name`` by a function that, on its first call, sends SIGINT to this
    process, then calls the original (which the KeyboardInterrupt normally pre-empts)."""
    original = getattr(module, name)
    sent = []

    def interrupted(*args, **kwargs):
        if not sent:
            sent.append(True)
            os.kill(os.getpid(), signal.SIGINT)
        return original(*args, **kwargs)

    monkeypatch.setattr(module, name, interrupted)


def _assert_interrupted(capsys, w: Path, argv: list[str]) -> None:
    before = checksums(w)
    capsys.readouterr()
    assert main(argv) == 130
    err = capsys.readouterr().err
    assert "interrupted" in err and "Traceback" not in err
    assert checksums(w) == before  # byte-identical, nothing added (no staging, no .tmp)


EVALUATE_MOMENTS = {
    "rollouts": (densnav.evaluation, "simulate_closed_loop"),
    "metrics": (densnav.evaluation, "write_metrics"),
    "recording": (densnav.evaluation, "write_recording"),
    "figure": (densnav.evaluation, "closed_loop_figure"),
    "publish": (densnav_data.atomic, "commit_dir"),
    "swap": (densnav_data.atomic.os, "rename"),
}


@pytest.mark.parametrize("moment", sorted(EVALUATE_MOMENTS))
def test_evaluate_overwrite_interrupted(capsys, w, monkeypatch, moment):
    """The old run folder survives a Ctrl-C at any moment of an --overwrite evaluation."""
    _sigint_before(monkeypatch, *EVALUATE_MOMENTS[moment])
    _assert_interrupted(capsys, w, [
        "evaluate", "--problem", str(w / "p.toml"), "--controller", str(w / "c.npz"),
        "--out", str(w / "run"), "--overwrite", "--reference-rollouts", "0", "--quiet"])


DEMO_MOMENTS = {
    "fit": (densnav.pipeline, "GeneratorEDMD"),
    "synthesis": (densnav.pipeline, "synthesize"),
    "evaluation": (densnav.pipeline, "evaluate"),
    "pipeline-json": (densnav.pipeline, "provenance"),
}


@pytest.mark.parametrize("moment", sorted(DEMO_MOMENTS))
def test_demo_interrupted_leaves_no_run_folder(capsys, w, monkeypatch, moment):
    _sigint_before(monkeypatch, *DEMO_MOMENTS[moment])
    _assert_interrupted(capsys, w, [
        "demo", "--problem", str(w / "p.toml"), "--dataset", str(w / "d.zarr"),
        "--out", str(w / "new"), "--rollouts", "4", "--quiet"])


@pytest.mark.parametrize("moment", ["savez", "replace"])
def test_artifact_overwrite_interrupted(capsys, w, monkeypatch, moment):
    """fit --overwrite: the old model stays whole whether the write or the rename is hit."""
    module = densnav_data.artifact.np if moment == "savez" else densnav_data.artifact.os
    _sigint_before(monkeypatch, module, moment)
    _assert_interrupted(capsys, w, ["fit", str(w / "d.zarr"), "--dictionary", "legendre:2",
                                    "--out", str(w / "m.npz"), "--overwrite", "--quiet"])


@pytest.mark.parametrize("moment", ["append_episode", "close"])
def test_import_overwrite_interrupted(capsys, w, monkeypatch, moment):
    """collect --from-csv --overwrite: the old dataset stays until the new one is complete."""
    (w / "log.csv").write_text("x,y,ux,uy\n" + "".join(f"{k / 10},0,1,0\n" for k in range(9)))
    _sigint_before(monkeypatch, densnav_data.dataset_writer.DatasetWriter, moment)
    _assert_interrupted(capsys, w, [
        "collect", str(w / "d.zarr"), "--from-csv", str(w / "log.csv"), "--state-columns",
        "x,y", "--control-columns", "ux,uy", "--dt", "0.1", "--overwrite", "--quiet"])


def test_collect_overwrite_first_ctrl_c_publishes_the_finished_batches(capsys, w, monkeypatch):
    """A collection's first Ctrl-C stops after the batch: the new, valid, "interrupted"
    dataset replaces the old one as a whole."""
    _sigint_before(monkeypatch, densnav_data.dataset_writer.DatasetWriter, "append_episode")
    rc = main(["collect", str(w / "d.zarr"), "--overwrite", "--episodes", "40", "--batch", "8",
               "--steps", "5", "--threads", "1", "--quiet"])
    assert rc == 130
    ds = TrajectoryDataset.open(w / "d.zarr")
    assert ds.status == "interrupted" and ds.attrs["episodes_attempted"] == 8
    assert [p.name for p in w.iterdir() if p.name.startswith(".")] == []


@pytest.mark.slow
def test_evaluate_sigint_from_outside(w):
    """SIGINT from another process once the rollouts have started: exit 130, the old run
    folder intact, no staging folder left."""
    before = checksums(w / "run")
    proc = subprocess.Popen(
        [sys.executable, "-m", "densnav.cli", "evaluate", "--problem", str(w / "p.toml"),
         "--controller", str(w / "c.npz"), "--out", str(w / "run"), "--overwrite",
         "--rollouts", "2000", "--horizon", "200", "--reference-rollouts", "0", "--quiet"],
        env=os.environ | {"PYTHONPATH": str(REPO)}, stdout=subprocess.PIPE,
        stderr=subprocess.PIPE)
    err = signal_when(proc, lambda: any(p.name.startswith(".run.writing-") for p in w.iterdir()),
                      signal.SIGINT)
    assert proc.returncode == 130, err.decode()
    assert checksums(w / "run") == before
    assert [p.name for p in w.iterdir() if p.name.startswith(".")] == []


def test_sigint_while_the_staging_folder_is_made_leaves_nothing(w, monkeypatch):
    """A Ctrl-C that lands between creating the staging folder and knowing its name (the race
    of a SIGINT from outside under load) is held until the name is kept, then removes it."""
    real = densnav_data.atomic.tempfile.mkdtemp

    def mkdtemp_then_sigint(*args, **kwargs):
        path = real(*args, **kwargs)
        os.kill(os.getpid(), signal.SIGINT)  # delivered at the next bytecode
        return path

    monkeypatch.setattr(densnav_data.atomic.tempfile, "mkdtemp", mkdtemp_then_sigint)
    with pytest.raises(KeyboardInterrupt):
        with densnav_data.atomic.atomic_dir(w / "out", overwrite=False, is_ours=lambda p: True,
                                            what="run"):
            pytest.fail("the block must not start")
    assert [p.name for p in w.iterdir() if p.name.startswith(".")] == []
