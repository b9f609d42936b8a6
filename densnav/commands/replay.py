"""``densnav replay RUN_DIR``: open a run's rerun recording.

``densnav replay RUN_DIR`` opens the native rerun viewer (the binary rerun-sdk installs) on
``RUN_DIR/recording.rrd``; ``--web`` serves the web viewer on localhost instead; ``--print``
summarises what the recording holds without any viewer. A path to an ``.rrd`` file works too.
"""

from __future__ import annotations

import argparse
import shlex

from densnav.commands.options import command_parser, port_number
from densnav.replay import find_recording, launch, summarize, viewer_command

EPILOG = """\
examples:
  densnav replay runs/demo-20260101-120000            # native viewer
  densnav replay runs/demo-20260101-120000 --web      # web viewer on http://127.0.0.1:9090
  densnav replay runs/demo-20260101-120000 --print    # text summary, no viewer
"""


def register(subparsers: argparse._SubParsersAction) -> None:
    p = command_parser(subparsers, "replay",
                       "open a run's rerun recording (native viewer, --web, or --print)",
                       __doc__.splitlines()[0], EPILOG)
    p.add_argument("run", metavar="RUN_DIR", help="run folder (or a .rrd file)")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--web", action="store_true", help="serve the web viewer on localhost")
    mode.add_argument("--print", dest="print_only", action="store_true",
                      help="summarise the recording without a viewer")
    p.add_argument("--port", type=port_number, default=9090, help="web viewer port (default 9090)")
    p.add_argument("--dry-run", action="store_true",
                   help="print the viewer command instead of running it")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.print_only:
        print(summarize(args.run))
        return 0
    path = find_recording(args.run)
    cmd = viewer_command(path, web=args.web, port=args.port)
    if args.web:
        print(f"serving the rerun web viewer on http://127.0.0.1:{args.port} (localhost only);"
              " open the 'connect at' URL rerun prints below (it names the data source). "
              "Ctrl-C stops")
    if args.dry_run:
        print(shlex.join(cmd))
        return 0
    return launch(cmd)
