"""`densnav synthesize` (placeholder until its issue lands; replace this module wholesale)."""

from __future__ import annotations

import argparse

from densnav_data.errors import DensnavError


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("synthesize", help="(not yet available)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    raise DensnavError("'synthesize' is not available yet")
