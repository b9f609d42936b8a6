"""densnav: the application on top of the library packages.

The ``densnav`` command line (:mod:`densnav.cli`, one module per subcommand in
:mod:`densnav.commands`), the pipeline, closed-loop evaluation and its metrics, the rerun
recording and its replay, figures and the benchmark suite. It imports ``synthesis``,
``estimation``, ``sim`` and ``densnav_data``; none of them imports it (``docs/architecture.md``).
"""

__version__ = "0.1.0"
