"""Progress bars that show only on a terminal: the one tqdm constructor every command uses.

A bar redraws itself with carriage returns; written to a log file or a pipe it becomes one long
line. :func:`progress_bar` therefore disables the bar unless its stream (stderr by default) is
a terminal, on top of the caller's own switch (``--quiet``).
"""

from __future__ import annotations

import sys
from typing import IO, Any

from tqdm.auto import tqdm

__all__ = ["progress_bar", "shows_progress"]


def shows_progress(enabled: bool = True, stream: IO[str] | None = None) -> bool:
    """Whether a bar asked for (``enabled``) is drawn on ``stream`` (default ``sys.stderr``):
    only when that stream is a terminal."""
    if not enabled:
        return False
    stream = sys.stderr if stream is None else stream
    isatty = getattr(stream, "isatty", None)
    try:
        return bool(isatty()) if callable(isatty) else False
    except (ValueError, OSError):  # a closed or detached stream
        return False


def progress_bar(*, enabled: bool = True, file: IO[str] | None = None, **kwargs: Any) -> tqdm:
    """A ``tqdm`` bar on ``file`` (default ``sys.stderr``), disabled when ``enabled`` is false
    or ``file`` is not a terminal; the other keywords go to ``tqdm`` unchanged."""
    file = sys.stderr if file is None else file
    return tqdm(file=file, disable=not shows_progress(enabled, file), **kwargs)
