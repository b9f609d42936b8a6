"""Replay a run's rerun recording: the native viewer, the web viewer on localhost, or a summary.

The viewer is the ``rerun`` binary that rerun-sdk installs (next to the Python interpreter, else
on ``PATH``). Nothing here connects anywhere unless a viewer is explicitly launched; ``--print``
reads the file with rerun's chunk reader only.
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import quote

from densnav.metrics import format_metrics_table, read_metrics
from densnav.recording_reader import read_recording
from densnav_data.errors import DensnavError

RECORDING_NAME = "recording.rrd"


def find_recording(run: str | Path) -> Path:
    """The ``.rrd`` of a run folder (or the file itself), validated as a rerun recording.

    Raises
    ------
    DensnavError
        Missing folder, folder without a recording, or a file rerun cannot read (truncated,
        not an RRD, no recording store).
    """
    import rerun.chunk as rc

    run = Path(run)
    if run.is_dir():
        path = run / RECORDING_NAME
        if not path.is_file():
            raise DensnavError(
                f"{run}: run folder has no {RECORDING_NAME} (run `densnav evaluate --out {run}` "
                "or `densnav demo` first)"
            )
    elif run.is_file():
        path = run
    else:
        raise DensnavError(f"{run}: no such run folder or recording")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            recs = rc.RrdReader(path).recordings()
    except (RuntimeError, ValueError, OSError) as exc:
        msg = " ".join(str(exc).split())
        raise DensnavError(f"{path}: not a readable rerun recording ({msg})") from exc
    if not recs:
        raise DensnavError(f"{path}: rerun file holds no recording")
    return path


def rerun_binary() -> str:
    """Path of the ``rerun`` viewer binary installed by rerun-sdk."""
    here = Path(sys.executable).parent / "rerun"
    if here.is_file() and os.access(here, os.X_OK):
        return str(here)
    found = shutil.which("rerun")
    if found:
        return found
    raise DensnavError("the rerun viewer binary was not found (install rerun-sdk: pip install "
                       "'rerun-sdk>=0.41,<0.42')")


LOOPBACK = "127.0.0.1"
#: the web viewer's HTTP port asked for first (another one is picked when it is taken)
DEFAULT_WEB_PORT = 9090
#: the gRPC data port rerun uses by default (a free one is picked when it is taken)
DEFAULT_DATA_PORT = 9876


def port_is_free(port: int, host: str = LOOPBACK) -> bool:
    """Whether a TCP server could listen on ``host:port`` now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind((host, int(port)))
        except OSError:
            return False
    return True


def free_port(preferred: int | None = None, host: str = LOOPBACK,
              avoid: tuple[int, ...] = ()) -> int:
    """``preferred`` when it is free (and not in ``avoid``), else a port the OS hands out."""
    if preferred is not None and preferred not in avoid and port_is_free(preferred, host):
        return int(preferred)
    for _ in range(20):
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.bind((host, 0))
            port = int(s.getsockname()[1])
        if port not in avoid:
            return port
    raise DensnavError(f"no free TCP port on {host}")


@dataclass(frozen=True)
class ViewerPlan:
    """How a recording is shown: the command line and, for the web viewer, its ports and URL."""

    command: list[str]
    web: bool
    web_port: int | None = None
    data_port: int | None = None

    @property
    def url(self) -> str | None:
        """The address that opens the recording (not rerun's welcome page), web viewer only."""
        if not self.web:
            return None
        return web_viewer_url(self.web_port, self.data_port)


def web_viewer_url(web_port: int, data_port: int, when: str | None = None) -> str:
    """``http://127.0.0.1:WEB/?url=rerun+http://127.0.0.1:DATA/proxy`` (percent-encoded), the
    address that opens the served recording; ``when`` (e.g. ``"sim_time@12s"``) opens it at
    that time."""
    source = f"rerun+http://{LOOPBACK}:{int(data_port)}/proxy"
    if when:
        source += f"#when={when}"
    return f"http://{LOOPBACK}:{int(web_port)}/?url={quote(source, safe='')}"


def plan_viewer(path: str | Path, *, web: bool = False, port: int | None = None) -> ViewerPlan:
    """The viewer for ``path``, on loopback ports that are free now.

    The native viewer's own server and the web viewer's HTTP and gRPC servers all listen on
    127.0.0.1 only. ``port`` is the web viewer's HTTP port: a port given explicitly must be
    free (a clear error otherwise); without it 9090 is used, or a free port when 9090 is taken
    (a second replay). The gRPC data port is 9876 or, when taken, a free one.

    Raises
    ------
    DensnavError
        ``port`` given and already in use.
    """
    exe = rerun_binary()
    if web:
        if port is not None and not port_is_free(port):
            raise DensnavError(f"port {port} on {LOOPBACK} is already in use (another replay "
                               "--web?); pass another --port or leave it out to pick a free one")
        web_port = int(port) if port is not None else free_port(DEFAULT_WEB_PORT)
        data_port = free_port(DEFAULT_DATA_PORT, avoid=(web_port,))
        cmd = [exe, "--serve-web", "--bind", LOOPBACK, "--web-viewer-port", str(web_port),
               "--port", str(data_port), str(path)]
        return ViewerPlan(cmd, True, web_port, data_port)
    data_port = free_port(DEFAULT_DATA_PORT)
    cmd = [exe, "--bind", LOOPBACK, "--port", str(data_port), str(path)]
    return ViewerPlan(cmd, False, None, data_port)


def viewer_command(path: str | Path, *, web: bool = False, port: int | None = None) -> list[str]:
    """The command line that opens ``path`` in the native viewer, or serves the web viewer
    (:func:`plan_viewer`)."""
    return plan_viewer(path, web=web, port=port).command


def display_problem() -> str | None:
    """Why the native viewer cannot open a window here (no display on Linux), or None."""
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY")
                                                 or os.environ.get("WAYLAND_DISPLAY")):
        return "no display to open the native viewer on (DISPLAY and WAYLAND_DISPLAY are unset)"
    return None


def summarize(run: str | Path) -> str:
    """What the recording of ``run`` holds (entities, timelines, properties) and its metrics."""
    path = find_recording(run)
    text = read_recording(path).summary()
    metrics_file = path.parent / "metrics.json"
    if metrics_file.is_file():
        text += "\n\nmetrics.json:\n" + format_metrics_table(read_metrics(metrics_file))
    return text


def launch(cmd: list[str], *, web: bool = False) -> int:
    """Run the viewer command in the foreground; its exit status.

    A native viewer that fails at once (no window system, no GPU) gets a one-line error that
    points to ``--web`` and ``--print``; rerun's own log is above it.

    Raises
    ------
    DensnavError
        The binary cannot be started, or the native viewer failed.
    """
    try:
        code = subprocess.call(cmd)
    except OSError as exc:
        raise DensnavError(f"cannot start the rerun viewer {cmd[0]!r}: {exc}") from exc
    if code not in (0, 130, -2) and not web:
        raise DensnavError(f"the native rerun viewer failed (exit status {code}; its log is "
                           "above); use --web to view the recording in a browser, or --print "
                           "for a text summary")
    return code
