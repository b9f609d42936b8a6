"""``densnav replay``: --print summary, viewer command lines (never launched), bad run folders."""

from __future__ import annotations

import shutil
import socket
from urllib.parse import parse_qs, unquote, urlparse

import pytest

from densnav.cli import main
from densnav.evaluation import evaluate
from densnav.paths import default_problem_path
from densnav.replay import (
    display_problem,
    find_recording,
    launch,
    plan_viewer,
    port_is_free,
    summarize,
    viewer_command,
    web_viewer_url,
)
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


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_viewer_commands_native_and_web(run_dir, capsys):
    assert main(["replay", str(run_dir), "--dry-run"]) == 0
    native = capsys.readouterr().out.strip().splitlines()[-1].split()
    assert native[0].endswith("rerun") and native[-1].endswith("recording.rrd")
    assert native[native.index("--bind") + 1] == "127.0.0.1"  # not every interface
    port = _free_port()
    assert main(["replay", str(run_dir), "--web", "--port", str(port), "--dry-run"]) == 0
    web = capsys.readouterr().out
    assert "--serve-web" in web and "127.0.0.1" in web and str(port) in web
    cmd = viewer_command(run_dir / "recording.rrd", web=True)
    assert cmd[cmd.index("--bind") + 1] == "127.0.0.1"


def test_web_address_opens_the_recording_not_the_welcome_page(run_dir, capsys):
    port = _free_port()
    assert main(["replay", str(run_dir), "--web", "--port", str(port), "--dry-run"]) == 0
    out = capsys.readouterr().out.splitlines()
    url = next(line.split()[1] for line in out if line.startswith("open "))
    cmd = out[-1].split()
    data_port = cmd[cmd.index("--port") + 1]
    parsed = urlparse(url)
    assert (parsed.hostname, parsed.port) == ("127.0.0.1", port)
    source = parse_qs(parsed.query)["url"][0]
    assert source == f"rerun+http://127.0.0.1:{data_port}/proxy"
    assert unquote(web_viewer_url(1, 2, when="sim_time@3s")).endswith("/proxy#when=sim_time@3s")


def test_second_replay_gets_free_ports_and_a_taken_port_is_a_clear_error(run_dir, capsys):
    with socket.socket() as web, socket.socket() as data:  # a first replay holding its ports
        web.bind(("127.0.0.1", 0))
        web.listen()
        taken = web.getsockname()[1]
        data.bind(("127.0.0.1", 0))
        data.listen()
        plan = plan_viewer(run_dir / "recording.rrd", web=True)
        assert plan.web_port != taken and port_is_free(plan.web_port)
        assert port_is_free(plan.data_port) and plan.data_port != plan.web_port
        assert main(["replay", str(run_dir), "--web", "--port", str(taken), "--dry-run"]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and f"port {taken}" in err and "in use" in err


@pytest.mark.parametrize("port", ["0", "65536", "-1", "http", "9e3"])
def test_port_is_checked(run_dir, port, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["replay", str(run_dir), "--web", "--port", port, "--dry-run"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "is not a TCP port (1..65535)" in err and "Traceback" not in err


def test_port_without_web_is_refused(run_dir, capsys):
    assert main(["replay", str(run_dir), "--port", "9000", "--dry-run"]) == 2
    assert "use it with --web" in capsys.readouterr().err


def test_headless_native_viewer_points_to_web_and_print(run_dir, capsys, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr("sys.platform", "linux")
    assert display_problem() is not None
    assert main(["replay", str(run_dir)]) == 2  # refused before any window is attempted
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--web" in err and "--print" in err
    monkeypatch.setenv("DISPLAY", ":0")
    assert display_problem() is None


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


def test_failing_native_viewer_is_one_line_with_the_alternatives(monkeypatch):
    monkeypatch.setattr("densnav.replay.subprocess.call", lambda cmd: 1)
    with pytest.raises(DensnavError, match=r"native rerun viewer failed.*--web.*--print"):
        launch(["rerun", "x.rrd"])
    assert launch(["rerun", "--serve-web", "x.rrd"], web=True) == 1  # rerun's own log says why
