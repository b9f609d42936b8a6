"""``densnav replay RUN_DIR``: open a run's rerun recording.

``densnav replay RUN_DIR`` opens the native rerun viewer (the binary rerun-sdk installs) on
``RUN_DIR/recording.rrd``; ``--web`` serves the web viewer on localhost instead and prints the
address that opens the recording; ``--print`` summarises what the recording holds without any
viewer. A path to an ``.rrd`` file works too. Every server listens on 127.0.0.1 only.
"""

from __future__ import annotations

import argparse
import shlex

from densnav.commands.options import command_parser, port_number
from densnav.replay import (
    DEFAULT_WEB_PORT,
    display_problem,
    find_recording,
    launch,
    plan_viewer,
    summarize,
)
from densnav_data.errors import DensnavError

EPILOG = f"""\
examples:
  densnav replay runs/demo-20260101-120000            # native viewer
  densnav replay runs/demo-20260101-120000 --web      # web viewer, prints the address to open
  densnav replay runs/demo-20260101-120000 --print    # text summary, no viewer

--web serves on 127.0.0.1:{DEFAULT_WEB_PORT} (or a free port when another replay holds it) and
prints the address that opens the recording. Without a display (ssh, container) use --web and
forward the port, or --print.
"""


def register(subparsers: argparse._SubParsersAction) -> None:
    p = command_parser(subparsers, "replay",
                       "open a run's rerun recording (native viewer, --web, or --print)",
                       __doc__.splitlines()[0], EPILOG)
    p.add_argument("run", metavar="RUN_DIR", help="run folder (or a .rrd file)")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--web", action="store_true",
                      help="serve the web viewer on 127.0.0.1 and print the address to open")
    mode.add_argument("--print", dest="print_only", action="store_true",
                      help="summarise the recording without a viewer")
    p.add_argument("--port", type=port_number, default=None,
                   help=f"web viewer HTTP port, 1-65535 (default {DEFAULT_WEB_PORT}, or a free "
                        "port when it is taken)")
    p.add_argument("--dry-run", action="store_true",
                   help="print the viewer command instead of running it")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.print_only:
        print(summarize(args.run))
        return 0
    if args.port is not None and not args.web:
        raise DensnavError("--port is the web viewer's port: use it with --web")
    path = find_recording(args.run)
    plan = plan_viewer(path, web=args.web, port=args.port)
    if args.dry_run:
        if plan.url:
            print(f"open {plan.url}")
        print(shlex.join(plan.command))
        return 0
    if args.web:
        print(f"open {plan.url}\n(the rerun web viewer on 127.0.0.1:{plan.web_port}, data on "
              f"127.0.0.1:{plan.data_port}, localhost only; Ctrl-C stops)", flush=True)
    else:
        problem = display_problem()
        if problem:
            raise DensnavError(f"{problem}; use --web to view the recording in a browser, or "
                               "--print for a text summary")
    return launch(plan.command, web=args.web)
