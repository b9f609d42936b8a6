"""Outputs that appear whole or not at all: a folder is built under a temporary name beside its
destination and renamed into place when it is complete.

Used by the dataset writer (zarr stores), ``densnav evaluate`` and ``densnav demo`` (run
folders). An existing destination is refused unless ``overwrite``, and even then only when it is
"ours" (a dataset, a run folder: the caller says how to tell) or an empty folder; the old
destination stays untouched until the new one is complete, so a failed or interrupted run
leaves it as it was (``docs/datasets.md``, "Crash safety"; ``docs/evaluation.md``).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import tempfile
import threading
from collections.abc import Callable, Iterator
from pathlib import Path

from densnav_data.errors import DensnavError

__all__ = ["atomic_dir", "check_output_file", "check_replaceable", "commit_dir", "discard_dir",
           "staging_dir", "staging_dirs", "usual_mode"]


def check_replaceable(path: str | os.PathLike, overwrite: bool,
                      is_ours: Callable[[Path], bool], what: str) -> Path:
    """Refuse ``path`` unless it is absent, an empty folder, or (with ``overwrite``) ``what``.

    Parameters
    ----------
    path
        The destination.
    overwrite
        Whether an existing ``what`` may be replaced.
    is_ours
        Whether an existing folder is a ``what`` (a dataset, a run folder).
    what
        Name of the kind of output, for the messages (``"a dataset"``, ``"a run folder"``).
    """
    p = Path(path)
    if not p.exists() and not p.is_symlink():
        return p
    if p.is_dir() and not p.is_symlink() and not any(p.iterdir()):
        return p
    ours = p.is_dir() and not p.is_symlink() and is_ours(p)
    if not overwrite:
        held = what if ours else "something else"
        raise DensnavError(f"{p}: already holds {held}; pass --overwrite to replace it")
    if not ours:
        raise DensnavError(f"{p}: exists and is not {what}; refusing to overwrite it")
    return p


def check_output_file(path: str | os.PathLike, overwrite: bool, option: str = "--out") -> Path:
    """Refuse a file destination that exists (unless ``overwrite``), is a folder, or lies under
    something that is not a folder; checked before any work is done."""
    p = Path(path)
    if p.is_dir():
        raise DensnavError(f"{option} {p}: is a folder, expected a file name")
    if p.exists() and not overwrite:
        raise DensnavError(f"{option} {p}: already exists; pass --overwrite to replace it")
    for parent in p.parents:
        if parent.exists():
            if not parent.is_dir():
                raise DensnavError(f"{option} {p}: {parent} is not a folder")
            if not os.access(parent, os.W_OK | os.X_OK):
                raise DensnavError(f"{option} {p}: folder {parent} is not writable")
            break
    return p


def staging_dir(final: str | os.PathLike, tag: str = "writing") -> Path:
    """A new empty folder ``.NAME.TAG-XXXXXXXX`` beside ``final`` (its parent is created).

    Creating it first also proves early that the destination's folder is writable.
    """
    final = Path(final)
    try:
        final.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.{tag}-", dir=final.parent))
        os.chmod(tmp, usual_mode(directory=True))
        return tmp
    except OSError as exc:
        raise DensnavError(f"{final}: cannot write here ({exc.strerror or exc})") from exc


def usual_mode(directory: bool = False) -> int:
    """The permissions a plain ``open``/``mkdir`` would give under the process's umask
    (temporary files and folders are created 0600/0700; outputs should not be)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return (0o777 if directory else 0o666) & ~mask


def staging_dirs(final: str | os.PathLike, tag: str = "writing") -> list[Path]:
    """The staging folders of ``final`` left beside it (by a killed writer), oldest name first."""
    final = Path(final)
    return sorted(final.parent.glob(f".{final.name}.{tag}-*"))


def commit_dir(tmp: str | os.PathLike, final: str | os.PathLike) -> Path:
    """Rename the finished folder ``tmp`` to ``final``, replacing an old ``final``.

    The old folder is first renamed aside, then removed once the new one is in place: a crash
    between the two renames leaves the old one as ``.NAME.old-*`` beside ``final``.
    """
    tmp, final = Path(tmp), Path(final)
    aside = None
    try:
        if final.exists():
            aside = Path(tempfile.mkdtemp(prefix=f".{final.name}.old-", dir=final.parent))
            os.rename(final, aside / final.name)
        os.rename(tmp, final)
    except BaseException:  # Ctrl-C or an error between the renames: put the old one back
        if aside is not None:
            if (aside / final.name).exists() and not final.exists():
                os.rename(aside / final.name, final)
            shutil.rmtree(aside, ignore_errors=True)
        raise
    if aside is not None:
        shutil.rmtree(aside, ignore_errors=True)
    tmp_parent_fsync(final)
    return final


def tmp_parent_fsync(path: Path) -> None:
    """Flush the rename of ``path`` to disk (the folder holding it), where the OS allows."""
    with contextlib.suppress(OSError):
        fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def discard_dir(tmp: str | os.PathLike) -> None:
    """Remove an unfinished staging folder (nothing if it is gone)."""
    shutil.rmtree(tmp, ignore_errors=True)


@contextlib.contextmanager
def sigint_deferred() -> Iterator[None]:
    """Hold a SIGINT that arrives inside the block and deliver it (to the handler that was in
    place) when the block ends, so a short step such as creating a staging folder and keeping
    its name cannot be cut in two. Off the main thread (where Python delivers no signals)
    it does nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught: list[tuple[int, object]] = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: caught.append((signum, frame)))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        if caught:
            if callable(previous):
                previous(*caught[0])
            elif previous != signal.SIG_IGN:
                raise KeyboardInterrupt


@contextlib.contextmanager
def atomic_dir(final: str | os.PathLike, *, overwrite: bool, is_ours: Callable[[Path], bool],
               what: str) -> Iterator[Path]:
    """Build a folder in a staging folder and rename it to ``final`` when the block succeeds.

    On any exception (Ctrl-C included) the staging folder is removed and ``final`` is left as
    it was; the exception propagates.
    """
    final = check_replaceable(final, overwrite, is_ours, what)
    tmp = None
    try:
        with sigint_deferred():  # a Ctrl-C while the folder is made is raised once it is known
            tmp = staging_dir(final)
        yield tmp
        commit_dir(tmp, final)
    except BaseException:
        if tmp is not None:
            discard_dir(tmp)
        raise
