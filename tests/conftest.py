"""Shared test settings: no network (rerun analytics off), one BLAS thread, loopback only."""

from __future__ import annotations

import os

os.environ.setdefault("CI", "1")  # rerun sends no analytics when CI is set
os.environ.setdefault("RERUN_STRICT", "0")
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
os.environ.setdefault("MPLBACKEND", "Agg")
