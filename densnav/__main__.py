"""``python -m densnav``: the ``densnav`` console script."""

from densnav.cli import main

raise SystemExit(main())
