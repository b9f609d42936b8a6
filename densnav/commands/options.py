"""What several commands share: their parser with its examples, the closed-loop options, the
output folder options, the dictionary spec."""

from __future__ import annotations

import argparse
import re

#: RST inline markup in the module docstrings that double as descriptions: ``literal``,
#: `text`, :role:`target`
_RST_ROLE = re.compile(r":[a-z]+:`~?([^`]+)`")
_RST_LITERAL = re.compile(r"``([^`]*)``|`([^`]*)`")


#: the dictionary specs ``--dictionary`` takes, in words
DICTIONARY_SPECS = ("legendre:DEG, monomial:DEG, rbf:grid=K,width=W, "
                    "mrrbf:grid=K,width=W,levels=W1/W2,half=H,peaks=X/Y (multiresolution RBF), "
                    "ortho:<spec>; e.g. legendre:10, rbf:grid=10,width=0.25")


def add_dictionary_option(p: argparse.ArgumentParser, default: str | None, said: str) -> None:
    """``--dictionary``, a dictionary spec (:data:`DICTIONARY_SPECS`); ``said`` is what it is
    for and what it defaults to, in words (the start of its help)."""
    p.add_argument("--dictionary", default=default, help=f"{said}: {DICTIONARY_SPECS}")


def add_closed_loop_options(p: argparse.ArgumentParser) -> None:
    """``--rollouts``, ``--horizon``, ``--control-dt`` (default: the problem's ``[evaluation]``
    section) and ``--seed`` of a closed-loop evaluation."""
    p.add_argument("--rollouts", type=int, default=None, help="Monte-Carlo rollouts R")
    p.add_argument("--horizon", type=float, default=None, help="simulated time T (s)")
    p.add_argument("--control-dt", type=float, default=None, help="control period (s)")
    p.add_argument("--seed", type=int, default=0, help="seed of the initial states (default 0)")


def add_output_folder_options(p: argparse.ArgumentParser, what: str,
                              default: str | None = None) -> None:
    """``--out``, a folder written whole (built under a temporary name, then renamed), and
    ``--overwrite``, which replaces an existing one (kept intact if the run fails).

    Parameters
    ----------
    p
        The command's parser.
    what
        What the folder is, in words (``"run folder"``).
    default
        What ``--out`` defaults to, in words; None: ``--out`` is required.
    """
    where = "" if default is None else f"default {default}; "
    p.add_argument("--out", required=default is None, default=None,
                   help=f"{what} to write ({where}complete or absent: built under a temporary "
                        "name, then renamed)")
    p.add_argument("--overwrite", action="store_true",
                   help=f"replace an existing {what} at --out (kept intact if this run fails)")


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


def plain_text(text: str | None) -> str | None:
    """``text`` with its RST markup removed (``x`` and `x` -> x, :mod:`a.b` -> a.b): help
    is read in a terminal, not rendered."""
    if not text:
        return text
    text = _RST_ROLE.sub(lambda m: m.group(1), text)
    return _RST_LITERAL.sub(lambda m: m.group(1) if m.group(1) is not None else m.group(2), text)


def plain_help(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Strip RST markup from the description, epilog and option help of ``parser`` and of
    every subcommand parser below it (:func:`plain_text`); returns ``parser``."""
    parser.description = plain_text(parser.description)
    parser.epilog = plain_text(parser.epilog)
    for action in parser._actions:
        action.help = plain_text(action.help) if isinstance(action.help, str) else action.help
        if isinstance(action, argparse._SubParsersAction):
            for choice in action._choices_actions:
                choice.help = plain_text(choice.help)
            for sub in set(action.choices.values()):
                plain_help(sub)
    return parser
