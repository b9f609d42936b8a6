"""Replay a run's rerun recording: the native viewer, the web viewer on localhost, or a summary.

The viewer is the ``rerun`` binary that rerun-sdk installs (next to the Python interpreter, else
on ``PATH``). Nothing here connects anywhere unless a viewer is explicitly launched; ``--print``
reads the file with rerun's chunk reader only.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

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


def viewer_command(path: str | Path, *, web: bool = False, port: int = 9090,
                   bind: str = "127.0.0.1") -> list[str]:
    """The command line that opens ``path`` in the native viewer, or serves the web viewer.

    The web viewer is served on ``bind:port`` (localhost by default) with ``--serve-web``; open
    ``http://127.0.0.1:PORT`` in a browser.
    """
    cmd = [rerun_binary()]
    if web:
        cmd += ["--serve-web", "--bind", bind, "--web-viewer-port", str(int(port))]
    cmd.append(str(path))
    return cmd


def summarize(run: str | Path) -> str:
    """What the recording of ``run`` holds (entities, timelines, properties) and its metrics."""
    path = find_recording(run)
    text = read_recording(path).summary()
    metrics_file = path.parent / "metrics.json"
    if metrics_file.is_file():
        text += "\n\nmetrics.json:\n" + format_metrics_table(read_metrics(metrics_file))
    return text


def launch(cmd: list[str]) -> int:
    """Run the viewer command in the foreground; its exit status."""
    try:
        return subprocess.call(cmd)
    except OSError as exc:
        raise DensnavError(f"cannot start the rerun viewer {cmd[0]!r}: {exc}") from exc
