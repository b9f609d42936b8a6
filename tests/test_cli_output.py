"""What the command line prints besides results: help text and progress bars."""

from __future__ import annotations

import argparse
import io
import re
from pathlib import Path

import pytest

from densnav.cli import build_parser
from densnav.commands.options import plain_text
from densnav_data.progress import progress_bar, shows_progress

ROOT = Path(__file__).resolve().parents[1]


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(action.choices)


COMMANDS = sorted(_subparsers(build_parser()))


@pytest.mark.parametrize("command", COMMANDS)
def test_help_has_no_rst_markup(command):
    text = _subparsers(build_parser())[command].format_help()
    assert "`" not in text, command
    assert not re.search(r":(mod|func|class|data|meth):", text)


def test_top_level_help_has_no_rst_markup():
    assert "`" not in build_parser().format_help()


def test_every_option_has_help():
    for name, sub in _subparsers(build_parser()).items():
        for action in sub._actions:
            if action.option_strings and action.dest != "help":
                assert action.help, f"densnav {name} {action.option_strings[0]} has no help"


def test_dictionary_help_names_every_family():
    subs = _subparsers(build_parser())
    for command in ("fit", "synthesize"):
        action = next(a for a in subs[command]._actions if "--dictionary" in a.option_strings)
        for family in ("legendre:", "monomial:", "rbf:", "mrrbf:", "ortho:"):
            assert family in action.help, (command, family)


def test_plain_text_strips_literals_and_roles():
    assert plain_text("``densnav fit`` and `x` via :mod:`estimation.model`") == (
        "densnav fit and x via estimation.model")


def test_readme_collect_synopsis_lists_state_kind():
    readme = (ROOT / "README.md").read_text()
    synopsis = readme[readme.index("### Collect"):readme.index("--from-csv FILE")]
    assert "--state-kind" in synopsis


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_progress_bar_only_on_a_terminal():
    piped = io.StringIO()
    with progress_bar(total=10, file=piped) as bar:
        assert bar.disable
        bar.update(10)
    assert piped.getvalue() == ""  # a log file gets no carriage returns
    tty = _Tty()
    with progress_bar(total=10, file=tty, mininterval=0) as bar:
        assert not bar.disable
        bar.update(10)
    assert "\r" in tty.getvalue()
    assert progress_bar(total=1, enabled=False, file=_Tty()).disable  # --quiet
    assert not shows_progress(True, io.StringIO()) and shows_progress(True, _Tty())


def test_progress_bar_follows_stderr(capsys):
    # under pytest stderr is captured (not a terminal): bars asked for stay silent
    with progress_bar(total=3, desc="x") as bar:
        bar.update(3)
    assert capsys.readouterr().err == ""


def test_every_bar_goes_through_the_helper():
    offenders = []
    for package in ("densnav", "densnav_data", "sim", "estimation", "synthesis"):
        for path in (ROOT / package).rglob("*.py"):
            if path.name == "progress.py":
                continue
            if re.search(r"\btqdm\s*\(", path.read_text()):
                offenders.append(str(path.relative_to(ROOT)))
    assert offenders == []
