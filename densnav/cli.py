"""The ``densnav`` command line: ``collect | fit | synthesize | evaluate | replay | demo | bench``.

Each subcommand lives in its own module under :mod:`densnav.commands` and exposes
``register(subparsers)``, which adds its parser and sets ``func`` to a callable
``run(args) -> int``; :data:`COMMANDS` lists them in the order of ``densnav --help``. Errors of
type :class:`DensnavError`, OS errors (permission denied, a folder where a file is expected,
disk full) and a MemoryError are printed on one line, without a traceback, and give exit status
2; Ctrl-C gives 130.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence

from densnav import __version__
from densnav.commands import bench, collect, demo, evaluate, fit, replay, synthesize
from densnav.commands.options import plain_help
from densnav_data.errors import DensnavError

COMMANDS = (collect, fit, synthesize, evaluate, replay, demo, bench)


def build_parser() -> argparse.ArgumentParser:
    """The top-level parser with every subcommand registered."""
    parser = argparse.ArgumentParser(
        prog="densnav",
        description=(
            "Optimal, safe, almost-everywhere stabilising navigation feedback from robot "
            "trajectories (Koopman / Perron-Frobenius generators + convex program)."
        ),
    )
    parser.add_argument("--version", action="version", version=f"densnav {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for command in COMMANDS:
        command.register(sub)
    return plain_help(parser)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``densnav`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except DensnavError as exc:
        print(f"densnav {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # permission denied, a folder where a file should be, disk full...
        if isinstance(exc, BrokenPipeError):
            return _broken_pipe()
        print(f"densnav {args.command}: error: {os_error_line(exc)}", file=sys.stderr)
        return 2
    except MemoryError:
        print(f"densnav {args.command}: error: out of memory (lower the sizes of the request; "
              "docs/limits.md)", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"densnav {args.command}: interrupted", file=sys.stderr)
        return 130


def _broken_pipe() -> int:
    """Output piped into ``head`` and the like: not an error of ours."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())
    return 0


def os_error_line(exc: OSError) -> str:
    """One line for an OS error: the file(s) it concerns and the system's reason."""
    files = " -> ".join(str(f) for f in (exc.filename, exc.filename2) if f is not None)
    reason = exc.strerror or str(exc) or type(exc).__name__
    return f"{files}: {reason}" if files else reason


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
