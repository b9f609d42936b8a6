"""``densnav replay``: --print summary, viewer command lines (never launched), bad run folders."""

from __future__ import annotations

import shutil

import pytest

from densnav.cli import main
from densnav.evaluation import evaluate
from densnav.paths import default_problem_path
from densnav.replay import find_recording, summarize, viewer_command
from densnav_data.errors import DensnavError
from synthesis.problem import NavigationProblem


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    problem = NavigationProblem.from_toml(default_problem_path())
    res = evaluate(problem, lambda X, t: -X, n_rollouts=6, horizon=2.0, control_dt=0.1,
                   progress=False, reference_rollouts=0)
    out = tmp_path_factory.mktemp("replay")
    res.save(out, figure=False)
    return out


def test_print_summarises_without_viewer(run_dir, capsys):
    assert main(["replay", str(run_dir), "--print"]) == 0
    out = capsys.readouterr().out
    assert "/domain/rollouts/robots" in out and "/metrics/final/objective_mc" in out
    assert "blueprint" in out and "objective_mc" in out  # metrics table appended


def test_viewer_commands_native_and_web(run_dir, capsys):
    assert main(["replay", str(run_dir), "--dry-run"]) == 0
    native = capsys.readouterr().out.strip().splitlines()[-1]
    assert native.split()[0].endswith("rerun") and native.endswith("recording.rrd")
    assert main(["replay", str(run_dir), "--web", "--port", "9123", "--dry-run"]) == 0
    web = capsys.readouterr().out
    assert "--serve-web" in web and "127.0.0.1" in web and "9123" in web
    cmd = viewer_command(run_dir / "recording.rrd", web=True)
    assert cmd[cmd.index("--bind") + 1] == "127.0.0.1"


def test_earlier_recording_replays_alone(run_dir, tmp_path):
    # a recording copied out of its run folder (no metrics.json) still replays
    old = tmp_path / "earlier"
    old.mkdir()
    shutil.copyfile(run_dir / "recording.rrd", old / "recording.rrd")
    assert find_recording(old) == old / "recording.rrd"
    assert "/domain/objective_density" in summarize(old / "recording.rrd")


def test_run_folder_without_recording(tmp_path, capsys):
    assert main(["replay", str(tmp_path), "--print"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "has no recording.rrd" in err
    with pytest.raises(DensnavError, match="no such run folder"):
        find_recording(tmp_path / "nope")


def test_truncated_recording(run_dir, tmp_path, capsys):
    data = (run_dir / "recording.rrd").read_bytes()
    bad = tmp_path / "cut"
    bad.mkdir()
    (bad / "recording.rrd").write_bytes(data[: len(data) // 3])
    assert main(["replay", str(bad), "--dry-run"]) == 2
    err = capsys.readouterr().err
    assert "not a readable rerun recording" in err and "Traceback" not in err
