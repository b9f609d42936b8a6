"""What several commands share: their parser with its examples, the closed-loop options."""

from __future__ import annotations

import argparse


def add_closed_loop_options(p: argparse.ArgumentParser) -> None:
    """``--rollouts``, ``--horizon``, ``--control-dt`` (default: the problem's ``[evaluation]``
    section) and ``--seed`` of a closed-loop evaluation."""
    p.add_argument("--rollouts", type=int, default=None, help="Monte-Carlo rollouts R")
    p.add_argument("--horizon", type=float, default=None, help="simulated time T (s)")
    p.add_argument("--control-dt", type=float, default=None, help="control period (s)")
    p.add_argument("--seed", type=int, default=0, help="seed of the initial states (default 0)")


def port_number(text: str) -> int:
    """``--port``: a TCP port, 1..65535 (argparse reports anything else on one line)."""
    try:
        port = int(text)
    except ValueError:
        port = -1
    if not 1 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"{text!r} is not a TCP port (1..65535)")
    return port


def command_parser(subparsers: argparse._SubParsersAction, name: str, help: str,
                   description: str, epilog: str) -> argparse.ArgumentParser:
    """The subcommand's parser, its examples in ``epilog`` printed as written."""
    return subparsers.add_parser(name, help=help, description=description, epilog=epilog,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
