"""Shared test settings: no network (rerun analytics off), one BLAS thread, loopback only."""

from __future__ import annotations

import os
import shutil

os.environ.setdefault("CI", "1")  # rerun sends no analytics when CI is set
os.environ.setdefault("RERUN_STRICT", "0")
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
os.environ.setdefault("MPLBACKEND", "Agg")

# after the settings above: they must be in place before numpy (BLAS threads) is imported
import pytest  # noqa: E402
from helpers import build_hostile_base  # noqa: E402

from densnav.paths import default_problem_path  # noqa: E402


@pytest.fixture(scope="session")
def hostile_base(tmp_path_factory):
    """The valid inputs every hostile-input case starts from (tests.helpers.build_hostile_base)."""
    return build_hostile_base(tmp_path_factory.mktemp("hostile-base"),
                              default_problem_path().read_text())


@pytest.fixture()
def w(hostile_base, tmp_path):
    """A fresh copy of the hostile-input base in the test's own folder."""
    shutil.copytree(hostile_base, tmp_path, dirs_exist_ok=True)
    return tmp_path
